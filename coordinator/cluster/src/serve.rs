//! `relight serve` (and `relight render --local-workers K`): run the coordinator — plan the
//! batches, serve them over gRPC with health, leases, checkpoints and progress — until every
//! batch is summed, then hand back the exact sum.

use super::checkpoint::{self, PlanKey};
use super::scheduler::Config;
use super::service::{self, Service, State};
use relight_engine::{Bundle, Job, Partial, Renderer};
use relight_output::ClusterReport as Report;
use relight_proto::v1::coordinator_server::CoordinatorServer;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::transport::{Certificate, Identity, Server, ServerTlsConfig};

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

fn read_pem(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))
}

fn tls_config(files: &TlsFiles) -> Result<ServerTlsConfig, String> {
    let identity = Identity::from_pem(read_pem(&files.cert)?, read_pem(&files.key)?);
    let mut config = ServerTlsConfig::new().identity(identity);
    if let Some(ca) = &files.client_ca {
        config = config.client_ca_root(Certificate::from_pem(read_pem(ca)?));
    }
    Ok(config)
}

/// Runs the coordinator to completion and returns the exact sum of every batch.
pub fn run(bundle: &Bundle, job: &Job, renderer: &Renderer, options: &Options) -> Result<(Partial, Report), String> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the network runtime: {e}"))?;
    runtime.block_on(run_async(bundle, job, renderer, options))
}

async fn run_async(
    bundle: &Bundle,
    job: &Job,
    renderer: &Renderer,
    options: &Options,
) -> Result<(Partial, Report), String> {
    let bar = progress_bar(renderer.total_paths(), options.quiet);
    let config = Config { lease_millis: options.lease_millis, ..Config::default() };
    let mut state = State::of_job(bundle, job, renderer, options.batch_size, config, log_to(&bar));
    state.verbose = !options.quiet;
    let key = plan_key(bundle, renderer, &state, options.batch_size);
    let mut report = Report { batches: state.plan.len(), ..Report::default() };
    if options.resume && options.checkpoint.exists() {
        report.resumed_batches = resume(&state, &key, &options.checkpoint)?;
    }
    let state = Arc::new(state);
    let (listener, address) = listen(options.listen)?;
    let (server, stop) = start_server(&state, options, listener).await?;
    let metrics = start_metrics(&state, options).await?;
    let mut children = spawn_local_workers(options, address)?;
    let start = Instant::now();
    let outcome = watch(&state, &key, options, bar.as_ref(), &mut children).await;
    report.trace_seconds = start.elapsed().as_secs_f64();
    if outcome.is_ok() {
        let_workers_hear_done(&mut children).await;
    }
    for child in &mut children {
        let _ = child.kill();
        let _ = child.wait();
    }
    let _ = stop.send(());
    let _ = server.await;
    if let Some(task) = metrics {
        task.abort();
    }
    if let Some(bar) = &bar {
        bar.finish();
    }
    if let Err(why) = outcome {
        save_checkpoint(&state, &key, &options.checkpoint)?;
        return Err(format!(
            "{why} (the {} summed batches are kept in {}; rerun with --resume)",
            state.scheduler.lock().expect("lock").counts().done,
            options.checkpoint.display()
        ));
    }
    fill_report(&state, options, &mut report);
    // Every RPC has stopped: take the sum rather than copy it.
    let sum = std::mem::replace(&mut *state.sum.lock().expect("lock"), Partial::zeroed_span(0, 0, 0));
    Ok((sum, report))
}

/// The progress bar of a run (none when quiet).
fn progress_bar(total: u64, quiet: bool) -> Option<indicatif::ProgressBar> {
    (!quiet).then(|| {
        let bar = indicatif::ProgressBar::new(total);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} paths  {msg}  ETA {eta}",
            )
            .expect("the template is valid"),
        );
        bar
    })
}

/// Where the service's log lines go: above the progress bar, or stderr.
fn log_to(bar: &Option<indicatif::ProgressBar>) -> Box<dyn Fn(String) + Send + Sync> {
    let bar = bar.clone();
    Box::new(move |line| match &bar {
        Some(bar) => bar.println(format!("relight: {line}")),
        None => eprintln!("relight: {line}"),
    })
}

/// What a checkpoint must match to be resumed: the job, the engine and the plan.
fn plan_key(bundle: &Bundle, renderer: &Renderer, state: &State, batch_size: u64) -> PlanKey {
    PlanKey {
        content_hash: bundle.content_hash(),
        engine_hash: checkpoint::engine_hash(),
        total_paths: renderer.total_paths(),
        batch_size,
        batches: state.plan.len() as u64,
        patches: state.patches as u64,
        frames: state.frames as u64,
    }
}

