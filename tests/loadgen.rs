//! Load generator: how many worker threads one coordinator core keeps busy.
//!
//! Starts `relight serve` on a job, traces a few of its batches for real on one thread (the
//! worker's own `prepare`, `trace_range` and `chunks`: the recorded results are real results, and
//! their trace time is one worker thread's rate), then replays them from many simulated workers
//! over loopback for a fixed time: each registers, leases one batch at a time and submits the
//! recorded result of the same shape and path count for it (every batch of a full-reuse job
//! covers every frame, so the coordinator runs all its checks and accepts them). The
//! coordinator's CPU time comes from `/proc/<pid>/stat`.
//!
//!     loadgen JOB [--paths N] [--batch-size B] [--record K] [--workers W] [--seconds D]
//!
//! Prints one JSON object: results and path ids per coordinator CPU-second, one worker thread's
//! paths/s, and their ratio, the worker threads one coordinator core keeps busy. Bounded: at
//! most `MAX_WORKERS` connections, for `--seconds` (at most `MAX_SECONDS`), then it stops the
//! coordinator and exits.

use relight_proto::v1::coordinator_client::CoordinatorClient;
use relight_proto::v1::{GetJobRequest, LeaseRequest, RegisterRequest, ResultChunk};
use relight_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use relight_tests::binary;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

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
    workers: usize,
    seconds: f64,
}

fn options() -> Result<Options, String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let job = args.first().filter(|a| !a.starts_with("--")).ok_or("usage: loadgen JOB [--paths N] ...")?;
    let mut o = Options { job: job.into(), paths: 20_000_000, batch_size: None, record: 4, workers: 64, seconds: 15.0 };
    for pair in args[1..].chunks(2) {
        let value = pair.get(1).ok_or(format!("{}: give a value", pair[0]))?;
        let number = || value.parse::<f64>().map_err(|e| format!("{} {value}: {e}", pair[0]));
        match pair[0].as_str() {
            "--paths" => o.paths = number()? as u64,
            "--batch-size" => o.batch_size = Some(number()? as u64),
            "--record" => o.record = (number()? as usize).max(1),
            "--workers" => o.workers = (number()? as usize).clamp(1, MAX_WORKERS),
            "--seconds" => o.seconds = number()?.clamp(1.0, MAX_SECONDS),
            other => return Err(format!("{other}: unknown option")),
        }
    }
    Ok(o)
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

/// A leased batch, if any: (id, path ids).
async fn lease_one(client: &mut Client, worker: u64) -> tonic::Result<Option<(u64, u64)>> {
    let request = LeaseRequest { worker_id: worker, max_batches: 1, working_on: vec![] };
    let reply = client.lease(request).await?.into_inner();
    Ok(reply.batches.first().map(|b| (b.id, b.end - b.start)))
}

/// A real result, as the worker sends it, and its path count.
struct Recorded {
    paths: u64,
    chunks: Vec<ResultChunk>,
}

/// Leases, traces on one thread and submits `count` batches for real; returns their results and
/// one thread's paths/s over them.
async fn record(url: &str, count: usize) -> (Vec<Recorded>, f64, u64) {
    let mut client = connect(url).await;
    let worker = register(&mut client).await;
    let job = client.get_job(GetJobRequest { worker_id: worker }).await.expect("the job").into_inner();
    let prepared = relight_worker::client::prepare(&job, 1).unwrap_or_else(|f| panic!("{}", f.message));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("one thread");
    let (mut recorded, mut traced, mut seconds) = (Vec::new(), 0, 0.0);
    while recorded.len() < count {
        let request = LeaseRequest { worker_id: worker, max_batches: 1, working_on: vec![] };
        let batch = client.lease(request).await.expect("a lease").into_inner().batches.pop().expect("a batch");
        let began = Instant::now();
        let partial = pool.install(|| prepared.renderer.trace_range(batch.start..batch.end, None));
        seconds += began.elapsed().as_secs_f64();
        traced += batch.end - batch.start;
        let chunks = relight_proto::convert::chunks(worker, batch.id, &partial);
        client.submit(tokio_stream::iter(chunks.clone())).await.expect("a real result is accepted");
        recorded.push(Recorded { paths: batch.end - batch.start, chunks });
    }
    (recorded, traced as f64 / seconds, job.batch_size)
}

