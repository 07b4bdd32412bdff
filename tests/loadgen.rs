//! Load generator: how many worker threads one coordinator core keeps busy.
//!
//! Starts `relight serve` on a job, traces a few of its batches for real on one thread (the
//! worker's own `prepare`, `trace_range` and `chunks`: the recorded results are real results, and
//! their trace time is one worker thread's rate), then replays them from many simulated workers
//! over loopback for a fixed time: each registers, leases one batch at a time and submits a
//! result of the leased batch's shape for it. Batches of a windowed (or classical) plan cover
//! different spans of frames, and the coordinator accepts a result only of its batch's span: the
//! replayed result of a span of F frames is a traced result's values over its first F frames
//! (traced: the first batch, and the plan's first batch of the widest span), so every value is a
//! real trace's and the coordinator runs all its checks and accepts it. The coordinator's CPU
//! time comes from `/proc/<pid>/stat`.
//!
//!     loadgen JOB [--paths N] [--batch-size B] [--record K] [--workers W1,W2,..] [--seconds D]
//!
//! Prints one JSON object per worker count (measured in turn against the same coordinator, after
//! one recording): results and path ids per coordinator CPU-second, one worker thread's paths/s,
//! and their ratio, the worker threads one coordinator core keeps busy; the results the
//! coordinator refused (and the first refusal). Bounded: at most `MAX_WORKERS` connections at a
//! time, each count for `--seconds` (at most `MAX_SECONDS`), then it stops the coordinator and
//! exits. Give `--paths` large enough that the job outlasts the measurements.

use relight_engine::{render, Partial};
use relight_proto::v1::coordinator_client::CoordinatorClient;
use relight_proto::v1::{GetJobRequest, LeaseRequest, RegisterRequest, ResultChunk};
use relight_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use relight_tests::binary;
use serde_json::Value;
use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

/// Paths per position by default: 1.2e11 path ids on a 30-frame job, about 20,000 batches of
/// the default plan (about 6 M path ids on the paper room), so that the job outlasts the
/// measurements (at 20 M, its 97 batches were all merged within the warm-up).
const DEFAULT_PATHS: u64 = 4_000_000_000;
/// Most simulated workers (each one connection).
const MAX_WORKERS: usize = 300;
/// Longest measurement.
const MAX_SECONDS: f64 = 120.0;
/// Results replayed before the measurement starts (connections and the sum's pages warm).
const WARM_UP: Duration = Duration::from_secs(2);
const TOKEN: &str = "loadgen-token-0123456789abcdef";

struct Options {
    job: PathBuf,
    paths: u64,
    batch_size: Option<u64>,
    record: usize,
    /// Simulated worker counts, one measurement each, in turn against the same coordinator.
    workers: Vec<usize>,
    seconds: f64,
}

fn options() -> Result<Options, String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let job = args.first().filter(|a| !a.starts_with("--")).ok_or("usage: loadgen JOB [--paths N] ...")?;
    let mut o = Options {
        job: job.into(),
        paths: DEFAULT_PATHS,
        batch_size: None,
        record: 1,
        workers: vec![64],
        seconds: 15.0,
    };
    for pair in args[1..].chunks(2) {
        let value = pair.get(1).ok_or(format!("{}: give a value", pair[0]))?;
        let number = || value.parse::<f64>().map_err(|e| format!("{} {value}: {e}", pair[0]));
        match pair[0].as_str() {
            "--paths" => o.paths = number()? as u64,
            "--batch-size" => o.batch_size = Some(number()? as u64),
            "--record" => o.record = (number()? as usize).max(1),
            "--workers" => o.workers = worker_counts(value)?,
            "--seconds" => o.seconds = number()?.clamp(1.0, MAX_SECONDS),
            other => return Err(format!("{other}: unknown option")),
        }
    }
    Ok(o)
}

/// `--workers 4,16,64`: each count from 1 to `MAX_WORKERS`.
fn worker_counts(value: &str) -> Result<Vec<usize>, String> {
    let count = |text: &str| match text.trim().parse::<usize>() {
        Ok(n) if (1..=MAX_WORKERS).contains(&n) => Ok(n),
        _ => Err(format!("--workers {value}: give counts from 1 to {MAX_WORKERS}, separated by commas")),
    };
    value.split(',').map(count).collect()
}

/// The `relight serve` process under load.
struct Serve {
    child: Child,
    url: String,
    dir: PathBuf,
}

