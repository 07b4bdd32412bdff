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
//! - [`args`]: the command line, and the [`Config`] and endpoint (TLS, keepalives) it gives.
//! - [`connect`]: the bearer token, the client, [`Dial`].
//! - [`key`]: the worker's key file (its identity for the coordinator's verification).
//! - [`faults`]: `RELIGHT_FAULT_CORRUPT_EVERY=K`, a worker that corrupts every K-th result (tests).
//! - [`exit`]: the exit codes ([`ExitCode`]: README's table is tested against it) and [`Failure`].

pub mod args;
pub mod client;
pub mod connect;
pub mod exit;
pub mod faults;
pub mod key;
pub mod pipeline;

pub use args::Args;
pub use client::{run, Config, Finished};
pub use connect::Dial;
pub use exit::{ExitCode, Failure};

use clap::Parser;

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
            return ExitCode::Failed.code();
        }
    };
    let ended = runtime.block_on(async {
        let (config, endpoint) = (args.config()?, args.endpoint()?);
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
