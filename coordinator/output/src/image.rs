//! Frames as pictures: a pinhole camera over the patches, flat or smooth (vertex-interpolated)
//! shading of the radiosity, written as linear-RGB OpenEXR and tone-mapped sRGB PNG.
//!
//! The emitter is drawn where the camera sees its emitting side, with its exitance `Phi / A_L`.
//! With `sides = "split"` a patch shows the radiosity of the side facing the camera.

use glam::Vec3;
use rayon::prelude::*;
use relight_engine::bvh::Plane;
use relight_engine::job::{Camera, Shading};
use relight_engine::light::LightPose;
use relight_engine::sides::{Arrival, Sides};
use relight_engine::Renderer;
use std::collections::HashMap;
use std::path::Path;

/// Samples per pixel side (2 x 2 stratified, for clean edges).
const SUPERSAMPLE: u32 = 2;

/// A linear-RGB image, row-major from the top.
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[f32; 3]>,
}

/// What a supersample sees, found once and shaded per frame.
#[derive(Clone, Copy)]
enum Sample {
    Miss,
    /// A patch hit, as the row of its side the camera sees (the patch itself unless the sides
    /// are split), the corner ids of the fan triangle hit and the barycentric weights.
    Patch {
        row: u32,
        corners: [u32; 3],
        weights: [f32; 3],
        distance: f32,
    },
}

/// The camera's view of the scene: its samples and rays, and the corner table for smooth
/// shading (a corner is shared by the coplanar patches meeting at one point).
pub struct View {
    camera: Camera,
    samples: Vec<Sample>,
    rays: Vec<(Vec3, Vec3)>,
    /// Per row (a patch, or a side of one), the corner id of each of its patch's vertices.
    patch_corners: Vec<Vec<u32>>,
    corner_count: usize,
}

impl View {
    pub fn new(renderer: &Renderer, camera: &Camera) -> View {
        let (patch_corners, corner_count) = corner_table(&renderer.scene, renderer.settings.sides);
        // The camera is given in world coordinates; the scene may be measured from an origin of
        // its own (`Scene::origin`), and then the eye is moved to it in f64. At the world's
        // origin the view is computed in f32, as before, so that frames keep their bits.
        let origin = renderer.scene.origin;
        let (eye, forward) = if origin == glam::DVec3::ZERO {
            let (eye, look_at) = (camera.eye.as_vec3(), camera.look_at.as_vec3());
            (eye, (look_at - eye).normalize())
        } else {
            ((camera.eye - origin).as_vec3(), (camera.look_at - camera.eye).normalize().as_vec3())
        };
        let right = forward.cross(camera.up).normalize();
        let up = right.cross(forward);
        let tan_half = (camera.fov_y_deg.to_radians() * 0.5).tan();
        let aspect = camera.width as f32 / camera.height as f32;
        let (sw, sh) = (camera.width * SUPERSAMPLE, camera.height * SUPERSAMPLE);
        let rays: Vec<(Vec3, Vec3)> = (0..sw * sh)
            .map(|i| {
                let (x, y) = (i % sw, i / sw);
                let px = ((x as f32 + 0.5) / sw as f32 * 2.0 - 1.0) * tan_half * aspect;
                let py = (1.0 - (y as f32 + 0.5) / sh as f32 * 2.0) * tan_half;
                (eye, (forward + px * right + py * up).normalize())
            })
            .collect();
        let samples = rays
            .par_iter()
            .map(|&(origin, direction)| match renderer.accel.nearest(origin, direction, &Plane::NONE) {
                None => Sample::Miss,
                Some(hit) => {
                    let point = origin + direction * hit.distance;
                    let patch = hit.patch as usize;
                    let side = || Arrival::of(direction, renderer.scene.patches[patch].normal);
                    let row = renderer.settings.sides.row(patch, side);
                    let (corners, weights) = locate(renderer, &patch_corners, patch, row, point);
                    Sample::Patch { row: row as u32, corners, weights, distance: hit.distance }
                }
            })
            .collect();
        View { camera: camera.clone(), samples, rays, patch_corners, corner_count }
    }

