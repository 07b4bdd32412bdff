//! The cluster through real processes on 127.0.0.1 with ephemeral ports: every split and every
//! failure gives `radiosity.npy` byte-identical to the in-process render, or a clear refusal.

use relight_proto::v1::coordinator_client::CoordinatorClient;
use relight_proto::v1::{GetJobRequest, LeaseRequest, RegisterRequest, ResultChunk, Stats};
use relight_tests::binary;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const TOKEN: &str = "test-token-0123456789abcdef";
const PATHS: &str = "12000";

fn job_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room")
}

fn job() -> PathBuf {
    job_dir().join("job.toml")
}

fn scratch(name: &str) -> PathBuf {
    relight_tests::scratch_with_token("cluster", name, TOKEN)
}

/// The in-process render of the same job: the bits every cluster run must reproduce.
fn reference() -> Vec<u8> {
    static REFERENCE: Mutex<Option<Vec<u8>>> = Mutex::new(None);
    let mut cached = REFERENCE.lock().unwrap();
    cached.get_or_insert_with(|| relight_tests::in_process_radiosity(&job(), PATHS, &scratch("reference"))).clone()
}

/// A `relight serve` process and what it printed.
struct Coordinator {
    child: Child,
    address: String,
    lines: Arc<Mutex<Vec<String>>>,
    dir: PathBuf,
}

impl Coordinator {
    fn start(dir: &Path, listen: &str, extra: &[&str]) -> Coordinator {
        Coordinator::start_with_paths(dir, listen, PATHS, extra)
    }

    fn start_with_paths(dir: &Path, listen: &str, paths: &str, extra: &[&str]) -> Coordinator {
        Coordinator::start_job(&job(), dir, listen, paths, extra)
    }

    /// `relight serve JOB` with `--paths paths` and `extra`, its outputs in `dir/out`.
    fn start_job(job: &Path, dir: &Path, listen: &str, paths: &str, extra: &[&str]) -> Coordinator {
        let mut child = Command::new(binary("relight"))
            .args(["serve", job.to_str().unwrap(), "--quiet", "--paths", paths, "--listen", listen, "--token-file"])
            .arg(dir.join("token"))
            .arg("--out")
            .arg(dir.join("out"))
            .args(extra)
            .stderr(Stdio::piped())
            .spawn()
            .expect("start relight serve");
        let stderr = child.stderr.take().unwrap();
        let lines = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let sink = lines.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(address) = line.strip_prefix("relight: listening on ") {
                    let _ = tx.send(address.to_string());
                }
                sink.lock().unwrap().push(line);
            }
        });
        let Ok(address) = rx.recv_timeout(Duration::from_secs(30)) else {
            let _ = child.wait();
            std::thread::sleep(Duration::from_millis(100));
            panic!("the coordinator did not listen: {:?}", lines.lock().unwrap());
        };
        Coordinator { child, address, lines, dir: dir.to_path_buf() }
    }

    fn url(&self) -> String {
        format!("http://{}", self.address)
    }

    fn worker(&self, extra: &[&str]) -> Child {
        worker(&self.url(), &self.dir.join("token"), extra)
    }

    /// Waits for exit 0 and returns radiosity.npy.
    fn finish(mut self) -> Vec<u8> {
        let status = wait(&mut self.child, 120);
        assert!(status.success(), "relight serve failed: {:?}", self.lines.lock().unwrap());
        std::fs::read(self.dir.join("out/radiosity.npy")).unwrap()
    }

    /// The metrics and live page address (start the coordinator with `--metrics ADDR`), to
    /// connect to (an unspecified address as 127.0.0.1).
    fn metrics_address(&self) -> String {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let found = self.lines.lock().unwrap().iter().find_map(|l| {
                l.strip_prefix("relight: metrics on http://").map(|a| a.trim_end_matches("/metrics").to_string())
            });
            if let Some(a) = found {
                return a.replace("0.0.0.0", "127.0.0.1");
            }
            assert!(Instant::now() < deadline, "no metrics address printed");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The raw HTTP reply of the metrics endpoint to `GET path`.
    fn get(&self, path: &str) -> String {
        let reply = relight_tests::http(&self.metrics_address(), "GET", path, &[], b"");
        format!("{}\r\n\r\n{}", reply.head, reply.text())
    }

    /// `/live/status` as JSON, with `headers`.
    fn live_status(&self, headers: &[(&str, &str)]) -> serde_json::Value {
        let reply = relight_tests::http(&self.metrics_address(), "GET", "/live/status", headers, b"");
        assert_eq!(reply.status, 200, "{}", reply.text());
        serde_json::from_slice(&reply.body).unwrap()
    }

    /// A metric's current value.
    fn metric(&self, name: &str) -> f64 {
        let text = self.get("/metrics");
        let prefix = format!("{name} ");
        text.lines().find_map(|l| l.strip_prefix(&prefix)).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN)
    }

    /// Waits until at least `count` batches are summed (so a fault lands mid-run, whatever
    /// the machine's speed).
    fn wait_for_batches(&self, count: f64) {
        let deadline = Instant::now() + Duration::from_secs(60);
        while !(self.metric("relight_batches_done") >= count) {
            assert!(Instant::now() < deadline, "no batch was summed within 60 s");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn printed(&self, needle: &str) -> bool {
        self.lines.lock().unwrap().iter().any(|l| l.contains(needle))
    }
}

impl Drop for Coordinator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn worker(url: &str, token_file: &Path, extra: &[&str]) -> Child {
    Command::new(binary("relight-worker"))
        .args(["--coordinator", url, "--threads", "1", "--quiet", "--token-file"])
        .arg(token_file)
        .args(extra)
        .stderr(Stdio::piped())
        .spawn()
        .expect("start relight-worker")
}

fn wait(child: &mut Child, seconds: u64) -> std::process::ExitStatus {
    let deadline = Instant::now() + Duration::from_secs(seconds);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("process did not finish within {seconds} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal(child: &Child, name: &str) {
    let status = Command::new("kill").args([&format!("-{name}"), &child.id().to_string()]).status().unwrap();
    assert!(status.success());
}

fn stderr_of(mut child: Child) -> (i32, String) {
    let status = wait(&mut child, 60);
    let mut text = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut text).unwrap();
    (status.code().unwrap_or(-1), text)
}

#[test]
fn local_workers_reproduce_the_in_process_render() {
    let expected = reference();
    for (workers, batch) in [("1", None), ("3", None), ("3", Some("333"))] {
        let dir = scratch(&format!("local-{workers}-{}", batch.unwrap_or("default")));
        let mut cmd = Command::new(binary("relight"));
        cmd.args(["render", job().to_str().unwrap(), "--quiet", "--paths", PATHS, "--local-workers", workers, "--out"])
            .arg(dir.join("out"));
        if let Some(b) = batch {
            cmd.args(["--batch-size", b]);
        }
        assert!(cmd.status().unwrap().success());
        let got = std::fs::read(dir.join("out/radiosity.npy")).unwrap();
        assert!(got == expected, "{workers} local workers, batch {batch:?}: radiosity.npy differs");
        assert_cpu_split(&dir.join("out/run.json"), workers == "1");
        assert!(!dir.join("out/local-worker-0.key").exists(), "the local workers' key files outlived the run");
    }
}

/// Local workers are identities of their own (issue #24): the fault switch set on `relight render
/// --local-workers 3` reaches the first local worker only, which alters every result; its first
/// result is in probation and audited by another local worker, the bits differ, the coordinator's
/// own trace decides, the worker is caught (exit 5, which is not the run's failure) and the two
/// healthy ones finish: radiosity.npy is the in-process render's bytes, and run.json says who
/// verified what. Without identities per local worker nothing audits the coordinator's own
/// workers but the coordinator, and `confirmed_by_workers` stays 0.
#[test]
fn a_corrupting_local_worker_is_caught_and_the_others_finish() {
    let dir = scratch("local-corrupt");
    let output = Command::new(binary("relight"))
        .args(["render", job().to_str().unwrap(), "--quiet", "--paths", PATHS, "--local-workers", "3"])
        .args(["--batch-size", "200", "--audit-rate", "0.5", "--audit-budget", "1", "--out"])
        .arg(dir.join("out"))
        .env("RELIGHT_FAULT_CORRUPT_EVERY", "1")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "the run failed: {text}");
    assert!(text.contains("returned a wrong result"), "the coordinator did not name the corrupting worker: {text}");
    assert!(text.contains("fault injection"), "the fault switch did nothing: {text}");
    assert!(std::fs::read(dir.join("out/radiosity.npy")).unwrap() == reference(), "radiosity.npy differs");
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/run.json")).unwrap()).unwrap();
    let verification = &run["cluster"]["verification"];
    assert_eq!(verification["caught_identities"], 1, "{verification}");
    assert!(verification["revoked_batches"].as_u64() >= Some(1), "{verification}");
    assert!(verification["confirmed_by_workers"].as_u64() >= Some(2), "healthy workers audited none: {verification}");
    assert_eq!(verification["audit_rate"], 0.5, "run.json does not show the flag: {verification}");
}

