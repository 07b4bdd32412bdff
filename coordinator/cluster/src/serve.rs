//! `relight serve` (and `relight render --local-workers K`): run the coordinator — plan the
//! batches, serve them over gRPC with health, leases, checkpoints and progress — until every
//! batch is summed, writing each frame's outputs as soon as it is final (`FrameWriter`) and
//! freeing its sums, so the coordinator holds the frames not yet final only.

use super::checkpoint::{self, Checkpoint, Key, Plan};
use super::connections;
use super::local::LocalWorkers;
use super::scheduler::{Config, LookAhead, Scheduler};
use super::service::{self, Service, State};
use super::sum::Sum;
use relight_engine::budget::Memory;
use relight_engine::identity::Identity;
use relight_engine::plan::{self, PlanReport};
use relight_engine::rolling::RollingSum;
use relight_engine::{render, TraceStats};
use relight_engine::{Bundle, Job, Renderer};
use relight_output::{ClusterReport as Report, FrameWriter};
use relight_proto::convert;
use relight_proto::v1::coordinator_server::CoordinatorServer;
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
    /// Path ids per batch; `None`: the checkpoint's when resuming, else the pilot's choice.
    pub batch_size: Option<u64>,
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
    /// The output folder: frames are written there as they are final (and the live page's
    /// viewer reads it).
    pub out: PathBuf,
    /// The command that goes on from the checkpoint after a failure (this one with `--resume`).
    pub rerun: String,
    /// A connection without a request this long is closed (`connections.rs`).
    pub idle: Duration,
    /// Probation and audit rate (`verify.rs`).
    pub verification: super::verify::Settings,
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

/// Why a serve ended without its outputs: bad input (exit code 2: a checkpoint of another run,
/// or an impossible one), or anything else.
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

/// What a finished serve hands back: the counters of every batch, the cluster's report, the
/// plan it ran, and the PNG exposure (with a camera). The outputs are written by then.
pub struct Served {
    pub stats: TraceStats,
    pub report: Report,
    pub plan: PlanReport,
    pub png_exposure: Option<f32>,
}

/// Runs the coordinator to completion: every batch summed and every frame written to
/// `options.out` as soon as it was final.
pub fn run(bundle: &Bundle, job: &Job, renderer: &Renderer, options: &Options) -> Result<Served, ServeError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| format!("cannot start the network runtime: {e}"))?;
    runtime.block_on(run_async(bundle, job, renderer, options))
}

/// The batch size: given, kept by the checkpoint being resumed, or chosen from the pilot's
/// timing and the measured cost of a result here (`relight_engine::plan`).
fn choose_plan(renderer: &Renderer, options: &Options, saved: Option<&Checkpoint>) -> Result<PlanReport, String> {
    match (options.batch_size, saved) {
        (Some(size), _) => plan::given_plan(renderer, size, "given"),
        (None, Some(saved)) => plan::given_plan(renderer, saved.key.plan.batch_size.max(1), "resumed"),
        (None, None) => {
            let min_batches = options.verification.batches_for_probation(options.local_workers);
            Ok(plan::cluster_plan(renderer, min_batches, service::result_value_seconds))
        }
    }
}

/// Everything a run starts from: fresh, or as the checkpoint left it.
struct Start<'a> {
    plan: Vec<render::Batch>,
    key: Key,
    scheduler: Scheduler,
    sum: Sum,
    writer: FrameWriter<'a>,
    report: Report,
}

