//! Exit codes as the README states them: the worker's table is checked against
//! `relight_worker::ExitCode` row by row, and `relight study` exits 2 only for bad input (a
//! study file, job or scene that is wrong), 1 for anything else.

use relight_tests::binary;
use relight_worker::ExitCode;
use std::path::Path;
use std::process::Command;

/// The rows `| code | meaning |` of the README table that follows the line `Worker exit codes:`.
fn worker_table(readme: &str) -> Vec<(i32, String)> {
    let after = readme.split("Worker exit codes:").nth(1).expect("README.md has a `Worker exit codes:` table");
    after
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .filter_map(|row| {
            let cells: Vec<&str> = row.trim_matches('|').split('|').map(str::trim).collect();
            Some((cells.first()?.parse().ok()?, cells.get(1)?.to_string()))
        })
        .collect()
}

#[test]
fn the_readme_s_worker_exit_codes_are_the_worker_s() {
    let readme = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md")).unwrap();
    let expected: Vec<(i32, String)> = ExitCode::ALL.iter().map(|e| (e.code(), e.meaning().to_string())).collect();
    assert_eq!(worker_table(&readme), expected, "README.md's worker exit codes differ from relight_worker::ExitCode");
}

/// A study directory holding a tiny closed room (the convex room, 8 positions, discrete walk)
/// and a study file with `extra` lines.
fn study(name: &str, extra: &str) -> std::path::PathBuf {
    let dir = relight_tests::scratch_dir(&format!("study-{name}"));
    let room = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room");
    for file in ["room.obj", "room.mtl"] {
        std::fs::copy(room.join(file), dir.join(file)).unwrap();
    }
    let job = "scene = \"room.obj\"\npaths = 100\nwalk = \"discrete\"\n[light]\nu = [0.2, 0.0, 0.0]\n\
               v = [0.0, 0.0, 0.2]\npower = [10.0, 10.0, 10.0]\n\
               path = { from = [0.4, 0.95, 0.5], to = [0.6, 0.95, 0.5], frames = 4 }\n";
    std::fs::write(dir.join("job.toml"), job).unwrap();
    std::fs::write(dir.join("study.toml"), format!("job = \"job.toml\"\n{extra}")).unwrap();
    dir
}

fn run_study(dir: &Path, out: &Path) -> (i32, String) {
    let output = Command::new(binary("relight"))
        .args(["study", dir.join("study.toml").to_str().unwrap(), "--quiet", "--threads", "2", "--out"])
        .arg(out)
        .output()
        .expect("run relight (built by `cargo test --workspace`)");
    (output.status.code().unwrap_or(-1), String::from_utf8_lossy(&output.stderr).into_owned())
}

const SMALL: &str = "reference = \"solve\"\npaths = [100, 200]\nframes = [1, 4]\nn_values = [1, 2]\n\
                     spreads = [1.0, 2.0]\nlong = { from = [0.3, 0.95, 0.5], to = [0.7, 0.95, 0.5], frames = [4, 6], window = 1, paths = 50 }\n";

/// Every experiment of a study on a tiny room writes its chart, and every output is there.
#[test]
fn a_small_study_writes_every_output() {
    let dir = study("small", SMALL);
    let (code, stderr) = run_study(&dir, &dir.join("out"));
    assert_eq!(code, 0, "{stderr}");
    for file in [
        "points.csv",
        "points.json",
        "summary.json",
        "report.md",
        "fig1_time_vs_mse_frame01.svg",
        "fig1_time_vs_mse_frame04.png",
        "fig2_mse_per_frame.svg",
        "fig3_speedup_vs_n.png",
        "fig4_speedup_vs_spread.svg",
        "fig5_windowed.png",
    ] {
        assert!(dir.join("out").join(file).is_file(), "{file} missing");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("out/summary.json")).unwrap()).unwrap();
    for key in
        ["speedup_frame_1", "speedup_frame_4", "expected_speedup_eq8", "speedup_vs_n", "long_windows", "long_auto"]
    {
        assert!(summary.get(key).is_some(), "{key} missing from summary.json");
    }
    // One CSV row per render and frame: the sweep's 2 N x 2 methods of 4 frames, n = 1 and 2
    // (2 methods each), 2 spreads x 3 renders (classical, full, auto) of 4 frames, 4 long renders
    // (classical, full, the window, auto) of 4 and of 6 frames.
    let rows = std::fs::read_to_string(dir.join("out/points.csv")).unwrap().lines().count() - 1;
    assert_eq!(rows, 4 * 4 + 2 * (1 + 2) + 2 * 3 * 4 + 4 * (4 + 6), "points.csv rows");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_study_file_is_bad_input() {
    let dir = study("bad", "reference = \"exact\"\npaths = [100]\nframes = [1]\n");
    let (code, stderr) = run_study(&dir, &dir.join("out"));
    assert_eq!(code, 2, "{stderr}");
    assert!(stderr.contains("study.toml") && stderr.trim().lines().count() == 1, "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A study that cannot write its outputs failed, but not for bad input: exit 1.
#[test]
fn a_study_that_cannot_write_is_not_bad_input() {
    let dir = study("unwritable", SMALL);
    let out = dir.join("out");
    std::fs::write(&out, "a file where the output folder should be").unwrap();
    let (code, stderr) = run_study(&dir, &out);
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("cannot create"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
