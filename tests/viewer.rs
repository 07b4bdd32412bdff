//! `relight view OUT` over HTTP (the pages themselves are driven in a browser by
//! tests/browser.rs): what it serves is the run's own bytes, frames appear as they are
//! written, folders that are not runs are refused in one line, and off loopback every request
//! needs the token, which no answer contains.

use relight_tests::{http, rendered_cornell, scratch_dir, ViewServer};
use std::path::Path;

const TOKEN: &str = "viewer-test-token-0123456789";
const PATHS: u64 = 4000;

fn npy_values_offset(bytes: &[u8]) -> usize {
    10 + u16::from_le_bytes([bytes[8], bytes[9]]) as usize
}

#[test]
fn relight_view_serves_the_run_s_own_bytes() {
    let out = rendered_cornell(PATHS);
    let server = ViewServer::start(&out, &[]).unwrap();
    assert!(server.url.starts_with("http://127.0.0.1:"), "{}", server.url);
    let get = |path: &str| http(&server.address, "GET", path, &[], b"");
    let page = get("/");
    assert_eq!(page.status, 200);
    assert!(page.header("content-type").unwrap().starts_with("text/html") && page.text().contains("viewer.js"));
    let three = get("/assets/three/three.module.js");
    assert!(three.status == 200 && three.header("content-type").unwrap().starts_with("text/javascript"));
    assert_eq!(get("/assets/nothing.js").status, 404);

    let scene: serde_json::Value = serde_json::from_slice(&get("/api/scene").body).unwrap();
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
    let exposure = |v: &serde_json::Value| v["png_exposure"].as_f64().unwrap() as f32;
    assert!(exposure(&scene) == exposure(&run) && exposure(&run) > 0.0);
    assert_eq!(scene["status"]["final_frames"], 24);
    assert_eq!(scene["view"]["rows"], run["patches"]);
    assert_eq!(scene["tone"]["gamma"].as_f64().unwrap() as f32, 2.4);
    assert_eq!(get("/api/mesh").body, std::fs::read(out.join("mesh.bin")).unwrap());

    let npy = std::fs::read(out.join("radiosity.npy")).unwrap();
    let frame_bytes = scene["view"]["rows"].as_u64().unwrap() as usize * 12;
    let offset = npy_values_offset(&npy);
    for k in [1usize, 7, 24] {
        let reply = get(&format!("/api/frame/{k}"));
        assert_eq!(reply.status, 200);
        assert!(reply.body == npy[offset + (k - 1) * frame_bytes..offset + k * frame_bytes], "frame {k} differs");
    }
    for k in ["0", "25", "x"] {
        assert_eq!(get(&format!("/api/frame/{k}")).status, 400, "frame {k}");
    }
    // Loopback needs no token, but a loopback host name: a DNS name rebound to 127.0.0.1 is refused.
    assert_eq!(http(&server.address, "GET", "/api/scene", &[("Host", "attacker.example")], b"").status, 403);
}

/// The streaming contract: while `radiosity.npy` holds its header and some frames, only whole
/// frames are served; more appear as they are written.
#[test]
fn frames_appear_as_they_are_written() {
    let source = rendered_cornell(PATHS);
    let out = scratch_dir("streaming");
    for file in ["view.json", "mesh.bin", "run.json"] {
        std::fs::copy(source.join(file), out.join(file)).unwrap();
    }
    let npy = std::fs::read(source.join("radiosity.npy")).unwrap();
    let offset = npy_values_offset(&npy);
    let frame_bytes = (npy.len() - offset) / 24;
    std::fs::write(out.join("radiosity.npy"), &npy[..offset + 2 * frame_bytes + 100]).unwrap();
    let server = ViewServer::start(&out, &[]).unwrap();
    let final_frames = || {
        let status: serde_json::Value =
            serde_json::from_slice(&http(&server.address, "GET", "/api/status", &[], b"").body).unwrap();
        status["final_frames"].as_u64().unwrap()
    };
    assert_eq!(final_frames(), 2);
    assert_eq!(http(&server.address, "GET", "/api/frame/3", &[], b"").status, 404, "frame 3 is not whole yet");
    std::fs::write(out.join("radiosity.npy"), &npy[..offset + 3 * frame_bytes]).unwrap();
    assert_eq!(final_frames(), 3);
    assert_eq!(
        http(&server.address, "GET", "/api/frame/3", &[], b"").body,
        npy[offset + 2 * frame_bytes..offset + 3 * frame_bytes]
    );
    std::fs::remove_file(out.join("radiosity.npy")).unwrap();
    assert_eq!(final_frames(), 0, "no file yet (a render writes it at the end): nothing final");
}

fn refusal(out: &Path, extra: &[&str]) -> (i32, String) {
    match ViewServer::start(out, extra) {
        Ok(server) => panic!("relight view served {} at {}", out.display(), server.url),
        Err(refused) => refused,
    }
}