impl<'a> Start<'a> {
    fn new(
        bundle: &Bundle,
        job: &Job,
        renderer: &'a Renderer,
        options: &Options,
        plan_report: &PlanReport,
        saved: Option<Checkpoint>,
    ) -> Result<Start<'a>, ServeError> {
        let (patches, frames) = (renderer.rows(), renderer.frames());
        let total = renderer.total_paths();
        let plan = render::plan(total, plan_report.batch_size);
        let spans = render::spans(renderer, &plan);
        let key = Key {
            identity: Identity::of(bundle, job),
            plan: Plan {
                total_paths: total,
                batch_size: plan_report.batch_size,
                batches: plan.len() as u64,
                patches: patches as u64,
                frames: frames as u64,
            },
        };
        // A worker heartbeats a few times per lease: four leases of silence and no batch, it is gone.
        let config = Config {
            lease_millis: options.lease_millis,
            evict_after_millis: 4 * options.lease_millis,
            probation: options.verification.probation,
            // An audit no worker took within about two batches' trace: the coordinator traces it.
            audit_wait_millis: super::verify::audit_wait_millis(
                options.lease_millis,
                plan_report.batch_size as f64 * plan_report.pilot_path_seconds,
                threads_per_core(options),
            ),
            max_audits: options.verification.max_audits_among(plan.len(), options.local_workers),
            ..Config::default()
        };
        let look_ahead = LookAhead {
            spans: spans.clone(),
            frames_per_batch: plan_report.batch_size as f64 / job.paths as f64,
            batches_per_worker: BATCHES_PER_WORKER,
            cap_frames: held_frames_cap(renderer),
        };
        let mut scheduler = Scheduler::with_look_ahead(config, look_ahead);
        let mut report = Report { batches: plan.len(), ..Report::default() };
        let camera = job.camera.as_ref();
        let Some(saved) = saved else {
            let sum = Sum::new(RollingSum::new(patches, frames, spans), Vec::new());
            let writer = FrameWriter::create(&options.out, renderer, camera)?;
            return Ok(Start { plan, key, scheduler, sum, writer, report });
        };
        let path = &options.checkpoint;
        super::resume::check_same_run(path, &saved.key, &key).map_err(ServeError::BadInput)?;
        let (done, trust) = (saved.done.clone(), saved.trust.clone());
        let written = saved.held.first_held;
        let sum = super::resume::restore(saved, spans, renderer.most_weight_per_hit())
            .map_err(|why| ServeError::BadInput(format!("{}: {why}: delete it to start over", path.display())))?;
        // Audits reopen at the serve's start (its clock starts at 0).
        scheduler.restore_trusted(&done, &trust, 0);
        scheduler.set_frames_written(written);
        let writer = FrameWriter::resume(&options.out, renderer, camera, written).map_err(|e| {
            let path = path.display();
            ServeError::BadInput(format!(
                "{path}: says {written} frames were written, but {e}: restore them, or delete it to start over"
            ))
        })?;
        (report.resumed_batches, report.resumed_frames) = (done.len(), written);
        let caught = trust.identities.iter().filter(|i| i.caught.is_some()).count();
        eprintln!(
            "relight: resuming: {} of {} batches already summed, {written} of {frames} frames written; \
             {} open audits, {caught} caught keys still refused",
            done.len(),
            plan.len(),
            trust.audits.len()
        );
        Ok(Start { plan, key, scheduler, sum, writer, report })
    }
}

/// Batches a worker holds at once, for the look-ahead: its pipeline's two for tracing (the one
/// tracing and one leased ahead, `relight-worker --max-batches 2`) and one uploading.
const BATCHES_PER_WORKER: usize = 3;

/// The most frames the sum may hold: a quarter of the memory available, but at least one batch's
/// span (the scheduler needs no more to go on); shared with the ledger while it runs
/// (`Scheduler::set_ledger_share`).
fn held_frames_cap(renderer: &Renderer) -> usize {
    let frame_bytes = (renderer.rows() as u64 * 24).max(1);
    (Memory::available().bytes / 4 / frame_bytes) as usize
}

/// Why a serve stopped before its end.
enum Stop {
    /// The job failed (a batch lost too often, the workers gone): checkpoint and say so.
    Job(String),
    /// Writing the outputs failed: the last checkpoint (consistent with the files) is kept.
    Output(String),
}

/// The checkpoint at `options.checkpoint` when resuming and one is there (its bytes intact;
/// whether it is this run's, and possible, is checked once the plan is known: `resume.rs`).
fn saved_checkpoint(options: &Options, renderer: &Renderer) -> Result<Option<Checkpoint>, ServeError> {
    let path = &options.checkpoint;
    if !options.resume {
        return Ok(None);
    }
    if !path.exists() {
        eprintln!("relight: no checkpoint at {}: starting from the first batch", path.display());
        return Ok(None);
    }
    let (rows, frames) = (renderer.rows() as u64, renderer.frames() as u64);
    checkpoint::read(path, rows, frames).map(Some).map_err(ServeError::BadInput)
}