/// Restores the batches and the sum of the checkpoint at `path` into a fresh `state`; how many
/// batches it held.
fn resume(state: &State, key: &PlanKey, path: &Path) -> Result<usize, String> {
    let saved = checkpoint::read(path)?;
    if saved.key.engine_hash != key.engine_hash {
        return Err(format!(
            "{}: the checkpoint was written by another relight engine version, whose bits may differ: run without --resume or delete it",
            path.display()
        ));
    }
    if saved.key != *key {
        return Err(format!(
            "{}: the checkpoint is of another job or plan (scene, job, --paths, --seed, --method or --batch-size changed): run without --resume or delete it",
            path.display()
        ));
    }
    state.scheduler.lock().expect("lock").restore(&saved.done);
    eprintln!("relight: resuming: {} of {} batches already summed", saved.done.len(), state.plan.len());
    *state.sum.lock().expect("lock") = saved.sum;
    Ok(saved.done.len())
}

/// Binds the listening socket (port 0: any free port) and prints its address.
fn listen(address: SocketAddr) -> Result<(tokio::net::TcpListener, SocketAddr), String> {
    let std_listener = std::net::TcpListener::bind(address).map_err(|e| format!("cannot listen on {address}: {e}"))?;
    std_listener.set_nonblocking(true).map_err(|e| e.to_string())?;
    let bound = std_listener.local_addr().map_err(|e| e.to_string())?;
    let listener = tokio::net::TcpListener::from_std(std_listener).map_err(|e| e.to_string())?;
    eprintln!("relight: listening on {bound}");
    Ok((listener, bound))
}

type ServerTask = tokio::task::JoinHandle<Result<(), tonic::transport::Error>>;

/// Serves health (without a token) and the coordinator (with one) on `listener`, with TLS if
/// asked, until the returned sender is used or dropped.
async fn start_server(
    state: &Arc<State>,
    options: &Options,
    listener: tokio::net::TcpListener,
) -> Result<(ServerTask, tokio::sync::oneshot::Sender<()>), String> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<CoordinatorServer<Service>>().await;
    let mut builder = Server::builder()
        .timeout(Duration::from_secs(120))
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)))
        .concurrency_limit_per_connection(64);
    if let Some(files) = &options.tls {
        builder = builder.tls_config(tls_config(files)?).map_err(|e| format!("TLS: {e}"))?;
    }
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let router = builder.add_service(health_service).add_service(service::authenticated(state.clone(), &options.token));
    let server = tokio::spawn(router.serve_with_incoming_shutdown(
        tokio_stream::wrappers::TcpListenerStream::new(listener),
        async {
            let _ = stop_rx.await;
        },
    ));
    Ok((server, stop_tx))
}

/// Serves the Prometheus metrics and the live page (with the viewer of the output folder) if
/// an address is given.
async fn start_metrics(state: &Arc<State>, options: &Options) -> Result<Option<tokio::task::JoinHandle<()>>, String> {
    let Some(address) = options.metrics else { return Ok(None) };
    let listener =
        tokio::net::TcpListener::bind(address).await.map_err(|e| format!("cannot serve metrics on {address}: {e}"))?;
    let bound = listener.local_addr().map_err(|e| e.to_string())?;
    eprintln!("relight: metrics on http://{bound}/metrics");
    eprintln!("relight: live page on http://{bound}/live");
    let (out, token) = (options.out.clone(), options.token.clone());
    Ok(Some(tokio::spawn(super::live::serve(listener, state.clone(), out, token))))
}

