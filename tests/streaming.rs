//! Frames stream out (issue #24), through the real binary: `radiosity.npy` is the whole sum's,
//! bit for bit, for classical, windowed and full reuse, in process and through local workers,
//! whatever the batch size; a reader watching it while a job runs sees final frames only grow, in
//! order, with bytes that never change; a full-reuse sum too big for memory is refused in one line.
//! (Resuming after frames were written: `tests/cluster.rs`.)

use relight_engine::{render, Bundle, Progress};
use relight_tests::binary;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A job on the shipped convex room (600 patches): `frames` positions along a line under the
/// ceiling, `method` and `extra` keys, and a small camera when `camera`.
fn job_dir(name: &str, frames: usize, paths: u64, method: &str, extra: &str, camera: bool) -> PathBuf {
    let dir = relight_tests::scratch_dir(&format!("stream-{name}"));
    let scenes = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room");
    for file in ["room.obj", "room.mtl"] {
        std::fs::copy(scenes.join(file), dir.join(file)).unwrap();
    }
    let camera = if camera {
        "[camera]\neye = [0.92, 0.55, 0.92]\nlook_at = [0.25, 0.4, 0.2]\nfov_y_deg = 75.0\nwidth = 24\nheight = 16\n"
    } else {
        ""
    };
    let job = format!(
        "scene = \"room.obj\"\nmethod = \"{method}\"\npaths = {paths}\nseed = 3\n{extra}\n[light]\nu = [0.2, 0.0, 0.0]\n\
         v = [0.0, 0.0, 0.2]\npower = [10.0, 10.0, 10.0]\npath = {{ from = [0.2, 0.95, 0.3], to = [0.8, 0.95, 0.7], \
         frames = {frames} }}\n{camera}"
    );
    std::fs::write(dir.join("job.toml"), job).unwrap();
    dir
}

/// `relight render JOB --out OUT` with `extra` flags; its exit status and stderr.
fn render(dir: &Path, out: &str, extra: &[&str], env: &[(&str, &str)]) -> (Option<i32>, String) {
    let output = Command::new(binary("relight"))
        .args(["render", dir.join("job.toml").to_str().unwrap(), "--quiet", "--out"])
        .arg(dir.join(out))
        .args(extra)
        .envs(env.iter().copied())
        .output()
        .expect("run relight (built by `cargo test --workspace`)");
    (output.status.code(), String::from_utf8_lossy(&output.stderr).into_owned())
}

/// The shape and the length of the header of a `.npy` file's bytes (None while it is cut short).
fn npy_header(bytes: &[u8]) -> Option<(Vec<usize>, usize)> {
    let length = 10 + u16::from_le_bytes([*bytes.get(8)?, *bytes.get(9)?]) as usize;
    let header = std::str::from_utf8(bytes.get(10..length)?).ok()?;
    let shape = header.split("'shape': (").nth(1)?.split(')').next()?;
    Some((shape.split(',').filter_map(|d| d.trim().parse().ok()).collect(), length))
}

/// The bits of the radiosity of every frame of the job in `dir` from the whole sum of every
/// path (`trace_all`, one batch), as `radiosity.npy` held them before frames streamed.
fn whole_sum_bits(dir: &Path) -> (Vec<usize>, Vec<u32>) {
    let bundle = Bundle::load(&dir.join("job.toml")).unwrap();
    let job = bundle.job().unwrap();
    let renderer = relight_engine::prepare(&bundle, &job).unwrap();
    let (sum, _) = render::trace_all(&renderer, 2, renderer.total_paths(), &Progress::default()).unwrap();
    let shape = vec![renderer.frames(), renderer.rows(), 3];
    (shape, renderer.radiosity(&sum).iter().map(|v| v.to_bits()).collect())
}

fn npy_bits(path: &Path) -> (Vec<usize>, Vec<u32>) {
    let bytes = std::fs::read(path).unwrap();
    let (shape, header) = npy_header(&bytes).expect("a whole header");
    let bits = bytes[header..].chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
    (shape, bits)
}

/// Every way of running a job streams the same bits as the whole sum: in process and through
/// two local workers, default and odd batch sizes (batches within a position, across positions,
/// a whole number of them), classical, windowed (also with a row per side) and full reuse.
#[test]
fn streamed_radiosity_equals_the_whole_sum() {
    let cases = [
        ("classical", "classical", ""),
        ("window", "reuse", "reuse_window = 2"),
        ("split", "reuse", "reuse_window = 1\nsides = \"split\""),
        ("full", "reuse", ""),
    ];
    for (name, method, extra) in cases {
        let dir = job_dir(name, 40, 150, method, extra, false);
        let (expected_shape, expected) = whole_sum_bits(&dir);
        assert_eq!(expected_shape[1], if name == "split" { 1200 } else { 600 });
        let runs: [&[&str]; 5] = [
            &[],
            &["--batch-size", "130"],
            &["--batch-size", "450", "--threads", "1"],
            &["--local-workers", "2"],
            &["--local-workers", "2", "--batch-size", "290"],
        ];
        for (i, flags) in runs.iter().enumerate() {
            let (status, stderr) = render(&dir, &format!("out{i}"), flags, &[]);
            assert_eq!(status, Some(0), "{name} {flags:?}: {stderr}");
            let (shape, bits) = npy_bits(&dir.join(format!("out{i}/radiosity.npy")));
            assert_eq!(shape, expected_shape, "{name} {flags:?}");
            assert!(bits == expected, "{name} {flags:?}: radiosity.npy differs from the whole sum");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// Bytes of one frame's rows in the convex room's `radiosity.npy`.
const ROW: usize = 600 * 3 * 4;

/// A 64-bit FNV-1a hash (to compare a file's prefixes without holding them).
fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ *b as u64).wrapping_mul(0x100_0000_01b3))
}

