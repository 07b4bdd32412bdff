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

/// A uniform point of the unit disk from two 24-digit numbers `[u1, u2]` (each in `0..2^24`,
/// a stratified or quasi-random pair), and its height `z = sqrt(1 - r^2)`: the concentric map of
/// Shirley & Chiu (1997), which maps the square's concentric squares onto the disk's circles and
/// keeps area (and so stratification: rejection would lose it). Each number stands for the
/// midpoint of its cell of `2^-24`, so `a = 2u - 1` is never 0 and `|a| < 1`: the ratio is
/// always defined and `z > 0`. In f64 with [`sin_cos_octant`]: the same bits everywhere.
#[inline]
pub fn concentric_disk([u1, u2]: [u32; 2]) -> [f32; 3] {
    // (2u + 1 - 2^24) / 2^24: an odd numerator, exact in f64.
    let centred = |u: u32| (2 * u as i64 + 1 - (1 << 24)) as f64 * (1.0 / (1u64 << 24) as f64);
    let (a, b) = (centred(u1), centred(u2));
    // Radius r = the larger of |a|, |b| (signed), angle pi/4 times the other over it.
    let (r, x, y) = if a.abs() > b.abs() {
        let (sin, cos) = sin_cos_octant(std::f64::consts::FRAC_PI_4 * (b / a));
        (a, a * cos, a * sin)
    } else {
        let (sin, cos) = sin_cos_octant(std::f64::consts::FRAC_PI_4 * (a / b));
        (b, b * sin, b * cos)
    };
    [x as f32, y as f32, (1.0 - r * r).sqrt() as f32]
}

/// `(sin x, cos x)` for `|x| <= pi/4`, from their Taylor polynomials to degrees 13 and 14 in
/// Horner form, with `+` and `*` only (no platform `sin`/`cos`, no fused multiply-add): the
/// same bits on every machine, within 3e-14 of the true values (the first omitted terms are
/// below `(pi/4)^15 / 15!` and `(pi/4)^16 / 16!`).
#[inline]
pub fn sin_cos_octant(x: f64) -> (f64, f64) {
    debug_assert!(x.abs() <= std::f64::consts::FRAC_PI_4 * (1.0 + 1e-15));
    let x2 = x * x;
    const S: [f64; 7] = [
        -1.0 / 6.0,
        1.0 / 120.0,
        -1.0 / 5040.0,
        1.0 / 362_880.0,
        -1.0 / 39_916_800.0,
        1.0 / 6_227_020_800.0,
        -1.0 / 1_307_674_368_000.0,
    ];
    const C: [f64; 7] = [
        -1.0 / 2.0,
        1.0 / 24.0,
        -1.0 / 720.0,
        1.0 / 40_320.0,
        -1.0 / 3_628_800.0,
        1.0 / 479_001_600.0,
        -1.0 / 87_178_291_200.0,
    ];
    let horner = |c: &[f64; 7]| c.iter().rev().fold(0.0, |sum, &k| (sum + k) * x2);
    (x + x * horner(&S), 1.0 + horner(&C))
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

    /// The octant sine and cosine agree with the platform's to 3e-14 over `[-pi/4, pi/4]`.
    #[test]
    fn octant_sine_and_cosine_are_accurate() {
        let mut worst = 0.0f64;
        for i in -100_000..=100_000 {
            let x = std::f64::consts::FRAC_PI_4 * i as f64 / 100_000.0;
            let (s, c) = sin_cos_octant(x);
            worst = worst.max((s - x.sin()).abs()).max((c - x.cos()).abs());
        }
        assert!(worst < 3e-14, "{worst}");
    }

    /// The concentric map keeps area: of the midpoints of a 512 x 512 grid of cells, the rings
    /// `k/8 <= r < (k+1)/8` hold exactly their share of the disk's area, `(2k + 1) / 64` (their
    /// squares are aligned with the grid), and each of 16 sectors an equal share within 1 % (the
    /// grid, not chance, sets the tolerance); every point lies in the disk with z > 0 and
    /// `a^2 + b^2 + z^2 = 1` to f32 rounding; and the extreme cells stay inside.
    #[test]
    fn the_concentric_map_keeps_area() {
        let side = 512u32;
        let (mut rings, mut sectors) = ([0u32; 8], [0u32; 16]);
        for i in 0..side {
            for j in 0..side {
                let cell = |k: u32| k * ((1 << 24) / side) + (1 << 24) / side / 2;
                let [a, b, z] = concentric_disk([cell(i), cell(j)]);
                let r2 = a * a + b * b;
                assert!(r2 < 1.0 && z > 0.0 && (r2 + z * z - 1.0).abs() < 4e-7, "{a} {b} {z}");
                rings[((r2.sqrt() * 8.0) as usize).min(7)] += 1;
                let angle = (b as f64).atan2(a as f64) + std::f64::consts::PI;
                sectors[((angle / std::f64::consts::TAU * 16.0) as usize).min(15)] += 1;
            }
        }
        let share = |n: usize| (side * side) as f64 / n as f64;
        let ring_cells = |k: u32| (2 * k + 1) * (side * side) / 64;
        assert!((0..8).all(|k| rings[k as usize] == ring_cells(k)), "{rings:?}");
        assert!(sectors.iter().all(|&c| (c as f64 / share(16) - 1.0).abs() < 0.01), "{sectors:?}");
        for corner in [[0, 0], [0, (1 << 24) - 1], [(1 << 24) - 1, (1 << 24) - 1], [1 << 23, 1 << 23]] {
            let [a, b, z] = concentric_disk(corner);
            assert!(a * a + b * b < 1.0 && z > 0.0, "{corner:?}: {a} {b} {z}");
        }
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
