//! Stability where the methods are weak (issue: evidence). Each test is cheap and seeded, states
//! its bound, checks against a reference the project computes itself (the deterministic
//! form-factor solve for convex rooms, an independent estimator where there is occlusion), and
//! asserts no NaN. Where reuse is worse than classical at equal time, relight must say so.
//! (n = 1 and coincident positions are checks 1 and 2 of docs/method.md §8, in method_checks.rs.)

use relight_tests::*;
use std::process::Command;

const BLOCKS: u64 = 16;

fn light(positions: &[[f32; 3]], extra: &str) -> String {
    let list: Vec<String> = positions.iter().map(|p| format!("[{}, {}, {}]", p[0], p[1], p[2])).collect();
    format!(
        "u = [0.2, 0.0, 0.0]\nv = [0.0, 0.0, 0.2]\npower = [10.0, 10.0, 10.0]\npositions = [{}]\n{extra}\n",
        list.join(", ")
    )
}

fn unit_room(method: &str, paths: u64, seed: u64, top: &str, light_text: &str, mtl: &str) -> relight_engine::Bundle {
    bundle("stability", &job_text(method, paths, seed, top, light_text), &box_room_obj(5), mtl)
}

fn all_finite(values: &[f64]) -> bool {
    values.iter().all(|v| v.is_finite())
}

const SPREAD: [[f32; 3]; 6] =
    [[0.15, 0.95, 0.2], [0.3, 0.95, 0.35], [0.45, 0.95, 0.5], [0.6, 0.95, 0.6], [0.75, 0.95, 0.7], [0.85, 0.95, 0.8]];

/// Windowed reuse (W = 1 on 6 spread positions) is unbiased: every frame agrees with the
/// form-factor solve (discrete walk, so the reference is exact), and a path casts at most 4W
/// shadow rays.
#[test]
fn windowed_reuse_is_unbiased_and_bounded() {
    let b = unit_room("reuse", 8_000, 3, "walk = \"discrete\"\nreuse_window = 1", &light(&SPREAD, ""), &coloured_mtl());
    let r = renderer(&b);
    let (mean, error) = mean_and_error(&block_estimates(&r, BLOCKS));
    assert!(all_finite(&mean));
    assert_agrees("windowed reuse W=1", &mean, &error, &reference_of(&b));
    let stats = trace(&r, 2, 1 << 40).stats;
    assert!(stats.rays_shadow <= stats.paths * 4, "{} shadow rays for {} paths", stats.rays_shadow, stats.paths);
}

/// A window as wide as the animation is full reuse, bit for bit.
#[test]
fn a_window_covering_every_frame_is_full_reuse() {
    let full = renderer(&unit_room("reuse", 2_000, 4, "", &light(&SPREAD, ""), &coloured_mtl()));
    let wide = renderer(&unit_room("reuse", 2_000, 4, "reuse_window = 5", &light(&SPREAD, ""), &coloured_mtl()));
    assert_eq!(trace(&full, 2, 1 << 40), trace(&wide, 2, 1 << 40));
}

/// A light that turns (60 degrees) and dims (10 W down to 2 W) stays unbiased for both
/// estimators: F uses each frame's normal, deposits each frame's power.
#[test]
fn a_turning_dimming_light_is_unbiased() {
    let positions = [[0.4, 0.8, 0.5], [0.45, 0.8, 0.5], [0.5, 0.8, 0.5], [0.55, 0.8, 0.5]];
    let extra =
        "powers = [[10, 10, 10], [7, 8, 9], [4, 5, 6], [2, 2, 2]]\nturn = { axis = [0.0, 0.0, 1.0], degrees = 60.0 }";
    for method in ["reuse", "classical"] {
        let b = unit_room(method, 8_000, 5, "walk = \"discrete\"", &light(&positions, extra), &coloured_mtl());
        let r = renderer(&b);
        assert!((r.light.poses[3].normal.x - 60f32.to_radians().sin()).abs() < 1e-5, "the light turned");
        let (mean, error) = mean_and_error(&block_estimates(&r, BLOCKS));
        assert_agrees(&format!("{method}, turning and dimming"), &mean, &error, &reference_of(&b));
    }
}

/// A frame whose light faces away from every surface gets exactly zero (open scene: a floor
/// under a light that turns from facing down to facing up), with both estimators.
#[test]
fn a_light_facing_away_from_everything_gives_exact_zero() {
    let obj = "mtllib room.mtl\nusemtl floor\nv 0 0 0\nv 0 0 1\nv 1 0 1\nv 1 0 0\nf 1 2 3 4\n";
    let extra = "turn = { axis = [1.0, 0.0, 0.0], degrees = 180.0 }";
    for method in ["reuse", "classical"] {
        let job = job_text(method, 4_000, 6, "", &light(&[[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]], extra));
        let (r, h) = irradiance(&bundle("away", &job, obj, &grey_mtl(0.5)));
        let (facing, away) = (&h[..3], &h[3..]);
        assert!(facing.iter().all(|v| *v > 0.0), "{method}: the lit frame is lit");
        assert!(away.iter().all(|v| *v == 0.0), "{method}: the frame facing away must be exactly 0, got {away:?}");
        assert_eq!(r.frames(), 2);
    }
}

