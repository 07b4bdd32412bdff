//! The checks 1–6 of docs/method.md §8, each on a small room, seeded (so each run is the same run) with the
//! statistical bound it uses stated. Standard errors come from 16 independent estimates unless
//! said ([`estimates`]): independent scrambles (seeds) under the default `sampling = "qmc"`,
//! disjoint blocks of path indices under `sampling = "mc"`. For an unbiased estimator the
//! z-scores against an exact reference have mean square about 1; a bias of a fraction of the
//! noise already pushes it well above. The checks of the estimators themselves (2 to 6) run
//! with both samplings, and with continuations ([`SAMPLINGS`]).

use relight_engine::reference;
use relight_tests::*;

const BLOCKS: u64 = 16;

/// Both samplings, as a job's top-level keys, and quasi-Monte Carlo with 4 continuations from each
/// first hit (`auto` takes 1 on these rooms of 2 and 3 positions, where a first hit is cheap).
const SAMPLINGS: [&str; 3] = ["sampling = \"qmc\"", "sampling = \"mc\"", "sampling = \"qmc\"\ncontinuations = 4"];

const THREE: [[f32; 3]; 3] = [[0.35, 0.95, 0.5], [0.5, 0.95, 0.5], [0.65, 0.95, 0.45]];

/// Check 1: with one position the reuse weight is exactly 1, so reuse equals classical bit for bit.
#[test]
fn one_position_reuse_equals_classical_bit_for_bit() {
    let reuse = renderer(&room(6, &coloured_mtl(), "reuse", 20_000, 7, "", &THREE[..1]));
    let classical = renderer(&room(6, &coloured_mtl(), "classical", 20_000, 7, "", &THREE[..1]));
    let (a, b) = (trace(&reuse, 2, 1 << 40), trace(&classical, 2, 1 << 40));
    assert!(a.values.iter().any(|&v| v > 0), "the render deposited nothing");
    assert_eq!(a.values, b.values, "accumulators differ");
    assert_eq!(a.stats.rays_shadow, 0);
    let (ra, rb) = (reuse.radiosity(&a), classical.radiosity(&b));
    assert!(ra.iter().zip(&rb).all(|(x, y)| x.to_bits() == y.to_bits()));
}

/// Check 2: n coincident positions with N paths each equal classical with n*N paths: every
/// reuse frame gets weight exactly 1/n per path (so all frames are the same bits), and they
/// agree with the classical n*N estimate within the combined standard error
/// (mean z^2 in [0.6, 1.6], max |z| < 6 over 216 patches x 3 channels).
#[test]
fn coincident_positions_reuse_matches_classical_with_n_times_the_paths() {
    for sampling in SAMPLINGS {
        coincident_positions_with(sampling);
    }
}

fn coincident_positions_with(sampling: &str) {
    let same = [[0.4f32, 0.95, 0.55]; 4];
    let (reuse, frames) = estimates(&room(6, &coloured_mtl(), "reuse", 8_000, 3, sampling, &same), BLOCKS);
    let classical = room(6, &coloured_mtl(), "classical", 32_000, 4, sampling, &same[..1]);
    let patches = reuse.patches() * 3;
    for block in &frames {
        for k in 1..4 {
            assert_eq!(
                block[..patches].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                block[k * patches..(k + 1) * patches].iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "frame {k} differs from frame 0"
            );
        }
    }
    let first: Vec<Vec<f64>> = frames.iter().map(|b| b[..patches].to_vec()).collect();
    assert_estimates_agree(&format!("coincident, {sampling}"), &first, &estimates(&classical, BLOCKS).1);
}

