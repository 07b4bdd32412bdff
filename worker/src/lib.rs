//! `relight-worker`: joins a coordinator, traces the path batches it leases against every light
//! position, and returns exact partial accumulators. The gRPC edge of the engine: wire types
//! live here and in `relight-proto`, never in the engine library.
//!
//! Exit codes: 0 the job is done; 2 bad arguments or token file; 3 the coordinator refused
//! the token; 4 incompatible versions; 5 blocklisted by the coordinator; 1 anything else (e.g. the coordinator never answered).
//!
//! The library holds it all (the arguments, [`client`]: the worker loop and its `Pipeline`);
//! the binary (`src/main.rs`) only calls [`main`].

pub mod client;

use clap::Parser;
use std::path::PathBuf;

#[derive(Parser, Debug, Clone)]
#[command(name = "relight-worker", version, about = "Trace relight path batches for a coordinator")]
pub struct Args {
    /// The coordinator's address, e.g. http://host:7878 (https:// with TLS).
    #[arg(long)]
    pub coordinator: String,
    /// File holding the shared token.
    #[arg(long)]
    pub token_file: PathBuf,
    /// Threads to trace with (default: all cores; at most 4 per core, and 1024). Results do not
    /// depend on it.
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
    /// How long to keep trying to reach the coordinator before giving up, seconds (at most a week).
    #[arg(long, default_value_t = 60, value_parser = clap::value_parser!(u64).range(1..=604_800))]
    pub connect_timeout: u64,
    /// Batches to hold for tracing at once: the one tracing and those leased ahead, so that the
    /// next trace starts as soon as one ends (1: lease each batch when the last one is traced).
    /// A batch's upload overlaps the next one's trace either way. At most 16 (a lease call's most).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub max_batches: u32,
    /// Only errors on stderr.
    #[arg(long)]
    pub quiet: bool,
}

/// Parses the arguments, runs the worker to the end of the job and returns the exit code.
pub fn main() -> i32 {
    // A mistake on the command line is one line and exit code 2 (help and version print whole).
    let args = Args::try_parse().unwrap_or_else(|e| {
        use clap::error::ErrorKind::{DisplayHelp, DisplayVersion};
        if matches!(e.kind(), DisplayHelp | DisplayVersion) {
            e.exit()
        }
        let text = e.render().to_string();
        eprintln!("relight-worker: {} (see --help)", text.lines().next().unwrap_or("error: bad arguments"));
        std::process::exit(2)
    });
    let runtime = match tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("relight-worker: cannot start the runtime: {e}");
            return 1;
        }
    };
    match runtime.block_on(client::run(args)) {
        Ok(()) => 0,
        Err(failure) => {
            eprintln!("relight-worker: {}", failure.message);
            failure.code
        }
    }
}