#[test]
fn folders_that_are_not_runs_are_refused_in_one_line() {
    let dir = scratch_dir("not-runs");
    let (code, text) = refusal(&dir, &[]);
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("not a relight output folder") && text.trim().lines().count() == 1, "{text}");
    let (code, text) = refusal(&dir.join("missing"), &[]);
    assert!(code == 2 && text.contains("not a folder"), "{text}");
    // A run whose view.json is gone and whose job cannot be found.
    let source = rendered_cornell(PATHS);
    std::fs::copy(source.join("radiosity.npy"), dir.join("radiosity.npy")).unwrap();
    let (code, text) = refusal(&dir, &[]);
    assert!(code == 2 && text.contains("view.json") && text.trim().lines().count() == 1, "{text}");
    std::fs::write(dir.join("run.json"), r#"{"job": "/gone/job.toml", "frames": 24, "patches": 1914}"#).unwrap();
    let (code, text) = refusal(&dir, &[]);
    assert!(code == 2 && text.contains("/gone/job.toml"), "{text}");
    // Off loopback without a token.
    let (code, text) = refusal(&source, &["--host", "0.0.0.0"]);
    assert!(code == 2 && text.contains("--token-file"), "{text}");
}

/// A run written before `render` wrote the viewer's files: rebuilt from run.json's job.
#[test]
fn older_runs_are_viewed_through_their_job() {
    let dir = scratch_dir("older");
    let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room/job.toml");
    let status = std::process::Command::new(relight_tests::binary("relight"))
        .args(["render", job.to_str().unwrap(), "--quiet", "--paths", "2000", "--out"])
        .arg(dir.join("out"))
        .status()
        .unwrap();
    assert!(status.success());
    let out = dir.join("out");
    let mesh = std::fs::read(out.join("mesh.bin")).unwrap();
    std::fs::remove_file(out.join("mesh.bin")).unwrap();
    std::fs::remove_file(out.join("view.json")).unwrap();
    let server = ViewServer::start(&out, &[]).unwrap();
    assert_eq!(http(&server.address, "GET", "/api/mesh", &[], b"").body, mesh, "the same mesh, rebuilt");
}

#[test]
fn off_loopback_every_request_needs_the_token() {
    let out = rendered_cornell(PATHS);
    let dir = scratch_dir("token");
    std::fs::write(dir.join("token"), TOKEN).unwrap();
    let token_file = dir.join("token");
    let server = ViewServer::start(&out, &["--host", "0.0.0.0", "--token-file", token_file.to_str().unwrap()]).unwrap();
    let address = server.address.replace("0.0.0.0", "127.0.0.1");
    let get = |path: &str, headers: &[(&str, &str)]| http(&address, "GET", path, headers, b"");
    assert_eq!(get("/api/scene", &[]).status, 401);
    let form = get("/", &[("Accept", "text/html")]);
    assert_eq!(form.status, 401);
    assert!(form.text().contains("name=\"token\"") && !form.text().contains(TOKEN));
    let bearer = format!("Bearer {TOKEN}");
    let scene = get("/api/scene", &[("Authorization", &bearer)]);
    assert_eq!(scene.status, 200);
    assert!(!scene.text().contains(TOKEN));
    assert_eq!(get("/assets/pages.css", &[]).status, 200, "the login form's style needs no token");

    let wrong =
        http(&address, "POST", "/login", &[("Content-Type", "application/x-www-form-urlencoded")], b"token=guess");
    assert!(wrong.status == 401 && wrong.header("set-cookie").is_none());
    let login = format!("token={TOKEN}");
    let right =
        http(&address, "POST", "/login", &[("Content-Type", "application/x-www-form-urlencoded")], login.as_bytes());
    assert_eq!(right.status, 303);
    let cookie = right.header("set-cookie").unwrap();
    assert!(cookie.contains("HttpOnly") && cookie.contains("SameSite=Strict") && !cookie.contains(TOKEN), "{cookie}");
    let session = cookie.split(';').next().unwrap();
    assert_eq!(get("/api/status", &[("Cookie", session)]).status, 200);
    assert_eq!(get("/api/status", &[("Cookie", "relight_session=forged")]).status, 401);
    let long = vec![b'a'; 10_000];
    assert_eq!(http(&address, "POST", "/login", &[], &long).status, 413, "login forms are bounded");
}

/// Request heads are bounded (16 KiB): a larger one is refused before it is read whole.
#[test]
fn oversized_requests_are_refused() {
    let out = rendered_cornell(PATHS);
    let server = ViewServer::start(&out, &[]).unwrap();
    let big = "a".repeat(20_000);
    assert_eq!(http(&server.address, "GET", "/api/status", &[("X-Padding", &big)], b"").status, 431);
    let fits = "a".repeat(8_000);
    assert_eq!(http(&server.address, "GET", "/api/status", &[("X-Padding", &fits)], b"").status, 200);
}