/// Check 3: in a closed room all emitted power is absorbed: sum_i A_i H_i (1 - rho_i) = Phi per
/// channel and frame, within 4 standard errors; and no ray escapes (a BVH leak would).
#[test]
fn closed_room_absorbs_all_emitted_power() {
    for (method, sampling) in methods_and_samplings() {
        let (r, blocks) = estimates(&room(6, &coloured_mtl(), method, 16_000, 11, sampling, &THREE), BLOCKS);
        let absorbed: Vec<Vec<f64>> = blocks
            .iter()
            .map(|h| {
                let mut per = vec![0.0; r.frames() * 3];
                for k in 0..r.frames() {
                    for (i, patch) in r.scene.patches.iter().enumerate() {
                        for c in 0..3 {
                            per[k * 3 + c] +=
                                patch.area * h[(k * r.patches() + i) * 3 + c] * (1.0 - patch.reflectance[c] as f64);
                        }
                    }
                }
                per
            })
            .collect();
        let (mean, error) = mean_and_error(&absorbed);
        for (k, (m, e)) in mean.iter().zip(&error).enumerate() {
            let z = (m - 10.0) / e;
            eprintln!(
                "{method}, {sampling}, frame {} channel {}: absorbed {m:.5} W of 10 W (z = {z:.2})",
                k / 3,
                k % 3
            );
            assert!(z.abs() < 4.0, "{method}, {sampling}: absorbed {m} W, emitted 10 W, z = {z}");
        }
        let full = trace(&r, 2, 1 << 40);
        assert_eq!(full.stats.escaped, 0, "{method}: rays escaped a closed room");
    }
}

/// The same, with light and walks pressed into corners: the BVH must not drop hits closer than
/// 1e-4 (as a BVH library relight once used did: `docs/engine-notes.md#backoff`), here on a room
/// 1e-3 the size of the unit room.
#[test]
fn a_tiny_closed_room_leaks_no_rays() {
    let scale = 1e-3f32;
    let obj: String = box_room_obj(4)
        .lines()
        .map(|l| match l.strip_prefix("v ") {
            Some(rest) => {
                let v: Vec<f32> = rest.split(' ').map(|x| x.parse::<f32>().unwrap() * scale).collect();
                format!("v {} {} {}\n", v[0], v[1], v[2])
            }
            None => format!("{l}\n"),
        })
        .collect();
    let light = format!(
        "u = [{s}, 0.0, 0.0]\nv = [0.0, 0.0, {s}]\npower = [10.0, 10.0, 10.0]\npositions = [[{a}, {b}, {a}], [{c}, {b}, {c}]]\n",
        s = 0.2 * scale,
        a = 0.11 * scale,
        b = 0.999 * scale,
        c = 0.5 * scale
    );
    let b = bundle("tiny", &job_text("reuse", 20_000, 5, "", &light), &obj, &grey_mtl(0.8));
    let r = renderer(&b);
    let partial = trace(&r, 2, 1 << 40);
    assert!(partial.stats.hits > 80_000);
    assert_eq!(partial.stats.escaped, 0, "rays escaped a closed room of side {scale}");
}

