//! Same job, same seed, same bits: across thread counts, batch sizes and processes; and a
//! different seed gives different bits (so the equality above is not vacuous).

use relight_tests::*;
use std::path::Path;
use std::process::Command;

fn room_bundle(method: &str, seed: u64) -> relight_engine::Bundle {
    room_bundle_with(method, seed, "")
}

fn room_bundle_with(method: &str, seed: u64, extra: &str) -> relight_engine::Bundle {
    let positions = [[0.3, 0.95, 0.5], [0.5, 0.95, 0.5], [0.7, 0.95, 0.55]];
    bundle("det", &job_text(method, 3_000, seed, extra, &ceiling_light(&positions)), &box_room_obj(5), &coloured_mtl())
}

/// For both methods and both samplings (and a window), any split of the path ids gives the
/// same sums: a path's numbers depend on `(seed, j, p)` alone.
#[test]
fn accumulators_are_identical_for_any_thread_count_and_batch_size() {
    let variants = [
        ("reuse", "sampling = \"qmc\""),
        ("classical", "sampling = \"qmc\""),
        ("reuse", "sampling = \"mc\""),
        ("classical", "sampling = \"mc\""),
        ("reuse", "reuse_window = 1"),
        ("reuse", "continuations = 3"),
        ("reuse", "continuations = 2\nreuse_window = 1"),
        ("classical", "continuations = 2"),
    ];
    for (method, extra) in variants {
        let r = renderer(&room_bundle_with(method, 9, extra));
        let reference = trace(&r, 1, 1 << 40);
        for (threads, batch) in [(2, 1 << 40), (1, 1000), (2, 337), (2, 1)] {
            let other = trace(&r, threads, batch);
            assert_eq!(reference, other, "{method} {extra}: {threads} threads, batches of {batch} differ");
        }
    }
}

/// `sampling = "qmc"` and `"mc"` are different estimates (so the tests of each test something).
#[test]
fn the_samplings_give_other_bits() {
    let qmc = trace(&renderer(&room_bundle_with("reuse", 9, "sampling = \"qmc\"")), 2, 1 << 40);
    let mc = trace(&renderer(&room_bundle_with("reuse", 9, "sampling = \"mc\"")), 2, 1 << 40);
    assert_ne!(qmc.values, mc.values);
}

/// More continuations from each first hit are another estimate of the same radiosity (so the tests
/// with them test something), and the shipped room's `auto` takes more than one.
#[test]
fn continuations_give_other_bits() {
    let one = trace(&renderer(&room_bundle_with("reuse", 9, "continuations = 1")), 2, 1 << 40);
    let two = trace(&renderer(&room_bundle_with("reuse", 9, "continuations = 2")), 2, 1 << 40);
    assert_ne!(one.values, two.values);
    assert!(two.stats.hits > one.stats.hits, "two walks from each first hit hit more");
    // The closed room's 30 positions: a first hit costs 29 shadow rays and 30 frames' deposits.
    let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/closed_room/job.toml");
    let auto = renderer(&relight_engine::Bundle::load(&job).unwrap());
    assert!(auto.settings.continuations > 1, "auto chose {}", auto.settings.continuations);
    // A room of three positions: a first hit is cheap, one continuation.
    assert_eq!(renderer(&room_bundle_with("reuse", 9, "")).settings.continuations, 1);
}

/// One continuation keeps the bits of engine 0.7.0 (before continuations): FNV-1a hashes of the
/// radiosity.npy that the 0.7.0 build (commit 68266c5) wrote for each shipped scene, 300 paths,
/// both methods, `sampling = "qmc"`.
#[test]
fn one_continuation_keeps_the_bits_of_engine_0_7_0() {
    let expected = [
        ("closed_room", "reuse", 0xdbad_6b92_2dfa_42f8u64),
        ("closed_room", "classical", 0xa5ff_8288_57ed_f99a),
        ("convex_room", "reuse", 0x1304_5538_2881_2a71),
        ("convex_room", "classical", 0x6147_eb69_89a8_d507),
        ("cornell", "reuse", 0x88ea_a821_ada3_833c),
        ("cornell", "classical", 0x2f50_1be2_c9de_0751),
        ("paper", "reuse", 0xd641_9f99_af56_01ae),
        ("paper", "classical", 0xf081_54a9_0952_2549),
        ("two_rooms", "reuse", 0x0f66_f3a6_c9f7_eae4),
        ("two_rooms", "classical", 0xa1e2_cd22_77c6_02da),
    ];
    assert_hashes(&expected, "0.7.0", &["--continuations", "1"]);
}

