//! `relight-worker`: joins a coordinator, traces the path batches it leases against every light
//! position, and returns exact partial accumulators. The worker side of the cluster's gRPC
//! protocol; wire types and their conversions live in `relight-proto`, never in the engine.
//!
//! The library holds it all, so that tests run the real worker loop in process (over an
//! in-memory connection: `tests/in_memory.rs`); the binary (`src/main.rs`) only calls [`main`].
//!
//! - [`client`]: the worker loop ([`run`]: register, verify the job, lease, trace, heartbeat,
//!   submit) and its [`Config`].
//! - [`pipeline`]: the batches held at once: one leased ahead, one tracing, one uploading.
//! - [`connect`]: the endpoint (TLS, keepalives), the bearer token, [`Dial`].
//! - [`exit`]: the exit codes ([`ExitCode`]: README's table is tested against it) and [`Failure`].

pub mod client;
pub mod connect;
pub mod exit;
pub mod pipeline;

pub use client::{run, Config, Finished};
pub use connect::Dial;
pub use exit::{ExitCode, Failure};

use clap::Parser;
use std::path::PathBuf;
use std::time::Duration;

#[derive(Parser, Debug, Clone)]
#[command(name = "relight-worker", version, about = "Trace relight path batches for a coordinator")]
pub struct Args {
    /// The coordinator's address, e.g. http://host:7878 (https:// with TLS).
    #[arg(long)]
    pub coordinator: String,
    /// File holding the shared token.
    #[arg(long)]
    pub token_file: PathBuf,
    /// Threads to trace with (default: all cores). Results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// CA certificate (PEM) to verify the coordinator's TLS certificate.
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// Client certificate and key (PEM) for mutual TLS.
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// How long to keep trying to reach the coordinator before giving up, seconds.
    #[arg(long, default_value_t = 60)]
    pub connect_timeout: u64,
    /// Batches to hold for tracing at once: the one tracing and those leased ahead, so that the
    /// next trace starts as soon as one ends (1: lease each batch when the last one is traced).
    /// A batch's upload overlaps the next one's trace either way.
    #[arg(long, default_value_t = 2)]
    pub max_batches: u32,
    /// Only errors on stderr.
    #[arg(long)]
    pub quiet: bool,
}

impl Args {
    /// The worker's configuration: the token read from its file, the thread count resolved.
    pub fn config(&self) -> Result<Config, Failure> {
        let file = self.token_file.display();
        let token = std::fs::read_to_string(&self.token_file)
            .map_err(|e| Failure::new(ExitCode::BadArguments, format!("{file}: cannot read the token file: {e}")))?;
        connect::Bearer::new(&token).map_err(|f| Failure { message: format!("{file}: {}", f.message), ..f })?;
        let cores = || std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        Ok(Config {
            coordinator: self.coordinator.clone(),
            token: token.trim().to_string(),
            threads: self.threads.unwrap_or_else(cores),
            max_batches: self.max_batches,
            connect_timeout: Duration::from_secs(self.connect_timeout),
            quiet: self.quiet,
        })
    }
}

/// Parses the arguments, runs the worker to the end of the job and returns the exit code.
pub fn main() -> i32 {
    let args = Args::parse();
    let runtime = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("relight-worker: cannot start the runtime: {e}");
            return ExitCode::Failed.code();
        }
    };
    let ended = runtime.block_on(async {
        let (config, endpoint) = (args.config()?, connect::endpoint(&args)?);
        run(&config, &endpoint).await
    });
    match ended {
        Ok(_) => ExitCode::Done.code(),
        Err(failure) => {
            eprintln!("relight-worker: {failure}");
            failure.exit.code()
        }
    }
}