#[derive(Default)]
struct Tally {
    results: AtomicU64,
    paths: AtomicU64,
    bytes: AtomicU64,
}

/// One simulated worker: leases a batch, submits the recorded result of its path count, until
/// `stop`.
async fn simulated_worker(url: String, recorded: Arc<Vec<Recorded>>, tally: Arc<Tally>, stop: Arc<AtomicBool>) {
    let mut client = connect(&url).await;
    let worker = register(&mut client).await;
    while !stop.load(Ordering::Relaxed) {
        let Ok(leased) = lease_one(&mut client, worker).await else { return };
        let Some((batch, paths)) = leased else {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        let fitting: Vec<&Recorded> = recorded.iter().filter(|r| r.paths == paths).collect();
        let Some(pick) = fitting.get(batch as usize % fitting.len().max(1)) else {
            continue; // the plan's short last batch: no result of its size
        };
        let chunks: Vec<ResultChunk> =
            pick.chunks.iter().map(|c| ResultChunk { worker_id: worker, batch_id: batch, ..c.clone() }).collect();
        let bytes: usize = chunks.iter().map(prost::Message::encoded_len).sum();
        if client.submit(tokio_stream::iter(chunks)).await.is_ok() {
            tally.results.fetch_add(1, Ordering::Relaxed);
            tally.paths.fetch_add(paths, Ordering::Relaxed);
            tally.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
        }
    }
}

fn main() {
    let o = options().unwrap_or_else(|e| {
        eprintln!("loadgen: {e}");
        std::process::exit(2)
    });
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    let serve = Serve::start(&o, &relight_tests::scratch_root().join("loadgen"));
    let (recorded, thread_rate, batch_size) = runtime.block_on(record(&serve.url, o.record));
    let (recorded, tally, stop) = (Arc::new(recorded), Arc::new(Tally::default()), Arc::new(AtomicBool::new(false)));
    let tasks: Vec<_> = (0..o.workers)
        .map(|_| runtime.spawn(simulated_worker(serve.url.clone(), recorded.clone(), tally.clone(), stop.clone())))
        .collect();
    std::thread::sleep(WARM_UP);
    let snapshot = |t: &Tally| [&t.results, &t.paths, &t.bytes].map(|c| c.load(Ordering::Relaxed) as f64);
    let (cpu0, counts0, began) = (serve.cpu_seconds(), snapshot(&tally), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(o.seconds));
    let (cpu1, counts1, wall) = (serve.cpu_seconds(), snapshot(&tally), began.elapsed().as_secs_f64());
    stop.store(true, Ordering::Relaxed);
    drop(serve); // stops the coordinator: the simulated workers' calls fail and they end
    runtime.block_on(async {
        for task in tasks {
            let _ = tokio::time::timeout(Duration::from_secs(5), task).await;
        }
    });
    let cpu = (cpu1 - cpu0).max(0.01);
    let [results, paths, bytes] = [0, 1, 2].map(|i| counts1[i] - counts0[i]);
    let per_core = paths / cpu;
    println!(
        "{}",
        serde_json::json!({
            "workers": o.workers, "seconds": wall, "batch_size": batch_size,
            "results": results, "results_per_second": results / wall,
            "coordinator_cpu_seconds": cpu, "coordinator_cores_busy": cpu / wall,
            "results_per_coordinator_cpu_second": results / cpu,
            "path_ids_per_coordinator_cpu_second": per_core,
            "bytes_per_result": bytes / results.max(1.0),
            "worker_thread_paths_per_second": thread_rate,
            "worker_threads_per_coordinator_core": per_core / thread_rate,
        })
    );
}
