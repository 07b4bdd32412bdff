//! The cluster over a real network: the coordinator and two workers each in a network namespace
//! of their own, joined by veth links through a middle namespace where `netproxy` delays every
//! chunk 25 ms each way (50 ms more round trip), stalls some connections and resets others
//! (seeded); one worker's link goes down for longer than its lease and comes back. radiosity.npy
//! must be byte-identical to the in-process render. Prints the wall time against the same run on
//! loopback, the leases lost and the bytes resent (one `netns-summary:` JSON line, read by
//! docs/bench/cluster.py).
//!
//! Needs root and `ip netns` (CI runs as root); elsewhere it says why and skips. The namespaces
//! have names of their own per run (`rl<pid>-...`) and are deleted however the test ends.

use relight_tests::binary;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const TOKEN: &str = "netns-token-0123456789abcdef";
const PATHS: &str = "12000";
const BATCH: &str = "500";
const LEASE_SECONDS: f64 = 2.0;
/// The partitioned worker's link is down this long (more than a lease).
const PARTITION: Duration = Duration::from_secs(5);
/// The partition starts this long after the workers do (mid-run: the run takes longer).
const PARTITION_AFTER: Duration = Duration::from_secs(3);
const COORDINATOR: &str = "10.77.0.1:7878";
const PROXY_PORT: u16 = 7000;

fn job() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room/job.toml")
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip").args(args).output().map_err(|e| format!("cannot run ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

/// The namespaces of one run: coordinator, middle (the proxy), two workers. Deleted on drop.
struct Net {
    coordinator: String,
    middle: String,
    workers: [String; 2],
}

impl Net {
    fn names(&self) -> Vec<&String> {
        [&self.coordinator, &self.middle].into_iter().chain(&self.workers).collect()
    }

    /// Makes the namespaces and links: coordinator 10.77.0.1 -- 10.77.0.2 middle; worker k
    /// 10.77.k.2 -- 10.77.k.1 middle (k = 1, 2). No routing between them: only the proxy joins.
    fn make() -> Result<Net, String> {
        let prefix = format!("rl{}", std::process::id());
        let net = Net {
            coordinator: format!("{prefix}-c"),
            middle: format!("{prefix}-m"),
            workers: [format!("{prefix}-w1"), format!("{prefix}-w2")],
        };
        for name in net.names() {
            ip(&["netns", "add", name])?;
            ip(&["-n", name, "link", "set", "lo", "up"])?;
        }
        net.link("m0", &net.coordinator, "c0", 0)?;
        for (k, worker) in net.workers.iter().enumerate() {
            net.link(&format!("m{}", k + 1), worker, "w0", k + 1)?;
        }
        Ok(net)
    }

    /// A veth pair from the middle (`ours`, 10.77.subnet.x) to `other` (`theirs`).
    fn link(&self, ours: &str, other: &str, theirs: &str, subnet: usize) -> Result<(), String> {
        let (middle_address, other_address) = match subnet {
            0 => ("10.77.0.2/24".to_string(), "10.77.0.1/24".to_string()),
            k => (format!("10.77.{k}.1/24"), format!("10.77.{k}.2/24")),
        };
        ip(&["-n", &self.middle, "link", "add", "name", ours, "type", "veth", "peer", "name", theirs, "netns", other])?;
        ip(&["-n", &self.middle, "addr", "add", &middle_address, "dev", ours])?;
        ip(&["-n", other, "addr", "add", &other_address, "dev", theirs])?;
        ip(&["-n", &self.middle, "link", "set", ours, "up"])?;
        ip(&["-n", other, "link", "set", theirs, "up"])
    }

    fn run(&self, namespace: &str, program: &Path) -> Command {
        let mut command = Command::new("ip");
        command.args(["netns", "exec", namespace]).arg(program);
        command
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for name in self.names() {
            let _ = ip(&["netns", "del", name]);
        }
    }
}

/// A child killed when dropped.
struct Process(Child);

