//! The command line of `relight-worker`, and what it gives: the worker's [`Config`] (the token
//! read from its file, the thread count resolved) and the coordinator's endpoint.

use crate::client::Config;
use crate::connect::{Bearer, SUBMIT_DEADLINE};
use crate::exit::{ExitCode, Failure};
use clap::Parser;
use relight_engine::budget;
use std::path::PathBuf;
use std::time::Duration;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};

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
    /// The file holding this worker's key, made if absent: who it is to the coordinator across
    /// reconnections and restarts (default: one per user and machine,
    /// `~/.local/state/relight/worker.key`). A worker caught returning wrong results stays
    /// blocklisted under its key for the rest of the run.
    #[arg(long)]
    pub key_file: Option<PathBuf>,
    /// Only errors on stderr.
    #[arg(long)]
    pub quiet: bool,
}

impl Args {
    /// The worker's configuration: the token read from its file, the thread count resolved.
    pub fn config(&self) -> Result<Config, Failure> {
        let file = self.token_file.display();
        let token = String::from_utf8_lossy(&read_file(&self.token_file)?).into_owned();
        Bearer::new(&token).map_err(|f| Failure { message: format!("{file}: {}", f.message), ..f })?;
        let threads = budget::check_threads("--threads", self.threads.unwrap_or_else(budget::cores))
            .map_err(|e| Failure::new(ExitCode::BadArguments, e))?;
        let bad = |e: String| Failure::new(ExitCode::BadArguments, e);
        crate::faults::init(crate::faults::corrupt_every().map_err(bad)?);
        Ok(Config {
            key: self.key()?,
            coordinator: self.coordinator.clone(),
            token: token.trim().to_string(),
            threads,
            max_batches: self.max_batches,
            connect_timeout: Duration::from_secs(self.connect_timeout),
            quiet: self.quiet,
        })
    }

    /// The key file's bytes: `--key-file` (made if absent; a failure is bad input), else the
    /// default one, else (no home, or it cannot be made) a key for this process only.
    fn key(&self) -> Result<Vec<u8>, Failure> {
        match self.key_file.clone().or_else(crate::key::default_path) {
            Some(path) if self.key_file.is_some() => {
                crate::key::load_or_create(&path).map_err(|e| Failure::new(ExitCode::BadArguments, e))
            }
            Some(path) => Ok(crate::key::load_or_create(&path).unwrap_or_else(|why| {
                eprintln!("relight-worker: {why}: using a key for this process only (give --key-file to keep one)");
                crate::key::fresh()
            })),
            None => Ok(crate::key::fresh()),
        }
    }

    /// The coordinator's endpoint: its URL, TLS files and keepalives.
    pub fn endpoint(&self) -> Result<Endpoint, Failure> {
        let bad = |message: String| Failure::new(ExitCode::BadArguments, message);
        let mut endpoint = Endpoint::from_shared(self.coordinator.clone())
            .map_err(|e| bad(format!("--coordinator {}: {e}: give a URL like http://host:7878", self.coordinator)))?
            .connect_timeout(Duration::from_secs(5))
            .timeout(SUBMIT_DEADLINE)
            .tcp_keepalive(Some(Duration::from_secs(30)))
            .http2_keep_alive_interval(Duration::from_secs(10))
            .keep_alive_timeout(Duration::from_secs(20))
            .keep_alive_while_idle(true);
        if self.coordinator.starts_with("https://") || self.tls_ca.is_some() {
            let mut tls = ClientTlsConfig::new();
            if let Some(ca) = &self.tls_ca {
                tls = tls.ca_certificate(Certificate::from_pem(read_file(ca)?));
            }
            if let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) {
                tls = tls.identity(Identity::from_pem(read_file(cert)?, read_file(key)?));
            }
            endpoint = endpoint.tls_config(tls).map_err(|e| bad(format!("TLS: {e}")))?;
        }
        Ok(endpoint)
    }
}

/// Largest token or PEM file read: regular files only ([`relight_engine::files`]).
const MAX_SECRET_FILE_BYTES: u64 = 1 << 20;

fn read_file(path: &std::path::Path) -> Result<Vec<u8>, Failure> {
    relight_engine::files::read_capped(path, MAX_SECRET_FILE_BYTES, "token or PEM file")
        .map_err(|e| Failure::new(ExitCode::BadArguments, e.to_string()))
}
