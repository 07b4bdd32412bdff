//! Sampling routines, built from IEEE-exact operations only (+, -, *, /, sqrt), so a path's
//! bits are the same on every machine: no sin/cos from a platform's libm.

use crate::rng::Stream;
use glam::Vec3;

/// An orthonormal basis around unit `n` (Duff et al. 2017, "Building an orthonormal basis,
/// revisited"): returns `(t, b)` with `t x b = n`.
#[inline]
pub fn basis(n: Vec3) -> (Vec3, Vec3) {
    basis_with(n, basis_factor(n))
}

/// The one division of [`basis`], `-1 / (sign(n.z) + n.z)`. For `-n` it is exactly the
/// negation of `n`'s (`sign` and `n.z` both flip), so a patch can keep one for both sides.
#[inline]
pub fn basis_factor(n: Vec3) -> f32 {
    -1.0 / (1.0f32.copysign(n.z) + n.z)
}

/// [`basis`] given its division `a = basis_factor(n)`: the same bits.
#[inline]
pub fn basis_with(n: Vec3, a: f32) -> (Vec3, Vec3) {
    let sign = 1.0f32.copysign(n.z);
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

/// The rest of [`cosine_hemisphere`]: the disk point `(a, b, z)` as a direction about unit `n`,
/// `a t + b b' + z n` in the basis `(t, b', n)` of [`basis`]. It is unit up to rounding (the
/// basis is orthonormal and `a^2 + b^2 + z^2 = 1`, each to a few ulps; tested to 1e-6), which
/// is all a ray needs, so it is not normalised again: that square root and division sat between
/// every hit of a walk and its next ray (`docs/engine-notes.md#lift`).
#[inline]
pub fn lift(n: Vec3, disk: [f32; 3]) -> Vec3 {
    lift_with(n, basis_factor(n), disk)
}

/// [`lift`] given [`basis_factor`]`(n)`: the same bits.
#[inline]
pub fn lift_with(n: Vec3, factor: f32, [a, b, z]: [f32; 3]) -> Vec3 {
    let (t, bt) = basis_with(n, factor);
    a * t + b * bt + z * n
}

/// A uniform point of the triangle `(a, b, c)` from two uniform numbers (square-root warp).
#[inline]
pub fn uniform_triangle(a: Vec3, b: Vec3, c: Vec3, u1: f32, u2: f32) -> Vec3 {
    let su = u1.sqrt();
    let (w_b, w_c) = (su * (1.0 - u2), su * u2);
    a + w_b * (b - a) + w_c * (c - a)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lifted directions lie in the hemisphere about `n` and are unit to within 1e-6, for random
    /// normals and disk points right up to the disk's rim.
    #[test]
    fn lifted_directions_are_unit() {
        let mut rng = Stream::new(4, crate::rng::StreamKind::Walk, 0, 0);
        let mut worst = 0.0f32;
        for i in 0..100_000 {
            let n = cosine_hemisphere(Vec3::new(-0.2, 0.9, 0.1).normalize(), &mut rng).normalize();
            let n = if i % 2 == 0 { n } else { -n };
            let [a, b, _] = cosine_disk(&mut rng);
            // Every tenth point pushed to the rim, where z is smallest.
            let (a, b) = if i % 10 == 0 {
                let r = (a * a + b * b).sqrt() * 1.000_001;
                (a / r, b / r)
            } else {
                (a, b)
            };
            let z = (1.0 - (a * a + b * b)).max(0.0).sqrt();
            let d = lift(n, [a, b, z]);
            worst = worst.max((d.length() - 1.0).abs());
            assert!(d.dot(n) >= 0.0, "{d} leaves the hemisphere of {n}");
        }
        assert!(worst < 1e-6, "a lifted direction is {worst} from unit length");
    }

    /// A patch's one factor serves both its sides bit for bit: `basis_with(-n, -basis_factor(n))`
    /// is `basis(-n)`, also where `n.z` is a signed zero.
    #[test]
    fn one_factor_serves_both_sides() {
        let mut rng = Stream::new(3, crate::rng::StreamKind::Walk, 0, 0);
        let mut normals =
            vec![Vec3::X, Vec3::Y, Vec3::Z, -Vec3::Z, Vec3::new(0.6, 0.8, 0.0), Vec3::new(0.6, 0.8, -0.0)];
        for _ in 0..10_000 {
            normals.push(cosine_hemisphere(Vec3::new(0.3, -0.5, 0.81).normalize(), &mut rng));
        }
        for n in normals {
            let a = basis_factor(n);
            assert_eq!(basis_factor(-n).to_bits(), (-a).to_bits(), "{n}");
            for (side, factor) in [(n, a), (-n, -a)] {
                let (t, b) = basis(side);
                let (t2, b2) = basis_with(side, factor);
                let bits = |v: Vec3| v.to_array().map(f32::to_bits);
                assert_eq!((bits(t), bits(b)), (bits(t2), bits(b2)), "{side}");
            }
        }
    }
}