/// Watches the run until every batch is summed or it fails: expires leases, shows progress,
/// checkpoints, and notices local workers that died.
async fn watch(
    state: &State,
    key: &PlanKey,
    options: &Options,
    bar: Option<&indicatif::ProgressBar>,
    children: &mut [std::process::Child],
) -> Result<(), String> {
    let start = Instant::now();
    let mut last_checkpoint = Instant::now();
    let mut checkpoint_gap = options.checkpoint_every;
    let resumed_paths = state.done_paths(&state.scheduler.lock().expect("lock"));
    loop {
        tokio::select! {
            _ = state.done.notified() => {}
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
        let now = state.now();
        let (counts, failure, done, done_paths, alive) = {
            let mut scheduler = state.scheduler.lock().expect("lock");
            scheduler.expire(now);
            let alive = scheduler.workers_alive(now, 3 * options.lease_millis);
            let failure = scheduler.failure().map(ToString::to_string);
            (scheduler.counts(), failure, scheduler.is_done(), state.done_paths(&scheduler), alive)
        };
        if let Some(bar) = bar {
            let rate = (done_paths - resumed_paths) as f64 / start.elapsed().as_secs_f64().max(1e-3);
            bar.set_position(done_paths);
            bar.set_message(format!(
                "batches {}/{} done, {} leased, {} failed (leases lost); {alive} workers alive; {rate:.0} paths/s",
                counts.done,
                state.plan.len(),
                counts.leased,
                counts.expired,
            ));
        }
        if let Some(why) = failure {
            return Err(why);
        }
        if done {
            return Ok(());
        }
        if last_checkpoint.elapsed() >= checkpoint_gap {
            let began = Instant::now();
            save_checkpoint(state, key, &options.checkpoint)?;
            // Writing holds the sum, so merges wait: space checkpoints at least ten times their
            // own duration apart, keeping them under a tenth of the run even for huge sums.
            checkpoint_gap = options.checkpoint_every.max(began.elapsed() * 10);
            last_checkpoint = Instant::now();
        }
        if let Some(status) = children.iter_mut().find_map(|c| c.try_wait().ok().flatten().filter(|s| !s.success())) {
            return Err(format!("a local worker failed ({status}); see its message above"));
        }
        if !children.is_empty() && children.iter_mut().all(|c| matches!(c.try_wait(), Ok(Some(_)))) {
            return Err("every local worker exited before the job was done".into());
        }
    }
}

/// Gives workers a moment to hear "done" and exit 0: local ones until they have exited (5 s at
/// most), others 1.5 s.
async fn let_workers_hear_done(children: &mut [std::process::Child]) {
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline && !children.iter_mut().all(|c| matches!(c.try_wait(), Ok(Some(_)))) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    if children.is_empty() {
        tokio::time::sleep(Duration::from_millis(1500)).await;
    }
}

/// The run's `cluster` section of `run.json`, from the service's meters.
fn fill_report(state: &State, options: &Options, report: &mut Report) {
    let meters = &state.meters;
    report.expired_leases = state.scheduler.lock().expect("lock").counts().expired;
    report.refused_results = meters.refused.load(Ordering::Relaxed);
    report.duplicate_results = meters.duplicates.load(Ordering::Relaxed);
    report.merge_seconds = meters.merge_nanos.load(Ordering::Relaxed) as f64 * 1e-9;
    report.received_bytes = meters.received_bytes.load(Ordering::Relaxed);
    report.merged_batches = meters.merged_batches.load(Ordering::Relaxed);
    let batches = report.merged_batches.max(1) as f64;
    report.bytes_per_batch = report.received_bytes as f64 / batches;
    report.merge_seconds_per_batch = report.merge_seconds / batches;
    report.local_workers = options.local_workers;
    if let Some((own, children)) = cpu_seconds() {
        report.coordinator_cpu_seconds = Some(own);
        report.local_workers_cpu_seconds = (options.local_workers > 0).then_some(children);
    }
}

/// Streams the sum to the checkpoint under the sum's lock, with no second copy of a sum that
/// may be gigabytes. Locks in the service's order (scheduler, then sum); the scheduler is
/// released before the write, and no batch can become done while the sum is held (a merge
/// needs it), so the list of done batches matches the sum written.
fn save_checkpoint(state: &State, key: &PlanKey, path: &Path) -> Result<(), String> {
    let scheduler = state.scheduler.lock().expect("lock");
    let sum = state.sum.lock().expect("lock");
    let done = scheduler.done_batches();
    drop(scheduler);
    checkpoint::write(path, key, &done, &sum)
}

/// Starts `relight-worker` processes next to this executable, pointed at `address`.
fn spawn_local_workers(options: &Options, address: SocketAddr) -> Result<Vec<std::process::Child>, String> {
    if options.local_workers == 0 {
        return Ok(Vec::new());
    }
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let worker = exe.with_file_name("relight-worker");
    if !worker.exists() {
        return Err(format!("{} not found: build it with `cargo build -p relight-worker`", worker.display()));
    }
    let token_file = std::env::temp_dir().join(format!("relight-local-token-{}", std::process::id()));
    write_private(&token_file, &options.token)?;
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads = options.worker_threads.unwrap_or((cores / options.local_workers).max(1));
    (0..options.local_workers)
        .map(|_| {
            std::process::Command::new(&worker)
                .args(["--coordinator", &format!("http://{address}"), "--threads", &threads.to_string(), "--quiet"])
                .arg("--token-file")
                .arg(&token_file)
                .stdin(std::process::Stdio::null())
                .spawn()
                .map_err(|e| format!("cannot start {}: {e}", worker.display()))
        })
        .collect()
}

fn write_private(path: &Path, text: &str) -> Result<(), String> {
    use std::io::Write;
    #[cfg(unix)]
    use std::os::unix::fs::OpenOptionsExt;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    options.mode(0o600);
    let mut file = options.open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    file.write_all(text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
}
