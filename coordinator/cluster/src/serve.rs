//! `relight serve` (and `relight render --local-workers K`): run the coordinator — plan the
//! batches, serve them over gRPC with health, leases, checkpoints and progress — until every
//! batch is summed, then hand back the exact sum.

use super::auth::TokenCheck;
use super::checkpoint::{self, Key, Plan};
use super::connections;
use super::local::LocalWorkers;
use super::scheduler::{Config, Scheduler};
use super::service::{Service, State};
use super::sum::Sum;
use relight_engine::render;
use relight_engine::{Bundle, Job, Partial, Renderer};
use relight_output::ClusterReport as Report;
use relight_proto::v1::coordinator_server::CoordinatorServer;
use relight_proto::v1::JobReply;
use relight_proto::MAX_MESSAGE_BYTES;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::transport::{Certificate, Identity as TlsIdentity, Server, ServerTlsConfig};

/// TLS files: the server's certificate and key, and optionally a CA for client certificates
/// (mutual TLS).
#[derive(Clone, Debug)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
    pub client_ca: Option<PathBuf>,
}

#[derive(Clone, Debug)]
pub struct Options {
    pub listen: SocketAddr,
    pub token: String,
    pub tls: Option<TlsFiles>,
    pub batch_size: u64,
    pub lease_millis: u64,
    pub checkpoint: PathBuf,
    pub checkpoint_every: Duration,
    pub resume: bool,
    pub quiet: bool,
    /// Spawn this many `relight-worker` processes on loopback.
    pub local_workers: usize,
    pub worker_threads: Option<usize>,
    /// Serve Prometheus metrics and the live page here (opt-in).
    pub metrics: Option<SocketAddr>,
    /// The output folder (the live page's viewer reads it).
    pub out: PathBuf,
    /// The command that goes on from the checkpoint after a failure (this one with `--resume`).
    pub rerun: String,
    /// A connection without a request this long is closed (`connections.rs`).
    pub idle: Duration,
}

/// (own, waited-for children) CPU seconds of this process, from /proc/self/stat.
fn cpu_seconds() -> Option<(f64, f64)> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(')').next()?.split_whitespace().collect();
    let tick = 100.0; // USER_HZ on Linux
    let get = |i: usize| fields.get(i).and_then(|v| v.parse::<f64>().ok());
    // After the command name: state is field 0, utime 11, stime 12, cutime 13, cstime 14.
    Some(((get(11)? + get(12)?) / tick, (get(13)? + get(14)?) / tick))
}

/// Why a serve ended without a sum: bad input (exit code 2: a checkpoint of another run, or an
/// impossible one), or anything else.
#[derive(Debug)]
pub enum ServeError {
    BadInput(String),
    Failed(String),
}

impl From<String> for ServeError {
    fn from(message: String) -> Self {
        ServeError::Failed(message)
    }
}

/// The job as the coordinator sends it.
pub fn job_reply(bundle: &Bundle, job: &Job, batch_size: u64, total_paths: u64) -> JobReply {
    JobReply {
        content_hash: bundle.content_hash().to_vec(),
        job_path: bundle.job_path.display().to_string(),
        job_text: bundle.job_text.clone(),
        files: bundle.files.clone().into_iter().collect(),
        method: Some(job.method.name().to_string()),
        paths: Some(job.paths),
        seed: Some(job.seed),
        sampling: Some(job.sampling.name().to_string()),
        batch_size,
        total_paths,
        identity: relight_engine::identity::Identity::of(bundle, job).to_text(),
    }
}

/// Largest certificate or key file (PEM) read.
const MAX_PEM_BYTES: u64 = 1 << 20;

fn read_pem(path: &Path) -> Result<Vec<u8>, String> {
    relight_engine::files::read_capped(path, MAX_PEM_BYTES, "PEM file").map_err(|e| e.to_string())
}