async fn run_async(bundle: &Bundle, job: &Job, renderer: &Renderer, options: &Options) -> Result<Served, ServeError> {
    let saved = saved_checkpoint(options, renderer)?;
    let plan_report = choose_plan(renderer, options, saved.as_ref())?;
    let Start { plan, key, scheduler, sum, mut writer, mut report } =
        Start::new(bundle, job, renderer, options, &plan_report, saved)?;
    // What auto chose: after the resume check, whose refusal is one line.
    renderer.choices_described().iter().for_each(|line| eprintln!("{line}"));
    let total = renderer.total_paths();
    let bar = progress_bar(total, options.quiet);
    let log = log_to(&bar);
    let spans = render::spans(renderer, &plan);
    let reply = convert::job_reply(bundle, job, plan_report.batch_size, total);
    let mut state = State::new(scheduler, sum, plan, spans, reply, log);
    state.verbose = !options.quiet;
    state.frames_written.store(writer.frames_written() as u64, Ordering::Relaxed);
    state.weight_per_hit = renderer.most_weight_per_hit();
    state.verification = options.verification;
    let state = Arc::new(state);

    let (address, stop, server) = start_server(&state, options).await?;
    let metrics = serve_metrics(&state, options).await?;
    let mut children =
        LocalWorkers::spawn(options.local_workers, options.worker_threads, &options.token, address, &options.out)?;
    let start = Instant::now();
    report.startup_cpu_seconds = relight_engine::cpu::process_seconds();
    let outcome = serve_until_done(&state, renderer, &key, options, &mut writer, &mut children, bar.as_ref()).await;
    report.trace_seconds = start.elapsed().as_secs_f64();
    if outcome.is_ok() {
        let_workers_hear_done(&mut children).await;
    }
    drop(children);
    let _ = stop.send(());
    let _ = server.await;
    if let Some(task) = metrics {
        task.abort();
    }
    if let Some(bar) = &bar {
        bar.finish();
    }
    match outcome {
        Ok(()) => {}
        Err(Stop::Job(why)) => {
            save_checkpoint(&state, &key, &options.checkpoint, &mut writer)?;
            return Err(ServeError::Failed(format!(
                "{why} (the {} summed batches and {} frames written are kept in {}; to go on from them, run: {})",
                state.sum.lock().expect("lock").merged.len(),
                writer.frames_written(),
                options.checkpoint.display(),
                options.rerun
            )));
        }
        Err(Stop::Output(why)) => {
            return Err(ServeError::Failed(format!(
                "{why} (the last checkpoint, {}, is kept; to go on from it, run: {})",
                options.checkpoint.display(),
                options.rerun
            )))
        }
    }
    let finishing = Instant::now();
    let png_exposure = writer.finish()?;
    report.output_seconds = finishing.elapsed().as_secs_f64();
    fill_report(&mut report, &state, options);
    let stats = state.sum.lock().expect("lock").rolling.stats();
    Ok(Served { stats, report, plan: plan_report, png_exposure })
}

/// Prometheus metrics and the live page on the opt-in address.
async fn serve_metrics(state: &Arc<State>, options: &Options) -> Result<Option<tokio::task::JoinHandle<()>>, String> {
    let Some(addr) = options.metrics else { return Ok(None) };
    let listener =
        tokio::net::TcpListener::bind(addr).await.map_err(|e| format!("cannot serve metrics on {addr}: {e}"))?;
    let bound = listener.local_addr().map_err(|e| e.to_string())?;
    eprintln!("relight: metrics on http://{bound}/metrics");
    eprintln!("relight: live page on http://{bound}/live");
    Ok(Some(tokio::spawn(super::live::serve(listener, state.clone(), options.out.clone(), options.token.clone()))))
}

