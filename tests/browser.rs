//! The viewer and the live page in a real browser: headless Chromium (Debian's
//! /usr/bin/chromium, WebGL through SwiftShader) driven by playwright-core from npm
//! (tests/browser/drive.mjs, `npm ci` in tests/browser). The pictures are judged here against
//! the run's own PNG frames.
//!
//! Without node, Chromium or playwright-core the tests say so and pass, unless
//! `RELIGHT_BROWSER_TESTS=require` (CI: `.ci/run` installs them and sets it). With
//! `RELIGHT_SCREENSHOTS=DIR` the pages' screenshots are copied to DIR (docs/viewer.png,
//! docs/live.png).

use relight_tests::{binary, rendered_cornell, scratch_dir, ViewServer};
use serde_json::{json, Value};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const PATHS: u64 = 20_000;
const FRAMES: usize = 24;
const TOKEN: &str = "browser-test-token-0123456789";

fn here() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("browser")
}

/// Whether the browser tests can run here; if not, why (and whether that fails the test).
fn browser_ready() -> bool {
    let chromium = std::env::var("RELIGHT_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    let node = Command::new("node").arg("--version").output().is_ok_and(|o| o.status.success());
    let missing: Vec<String> = [
        (!Path::new(&chromium).exists()).then(|| format!("{chromium} (apt-get install chromium)")),
        (!node).then(|| "node (apt-get install nodejs npm)".to_string()),
        (!here().join("node_modules/playwright-core").exists())
            .then(|| "playwright-core (cd tests/browser && npm ci)".to_string()),
    ]
    .into_iter()
    .flatten()
    .collect();
    if missing.is_empty() {
        return true;
    }
    let message = format!("browser tests need {}", missing.join(", "));
    assert!(std::env::var("RELIGHT_BROWSER_TESTS").as_deref() != Ok("require"), "{message}");
    eprintln!("skipped: {message}");
    false
}

/// Runs a scenario of drive.mjs and returns what it saw.
fn drive(scenario: &str, args: Value) -> Value {
    let mut child = Command::new("node")
        .arg(here().join("drive.mjs"))
        .arg(scenario)
        .arg(args.to_string())
        .current_dir(here())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start node");
    let deadline = Instant::now() + Duration::from_secs(150);
    while child.try_wait().unwrap().is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("drive.mjs {scenario} did not finish within 150 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let output = child.wait_with_output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&output.stdout), String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "drive.mjs {scenario} failed:\n{stderr}\n{stdout}");
    let result: Value = serde_json::from_str(stdout.lines().last().unwrap_or_default()).unwrap();
    assert_eq!(result["errors"].as_array().map_or(0, Vec::len), 0, "the page reported errors: {}", result["errors"]);
    result
}

/// Copies a screenshot to `RELIGHT_SCREENSHOTS` (for the docs), if set.
fn keep_screenshot(path: &Value, name: &str) {
    if let Ok(dir) = std::env::var("RELIGHT_SCREENSHOTS") {
        std::fs::copy(path.as_str().unwrap(), Path::new(&dir).join(name)).unwrap();
    }
}

/// An 8-bit picture as values 0..=255 per channel.
struct Picture {
    width: u32,
    height: u32,
    rgb: Vec<[f64; 3]>,
}

fn picture(path: impl AsRef<Path>) -> Picture {
    let file = std::fs::File::open(path.as_ref()).unwrap_or_else(|e| panic!("{}: {e}", path.as_ref().display()));
    let mut reader = png::Decoder::new(std::io::BufReader::new(file)).read_info().unwrap();
    let mut bytes = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut bytes).unwrap();
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    let channels = info.color_type.samples();
    let rgb = bytes[..info.buffer_size()].chunks_exact(channels).map(|p| [0, 1, 2].map(|c| p[c] as f64)).collect();
    Picture { width: info.width, height: info.height, rgb }
}

impl Picture {
    fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.rgb.iter().flatten().copied()
    }

    fn minus(&self, other: &Picture) -> Vec<f64> {
        assert_eq!((self.width, self.height), (other.width, other.height), "pictures of different sizes");
        self.values().zip(other.values()).map(|(a, b)| a - b).collect()
    }
}

fn mean_abs(values: &[f64]) -> f64 {
    values.iter().map(|v| v.abs()).sum::<f64>() / values.len() as f64
}