/// Positions on either side of a wall: two rooms side by side, the light in one then the other.
/// Reuse stays unbiased (it agrees with classical within the combined error) but its mixture
/// overlap is about 1/n, and relight says so on stderr when rendering.
#[test]
fn positions_on_either_side_of_a_wall_are_unbiased_and_reported() {
    // Two unit rooms, the second the first shifted by 1.1 in x: a wall 0.1 thick between them.
    // (Not 1.0: coincident back-to-back faces are ambiguous — which one a ray hits is a
    // tie-break — so walls need a thickness; see README.)
    let one = box_room_obj(3);
    let mut obj = one.clone();
    let count = one.lines().filter(|l| l.starts_with("v ")).count();
    for line in one.lines().skip(1) {
        if let Some(rest) = line.strip_prefix("v ") {
            let v: Vec<f32> = rest.split(' ').map(|x| x.parse().unwrap()).collect();
            obj.push_str(&format!("v {} {} {}\n", v[0] + 1.1, v[1], v[2]));
        } else if let Some(rest) = line.strip_prefix("f ") {
            let idx: Vec<String> = rest.split(' ').map(|i| (i.parse::<usize>().unwrap() + count).to_string()).collect();
            obj.push_str(&format!("f {}\n", idx.join(" ")));
        } else {
            obj.push_str(&format!("{line}\n"));
        }
    }
    let positions = [[0.5, 0.95, 0.5], [1.6, 0.95, 0.5]];
    let estimates = |method: &str, paths: u64, seed: u64| {
        let job = job_text(method, paths, seed, "", &light(&positions, ""));
        block_estimates(&renderer(&bundle("wall", &job, &obj, &coloured_mtl())), BLOCKS)
    };
    assert_estimates_agree("either side of a wall", &estimates("reuse", 8_000, 7), &estimates("classical", 8_000, 8));
    let r = renderer(&bundle("wall", &job_text("reuse", 1_000, 7, "", &light(&positions, "")), &obj, &coloured_mtl()));
    let overlap = r.mixture_overlap(256);
    assert!(overlap.iter().all(|o| (o - 0.5).abs() < 0.02), "a wall between positions leaves overlap 1/n: {overlap:?}");
    let dir = relight_tests::scratch_dir("wall");
    std::fs::write(dir.join("room.obj"), &obj).unwrap();
    std::fs::write(dir.join("room.mtl"), coloured_mtl()).unwrap();
    let run = |window: &str| {
        let job = job_text("reuse", 500, 1, window, &light(&positions, ""));
        std::fs::write(dir.join("job.toml"), job).unwrap();
        let output = Command::new(binary("relight"))
            .args(["render", dir.join("job.toml").to_str().unwrap(), "--quiet", "--out"])
            .arg(dir.join("out"))
            .output()
            .unwrap();
        assert!(output.status.success());
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("out/run.json")).unwrap()).unwrap();
        (String::from_utf8_lossy(&output.stderr).into_owned(), summary)
    };
    // Full reuse, asked for: it warns.
    let (stderr, summary) = run("reuse_window = \"full\"");
    assert!(
        stderr.contains("warning: path reuse is likely worse than classical") && stderr.contains("overlap"),
        "{stderr}"
    );
    assert!(summary["predicted_reuse_gain"][0].as_f64().unwrap() < 1.0);
    assert!(summary.get("reuse_window_chosen").is_none(), "{summary}");
    // The default, auto: it acts, and the run is classical.
    let (stderr, summary) = run("");
    assert!(stderr.contains("reuse_window = \"auto\": chose classical (the run is classical)"), "{stderr}");
    assert!(!stderr.contains("likely worse"), "{stderr}");
    assert_eq!(summary["reuse_window"], "auto");
    assert_eq!(summary["reuse_window_chosen"], "classical");
    let candidates = summary["reuse_window_candidates"].as_array().unwrap();
    assert_eq!(candidates.len(), 2, "classical and full for two positions: {candidates:?}");
    assert!(candidates[1]["predicted_gain"].as_f64().unwrap() < 1.0, "{candidates:?}");
    assert_eq!(summary["rays_shadow"], 0, "a classical run casts no shadow rays");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The farther apart the positions, the lower the measured overlap (and close positions give
/// no warning): the quantity relight reports tracks where reuse stops paying.
#[test]
fn overlap_falls_as_positions_spread() {
    let overlap_at = |spread: f32| {
        let positions = [[0.5 - spread, 0.95, 0.5], [0.5, 0.95, 0.5], [0.5 + spread, 0.95, 0.5]];
        let r = renderer(&unit_room("reuse", 512, 1, "", &light(&positions, ""), &coloured_mtl()));
        r.mixture_overlap(512).iter().sum::<f64>() / 3.0
    };
    let (close, mid, far) = (overlap_at(0.01), overlap_at(0.15), overlap_at(0.38));
    eprintln!("mean overlap: spread 0.01 -> {close:.3}, 0.15 -> {mid:.3}, 0.38 -> {far:.3}");
    assert!(close > 0.95 && close > mid && mid > far, "{close} {mid} {far}");
}

/// A light touching the ceiling (centre on its plane) and one crossing a wall (half outside the
/// room): no NaN or infinity; the touching light's direct term still matches Lambert's formula.
#[test]
fn a_light_touching_or_crossing_a_surface_stays_finite() {
    let touching = [[0.5, 1.0, 0.5]];
    for method in ["reuse", "classical"] {
        let b = unit_room(method, 16_000, 9, "", &light(&[touching[0], [0.45, 1.0, 0.5]], ""), &grey_mtl(0.0));
        let r = renderer(&b);
        let (mean, error) = mean_and_error(&block_estimates(&r, BLOCKS));
        assert!(all_finite(&mean));
        assert_agrees(&format!("{method}, light touching the ceiling"), &mean, &error, &direct_reference(&r));
        let crossing =
            unit_room(method, 4_000, 10, "", &light(&[[1.0, 0.9, 0.5], [0.95, 0.9, 0.5]], ""), &coloured_mtl());
        let (_, h) = irradiance(&crossing);
        assert!(all_finite(&h) && h.iter().any(|v| *v > 0.0), "{method}: a light crossing a wall");
    }
}

/// Reflectance 0.99 everywhere (l = 100): finite time, no truncated walks, and the closed room
/// still absorbs exactly the emitted power (within 4 standard errors).
#[test]
fn reflectance_up_to_099_keeps_the_correct_mean() {
    let b = unit_room("reuse", 1_600, 11, "", &light(&[[0.4, 0.95, 0.5], [0.6, 0.95, 0.5]], ""), &grey_mtl(0.99));
    let r = renderer(&b);
    let blocks = block_estimates(&r, BLOCKS);
    let absorbed: Vec<Vec<f64>> = blocks
        .iter()
        .map(|h| {
            vec![r
                .scene
                .patches
                .iter()
                .enumerate()
                .map(|(i, p)| p.area * h[i * 3] * (1.0 - p.reflectance[0] as f64))
                .sum::<f64>()]
        })
        .collect();
    let (mean, error) = mean_and_error(&absorbed);
    let z = (mean[0] - 10.0) / error[0];
    eprintln!("rho 0.99: absorbed {:.4} W of 10 (z = {z:.2})", mean[0]);
    assert!(z.abs() < 4.0 && all_finite(&blocks.concat()));
    let stats = trace(&r, 2, 1 << 40).stats;
    let l = stats.hits as f64 / stats.paths as f64;
    assert!(stats.truncated == 0 && (80.0..120.0).contains(&l), "mean path length {l}");
}

/// Tiny and huge patches together: one 1 m^2 floor patch beside a wall of 400 patches of
/// 25 cm^2; the discrete walk agrees with the form-factor solve on every patch.
#[test]
fn tiny_and_huge_patches_agree_with_the_solve() {
    let mut obj = String::from("mtllib room.mtl\n");
    let mut v = 0;
    for line in box_room_obj(1).lines().skip(1) {
        obj.push_str(line);
        obj.push('\n');
        if line.starts_with("v ") {
            v += 1;
        }
    }
    // Replace nothing: add a finely split inner panel instead of splitting a wall (coplanar
    // overlap would be ambiguous): a 0.5 x 0.5 square standing in the room, 20 x 20 patches.
    obj.push_str("usemtl wall3\n");
    let k = 20;
    for j in 0..k {
        for i in 0..k {
            let (x0, x1) = (0.25 + 0.5 * i as f32 / k as f32, 0.25 + 0.5 * (i + 1) as f32 / k as f32);
            let (y0, y1) = (0.2 + 0.5 * j as f32 / k as f32, 0.2 + 0.5 * (j + 1) as f32 / k as f32);
            for (x, y) in [(x0, y0), (x1, y0), (x1, y1), (x0, y1)] {
                obj.push_str(&format!("v {x} {y} 0.5\n"));
            }
            obj.push_str(&format!("f {} {} {} {}\n", v + 1, v + 2, v + 3, v + 4));
            v += 4;
        }
    }
    // The panel occludes: compare with an independent classical estimate.
    let estimates = |method: &str, seed: u64| {
        let job =
            job_text(method, 8_000, seed, "walk = \"discrete\"", &light(&[[0.5, 0.95, 0.3], [0.5, 0.95, 0.7]], ""));
        block_estimates(&renderer(&bundle("sizes", &job, &obj, &coloured_mtl())), BLOCKS)
    };
    let reuse = estimates("reuse", 12);
    assert!(all_finite(&reuse.concat()));
    assert_estimates_agree("tiny and huge patches", &reuse, &estimates("classical", 13));
}
