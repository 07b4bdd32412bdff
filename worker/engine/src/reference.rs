//! Deterministic references for scenes without occlusion (docs/method.md §8, checks 4 and 5).
//!
//! - [`point_form_factor`]: Lambert's contour formula for the form factor from a differential
//!   area at `y` (normal `n`) to a polygon, `F = 1/(2 pi) sum_e theta_e (Gamma_e . n)`, with the
//!   polygon clipped to each side of `y`'s tangent plane (receivers are two-sided).
//! - [`direct_irradiance`]: the patch mean of `E(y) = (Phi / A_L) F(y -> light)` for points in
//!   front of the light (it emits on one side), by quadrature of the exact point formula.
//! - [`form_factors`] and [`solve`]: `H = H_direct + F (rho H)`, the piecewise-constant radiosity
//!   system with patch-averaged form factors `F_ij = 1/A_i int_{A_i} F(y -> P_j) dy`, solved by
//!   Gauss–Seidel iteration.
//!
//! Receivers are two-sided: a point's form factor and direct term count the light arriving on
//! both sides of its patch, which is the one value per patch of `sides = "one"`. Split sides
//! (`sides.rs`) would need each side's half-space alone; studies refuse them rather than compare
//! them with this.
//!
//! Accuracy: the inner integral is exact; the outer one is a centroid rule on `m^2`
//! sub-triangles per fan triangle, `m` growing as patches get close. [`FormFactors::row_sum_error`]
//! states it: in a closed convex room every row must sum to 1. None of this knows about
//! occlusion: use it only for convex scenes.

use crate::light::LightPose;
use crate::scene::{triangle_area, Patch, Scene};
use glam::DVec3;
use rayon::prelude::*;

/// Clips a polygon to the half-space `(p - y) . n >= 0` (Sutherland–Hodgman). A vertex within
/// `1e-6` of the polygon's distance from `y` of the plane counts as on it: the corners of a
/// patch coplanar with `y`'s (a neighbour on a turned wall) lie off that plane by their f32
/// rounding only, and clipping at that noise cut the polygon into fragments whose closing edges
/// could wind around `y` (a coplanar patch then had form factors near 1, not 0). Kept whole, it
/// adds nothing: in its plane, Lambert's sum is the winding angle around `y`, 0 outside it.
fn clip(polygon: &[DVec3], y: DVec3, n: DVec3) -> Vec<DVec3> {
    let reach = polygon.iter().map(|&a| (a - y).length()).fold(0.0, f64::max);
    let height = |p: DVec3| {
        let d = (p - y).dot(n);
        if d.abs() <= 1e-6 * reach {
            0.0
        } else {
            d
        }
    };
    let mut out = Vec::with_capacity(polygon.len() + 2);
    for (i, &a) in polygon.iter().enumerate() {
        let b = polygon[(i + 1) % polygon.len()];
        let (da, db) = (height(a), height(b));
        if da >= 0.0 {
            out.push(a);
        }
        if (da >= 0.0) != (db >= 0.0) {
            out.push(a + (b - a) * (da / (da - db)));
        }
    }
    out
}

/// Lambert's formula for a polygon entirely on one side of the tangent plane; unsigned.
fn lambert(polygon: &[DVec3], y: DVec3, n: DVec3) -> f64 {
    if polygon.len() < 3 {
        return 0.0;
    }
    let mut sum = 0.0;
    for (i, &a) in polygon.iter().enumerate() {
        let (ra, rb) = (a - y, polygon[(i + 1) % polygon.len()] - y);
        let cross = ra.cross(rb);
        let length = cross.length();
        if length > 0.0 {
            let angle = length.atan2(ra.dot(rb));
            sum += angle * cross.dot(n) / length;
        }
    }
    (sum / (2.0 * std::f64::consts::PI)).abs()
}

/// The form factor from a differential area at `y` with unit normal `n` to `polygon`, counting
/// both sides of the receiver (relight's patches are two-sided).
pub fn point_form_factor(y: DVec3, n: DVec3, polygon: &[DVec3]) -> f64 {
    lambert(&clip(polygon, y, n), y, n) + lambert(&clip(polygon, y, -n), y, -n)
}

