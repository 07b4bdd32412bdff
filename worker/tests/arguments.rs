//! `relight-worker` refuses bad arguments with one clear line and exit code 2. Being an
//! integration test of this package, it also makes `cargo test --workspace` build the
//! `relight-worker` binary that the cluster tests start.

use std::process::Command;

#[test]
fn a_missing_token_file_is_a_clear_error() {
    let output = Command::new(env!("CARGO_BIN_EXE_relight-worker"))
        .args(["--coordinator", "http://127.0.0.1:1", "--token-file", "/nonexistent/relight-token"])
        .output()
        .expect("run relight-worker");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("/nonexistent/relight-token") && stderr.trim().lines().count() == 1, "{stderr}");
}

#[test]
fn an_unreachable_coordinator_ends_the_worker_in_time() {
    let token = std::env::temp_dir().join(format!("relight-worker-token-{}", std::process::id()));
    std::fs::write(&token, "0123456789abcdef0123").unwrap();
    let output = Command::new(env!("CARGO_BIN_EXE_relight-worker"))
        .args(["--coordinator", "http://127.0.0.1:1", "--connect-timeout", "1", "--token-file"])
        .arg(&token)
        .output()
        .expect("run relight-worker");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert_eq!(output.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("cannot reach the coordinator"), "{stderr}");
    let _ = std::fs::remove_file(token);
}
