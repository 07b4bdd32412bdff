//! The reuse weights: the balance heuristic (the paper's (4)) over the densities `F(x_m, y)`
//! (5) of the light positions, with their visibility from shadow packets (docs/method.md §3).
//!
//! The densities of a path's positions are computed from [`PoseTable`], the poses one array per
//! coordinate, in one loop without branches that the compiler turns into four-wide f64 code
//! where the CPU has AVX2 ([`Renderer::reuse_weights`]). The operations are those of the
//! formula, one by one and in the same order (no fused multiply-adds), so every lane gives the
//! bits the scalar formula gives.

#[cfg(test)]
use super::Settings;
use super::{MixtureScratch, Renderer, Scratch};
use crate::accum::TraceStats;
use crate::bvh::ShadowTarget;
use crate::job::Method;
use crate::light::Light;
use crate::sides::Arrival;
use glam::DVec3;
use std::ops::{Range, RangeInclusive};

/// The light's poses, one array per coordinate: centres, `u` and `v` (f32, as the poses hold
/// them) and normals (in f64, as the weights use them).
pub(super) struct PoseTable {
    centre: [Vec<f32>; 3],
    u: [Vec<f32>; 3],
    v: [Vec<f32>; 3],
    normal: [Vec<f64>; 3],
}

/// A density slot's value for a position that cannot produce `y` (`cos theta_x <= 0`): below
/// every density, which is at least 0 (or NaN).
const BACK: f64 = -1.0;
/// A weight slot's value for a frame the path does not serve.
const UNSERVED: f64 = -1.0;

/// Whether a density slot holds a position that can produce `y` ([`BACK`] cannot; a NaN can,
/// as in the formula, and then poisons the sum).
#[inline(always)]
fn produces(density: f64) -> bool {
    !(density < 0.0)
}

impl PoseTable {
    pub(super) fn new(light: &Light) -> PoseTable {
        let axes = |f: fn(&crate::light::LightPose) -> glam::Vec3| {
            [0, 1, 2].map(|axis| light.poses.iter().map(|pose| f(pose)[axis]).collect::<Vec<f32>>())
        };
        let normal = axes(|pose| pose.normal).map(|column| column.iter().map(|&x| x as f64).collect());
        PoseTable { centre: axes(|pose| pose.centre), u: axes(|pose| pose.u), v: axes(|pose| pose.v), normal }
    }

    /// `out[i]` = `pi F(x_m, y)` for position `m = range.start + i`, without visibility:
    /// `cos_x |cos_y| / r^4` with `d = y - x_m(s, t)`, `r^2 = max(|d|^2, min_r2)`,
    /// `cos_x = d . n_m` and `cos_y = d . normal` (both cosines' `1/r` folded into `r^4`), or
    /// [`BACK`] where `!(cos_x > 0)` or where `x_m` reaches `y` on the other side of its plane
    /// than the path arrived on, `!(cos_y * arrival.sign() < 0)` (the side rule, docs/method.md
    /// §5: such a position cannot produce the path's continuation). `x_m(s, t) = (c_m + s u_m) +
    /// t v_m` in f32, as [`crate::light::LightPose::point`] computes it.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn densities(
        &self,
        range: Range<usize>,
        (s, t): (f32, f32),
        y: DVec3,
        normal: DVec3,
        arrival: Arrival,
        min_r2: f64,
        out: &mut [f64],
    ) {
        let len = out.len();
        assert_eq!(range.len(), len, "one density per position");
        let side = arrival.sign();
        let ([cx, cy, cz], [ux, uy, uz]) = (columns(&self.centre, &range, len), columns(&self.u, &range, len));
        let ([vx, vy, vz], [nx, ny, nz]) = (columns(&self.v, &range, len), columns(&self.normal, &range, len));
        for i in 0..len {
            let dx = y.x - (cx[i] + s * ux[i] + t * vx[i]) as f64;
            let dy = y.y - (cy[i] + s * uy[i] + t * vy[i]) as f64;
            let dz = y.z - (cz[i] + s * uz[i] + t * vz[i]) as f64;
            let r2 = (dx * dx + dy * dy + dz * dz).max(min_r2);
            let cos_x = dx * nx[i] + dy * ny[i] + dz * nz[i];
            let cos_y = dx * normal.x + dy * normal.y + dz * normal.z;
            let density = cos_x * cos_y.abs() / (r2 * r2);
            // A multiplication by +-1 is exact: the side test costs one lane operation.
            let same_side = cos_y * side < 0.0;
            out[i] = if cos_x > 0.0 && same_side { density } else { BACK };
        }
    }
}