/// The serve loop: wakes when a merge makes frames final (or every 200 ms), expires leases,
/// shows progress, writes the final frames, checkpoints, and watches local workers, until every
/// batch is summed (and every frame written) or the job cannot go on.
async fn serve_until_done(
    state: &State,
    renderer: &Renderer,
    key: &Key,
    options: &Options,
    writer: &mut FrameWriter<'_>,
    children: &mut LocalWorkers,
    bar: Option<&indicatif::ProgressBar>,
) -> Result<(), Stop> {
    let start = Instant::now();
    let mut last_checkpoint = Instant::now();
    let mut checkpoint_gap = options.checkpoint_every;
    let resumed_paths = state.done_paths(&state.scheduler.lock().expect("lock"));
    loop {
        tokio::select! {
            _ = state.done.notified() => {}
            _ = state.finals.notified() => {}
            _ = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
        let now = state.now();
        let (counts, failure, done_paths, alive) = {
            let mut scheduler = state.scheduler.lock().expect("lock");
            scheduler.expire(now);
            let alive = scheduler.workers_alive(now, 3 * options.lease_millis);
            (scheduler.counts(), scheduler.failure().map(ToString::to_string), state.done_paths(&scheduler), alive)
        };
        // Disputes and audits no other identity can take: the coordinator traces them itself.
        tokio::task::block_in_place(|| super::verify::audit_one(state, renderer));
        // The ledger shares the look-ahead's memory (docs/reliability.md, "Cost").
        let (ledger, held) = {
            let sum = state.sum.lock().expect("lock");
            (sum.ledger.bytes(), sum.rolling.held_frames() * renderer.rows() * 24)
        };
        state.scheduler.lock().expect("lock").set_ledger_share(ledger, held);
        // Done when every batch is in the sum (the scheduler says a batch is done at its
        // verdict, a moment before its merge) and no audit is open.
        let done = state.all_merged();
        if let Some(bar) = bar {
            let rate = (done_paths - resumed_paths) as f64 / start.elapsed().as_secs_f64().max(1e-3);
            bar.set_position(done_paths);
            bar.set_message(format!(
                "batches {}/{} done, {} leased, {} failed (leases lost); {alive} workers alive; {rate:.0} paths/s; {} frames written",
                counts.done,
                state.plan.len(),
                counts.leased,
                counts.expired,
                writer.frames_written()
            ));
        }
        if let Some(why) = failure {
            return Err(Stop::Job(why));
        }
        // Every batch merged before `done` was read, so its frames are all written here.
        write_final_frames(state, writer).map_err(Stop::Output)?;
        if done {
            // Every batch is in: a checkpoint of them all first, so that a coordinator killed
            // while it finishes the outputs (its workers already told the job is done and gone)
            // resumes to the outputs at once, with no worker (the fault matrix found one that
            // waited for workers forever).
            save_checkpoint(state, key, &options.checkpoint, writer).map_err(Stop::Output)?;
            return Ok(());
        }
        if last_checkpoint.elapsed() >= checkpoint_gap {
            let began = Instant::now();
            save_checkpoint(state, key, &options.checkpoint, writer).map_err(Stop::Output)?;
            // Writing holds the sum, so merges wait: space checkpoints at least ten times their
            // own duration apart, keeping them under a tenth of the run even for huge sums.
            checkpoint_gap = options.checkpoint_every.max(began.elapsed() * 10);
            last_checkpoint = Instant::now();
        }
        if let Some(status) = children.failed() {
            return Err(Stop::Job(format!("a local worker failed ({status}); see its message above")));
        }
        // Workers exit once told the job is done, which may be after `done` was read above: a
        // worker's last submit returns after its merge, so once all exited the sum is complete
        // unless the job really was left unfinished.
        if !children.is_empty() && children.all_exited() && !state.all_merged() {
            return Err(Stop::Job("every local worker exited before the job was done".into()));
        }
    }
}

/// Tracing threads per core of this machine: local workers share it (a remote worker's own
/// machine is unknown here: 1).
fn threads_per_core(options: &Options) -> f64 {
    let cores = relight_engine::budget::cores().max(1);
    let threads = options.worker_threads.unwrap_or((cores / options.local_workers.max(1)).max(1));
    (options.local_workers * threads) as f64 / cores as f64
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

/// What was verified and what trusted (`run.json`'s `cluster.verification`).
fn verification_report(state: &State, options: &Options) -> relight_output::VerificationReport {
    let (counts, max_audits) = {
        let scheduler = state.scheduler.lock().expect("lock");
        (scheduler.counts(), scheduler.config().max_audits)
    };
    let checked = counts.audits_confirmed + counts.audits_by_coordinator;
    let settings = options.verification;
    relight_output::VerificationReport {
        probation: settings.probation,
        audit_rate: settings.audit_rate,
        max_audits,
        audits: counts.audits_opened,
        confirmed_by_workers: counts.audits_confirmed,
        traced_by_coordinator: counts.audits_by_coordinator,
        disputes: counts.disputes,
        caught_identities: counts.caught as u64,
        revoked_batches: counts.revoked_batches,
        revoked_partly_written: state.meters.revoked_partly_written.load(std::sync::atomic::Ordering::Relaxed),
        // The counters and every batch's author survive a resume (checkpoint format 06): resumed
        // batches are checked or unchecked as before the restart, none trusted for being resumed.
        unchecked_results: state.plan.len() as u64 - checked.min(state.plan.len() as u64),
        resumed_batches_trusted: 0,
    }
}

/// A stopped server's outcome.
type Serving = tokio::task::JoinHandle<Result<(), tonic::transport::Error>>;

/// Binds `options.listen` and serves health (without a token) and the coordinator (with one) on
/// it (TLS if given, idle connections closed); warns once if the token would cross a network in
/// clear. Returns the address, the switch that stops it, and the server's task.
async fn start_server(
    state: &Arc<State>,
    options: &Options,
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
    let router = builder.add_service(health).add_service(service::authenticated(state.clone(), &options.token));
    let server = tokio::spawn(router.serve_with_incoming_shutdown(
        connections::incoming(listener, connections::Timeouts::new(options.idle), |line| eprintln!("relight: {line}")),
        async {
            let _ = stop_rx.await;
        },
    ));
    Ok((address, stop_tx, server))
}

/// Gives workers a moment to hear "done" and exit 0: local ones until they have exited (5 s at
/// most), others 1.5 s.
async fn let_workers_hear_done(children: &mut LocalWorkers) {
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline && !children.all_exited() {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    if children.is_empty() {
        tokio::time::sleep(Duration::from_millis(1500)).await;
    }
}

/// The counters a finished serve reports.
fn fill_report(report: &mut Report, state: &State, options: &Options) {
    let meters = &state.meters;
    report.expired_leases = state.scheduler.lock().expect("lock").counts().expired;
    report.refused_results = meters.refused.load(Ordering::Relaxed);
    report.duplicate_results = meters.duplicates.load(Ordering::Relaxed);
    report.merge_seconds = meters.merge_nanos.load(Ordering::Relaxed) as f64 * 1e-9;
    report.results_cpu_seconds = meters.results_cpu_nanos.load(Ordering::Relaxed) as f64 * 1e-9;
    report.audit_cpu_seconds = meters.audit_cpu_nanos.load(Ordering::Relaxed) as f64 * 1e-9;
    report.received_bytes = meters.received_bytes.load(Ordering::Relaxed);
    report.resent_bytes = report.received_bytes.saturating_sub(meters.merged_bytes.load(Ordering::Relaxed));
    report.merged_batches = meters.merged_batches.load(Ordering::Relaxed);
    let batches = report.merged_batches.max(1) as f64;
    report.bytes_per_batch = report.received_bytes as f64 / batches;
    report.merge_seconds_per_batch = report.merge_seconds / batches;
    report.local_workers = options.local_workers;
    report.peak_frames_held = state.sum.lock().expect("lock").rolling.peak_held_frames();
    report.verification = verification_report(state, options);
    if let Some((own, children)) = cpu_seconds() {
        report.coordinator_cpu_seconds = Some(own);
        report.local_workers_cpu_seconds = (options.local_workers > 0).then_some(children);
    }
}

/// Takes the frames that became final out of the sum (briefly holding its lock) and writes them
/// (without it, so merges go on); then lets the scheduler lease further ahead.
fn write_final_frames(state: &State, writer: &mut FrameWriter) -> Result<(), String> {
    // Frames reached by a batch under audit stay in the sum: its result may be taken back out.
    let limit = state.scheduler.lock().expect("lock").frames_final().unwrap_or(usize::MAX);
    let finals = state.sum.lock().expect("lock").take_final_frames(limit);
    if finals.is_empty() {
        return Ok(());
    }
    tokio::task::block_in_place(|| writer.write(&finals))?;
    let written = writer.frames_written();
    state.frames_written.store(written as u64, Ordering::Relaxed);
    state.scheduler.lock().expect("lock").set_frames_written(written);
    Ok(())
}

/// Streams the held frames' sums to the checkpoint under the sum's lock alone, with no second
/// copy of a sum that may be gigabytes, after making the frames written durable: the list of
/// batches written is the sum's own, so it matches the values written, and the scheduler (leases,
/// heartbeats, verdicts) never waits for the disk; merges wait for it. Frames taken from the sum
/// are written before this runs (the serve loop does both), so the frames the checkpoint calls
/// final are those in `radiosity.npy`. Off the runtime's thread (`block_in_place`).
fn save_checkpoint(state: &State, key: &Key, path: &Path, writer: &mut FrameWriter) -> Result<(), String> {
    tokio::task::block_in_place(|| {
        writer.sync()?;
        // Both locks, in order (as `verify::audit_one`), for one moment: the verification's state
        // and the sum's batches and ledger agree; then the sum's alone while the bytes go out.
        let scheduler = state.scheduler.lock().expect("lock");
        let sum = state.sum.lock().expect("lock");
        let mut trust = scheduler.trust();
        drop(scheduler);
        assert_eq!(sum.rolling.first_held(), writer.frames_written(), "every frame taken from the sum is written");
        let done = sum.done_batches(&state.plan);
        // A verdict given and its merge not yet made: that batch is not in the checkpoint.
        trust.keep_audits_of(&done);
        let parts = checkpoint::Parts { done: &done, trust: &trust, ledger: sum.ledger.entries() };
        checkpoint::write(path, key, &parts, &sum.rolling)
    })
}
