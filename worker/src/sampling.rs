//! Sampling routines, built from IEEE-exact operations only (+, -, *, /, sqrt), so a path's
//! bits are the same on every machine: no sin/cos from a platform's libm.

use crate::rng::Stream;
use glam::Vec3;

/// An orthonormal basis around unit `n` (Duff et al. 2017, "Building an orthonormal basis,
/// revisited"): returns `(t, b)` with `t x b = n`.
#[inline]
pub fn basis(n: Vec3) -> (Vec3, Vec3) {
    let sign = 1.0f32.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    (Vec3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x), Vec3::new(b, sign + n.y * n.y * a, -n.y))
}

/// A cosine-distributed direction about unit `n` (density `cos theta / pi`): a uniform point
/// of the unit disk by rejection, lifted to the hemisphere (Malley's method).
#[inline]
pub fn cosine_hemisphere(n: Vec3, rng: &mut Stream) -> Vec3 {
    lift(n, cosine_disk(rng))
}

/// The random part of [`cosine_hemisphere`], which needs no normal: a uniform point `(a, b)` of
/// the unit disk by rejection and its height `z = sqrt(1 - a^2 - b^2) > 0`.
#[inline]
pub fn cosine_disk(rng: &mut Stream) -> [f32; 3] {
    loop {
        let a = 2.0 * rng.next_f32() - 1.0;
        let b = 2.0 * rng.next_f32() - 1.0;
        let r2 = a * a + b * b;
        if r2 < 1.0 {
            let z = (1.0 - r2).sqrt();
            if z > 0.0 {
                return [a, b, z];
            }
        }
    }
}

/// The rest of [`cosine_hemisphere`]: the disk point `(a, b, z)` as a direction about unit `n`.
#[inline]
pub fn lift(n: Vec3, [a, b, z]: [f32; 3]) -> Vec3 {
    let (t, bt) = basis(n);
    (a * t + b * bt + z * n).normalize()
}

/// A uniform point of the triangle `(a, b, c)` from two uniform numbers (square-root warp).
#[inline]
pub fn uniform_triangle(a: Vec3, b: Vec3, c: Vec3, u1: f32, u2: f32) -> Vec3 {
    let su = u1.sqrt();
    let (w_b, w_c) = (su * (1.0 - u2), su * u2);
    a + w_b * (b - a) + w_c * (c - a)
}