impl Drop for Process {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `relight serve` from `command` (everything but its listen flag) and waits until it
/// listens; returns it and the address.
fn serve(mut command: Command, dir: &Path, listen: &str) -> (Process, String) {
    command
        .args([
            "serve",
            job().to_str().unwrap(),
            "--quiet",
            "--paths",
            PATHS,
            "--batch-size",
            BATCH,
            "--listen",
            listen,
        ])
        .args(["--lease-seconds", &LEASE_SECONDS.to_string(), "--token-file"])
        .arg(dir.join("token"))
        .arg("--out")
        .arg(dir.join("out"));
    let mut child = command.stderr(Stdio::piped()).spawn().expect("start relight serve");
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines().map_while(Result::ok);
    let address = lines.find_map(|l| l.strip_prefix("relight: listening on ").map(str::to_string));
    std::thread::spawn(move || lines.for_each(|l| eprintln!("serve: {l}")));
    (Process(child), address.expect("relight serve listens"))
}

fn worker(mut command: Command, url: &str, dir: &Path) -> Process {
    command.args(["--coordinator", url, "--threads", "1", "--quiet", "--connect-timeout", "60", "--token-file"]);
    Process(command.arg(dir.join("token")).spawn().expect("start relight-worker"))
}

/// Waits for `relight serve` to exit 0; returns the wall seconds since `start`.
fn finish(serve: &mut Process, start: Instant, what: &str) -> f64 {
    let deadline = start + Duration::from_secs(150);
    loop {
        if let Some(status) = serve.0.try_wait().unwrap() {
            assert!(status.success(), "{what}: relight serve failed ({status})");
            return start.elapsed().as_secs_f64();
        }
        assert!(Instant::now() < deadline, "{what}: the job did not finish within 150 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn scratch(name: &str) -> PathBuf {
    relight_tests::scratch_with_token("netns", name, TOKEN)
}

/// The same job, coordinator and two workers on loopback: the wall time to compare with.
fn loopback_seconds(expected: &[u8]) -> f64 {
    let dir = scratch("loopback");
    let start = Instant::now();
    let (mut coordinator, address) = serve(Command::new(binary("relight")), &dir, "127.0.0.1:0");
    let _workers: Vec<Process> =
        (0..2).map(|_| worker(Command::new(binary("relight-worker")), &format!("http://{address}"), &dir)).collect();
    let seconds = finish(&mut coordinator, start, "loopback");
    assert!(std::fs::read(dir.join("out/radiosity.npy")).unwrap() == expected, "loopback: radiosity.npy differs");
    seconds
}

fn cluster_report(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("out/run.json")).expect("run.json");
    serde_json::from_str::<serde_json::Value>(&text).expect("run.json is JSON")["cluster"].clone()
}

#[test]
fn a_delayed_lossy_partitioned_network_gives_the_same_bits() {
    let net = match Net::make() {
        Ok(net) => net,
        Err(why) => {
            eprintln!("netns: skipped: cannot make network namespaces ({why}); run as root with iproute2");
            return;
        }
    };
    let expected = relight_tests::in_process_radiosity(&job(), PATHS, &scratch("reference"));
    let loopback = loopback_seconds(&expected);
    let dir = scratch("net");
    let stats = dir.join("proxy.json");
    let mut proxy = net.run(&net.middle, &binary("netproxy"));
    proxy.args(["--to", COORDINATOR, "--seed", "7", "--delay-ms", "25", "--stats"]).arg(&stats);
    for k in 1..=2 {
        proxy.args(["--listen", &format!("10.77.{k}.1:{PROXY_PORT}")]);
    }
    let _proxy = Process(proxy.spawn().expect("start netproxy"));
    let start = Instant::now();
    let (mut coordinator, _) = serve(net.run(&net.coordinator, &binary("relight")), &dir, COORDINATOR);
    let _workers: Vec<Process> = (1..=2)
        .map(|k| {
            let url = format!("http://10.77.{k}.1:{PROXY_PORT}");
            worker(net.run(&net.workers[k - 1], &binary("relight-worker")), &url, &dir)
        })
        .collect();
    std::thread::sleep(PARTITION_AFTER);
    assert!(coordinator.0.try_wait().unwrap().is_none(), "the job ended before the partition: make it longer");
    ip(&["-n", &net.middle, "link", "set", "m1", "down"]).expect("partition worker 1");
    std::thread::sleep(PARTITION);
    ip(&["-n", &net.middle, "link", "set", "m1", "up"]).expect("heal worker 1");
    let seconds = finish(&mut coordinator, start, "netns");
    assert!(std::fs::read(dir.join("out/radiosity.npy")).unwrap() == expected, "netns: radiosity.npy differs");
    let report = cluster_report(&dir);
    let lost = report["expired_leases"].as_u64().unwrap_or(0);
    assert!(lost > 0, "a partition longer than the lease lost no lease: {report}");
    std::thread::sleep(Duration::from_millis(600)); // the proxy's last counts
    let proxy: serde_json::Value =
        std::fs::read_to_string(&stats).ok().and_then(|t| serde_json::from_str(&t).ok()).unwrap_or_default();
    let summary = serde_json::json!({
        "wall_seconds": seconds, "loopback_seconds": loopback, "leases_lost": lost,
        "received_bytes": report["received_bytes"], "resent_bytes": report["resent_bytes"],
        "duplicates": report["duplicate_results"], "refused": report["refused_results"],
        "proxy": proxy, "partition_seconds": PARTITION.as_secs_f64(), "lease_seconds": LEASE_SECONDS,
    });
    println!("netns-summary: {summary}");
}