/// A room's answers depend neither on where it stands nor on its coordinates' last digits. The
/// unit room, tilted (so that no wall is axis-aligned and every coordinate rounds), is rendered
/// as it is, moved 10 km from the world's origin (where f32 coordinates have a 1 mm grain: the
/// scene is measured from its own centre, `Scene::origin`), and with every vertex moved by up
/// to 1e-5, the rounding of a file written with 5 or 6 significant digits (its walls' cells
/// then lie in planes up to 1e-5 apart, and before `PlaneClasses::of` checked them, a ray that
/// re-hit its own cell turned back out through its wall: 7 % of rays leaked). None leaks a ray, and each agrees with the room as it is (independent seeds;
/// mean z^2 in [0.6, 1.6], max |z| < 6 over 216 patches x 3 channels x 3 frames).
#[test]
fn a_room_far_from_the_origin_or_with_rounded_coordinates_is_the_same_room() {
    let rotation = glam::DQuat::from_axis_angle(glam::DVec3::ONE.normalize(), 20f64.to_radians());
    let place = |p: [f64; 3], offset: f64| {
        let centre = glam::DVec3::splat(0.5);
        (rotation * (glam::DVec3::from_array(p) - centre) + centre + offset).to_array()
    };
    // Each room: its vertices' and light centres' text, from a point of the unit room.
    let room_at = |name: &str, seed: u64, write: &dyn Fn([f64; 3]) -> String| {
        let obj = map_vertices(&box_room_obj(6), write);
        let edge = |e: [f64; 3]| {
            let e = rotation * glam::DVec3::from_array(e);
            format!("[{:?}, {:?}, {:?}]", e.x, e.y, e.z)
        };
        let centres: Vec<String> =
            THREE.iter().map(|p| format!("[{}]", write(p.map(|x| x as f64)).replace(' ', ", "))).collect();
        let light = format!(
            "u = {}\nv = {}\npower = [10.0, 10.0, 10.0]\npositions = [{}]\n",
            edge([0.2, 0.0, 0.0]),
            edge([0.0, 0.0, 0.2]),
            centres.join(", ")
        );
        let (r, estimates) =
            estimates(&bundle(name, &job_text("reuse", 16_000, seed, "", &light), &obj, &coloured_mtl()), BLOCKS);
        assert_eq!(trace(&r, 2, 1 << 40).stats.escaped, 0, "{name}: rays escaped a closed room");
        (r, estimates)
    };
    let exact = |offset: f64| {
        move |p: [f64; 3]| {
            let [x, y, z] = place(p, offset);
            format!("{x:?} {y:?} {z:?}")
        }
    };
    // Every coordinate moved by up to 1e-5, the same at a corner its cells share (no cracks).
    let jittered = |p: [f64; 3]| {
        let grid = p.map(|x| (x * 6.0).round() as u64);
        let [x, y, z] = place(p, 0.0);
        let jitter = |axis: u64| {
            let h = relight_engine::rng::splitmix64(grid[0] << 40 ^ grid[1] << 20 ^ grid[2] ^ axis << 60);
            (h >> 11) as f64 / (1u64 << 53) as f64 * 2e-5 - 1e-5
        };
        format!("{:?} {:?} {:?}", x + jitter(1), y + jitter(2), z + jitter(3))
    };
    let (tilted, reference) = room_at("tilted", 41, &exact(0.0));
    let (far, far_estimates) = room_at("far", 42, &exact(1e4));
    assert_ne!(far.scene.origin, glam::DVec3::ZERO, "the far room is measured from its own centre");
    assert_eq!(tilted.scene.origin, glam::DVec3::ZERO, "a room near the origin keeps its coordinates");
    assert_estimates_agree("10 km away", &far_estimates, &reference);
    let (_, jittered) = room_at("jittered", 43, &jittered);
    assert_estimates_agree("jittered by 1e-5", &jittered, &reference);
}

/// Check 4: with black walls only the direct term remains; both estimators agree with the
/// patch means of Lambert's contour formula (reference quadrature error below 1e-4 relative).
#[test]
fn direct_term_matches_lamberts_polygon_formula() {
    let black = grey_mtl(0.0);
    for (method, sampling) in methods_and_samplings() {
        let (r, runs) = estimates(&room(6, &black, method, 16_000, 21, sampling, &THREE), BLOCKS);
        let (mean, error) = mean_and_error(&runs);
        assert_agrees(&format!("{method} direct, {sampling}"), &mean, &error, &direct_reference(&r));
    }
}

/// Check 5, exact form: the discrete walk (re-emit from a uniform point of the hit patch)
/// converges to the piecewise-constant form-factor solution itself.
#[test]
fn discrete_walk_matches_the_form_factor_solve() {
    for (method, sampling) in methods_and_samplings() {
        let extra = format!("walk = \"discrete\"\n{sampling}");
        let (r, runs) = estimates(&room(6, &coloured_mtl(), method, 16_000, 31, &extra, &THREE[..2]), BLOCKS);
        let ff = reference::form_factors(&r.scene);
        let row_error = ff.row_sum_error();
        assert!(row_error < 2e-3, "form-factor rows sum to 1 within {row_error}");
        let expected = solved_irradiance(&r);
        let (mean, error) = mean_and_error(&runs);
        eprintln!("{method} discrete: form-factor rows sum to 1 within {row_error:.1e}");
        assert_agrees(&format!("{method} discrete, {sampling}"), &mean, &error, &expected);
    }
}