/// Centroid-rule quadrature points `(point, weight)` over a patch: each of its triangles split into
/// `m^2` similar sub-triangles. Weights sum to the patch area.
pub fn quadrature(patch: &Patch, m: usize) -> Vec<(DVec3, f64)> {
    let mut points = Vec::new();
    for [a, b, c] in patch.triangles() {
        let (a, b, c) = (a.as_dvec3(), b.as_dvec3(), c.as_dvec3());
        let weight = triangle_area(a.as_vec3(), b.as_vec3(), c.as_vec3()) / (m * m) as f64;
        let at = |i: usize, j: usize| a + (b - a) * (i as f64 / m as f64) + (c - a) * (j as f64 / m as f64);
        for j in 0..m {
            for i in 0..m - j {
                points.push(((at(i, j) + at(i + 1, j) + at(i, j + 1)) / 3.0, weight));
                if i + j + 1 < m {
                    points.push(((at(i + 1, j) + at(i + 1, j + 1) + at(i, j + 1)) / 3.0, weight));
                }
            }
        }
    }
    points
}

/// Quadrature order for integrating over `patch` something centred at distance `distance`.
fn order(patch: &Patch, distance: f64, max: usize) -> usize {
    let ratio = patch.diameter() as f64 / distance.max(1e-12);
    ((10.0 * ratio).ceil() as usize).clamp(2, max)
}

fn polygon64(vertices: &[glam::Vec3]) -> Vec<DVec3> {
    vertices.iter().map(|v| v.as_dvec3()).collect()
}

/// Patch-mean direct irradiance `H_direct[i]` (W/m^2) from the light in `pose`, no occlusion.
pub fn direct_irradiance(scene: &Scene, pose: &LightPose) -> Vec<[f64; 3]> {
    let light = polygon64(&pose.corners());
    let (centre, normal) = (pose.centre.as_dvec3(), pose.normal.as_dvec3());
    let exitance = (pose.power / pose.area).as_dvec3();
    scene
        .patches
        .par_iter()
        .map(|patch| {
            let distance =
                (patch.centroid().as_dvec3() - centre).length() - pose.u.length().max(pose.v.length()) as f64;
            let mut sum = 0.0;
            for (y, w) in quadrature(patch, order(patch, distance, 64)) {
                if (y - centre).dot(normal) > 0.0 {
                    sum += w * point_form_factor(y, patch.normal.as_dvec3(), &light);
                }
            }
            let f = sum / patch.area;
            [exitance.x * f, exitance.y * f, exitance.z * f]
        })
        .collect()
}

/// Dense patch-to-patch form factors, row `i` averaged over patch `i`.
pub struct FormFactors {
    pub patches: usize,
    pub values: Vec<f64>,
}

impl FormFactors {
    pub fn get(&self, i: usize, j: usize) -> f64 {
        self.values[i * self.patches + j]
    }

    /// `max_i |sum_j F_ij - 1|`: the quadrature error for a closed convex room.
    pub fn row_sum_error(&self) -> f64 {
        (0..self.patches)
            .map(|i| (self.values[i * self.patches..(i + 1) * self.patches].iter().sum::<f64>() - 1.0).abs())
            .fold(0.0, f64::max)
    }
}

/// Form factors between all patch pairs of a convex scene (no occlusion).
pub fn form_factors(scene: &Scene) -> FormFactors {
    let p = scene.patches.len();
    let polygons: Vec<Vec<DVec3>> = scene.patches.iter().map(|q| polygon64(&q.vertices)).collect();
    let centroids: Vec<DVec3> = scene.patches.iter().map(|q| q.centroid().as_dvec3()).collect();
    let values = scene
        .patches
        .par_iter()
        .enumerate()
        .flat_map_iter(|(i, patch)| {
            let n = patch.normal.as_dvec3();
            let coarse = quadrature(patch, 2);
            let polygons = &polygons;
            let centroids = &centroids;
            (0..p).map(move |j| {
                if i == j {
                    return 0.0;
                }
                let m = order(patch, (centroids[i] - centroids[j]).length(), 32);
                let points = if m == 2 { coarse.clone() } else { quadrature(patch, m) };
                points.iter().map(|&(y, w)| w * point_form_factor(y, n, &polygons[j])).sum::<f64>() / patch.area
            })
        })
        .collect();
    FormFactors { patches: p, values }
}

/// Solves `H = H_direct + F (rho H)` per channel by Gauss–Seidel to a relative change of 1e-14.
pub fn solve(scene: &Scene, form_factors: &FormFactors, direct: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let p = scene.patches.len();
    let mut h: Vec<[f64; 3]> = direct.to_vec();
    for _ in 0..10_000 {
        let mut change = 0.0f64;
        let mut size = 0.0f64;
        for i in 0..p {
            for c in 0..3 {
                let mut gathered = 0.0;
                for j in 0..p {
                    gathered += form_factors.get(i, j) * scene.patches[j].reflectance[c] as f64 * h[j][c];
                }
                let next = direct[i][c] + gathered;
                change = change.max((next - h[i][c]).abs());
                size = size.max(next.abs());
                h[i][c] = next;
            }
        }
        if change <= 1e-14 * size.max(f64::MIN_POSITIVE) {
            break;
        }
    }
    h
}