/// The rows `range` of three columns, each of exactly `len` rows (so that loops to `len` need
/// no bounds checks).
#[inline(always)]
fn columns<'a, T>(columns: &'a [Vec<T>; 3], range: &Range<usize>, len: usize) -> [&'a [T]; 3] {
    let rows = |column: &'a Vec<T>| &column[range.clone()][..len];
    [rows(&columns[0]), rows(&columns[1]), rows(&columns[2])]
}

/// What a pilot of reuse paths measured ([`Renderer::mixture_pilot`]).
#[derive(Clone, Debug)]
pub struct MixturePilot {
    /// The mixture overlap per frame.
    pub overlap: Vec<f64>,
    /// Shadow rays per pilot path (escaped paths included, with none).
    pub shadow_rays_per_path: f64,
}

/// A path's first hit `y`: the path's pose `j` and light point `(s, t)`, the hit point, the
/// patch it lies on and the direction the path arrived in (which decides the side of the patch
/// the walk goes on into). The reuse weights depend on nothing else.
#[derive(Clone, Copy, Debug)]
pub struct FirstHit {
    pub pose: usize,
    pub light_point: (f32, f32),
    pub point: glam::Vec3,
    pub patch: usize,
    pub direction: glam::Vec3,
}

impl Renderer {
    /// The first hit of path `(j, p)`, as its walk finds it (None if it escapes): what the pilots
    /// (`mixture_pilot`, `auto_window.rs`, `continuations.rs`) weigh.
    pub(super) fn first_hit(&self, j: usize, p: u64) -> Option<FirstHit> {
        let (x, direction, light_point, _) = self.start_with_stream(j, p);
        let hit = self.accel.nearest(x, direction, &self.light_planes[j])?;
        let point = x + direction * hit.distance;
        Some(FirstHit { pose: j, light_point, point, patch: hit.patch as usize, direction })
    }

    /// The frames a reuse path from pose `j` with first hit `y` (on `patch`) serves, with
    /// `w_k * Phi_k / Phi_ref` per channel, into `scratch`'s `first_frame` and `bases`.
    pub(super) fn reuse_weights(&self, hit: &FirstHit, scratch: &mut Scratch, stats: &mut TraceStats) {
        #[cfg(target_arch = "x86_64")]
        if self.avx {
            // SAFETY: `avx` is set only where the CPU has AVX2 and FMA (`simd::use_avx`).
            return unsafe { self.reuse_weights_avx(hit, scratch, stats) };
        }
        self.reuse_weights_with(hit, scratch, stats)
    }

