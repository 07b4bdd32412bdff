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
    let dir = std::env::temp_dir().join(format!("relight-cluster-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("token"), TOKEN).unwrap();
    dir
}

/// The in-process render of the same job: the bits every cluster run must reproduce.
fn reference() -> Vec<u8> {
    static REFERENCE: Mutex<Option<Vec<u8>>> = Mutex::new(None);
    let mut cached = REFERENCE.lock().unwrap();
    cached
        .get_or_insert_with(|| {
            let dir = scratch("reference");
            let status = Command::new(binary("relight"))
                .args(["render", job().to_str().unwrap(), "--quiet", "--paths", PATHS, "--out"])
                .arg(dir.join("out"))
                .status()
                .unwrap();
            assert!(status.success());
            std::fs::read(dir.join("out/radiosity.npy")).unwrap()
        })
        .clone()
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
        let address = rx.recv_timeout(Duration::from_secs(30)).expect("the coordinator listens");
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
    }
}

/// Classical batches carry only their own frames over the wire; the sum is still the same bits.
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
    let bytes = std::fs::read(path).ok()?;
    Some(u64::from_le_bytes(bytes.get(120..128)?.try_into().ok()?))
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
        let deadline = Instant::now() + Duration::from_secs(60);
        while !checkpoint_frames_written(&checkpoint).is_some_and(|f| f >= least) {
            assert!(Instant::now() < deadline, "no checkpoint with {least} frames written within 60 s");
            std::thread::sleep(Duration::from_millis(5));
        }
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

#[test]
fn forged_and_wrong_shaped_results_are_refused() {
    let dir = scratch("forged");
    let coordinator = Coordinator::start(&dir, "127.0.0.1:0", &["--batch-size", "1000"]);
    runtime().block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(coordinator.url()).unwrap().connect().await.unwrap();
        let bearer: tonic::metadata::MetadataValue<_> = format!("Bearer {TOKEN}").parse().unwrap();
        let mut client = CoordinatorClient::with_interceptor(channel, move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", bearer.clone());
            Ok(r)
        });
        let me = client
            .register(RegisterRequest {
                protocol_version: relight_proto::PROTOCOL_VERSION,
                engine_version: relight_engine::ENGINE_VERSION.into(),
                name: "forger".into(),
                threads: 1,
                capabilities: vec![],
            })
            .await
            .unwrap()
            .into_inner()
            .worker_id;
        let old = client
            .register(RegisterRequest {
                protocol_version: 0,
                engine_version: "0.0.0".into(),
                name: "old".into(),
                threads: 1,
                capabilities: vec![],
            })
            .await
            .unwrap_err();
        assert_eq!(old.code(), tonic::Code::FailedPrecondition);
        let batch = client
            .lease(LeaseRequest { worker_id: me, max_batches: 1, working_on: vec![] })
            .await
            .unwrap()
            .into_inner()
            .batches[0]
            .clone();
        let (patches, frames) = (600u64, 8u64);
        let good_stats = Stats { paths: batch.end - batch.start, rays_nearest: 10, hits: 10, ..Default::default() };
        let result = |batch_id: u64, patches: u64, values: Vec<u64>, stats: Stats| ResultChunk {
            worker_id: me,
            batch_id,
            chunk_index: 0,
            chunk_count: 1,
            patches,
            frames,
            frame_offset: 0,
            offset: 0,
            values,
            stats: Some(stats),
        };
        let full = (patches * frames * 3) as usize;
        let cases = vec![
            ("wrong shape", result(batch.id, patches + 1, vec![0; full], good_stats)),
            ("not leased", result(batch.id + 1, patches, vec![0; full], good_stats)),
            ("too few values", result(batch.id, patches, vec![0; 10], good_stats)),
            (
                "overflowing values",
                result(
                    batch.id,
                    patches,
                    {
                        let mut v = vec![0; full];
                        v[5] = u64::MAX;
                        v
                    },
                    good_stats,
                ),
            ),
            ("wrong path count", result(batch.id, patches, vec![0; full], Stats { paths: 1, ..good_stats })),
        ];
        for (what, chunk) in cases {
            let err = client.submit(tokio_stream::iter(vec![chunk])).await.expect_err(what);
            assert_eq!(err.code(), tonic::Code::InvalidArgument, "{what}: {err:?}");
        }
    });
    // The forger's batch is re-leased when its lease expires; a real worker finishes the job.
    assert!(coordinator.printed("refused a result"), "refusals are logged");
    drop(coordinator);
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