/// run.json splits the coordinator's CPU seconds into its start, its results' receive path and
/// its verification traces, parts of the whole (/proc's 10 ms ticks against the clocks' ns).
/// One local worker's audits are the coordinator's to trace (no other identity); several audit
/// each other.
fn assert_cpu_split(run_json: &Path, alone: bool) {
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(run_json).unwrap()).unwrap();
    let cluster = &run["cluster"];
    let part = |key: &str| cluster[key].as_f64().unwrap_or_else(|| panic!("run.json cluster.{key}: {cluster}"));
    let (start, results, audits) =
        (part("startup_cpu_seconds"), part("results_cpu_seconds"), part("audit_cpu_seconds"));
    assert!(start > 0.0 && results > 0.0 && audits >= 0.0, "{cluster}");
    assert!(start + results + audits <= part("coordinator_cpu_seconds") + 0.03, "{cluster}");
    let verification = &cluster["verification"];
    if alone {
        // The first result of the one identity is audited, by the coordinator (no other identity).
        assert!(verification["traced_by_coordinator"].as_u64() >= Some(1) && audits > 0.0, "{cluster}");
    } else {
        // Each local worker is an identity: another local worker audits its first result.
        assert!(verification["confirmed_by_workers"].as_u64() >= Some(1), "{cluster}");
        assert_eq!(verification["traced_by_coordinator"], 0, "{cluster}");
        assert!(verification["max_audits"].as_u64() >= Some(3), "one probation per local worker at least: {cluster}");
    }
}

/// Classical batches carry only their own frames over the wire; the sum is still the same bits,
/// with either sampling (`--sampling mc` reaches the workers in the job's reply and identity).
#[test]
fn classical_through_workers_reproduces_the_in_process_render() {
    let render = |dir: &Path, extra: &[&str]| {
        let status = Command::new(binary("relight"))
            .args(["render", job().to_str().unwrap(), "--quiet", "--paths", "3000", "--method", "classical", "--out"])
            .arg(dir.join("out"))
            .args(extra)
            .status()
            .unwrap();
        assert!(status.success());
        std::fs::read(dir.join("out/radiosity.npy")).unwrap()
    };
    let inproc = render(&scratch("classical-a"), &[]);
    let cluster = render(&scratch("classical-b"), &["--local-workers", "2", "--batch-size", "700"]);
    assert!(inproc == cluster, "classical: radiosity.npy differs through workers");
    let mc = render(&scratch("classical-mc-a"), &["--sampling", "mc"]);
    let mc_cluster =
        render(&scratch("classical-mc-b"), &["--sampling", "mc", "--local-workers", "2", "--batch-size", "700"]);
    assert!(mc == mc_cluster && mc != inproc, "classical, --sampling mc: radiosity.npy differs through workers");
}

/// The shipped two-rooms job (windowed reuse, W = 4; split sides: twice the rows) through
/// workers gives the in-process bits. Its one-face wall and doorway give windowed weights that
/// add up to more than 1 over a path's frames, which the coordinator's plausibility bound
/// refused as forged before it allowed the window's frames per hit.
#[test]
fn windowed_split_sides_through_workers_reproduce_the_in_process_render() {
    let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/two_rooms/job.toml");
    let render = |dir: &Path, extra: &[&str]| {
        let output = Command::new(binary("relight"))
            .args(["render", job.to_str().unwrap(), "--quiet", "--paths", "1000", "--out"])
            .arg(dir.join("out"))
            .args(extra)
            .output()
            .unwrap();
        assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!stderr.contains("refused"), "{stderr}");
        std::fs::read(dir.join("out/radiosity.npy")).unwrap()
    };
    let inproc = render(&scratch("two-rooms-a"), &[]);
    let cluster = render(&scratch("two-rooms-b"), &["--local-workers", "2", "--batch-size", "3000"]);
    assert!(inproc == cluster, "two rooms: radiosity.npy differs through workers");
}

#[test]
fn serve_with_separate_workers_and_a_late_joiner() {
    let dir = scratch("serve");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &["--batch-size", "500"]);
    let first = coordinator.worker(&[]);
    std::thread::sleep(Duration::from_millis(300));
    let late = coordinator.worker(&[]);
    let out = coordinator.finish();
    assert!(out == reference(), "radiosity.npy differs");
    for child in [first, late] {
        let (code, text) = stderr_of(child);
        assert_eq!(code, 0, "a worker failed: {text}");
    }
}

#[test]
fn a_worker_killed_mid_run_loses_nothing() {
    let dir = scratch("kill-worker");
    let coordinator = Coordinator::start(
        &dir,
        "127.0.0.1:0",
        &["--batch-size", "250", "--lease-seconds", "1", "--metrics", "127.0.0.1:0"],
    );
    let mut victim = coordinator.worker(&[]);
    coordinator.wait_for_batches(2.0);
    let survivor = coordinator.worker(&[]);
    assert!(victim.try_wait().unwrap().is_none(), "the victim finished before it could be killed: make the job longer");
    victim.kill().unwrap(); // SIGKILL, mid-run
    let _ = victim.wait();
    assert!(coordinator.finish() == reference(), "radiosity.npy differs after a worker was killed");
    assert_eq!(stderr_of(survivor).0, 0);
}