fn tls_config(files: &TlsFiles) -> Result<ServerTlsConfig, String> {
    let identity = TlsIdentity::from_pem(read_pem(&files.cert)?, read_pem(&files.key)?);
    let mut config = ServerTlsConfig::new().identity(identity);
    if let Some(ca) = &files.client_ca {
        config = config.client_ca_root(Certificate::from_pem(read_pem(ca)?));
    }
    Ok(config)
}

/// Runs the coordinator to completion and returns the exact sum of every batch.
pub fn run(
    bundle: &Bundle,
    job: &Job,
    renderer: &Renderer,
    options: &Options,
) -> Result<(Partial, Report), ServeError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the network runtime: {e}"))?;
    runtime.block_on(run_async(bundle, job, renderer, options))
}

/// The sum and done batches of the checkpoint at `options.checkpoint`, if it is this run's
/// (`resume.rs`), for the scheduler to skip.
fn resumed(options: &Options, key: &Key, weight_per_hit: u64) -> Result<checkpoint::Checkpoint, ServeError> {
    let path = &options.checkpoint;
    let saved = checkpoint::read(path, &key.plan).map_err(ServeError::BadInput)?;
    super::resume::check_same_run(path, &saved.key, key).map_err(ServeError::BadInput)?;
    super::resume::check_consistent(&saved, weight_per_hit)
        .map_err(|why| ServeError::BadInput(format!("{}: {why}: delete it to start over", path.display())))?;
    Ok(saved)
}