/// Check 5 on non-convex patches: every wall is an L-shaped face (one patch, traced as its ear
/// triangles) and the square in its notch, and a U-shaped face with a bar across its gap; the
/// discrete walk still converges to the form-factor solve of these polygons (ray tests, uniform
/// points and areas of the ears cover each L and U exactly once). So does the room turned 20
/// degrees, whose faces are planar only to their coordinates' rounding, and no ray leaks from it
/// (a ray leaving an L ignores all of its ears).
#[test]
fn non_convex_patches_match_the_form_factor_solve() {
    let faces = [
        vec![(0.0, 0.0), (1.0, 0.0), (1.0, 0.5), (0.5, 0.5), (0.5, 0.7), (0.0, 0.7)],
        vec![(0.5, 0.5), (1.0, 0.5), (1.0, 0.7), (0.5, 0.7)],
        vec![(0.0, 0.7), (0.3, 0.7), (0.3, 0.9), (0.6, 0.9), (0.6, 0.7), (1.0, 0.7), (1.0, 1.0), (0.0, 1.0)],
        vec![(0.3, 0.7), (0.6, 0.7), (0.6, 0.9), (0.3, 0.9)],
    ];
    let rotation = glam::DQuat::from_axis_angle(glam::DVec3::ONE.normalize(), 20f64.to_radians());
    let turn = |p: [f64; 3]| {
        let [x, y, z] = (rotation * (glam::DVec3::from_array(p) - 0.5) + 0.5).to_array();
        format!("{x:?} {y:?} {z:?}")
    };
    let upright = box_room_with_faces(&faces);
    for (name, obj, seed) in [("upright", upright.clone(), 51), ("turned", map_vertices(&upright, turn), 52)] {
        let job = job_text("reuse", 16_000, seed, "walk = \"discrete\"", &ceiling_light(&THREE[..2]));
        let (r, blocks) = estimates(&bundle("non-convex", &job, &obj, &coloured_mtl()), BLOCKS);
        assert_eq!(r.patches(), 6 * faces.len(), "{name}: one patch per face");
        assert_eq!(r.scene.patches.iter().filter(|p| p.ears.is_some()).count(), 12, "{name}: an L and a U per wall");
        let ff = reference::form_factors(&r.scene);
        let row_error = ff.row_sum_error();
        assert!(row_error < 2e-3, "{name}: form-factor rows sum to 1 within {row_error}");
        let (mean, error) = mean_and_error(&blocks);
        assert_agrees(&format!("{name} non-convex patches, discrete"), &mean, &error, &solved_irradiance(&r));
        assert_eq!(trace(&r, 2, 1 << 40).stats.escaped, 0, "{name}: rays escaped a closed room");
    }
}