/// A worker does not hold only the batch it traces (as one that leased, traced and uploaded in
/// turn did: this fails with that worker) but also one leased ahead or uploading, and its
/// heartbeats keep every lease: none expires. (The job is longer than the others' so that
/// batches take tens of milliseconds and the metrics are read while the worker holds them.)
#[test]
fn a_worker_leases_one_batch_ahead_and_keeps_its_leases() {
    let dir = scratch("ahead");
    let extra = ["--batch-size", "20000", "--lease-seconds", "5", "--metrics", "127.0.0.1:0"];
    let coordinator = Coordinator::start_with_paths(&dir, "127.0.0.1:0", "200000", &extra);
    let total = coordinator.metric("relight_batches");
    assert!(total >= 40.0, "{total} batches: too few to watch the worker hold two");
    let mut worker = coordinator.worker(&[]);
    let mut most = 0.0f64;
    while worker.try_wait().unwrap().is_none() && !(coordinator.metric("relight_batches_done") >= total - 2.0) {
        most = most.max(coordinator.metric("relight_batches_leased"));
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(most == 2.0 || most == 3.0, "the worker held at most {most} batches, not one ahead of its trace");
    assert_eq!(coordinator.metric("relight_leases_expired_total"), 0.0);
    let _ = coordinator.finish();
    assert_eq!(stderr_of(worker).0, 0);
}

#[test]
fn a_stalled_worker_loses_its_leases_to_others() {
    let dir = scratch("stall");
    let coordinator = Coordinator::start(
        &dir,
        "127.0.0.1:0",
        &["--batch-size", "250", "--lease-seconds", "1", "--metrics", "127.0.0.1:0"],
    );
    let stalled = coordinator.worker(&[]);
    coordinator.wait_for_batches(2.0);
    let mut stalled = stalled;
    assert!(stalled.try_wait().unwrap().is_none(), "the worker finished before it could stall: make the job longer");
    signal(&stalled, "STOP");
    let healthy = coordinator.worker(&[]);
    let out = coordinator.finish();
    signal(&stalled, "CONT");
    assert!(out == reference(), "radiosity.npy differs with a stalled worker");
    assert_eq!(stderr_of(healthy).0, 0);
    let _ = stalled.kill();
    let _ = stalled.wait();
}

#[test]
fn a_killed_coordinator_resumes_to_the_same_bits() {
    let dir = scratch("resume");
    let first = Coordinator::start(
        &dir,
        "127.0.0.1:0",
        &["--batch-size", "200", "--checkpoint-seconds", "0.1", "--metrics", "127.0.0.1:0"],
    );
    let address = first.address.clone();
    let w = first.worker(&["--connect-timeout", "60"]);
    let checkpoint = dir.join("out/checkpoint.bin");
    first.wait_for_batches(3.0);
    std::thread::sleep(Duration::from_millis(300)); // a checkpoint with those batches is written
    assert!(first.metric("relight_batches_pending") > 0.0, "the job finished before the coordinator could be killed");
    drop(first); // SIGKILL, mid-run
    let second =
        Coordinator::start(&dir, &address, &["--batch-size", "200", "--checkpoint-seconds", "0.1", "--resume"]);
    let resumed = second.lines.lock().unwrap().iter().find_map(|l| {
        l.strip_prefix("relight: resuming: ").and_then(|r| r.split(' ').next()).and_then(|n| n.parse::<u64>().ok())
    });
    let out = second.finish();
    assert!(resumed.is_some_and(|n| n > 0), "the second coordinator did not resume summed batches: {resumed:?}");
    assert!(out == reference(), "radiosity.npy differs after a coordinator restart");
    assert_eq!(stderr_of(w).0, 0, "the worker should ride out the restart");
    assert!(!checkpoint.exists(), "the checkpoint is removed after success");
}

/// The frames a checkpoint says are final and written (its `first_held` word, after the magic,
/// two hashes and six words), if one is there.
fn checkpoint_frames_written(path: &Path) -> Option<u64> {
    read_checkpoint(path).map(|c| c.held.first_held as u64)
}

/// A long animation (300 frames of the convex room, windowed, with pictures) whose coordinator
/// is killed twice after frames were written: each restart continues after the frames its
/// checkpoint calls final (`radiosity.npy` holds at least those when it is killed) and the end is
/// byte-identical to the in-process render: `radiosity.npy` and every EXR and PNG (whose exposure
/// comes from the first 8 frames, read back from `radiosity.npy` on resume).
#[test]
fn a_coordinator_killed_after_frames_were_written_resumes_to_the_same_bytes() {
    let dir = scratch("resume-frames");
    let job = dir.join("job.toml");
    for file in ["room.obj", "room.mtl"] {
        std::fs::copy(job_dir().join(file), dir.join(file)).unwrap();
    }
    let text = std::fs::read_to_string(job_dir().join("job.toml")).unwrap();
    let text = text.replace("frames = 8 }", "frames = 300 }").replace("[light]", "reuse_window = 2\n[light]");
    std::fs::write(&job, text.replace("width = 128\nheight = 128", "width = 24\nheight = 16")).unwrap();
    let status = Command::new(binary("relight"))
        .args(["render", job.to_str().unwrap(), "--quiet", "--paths", "600", "--out"])
        .arg(dir.join("reference"))
        .status()
        .unwrap();
    assert!(status.success());
    let extra = ["--batch-size", "600", "--checkpoint-seconds", "0.05"];
    let checkpoint = dir.join("out/checkpoint.bin");
    let mut coordinator = Coordinator::start_job(&job, &dir, "127.0.0.1:0", "600", &extra);
    let address = coordinator.address.clone();
    let worker = coordinator.worker(&["--connect-timeout", "60"]);
    let mut resumed = Vec::new();
    for least in [1, 40] {
        wait_for_checkpoint(&checkpoint, &format!("with {least} frames written"), |c| {
            c.held.first_held as u64 >= least
        });
        drop(coordinator); // SIGKILL, mid-run
        let written = checkpoint_frames_written(&checkpoint).unwrap();
        let npy = std::fs::read(dir.join("out/radiosity.npy")).unwrap();
        assert!(npy.len() as u64 >= 128 + written * 600 * 12, "radiosity.npy holds fewer frames than its checkpoint");
        assert!(written < 300, "the job ended before the coordinator could be killed");
        let mut args = extra.to_vec();
        args.push("--resume");
        coordinator = Coordinator::start_job(&job, &dir, &address, "600", &args);
        let line = coordinator.lines.lock().unwrap().iter().find(|l| l.starts_with("relight: resuming: ")).cloned();
        assert!(line.as_ref().is_some_and(|l| l.contains(&format!(", {written} of 300 frames written"))), "{line:?}");
        resumed.push(written);
    }
    let out = coordinator.finish();
    assert!(out == std::fs::read(dir.join("reference/radiosity.npy")).unwrap(), "radiosity.npy differs after restarts");
    let files = |folder: &Path| {
        let mut names: Vec<_> = std::fs::read_dir(folder).unwrap().map(|e| e.unwrap().file_name()).collect();
        names.sort();
        names
    };
    let (frames, reference) = (dir.join("out/frames"), dir.join("reference/frames"));
    assert_eq!(files(&frames), files(&reference));
    assert_eq!(files(&frames).len(), 600, "an EXR and a PNG per frame");
    for name in files(&reference) {
        let same = std::fs::read(frames.join(&name)).unwrap() == std::fs::read(reference.join(&name)).unwrap();
        assert!(same, "{name:?} differs after restarts at frames {resumed:?}");
    }
    assert_eq!(stderr_of(worker).0, 0, "the worker should ride out the restarts");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_wrong_token_is_refused_clearly() {
    let dir = scratch("token");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &[]);
    std::fs::write(dir.join("wrong"), "not-the-token-at-all-0000").unwrap();
    let (code, text) = stderr_of(worker(&coordinator.url(), &dir.join("wrong"), &[]));
    assert_eq!(code, 3, "{text}");
    assert!(text.contains("token") && text.lines().count() == 1, "{text}");
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

#[test]
fn unauthenticated_clients_get_nothing_but_health() {
    let dir = scratch("noauth");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &[]);
    runtime().block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(coordinator.url()).unwrap().connect().await.unwrap();
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let reply =
            health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.unwrap().into_inner();
        assert_eq!(reply.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
        let mut client = CoordinatorClient::new(channel);
        let job = client.get_job(GetJobRequest { worker_id: 1 }).await.unwrap_err();
        assert_eq!(job.code(), tonic::Code::Unauthenticated);
        let chunk = ResultChunk { worker_id: 1, batch_id: 0, chunk_count: 1, ..Default::default() };
        let submit = client.submit(tokio_stream::iter(vec![chunk])).await.unwrap_err();
        assert_eq!(submit.code(), tonic::Code::Unauthenticated);
    });
}

/// Puts the test token on every request.
#[derive(Clone)]
struct WithToken(tonic::metadata::MetadataValue<tonic::metadata::Ascii>);

impl tonic::service::Interceptor for WithToken {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        request.metadata_mut().insert("authorization", self.0.clone());
        Ok(request)
    }
}

/// A client of the coordinator that sends the test token.
type TokenClient =
    CoordinatorClient<tonic::service::interceptor::InterceptedService<tonic::transport::Channel, WithToken>>;

/// A client of the coordinator at `url` that sends the test token.
async fn client_with_token(url: String) -> TokenClient {
    let channel = tonic::transport::Endpoint::from_shared(url).unwrap().connect().await.unwrap();
    CoordinatorClient::with_interceptor(channel, WithToken(format!("Bearer {TOKEN}").parse().unwrap()))
}

/// A registration of this release's protocol and engine.
fn registration(name: &str) -> RegisterRequest {
    RegisterRequest {
        protocol_version: relight_proto::PROTOCOL_VERSION,
        engine_version: relight_engine::ENGINE_VERSION.into(),
        name: name.into(),
        threads: 1,
        worker_key: vec![],
    }
}

/// The shape of the results `forged_and_wrong_shaped_results_are_refused` sends (its job's).
const FORGED_SHAPE: (u64, u64) = (600, 8);

/// A whole result of `patches x FORGED_SHAPE.1` values in one chunk, from `worker`.
fn whole_result(worker: u64, batch_id: u64, patches: u64, values: Vec<u64>, stats: Stats) -> ResultChunk {
    ResultChunk {
        worker_id: worker,
        batch_id,
        chunk_index: 0,
        chunk_count: 1,
        patches,
        frames: FORGED_SHAPE.1,
        frame_offset: 0,
        offset: 0,
        count: values.len() as u64,
        encoded: relight_proto::values::encode(&values).into(),
        stats: Some(stats),
        ..Default::default()
    }
}