fn quantile_abs(values: &[f64], q: f64) -> f64 {
    let mut sorted: Vec<f64> = values.iter().map(|v| v.abs()).collect();
    sorted.sort_by(f64::total_cmp);
    sorted[((sorted.len() - 1) as f64 * q) as usize]
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (ma, mb) = (mean(a), mean(b));
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let var = |v: &[f64], m: f64| v.iter().map(|x| (x - m).powi(2)).sum::<f64>();
    cov / (var(a, ma) * var(b, mb)).sqrt()
}

/// The viewer's picture from the job's camera against the PNG frame of the same data.
fn assert_matches_png(view: &Picture, png: &Picture, what: &str) {
    let difference = view.minus(png);
    let (mean, p99) = (mean_abs(&difference), quantile_abs(&difference, 0.99));
    eprintln!("{what}: mean |viewer - PNG| = {mean:.2} levels, 99th percentile {p99:.0}");
    assert!(
        mean < 2.0 && p99 < 35.0,
        "{what}: the viewer differs from the PNG frame by {mean:.2} levels on average, {p99} at the 99th percentile"
    );
}

fn frame_values(out: &Path, frame: usize, row: usize) -> [f32; 3] {
    let npy = std::fs::read(out.join("radiosity.npy")).unwrap();
    let offset = 10 + u16::from_le_bytes([npy[8], npy[9]]) as usize;
    let rows = (npy.len() - offset) / 12 / FRAMES;
    let at = offset + ((frame - 1) * rows + row) * 12;
    [0, 1, 2].map(|c| f32::from_le_bytes(npy[at + c * 4..at + c * 4 + 4].try_into().unwrap()))
}

#[test]
fn the_viewer_draws_the_run_as_its_png_frames() {
    if !browser_ready() {
        return;
    }
    let out = rendered_cornell(PATHS);
    let server = ViewServer::start(&out, &[]).unwrap();
    let dir = scratch_dir("browser-viewer");
    let seen = drive("viewer", json!({"url": server.url, "dir": dir, "last": FRAMES}));
    let first = picture(seen["first"].as_str().unwrap());
    let last = picture(seen["last"].as_str().unwrap());
    let (png_first, png_last) =
        (picture(out.join("frames/frame.0001.png")), picture(out.join(format!("frames/frame.{FRAMES:04}.png"))));
    // Not blank: most pixels lit, and a picture rather than a flat colour.
    let lit = first.rgb.iter().filter(|p| p.iter().any(|&c| c > 10.0)).count();
    assert!(lit * 2 > first.rgb.len(), "only {lit} of {} pixels are lit", first.rgb.len());
    assert!(quantile_abs(&first.minus(&Picture { rgb: vec![[0.0; 3]; first.rgb.len()], ..first }), 0.9) > 60.0);
    assert_matches_png(&first, &png_first, "frame 1");
    assert_matches_png(&last, &png_last, &format!("frame {FRAMES}"));
    // Moving the slider changes the pixels the way frame K's PNG differs from frame 1's.
    let (moved, expected) = (last.minus(&first), png_last.minus(&png_first));
    let r = correlation(&moved, &expected);
    let (seen_change, png_change) = (mean_abs(&moved), mean_abs(&expected));
    eprintln!("slider: correlation {r:.3}, mean change {seen_change:.2} levels (PNGs {png_change:.2})");
    assert!(r > 0.9 && seen_change > 0.7 * png_change && seen_change < 1.4 * png_change, "r = {r}");
    // The URL carries the frame, and opening it shows that frame.
    let search = seen["search"].as_str().unwrap();
    assert!(search.contains(&format!("frame={FRAMES}")), "{search}");
    assert!(seen["label"].as_str().unwrap().contains(&format!("frame {FRAMES} / {FRAMES}")));
    let linked = picture(seen["linked"].as_str().unwrap());
    assert!(mean_abs(&linked.minus(&last)) < 0.5, "the link opens another picture");
    // The pointer's readout: the row under it and its value in this frame's radiosity.npy.
    let row = seen["picked"][0].as_i64().unwrap();
    assert!(row >= 0, "nothing under the pointer");
    let value: Vec<f32> = seen["picked"][1].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    assert_eq!(value, frame_values(&out, FRAMES, row as usize), "readout of patch {row}");
    assert!(seen["readout"].as_str().unwrap().contains(&format!("patch {row} ")), "{}", seen["readout"]);
    assert!(seen["playback"]["frames"].as_u64().unwrap() >= 2, "playback showed {}", seen["playback"]);
    eprintln!("first picture {:.0} ms, playback {:.1} frames/s", seen["firstPictureMs"], seen["playback"]["fps"]);
    keep_screenshot(&seen["page"], "viewer.png");
}

