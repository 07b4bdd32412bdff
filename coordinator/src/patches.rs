//! `relight patches JOB --out FILE`: the job's patches and light poses as JSON, patches in the
//! order of the second axis of `radiosity.npy`, so that other tools (`docs/bench/peers.py` feeds
//! them to Radiance) can place sensors on exactly the patches relight reports and emitters where
//! relight's light is. Everything is in world coordinates (`Scene::origin` added back, in f64);
//! a patch's `triangles` index its corners and cover it once (its fan, or its ear clipping when
//! it is not convex); a pose's light emits on the side `u x v` (`LightPose`). `sides` and `rows`
//! say how the rows of `radiosity.npy` map to patches (one per patch, or front and back with
//! `sides = "split"`).

use relight_engine::light::Light;
use relight_engine::scene::Scene;
use relight_engine::sides::Sides;
use serde::Serialize;
use std::path::Path;

#[derive(Serialize)]
struct PatchRecord {
    face: usize,
    area: f64,
    reflectance: [f32; 3],
    normal: [f32; 3],
    vertices: Vec<[f64; 3]>,
    triangles: Vec<[usize; 3]>,
}

#[derive(Serialize)]
struct PoseRecord {
    centre: [f64; 3],
    u: [f32; 3],
    v: [f32; 3],
    power: [f32; 3],
}

#[derive(Serialize)]
struct PatchFile {
    sides: Sides,
    rows: &'static str,
    patches: Vec<PatchRecord>,
    light: Vec<PoseRecord>,
}

fn patch_records(scene: &Scene) -> Vec<PatchRecord> {
    scene
        .patches
        .iter()
        .map(|p| PatchRecord {
            face: p.face,
            area: p.area,
            reflectance: p.reflectance,
            normal: p.normal.to_array(),
            vertices: p.vertices.iter().map(|v| (scene.origin + v.as_dvec3()).to_array()).collect(),
            triangles: p.triangle_corners().collect(),
        })
        .collect()
}

/// The job's poses in world coordinates (as the job gives them).
fn pose_records(light: &Light) -> Vec<PoseRecord> {
    (light.poses.iter().zip(&light.exact_centres))
        .map(|(pose, centre)| PoseRecord {
            centre: centre.to_array(),
            u: pose.u.to_array(),
            v: pose.v.to_array(),
            power: pose.power.to_array(),
        })
        .collect()
}

/// Writes the scene's patches, the light's poses and the rows' sides rule to `out` as JSON.
pub fn write(scene: &Scene, light: &Light, sides: Sides, out: &Path) -> Result<(), String> {
    let file =
        PatchFile { sides, rows: sides.describe_rows(), patches: patch_records(scene), light: pose_records(light) };
    let text = serde_json::to_string(&file).expect("patches serialise");
    relight_output::write_atomic(out, text.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use relight_engine::Bundle;

    /// A 1 m square floor quad at `x = offset .. offset + 1`, split into 2 x 2 patches, under a
    /// light at two positions.
    fn square_at(offset: f64) -> Bundle {
        let o = offset;
        let obj = format!(
            "mtllib q.mtl\nusemtl grey\nv {o} 0 0\nv {o} 0 1\nv {} 0 1\nv {} 0 0\nf 1 2 3 4\n",
            o + 1.0,
            o + 1.0
        );
        let job = format!(
            "scene = \"q.obj\"\npaths = 10\npatch_size = 0.5\n[light]\nu = [0.2, 0.0, 0.0]\nv = [0.0, 0.0, 0.2]\n\
             power = [1.0, 1.0, 1.0]\npositions = [[{}, 0.5, 0.5], [{}, 0.5, 0.5]]\n",
            o + 0.4,
            o + 0.6
        );
        let files = [("q.obj".to_string(), obj), ("q.mtl".to_string(), "newmtl grey\nKd 0.5 0.5 0.5\n".to_string())];
        Bundle { job_path: "t/job.toml".into(), job_text: job, files: files.into_iter().collect() }
    }

    #[test]
    fn corners_and_poses_are_in_world_coordinates() {
        for offset in [0.0, 10_000.0] {
            let bundle = square_at(offset);
            let job = bundle.job().unwrap();
            let scene = bundle.scene(&job).unwrap();
            assert_eq!(scene.origin.x != 0.0, offset != 0.0, "the far square is measured from its centre");
            let patches = patch_records(&scene);
            assert_eq!(patches.len(), 4);
            let xs: Vec<f64> = patches.iter().flat_map(|p| p.vertices.iter().map(|v| v[0])).collect();
            let (lo, hi) = xs.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &x| (lo.min(x), hi.max(x)));
            assert!((lo - offset).abs() < 1e-3 && (hi - offset - 1.0).abs() < 1e-3, "x from {lo} to {hi}");
            for p in &patches {
                assert!((p.area - 0.25).abs() < 1e-9 && p.normal == [0.0, 1.0, 0.0] && p.triangles.len() == 2);
            }
            let poses = pose_records(&job.light);
            assert_eq!(poses.len(), 2);
            assert_eq!(poses[1].centre, [offset + 0.6, 0.5, 0.5]);
        }
    }
}