#[test]
fn forged_and_wrong_shaped_results_are_refused() {
    let dir = scratch("forged");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &["--batch-size", "1000"]);
    runtime().block_on(async {
        let mut client = client_with_token(coordinator.url()).await;
        let me = client.register(registration("forger")).await.unwrap().into_inner().worker_id;
        let old = RegisterRequest { protocol_version: 0, engine_version: "0.0.0".into(), ..registration("old") };
        assert_eq!(client.register(old).await.unwrap_err().code(), tonic::Code::FailedPrecondition);
        let lease = LeaseRequest { worker_id: me, max_batches: 1, working_on: vec![] };
        let batch = client.lease(lease).await.unwrap().into_inner().batches[0].clone();
        let (patches, frames) = FORGED_SHAPE;
        let good_stats = Stats { paths: batch.end - batch.start, rays_nearest: 10, hits: 10, ..Default::default() };
        let result = |batch_id: u64, patches: u64, values: Vec<u64>, stats: Stats| {
            whole_result(me, batch_id, patches, values, stats)
        };
        let full = (patches * frames * 3) as usize;
        let mut overflowing = vec![0; full];
        overflowing[5] = u64::MAX;
        let cases = vec![
            ("wrong shape", result(batch.id, patches + 1, vec![0; full], good_stats)),
            ("not leased", result(batch.id + 1, patches, vec![0; full], good_stats)),
            ("too few values", result(batch.id, patches, vec![0; 10], good_stats)),
            ("overflowing values", result(batch.id, patches, overflowing, good_stats)),
            ("wrong path count", result(batch.id, patches, vec![0; full], Stats { paths: 1, ..good_stats })),
            (
                "values past the count",
                ResultChunk { count: 10, ..result(batch.id, patches, vec![0; full], good_stats) },
            ),
            (
                "a non-canonical encoding",
                ResultChunk {
                    encoded: [vec![1u8], vec![0; 16], relight_proto::values::encode(&vec![0; full - 16])]
                        .concat()
                        .into(),
                    ..result(batch.id, patches, vec![0; full], good_stats)
                },
            ),
        ];
        for (what, chunk) in cases {
            let err = client.submit(tokio_stream::iter(vec![chunk])).await.expect_err(what);
            assert_eq!(err.code(), tonic::Code::InvalidArgument, "{what}: {err:?}");
        }
        an_overflow_of_the_sum_is_undone(&mut client, me, &batch).await;
    });
    // The forger's batch is re-leased when its lease expires; a real worker finishes the job.
    // (Its stderr is read by another thread: give a loaded machine time to read it.)
    let deadline = Instant::now() + Duration::from_secs(10);
    while !coordinator.printed("refused a result") && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(coordinator.printed("refused a result"), "refusals are logged");
    drop(coordinator);
}

/// Plausible values (the counters claim enough hits) that overflow the sum only with another
/// batch's: the second is refused after the scheduler's verdict, the sum is left as it was, and
/// its batch is pending again (the next lease hands it out again).
async fn an_overflow_of_the_sum_is_undone(client: &mut TokenClient, me: u64, batch: &relight_proto::v1::Batch) {
    let (patches, frames) = FORGED_SHAPE;
    let many_hits =
        Stats { paths: batch.end - batch.start, rays_nearest: 1 << 29, hits: 1 << 29, ..Default::default() };
    let with_top = |at: usize, v: u64| {
        let mut values = vec![0; (patches * frames * 3) as usize];
        values[at] = v;
        values
    };
    let poison = whole_result(me, batch.id, patches, with_top(5, u64::MAX), many_hits);
    client.submit(tokio_stream::iter(vec![poison])).await.expect("plausible values are merged");
    let lease = LeaseRequest { worker_id: me, max_batches: 1, working_on: vec![] };
    let next = client.lease(lease.clone()).await.unwrap().into_inner().batches[0].clone();
    let stats = Stats { paths: next.end - next.start, ..many_hits };
    let overflow = whole_result(me, next.id, patches, with_top(5, 1), stats);
    let err = client.submit(tokio_stream::iter(vec![overflow])).await.expect_err("an overflow is refused");
    assert!(err.code() == tonic::Code::InvalidArgument && err.message().contains("overflows"), "{err:?}");
    let again = client.lease(lease).await.unwrap().into_inner().batches;
    assert_eq!(again.first().map(|b| b.id), Some(next.id), "the overflowing batch is pending again");
}

/// Makes a CA, a server certificate for 127.0.0.1 and a client certificate (openssl CLI).
fn certificates(dir: &Path) {
    let script = r#"
set -e
ec="-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes"
openssl req -x509 $ec -keyout ca.key -out ca.pem -days 2 -subj /CN=relight-test-ca \
  -addext basicConstraints=critical,CA:TRUE -addext keyUsage=critical,keyCertSign,cRLSign 2>/dev/null
for who in server client; do
  openssl req $ec -keyout $who.key -out $who.csr -subj /CN=$who 2>/dev/null
done
printf 'subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n' > server.ext
printf 'basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\n' > client.ext
for who in server client; do
  openssl x509 -req -in $who.csr -CA ca.pem -CAkey ca.key -CAcreateserial -out $who.pem -days 2 -extfile $who.ext 2>/dev/null
done
"#;
    let status = Command::new("bash")
        .arg("-c")
        .arg(script)
        .current_dir(dir)
        .status()
        .expect("bash and openssl (Debian's openssl package)");
    assert!(status.success(), "openssl could not make test certificates");
}

#[test]
fn mutual_tls_reproduces_the_render_and_refuses_clients_without_a_certificate() {
    let dir = scratch("tls");
    certificates(&dir);
    let p = |f: &str| dir.join(f).to_str().unwrap().to_string();
    let coordinator = Coordinator::start(
        &dir,
        "127.0.0.1:0",
        &["--tls-cert", &p("server.pem"), "--tls-key", &p("server.key"), "--tls-client-ca", &p("ca.pem")],
    );
    let url = format!("https://{}", coordinator.address);
    let anonymous = worker(&url, &dir.join("token"), &["--tls-ca", &p("ca.pem"), "--connect-timeout", "2"]);
    let (code, text) = stderr_of(anonymous);
    assert_ne!(code, 0, "a client without a certificate must not get in: {text}");
    let good = worker(
        &url,
        &dir.join("token"),
        &["--tls-ca", &p("ca.pem"), "--tls-cert", &p("client.pem"), "--tls-key", &p("client.key")],
    );
    let out = coordinator.finish();
    assert!(out == reference(), "radiosity.npy differs over mutual TLS");
    assert_eq!(stderr_of(good).0, 0);
}

#[test]
fn prometheus_metrics_are_served_on_the_opt_in_address() {
    let dir = scratch("metrics");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &["--metrics", "127.0.0.1:0"]);
    let body = coordinator.get("/metrics");
    assert!(body.starts_with("HTTP/1.1 200"), "{body}");
    for name in [
        "relight_batches ",
        "relight_batches_done 0",
        "relight_paths_done 0",
        "relight_workers_alive",
        "relight_eta_seconds",
        "relight_leases_expired_total",
    ] {
        assert!(body.contains(name), "{name} missing from {body}");
    }
    assert!(coordinator.get("/other").starts_with("HTTP/1.1 404"));
    // On loopback the live page needs no token.
    assert_eq!(coordinator.live_status(&[])["batches"]["done"], 0);
    let w = coordinator.worker(&[]);
    assert!(coordinator.finish() == reference());
    assert_eq!(stderr_of(w).0, 0);
}

/// The live page lists the workers (where they connect from, their threads, what they had
/// merged) and the counts move; bound off loopback it needs the token for everything but
/// `/metrics`, and no answer contains the token.
#[test]
fn the_live_page_shows_the_workers_and_needs_the_token_off_loopback() {
    let dir = scratch("live");
    let coordinator = Coordinator::start_with_paths(&dir, "127.0.0.1:0", "120000", &["--metrics", "0.0.0.0:0"]);
    let address = coordinator.metrics_address();
    let get = |path: &str, headers: &[(&str, &str)]| relight_tests::http(&address, "GET", path, headers, b"");
    assert!(get("/metrics", &[("Host", "prometheus.internal:9100")]).status == 200, "/metrics needs no token");
    for path in ["/live", "/live/status", "/view/", "/view/api/scene", "/view/api/frame/1"] {
        let reply = get(path, &[("Accept", "text/html")]);
        assert_eq!(reply.status, 401, "{path} without the token");
        assert!(!reply.text().contains(TOKEN));
    }
    let bearer = format!("Bearer {TOKEN}");
    let auth = [("Authorization", bearer.as_str())];
    let page = get("/live", &auth);
    assert!(page.status == 200 && page.text().contains("live.js") && !page.text().contains(TOKEN));
    assert_eq!(get("/view/api/scene", &auth).status, 200);
    let worker = coordinator.worker(&[]);
    let deadline = Instant::now() + Duration::from_secs(60);
    let done = |s: &serde_json::Value| s["paths_done"].as_u64().unwrap();
    let mut first = None;
    let later = loop {
        let status = coordinator.live_status(&auth);
        match &first {
            None if done(&status) > 0 => first = Some(status),
            Some(first) if done(&status) > done(first) => break status,
            _ => {}
        }
        assert!(Instant::now() < deadline, "the summed paths did not move within 60 s");
        std::thread::sleep(Duration::from_millis(10));
    };
    let workers = later["workers"].as_array().unwrap();
    assert_eq!(workers.len(), 1, "{later}");
    let w = &workers[0];
    assert!(w["address"].as_str().unwrap().starts_with("127.0.0.1:"), "{w}");
    assert_eq!(w["threads"], 1);
    assert!(w["batches_merged"].as_u64().unwrap() >= 1 && w["paths_per_second"].as_f64().unwrap() > 0.0, "{w}");
    assert_eq!(w["blocklisted"], false);
    assert_eq!(later["paths_total"], 8 * 120_000);
    assert!(!later.to_string().contains(TOKEN));
    let out = coordinator.finish();
    assert_eq!(stderr_of(worker).0, 0);
    assert!(!out.is_empty());
}

