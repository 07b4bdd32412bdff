//! Surfaces one face thick, lit from both sides across an animation (issue #23; docs/method.md
//! §5): a partition wall with light positions on both sides, a single-quad table top that the
//! light passes from above to below, and two rooms joined by a doorway that the light walks
//! through. Reuse (full and windowed, both walks) must agree with classical per region (per
//! room, per side of the table top) and per frame, not only in each frame's total: before the
//! side rule, reuse carried light through such faces into the wrong region, and these tests
//! failed with max |z| far above their bound.

use relight_engine::Renderer;
use relight_tests::*;

/// Independent blocks of path indices per estimate (each a full-job estimate, `block_estimates`).
const BLOCKS: u64 = 32;
/// Paths per position: `BLOCKS` blocks of 1,500.
const PATHS: u64 = BLOCKS * 1_500;
/// The bound on |z| of every per-region, per-frame comparison (a few hundred of them in all;
/// for a normal z, P(|z| > 5) is 6e-7), and on the mean z^2 of a scene's comparisons.
const MAX_Z: f64 = 5.0;
const MAX_MEAN_Z2: f64 = 2.0;

/// A quadrilateral face `o, o + a, o + a + b, o + b` (normal `a x b`, its front), the region
/// its one value belongs to (`sides = "one"`), and the regions of its front and back.
struct Face {
    corners: [[f32; 3]; 4],
    one: usize,
    front: usize,
    back: usize,
}

fn quad(o: [f32; 3], a: [f32; 3], b: [f32; 3], one: usize, front: usize, back: usize) -> Face {
    let at = |s: f32, t: f32| std::array::from_fn(|axis| o[axis] + s * a[axis] + t * b[axis]);
    Face { corners: [at(0.0, 0.0), at(1.0, 0.0), at(1.0, 1.0), at(0.0, 1.0)], one, front, back }
}

/// A scene of single faces, its light, and the names of its regions: `one` for a face's single
/// value, `split` for each side's own (the last of them, `outside`, never lit).
struct SideScene {
    name: &'static str,
    faces: Vec<Face>,
    light: String,
    one: Vec<&'static str>,
    split: Vec<&'static str>,
}

impl SideScene {
    fn obj(&self) -> String {
        let mut obj = String::from("mtllib room.mtl\nusemtl grey\n");
        for (f, face) in self.faces.iter().enumerate() {
            for p in face.corners {
                obj.push_str(&format!("v {} {} {}\n", p[0], p[1], p[2]));
            }
            let base = 4 * f;
            obj.push_str(&format!("f {} {} {} {}\n", base + 1, base + 2, base + 3, base + 4));
        }
        obj
    }

    fn bundle(&self, method: &str, seed: u64, extra: &str) -> relight_engine::Bundle {
        let job = job_text(method, PATHS, seed, extra, &self.light);
        bundle(self.name, &job, &self.obj(), "newmtl grey\nKd 0.6 0.6 0.6\n")
    }
}