impl Serve {
    fn start(o: &Options, dir: &Path) -> Serve {
        std::fs::create_dir_all(dir).expect("a scratch folder");
        std::fs::write(dir.join("token"), TOKEN).expect("the token file");
        let mut command = Command::new(binary("relight"));
        command.arg("serve").arg(&o.job).args(["--quiet", "--paths", &o.paths.to_string(), "--listen", "127.0.0.1:0"]);
        // Leases outlast the run: nothing is re-leased or speculated, every result is a first one.
        command.args(["--lease-seconds", "3600", "--checkpoint-seconds", "3600", "--token-file"]);
        command.arg(dir.join("token"));
        // No verification: a replayed result is the recorded batch's, not the leased one's, so an
        // audit would find every one of them wrong (and trace its batch on the coordinator). This
        // measures the results' path; audits are verification's cost (docs/reliability.md).
        command.args(["--probation", "0", "--audit-rate", "0", "--audit-budget", "0"]);
        command.arg("--out").arg(dir.join("out"));
        if let Some(b) = o.batch_size {
            command.args(["--batch-size", &b.to_string()]);
        }
        let mut child = command.stderr(Stdio::piped()).spawn().expect("start relight serve");
        let stderr = BufReader::new(child.stderr.take().expect("piped"));
        let mut lines = stderr.lines().map_while(Result::ok);
        let address = lines.find_map(|l| l.strip_prefix("relight: listening on ").map(str::to_string));
        std::thread::spawn(move || lines.for_each(|l| eprintln!("serve: {l}")));
        Serve { child, url: format!("http://{}", address.expect("relight serve listens")), dir: dir.to_path_buf() }
    }

    /// The coordinator's CPU seconds so far (user + system).
    fn cpu_seconds(&self) -> f64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).expect("/proc/<pid>/stat");
        let fields: Vec<&str> = stat.rsplit(')').next().expect("stat fields").split_whitespace().collect();
        let ticks: f64 = fields[11].parse::<f64>().expect("utime") + fields[12].parse::<f64>().expect("stime");
        ticks / 100.0 // USER_HZ
    }
}

