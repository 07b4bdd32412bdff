//! What the viewer needs of a run besides `radiosity.npy`, written into OUT once, before the
//! trace, by `render` and `serve` (so a running job can be viewed): `mesh.bin` and `view.json`.
//!
//! `mesh.bin` (little-endian; every section starts at a multiple of its element size):
//!
//! | section | type | count | what |
//! |---|---|---|---|
//! | header | 8 bytes + 6 x u32 | 1 | magic `RLMESH\0\0`, version, patches, vertices, triangles, corners, frames |
//! | area | f64 | patches | `A_i`, the weights of smooth shading's corner means |
//! | position | f32 x 3 | vertices | each patch's polygon corners in scene coordinates (`Scene::origin`) |
//! | first vertex | u32 | patches + 1 | patch `i` owns vertices `first[i]..first[i+1]` |
//! | triangle | u32 x 3 | triangles | vertex indices, counter-clockwise seen from the patch's normal |
//! | row | u32 x 2 | patches | the patch's row in radiosity.npy seen from its normal's side and from behind |
//! | corner | u32 x 2 | vertices | the vertex's smooth-shading corner on each side (`image::corner_table`) |
//! | light | f32 x 12 | frames | the light's centre, `u`, `v` and exitance `Phi_k / A_L` (RGB) per frame |
//!
//! Patches are two-sided today (`sides = "both"`): both rows are the patch's index and both
//! corners equal. A split of sides into rows of their own only changes what is written here.
//! `view.json` ([`ViewInfo`]) holds the counts, the camera and the scene's origin.

use relight_engine::job::{Camera, Shading};
use relight_engine::light::Light;
use relight_engine::scene::Scene;
use relight_engine::sides::Sides;
use relight_output::image;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const MESH_FILE: &str = "mesh.bin";
pub const VIEW_FILE: &str = "view.json";
const MAGIC: &[u8; 8] = b"RLMESH\0\0";
const VERSION: u32 = 1;
const HEADER_BYTES: usize = 8 + 6 * 4;
/// f32 values per frame in the light section.
const LIGHT_VALUES: usize = 12;

/// `view.json`: what the page needs to know before it reads `mesh.bin`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewInfo {
    pub format: String,
    pub version: u32,
    pub engine_version: String,
    pub frames: usize,
    pub patches: usize,
    /// Rows of `radiosity.npy` (its second axis).
    pub rows: usize,
    /// `"both"`: one row per patch, for light on either side.
    pub sides: String,
    pub vertices: usize,
    pub triangles: usize,
    pub corners: usize,
    pub mesh_bytes: u64,
    /// Where the scene's coordinates are measured from, in the job's world coordinates.
    pub origin: [f64; 3],
    pub bounds_min: [f32; 3],
    pub bounds_max: [f32; 3],
    /// The job's camera in scene coordinates (as the PNG frames see it).
    pub camera: Option<CameraInfo>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub eye: [f64; 3],
    pub look_at: [f64; 3],
    pub up: [f32; 3],
    pub fov_y_deg: f32,
    pub width: u32,
    pub height: u32,
    /// `"smooth"` or `"flat"`.
    pub shading: String,
}

/// The viewer's files of a run: the description and `mesh.bin`'s bytes.
pub struct SceneFiles {
    pub info: ViewInfo,
    pub mesh: Vec<u8>,
}

impl SceneFiles {
    /// The files of `scene` lit by `light` (in the scene's coordinates, as `Renderer::light`).
    pub fn of(scene: &Scene, light: &Light, camera: Option<&Camera>, sides: Sides) -> SceneFiles {
        let mesh = Mesh::of(scene, light, sides);
        let bytes = mesh.encode();
        let origin = scene.origin;
        let camera = camera.map(|c| CameraInfo {
            eye: (c.eye - origin).to_array(),
            look_at: (c.look_at - origin).to_array(),
            up: c.up.to_array(),
            fov_y_deg: c.fov_y_deg,
            width: c.width,
            height: c.height,
            shading: match c.shading {
                Shading::Smooth => "smooth",
                Shading::Flat => "flat",
            }
            .into(),
        });
        let info = ViewInfo {
            format: "relight-view".into(),
            version: VERSION,
            engine_version: relight_engine::ENGINE_VERSION.into(),
            frames: light.poses.len(),
            patches: scene.patches.len(),
            rows: scene.patches.len(),
            sides: "both".into(),
            vertices: mesh.positions.len(),
            triangles: mesh.triangles.len(),
            corners: mesh.corner_count,
            mesh_bytes: bytes.len() as u64,
            origin: origin.to_array(),
            bounds_min: scene.bounds_min.to_array(),
            bounds_max: scene.bounds_max.to_array(),
            camera,
        };
        SceneFiles { info, mesh: bytes }
    }