/// A checkpoint of a seed-7 run of the convex room (`--paths 12000 --batch-size 200`) killed
/// with some batches summed and some not: made once, copied into each resume test's folder.
fn seed_7_checkpoint() -> Vec<u8> {
    static CHECKPOINT: Mutex<Option<Vec<u8>>> = Mutex::new(None);
    let mut cached = CHECKPOINT.lock().unwrap();
    cached
        .get_or_insert_with(|| {
            let dir = scratch("seed7");
            let extra =
                ["--seed", "7", "--batch-size", "200", "--checkpoint-seconds", "0.1", "--metrics", "127.0.0.1:0"];
            let first = Coordinator::start(&dir, "127.0.0.1:0", &extra);
            let mut w = first.worker(&[]);
            first.wait_for_batches(5.0);
            std::thread::sleep(Duration::from_millis(400)); // a checkpoint with those batches is written
            assert!(first.metric("relight_batches_pending") > 0.0, "the job finished before it could be killed");
            let bytes = std::fs::read(dir.join("out/checkpoint.bin")).expect("a checkpoint was written");
            drop(first);
            let _ = w.kill();
            let _ = w.wait();
            bytes
        })
        .clone()
}

/// A copy of the convex room's job folder with `edit` applied to each file's text.
fn job_copy(dir: &Path, edit: impl Fn(&str, String) -> String) -> PathBuf {
    let source = job().parent().unwrap().to_path_buf();
    let target = dir.join("job");
    std::fs::create_dir_all(&target).unwrap();
    for name in ["job.toml", "room.obj", "room.mtl"] {
        let text = std::fs::read_to_string(source.join(name)).unwrap();
        std::fs::write(target.join(name), edit(name, text)).unwrap();
    }
    target.join("job.toml")
}

/// `relight serve JOB --resume FLAGS` on a copy of `checkpoint`, bounded; its exit code and stderr.
fn resume_with(dir: &Path, job: &Path, checkpoint: &[u8], flags: &[&str]) -> (Option<i32>, String) {
    std::fs::create_dir_all(dir.join("out")).unwrap();
    std::fs::write(dir.join("out/checkpoint.bin"), checkpoint).unwrap();
    let mut command = Command::new(binary("relight"));
    command
        .args(["serve", job.to_str().unwrap(), "--quiet", "--resume", "--listen", "127.0.0.1:0", "--token-file"])
        .arg(dir.join("token"))
        .arg("--out")
        .arg(dir.join("out"))
        .args(flags);
    let run = relight_tests::run_bounded(&mut command, 30, 4 << 30);
    assert!(!run.timed_out, "`serve --resume {flags:?}` was not refused within 30 s: {}", run.stderr);
    (run.code, run.stderr)
}

/// Resuming the seed-7 checkpoint with `flags` on the job edited by `edit` is refused: exit 2,
/// one line naming the option and both values (each once summed silently into a wrong result).
fn expect_resume_refused(name: &str, edit: impl Fn(&str, String) -> String, flags: &[&str], needle: &str) {
    let dir = scratch(name);
    let job = job_copy(&dir, edit);
    let mut all = vec!["--paths", PATHS, "--seed", "7", "--batch-size", "200"];
    for pair in flags.chunks(2) {
        let at = all.iter().position(|f| *f == pair[0]);
        match at {
            Some(i) => all[i + 1] = pair[1],
            None => all.extend(pair),
        }
    }
    let (code, stderr) = resume_with(&dir, &job, &seed_7_checkpoint(), &all);
    assert_eq!(code, Some(2), "{stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "not one line: {stderr}");
    assert!(stderr.contains(needle), "`{needle}` missing from: {stderr}");
    assert!(stderr.contains("or run without --resume to start over"), "{stderr}");
}

fn unchanged(_: &str, text: String) -> String {
    text
}

fn in_job(from: &'static str, to: &'static str) -> impl Fn(&str, String) -> String {
    move |name, text| if name == "job.toml" { text.replacen(from, to, 1) } else { text }
}

/// One test per option that changes the sum's bits: resuming the seed-7 checkpoint with it
/// changed (a flag, or the job file edited) is refused, naming it and both values.
macro_rules! resume_with_a_change_is_refused {
    ($($name:ident: $edit:expr, $flags:expr, $needle:expr;)*) => {$(
        #[test]
        fn $name() {
            expect_resume_refused(stringify!($name), $edit, $flags, $needle);
        }
    )*};
}

resume_with_a_change_is_refused! {
    resume_with_another_seed_is_refused: unchanged, &["--seed", "8"],
        "written with seed = 7, this run has seed = 8: rerun with --seed 7";
    resume_with_another_method_is_refused: unchanged, &["--method", "classical"],
        "written with method = reuse, this run has method = classical: rerun with --method reuse";
    resume_with_other_paths_is_refused: unchanged, &["--paths", "12001"],
        "written with paths = 12000, this run has paths = 12001: rerun with --paths 12000";
    resume_with_another_batch_size_is_refused: unchanged, &["--batch-size", "300"],
        "written with --batch-size 200, this run has --batch-size 300: rerun with --batch-size 200";
    resume_with_a_reuse_window_is_refused: in_job("seed = 1", "seed = 1\nreuse_window = 2"), &[],
        "written with reuse_window = auto, this run has reuse_window = 2: restore `reuse_window = \"auto\"`";
    resume_with_another_walk_is_refused: in_job("seed = 1", "seed = 1\nwalk = \"discrete\""), &[],
        "written with walk = hit_point, this run has walk = discrete: restore `walk = \"hit_point\"`";
    resume_with_a_patch_size_is_refused: in_job("seed = 1", "seed = 1\npatch_size = 0.5"), &[],
        "written with patch_size = none, this run has patch_size = 0.5";
    resume_with_another_light_power_is_refused: in_job("power = [10.0, 10.0, 10.0]", "power = [10.0, 10.0, 11.0]"), &[],
        "written with light = 8 poses, sha256 ";
    resume_with_other_light_positions_is_refused: in_job("to = [0.7, 0.95, 0.5]", "to = [0.7, 0.95, 0.51]"), &[],
        "restore the job's [light] table as it was";
    // Frames' pictures are drawn as they are final: another camera would mix two in one animation.
    resume_with_another_camera_is_refused: in_job("fov_y_deg = 75.0", "fov_y_deg = 60.0"), &[],
        "restore the job's [camera] table as it was (frames already written were drawn with it)";
}

#[test]
fn resume_with_another_scene_is_refused() {
    // One more face: a scene of 601 patches.
    let obj = |name: &str, text: String| match name {
        "room.obj" => text + "v 0.5 0.5 0.5\nv 0.6 0.5 0.5\nv 0.5 0.6 0.5\nf -3 -2 -1\n",
        _ => text,
    };
    expect_resume_refused("resume-obj", obj, &[], "written with file room.obj = sha256 ");
    let mtl =
        |name: &str, text: String| if name == "room.mtl" { text.replacen("Kd ", "Kd 0.1 0.1 0.1 #", 1) } else { text };
    expect_resume_refused("resume-mtl", mtl, &[], "restore room.mtl as it was");
}

/// A checkpoint a tool edited and re-checksummed is refused when what it holds is impossible:
/// a batch id listed twice, every batch marked done, a path count other than its batches'.
#[test]
fn edited_checkpoints_are_refused() {
    use relight_cluster::checkpoint::{decode, encode_checkpoint_to};
    use relight_cluster::trust::DoneBatch;
    let original = decode(&seed_7_checkpoint()).expect("a valid checkpoint");
    assert!(original.done.len() >= 2, "the checkpoint should hold a few batches");
    let reencoded = |done: &[DoneBatch], paths: u64| {
        let mut edited = decode(&seed_7_checkpoint()).unwrap();
        (edited.done, edited.held.stats.paths) = (done.to_vec(), paths);
        let mut bytes = Vec::new();
        encode_checkpoint_to(&mut bytes, &edited).unwrap();
        bytes
    };
    let mut duplicated = original.done.clone();
    duplicated.insert(1, original.done[0]);
    let all: Vec<_> = (0..original.key.plan.batches)
        .map(|b| DoneBatch { id: b, paths: (b * 200, (b + 1) * 200), digest: [0; 32], author: 0 })
        .collect();
    let paths = original.held.stats.paths;
    let cases = [
        ("duplicate", reencoded(&duplicated, paths), format!("batch {} is listed as done twice", original.done[0].id)),
        ("all-done", reencoded(&all, paths), format!("the sum counts {paths} paths, its 480 done batches hold 96000")),
        ("paths", reencoded(&original.done, paths + 1), format!("the sum counts {} paths", paths + 1)),
    ];
    for (name, bytes, needle) in cases {
        let dir = scratch(&format!("edited-{name}"));
        let flags = ["--paths", PATHS, "--seed", "7", "--batch-size", "200"];
        let (code, stderr) = resume_with(&dir, &job(), &bytes, &flags);
        assert_eq!(code, Some(2), "{name}: {stderr}");
        assert!(stderr.contains(&needle) && stderr.contains("delete it to start over"), "{name}: {stderr}");
    }
}

/// The pids of `parent`'s living children (Linux /proc; zombies count as gone).
fn children_of(parent: u32) -> Vec<u32> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(stat) = std::fs::read_to_string(entry.path().join("stat")) else { continue };
        let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
        if fields.get(1).and_then(|p| p.parse::<u32>().ok()) == Some(parent) && fields.first() != Some(&"Z") {
            found.extend(entry.file_name().to_str().and_then(|p| p.parse::<u32>().ok()));
        }
    }
    found
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|stat| stat.rsplit(')').next().and_then(|r| r.split_whitespace().next()) != Some("Z"))
}