/// `H = (I - F rho)^-1 H_direct` factored once per channel (LU, no pivoting: the matrix is
/// strictly diagonally dominant by rows since `sum_j F_ij rho_j < 1`), so many frames — one
/// direct term each — are solved for the price of matrix-vector products.
pub struct Solver {
    patches: usize,
    /// Per channel, L (unit lower, below the diagonal) and U (on and above) in one matrix.
    lu: [Vec<f64>; 3],
}

impl Solver {
    pub fn new(scene: &Scene, form_factors: &FormFactors) -> Solver {
        let p = scene.patches.len();
        let factor = |c: usize| {
            let mut a = vec![0.0f64; p * p];
            for i in 0..p {
                for j in 0..p {
                    a[i * p + j] = -form_factors.get(i, j) * scene.patches[j].reflectance[c] as f64;
                }
                a[i * p + i] += 1.0;
            }
            for k in 0..p {
                let pivot = a[k * p + k];
                assert!(pivot > 0.0, "the radiosity system is singular (reflectance >= 1?)");
                let (top, rest) = a.split_at_mut((k + 1) * p);
                let row_k = &top[k * p..(k + 1) * p];
                rest.par_chunks_mut(p).for_each(|row| {
                    let factor = row[k] / pivot;
                    row[k] = factor;
                    if factor != 0.0 {
                        for j in k + 1..p {
                            row[j] -= factor * row_k[j];
                        }
                    }
                });
            }
            a
        };
        Solver { patches: p, lu: [factor(0), factor(1), factor(2)] }
    }

    /// Solves for one frame's irradiance given its direct term.
    pub fn solve(&self, direct: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let p = self.patches;
        let mut h = vec![[0.0; 3]; p];
        for c in 0..3 {
            let a = &self.lu[c];
            let mut x: Vec<f64> = direct.iter().map(|d| d[c]).collect();
            for i in 0..p {
                let mut sum = x[i];
                for j in 0..i {
                    sum -= a[i * p + j] * x[j];
                }
                x[i] = sum;
            }
            for i in (0..p).rev() {
                let mut sum = x[i];
                for j in i + 1..p {
                    sum -= a[i * p + j] * x[j];
                }
                x[i] = sum / a[i * p + i];
            }
            for i in 0..p {
                h[i][c] = x[i];
            }
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn point_form_factor_matches_numerical_integration() {
        // A unit square at distance 1 above the receiving point, against a 400 x 400 midpoint
        // integration of cos cos / (pi r^2).
        let square = vec![
            DVec3::new(-0.5, -0.5, 1.0),
            DVec3::new(0.5, -0.5, 1.0),
            DVec3::new(0.5, 0.5, 1.0),
            DVec3::new(-0.5, 0.5, 1.0),
        ];
        let exact = point_form_factor(DVec3::ZERO, DVec3::Z, &square);
        let k = 400;
        let mut numeric = 0.0;
        for a in 0..k {
            for b in 0..k {
                let x = -0.5 + (a as f64 + 0.5) / k as f64;
                let y = -0.5 + (b as f64 + 0.5) / k as f64;
                let r2 = x * x + y * y + 1.0;
                numeric += 1.0 / (std::f64::consts::PI * r2 * r2) / (k * k) as f64;
            }
        }
        assert!((exact - numeric).abs() < 1e-6, "{exact} vs {numeric}");
    }

    #[test]
    fn a_polygon_straddling_the_tangent_plane_counts_both_sides() {
        // A square perpendicular to the receiver plane, centred on it: half in front, half
        // behind; both halves are seen (two-sided receiver), symmetric.
        let square = vec![
            DVec3::new(-0.5, 1.0, -0.5),
            DVec3::new(0.5, 1.0, -0.5),
            DVec3::new(0.5, 1.0, 0.5),
            DVec3::new(-0.5, 1.0, 0.5),
        ];
        let both = point_form_factor(DVec3::ZERO, DVec3::Z, &square);
        let front = lambert(&clip(&square, DVec3::ZERO, DVec3::Z), DVec3::ZERO, DVec3::Z);
        assert!(front > 0.0 && (both - 2.0 * front).abs() < 1e-12);
    }
}