impl Drop for Serve {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

type Client =
    CoordinatorClient<InterceptedService<Channel, fn(tonic::Request<()>) -> tonic::Result<tonic::Request<()>>>>;

fn bearer(mut request: tonic::Request<()>) -> tonic::Result<tonic::Request<()>> {
    request.metadata_mut().insert("authorization", format!("Bearer {TOKEN}").parse().expect("ASCII"));
    Ok(request)
}

async fn connect(url: &str) -> Client {
    let channel = tonic::transport::Endpoint::from_shared(url.to_string()).expect("a URL").connect().await;
    let interceptor: fn(tonic::Request<()>) -> tonic::Result<tonic::Request<()>> = bearer;
    CoordinatorClient::with_interceptor(channel.expect("the coordinator answers"), interceptor)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

async fn register(client: &mut Client) -> u64 {
    let request = RegisterRequest {
        protocol_version: PROTOCOL_VERSION,
        engine_version: relight_engine::ENGINE_VERSION.into(),
        name: "loadgen".into(),
        threads: 1,
        worker_key: vec![],
    };
    client.register(request).await.expect("registered").into_inner().worker_id
}

/// A leased batch, if any: (id, first path id, end).
async fn lease_one(client: &mut Client, worker: u64) -> tonic::Result<Option<(u64, u64, u64)>> {
    let request = LeaseRequest { worker_id: worker, max_batches: 1, working_on: vec![] };
    let reply = client.lease(request).await?.into_inner();
    Ok(reply.batches.first().map(|b| (b.id, b.start, b.end)))
}

/// Real results of the job's batches, and the plan, so that a simulated worker can answer a lease
/// with a result of the leased batch's shape (its path count and frame span).
struct Replay {
    /// Traced results: the first batches, leased and submitted for real, and the plan's first
    /// batch of the widest span (every other span is at most as long).
    traced: Vec<Partial>,
    /// Per batch of the plan, its path ids and span, as the coordinator computes them.
    plan: Vec<(std::ops::Range<u64>, (usize, usize))>,
    /// The encoded results made so far, per shape (path ids, first frame, frames).
    encoded: Mutex<HashMap<(u64, usize, usize), Arc<Vec<ResultChunk>>>>,
}

impl Replay {
    /// The encoded result for `batch`: a traced result of its path count, its values over the
    /// first frames of the batch's span (each frame's values a real trace's, the shape the
    /// coordinator checks for), or `None` if no traced batch has its path count (the plan's short
    /// last one).
    fn result_for(&self, batch: u64, start: u64, end: u64) -> Option<Arc<Vec<ResultChunk>>> {
        let (range, (first, frames)) = self.plan.get(batch as usize)?;
        assert_eq!(*range, start..end, "the coordinator leased batch {batch} as its plan has it");
        let key = (end - start, *first, *frames);
        let mut encoded = self.encoded.lock().expect("not poisoned");
        if let Some(chunks) = encoded.get(&key) {
            return Some(chunks.clone());
        }
        let source = self.traced.iter().find(|p| p.stats.paths == key.0 && p.frames >= key.2)?;
        let chunks = Arc::new(relight_proto::convert::chunks(0, 0, &frames_of(source, key.1, key.2)));
        encoded.insert(key, chunks.clone());
        Some(chunks)
    }
}

/// `source`'s values over its first `frames` frames, as the span `first .. first + frames`.
fn frames_of(source: &Partial, first: usize, frames: usize) -> Partial {
    let mut partial = Partial::zeroed_span(source.patches, first, frames);
    for (row, to) in partial.values.chunks_exact_mut(frames * 3).enumerate() {
        to.copy_from_slice(&source.values[row * source.frames * 3..][..frames * 3]);
    }
    partial.stats = source.stats.clone();
    partial
}

/// Leases, traces on one thread and submits `count` batches for real, and traces the plan's first
/// batch of the widest span if none of them has it; returns the replay and one thread's paths/s
/// over the traced batches.
async fn record(url: &str, count: usize) -> (Replay, f64, u64) {
    let mut client = connect(url).await;
    let worker = register(&mut client).await;
    let job = client.get_job(GetJobRequest { worker_id: worker }).await.expect("the job").into_inner();
    let prepared = relight_worker::client::prepare(&job, 1).unwrap_or_else(|f| panic!("{}", f.message));
    let renderer = &prepared.renderer;
    let batches = render::plan(renderer.total_paths(), job.batch_size);
    let plan: Vec<_> = batches.iter().cloned().zip(render::spans(renderer, &batches)).collect();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("one thread");
    let (mut traced, mut paths, mut seconds) = (Vec::new(), 0, 0.0);
    let mut trace = |range: std::ops::Range<u64>| {
        let began = Instant::now();
        let partial = pool.install(|| renderer.trace_range(range.clone(), None));
        seconds += began.elapsed().as_secs_f64();
        paths += range.end - range.start;
        partial
    };
    while traced.len() < count {
        let request = LeaseRequest { worker_id: worker, max_batches: 1, working_on: vec![] };
        let batch = client.lease(request).await.expect("a lease").into_inner().batches.pop().expect("a batch");
        let partial = trace(batch.start..batch.end);
        let chunks = relight_proto::convert::chunks(worker, batch.id, &partial);
        client.submit(tokio_stream::iter(chunks)).await.expect("a real result is accepted");
        traced.push(partial);
    }
    let full = |(range, _): &&(std::ops::Range<u64>, (usize, usize))| range.end - range.start == job.batch_size;
    let widest = plan.iter().filter(full).max_by_key(|(_, span)| (span.1, std::cmp::Reverse(span.0)));
    if let Some((range, (_, frames))) = widest.filter(|(_, (_, f))| traced.iter().all(|p| p.frames < *f)) {
        let partial = trace(range.clone());
        assert_eq!(partial.frames, *frames, "the plan's span is the traced one's");
        traced.push(partial);
    }
    let replay = Replay { traced, plan, encoded: Mutex::new(HashMap::new()) };
    (replay, paths as f64 / seconds, job.batch_size)
}

#[derive(Default)]
struct Tally {
    results: AtomicU64,
    paths: AtomicU64,
    bytes: AtomicU64,
    /// Results the coordinator refused (the first refusal's message kept), and leases no traced
    /// result fits.
    refused: AtomicU64,
    first_refusal: Mutex<Option<String>>,
    unserved: AtomicU64,
    empty_leases: AtomicU64,
}

/// One simulated worker: leases a batch, submits the replayed result of its shape, until `stop`
/// (after a submit: it holds no batch when it ends).
async fn simulated_worker(url: String, replay: Arc<Replay>, tally: Arc<Tally>, stop: Arc<AtomicBool>) {
    let mut client = connect(&url).await;
    let worker = register(&mut client).await;
    while !stop.load(Ordering::Relaxed) {
        let Ok(leased) = lease_one(&mut client, worker).await else { return };
        let Some((batch, start, end)) = leased else {
            // No batch: the job ran out (or the look-ahead waits for frames to be written).
            tally.empty_leases.fetch_add(1, Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let Some(recorded) = replay.result_for(batch, start, end) else {
            // The plan's short last batch: this worker ends holding it (a job outlasts the run).
            tally.unserved.fetch_add(1, Ordering::Relaxed);
            return;
        };
        let chunks: Vec<ResultChunk> =
            recorded.iter().map(|c| ResultChunk { worker_id: worker, batch_id: batch, ..c.clone() }).collect();
        let bytes: usize = chunks.iter().map(prost::Message::encoded_len).sum();
        match client.submit(tokio_stream::iter(chunks)).await {
            Ok(_) => {
                tally.results.fetch_add(1, Ordering::Relaxed);
                tally.paths.fetch_add(end - start, Ordering::Relaxed);
                tally.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
            }
            Err(status) => {
                tally.refused.fetch_add(1, Ordering::Relaxed);
                tally.first_refusal.lock().expect("not poisoned").get_or_insert_with(|| status.message().to_string());
            }
        }
    }
}

/// One measurement: `workers` simulated workers against the running coordinator, warmed up,
/// then `seconds` measured; its JSON object.
fn phase(
    runtime: &tokio::runtime::Runtime,
    serve: &Serve,
    replay: &Arc<Replay>,
    workers: usize,
    seconds: f64,
) -> Value {
    let (tally, stop) = (Arc::new(Tally::default()), Arc::new(AtomicBool::new(false)));
    let tasks: Vec<_> = (0..workers)
        .map(|_| runtime.spawn(simulated_worker(serve.url.clone(), replay.clone(), tally.clone(), stop.clone())))
        .collect();
    std::thread::sleep(WARM_UP);
    eprintln!("loadgen: measuring {workers} workers for {seconds} s"); // a profiler starts here
    let snapshot = |t: &Tally| [&t.results, &t.paths, &t.bytes].map(|c| c.load(Ordering::Relaxed) as f64);
    let (cpu0, counts0, began) = (serve.cpu_seconds(), snapshot(&tally), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let (cpu1, counts1, wall) = (serve.cpu_seconds(), snapshot(&tally), began.elapsed().as_secs_f64());
    stop.store(true, Ordering::Relaxed);
    // Each ends after its submit in flight: the next phase finds no batch held.
    runtime.block_on(async {
        for task in tasks {
            let _ = tokio::time::timeout(Duration::from_secs(30), task).await;
        }
    });
    let cpu = (cpu1 - cpu0).max(0.01);
    let [results, paths, bytes] = [0, 1, 2].map(|i| counts1[i] - counts0[i]);
    serde_json::json!({
        "workers": workers, "seconds": wall,
        "results": results, "results_per_second": results / wall,
        "coordinator_cpu_seconds": cpu, "coordinator_cores_busy": cpu / wall,
        "results_per_coordinator_cpu_second": results / cpu,
        "path_ids_per_coordinator_cpu_second": paths / cpu,
        "bytes_per_result": bytes / results.max(1.0),
        "refused": tally.refused.load(Ordering::Relaxed),
        "first_refusal": *tally.first_refusal.lock().expect("not poisoned"),
        "unserved": tally.unserved.load(Ordering::Relaxed),
        "empty_leases": tally.empty_leases.load(Ordering::Relaxed),
    })
}

fn main() {
    let o = options().unwrap_or_else(|e| {
        eprintln!("loadgen: {e}");
        std::process::exit(2)
    });
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let serve = Serve::start(&o, &relight_tests::scratch_root().join("loadgen"));
    let (replay, thread_rate, batch_size) = runtime.block_on(record(&serve.url, o.record));
    let shapes = replay_shapes(&replay);
    let replay = Arc::new(replay);
    for &workers in &o.workers {
        let mut load = phase(&runtime, &serve, &replay, workers, o.seconds);
        if load["empty_leases"].as_u64() > Some(0) || load["unserved"].as_u64() > Some(0) {
            eprintln!(
                "loadgen: {workers} workers found no batch to lease at times: the job ran out; give a larger --paths"
            );
        }
        let per_core = load["path_ids_per_coordinator_cpu_second"].as_f64().expect("a number");
        load["batch_size"] = batch_size.into();
        load["worker_thread_paths_per_second"] = thread_rate.into();
        load["worker_threads_per_coordinator_core"] = (per_core / thread_rate).into();
        load["traced_spans"] = shapes.clone().into();
        println!("{load}");
    }
    drop(serve); // stops the coordinator
}

/// The frame counts of the traced results (what the replayed results' spans are cut from).
fn replay_shapes(replay: &Replay) -> Vec<usize> {
    replay.traced.iter().map(|p| p.frames).collect()
}