/// What a reader of a `radiosity.npy` being written sees: the final frames, by the contract
/// (whole rows after the header, at most the header's frame count), and the hash of their bytes.
fn observe(npy: &Path, frames: usize) -> Option<(usize, u64)> {
    let bytes = std::fs::read(npy).ok()?;
    let (shape, header) = npy_header(&bytes)?;
    assert_eq!(shape, vec![frames, 600, 3], "the header carries the final shape while the job runs");
    let count = ((bytes.len() - header) / ROW).min(frames);
    Some((count, fnv(&bytes[..header + count * ROW])))
}

/// A reader watching `radiosity.npy` while a long windowed job runs: the header carries the final
/// shape from the first read, the final frames `floor((length - header) / row)` never decrease
/// and pass through values between none and all (frames are written as they are final, not at
/// the end), and the bytes of the frames final at any read are those of the finished file.
#[test]
fn final_frames_appear_in_order_while_a_job_runs() {
    let frames = 3000;
    let dir = job_dir("watch", frames, 300, "reuse", "reuse_window = 2", false);
    let npy = dir.join("out/radiosity.npy");
    let mut child = Command::new(binary("relight"))
        .args(["render", dir.join("job.toml").to_str().unwrap(), "--quiet", "--threads", "1", "--batch-size", "900"])
        .arg("--out")
        .arg(dir.join("out"))
        .spawn()
        .unwrap();
    let mut seen: Vec<(usize, u64)> = Vec::new();
    while child.try_wait().unwrap().is_none() {
        if let Some((count, prefix)) = observe(&npy, frames) {
            if seen.last().is_none_or(|&(last, _)| last != count) {
                seen.push((count, prefix));
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    assert!(child.wait().unwrap().success());
    let bytes = std::fs::read(&npy).unwrap();
    let (_, header) = npy_header(&bytes).unwrap();
    assert_eq!(bytes.len(), header + frames * ROW, "the finished file holds every frame");
    assert!(
        seen.windows(2).all(|w| w[0].0 < w[1].0),
        "final frames only grow: {:?}",
        seen.iter().map(|s| s.0).collect::<Vec<_>>()
    );
    let between = seen.iter().filter(|s| s.0 > 0 && s.0 < frames).count();
    assert!(
        between >= 3,
        "frames should appear while the job runs, seen {:?}",
        seen.iter().map(|s| s.0).collect::<Vec<_>>()
    );
    for &(count, prefix) in &seen {
        assert_eq!(prefix, fnv(&bytes[..header + count * ROW]), "the bytes of {count} final frames changed");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Full reuse holds every frame's sum at once: a job whose sums exceed the memory available is
/// refused before it starts, in one line naming the job and the fix (exit 2), by `render` and by
/// `serve`; the same animation with a window streams within that memory.
#[test]
fn a_full_reuse_job_too_big_for_memory_is_refused_in_one_line() {
    let dir = job_dir("big", 400, 10, "reuse", "reuse_window = \"full\"", false);
    let limit = [("RELIGHT_MEMORY_LIMIT", "8M")];
    let (status, stderr) = render(&dir, "out", &[], &limit);
    assert_eq!(status, Some(2), "{stderr}");
    assert_eq!(stderr.trim_end().lines().count(), 1, "not one line: {stderr}");
    for needle in [
        "job.toml: key `reuse_window`: ",
        "400 frames x 600 patches",
        "more than the 8 MiB RELIGHT_MEMORY_LIMIT: full reuse holds every frame's sum at once: use reuse_window = 4",
    ] {
        assert!(stderr.contains(needle), "`{needle}` missing from: {stderr}");
    }
    std::fs::write(dir.join("token"), "streaming-test-token-0123456789").unwrap();
    let serve = Command::new(binary("relight"))
        .args(["serve", dir.join("job.toml").to_str().unwrap(), "--quiet", "--listen", "127.0.0.1:0", "--token-file"])
        .arg(dir.join("token"))
        .arg("--out")
        .arg(dir.join("served"))
        .envs(limit)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&serve.stderr);
    assert_eq!(serve.status.code(), Some(2), "{stderr}");
    assert!(stderr.trim_end().lines().count() == 1 && stderr.contains("use reuse_window = 4"), "{stderr}");
    let windowed = job_dir("big-window", 400, 10, "reuse", "reuse_window = 4", false);
    let (status, stderr) = render(&windowed, "out", &[], &limit);
    assert_eq!(status, Some(0), "a windowed job streams: {stderr}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&windowed);
}