/// `relight render --local-workers 2` on a job of `paths` per position, and its two workers' pids.
fn render_with_two_local_workers(dir: &Path, paths: &str) -> (Child, Vec<u32>) {
    let render = Command::new(binary("relight"))
        .args(["render", job().to_str().unwrap(), "--quiet", "--paths", paths, "--local-workers", "2", "--out"])
        .arg(dir.join("out"))
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let workers = children_of(render.id());
        if workers.len() == 2 {
            return (render, workers);
        }
        assert!(Instant::now() < deadline, "the local workers did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Local workers die with their coordinator: SIGKILL the coordinator and they are gone within
/// five seconds (they were orphaned, and went on reconnecting).
#[test]
fn local_workers_die_with_their_coordinator() {
    let dir = scratch("orphans");
    let (mut render, workers) = render_with_two_local_workers(&dir, "3000000");
    std::thread::sleep(Duration::from_millis(500));
    render.kill().unwrap(); // SIGKILL
    let _ = render.wait();
    let deadline = Instant::now() + Duration::from_secs(5);
    while workers.iter().any(|&w| alive(w)) {
        assert!(Instant::now() < deadline, "local workers {workers:?} outlived their coordinator by 5 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// After a local worker dies, the message names a command that goes on from the checkpoint, and
/// running it completes the job with the bits of the in-process render (it said "rerun with
/// --resume", which `render` refused).
#[test]
fn the_hint_after_a_local_worker_dies_is_a_command_that_works() {
    let dir = scratch("hint");
    let paths = "2000000";
    let (mut render, workers) = render_with_two_local_workers(&dir, paths);
    std::thread::sleep(Duration::from_millis(1500));
    assert!(render.try_wait().unwrap().is_none(), "the render finished before a worker could be killed");
    let status = Command::new("kill").args(["-KILL", &workers[0].to_string()]).status().unwrap();
    assert!(status.success());
    let (code, stderr) = stderr_of(render);
    assert_eq!(code, 1, "{stderr}");
    let hint = stderr.lines().find_map(|l| l.split_once("to go on from them, run: ")).map(|(_, c)| c).expect(&stderr);
    let command = hint.strip_suffix(')').unwrap_or(hint);
    assert!(command.contains("--resume"), "{command}");
    let resumed = Command::new("sh").arg("-c").arg(command).output().unwrap();
    let text = String::from_utf8_lossy(&resumed.stderr);
    assert!(resumed.status.success(), "the hint `{command}` failed: {text}");
    let reference = scratch("hint-reference").join("out");
    let status = Command::new(binary("relight"))
        .args(["render", job().to_str().unwrap(), "--quiet", "--paths", paths, "--out"])
        .arg(&reference)
        .status()
        .unwrap();
    assert!(status.success());
    let (got, expected) = (
        std::fs::read(dir.join("out/radiosity.npy")).unwrap(),
        std::fs::read(reference.join("radiosity.npy")).unwrap(),
    );
    assert!(got == expected, "the resumed render differs from the in-process one");
}

/// 4,095 registrations that never lease (a leaked token, a buggy client) once filled the
/// coordinator's table for good: real workers were refused ("at most 4096 workers") and the job
/// never finished. Now a real worker still joins (the longest silent idle one makes room) and
/// the job ends with the in-process render's bits.
#[test]
fn a_flood_of_idle_registrations_does_not_keep_a_real_worker_out() {
    let dir = scratch("flood");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &["--batch-size", "1000"]);
    runtime().block_on(async {
        let mut client = client_with_token(coordinator.url()).await;
        for _ in 0..4096 {
            client.register(registration("idle")).await.unwrap();
        }
    });
    let w = coordinator.worker(&["--connect-timeout", "20"]);
    assert!(coordinator.finish() == reference(), "radiosity.npy differs after a flood of registrations");
    assert_eq!(stderr_of(w).0, 0);
}

/// Idle connections are closed: 250 that never send a byte and 250 that send HTTP/2's preface
/// and nothing more are all closed by the coordinator within `--idle-seconds 2` (plus two
/// seconds of slack for a loaded machine), while a worker finishes the job through it. They were held through a whole run.
#[test]
fn idle_connections_are_closed() {
    use std::io::{Read, Write};
    let dir = scratch("idle");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &["--idle-seconds", "2"]);
    let preface = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00";
    let opened = Instant::now();
    let mut idle: Vec<std::net::TcpStream> = (0..500)
        .map(|i| {
            let mut stream = std::net::TcpStream::connect(&coordinator.address).unwrap();
            if i % 2 == 1 {
                stream.write_all(preface).unwrap();
            }
            stream
        })
        .collect();
    let w = coordinator.worker(&[]);
    let mut closed_after = Vec::new();
    for (i, stream) in idle.iter_mut().enumerate() {
        stream.set_read_timeout(Some(Duration::from_millis(100))).unwrap();
        let mut buffer = [0u8; 4096];
        loop {
            match stream.read(&mut buffer) {
                Ok(0) => break,
                Ok(_) => continue, // the server's SETTINGS, a ping
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                    assert!(opened.elapsed() < Duration::from_secs(4), "idle connection {i} is open after 4 s");
                }
                Err(_) => break, // reset: closed too
            }
        }
        closed_after.push(opened.elapsed().as_secs_f64());
    }
    let last = closed_after.iter().copied().fold(0.0, f64::max);
    eprintln!("500 idle connections closed within {last:.2} s of opening (--idle-seconds 2)");
    assert!(coordinator.finish() == reference(), "radiosity.npy differs with idle connections held");
    assert_eq!(stderr_of(w).0, 0);
}

/// `serve` on a non-loopback address without TLS says once that the token crosses the network
/// in clear; on loopback, or with TLS, it says nothing.
#[test]
fn a_public_bind_without_tls_warns_once() {
    let dir = scratch("warn");
    let public = Coordinator::start(&dir, "0.0.0.0:0", &[]);
    std::thread::sleep(Duration::from_millis(200));
    let warnings = public.lines.lock().unwrap().iter().filter(|l| l.contains("without TLS")).count();
    assert_eq!(warnings, 1, "{:?}", public.lines.lock().unwrap());
    assert!(public.printed("the token and the job cross the network in clear"));
    drop(public);
    let private = Coordinator::start(&scratch("nowarn"), "127.0.0.1:0", &[]);
    std::thread::sleep(Duration::from_millis(200));
    assert!(!private.printed("without TLS"));
}

/// A worker started with its own key file (an identity of its own) and `env`.
fn keyed_worker(coordinator: &Coordinator, key: &str, env: &[(&str, &str)]) -> Child {
    let mut command = Command::new(binary("relight-worker"));
    command
        .args([
            "--coordinator",
            &coordinator.url(),
            "--threads",
            "1",
            "--quiet",
            "--connect-timeout",
            "60",
            "--token-file",
        ])
        .arg(coordinator.dir.join("token"))
        .arg("--key-file")
        .arg(coordinator.dir.join(format!("{key}.key")))
        .stderr(Stdio::piped());
    for (name, value) in env {
        command.env(name, value);
    }
    command.spawn().expect("start relight-worker")
}

/// The number in "N of its merged results taken back out" of the coordinator's catch line.
fn taken_back(coordinator: &Coordinator) -> Option<u64> {
    let lines = coordinator.lines.lock().unwrap();
    let line = lines.iter().find(|l| l.contains("returned a wrong result"))?;
    line.split("; ")
        .find_map(|part| part.split_once(" of its merged results taken back out of the sum"))?
        .0
        .parse()
        .ok()
}

/// Two healthy workers of their own keys finish the job of `coordinator`, to the in-process bits
/// (`what` went before); `run.json`'s `cluster.verification`.
fn finished_by_healthy_workers(coordinator: Coordinator, what: &str) -> serde_json::Value {
    let healthy = vec![keyed_worker(&coordinator, "a", &[]), keyed_worker(&coordinator, "b", &[])];
    finished_with(coordinator, healthy, what)
}

/// The job of `coordinator` ends, with `healthy` workers exiting 0, to the in-process bits
/// (`what` went before); `run.json`'s `cluster.verification`.
fn finished_with(coordinator: Coordinator, healthy: Vec<Child>, what: &str) -> serde_json::Value {
    let run_json = coordinator.dir.join("out/run.json");
    let out = coordinator.finish();
    assert!(out == reference(), "radiosity.npy differs after {what}");
    for child in healthy {
        let (code, text) = stderr_of(child);
        assert_eq!(code, 0, "a healthy worker failed: {text}");
    }
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(run_json).unwrap()).unwrap();
    run["cluster"]["verification"].clone()
}

/// Issue #25 part 1: a worker that alters every result by one unit (no plausibility bound sees
/// it), alone at first: its first result is in probation, no other identity can audit it, so
/// the coordinator traces it and catches it; the worker is named, told why, exits 5, and is
/// refused when it registers again with its key; two healthy workers then finish the job, and
/// radiosity.npy is byte-identical to the in-process render (its results were taken out).
#[test]
fn a_corrupting_worker_is_caught_blocklisted_for_good_and_leaves_no_trace() {
    let dir = scratch("corrupt-alone");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &["--batch-size", "250"]);
    let bad = keyed_worker(&coordinator, "bad", &[("RELIGHT_FAULT_CORRUPT_EVERY", "1")]);
    let (code, text) = stderr_of(bad);
    assert_eq!(code, 5, "the corrupting worker did not exit as blocklisted: {text}");
    assert!(text.contains("blocklisted") && text.contains("differs from the coordinator's own trace"), "{text}");
    assert!(text.contains("fault injection"), "the fault switch did nothing: {text}");
    let again = keyed_worker(&coordinator, "bad", &[]);
    let (code, text) = stderr_of(again);
    assert_eq!(code, 5, "registering again with the same key was not refused: {text}");
    assert!(text.contains("blocklisted for this run"), "{text}");
    assert!(coordinator.printed("returned a wrong result"), "the coordinator did not name the worker");
    assert!(taken_back(&coordinator).is_some_and(|n| n >= 1), "nothing was taken back out of the sum");
    let verification = finished_by_healthy_workers(coordinator, "a corrupting worker");
    assert_eq!(verification["caught_identities"], 1, "{verification}");
    assert!(verification["revoked_batches"].as_u64().unwrap() >= 1, "{verification}");
}