/// Check 5, hit-point form: the paper's walk converges to patch means of the continuous
/// solution, not to the piecewise-constant solve. On a coarse room (2x2 patches per wall, where
/// the discretisation error is large) the z-scores against the coarse solve are far above 1,
/// against a 4x finer solve averaged back to the coarse patches close to 1 (mean z^2 < 2: the
/// finer solve keeps a small discretisation error of its own).
#[test]
fn hit_point_walk_matches_a_finer_solve_averaged_back() {
    let (r, runs) = estimates(&room(2, &coloured_mtl(), "reuse", 1_024_000, 41, "", &THREE[..1]), BLOCKS);
    let fine = renderer(&room(2, &coloured_mtl(), "reuse", 1, 1, "patch_size = 0.125", &THREE[..1]));
    assert_eq!(fine.patches(), r.patches() * 16);
    let fine_h = solved_irradiance(&fine);
    let mut averaged = vec![0.0; r.patches() * 3];
    for (i, patch) in fine.scene.patches.iter().enumerate() {
        for c in 0..3 {
            averaged[patch.face * 3 + c] += fine_h[i * 3 + c] * patch.area / r.scene.patches[patch.face].area;
        }
    }
    let coarse = solved_irradiance(&r);
    let (mean, error) = mean_and_error(&runs);
    let (to_fine, max_fine, _) = z_summary(&z_scores(&mean, &error, &averaged));
    let (to_coarse, max_coarse, _) = z_summary(&z_scores(&mean, &error, &coarse));
    eprintln!(
        "hit point: mean z^2 vs finer solve {to_fine:.2} (max {max_fine:.1}), vs coarse solve {to_coarse:.2} (max {max_coarse:.1}); \
         RMS rel. difference coarse vs fine solve {:.4}",
        rms_relative_error(&coarse, &averaged)
    );
    assert!(to_fine < 2.0, "vs finer solve: mean z^2 {to_fine}");
    assert!(to_coarse > 3.0 * to_fine, "the coarse solve should be measurably further away ({to_coarse} vs {to_fine})");
}

/// Check 6: the error against the exact reference falls as 1/sqrt(N) with plain Monte Carlo:
/// quadrupling N halves the RMS error (ratio in [1.6, 2.5] for each step, three seeds averaged
/// per N). Scrambled Sobol' points fall at least as fast and no faster than 1/N (ratio in
/// [1.6, 4.4]); docs/qmc.md measures their rate.
#[test]
fn error_shrinks_as_one_over_sqrt_n() {
    let probe = renderer(&room(4, &coloured_mtl(), "reuse", 1, 1, "walk = \"discrete\"", &THREE[..2]));
    let expected = solved_irradiance(&probe);
    for (sampling, ratios) in [(SAMPLINGS[0], 1.6..4.4), (SAMPLINGS[1], 1.6..2.5)] {
        let extra = format!("walk = \"discrete\"\n{sampling}");
        let rms = |paths: u64| -> f64 {
            let errors: Vec<f64> = (0..3)
                .map(|seed| {
                    let (_, h) = irradiance(&room(4, &coloured_mtl(), "reuse", paths, 100 + seed, &extra, &THREE[..2]));
                    rms_relative_error(&h, &expected).powi(2)
                })
                .collect();
            (errors.iter().sum::<f64>() / 3.0).sqrt()
        };
        let (e1, e4, e16) = (rms(2_000), rms(8_000), rms(32_000));
        eprintln!("{sampling}: RMS relative error: N=2000 {e1:.4}, 8000 {e4:.4}, 32000 {e16:.4}");
        for (a, b) in [(e1, e4), (e4, e16)] {
            assert!(ratios.contains(&(a / b)), "{sampling}: ratio {} (errors {e1}, {e4}, {e16})", a / b);
        }
    }
}

/// The factored solver (used for long animations) agrees with Gauss–Seidel to 1e-9.
#[test]
fn factored_solve_matches_gauss_seidel() {
    let r = renderer(&room(4, &coloured_mtl(), "reuse", 1, 1, "", &THREE[..1]));
    let ff = reference::form_factors(&r.scene);
    let direct = reference::direct_irradiance(&r.scene, &r.light.poses[0]);
    let iterative = reference::solve(&r.scene, &ff, &direct);
    let factored = reference::Solver::new(&r.scene, &ff).solve(&direct);
    for (a, b) in iterative.iter().zip(&factored) {
        for c in 0..3 {
            assert!((a[c] - b[c]).abs() <= 1e-9 * a[c].abs().max(1e-12), "{a:?} vs {b:?}");
        }
    }
}

/// Each method with each sampling (and continuations).
fn methods_and_samplings() -> impl Iterator<Item = (&'static str, &'static str)> {
    ["reuse", "classical"].into_iter().flat_map(|method| SAMPLINGS.map(|sampling| (method, sampling)))
}