#[test]
fn the_viewer_shows_frames_as_a_job_writes_them() {
    if !browser_ready() {
        return;
    }
    let source = rendered_cornell(PATHS);
    let out = scratch_dir("browser-stream");
    for file in ["view.json", "mesh.bin", "run.json"] {
        std::fs::copy(source.join(file), out.join(file)).unwrap();
    }
    let npy = std::fs::read(source.join("radiosity.npy")).unwrap();
    let offset = 10 + u16::from_le_bytes([npy[8], npy[9]]) as usize;
    let frame_bytes = (npy.len() - offset) / FRAMES;
    std::fs::write(out.join("radiosity.npy"), &npy[..offset + 3 * frame_bytes]).unwrap();
    let server = ViewServer::start(&out, &[]).unwrap();
    let seen = drive(
        "stream",
        json!({"url": server.url, "npy": out.join("radiosity.npy"), "full": source.join("radiosity.npy"),
               "frameBytes": frame_bytes, "frames": FRAMES}),
    );
    let before = &seen["before"];
    assert_eq!((before["finalFrames"].as_u64(), before["sliderMax"].as_u64()), (Some(3), Some(3)), "{before}");
    assert!(before["label"].as_str().unwrap().contains("(3 final)"), "{before}");
    let after = &seen["after"];
    assert_eq!(after["finalFrames"], FRAMES);
    assert_eq!((after["shown"].as_u64(), after["sliderMax"].as_u64()), (Some(FRAMES as u64), Some(FRAMES as u64)));
}

/// `relight serve` with its live page off loopback, and `workers` one-thread workers.
struct Cluster {
    coordinator: Child,
    workers: Vec<Child>,
    live: String,
}

impl Cluster {
    fn start(dir: &Path, paths: &str, workers: usize) -> Cluster {
        std::fs::write(dir.join("token"), TOKEN).unwrap();
        let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room/job.toml");
        let mut coordinator = Command::new(binary("relight"))
            .args(["serve", job.to_str().unwrap(), "--quiet", "--paths", paths, "--listen", "127.0.0.1:0"])
            .args(["--metrics", "0.0.0.0:0", "--token-file"])
            .arg(dir.join("token"))
            .arg("--out")
            .arg(dir.join("out"))
            .stderr(Stdio::piped())
            .spawn()
            .expect("start relight serve");
        let (mut grpc, mut live) = (None, None);
        for line in BufReader::new(coordinator.stderr.take().unwrap()).lines().map_while(Result::ok) {
            grpc = grpc.or(line.strip_prefix("relight: listening on ").map(str::to_string));
            live =
                live.or(line.strip_prefix("relight: live page on ").map(|l| l.trim_end_matches("/live").to_string()));
            if grpc.is_some() && live.is_some() {
                break;
            }
        }
        let url = format!("http://{}", grpc.expect("the coordinator listens"));
        let workers = (0..workers)
            .map(|_| {
                Command::new(binary("relight-worker"))
                    .args(["--coordinator", &url, "--threads", "1", "--quiet", "--token-file"])
                    .arg(dir.join("token"))
                    .spawn()
                    .expect("start relight-worker")
            })
            .collect();
        Cluster { coordinator, workers, live: live.expect("a live page").replace("0.0.0.0", "127.0.0.1") }
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for child in self.workers.iter_mut().chain([&mut self.coordinator]) {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[test]
fn the_live_page_lists_a_running_cluster_s_workers() {
    if !browser_ready() {
        return;
    }
    let dir = scratch_dir("browser-live");
    let cluster = Cluster::start(&dir, "2000000", 2);
    let seen = drive("live", json!({"url": cluster.live, "dir": dir, "token": TOKEN, "workers": 2}));
    assert_eq!(seen["loginForm"], 1, "off loopback the page asks for the token first");
    assert!(seen["url"].as_str().unwrap().ends_with("/live"), "{}", seen["url"]);
    assert_eq!(seen["tokenInPage"], false, "the page holds the token");
    let rows = seen["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    for row in rows {
        let cells: Vec<&str> = row.as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
        assert!(cells[2].starts_with("127.0.0.1:") && cells[3] == "1" && cells[8] == "no", "{cells:?}");
    }
    let done = |s: &Value| s["batches"]["done"].as_u64().unwrap();
    assert!(done(&seen["later"]) > done(&seen["first"]), "the counts did not move");
    assert!(seen["counts"].as_str().unwrap().contains("batches done"));
    keep_screenshot(&seen["page"], "live.png");
}