async fn run_async(
    bundle: &Bundle,
    job: &Job,
    renderer: &Renderer,
    options: &Options,
) -> Result<(Partial, Report), ServeError> {
    let (patches, frames) = (renderer.rows(), renderer.frames());
    let total = frames as u64 * job.paths;
    let plan = render::plan(total, options.batch_size);
    let key = Key {
        identity: relight_engine::identity::Identity::of(bundle, job),
        plan: Plan {
            total_paths: total,
            batch_size: options.batch_size,
            batches: plan.len() as u64,
            patches: patches as u64,
            frames: frames as u64,
        },
    };
    // A worker heartbeats a few times per lease: four leases of silence and no batch, it is gone.
    let config = Config {
        lease_millis: options.lease_millis,
        evict_after_millis: 4 * options.lease_millis,
        ..Config::default()
    };
    let mut scheduler = Scheduler::new(plan.len(), config);
    let mut sum = Sum::new(Partial::zeroed(patches, frames), Vec::new());
    let mut report = Report { batches: plan.len(), ..Report::default() };
    if options.resume && !options.checkpoint.exists() {
        eprintln!("relight: no checkpoint at {}: starting from the first batch", options.checkpoint.display());
    }
    if options.resume && options.checkpoint.exists() {
        let saved = resumed(options, &key, renderer.most_weight_per_hit())?;
        scheduler.restore(&saved.done);
        report.resumed_batches = saved.done.len();
        eprintln!("relight: resuming: {} of {} batches already summed", saved.done.len(), plan.len());
        sum = Sum::new(saved.sum, saved.done);
    }
    // What reuse_window = "auto" chose: after the resume check, whose refusal is one line.
    if let Some(choice) = &renderer.window_choice {
        eprintln!("{}", choice.describe());
    }
    let quiet = options.quiet;
    let bar = (!quiet).then(|| {
        let bar = indicatif::ProgressBar::new(total);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} paths  {msg}  ETA {eta}",
            )
            .expect("the template is valid"),
        );
        bar
    });
    let log_bar = bar.clone();
    let log: Box<dyn Fn(String) + Send + Sync> = Box::new(move |line| match &log_bar {
        Some(bar) => bar.println(format!("relight: {line}")),
        None => eprintln!("relight: {line}"),
    });
    let spans = plan.iter().map(|range| renderer.frame_span(range)).collect();
    let mut state =
        State::new(scheduler, sum, plan.clone(), spans, job_reply(bundle, job, options.batch_size, total), log);
    state.verbose = !quiet;
    state.weight_per_hit = renderer.most_weight_per_hit();
    let state = Arc::new(state);

    let (address, stop_tx, server) = start_server(options, &state).await?;

    let metrics = match options.metrics {
        Some(addr) => {
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .map_err(|e| format!("cannot serve metrics on {addr}: {e}"))?;
            let bound = listener.local_addr().map_err(|e| e.to_string())?;
            eprintln!("relight: metrics on http://{bound}/metrics");
            eprintln!("relight: live page on http://{bound}/live");
            Some(tokio::spawn(super::live::serve(listener, state.clone(), options.out.clone(), options.token.clone())))
        }
        None => None,
    };
    let mut children = LocalWorkers::spawn(options.local_workers, options.worker_threads, &options.token, address)?;
    let start = Instant::now();
    let mut last_checkpoint = Instant::now();
    let mut checkpoint_gap = options.checkpoint_every;
    let resumed_paths = state.done_paths(&state.scheduler.lock().expect("lock"));
    let outcome = loop {
        tokio::select! {
            _ = state.done.notified() => {}
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
        let now = state.now();
        let (counts, failure, done_paths) = {
            let mut scheduler = state.scheduler.lock().expect("lock");
            scheduler.expire(now);
            let done_paths = state.done_paths(&scheduler);
            (scheduler.counts(), scheduler.failure().map(str::to_string), done_paths)
        };
        // Done when every batch is in the sum (the scheduler says a batch is done at its
        // verdict, a moment before its merge).
        let done = state.all_merged();
        if let Some(bar) = &bar {
            let alive = state.scheduler.lock().expect("lock").workers_alive(now, 3 * options.lease_millis);
            let rate = (done_paths - resumed_paths) as f64 / start.elapsed().as_secs_f64().max(1e-3);
            bar.set_position(done_paths);
            bar.set_message(format!(
                "batches {}/{} done, {} leased, {} failed (leases lost); {} workers alive; {:.0} paths/s",
                counts.done,
                plan.len(),
                counts.leased,
                counts.expired,
                alive,
                rate
            ));
        }
        if let Some(why) = failure {
            break Err(why);
        }
        if done {
            break Ok(());
        }
        if last_checkpoint.elapsed() >= checkpoint_gap {
            let began = Instant::now();
            // Off the runtime's threads: leases and heartbeats are served while it writes.
            let (writer, path, written) = (state.clone(), options.checkpoint.clone(), key.clone());
            tokio::task::spawn_blocking(move || save_checkpoint(&writer, &written, &path))
                .await
                .map_err(|e| format!("the checkpoint writer failed: {e}"))??;
            // Writing holds the sum, so merges wait: space checkpoints at least ten times their
            // own duration apart, keeping them under a tenth of the run even for huge sums.
            checkpoint_gap = options.checkpoint_every.max(began.elapsed() * 10);
            last_checkpoint = Instant::now();
        }
        if let Some(status) = children.failed() {
            break Err(format!("a local worker failed ({status}); see its message above"));
        }
        if !children.is_empty() && children.all_exited() {
            break Err("every local worker exited before the job was done".into());
        }
    };
    report.trace_seconds = start.elapsed().as_secs_f64();
    if outcome.is_ok() {
        // Give workers a moment to hear "done" and exit 0.
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline && !children.all_exited() {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        if children.is_empty() {
            tokio::time::sleep(Duration::from_millis(1500)).await;
        }
    }
    drop(children);
    let _ = stop_tx.send(());
    let _ = server.await;
    if let Some(task) = metrics {
        task.abort();
    }
    if let Some(bar) = &bar {
        bar.finish();
    }
    if let Err(why) = outcome {
        save_checkpoint(&state, &key, &options.checkpoint)?;
        return Err(ServeError::Failed(format!(
            "{why} (the {} summed batches are kept in {}; to go on from them, run: {})",
            state.scheduler.lock().expect("lock").counts().done,
            options.checkpoint.display(),
            options.rerun
        )));
    }
    let meters = &state.meters;
    report.expired_leases = state.scheduler.lock().expect("lock").counts().expired;
    report.refused_results = meters.refused.load(Ordering::Relaxed);
    report.duplicate_results = meters.duplicates.load(Ordering::Relaxed);
    report.merge_seconds = meters.merge_nanos.load(Ordering::Relaxed) as f64 * 1e-9;
    report.received_bytes = meters.received_bytes.load(Ordering::Relaxed);
    report.resent_bytes = report.received_bytes.saturating_sub(meters.merged_bytes.load(Ordering::Relaxed));
    report.merged_batches = meters.merged_batches.load(Ordering::Relaxed);
    let batches = report.merged_batches.max(1) as f64;
    report.bytes_per_batch = report.received_bytes as f64 / batches;
    report.merge_seconds_per_batch = report.merge_seconds / batches;
    report.local_workers = options.local_workers;
    if let Some((own, children)) = cpu_seconds() {
        report.coordinator_cpu_seconds = Some(own);
        report.local_workers_cpu_seconds = (options.local_workers > 0).then_some(children);
    }
    // Every RPC has stopped: take the sum rather than copy it.
    let sum = std::mem::replace(&mut state.sum.lock().expect("lock").partial, Partial::zeroed_span(0, 0, 0));
    Ok((sum, report))
}

/// A stopped server's outcome.
type Serving = tokio::task::JoinHandle<Result<(), tonic::transport::Error>>;

/// Binds `options.listen` and serves the coordinator and health on it (TLS if given, idle
/// connections closed); warns once if the token would cross a network in clear. Returns the
/// address, the switch that stops it, and the server's task.
async fn start_server(
    options: &Options,
    state: &Arc<State>,
) -> Result<(SocketAddr, tokio::sync::oneshot::Sender<()>, Serving), String> {
    let listener =
        connections::listen(options.listen).map_err(|e| format!("cannot listen on {}: {e}", options.listen))?;
    let address = listener.local_addr().map_err(|e| e.to_string())?;
    eprintln!("relight: listening on {address}");
    if !address.ip().is_loopback() && options.tls.is_none() {
        eprintln!(
            "relight: warning: listening on {address} without TLS: the token and the job cross the network in clear \
             (give --tls-cert and --tls-key, or listen on a private network)"
        );
    }

    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<CoordinatorServer<Service>>().await;
    let coordinator = CoordinatorServer::new(Service { state: state.clone() })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let authenticated =
        tonic::service::interceptor::InterceptedService::new(coordinator, TokenCheck::new(&options.token));
    // A health check counts as a request: a probe's connection is not idle.
    let health = tonic::service::interceptor::InterceptedService::new(health_service, |request: tonic::Request<()>| {
        if let Some(activity) = connections::Activity::of(request.extensions()) {
            activity.touch();
        }
        Ok(request)
    });
    let mut builder = Server::builder()
        .timeout(Duration::from_secs(120))
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .concurrency_limit_per_connection(64);
    if let Some(files) = &options.tls {
        builder = builder.tls_config(tls_config(files)?).map_err(|e| format!("TLS: {e}"))?;
    }
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(builder.add_service(health).add_service(authenticated).serve_with_incoming_shutdown(
        connections::incoming(listener, connections::Timeouts::new(options.idle), |line| eprintln!("relight: {line}")),
        async {
            let _ = stop_rx.await;
        },
    ));
    Ok((address, stop_tx, server))
}

/// Streams the sum to the checkpoint under the sum's lock alone, with no second copy of a sum
/// that may be gigabytes: the list of batches written is the sum's own, so it matches the values
/// written, and the scheduler (leases, heartbeats, verdicts) never waits for the disk. Merges
/// wait for it.
fn save_checkpoint(state: &State, key: &Key, path: &Path) -> Result<(), String> {
    let sum = state.sum.lock().expect("lock");
    let mut done = sum.merged.clone();
    done.sort_unstable(); // in batch order, as the scheduler lists them
    checkpoint::write(path, key, &done, &sum.partial)
}