/// `sampling = "mc"` keeps the bits of engine 0.5.0 (before quasi-Monte Carlo): FNV-1a hashes of
/// radiosity.npy that the 0.5.0 build (commit 12f67cc) wrote for each shipped scene, 300 paths,
/// both methods. A change of them is a change of every plain Monte Carlo result: bump the
/// engine version and say so.
#[test]
fn plain_monte_carlo_keeps_the_bits_of_engine_0_5_0() {
    let expected = [
        ("closed_room", "reuse", 0xe8f8_7d7a_528b_a029u64),
        ("closed_room", "classical", 0xc8d0_b346_ed8b_f075),
        ("convex_room", "reuse", 0xbf08_2b1c_727b_2c73),
        ("convex_room", "classical", 0xc1a2_fa8e_8175_bc16),
        ("cornell", "reuse", 0x1b3a_64b8_0063_0ab3),
        ("cornell", "classical", 0xe338_f15f_7a23_6c8a),
        ("paper", "reuse", 0x08ae_a255_e7ad_46f8),
        ("paper", "classical", 0xf165_22c5_4051_dbce),
        ("two_rooms", "reuse", 0xb3c0_bc7e_24b5_5759),
        ("two_rooms", "classical", 0x508e_4ec2_d862_f556),
    ];
    // One continuation: the paper's path (0.5.0 had no other).
    assert_hashes(&expected, "0.5.0", &["--sampling", "mc", "--continuations", "1"]);
}