    /// Writes `mesh.bin`, then `view.json` (each atomically), into `out`.
    pub fn write(&self, out: &Path) -> Result<(), String> {
        relight_output::write_atomic(&out.join(MESH_FILE), &self.mesh)?;
        let text = serde_json::to_string_pretty(&self.info).expect("the view info serialises");
        relight_output::write_atomic(&out.join(VIEW_FILE), format!("{text}\n").as_bytes())
    }
}

/// Writes the viewer's files of a run into `out` (`light` in the scene's coordinates).
pub fn write(out: &Path, scene: &Scene, light: &Light, camera: Option<&Camera>, sides: Sides) -> Result<(), String> {
    SceneFiles::of(scene, light, camera, sides).write(out)
}

/// `mesh.bin`'s sections, as arrays.
#[derive(Debug, PartialEq)]
struct Mesh {
    areas: Vec<f64>,
    positions: Vec<[f32; 3]>,
    first_vertex: Vec<u32>,
    triangles: Vec<[u32; 3]>,
    rows: Vec<[u32; 2]>,
    corners: Vec<[u32; 2]>,
    corner_count: usize,
    light: Vec<[f32; LIGHT_VALUES]>,
}

impl Mesh {
    /// The mesh of `scene`: each patch's front and back rows and corners (the same row and corner
    /// for both sides unless `sides` splits them).
    fn of(scene: &Scene, light: &Light, sides: Sides) -> Mesh {
        let (corner_table, corner_count) = image::corner_table(scene, sides);
        let per_patch = sides.per_patch();
        let side_rows = |i: usize| [per_patch * i, per_patch * i + per_patch - 1];
        let mut mesh = Mesh {
            areas: scene.patches.iter().map(|p| p.area).collect(),
            positions: Vec::new(),
            first_vertex: vec![0],
            triangles: Vec::new(),
            rows: (0..scene.patches.len()).map(|i| side_rows(i).map(|row| row as u32)).collect(),
            corners: (0..scene.patches.len())
                .flat_map(|i| {
                    let [front, back] = side_rows(i).map(|row| &corner_table[row]);
                    front.iter().zip(back).map(|(&f, &b)| [f, b])
                })
                .collect(),
            corner_count,
            light: light.poses.iter().map(light_values).collect(),
        };
        for patch in &scene.patches {
            let first = mesh.positions.len() as u32;
            mesh.positions.extend(patch.vertices.iter().map(|v| v.to_array()));
            for [a, b, c] in patch.triangle_corners() {
                let [pa, pb, pc] = [a, b, c].map(|i| patch.vertices[i]);
                // Wound so that the side the normal points to is the front (WebGL's default).
                let order = if (pb - pa).cross(pc - pa).dot(patch.normal) >= 0.0 { [a, b, c] } else { [a, c, b] };
                mesh.triangles.push(order.map(|i| first + i as u32));
            }
            mesh.first_vertex.push(mesh.positions.len() as u32);
        }
        assert_eq!(mesh.corners.len(), mesh.positions.len(), "one corner per patch vertex");
        mesh
    }

    fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_BYTES + self.areas.len() * 8 + self.positions.len() * 20);
        out.extend_from_slice(MAGIC);
        let counts = [
            VERSION as usize,
            self.areas.len(),
            self.positions.len(),
            self.triangles.len(),
            self.corner_count,
            self.light.len(),
        ];
        for count in counts {
            out.extend_from_slice(&u32::try_from(count).expect("counts fit in u32 (MAX_PATCHES)").to_le_bytes());
        }
        out.extend(self.areas.iter().flat_map(|a| a.to_le_bytes()));
        let words = |out: &mut Vec<u8>, values: &mut dyn Iterator<Item = [u8; 4]>| out.extend(values.flatten());
        words(&mut out, &mut self.positions.iter().flatten().map(|v| v.to_le_bytes()));
        words(&mut out, &mut self.first_vertex.iter().map(|v| v.to_le_bytes()));
        words(&mut out, &mut self.triangles.iter().flatten().map(|v| v.to_le_bytes()));
        words(&mut out, &mut self.rows.iter().flatten().map(|v| v.to_le_bytes()));
        words(&mut out, &mut self.corners.iter().flatten().map(|v| v.to_le_bytes()));
        words(&mut out, &mut self.light.iter().flatten().map(|v| v.to_le_bytes()));
        out
    }

    /// Reads `mesh.bin`, checking every index against its section: a torn or foreign file gives
    /// the reason, never a panic or a page drawing garbage.
    fn decode(bytes: &[u8]) -> Result<Mesh, String> {
        let mut reader = Reader { bytes, at: 0 };
        if reader.take(8)? != MAGIC {
            return Err("not a relight mesh (no RLMESH magic)".into());
        }
        let [version, patches, vertices, triangles, corner_count, frames] = [(); 6].map(|_| reader.u32());
        if version? != VERSION {
            return Err("written by another relight version: render again to rewrite it".into());
        }
        let (patches, vertices, triangles) = (patches? as usize, vertices? as usize, triangles? as usize);
        let (corner_count, frames) = (corner_count? as usize, frames? as usize);
        let expected = HEADER_BYTES + patches * 8 + vertices * 20 + (patches + 1) * 4 + triangles * 12 + patches * 8;
        if bytes.len() != expected + frames * LIGHT_VALUES * 4 {
            return Err(format!("{} bytes, its counts need {}", bytes.len(), expected + frames * LIGHT_VALUES * 4));
        }
        let mesh = Mesh {
            areas: reader
                .take(patches * 8)?
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            positions: reader.arrays(vertices, f32::from_le_bytes)?,
            first_vertex: reader.arrays::<1, u32>(patches + 1, u32::from_le_bytes)?.into_iter().map(|[v]| v).collect(),
            triangles: reader.arrays(triangles, u32::from_le_bytes)?,
            rows: reader.arrays(patches, u32::from_le_bytes)?,
            corners: reader.arrays(vertices, u32::from_le_bytes)?,
            corner_count,
            light: reader.arrays(frames, f32::from_le_bytes)?,
        };
        mesh.check()?;
        Ok(mesh)
    }

    /// Every index in range: vertices of each patch consecutive, triangles within their
    /// patch, corners below the corner count.
    fn check(&self) -> Result<(), String> {
        let vertices = self.positions.len() as u32;
        if self.first_vertex[0] != 0
            || self.first_vertex.windows(2).any(|w| w[0] > w[1])
            || *self.first_vertex.last().expect("patches + 1 entries") != vertices
        {
            return Err("its patches' vertex ranges are not consecutive".into());
        }
        if self.triangles.iter().flatten().any(|&v| v >= vertices) {
            return Err("a triangle names a vertex it does not have".into());
        }
        if self.corners.iter().flatten().any(|&c| c as usize >= self.corner_count) {
            return Err("a vertex names a corner it does not have".into());
        }
        Ok(())
    }
}

/// The light section's values of one pose: centre, `u`, `v`, exitance `Phi / A_L`.
fn light_values(pose: &relight_engine::light::LightPose) -> [f32; LIGHT_VALUES] {
    let exitance = pose.power / pose.area;
    let mut values = [0.0; LIGHT_VALUES];
    for (i, v) in [pose.centre, pose.u, pose.v, exitance].iter().enumerate() {
        values[i * 3..i * 3 + 3].copy_from_slice(&v.to_array());
    }
    values
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let slice = self.bytes.get(self.at..self.at + n).ok_or("cut short")?;
        self.at += n;
        Ok(slice)
    }

    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    /// `count` arrays of `N` four-byte values.
    fn arrays<const N: usize, T: Copy + Default>(
        &mut self,
        count: usize,
        decode: fn([u8; 4]) -> T,
    ) -> Result<Vec<[T; N]>, String> {
        let bytes = self.take(count * N * 4)?;
        Ok(bytes
            .chunks_exact(N * 4)
            .map(|chunk| std::array::from_fn(|i| decode(chunk[i * 4..i * 4 + 4].try_into().expect("4 bytes"))))
            .collect())
    }
}