    /// Shades frame `frame` from its radiosity `values` (`[row][rgb]`). Also returns whether
    /// each pixel shows the emitter (left out of the exposure).
    pub fn shade(&self, renderer: &Renderer, values: &[f32], frame: usize) -> (Image, Vec<bool>) {
        assert_eq!(values.len(), renderer.rows() * 3, "one frame's radiosity");
        let value = |patch: usize| [values[patch * 3], values[patch * 3 + 1], values[patch * 3 + 2]];
        let corners = match self.camera.shading {
            Shading::Smooth => corner_values(renderer, &self.patch_corners, self.corner_count, values),
            Shading::Flat => Vec::new(),
        };
        let pose = &renderer.light.poses[frame];
        let exitance = (pose.power / pose.area).to_array();
        let (w, h) = (self.camera.width, self.camera.height);
        let mut pixels = vec![[0.0f32; 3]; (w * h) as usize];
        let mut emitter = vec![false; (w * h) as usize];
        let sw = w * SUPERSAMPLE;
        let share = 1.0 / (SUPERSAMPLE * SUPERSAMPLE) as f32;
        for (index, (sample, &(origin, direction))) in self.samples.iter().zip(&self.rays).enumerate() {
            let pixel = ((index as u32 / sw / SUPERSAMPLE) * w + (index as u32 % sw) / SUPERSAMPLE) as usize;
            let scene_distance = match sample {
                Sample::Miss => f32::INFINITY,
                Sample::Patch { distance, .. } => *distance,
            };
            let colour = match (light_hit(pose, origin, direction), sample) {
                (Some(t), _) if t < scene_distance => {
                    emitter[pixel] = true;
                    exitance
                }
                (_, Sample::Miss) => [0.0; 3],
                (_, Sample::Patch { row, corners: ids, weights, .. }) => match self.camera.shading {
                    Shading::Flat => value(*row as usize),
                    Shading::Smooth => {
                        let mut out = [0.0; 3];
                        for (id, wt) in ids.iter().zip(weights) {
                            for c in 0..3 {
                                out[c] += wt * corners[*id as usize][c];
                            }
                        }
                        out
                    }
                },
            };
            for c in 0..3 {
                pixels[pixel][c] += colour[c] * share;
            }
        }
        (Image { width: w, height: h, pixels }, emitter)
    }
}

/// Distance along the ray to the emitter's front side, if it is seen.
fn light_hit(pose: &LightPose, origin: Vec3, direction: Vec3) -> Option<f32> {
    let denom = direction.dot(pose.normal);
    if denom >= 0.0 {
        return None; // the camera sees its back, or it is edge-on: it emits nothing this way
    }
    let t = (pose.centre - origin).dot(pose.normal) / denom;
    if t <= 0.0 {
        return None;
    }
    // The hit's `(s, r)` with `local = s u + r v`, by the dual basis: `u` and `v` need not be
    // orthogonal (the emitter may be a parallelogram).
    let local = origin + direction * t - pose.centre;
    let s = local.cross(pose.v).dot(pose.normal) / pose.area;
    let r = pose.u.cross(local).dot(pose.normal) / pose.area;
    (s.abs() <= 0.5 && r.abs() <= 0.5).then_some(t)
}

/// Gives every vertex of every row (a patch, or a side of one) a corner id; coplanar patches
/// meeting at a point share it, on the same side (a back's corners are keyed by the reversed
/// normal, so the two sides of a face never share one). Smooth shading gives a corner the
/// area-weighted mean radiosity of its rows (`corner_values`; the viewer does the same from
/// `OUT/mesh.bin`).
pub fn corner_table(scene: &relight_engine::scene::Scene, sides: Sides) -> (Vec<Vec<u32>>, usize) {
    let q = scene.scale() * 1e-5;
    let mut ids: HashMap<([i64; 3], [i64; 3]), u32> = HashMap::new();
    let table = (0..scene.patches.len() * sides.per_patch())
        .map(|row| {
            let (patch, side) = sides.patch_of(row);
            let patch = &scene.patches[patch];
            let facing = if side == Some(Arrival::Back) { -patch.normal } else { patch.normal };
            let n = (facing * 1e3).round();
            patch
                .vertices
                .iter()
                .map(|v| {
                    let p = (*v / q).round();
                    let key = ([p.x as i64, p.y as i64, p.z as i64], [n.x as i64, n.y as i64, n.z as i64]);
                    let next = ids.len() as u32;
                    *ids.entry(key).or_insert(next)
                })
                .collect()
        })
        .collect();
    (table, ids.len())
}