    /// [`Renderer::reuse_weights`] compiled for AVX2: the densities four at a time. A function of
    /// its own, called once per path, so that the walk stays small enough to keep its
    /// nearest-hit traversal inlined.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn reuse_weights_avx(&self, hit: &FirstHit, scratch: &mut Scratch, stats: &mut TraceStats) {
        self.reuse_weights_with(hit, scratch, stats)
    }

    #[inline(always)]
    fn reuse_weights_with(&self, hit: &FirstHit, scratch: &mut Scratch, stats: &mut TraceStats) {
        let j = hit.pose;
        let frames = self.weights(hit, &mut scratch.mixture, stats);
        let weights = &scratch.mixture.weights;
        let served = weights.iter().position(|&w| produces(w)).map(|first| {
            let last = weights.iter().rposition(|&w| produces(w)).expect("a first served frame is a last one");
            first..=last
        });
        scratch.bases.clear();
        let Some(served) = served else {
            // Every density vanished numerically: the path keeps its own frame with weight 1
            // (the weights remain a partition of unity, see `trace.rs`'s head).
            scratch.first_frame = j;
            scratch.bases.extend(self.relative_power[j].map(|p| 1.0 * p));
            return;
        };
        scratch.first_frame = frames.start + served.start();
        let weights = &weights[served];
        let powers = &self.relative_power[scratch.first_frame..scratch.first_frame + weights.len()];
        scratch.bases.resize(3 * weights.len(), 0.0);
        for ((bases, &w), power) in scratch.bases.chunks_exact_mut(3).zip(weights).zip(powers) {
            if produces(w) {
                bases.copy_from_slice(&[w * power[0], w * power[1], w * power[2]]);
            }
        }
    }

    /// The balance-heuristic weights of first hit `y` of a path from pose `j`: `(frame k, w_k)`
    /// for every frame the path serves, frames ascending.
    ///
    /// Full reuse (the paper's (4)): `w_k = F(x_k, y) / sum_m F(x_m, y)` over all `n` positions.
    /// Windowed reuse (`window = W`): frame `k` mixes only the techniques `T_k = {m : |m-k| <= W}`,
    /// so a path from `j` serves the frames `|k - j| <= W` with
    /// `w_k = F(x_k, y) / sum_{m in T_k} F(x_m, y)`. For every frame the weights of its techniques
    /// still sum to 1 wherever `F(x_k, y) > 0` (each technique draws N samples), so the estimator
    /// stays unbiased, and a path needs only the densities of `|m - j| <= 2W`: O(W) shadow rays.
    pub fn mixture_weights(
        &self,
        hit: &FirstHit,
        scratch: &mut MixtureScratch,
        out: &mut Vec<(u32, f64)>,
        stats: &mut TraceStats,
    ) {
        let j = hit.pose;
        let frames = self.weights(hit, scratch, stats);
        out.clear();
        let served = frames.zip(&scratch.weights).filter(|&(_, &w)| produces(w));
        out.extend(served.map(|(k, &w)| (k as u32, w)));
        if out.is_empty() {
            out.push((j as u32, 1.0));
        }
    }

    /// The weights of [`Renderer::mixture_weights`] as a run: `scratch.weights[i]` is `w_k` of
    /// frame `k = start + i` of the returned frames, or [`UNSERVED`]. Every density vanishing
    /// numerically leaves every frame unserved (the callers then keep the path's own frame).
    #[inline(always)]
    pub(super) fn weights(&self, hit: &FirstHit, scratch: &mut MixtureScratch, stats: &mut TraceStats) -> Range<usize> {
        let FirstHit { pose: j, light_point: st, point: y, patch, direction } = *hit;
        let n = self.frames();
        let reach = self.settings.window.map_or(n, |w| (w as usize).min(n));
        // The positions whose densities the served frames' sums need.
        let (lo, hi) = (j.saturating_sub(2 * reach), (j + 2 * reach).min(n - 1));
        let MixtureScratch { densities, targets, blocked, packets, weights } = scratch;
        densities.clear();
        densities.resize(hi + 1 - lo, 0.0);
        let surface = self.surfaces.get(patch);
        let (y64, normal) = (y.as_dvec3(), surface.normal.as_dvec3());
        let arrival = Arrival::of(direction, surface.normal);
        self.poses.densities(lo..hi + 1, st, y64, normal, arrival, self.min_r2, densities);
        targets.clear();
        for (m, density) in (lo..).zip(densities.iter_mut()) {
            if !produces(*density) {
                *density = 0.0;
            } else if m != j {
                // V(x_j, y) = 1 by construction; the others' visibility is a shadow ray's.
                let point = self.light.poses[m].point(st.0, st.1);
                targets.push(ShadowTarget { point, plane: m as u32 });
            }
        }
        // V(x_m, y) for every other position: one packet traversal for all the shadow rays.
        stats.rays_shadow += targets.len() as u64;
        self.accel.occluded_many(y, self.ray_plane(surface), &self.light_planes, targets, blocked, packets);
        for (target, &shadowed) in targets.iter().zip(blocked.iter()) {
            if shadowed {
                densities[target.plane as usize - lo] = 0.0;
            }
        }
        let (k_lo, k_hi) = (j.saturating_sub(reach), (j + reach).min(n - 1));
        weights.clear();
        weights.resize(k_hi + 1 - k_lo, UNSERVED);
        let served = |f: f64, sum: f64| if f > 0.0 && sum > 0.0 && sum.is_finite() { f / sum } else { UNSERVED };
        if reach >= n - 1 {
            // Every frame mixes every technique: one sum, and a loop without branches.
            let total: f64 = densities.iter().sum();
            for (w, &f) in weights.iter_mut().zip(&densities[k_lo - lo..=k_hi - lo]) {
                *w = served(f, total);
            }
        } else {
            for (w, k) in weights.iter_mut().zip(k_lo..=k_hi) {
                let techniques = self.techniques(k);
                let sum = densities[techniques.start() - lo..=techniques.end() - lo].iter().sum();
                *w = served(densities[k - lo], sum);
            }
        }
        k_lo..k_hi + 1
    }

    /// The techniques frame `k` mixes: `T_k = {m : |m - k| <= W}` (all frames
    /// without a window).
    pub fn techniques(&self, k: usize) -> RangeInclusive<usize> {
        let n = self.frames();
        let reach = self.settings.window.map_or(n, |w| (w as usize).min(n));
        k.saturating_sub(reach)..=(k + reach).min(n - 1)
    }

    /// The most a hit's deposits can add up to over the frames, in units of the hit's own
    /// classical deposit: 1 for classical and full reuse (the weights (4) of a path sum to 1
    /// over the frames), but up to the `2W + 1` frames a path serves with windowed reuse, whose
    /// weights sum to 1 per frame over its techniques, not per path over its frames (positions
    /// `j - 1` and `j + 1` seeing `y` well and `j` barely give both frames a weight near 1).
    pub fn most_weight_per_hit(&self) -> u64 {
        let n = self.frames();
        match (self.settings.method, self.settings.window) {
            (Method::Reuse, Some(w)) if (w as usize) < n - 1 => (2 * w as u64 + 1).min(n as u64),
            _ => 1,
        }
    }

    /// Mixture overlap per frame from a pilot of `pilot` paths per position (first hits only,
    /// sequential, so deterministic): the effective sample size `(sum w)^2 / sum w^2` of frame
    /// `k`'s weights, as a fraction of the pilot paths of its techniques `T_k`. 1 when the
    /// positions coincide; about `1/|T_k|` when they share nothing (reuse then only adds
    /// shadow rays).
    pub fn mixture_overlap(&self, pilot: u64) -> Vec<f64> {
        self.mixture_pilot(pilot).overlap
    }

    /// [`Renderer::mixture_overlap`] and the shadow rays the pilot's paths cast, per path: the
    /// same weights as the render's, side rule included, so positions a path cannot serve (the
    /// other side of its first hit's plane, facing away) cost it nothing in the prediction.
    pub fn mixture_pilot(&self, pilot: u64) -> MixturePilot {
        let n = self.frames();
        let pilot = pilot.min(self.settings.paths).max(1);
        let (mut sum, mut sum_sq) = (vec![0.0f64; n], vec![0.0f64; n]);
        let mut stats = TraceStats::default();
        let (mut mixture, mut weights) = (MixtureScratch::default(), Vec::new());
        for j in 0..n {
            for p in 0..pilot {
                let Some(hit) = self.first_hit(j, p) else { continue };
                self.mixture_weights(&hit, &mut mixture, &mut weights, &mut stats);
                for &(k, w) in &weights {
                    sum[k as usize] += w;
                    sum_sq[k as usize] += w * w;
                }
            }
        }
        let overlap = (0..n)
            .map(|k| {
                let paths = (self.techniques(k).count() as u64 * pilot) as f64;
                if sum_sq[k] > 0.0 {
                    sum[k] * sum[k] / sum_sq[k] / paths
                } else {
                    0.0
                }
            })
            .collect();
        MixturePilot { overlap, shadow_rays_per_path: stats.rays_shadow as f64 / (n as u64 * pilot) as f64 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// [`Renderer::mixture_weights`] against the formula spelled out one position at a time, in
    /// f64 with `DVec3` operations and a single-ray occlusion test per position: the same
    /// `(frame, weight)` bits, for full and windowed reuse, on the Cornell box, whose positions
    /// spread across the ceiling (so that some are shadowed), tilted, and every third turned
    /// upwards (so that some face away from a hit).
    #[test]
    fn weights_equal_the_formula_position_by_position() {
        let bundle = crate::Bundle::embedded();
        let job = bundle.job().unwrap();
        let scene = bundle.scene(&job).unwrap();
        // The poses tilted a little (no zero coordinates in u and v, so that every operation of
        // a light point rounds), and every third turned to emit upwards (u and v swapped), so
        // that it faces away from the hits of the others.
        let tilt = glam::Quat::from_axis_angle(glam::Vec3::new(1.0, 1.0, 1.0).normalize(), 0.2);
        let mut light = job.light.clone();
        for (m, pose) in light.poses.iter_mut().enumerate() {
            let (u, v) = (tilt * pose.u, tilt * pose.v);
            let (u, v) = if m % 3 == 1 { (v, u) } else { (u, v) };
            *pose = crate::light::LightPose::new(pose.centre, u, v, pose.power);
        }
        let (mut shadowed, mut back, mut other_side) = (0, 0, 0);
        for window in [None, Some(1), Some(3)] {
            let settings = Settings { method: Method::Reuse, window, auto_window: false, ..job.settings() };
            let renderer = Renderer::new(scene.clone(), light.clone(), settings);
            let n = renderer.frames();
            let (mut mixture, mut weights) = (MixtureScratch::default(), Vec::new());
            let mut stats = TraceStats::default();
            for id in 0..600u64 {
                let (j, p) = ((id % n as u64) as usize, id / n as u64);
                let Some(hit) = renderer.first_hit(j, p) else { continue };
                renderer.mixture_weights(&hit, &mut mixture, &mut weights, &mut stats);
                let (expected, counts) = formula(&renderer, &hit);
                shadowed += counts.shadowed;
                back += counts.back;
                other_side += counts.other_side;
                let bits = |w: &[(u32, f64)]| w.iter().map(|&(k, w)| (k, w.to_bits())).collect::<Vec<_>>();
                assert_eq!(bits(&weights), bits(&expected), "path {id}, window {window:?}");
            }
        }
        assert!(
            shadowed > 0 && back > 0 && other_side > 0,
            "the test should meet shadowed ({shadowed}), back-facing ({back}) and other-side ({other_side}) positions"
        );
    }

    /// How many positions [`formula`] found shadowed, facing away, and on the other side of the
    /// hit's plane.
    #[derive(Default)]
    struct Counts {
        shadowed: usize,
        back: usize,
        other_side: usize,
    }

    /// The weights of `hit` from the paper's (4) and (5) with the side rule (docs/method.md §5),
    /// one position at a time; and how many positions were shadowed, faced away, or lay on the
    /// other side of the hit's plane.
    fn formula(renderer: &Renderer, hit: &FirstHit) -> (Vec<(u32, f64)>, Counts) {
        let FirstHit { pose: j, light_point: (s, t), point: y, patch, direction } = *hit;
        let n = renderer.frames();
        let reach = renderer.settings.window.map_or(n, |w| (w as usize).min(n));
        let surface = renderer.surfaces.get(patch);
        let (normal, y64) = (surface.normal.as_dvec3(), y.as_dvec3());
        // The side the path arrived on (the walk's own test): the front where it travelled
        // against the normal.
        let arrived_on_front = direction.dot(surface.normal) < 0.0;
        let mut densities = vec![0.0f64; n];
        let mut counts = Counts::default();
        for m in j.saturating_sub(2 * reach)..=(j + 2 * reach).min(n - 1) {
            let pose = &renderer.light.poses[m];
            let xm = pose.point(s, t);
            let d: DVec3 = y64 - xm.as_dvec3();
            let r2 = d.length_squared().max(renderer.min_r2);
            let cos_x = d.dot(pose.normal.as_dvec3());
            if !(cos_x > 0.0) {
                counts.back += 1;
                continue;
            }
            // x_m produces the path only if it reaches y on the side the path arrived on.
            let cos_y = d.dot(normal);
            let same_side = if arrived_on_front { cos_y < 0.0 } else { cos_y > 0.0 };
            if !same_side {
                counts.other_side += 1;
                continue;
            }
            let visible =
                m == j || !renderer.accel.occluded(y, renderer.ray_plane(surface), xm, &renderer.light_planes[m]);
            counts.shadowed += !visible as usize;
            if visible {
                densities[m] = cos_x * cos_y.abs() / (r2 * r2);
            }
        }
        let mut out = Vec::new();
        for k in j.saturating_sub(reach)..=(j + reach).min(n - 1) {
            let sum: f64 = densities[renderer.techniques(k)].iter().sum();
            if densities[k] > 0.0 && sum > 0.0 && sum.is_finite() {
                out.push((k as u32, densities[k] / sum));
            }
        }
        if out.is_empty() {
            out.push((j as u32, 1.0));
        }
        (out, counts)
    }
}