/// Checks `mesh.bin`'s bytes against `view.json`: its counts, and rows below `info.rows`.
pub fn check(info: &ViewInfo, bytes: &[u8]) -> Result<(), String> {
    let mesh = Mesh::decode(bytes)?;
    let counts = (mesh.areas.len(), mesh.positions.len(), mesh.triangles.len(), mesh.corner_count, mesh.light.len());
    if counts != (info.patches, info.vertices, info.triangles, info.corners, info.frames) {
        return Err(format!("its counts {counts:?} are not view.json's: the two files are of different runs"));
    }
    if mesh.rows.iter().flatten().any(|&r| r as usize >= info.rows) {
        return Err(format!("a patch names a row beyond the {} of view.json", info.rows));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use relight_engine::Bundle;

    fn cornell() -> (Scene, Light, Option<Camera>) {
        let bundle = Bundle::embedded();
        let job = bundle.job().unwrap();
        let scene = bundle.scene(&job).unwrap();
        let light = job.light.relative_to(scene.origin);
        (scene, light, job.camera)
    }

    /// The mesh reads back as written, every triangle faces its patch's normal, and its corners
    /// are smooth shading's (`image::corner_table`).
    #[test]
    fn the_mesh_round_trips_and_faces_its_normals() {
        let (scene, light, camera) = cornell();
        let files = SceneFiles::of(&scene, &light, camera.as_ref(), Sides::One);
        let mesh = Mesh::decode(&files.mesh).unwrap();
        assert_eq!(mesh, Mesh::of(&scene, &light, Sides::One));
        check(&files.info, &files.mesh).unwrap();
        assert_eq!(files.info.frames, light.poses.len());
        assert_eq!(files.mesh.len() as u64, files.info.mesh_bytes);
        let (table, count) = image::corner_table(&scene, Sides::One);
        assert_eq!(mesh.corner_count, count);
        for (i, patch) in scene.patches.iter().enumerate() {
            let range = mesh.first_vertex[i] as usize..mesh.first_vertex[i + 1] as usize;
            assert_eq!(mesh.corners[range.clone()].iter().map(|c| c[0]).collect::<Vec<_>>(), table[i]);
            let positions: Vec<[f32; 3]> = patch.vertices.iter().map(|v| v.to_array()).collect();
            assert_eq!(mesh.positions[range], positions[..]);
            assert_eq!(mesh.rows[i], [i as u32; 2]);
        }
        for t in &mesh.triangles {
            let patch = mesh.first_vertex.partition_point(|&f| f <= t[0]) - 1;
            let [a, b, c] = t.map(|v| glam::Vec3::from(mesh.positions[v as usize]));
            assert!((b - a).cross(c - a).dot(scene.patches[patch].normal) > 0.0, "triangle {t:?} faces away");
            assert!(t.iter().all(|&v| (mesh.first_vertex[patch]..mesh.first_vertex[patch + 1]).contains(&v)));
        }
        let pose = &light.poses[3];
        assert_eq!(mesh.light[3][..3], pose.centre.to_array());
        assert_eq!(mesh.light[3][9], pose.power.x / pose.area);
    }

    /// With split sides, patch `i`'s front is row `2i` and its back row `2i + 1`, and the two sides
    /// of a face never share a smooth-shading corner (image.rs's table of those rows).
    #[test]
    fn split_sides_give_each_patch_a_front_and_a_back_row() {
        let (scene, light, camera) = cornell();
        let files = SceneFiles::of(&scene, &light, camera.as_ref(), Sides::Split);
        let mesh = Mesh::decode(&files.mesh).unwrap();
        let (table, count) = image::corner_table(&scene, Sides::Split);
        assert_eq!(mesh.corner_count, count);
        for i in 0..scene.patches.len() {
            assert_eq!(mesh.rows[i], [2 * i as u32, 2 * i as u32 + 1]);
            let range = mesh.first_vertex[i] as usize..mesh.first_vertex[i + 1] as usize;
            let corners = &mesh.corners[range];
            assert_eq!(corners.iter().map(|c| c[0]).collect::<Vec<_>>(), table[2 * i]);
            assert_eq!(corners.iter().map(|c| c[1]).collect::<Vec<_>>(), table[2 * i + 1]);
            assert!(corners.iter().all(|[front, back]| front != back), "patch {i}'s sides share a corner");
        }
    }

    /// A torn, foreign or mismatched mesh is refused with the reason.
    #[test]
    fn torn_and_foreign_meshes_are_refused() {
        let (scene, light, camera) = cornell();
        let files = SceneFiles::of(&scene, &light, camera.as_ref(), Sides::One);
        let torn = &files.mesh[..files.mesh.len() - 4];
        assert!(check(&files.info, torn).unwrap_err().contains("bytes"));
        assert!(check(&files.info, b"\x89PNG\r\n\x1a\n and more").unwrap_err().contains("magic"));
        let fewer_rows = ViewInfo { rows: files.info.rows - 1, ..files.info.clone() };
        assert!(check(&fewer_rows, &files.mesh).unwrap_err().contains("row"));
        let other_run = ViewInfo { frames: files.info.frames + 1, ..files.info.clone() };
        assert!(check(&other_run, &files.mesh).unwrap_err().contains("different runs"));
        let mut bad_index = files.mesh.clone();
        let triangles_at =
            HEADER_BYTES + files.info.patches * 8 + files.info.vertices * 12 + (files.info.patches + 1) * 4;
        bad_index[triangles_at..triangles_at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(check(&files.info, &bad_index).unwrap_err().contains("vertex"));
    }
}