/// Radiosity at each corner: the area-weighted mean of the rows sharing it.
fn corner_values(renderer: &Renderer, table: &[Vec<u32>], count: usize, values: &[f32]) -> Vec<[f32; 3]> {
    let mut sums = vec![([0.0f64; 3], 0.0f64); count];
    for (i, ids) in table.iter().enumerate() {
        let patch = &renderer.scene.patches[renderer.settings.sides.patch_of(i).0];
        for &id in ids {
            let entry = &mut sums[id as usize];
            for c in 0..3 {
                entry.0[c] += values[i * 3 + c] as f64 * patch.area;
            }
            entry.1 += patch.area;
        }
    }
    sums.iter().map(|(s, a)| [(s[0] / a) as f32, (s[1] / a) as f32, (s[2] / a) as f32]).collect()
}

/// The triangle of `patch` containing `point` (or nearest to containing it), as the corner
/// ids of `row` (the side seen) and clamped barycentric weights.
fn locate(renderer: &Renderer, table: &[Vec<u32>], patch: usize, row: usize, point: Vec3) -> ([u32; 3], [f32; 3]) {
    let p = &renderer.scene.patches[patch];
    let ids = &table[row];
    let mut best = ([0u32; 3], [1.0f32, 0.0, 0.0], f32::NEG_INFINITY);
    for corners in p.triangle_corners() {
        let [a, b, c] = corners.map(|i| p.vertices[i]);
        let area = (b - a).cross(c - a).dot(p.normal);
        let wa = (b - point).cross(c - point).dot(p.normal) / area;
        let wb = (c - point).cross(a - point).dot(p.normal) / area;
        let wc = 1.0 - wa - wb;
        let inside = wa.min(wb).min(wc);
        if inside > best.2 {
            let w = [wa.max(0.0), wb.max(0.0), wc.max(0.0)];
            let sum = (w[0] + w[1] + w[2]).max(f32::MIN_POSITIVE);
            best = (corners.map(|i| ids[i]), [w[0] / sum, w[1] / sum, w[2] / sum], inside);
        }
    }
    (best.0, best.1)
}

/// Writes a linear-RGB OpenEXR file. Compressed sequentially: exr's parallel writer stores
/// chunks in completion order, so the same pixels could give different bytes.
pub fn write_exr(path: &Path, image: &Image) -> Result<(), String> {
    use exr::prelude::*;
    let (w, h) = (image.width as usize, image.height as usize);
    let channels = SpecificChannels::rgb(|Vec2(x, y): Vec2<usize>| {
        let p = image.pixels[y * w + x];
        (p[0], p[1], p[2])
    });
    Image::from_channels((w, h), channels)
        .write()
        .non_parallel()
        .to_file(path)
        .map_err(|e| format!("{}: cannot write EXR: {e}", path.display()))
}

/// One exposure for the frames given (the first of the animation, `writer::EXPOSURE_FRAMES`, for
/// every PNG of it: no flicker): it maps the 99th percentile of the scene's pixel values over
/// them, the emitter left out, to 1.
pub fn exposure(frames: &[(Image, Vec<bool>)]) -> f32 {
    let mut values: Vec<f32> = frames
        .iter()
        .flat_map(|(im, emitter)| {
            im.pixels.iter().zip(emitter).filter(|(_, e)| !**e).map(|(p, _)| p[0].max(p[1]).max(p[2]))
        })
        .filter(|v| *v > 0.0)
        .collect();
    if values.is_empty() {
        return 1.0;
    }
    let index = ((values.len() - 1) as f64 * 0.99) as usize;
    let (_, v, _) = values.select_nth_unstable_by(index, |a, b| a.total_cmp(b));
    if *v > 0.0 {
        1.0 / *v
    } else {
        1.0
    }
}

/// The PNG previews' tone map: `linear * exposure`, clamped to `[0, 1]`, then the sRGB transfer
/// curve (IEC 61966-2-1): `12.92 x` up to `SRGB_LINEAR_LIMIT`, `1.055 x^(1/2.4) - 0.055` above.
/// The viewer's shader uses these same constants (served in `/api/scene`).
pub mod tone {
    pub const SRGB_LINEAR_LIMIT: f32 = 0.003_130_8;
    pub const SRGB_LINEAR_SLOPE: f32 = 12.92;
    pub const SRGB_SCALE: f32 = 1.055;
    pub const SRGB_OFFSET: f32 = 0.055;
    pub const SRGB_GAMMA: f32 = 2.4;