/// A worker that alters only its third result, among two healthy ones, with a probation of four
/// results: its first two results are right and merged, the third is audited by a healthy
/// worker, the bits differ, the coordinator's own trace decides; the worker's two right results
/// leave the sum with the wrong one (exact integer subtraction) and the job ends with the
/// in-process render's bits.
#[test]
fn a_worker_caught_later_has_all_its_merged_results_taken_back_exactly() {
    let dir = scratch("corrupt-third");
    let coordinator =
        Coordinator::start(&dir, "127.0.0.1:0", &["--batch-size", "250", "--probation", "4", "--audit-budget", "1"]);
    let healthy = [keyed_worker(&coordinator, "a", &[]), keyed_worker(&coordinator, "b", &[])];
    let bad = keyed_worker(&coordinator, "bad", &[("RELIGHT_FAULT_CORRUPT_EVERY", "3")]);
    let (code, text) = stderr_of(bad);
    assert_eq!(code, 5, "the corrupting worker did not exit as blocklisted: {text}");
    let taken = taken_back(&coordinator);
    assert!(taken.is_some_and(|n| n >= 3), "its right results were not taken back with the wrong one: {taken:?}");
    let out = coordinator.finish();
    assert!(out == reference(), "radiosity.npy differs after a corrupting worker");
    for child in healthy {
        assert_eq!(stderr_of(child).0, 0);
    }
}

/// The numbers in "N of its merged results taken back out of the sum, and M of other keys in its
/// ledger shard S of K" of the coordinator's catch line: (N, M, S).
fn taken_back_with_shard(coordinator: &Coordinator) -> Option<(u64, u64, u64)> {
    let lines = coordinator.lines.lock().unwrap();
    let line = lines.iter().find(|l| l.contains("returned a wrong result"))?;
    let (own, rest) = line.split_once(" of its merged results taken back out of the sum, and ")?;
    let own = own.rsplit("; ").next()?.parse().ok()?;
    let (mates, rest) = rest.split_once(" of other keys in its ledger shard ")?;
    let shard = rest.split_once(" of ")?.0.parse().ok()?;
    Some((own, mates.parse().ok()?, shard))
}

/// Starts a keyed worker and waits (60 s at most) until the coordinator (started with
/// `--metrics`) counts `joined` workers alive: so that identities are numbered in the order the
/// workers are started.
fn joined_keyed_worker(coordinator: &Coordinator, key: &str, env: &[(&str, &str)], joined: usize) -> Child {
    let child = keyed_worker(coordinator, key, env);
    let deadline = Instant::now() + Duration::from_secs(60);
    while !(coordinator.metric("relight_workers_alive") >= joined as f64) {
        assert!(Instant::now() < deadline, "worker {key} did not join within 60 s");
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

/// More keys than ledger shards (`relight_cluster::ledger::SHARDS`, 4): five healthy workers of
/// their own keys and a corrupting one, the fifth key, which shares shard 0 with the first. Caught,
/// it takes back its shard's results, its own and the first healthy key's (traced again), the
/// other shards' stay, the first healthy worker goes on merging and finishes, and radiosity.npy is
/// the in-process render's bytes.
#[test]
fn with_more_keys_than_shards_a_catch_retraces_its_shard_and_ends_with_the_same_bits() {
    let dir = scratch("corrupt-shards");
    let flags = ["--batch-size", "250", "--probation", "4", "--audit-budget", "1", "--metrics", "127.0.0.1:0"];
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &flags);
    let mut healthy: Vec<Child> =
        (1..=4).map(|i| joined_keyed_worker(&coordinator, &format!("h{i}"), &[], i)).collect();
    let bad = joined_keyed_worker(&coordinator, "bad", &[("RELIGHT_FAULT_CORRUPT_EVERY", "3")], 5);
    healthy.push(joined_keyed_worker(&coordinator, "h5", &[], 6));
    let (code, text) = stderr_of(bad);
    assert_eq!(code, 5, "the corrupting worker did not exit as blocklisted: {text}");
    let taken = taken_back_with_shard(&coordinator);
    let Some((own, mates, shard)) = taken else { panic!("no catch line with its shard: {taken:?}") };
    assert_eq!(shard, 0, "the fifth key is in shard (5 - 1) mod 4");
    assert!(own >= 3 && mates >= 1, "its shard was not taken back: {own} of its own, {mates} of its shard-mate's");
    eprintln!("caught in shard {shard}: {own} of its results and {mates} of its shard-mate's taken back, traced again");
    let verification = finished_with(coordinator, healthy, "a catch in a shared shard");
    assert_eq!(verification["caught_identities"], 1, "{verification}");
    assert!(verification["revoked_batches"].as_u64().unwrap() >= own + mates, "{verification}");
}

/// The frame-by-frame ledger's riskiest path, end to end: a windowed reuse job (`reuse_window = 2`
/// on the convex room's 8 frames: each batch reaches its position's frame and two either side) in
/// small batches, so frames are written while later batches are open; six keys, the fifth joining
/// once a frame is written and corrupting its 12th result (so caught late, every result audited),
/// sharing ledger shard 0 with the first. Its shard takes back its held frames whole, and reopens its batches, some of
/// them partly written (first frames written and kept final, the rest held: traced again they add
/// their held frames alone); radiosity.npy is the in-process render's bytes, the caught key is
/// named, and run.json counts the partly written batches reopened.
#[test]
fn a_late_catch_in_a_window_reopens_partly_written_batches_and_ends_with_the_same_bits() {
    let dir = scratch("corrupt-window");
    let job = job_copy(&dir, in_job("method = \"reuse\"\n", "method = \"reuse\"\nreuse_window = 2\n"));
    // Four times the paths of the other tests: the corrupting key joins after a frame is written,
    // and the job must still be running well after that.
    let paths = "48000";
    let expected = relight_tests::in_process_radiosity(&job, paths, &scratch("corrupt-window-reference"));
    let flags = ["--batch-size", "500", "--probation", "4", "--audit-rate", "1", "--audit-budget", "1"];
    let metrics = ["--metrics", "127.0.0.1:0"];
    let coordinator = Coordinator::start_job(&job, &dir, "127.0.0.1:0", paths, &[&flags[..], &metrics[..]].concat());
    let mut healthy: Vec<Child> =
        (1..=4).map(|i| joined_keyed_worker(&coordinator, &format!("h{i}"), &[], i)).collect();
    // The corrupting key joins once a frame is written (so its catch comes after, while batches of
    // its shard whose first frames were written are held), and alters its 12th result.
    let deadline = Instant::now() + Duration::from_secs(60);
    while !(coordinator.metric("relight_frames_written") >= 1.0) {
        assert!(Instant::now() < deadline, "no frame was written within 60 s");
        std::thread::sleep(Duration::from_millis(10));
    }
    let bad = joined_keyed_worker(&coordinator, "bad", &[("RELIGHT_FAULT_CORRUPT_EVERY", "12")], 5);
    healthy.push(joined_keyed_worker(&coordinator, "h5", &[], 6));
    let (code, text) = stderr_of(bad);
    assert_eq!(code, 5, "the corrupting worker did not exit as blocklisted: {text}");
    assert!(text.contains("fault injection: result 12 "), "the fault switch did nothing: {text}");
    let Some((own, mates, shard)) = taken_back_with_shard(&coordinator) else { panic!("no catch line") };
    assert_eq!(shard, 0, "the fifth key is in shard (5 - 1) mod 4");
    let caught_line = coordinator.lines.lock().unwrap().iter().find(|l| l.contains("returned a wrong result")).cloned();
    eprintln!("{}", caught_line.unwrap());
    let run_json = coordinator.dir.join("out/run.json");
    let out = coordinator.finish();
    assert!(out == expected, "radiosity.npy differs from the in-process render after a catch in a window");
    for child in healthy {
        let (code, text) = stderr_of(child);
        assert_eq!(code, 0, "a healthy worker failed: {text}");
    }
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(run_json).unwrap()).unwrap();
    let verification = &run["cluster"]["verification"];
    assert_eq!(verification["caught_identities"], 1, "{verification}");
    assert!(verification["revoked_batches"].as_u64().unwrap() >= own + mates, "{verification}");
    let partly = verification["revoked_partly_written"].as_u64().unwrap();
    assert!(partly >= 1, "no partly written batch was reopened: the path was not exercised: {verification}");
}

