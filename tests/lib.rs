//! Shared helpers of relight's test suite: small generated scenes, in-process renders and the
//! statistics the Monte Carlo checks use. The tests themselves are the `[[test]]` files here.

use relight_engine::{Bundle, Overrides, Partial, Renderer, Sampling};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The six walls of the unit cube `[0,1]^3`, each split into `k x k` quads, normals inward.
/// Materials: `floor`, `ceiling`, `wall0` .. `wall3`.
pub fn box_room_obj(k: usize) -> String {
    let cell = |i: usize, j: usize| {
        let at = |di: usize, dj: usize| ((i + di) as f32 / k as f32, (j + dj) as f32 / k as f32);
        vec![at(0, 0), at(1, 0), at(1, 1), at(0, 1)]
    };
    box_room_with_faces(&(0..k * k).map(|c| cell(c % k, c / k)).collect::<Vec<_>>())
}

/// The unit room with every wall made of the faces `faces`: polygons in the wall's coordinates
/// `(s, t)` in `[0, 1]^2`, counter-clockwise (`s` along the wall's first edge, `t` its second).
pub fn box_room_with_faces(faces: &[Vec<(f32, f32)>]) -> String {
    let mut obj = String::from("mtllib room.mtl\n");
    let mut vertices = 0usize;
    // (material, origin, edge a, edge b): a x b points into the room.
    let walls: [(&str, [f32; 3], [f32; 3], [f32; 3]); 6] = [
        ("floor", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
        ("ceiling", [0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        ("wall0", [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
        ("wall1", [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
        ("wall2", [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]),
        ("wall3", [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]),
    ];
    for (material, o, a, b) in walls {
        obj.push_str(&format!("usemtl {material}\n"));
        for face in faces {
            for &(s, t) in face {
                let p: [f32; 3] = std::array::from_fn(|axis| o[axis] + s * a[axis] + t * b[axis]);
                obj.push_str(&format!("v {} {} {}\n", p[0], p[1], p[2]));
            }
            let indices: Vec<String> = (1..=face.len()).map(|i| (vertices + i).to_string()).collect();
            obj.push_str(&format!("f {}\n", indices.join(" ")));
            vertices += face.len();
        }
    }
    obj
}

/// `obj` with every vertex line's coordinates rewritten by `write` (which returns the text of
/// the three coordinates).
pub fn map_vertices(obj: &str, write: impl Fn([f64; 3]) -> String) -> String {
    obj.lines()
        .map(|line| match line.strip_prefix("v ") {
            Some(rest) => {
                let v: Vec<f64> = rest.split(' ').map(|x| x.parse().unwrap()).collect();
                format!("v {}\n", write([v[0], v[1], v[2]]))
            }
            None => format!("{line}\n"),
        })
        .collect()
}

/// An MTL for [`box_room_obj`] with the given reflectance per material.
pub fn box_room_mtl(floor: [f32; 3], ceiling: [f32; 3], walls: [[f32; 3]; 4]) -> String {
    let mut mtl = String::new();
    let entries = [
        ("floor", floor),
        ("ceiling", ceiling),
        ("wall0", walls[0]),
        ("wall1", walls[1]),
        ("wall2", walls[2]),
        ("wall3", walls[3]),
    ];
    for (name, kd) in entries {
        mtl.push_str(&format!("newmtl {name}\nKd {} {} {}\n", kd[0], kd[1], kd[2]));
    }
    mtl
}

/// A grey room: every surface `rho`.
pub fn grey_mtl(rho: f32) -> String {
    box_room_mtl([rho; 3], [rho; 3], [[rho; 3]; 4])
}

/// A coloured room with distinct reflectances (mean about 0.5).
pub fn coloured_mtl() -> String {
    box_room_mtl([0.5, 0.5, 0.5], [0.7, 0.7, 0.7], [[0.6, 0.4, 0.3], [0.3, 0.6, 0.4], [0.4, 0.3, 0.6], [0.6, 0.6, 0.6]])
}

/// A job + scene held in memory, named as if it were `tests/<name>/job.toml`.
pub fn bundle(name: &str, job: &str, obj: &str, mtl: &str) -> Bundle {
    let mut files = BTreeMap::new();
    files.insert("room.obj".to_string(), obj.to_string());
    files.insert("room.mtl".to_string(), mtl.to_string());
    Bundle { job_path: PathBuf::from(format!("(test)/{name}/job.toml")), job_text: job.to_string(), files }
}

/// A job file for `room.obj` with the given method, paths, seed and light `[light]` body.
pub fn job_text(method: &str, paths: u64, seed: u64, extra: &str, light: &str) -> String {
    format!("scene = \"room.obj\"\nmethod = \"{method}\"\npaths = {paths}\nseed = {seed}\n{extra}\n[light]\n{light}\n")
}

/// Light positions under the ceiling of the unit room.
pub fn ceiling_light(positions: &[[f32; 3]]) -> String {
    let list: Vec<String> = positions.iter().map(|p| format!("[{}, {}, {}]", p[0], p[1], p[2])).collect();
    format!("u = [0.2, 0.0, 0.0]\nv = [0.0, 0.0, 0.2]\npower = [10.0, 10.0, 10.0]\npositions = [{}]\n", list.join(", "))
}

/// Prepares a renderer for a bundle (panics with the input error: tests use valid input).
pub fn renderer(bundle: &Bundle) -> Renderer {
    let job = bundle.job().unwrap_or_else(|e| panic!("{e}"));
    relight_engine::prepare(bundle, &job).unwrap_or_else(|e| panic!("{e}"))
}

/// Traces every path of the job on a pool of `threads` threads, in batches of `batch` ids.
pub fn trace(renderer: &Renderer, threads: usize, batch: u64) -> Partial {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("a thread pool");
    let total = renderer.total_paths();
    let mut sum = Partial::zeroed(renderer.rows(), renderer.frames());
    let mut start = 0;
    while start < total {
        let end = (start + batch).min(total);
        sum.merge(&pool.install(|| renderer.trace_range(start..end, None)));
        start = end;
    }
    assert!(!sum.overflowed);
    sum
}

/// Irradiance per frame and patch, `[frame][patch][channel]` flattened, from a full trace.
pub fn irradiance(bundle: &Bundle) -> (Renderer, Vec<f64>) {
    let r = renderer(bundle);
    let partial = trace(&r, 2, 1 << 40);
    let h = r.irradiance(&partial);
    (r, h)
}

/// Mean and standard error per element over independent estimates.
pub fn mean_and_error(runs: &[Vec<f64>]) -> (Vec<f64>, Vec<f64>) {
    let k = runs.len() as f64;
    let n = runs[0].len();
    let mut mean = vec![0.0; n];
    let mut error = vec![0.0; n];
    for i in 0..n {
        let m = runs.iter().map(|r| r[i]).sum::<f64>() / k;
        let var = runs.iter().map(|r| (r[i] - m).powi(2)).sum::<f64>() / (k - 1.0);
        mean[i] = m;
        error[i] = (var / k).sqrt();
    }
    (mean, error)
}

/// z-scores of an estimate against a reference, given standard errors (elements with zero
/// error and zero difference are skipped).
pub fn z_scores(estimate: &[f64], error: &[f64], reference: &[f64]) -> Vec<f64> {
    estimate
        .iter()
        .zip(error)
        .zip(reference)
        .filter(|((e, s), r)| **s > 0.0 || (**e - **r).abs() > 0.0)
        .map(|((e, s), r)| (e - r) / s.max(1e-300))
        .collect()
}

/// Root-mean-square relative error of `estimate` against `reference` over elements where the
/// reference is positive.
pub fn rms_relative_error(estimate: &[f64], reference: &[f64]) -> f64 {
    let pairs: Vec<f64> =
        estimate.iter().zip(reference).filter(|(_, r)| **r > 0.0).map(|(e, r)| ((e - r) / r).powi(2)).collect();
    (pairs.iter().sum::<f64>() / pairs.len() as f64).sqrt()
}

/// A fresh scratch folder `<suite>-<name>` under [`scratch_root`], holding a `token` file with
/// `token`.
pub fn scratch_with_token(suite: &str, name: &str, token: &str) -> PathBuf {
    let dir = scratch_dir(&format!("{suite}-{name}"));
    std::fs::write(dir.join("token"), token).unwrap();
    dir
}

/// This test process's scratch root, `relight-tests-<pid>` in the temporary folder. Its first use
/// removes the roots of test processes that have ended: their files are kept only for looking at
/// a failure, until the next test run starts, so runs do not pile up (they once left 11 GB in
/// /tmp on the team's machine).
pub fn scratch_root() -> &'static Path {
    static ROOT: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    ROOT.get_or_init(|| {
        remove_roots_of_ended_test_processes();
        let root = std::env::temp_dir().join(format!("relight-tests-{}", std::process::id()));
        std::fs::create_dir_all(&root).unwrap();
        root
    })
}

fn remove_roots_of_ended_test_processes() {
    let Ok(entries) = std::fs::read_dir(std::env::temp_dir()) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name();
        let pid = name.to_str().and_then(|n| n.strip_prefix("relight-tests-")).and_then(|p| p.parse::<u32>().ok());
        if pid.is_some_and(|pid| pid != std::process::id() && !process_runs(pid)) {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Whether process `pid` still runs (signal 0 checks without sending; EPERM: it runs as another
/// user).
#[cfg(unix)]
fn process_runs(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else { return true };
    // SAFETY: kill with signal 0 sends nothing; it only checks that the process exists.
    let exists = unsafe { libc::kill(pid, 0) } == 0;
    exists || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Elsewhere nothing is removed.
#[cfg(not(unix))]
fn process_runs(_pid: u32) -> bool {
    true
}

/// `relight render JOB --paths PATHS` in one process, into `dir/out`; its radiosity.npy bytes.
pub fn in_process_radiosity(job: &std::path::Path, paths: &str, dir: &std::path::Path) -> Vec<u8> {
    let status = std::process::Command::new(binary("relight"))
        .args(["render", job.to_str().unwrap(), "--quiet", "--paths", paths, "--out"])
        .arg(dir.join("out"))
        .status()
        .unwrap();
    assert!(status.success(), "the in-process render failed");
    std::fs::read(dir.join("out/radiosity.npy")).unwrap()
}

/// The path of a built binary of this workspace (built by `cargo test` for the test crates).
pub fn binary(name: &str) -> PathBuf {
    let mut dir = std::env::current_exe().expect("the test's own path");
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir.join(name)
}

/// `blocks` independent estimates of the irradiance, each scaled to a full-job estimate; their
/// spread gives honest standard errors. With `sampling = "mc"`: disjoint blocks of path indices
/// `p` (each block spans every position `j`, as the reuse estimator needs). With `"qmc"` blocks
/// of one scrambled sequence are not independent (together they are better stratified than each
/// alone, so their spread overstates the error of their mean: the direct-term check measured
/// mean z^2 0.48 and failed), so the estimates are independent scrambles instead: renders of
/// `paths / blocks` paths seeded [`replica_seed`]`(seed, k)`, with the window the job's
/// renderer chose. Scenes at the world's origin only (see [`estimates`]).
pub fn block_estimates(renderer: &Renderer, blocks: u64) -> Vec<Vec<f64>> {
    let n_paths = renderer.settings.paths;
    assert!(n_paths % blocks == 0, "paths must divide into blocks");
    let size = n_paths / blocks;
    if renderer.settings.sampling == Sampling::Qmc {
        assert_eq!(renderer.scene.origin, glam::DVec3::ZERO, "replicas of a renderer need a scene at the origin");
        return (0..blocks)
            .map(|k| {
                let settings = relight_engine::Settings {
                    seed: replica_seed(renderer.settings.seed, k),
                    paths: size,
                    auto_window: false,
                    ..renderer.settings
                };
                let r = Renderer::new(renderer.scene.clone(), renderer.light.clone(), settings);
                r.irradiance(&trace(&r, 2, 1 << 40))
            })
            .collect();
    }
    (0..blocks)
        .map(|b| {
            let mut partial = Partial::zeroed(renderer.rows(), renderer.frames());
            for j in 0..renderer.frames() as u64 {
                let start = j * n_paths + b * size;
                partial.merge(&renderer.trace_range(start..start + size, None));
            }
            renderer.irradiance(&partial).into_iter().map(|h| h * blocks as f64).collect()
        })
        .collect()
}

/// Independent estimates of the irradiance for a check's standard errors, each a full-job
/// estimate, and the renderer of the whole job: [`block_estimates`] of it, except for a scene
/// far from the origin under `sampling = "qmc"`, whose replicas are renders of the job itself
/// reseeded with [`replica_seed`] (a renderer's light is already in the scene's coordinates).
pub fn estimates(bundle: &Bundle, count: u64) -> (Renderer, Vec<Vec<f64>>) {
    let whole = renderer(bundle);
    if whole.settings.sampling == Sampling::Mc || whole.scene.origin == glam::DVec3::ZERO {
        let runs = block_estimates(&whole, count);
        return (whole, runs);
    }
    let job = bundle.job().unwrap_or_else(|e| panic!("{e}"));
    assert!(job.paths % count == 0, "paths must divide into replicas");
    let replicas = (0..count)
        .map(|k| {
            let mut replica = job.clone();
            let overrides = Overrides {
                seed: Some(replica_seed(job.seed, k)),
                paths: Some(job.paths / count),
                ..Default::default()
            };
            replica.apply(&overrides).expect("a valid override");
            let r = relight_engine::prepare(bundle, &replica).unwrap_or_else(|e| panic!("{e}"));
            r.irradiance(&trace(&r, 2, 1 << 40))
        })
        .collect();
    (whole, replicas)
}

/// The seed of replica `k` of a job seeded `seed` (distinct for distinct `(seed, k)`).
pub fn replica_seed(seed: u64, k: u64) -> u64 {
    relight_engine::rng::splitmix64(seed) ^ (k + 1)
}

/// Summary of z-scores: (mean of z^2, max |z|, count).
pub fn z_summary(z: &[f64]) -> (f64, f64, usize) {
    let mean_sq = z.iter().map(|v| v * v).sum::<f64>() / z.len() as f64;
    let max = z.iter().map(|v| v.abs()).fold(0.0, f64::max);
    (mean_sq, max, z.len())
}

/// Reference irradiance `[frame][patch][channel]` by the deterministic form-factor solve.
pub fn solved_irradiance(renderer: &Renderer) -> Vec<f64> {
    use relight_engine::reference;
    let ff = reference::form_factors(&renderer.scene);
    let mut out = Vec::new();
    for pose in &renderer.light.poses {
        let direct = reference::direct_irradiance(&renderer.scene, pose);
        for h in reference::solve(&renderer.scene, &ff, &direct) {
            out.extend_from_slice(&h);
        }
    }
    out
}

/// A `k x k` unit room job with the given method, paths, seed, extra top-level keys and light.
pub fn room(k: usize, mtl: &str, method: &str, paths: u64, seed: u64, extra: &str, positions: &[[f32; 3]]) -> Bundle {
    bundle("room", &job_text(method, paths, seed, extra, &ceiling_light(positions)), &box_room_obj(k), mtl)
}

/// Asserts that an estimate with standard errors agrees with a reference: mean z^2 within
/// `[0.6, 1.6]` and max |z| < 6 (the suite's stated bound for hundreds of seeded z-scores).
pub fn assert_agrees(what: &str, mean: &[f64], error: &[f64], reference: &[f64]) {
    let (mean_sq, max, count) = z_summary(&z_scores(mean, error, reference));
    eprintln!("{what}: mean z^2 {mean_sq:.3}, max |z| {max:.2} over {count}");
    assert!(count > 0, "{what}: nothing to compare");
    assert!((0.6..1.6).contains(&mean_sq) && max < 6.0, "{what}: mean z^2 {mean_sq}, max |z| {max}");
}

/// Two independent estimates agree within their combined standard errors.
pub fn assert_estimates_agree(what: &str, a: &[Vec<f64>], b: &[Vec<f64>]) {
    let (ma, sa) = mean_and_error(a);
    let (mb, sb) = mean_and_error(b);
    let combined: Vec<f64> = sa.iter().zip(&sb).map(|(x, y)| (x * x + y * y).sqrt()).collect();
    assert_agrees(what, &ma, &combined, &mb);
}

/// The deterministic reference irradiance of every frame (form factors + direct term).
pub fn reference_of(bundle: &Bundle) -> Vec<f64> {
    solved_irradiance(&renderer(bundle))
}

/// The direct term of every frame by Lambert's formula (no occlusion), `[frame][patch][rgb]`.
pub fn direct_reference(renderer: &Renderer) -> Vec<f64> {
    let mut expected = Vec::new();
    for pose in &renderer.light.poses {
        for h in relight_engine::reference::direct_irradiance(&renderer.scene, pose) {
            expected.extend_from_slice(&h);
        }
    }
    expected
}

/// An HTTP/1.1 reply: status, head (status line and headers) and body.
pub struct HttpReply {
    pub status: u16,
    pub head: String,
    pub body: Vec<u8>,
}

impl HttpReply {
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    /// The first value of header `name` (case-insensitive).
    pub fn header(&self, name: &str) -> Option<String> {
        self.head.lines().find_map(|line| {
            let (key, value) = line.split_once(':')?;
            key.eq_ignore_ascii_case(name).then(|| value.trim().to_string())
        })
    }
}

/// One request to `address` (`host:port`) with `Connection: close`, the reply read to its end.
/// `Host` is `address` unless `headers` name one.
pub fn http(address: &str, method: &str, path: &str, headers: &[(&str, &str)], body: &[u8]) -> HttpReply {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(address).expect("connect");
    stream.set_read_timeout(Some(std::time::Duration::from_secs(30))).unwrap();
    let mut head = format!("{method} {path} HTTP/1.1\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    if !headers.iter().any(|(k, _)| k.eq_ignore_ascii_case("host")) {
        head.push_str(&format!("Host: {address}\r\n"));
    }
    for (key, value) in headers {
        head.push_str(&format!("{key}: {value}\r\n"));
    }
    stream.write_all(format!("{head}\r\n").as_bytes()).unwrap();
    stream.write_all(body).unwrap();
    let mut reply = Vec::new();
    stream.read_to_end(&mut reply).unwrap();
    let split = reply.windows(4).position(|w| w == b"\r\n\r\n").expect("a reply head");
    let head = String::from_utf8_lossy(&reply[..split]).into_owned();
    let status = head.split_whitespace().nth(1).and_then(|s| s.parse().ok()).expect("a status code");
    HttpReply { status, head, body: reply[split + 4..].to_vec() }
}

/// A running `relight view` and the URL it printed.
pub struct ViewServer {
    child: std::process::Child,
    pub url: String,
    /// `host:port`.
    pub address: String,
}

impl ViewServer {
    /// Starts `relight view OUT --port 0 EXTRA`; `Err((exit code, stderr))` if it exits instead.
    pub fn start(out: &std::path::Path, extra: &[&str]) -> Result<ViewServer, (i32, String)> {
        use std::io::{BufRead, Read};
        use std::process::{Command, Stdio};
        let mut child = Command::new(binary("relight"))
            .arg("view")
            .arg(out)
            .args(["--port", "0"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start relight view");
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        if line.trim().is_empty() {
            let status = child.wait().unwrap();
            let mut stderr = String::new();
            child.stderr.take().unwrap().read_to_string(&mut stderr).unwrap();
            return Err((status.code().unwrap_or(-1), stderr));
        }
        let url = line.trim().to_string();
        let address = url.trim_start_matches("http://").trim_end_matches('/').to_string();
        Ok(ViewServer { child, url, address })
    }
}

impl Drop for ViewServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A fresh folder `name` under [`scratch_root`].
pub fn scratch_dir(name: &str) -> PathBuf {
    let dir = scratch_root().join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The embedded Cornell box animation rendered once per test process (24 frames with their PNGs;
/// `paths` per position): its output folder.
pub fn rendered_cornell(paths: u64) -> PathBuf {
    static DONE: std::sync::Mutex<Option<PathBuf>> = std::sync::Mutex::new(None);
    let mut done = DONE.lock().unwrap();
    done.get_or_insert_with(|| {
        let out = scratch_dir("cornell").join("out");
        let status = std::process::Command::new(binary("relight"))
            .args(["render", "--quiet", "--paths", &paths.to_string(), "--out"])
            .arg(&out)
            .status()
            .unwrap();
        assert!(status.success(), "relight render failed");
        out
    })
    .clone()
}

/// Has the child start with at most `memory` bytes of address space (`RLIMIT_AS`).
#[cfg(unix)]
fn limit_address_space(command: &mut std::process::Command, memory: u64) {
    use std::os::unix::process::CommandExt;
    let limit = libc::rlimit { rlim_cur: memory, rlim_max: memory };
    // SAFETY: setrlimit is async-signal-safe and touches only the child.
    unsafe {
        command.pre_exec(move || match libc::setrlimit(libc::RLIMIT_AS, &limit) {
            0 => Ok(()),
            _ => Err(std::io::Error::last_os_error()),
        });
    }
}

/// Elsewhere the tests run without the memory bound (they are run on Linux; this keeps the
/// workspace compiling for the Windows check of .ci/cross-arch.sh).
#[cfg(not(unix))]
fn limit_address_space(_: &mut std::process::Command, _: u64) {}

/// What a bounded run of a command gave ([`run_bounded`]).
pub struct Bounded {
    /// The exit code; None if a signal (or the time limit) ended it.
    pub code: Option<i32>,
    pub stdout: Vec<u8>,
    pub stderr: String,
    pub timed_out: bool,
}

/// Runs `command` with at most `seconds` of wall time and `memory` bytes of address space
/// (`RLIMIT_AS`), so that an input that would take the machine down (an allocation of
/// hundreds of gigabytes, a file that never ends) fails this run instead; stdout and stderr
/// are captured.
pub fn run_bounded(command: &mut std::process::Command, seconds: u64, memory: u64) -> Bounded {
    use std::io::Read;
    limit_address_space(command, memory);
    let mut child = command
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("start the command");
    let (mut out, mut err) = (child.stdout.take().unwrap(), child.stderr.take().unwrap());
    let stdout = std::thread::spawn(move || {
        let mut bytes = Vec::new();
        let _ = out.read_to_end(&mut bytes);
        bytes
    });
    let stderr = std::thread::spawn(move || {
        let mut bytes = Vec::new();
        let _ = err.read_to_end(&mut bytes);
        String::from_utf8_lossy(&bytes).into_owned()
    });
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(seconds);
    let (status, timed_out) = loop {
        if let Some(status) = child.try_wait().expect("wait for the command") {
            break (status, false);
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            break (child.wait().expect("wait for the command"), true);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    };
    Bounded { code: status.code(), stdout: stdout.join().unwrap(), stderr: stderr.join().unwrap(), timed_out }
}

#[cfg(all(test, unix))]
mod scratch_tests {
    use super::*;

    /// The root of an ended test process goes; this process's root and another folder stay.
    #[test]
    fn the_roots_of_ended_test_processes_are_removed() {
        let mut ended = std::process::Command::new("true").spawn().unwrap();
        let pid = ended.id();
        ended.wait().unwrap();
        let gone = std::env::temp_dir().join(format!("relight-tests-{pid}"));
        let kept = std::env::temp_dir().join(format!("relight-tests-{pid}-not-a-root"));
        for dir in [&gone, &kept] {
            std::fs::create_dir_all(dir.join("out")).unwrap();
        }
        let own = scratch_root();
        remove_roots_of_ended_test_processes();
        assert!(!gone.exists(), "{} was kept", gone.display());
        assert!(kept.exists() && own.exists());
        std::fs::remove_dir_all(&kept).unwrap();
    }
}