    /// The sRGB-encoded value in `[0, 1]` of a linear value (clamped first).
    pub fn srgb_encode(linear: f32) -> f32 {
        let x = linear.clamp(0.0, 1.0);
        if x <= SRGB_LINEAR_LIMIT {
            SRGB_LINEAR_SLOPE * x
        } else {
            SRGB_SCALE * x.powf(1.0 / SRGB_GAMMA) - SRGB_OFFSET
        }
    }
}

fn srgb(linear: f32) -> u8 {
    (tone::srgb_encode(linear) * 255.0 + 0.5) as u8
}

/// Writes a tone-mapped (exposure, clamp, sRGB) 8-bit PNG preview.
pub fn write_png(path: &Path, image: &Image, exposure: f32) -> Result<(), String> {
    let bytes: Vec<u8> = image.pixels.iter().flat_map(|p| p.map(|c| srgb(c * exposure))).collect();
    let file = std::fs::File::create(path).map_err(|e| format!("{}: cannot create: {e}", path.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), image.width, image.height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(|e| format!("{}: {e}", path.display()))?;
    writer.write_image_data(&bytes).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use relight_engine::light::Light;
    use relight_engine::Bundle;

    /// A ray meets the emitter exactly where its local coordinates along `u` and `v` lie in
    /// `[-1/2, 1/2]`, also for a parallelogram emitter (a projection on `u` and `v` would draw
    /// it as another shape).
    #[test]
    fn the_emitter_is_drawn_as_its_parallelogram() {
        let (u, v) = (Vec3::new(0.4, 0.0, 0.0), Vec3::new(0.3, 0.0, 0.2));
        let pose = LightPose::new(Vec3::new(1.0, 2.0, 3.0), u, v, Vec3::ONE);
        let below = -pose.normal;
        for i in -10..=10 {
            for j in -10..=10 {
                let (s, r) = (i as f32 * 0.06, j as f32 * 0.06);
                let origin = pose.point(s, r) - below * 5.0;
                let seen = light_hit(&pose, origin, below).is_some();
                assert_eq!(seen, s.abs() <= 0.5 && r.abs() <= 0.5, "at (s, r) = ({s}, {r})");
            }
        }
    }

    /// The camera moves with a scene measured from its own origin (`Scene::origin`): the
    /// embedded Cornell box moved 100 km away, its light and camera with it, shows the same
    /// patch in (almost) every supersample as at home. Without the move, f32 eye rays 100 km
    /// out have a grain of 8 mm and the picture frays (a camera kept in f32 saw a quarter of
    /// the supersamples on another patch).
    #[test]
    fn a_far_scene_is_seen_as_at_home() {
        let home = Bundle::embedded();
        let job = home.job().unwrap();
        let camera = job.camera.clone().expect("the example has a camera");
        let offset = glam::DVec3::splat(1e5);
        let mut far = home.clone();
        for text in far.files.values_mut() {
            *text = text
                .lines()
                .map(|line| match line.strip_prefix("v ") {
                    Some(rest) => {
                        let v: Vec<f64> = rest.split_whitespace().map(|x| x.parse().unwrap()).collect();
                        format!("v {:?} {:?} {:?}\n", v[0] + offset.x, v[1] + offset.y, v[2] + offset.z)
                    }
                    None => format!("{line}\n"),
                })
                .collect();
        }
        let view = |bundle: &Bundle, shift: glam::DVec3| {
            let scene = bundle.scene(&job).unwrap();
            let centres = job.light.exact_centres.iter().map(|&c| c + shift).collect();
            let light = Light::with_exact_centres(job.light.poses.clone(), centres);
            let renderer = Renderer::new(scene, light, job.settings());
            let camera = Camera { eye: camera.eye + shift, look_at: camera.look_at + shift, ..camera.clone() };
            let patches: Vec<Option<u32>> = View::new(&renderer, &camera)
                .samples
                .iter()
                .map(|s| match s {
                    Sample::Miss => None,
                    Sample::Patch { row, .. } => Some(*row),
                })
                .collect();
            (renderer.scene.origin, patches)
        };
        let ((home_origin, at_home), (far_origin, far_away)) = (view(&home, glam::DVec3::ZERO), view(&far, offset));
        assert_eq!(home_origin, glam::DVec3::ZERO);
        assert!((far_origin - offset).length() < 1e3, "the far scene is measured from near its centre");
        let same = at_home.iter().zip(&far_away).filter(|(a, b)| a == b).count();
        assert!(same as f64 >= 0.999 * at_home.len() as f64, "{same} of {} samples see the same patch", at_home.len());
    }
}