/// Issue #26 with #25: the coordinator re-traces audited batches itself, and must trace them as
/// the job samples. A job file that says `sampling = "mc"`, served with `--sampling qmc` (the
/// override the workers get through the job reply), one worker (so no other identity can audit
/// it: the coordinator traces every audit) and every result audited: no dispute, nobody caught,
/// and the in-process render's bits (of the job as shipped, qmc by default).
#[test]
fn a_qmc_job_with_every_result_audited_by_the_coordinator_ends_with_no_dispute() {
    let dir = scratch("qmc-audited");
    let job = job_copy(&dir, in_job("seed = 1\n", "seed = 1\nsampling = \"mc\"\n"));
    let flags = ["--batch-size", "1000", "--sampling", "qmc", "--probation", "1000", "--audit-budget", "1"];
    let coordinator = Coordinator::start_job(&job, &dir, "127.0.0.1:0", PATHS, &flags);
    let only = keyed_worker(&coordinator, "only", &[]);
    let run_json = dir.join("out/run.json");
    let out = coordinator.finish();
    let (code, text) = stderr_of(only);
    assert_eq!(code, 0, "the worker failed: {text}");
    assert!(out == reference(), "radiosity.npy differs from the in-process qmc render");
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(run_json).unwrap()).unwrap();
    assert_eq!(run["sampling"], "qmc", "{run}");
    let verification = &run["cluster"]["verification"];
    assert!(verification["traced_by_coordinator"].as_u64().unwrap() >= 8, "{verification}");
    assert_eq!(verification["disputes"], 0, "{verification}");
    assert_eq!(verification["caught_identities"], 0, "{verification}");
}

/// The checkpoint at `path`, if one is there and reads.
fn read_checkpoint(path: &Path) -> Option<relight_cluster::checkpoint::Checkpoint> {
    relight_cluster::checkpoint::decode(&std::fs::read(path).ok()?).ok()
}

/// Waits (60 s at most) for a checkpoint at `path` that `ready` accepts, and returns it.
fn wait_for_checkpoint(
    path: &Path,
    what: &str,
    ready: impl Fn(&relight_cluster::checkpoint::Checkpoint) -> bool,
) -> relight_cluster::checkpoint::Checkpoint {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        if let Some(checkpoint) = read_checkpoint(path).filter(|c| ready(c)) {
            return checkpoint;
        }
        assert!(Instant::now() < deadline, "no checkpoint {what} within 60 s");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Issue #25, checkpoint format 06: a coordinator killed while a corrupting worker's results are
/// merged but not yet audited (a registered identity that never leases makes the coordinator wait
/// a third of the 30 s lease before tracing the audits itself), then resumed: the checkpoint kept
/// each batch's author, the open audits and the ledger, so the resumed coordinator traces the
/// audits, catches the key and takes every one of its results in the held frames back out of the
/// sum exactly. Killed again once the catch is checkpointed and resumed once more, the key is
/// still refused (exit 5). Healthy workers then finish with the in-process bits.
#[test]
fn a_corrupting_worker_is_caught_after_a_coordinator_kill_and_stays_caught_after_another() {
    let dir = scratch("corrupt-resume");
    let checkpoint = dir.join("out/checkpoint.bin");
    let flags = [
        "--batch-size",
        "1000",
        "--lease-seconds",
        "30",
        "--probation",
        "1000",
        "--audit-budget",
        "1",
        "--checkpoint-seconds",
        "0.1",
    ];
    let first = Coordinator::start(&dir, "127.0.0.1:0", &flags);
    let address = first.address.clone();
    runtime().block_on(async {
        let mut client = client_with_token(first.url()).await;
        let auditor = RegisterRequest { worker_key: b"an auditor that never leases".to_vec(), ..registration("idle") };
        client.register(auditor).await.expect("registers");
    });
    let bad = keyed_worker(&first, "bad", &[("RELIGHT_FAULT_CORRUPT_EVERY", "1")]);
    let by_bad = |c: &relight_cluster::checkpoint::Checkpoint| c.done.iter().filter(|b| b.author != 0).count();
    let before = wait_for_checkpoint(&checkpoint, "with 3 unaudited results", |c| {
        by_bad(c) >= 3 && c.trust.audits.len() >= 3 && !c.ledger.is_empty()
    });
    drop(first); // SIGKILL, with the corrupting worker's results in the sum
    let mut resuming = flags.to_vec();
    resuming.push("--resume");
    let second = Coordinator::start(&dir, &address, &resuming);
    let (code, text) = stderr_of(bad);
    assert_eq!(code, 5, "the corrupting worker was not caught after the resume: {text}");
    let taken = taken_back(&second);
    assert!(
        taken.is_some_and(|n| n as usize >= by_bad(&before)),
        "its {} results in the resumed checkpoint were not all taken back: {taken:?}",
        by_bad(&before)
    );
    wait_for_checkpoint(&checkpoint, "with the caught key", |c| c.trust.identities.iter().any(|i| i.caught.is_some()));
    drop(second); // SIGKILL again: the blocklist must survive this one
    let third = Coordinator::start(&dir, &address, &resuming);
    let (code, text) = stderr_of(keyed_worker(&third, "bad", &[]));
    assert_eq!(code, 5, "the caught key registered again after a resume: {text}");
    assert!(text.contains("blocklisted for this run") && text.contains("differs from the coordinator's own trace"));
    let verification = finished_by_healthy_workers(third, "a corrupting worker and two coordinator kills");
    assert_eq!(verification["caught_identities"], 1, "{verification}");
    let _ = std::fs::remove_dir_all(&dir);
}