/// Renders each `(scene, method)` at 300 paths with `flags` and asserts its radiosity.npy's hash.
fn assert_hashes(expected: &[(&str, &str, u64)], version: &str, flags: &[&str]) {
    let tmp = relight_tests::scratch_root().join(format!("bits-{version}"));
    let scenes = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes");
    for &(scene, method, hash) in expected {
        let job = scenes.join(scene).join("job.toml");
        let out = tmp.join(format!("{scene}-{method}"));
        let npy = render(&job, &out, &[flags, &["--method", method, "--paths", "300"]].concat());
        assert_eq!(fnv1a(&npy), hash, "{scene} {method} {flags:?}: no longer engine {version}'s bits");
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Classical batches trace into frame-major slabs when they have at least as many paths as
/// accumulators (or one frame), into the patch-major partial otherwise (`trace_range`): both
/// kinds, mixed, give the same bits. 2400 patches x 3 frames = 7200 accumulators.
#[test]
fn classical_slabs_and_partials_give_the_same_bits() {
    let positions = [[0.3, 0.95, 0.5], [0.5, 0.95, 0.5], [0.7, 0.95, 0.55]];
    let job = job_text("classical", 2_500, 4, "", &ceiling_light(&positions));
    let r = renderer(&bundle("slabs", &job, &box_room_obj(20), &coloured_mtl()));
    assert_eq!(r.patches() * r.frames(), 7_200);
    // 7500 paths: slabs over 3 frames. 2500 per batch: one frame each, slabs. 3000: two frames,
    // fewer paths than 4800 accumulators, the partial. 1: slabs of one frame.
    let whole = trace(&r, 1, 1 << 40);
    for (threads, batch) in [(2, 2_500), (2, 3_000), (1, 1)] {
        assert_eq!(trace(&r, threads, batch), whole, "{threads} threads, batches of {batch}");
    }
    assert!(whole.stats.hits > 10_000, "only {} hits", whole.stats.hits);
}

#[test]
fn another_seed_gives_other_bits() {
    let a = trace(&renderer(&room_bundle("reuse", 1)), 2, 1 << 40);
    let b = trace(&renderer(&room_bundle("reuse", 2)), 2, 1 << 40);
    assert_ne!(a.values, b.values);
}

fn render(job: &Path, out: &Path, extra: &[&str]) -> Vec<u8> {
    let status = Command::new(binary("relight"))
        .args(["render", job.to_str().unwrap(), "--out", out.to_str().unwrap(), "--quiet"])
        .args(extra)
        .status()
        .expect("run relight (built by `cargo test --workspace`)");
    assert!(status.success(), "relight render {extra:?} failed");
    std::fs::read(out.join("radiosity.npy")).expect("radiosity.npy written")
}

/// Through the real binary: `radiosity.npy` is byte-identical for 1 and 2 threads and two batch
/// sizes, on the shipped convex room.
#[test]
fn radiosity_npy_is_byte_identical_across_threads_and_batches() {
    let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room/job.toml");
    let tmp = relight_tests::scratch_root().join("det");
    let a = render(&job, &tmp.join("a"), &["--threads", "1", "--paths", "2000"]);
    let b = render(&job, &tmp.join("b"), &["--threads", "2", "--paths", "2000", "--batch-size", "777"]);
    let c = render(&job, &tmp.join("c"), &["--threads", "2", "--paths", "2000", "--batch-size", "128"]);
    assert!(a.len() > 128 && a == b && b == c, "radiosity.npy differs");
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(tmp.join("b/run.json")).unwrap()).unwrap();
    assert_eq!(summary["paths"], 2000);
    assert_eq!(summary["frames"], 8);
    assert_eq!(summary["rays_escaped"], 0);
    let _ = std::fs::remove_dir_all(&tmp);
}

/// The same bits whichever box test the CPU runs: the baseline SSE path (`RELIGHT_SIMD=sse`,
/// what a CPU without AVX2 runs) and the default (AVX2 where available), for both methods.
#[test]
fn simd_paths_give_the_same_bits() {
    // Without AVX2 both runs take the SSE path: the comparison still runs, but proves less.
    relight_engine::simd::avx_or_report_skip("simd_paths_give_the_same_bits");
    let job = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/paper/job.toml");
    let tmp = relight_tests::scratch_root().join("simd");
    for method in ["reuse", "classical"] {
        let run = |name: &str, simd: &str| {
            let out = tmp.join(format!("{method}-{name}"));
            let status = Command::new(binary("relight"))
                .args(["render", job.to_str().unwrap(), "--out", out.to_str().unwrap(), "--quiet"])
                .args(["--method", method, "--paths", "300"])
                .env("RELIGHT_SIMD", simd)
                .status()
                .expect("run relight");
            assert!(status.success(), "relight render with RELIGHT_SIMD={simd} failed");
            std::fs::read(out.join("radiosity.npy")).unwrap()
        };
        assert!(run("sse", "sse") == run("default", ""), "{method}: SSE and AVX2 paths differ");
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// The pictures too: every EXR and PNG frame of the embedded Cornell box (which has a camera)
/// is byte-identical for 1 and 2 threads.
#[test]
fn frames_are_byte_identical_across_threads() {
    let tmp = relight_tests::scratch_root().join("det-frames");
    let frames = |name: &str, threads: &str| {
        let out = tmp.join(name);
        let status = Command::new(binary("relight"))
            .args(["render", "--out", out.to_str().unwrap(), "--quiet", "--paths", "300", "--threads", threads])
            .status()
            .expect("run relight");
        assert!(status.success(), "relight render --threads {threads} failed");
        let mut files: Vec<_> = std::fs::read_dir(out.join("frames")).unwrap().map(|e| e.unwrap().path()).collect();
        files.sort();
        files.into_iter().map(|f| (f.file_name().unwrap().to_owned(), std::fs::read(&f).unwrap())).collect::<Vec<_>>()
    };
    let (one, two) = (frames("a", "1"), frames("b", "2"));
    assert!(one.len() >= 2 * 24, "expected an EXR and a PNG per frame, got {} files", one.len());
    for ((name, a), (_, b)) in one.iter().zip(&two) {
        assert!(a == b, "{name:?} differs between 1 and 2 threads");
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// Batches of classical and windowed-reuse paths carry only the frames they can reach, so a
/// long animation's results stay small; and the sums are the same bits however they are cut.
#[test]
fn partials_cover_only_reachable_frames_and_sum_to_the_same_bits() {
    let positions: Vec<[f32; 3]> = (0..12).map(|k| [0.25 + 0.04 * k as f32, 0.95, 0.5]).collect();
    for (method, extra, reach) in
        [("classical", "", 0usize), ("reuse", "reuse_window = 1", 1), ("reuse", "reuse_window = \"full\"", 12)]
    {
        let b = bundle(
            "span",
            &job_text(method, 600, 3, extra, &ceiling_light(&positions)),
            &box_room_obj(3),
            &coloured_mtl(),
        );
        let r = renderer(&b);
        let one_position = r.trace_range(5 * 600..6 * 600, None);
        let expected = (2 * reach + 1).min(12);
        assert_eq!(
            (one_position.frames, one_position.frame_offset),
            (expected, 5usize.saturating_sub(reach).min(12 - expected)),
            "{method} {extra}"
        );
        assert_eq!(one_position.values.len(), r.patches() * expected * 3);
        let whole = trace(&r, 2, 1 << 40);
        for batch in [1, 599, 600, 1300] {
            assert_eq!(trace(&r, 2, batch), whole, "{method} {extra}: batches of {batch}");
        }
    }
}

/// `relight bench` times the engines on `Renderer::walk_rays`: they must be the rays rendering
/// traces. As many as the render counts for the same paths, and chained as walks are: each
/// bounce ray starts where the ray before it hits.
#[test]
fn recorded_walk_rays_are_the_rays_rendering_traces() {
    let r = renderer(&room_bundle("classical", 4));
    let ids = 0..300;
    let rays = r.walk_rays(ids.clone());
    assert_eq!(rays.len() as u64, r.trace_range(ids, None).stats.rays_nearest);
    let chained = rays
        .windows(2)
        .filter(|pair| {
            let ((origin, direction, plane), (next, _, _)) = (pair[0], pair[1]);
            r.accel.nearest(origin, direction, &plane).is_some_and(|hit| origin + direction * hit.distance == next)
        })
        .count();
    // About 1 / (1 - rho) rays per path: all but a path's last ray lead to the next one.
    let paths = 300;
    assert!(chained >= rays.len() - paths && chained < rays.len(), "{chained} of {} rays chain", rays.len());
}
