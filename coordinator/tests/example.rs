//! The README's first command renders the embedded example: run the real binary on it (with
//! fewer paths) and check every output it promises. Being an integration test of this package,
//! it also makes `cargo test --workspace` build the `relight` binary the tests crate starts.

use std::process::Command;

#[test]
fn the_embedded_cornell_box_renders_every_output() {
    let out = std::env::temp_dir().join(format!("relight-example-{}", std::process::id()));
    let status = Command::new(env!("CARGO_BIN_EXE_relight"))
        .args(["render", "--quiet", "--paths", "300", "--out"])
        .arg(&out)
        .status()
        .expect("run relight");
    assert!(status.success());
    let npy = std::fs::read(out.join("radiosity.npy")).unwrap();
    assert_eq!(&npy[..6], b"\x93NUMPY");
    let header = String::from_utf8_lossy(&npy[10..128]);
    assert!(header.contains("'shape': (24, 1914, 3)"), "{header}");
    for frame in [1, 24] {
        let exr = std::fs::read(out.join(format!("frames/frame.{frame:04}.exr"))).unwrap();
        assert_eq!(&exr[..4], &[0x76, 0x2f, 0x31, 0x01], "OpenEXR magic");
        let png = std::fs::read(out.join(format!("frames/frame.{frame:04}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    }
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
    for key in [
        "method",
        "seed",
        "frames",
        "patches",
        "paths",
        "rays_nearest",
        "rays_shadow",
        "mean_path_length",
        "threads",
        "engine_version",
    ] {
        assert!(!summary[key].is_null(), "run.json lacks {key}");
    }
    for phase in ["total", "load", "bvh_build", "trace", "output"] {
        assert!(summary["wall_seconds"][phase].as_f64().is_some(), "run.json lacks wall_seconds.{phase}");
    }
    let _ = std::fs::remove_dir_all(&out);
}