/// The five walls of a unit room at `x0` other than its wall at `x = 1` (`x0 = 0`) or `x = 1`
/// (`x0 = 1`), normals inward, all in region `room` (their backs `outside`).
fn room_walls(x0: f32, room: usize, outside: usize) -> Vec<Face> {
    let (x, q) = (x0, |o, a, b| quad(o, a, b, room, room, outside));
    let end = if x0 == 0.0 {
        q([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    } else {
        q([x + 1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    };
    vec![
        q([x, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]),
        q([x, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        q([x, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]),
        q([x, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]),
        end,
    ]
}

/// A light `0.1 x 0.1` emitting downwards at `positions`.
fn down_light(positions: &[[f32; 3]]) -> String {
    let list: Vec<String> = positions.iter().map(|p| format!("[{}, {}, {}]", p[0], p[1], p[2])).collect();
    format!("u = [0.1, 0.0, 0.0]\nv = [0.0, 0.0, 0.1]\npower = [10.0, 10.0, 10.0]\npositions = [{}]\n", list.join(", "))
}

/// Two unit rooms side by side, `x` in `[0, 1]` and `[1, 2]`, sharing the single-face wall
/// `x = 1` (front towards the second room) made of `pieces` (`(z0, z1, y0, y1)` rectangles).
fn two_rooms(name: &'static str, pieces: &[(f32, f32, f32, f32)], light: String) -> SideScene {
    let (a, b, wall, outside) = (0, 1, 2, 2);
    let mut faces = room_walls(0.0, a, outside);
    faces.extend(room_walls(1.0, b, outside));
    for &(z0, z1, y0, y1) in pieces {
        faces.push(quad([1.0, y0, z0], [0.0, y1 - y0, 0.0], [0.0, 0.0, z1 - z0], wall, b, a));
    }
    SideScene { name, faces, light, one: vec!["room A", "room B", "wall"], split: vec!["room A", "room B", "outside"] }
}

/// A partition wall with no opening; the light jumps from one side to the other.
fn partition() -> SideScene {
    let positions = [[0.55, 0.9, 0.5], [0.8, 0.9, 0.5], [1.2, 0.9, 0.5], [1.45, 0.9, 0.5]];
    two_rooms("partition", &[(0.0, 1.0, 0.0, 1.0)], down_light(&positions))
}

/// Two rooms joined by a doorway (`z` in `[0.35, 0.65]`, `0.75` high) that the light walks
/// through at height 0.6.
fn doorway() -> SideScene {
    let pieces = [(0.0, 0.35, 0.0, 1.0), (0.65, 1.0, 0.0, 1.0), (0.35, 0.65, 0.75, 1.0)];
    let positions: Vec<[f32; 3]> = (0..6).map(|k| [0.2 + 0.32 * k as f32, 0.6, 0.5]).collect();
    two_rooms("doorway", &pieces, down_light(&positions))
}

/// A unit room with a single-quad table top at height 0.5 (`x`, `z` in `[0.3, 0.7]`, front
/// up); its walls are split at that height into the regions above and below. The light, a
/// vertical `0.1 x 0.1` emitter facing `+x` at `x = 0.12`, moves from above the table to below.
fn table() -> SideScene {
    let (above, below, top, outside) = (0, 1, 2, 2);
    let half = |y0: f32, region: usize| {
        let q = |o, a, b| quad(o, a, b, region, region, outside);
        vec![
            q([0.0, y0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.5, 0.0]),
            q([0.0, y0, 1.0], [0.0, 0.5, 0.0], [1.0, 0.0, 0.0]),
            q([0.0, y0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 1.0]),
            q([1.0, y0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.5, 0.0]),
        ]
    };
    let mut faces = vec![
        quad([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], below, below, outside),
        quad([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0], above, above, outside),
    ];
    faces.extend(half(0.0, below));
    faces.extend(half(0.5, above));
    faces.push(quad([0.3, 0.5, 0.3], [0.0, 0.0, 0.4], [0.4, 0.0, 0.0], top, above, below));
    let list: Vec<String> = [0.85, 0.62, 0.38, 0.15].iter().map(|y| format!("[0.12, {y}, 0.5]")).collect();
    let light = format!(
        "u = [0.0, 0.1, 0.0]\nv = [0.0, 0.0, 0.1]\npower = [10.0, 10.0, 10.0]\npositions = [{}]\n",
        list.join(", ")
    );
    SideScene {
        name: "table",
        faces,
        light,
        one: vec!["above", "below", "table"],
        split: vec!["above", "below", "outside"],
    }
}

/// Per block, the power each region absorbs in each frame, `[frame * regions + region]`:
/// `sum A H (1 - rho)` (channel 0; the scenes are grey) over the region's rows.
fn region_powers(renderer: &Renderer, regions: &[usize], count: usize) -> Vec<Vec<f64>> {
    let frames = renderer.frames();
    block_estimates(renderer, BLOCKS)
        .into_iter()
        .map(|h| {
            let rows = h.len() / 3 / frames;
            assert_eq!(rows, regions.len(), "one region per row");
            let mut power = vec![0.0; frames * count];
            for k in 0..frames {
                for (row, &region) in regions.iter().enumerate() {
                    let patch = &renderer.scene.patches[row * renderer.scene.patches.len() / rows];
                    let absorbed = patch.area * h[(k * rows + row) * 3] * (1.0 - patch.reflectance[0] as f64);
                    power[k * count + region] += absorbed;
                }
            }
            power
        })
        .collect()
}

/// The z-scores of `estimate` against `reference` (both block estimates), per frame and region.
fn z_against(estimate: &[Vec<f64>], reference: &[Vec<f64>]) -> Vec<f64> {
    let ((me, se), (mr, sr)) = (mean_and_error(estimate), mean_and_error(reference));
    (0..me.len()).map(|i| (me[i] - mr[i]) / (se[i].powi(2) + sr[i].powi(2)).sqrt().max(1e-300)).collect()
}

/// Reuse, full and windowed (W = 1), against classical per region and frame, for both walks,
/// with `sides` (`extra` keys); `regions` names the region of each row, `names` the regions.
fn check_reuse_against_classical(scene: &SideScene, extra: &str, regions: &[usize], names: &[&str]) {
    let mut all = Vec::new();
    for walk in ["hit_point", "discrete"] {
        let keys = |more: &str| format!("walk = \"{walk}\"\n{extra}\n{more}");
        let powers = |method, seed, more: &str| {
            region_powers(&renderer(&scene.bundle(method, seed, &keys(more))), regions, names.len())
        };
        let classical = powers("classical", 11, "");
        for (label, seed, more) in [("full", 12, ""), ("window 1", 13, "reuse_window = 1")] {
            let z = z_against(&powers("reuse", seed, more), &classical);
            let (mean_sq, max, _) = z_summary(&z);
            let worst =
                z.iter().map(|v| v.abs()).enumerate().fold((0, 0.0), |m, (i, v)| if v > m.1 { (i, v) } else { m });
            let (frame, region) = (worst.0 / names.len(), names[worst.0 % names.len()]);
            eprintln!(
                "{} {extra:?} {walk}, reuse {label}: mean z^2 {mean_sq:.2}, max |z| {max:.2} (frame {frame}, {region})",
                scene.name
            );
            all.extend(z);
        }
    }
    let (mean_sq, max, count) = z_summary(&all);
    assert!(
        max < MAX_Z && mean_sq < MAX_MEAN_Z2,
        "{} {extra:?}: reuse against classical per region and frame: mean z^2 {mean_sq:.2}, max |z| {max:.2} over {count}",
        scene.name
    );
}

fn check_one_side(scene: SideScene) {
    let regions: Vec<usize> = scene.faces.iter().map(|f| f.one).collect();
    check_reuse_against_classical(&scene, "", &regions, &scene.one);
}

#[test]
fn reuse_is_unbiased_across_a_partition_wall() {
    check_one_side(partition());
}

#[test]
fn reuse_is_unbiased_above_and_below_a_table_top() {
    check_one_side(table());
}

#[test]
fn reuse_is_unbiased_through_a_doorway() {
    check_one_side(doorway());
}

fn check_split_sides(scene: SideScene) {
    let regions: Vec<usize> = scene.faces.iter().flat_map(|f| [f.front, f.back]).collect();
    check_reuse_against_classical(&scene, "sides = \"split\"", &regions, &scene.split);
}

/// Each side its own radiosity: with `sides = "split"`, reuse agrees with classical per side
/// (the partition's side in each room counted with that room, the table top's top with the
/// region above and its underside with the region below).
#[test]
fn split_sides_are_unbiased_across_a_partition_wall() {
    check_split_sides(partition());
}

#[test]
fn split_sides_are_unbiased_above_and_below_a_table_top() {
    check_split_sides(table());
}

#[test]
fn split_sides_are_unbiased_through_a_doorway() {
    check_split_sides(doorway());
}

/// The same paths deposit the same integers with split sides, only into the row of the side
/// they arrive on: a face's one value is exactly the sum of its two sides', for both methods
/// and walks, full and windowed reuse. The outside of the closed rooms is never lit, and
/// classical's one-sided partition (the glow) shows: the wall's side in the dark room
/// gathers only what reaches that room.
#[test]
fn split_sides_sum_to_the_one_value_bit_for_bit() {
    let scene = doorway();
    for walk in ["hit_point", "discrete"] {
        for (method, more) in [("classical", ""), ("reuse", ""), ("reuse", "reuse_window = 1")] {
            let keys = |sides: &str| format!("walk = \"{walk}\"\n{more}\nsides = \"{sides}\"");
            let one = renderer(&scene.bundle(method, 21, &keys("one")));
            let split = renderer(&scene.bundle(method, 21, &keys("split")));
            let (a, b) = (trace(&one, 2, 1 << 40), trace(&split, 2, 5_000));
            assert_eq!((one.rows(), split.rows()), (scene.faces.len(), 2 * scene.faces.len()));
            assert_eq!(a.stats, b.stats, "{method} {more} {walk}: the same paths");
            let frames = one.frames();
            for (i, face) in scene.faces.iter().enumerate() {
                for k in 0..frames {
                    for c in 0..3 {
                        let at = |p: &relight_engine::Partial, row: usize| p.values[(row * frames + k) * 3 + c];
                        let (front, back) = (at(&b, 2 * i), at(&b, 2 * i + 1));
                        assert_eq!(at(&a, i), front + back, "{method} {more} {walk}: face {i}, frame {k}");
                        if face.back == 2 {
                            assert_eq!(back, 0, "{method} {more} {walk}: the outside of face {i} is lit");
                        }
                    }
                }
            }
        }
    }
}

/// A closed room of thick geometry (a unit box, light inside) gives with split sides exactly
/// the one-sided values on the fronts and zero on the backs; and the outputs say which row is
/// which (run.json's `sides`, `rows`, `patch_rows`; radiosity.npy has twice the rows).
#[test]
fn split_sides_of_a_closed_room_are_its_fronts() {
    let job = |sides: &str| {
        job_text(
            "reuse",
            2_000,
            3,
            &format!("sides = \"{sides}\""),
            &ceiling_light(&[[0.4, 0.95, 0.5], [0.6, 0.95, 0.5]]),
        )
    };
    let closed = |sides: &str| renderer(&bundle("closed", &job(sides), &box_room_obj(2), &coloured_mtl()));
    let (one, split) = (closed("one"), closed("split"));
    let (a, b) = (one.radiosity(&trace(&one, 2, 1 << 40)), split.radiosity(&trace(&split, 2, 1 << 40)));
    for k in 0..one.frames() {
        for i in 0..one.patches() {
            for c in 0..3 {
                let value = |v: &[f32], row: usize, rows: usize| v[(k * rows + row) * 3 + c];
                assert_eq!(value(&b, 2 * i, 2 * one.patches()).to_bits(), value(&a, i, one.patches()).to_bits());
                assert_eq!(value(&b, 2 * i + 1, 2 * one.patches()), 0.0, "the outside of patch {i}");
            }
        }
    }
    let dir = relight_tests::scratch_dir("sides");
    std::fs::write(
        dir.join("job.toml"),
        job("split") + "[camera]\neye = [0.5, 0.5, 0.9]\nlook_at = [0.5, 0.5, 0.0]\nwidth = 16\nheight = 16\n",
    )
    .unwrap();
    std::fs::write(dir.join("room.obj"), box_room_obj(2)).unwrap();
    std::fs::write(dir.join("room.mtl"), coloured_mtl()).unwrap();
    let output = std::process::Command::new(binary("relight"))
        .args(["render", dir.join("job.toml").to_str().unwrap(), "--quiet", "--out"])
        .arg(dir.join("out"))
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("out/run.json")).unwrap()).unwrap();
    assert_eq!((summary["sides"].as_str(), summary["rows"].as_u64()), (Some("split"), Some(48)));
    assert!(summary["patch_rows"].as_str().unwrap().contains("2i+1"), "{summary}");
    let npy = std::fs::read(dir.join("out/radiosity.npy")).unwrap();
    assert!(String::from_utf8_lossy(&npy[..128]).contains("(2, 48, 3)"), "radiosity.npy's shape");
    assert!(dir.join("out/frames/frame.0002.png").exists());
    let _ = std::fs::remove_dir_all(&dir);
}
