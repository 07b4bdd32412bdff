//! Randomized quasi-Monte Carlo points (docs/method.md §7): Owen-scrambled Sobol' points, each
//! computed directly from its index, so that a path's numbers still depend only on
//! `(seed, index)` and every split of the work gives the same bits.
//!
//! - **Sobol' (1967).** Coordinate `d` of point `p` is the XOR of the direction numbers
//!   `v_{d,k}` of the set bits `k` of `p` (the natural order, not the Gray-code order: any point
//!   is computed alone, from its index). Dimension 0 is van der Corput's (`v_k = 2^-(k+1)`);
//!   dimensions 1 to [`DIMENSIONS`]` - 1` take the primitive polynomials and initial direction
//!   numbers `m_k` of S. Joe and F. Y. Kuo, "Constructing Sobol sequences with better
//!   two-dimensional projections", SIAM J. Sci. Comput. 30 (2008), their file
//!   `new-joe-kuo-6.21201` (its dimensions 2 to 8), expanded by Sobol's recurrence
//!   ([`direction_numbers`]). 32 bits per coordinate: the first `2^32` points.
//! - **Nested uniform scrambling (Owen 1995).** Digit `i` of a coordinate (most significant
//!   first) is flipped by a random bit drawn for the node of the digit tree that its first
//!   `i - 1` digits name, independently per node, per dimension and per seed. relight draws
//!   those bits from hashes, as Laine & Karras (2011) and Burley (2020) do, but node by node
//!   rather than by a hash of the whole coordinate: one SplitMix64 hash of (key, node) gives the
//!   63 bits of a subtree six digits deep, so the 24 digits of an f32 coordinate take four
//!   hashes ([`scramble`]). A [`Sequence`] tables the scrambled first 12 digits of each of its
//!   coordinates (they depend on the first 12 digits alone) and hashes the last two subtrees:
//!   the same bits. A scrambled net is still a net of the same quality, and every
//!   scrambled point is uniform on the `2^-24` grid, so estimates stay unbiased and independent
//!   seeds are independent replicas.
//! - Index blocks: indices `g >= 2^32` (the path index `j M + p` of `trace/starts.rs`, which
//!   reaches `2^57` at the job's limits) start a new block of `2^32` with its own scramble, an
//!   independent replica of the first: each point is still a function of `(seed, g)` alone.
//!
//! Only integer operations: the same bits on every machine.

use crate::rng::splitmix64;

/// Dimensions of the Sobol' sequence relight has direction numbers for.
pub const DIMENSIONS: usize = 8;
/// Digits of a scrambled coordinate: exactly an f32 in `[0, 1)` on the `2^-24` grid.
pub const DIGITS: u32 = 24;

/// Joe & Kuo (2008), `new-joe-kuo-6.21201`, dimensions 2 to 8: `(s, a, m_1..m_s)`: the degree
/// `s` of the primitive polynomial, its inner coefficients `a` (bit `s - 1 - i` is `a_i`), and
/// the initial direction numbers.
const JOE_KUO: [(u32, u32, [u32; 5]); DIMENSIONS - 1] = [
    (1, 0, [1, 0, 0, 0, 0]),
    (2, 1, [1, 3, 0, 0, 0]),
    (3, 1, [1, 3, 1, 0, 0]),
    (3, 2, [1, 1, 1, 0, 0]),
    (4, 1, [1, 1, 3, 3, 0]),
    (4, 4, [1, 3, 5, 13, 0]),
    (5, 2, [1, 1, 5, 5, 17]),
];

/// The direction numbers of every dimension as 32-bit fractions: `V[d][k] = m_k 2^(32 - (k+1))`.
pub static DIRECTIONS: [[u32; 32]; DIMENSIONS] = direction_numbers();

/// Sobol's recurrence (Bratley & Fox 1988, §2): for `k > s`,
/// `m_k = 2 a_1 m_{k-1} ^ 4 a_2 m_{k-2} ^ ... ^ 2^(s-1) a_{s-1} m_{k-s+1} ^ 2^s m_{k-s} ^ m_{k-s}`.
const fn direction_numbers() -> [[u32; 32]; DIMENSIONS] {
    let mut v = [[0u32; 32]; DIMENSIONS];
    let mut k = 0;
    while k < 32 {
        v[0][k] = 1 << (31 - k);
        k += 1;
    }
    let mut d = 1;
    while d < DIMENSIONS {
        let (s, a, initial) = JOE_KUO[d - 1];
        let s = s as usize;
        let mut m = [0u64; 32];
        let mut k = 0;
        while k < 32 {
            m[k] = if k < s {
                initial[k] as u64
            } else {
                let mut next = m[k - s] ^ (m[k - s] << s);
                let mut i = 1;
                while i < s {
                    if (a >> (s - 1 - i)) & 1 == 1 {
                        next ^= m[k - i] << i;
                    }
                    i += 1;
                }
                next
            };
            // m_k is odd and below 2^(k+1): v_k = m_k / 2^(k+1) as a 32-bit fraction.
            v[d][k] = (m[k] << (31 - k)) as u32;
            k += 1;
        }
        d += 1;
    }
    v
}

/// Coordinate `dimension` of Sobol' point `index` (its low 32 bits), as a 32-bit fraction.
#[inline(always)]
pub fn sobol(dimension: usize, index: u32) -> u32 {
    sobol_point([dimension], index)[0]
}

/// Dimensions `dimensions` of Sobol' point `index` (its low 32 bits): [`sobol`] of each, in one
/// pass over the index's set bits.
#[inline(always)]
pub fn sobol_point<const D: usize>(dimensions: [usize; D], index: u32) -> [u32; D] {
    let (mut bits, mut x) = (index, [0u32; D]);
    while bits != 0 {
        let k = bits.trailing_zeros() as usize;
        for (x, &d) in x.iter_mut().zip(&dimensions) {
            *x ^= DIRECTIONS[d][k];
        }
        bits &= bits - 1;
    }
    x
}

/// Nested uniform scrambling of the `digits` most significant digits of `x` (the rest are 0 in
/// and out), with the scramble of `key`. Digit `i` (1-based, from the top) is flipped by bit
/// `2^l - 1 + r` of the hash of the subtree it lies in — the node of the first `6 b` digits,
/// `b = (i - 1) / 6` — where `l = (i - 1) mod 6` is its depth in that subtree and `r` the `l`
/// digits above it there: one independent bit per node of the digit tree.
#[inline(always)]
pub fn scramble(x: u32, digits: u32, key: u64) -> u32 {
    x ^ flips_from(x, digits, key, 0)
}

/// The flips [`scramble`] applies to the digits below the first `from` (a multiple of 6, the
/// subtrees' depth): they depend on `x`'s digits above each only.
#[inline(always)]
fn flips_from(x: u32, digits: u32, key: u64, from: u32) -> u32 {
    debug_assert!(digits <= 32 && (digits == 32 || x >> digits == 0) && from % 6 == 0);
    let mut flips = 0u32;
    let mut depth = from;
    while depth < digits {
        let block = (digits - depth).min(6);
        // The node: its depth's marker bit above the digits that name it (distinct for every
        // node of every depth).
        let prefix = if depth == 0 { 0 } else { x >> (digits - depth) };
        let hash = splitmix64(key ^ ((1u64 << depth) | prefix as u64));
        let below = digits - depth - block;
        let chunk = (x >> below) & ((1 << block) - 1);
        flips |= match block {
            6 => subtree_flips(hash, chunk),
            _ => (0..block).fold(0, |f, level| {
                let above = chunk >> (block - level);
                f | ((hash >> ((1u32 << level) - 1 + above)) as u32 & 1) << (block - 1 - level)
            }),
        } << below;
        depth += block;
    }
    flips
}

/// The flips of a subtree six digits deep: digit `l` (0 = the top) of `chunk` is flipped by bit
/// `2^l - 1 + (the l digits above it)` of `hash` (the loop of [`flips_from`], unrolled).
#[inline(always)]
fn subtree_flips(hash: u64, chunk: u32) -> u32 {
    let bit = |level: u32| (hash >> ((1u32 << level) - 1 + (chunk >> (6 - level)))) as u32 & 1;
    (bit(0) << 5) | (bit(1) << 4) | (bit(2) << 3) | (bit(3) << 2) | (bit(4) << 1) | bit(5)
}

/// The digits of a coordinate whose scramble [`Sequence`] tables: the first 12 of 24 (the
/// nested scramble of a digit depends on the digits above it only, so the scrambled first 12
/// are a function of the first 12: 4,096 entries of 2 bytes per coordinate).
const TABLED_DIGITS: u32 = 12;

/// The scrambles of one sequence of points: per coordinate its purpose's root and its Sobol'
/// dimension, the key of each coordinate for the first block of `2^32` indices (later blocks
/// derive theirs, [`Sequence::keys_of`]), and that block's scrambled first [`TABLED_DIGITS`]
/// digits (the same bits as [`scramble`], a lookup instead of two of its four hashes).
#[derive(Clone, Debug)]
pub struct Sequence<const D: usize> {
    roots: [u64; D],
    dimensions: [usize; D],
    keys: [u64; D],
    tabled: Box<[[u16; 1 << TABLED_DIGITS]; D]>,
}

/// What a sequence is for; each purpose has scrambles of its own.
#[derive(Clone, Copy, Debug)]
#[repr(u64)]
pub enum Purpose {
    /// The light point `(s, t)` of path `(j, p)`: dimensions 0 and 1 of point `j M + p`, one
    /// scramble per seed (`trace/starts.rs`).
    LightPoint = 0x51_0001,
    /// Its emission direction: dimensions 2 and 3 of the same point, one scramble per seed, so
    /// the (light point, direction) pairs of every position together are one 4-D net.
    Emission = 0x51_0002,
}

impl<const D: usize> Sequence<D> {
    /// Coordinate `i` of each point is Sobol' dimension `coordinates[i].1`, scrambled for `seed`
    /// and the purpose `coordinates[i].0`.
    pub fn new(seed: u64, coordinates: [(Purpose, usize); D]) -> Sequence<D> {
        assert!(coordinates.iter().all(|&(_, d)| d < DIMENSIONS), "Sobol' dimensions {coordinates:?}");
        let roots = coordinates.map(|(purpose, _)| splitmix64(splitmix64(splitmix64(seed) ^ purpose as u64)));
        let dimensions = coordinates.map(|(_, d)| d);
        let keys = Self::keys_of(roots, dimensions, 0);
        let below = DIGITS - TABLED_DIGITS;
        let tabled = Box::new(
            keys.map(|key| std::array::from_fn(|top| (scramble((top as u32) << below, DIGITS, key) >> below) as u16)),
        );
        Sequence { roots, dimensions, keys, tabled }
    }

    fn keys_of(roots: [u64; D], dimensions: [usize; D], block: u64) -> [u64; D] {
        std::array::from_fn(|i| splitmix64(splitmix64(roots[i] ^ dimensions[i] as u64) ^ block))
    }

    /// Point `index`: its coordinates' [`DIGITS`] scrambled digits, each uniform on `0..2^24`.
    #[inline(always)]
    pub fn digits(&self, index: u64) -> [u32; D] {
        let x = sobol_point(self.dimensions, index as u32).map(|x| x >> (32 - DIGITS));
        match index >> 32 {
            0 => {
                let below = DIGITS - TABLED_DIGITS;
                std::array::from_fn(|i| {
                    let top = (self.tabled[i][(x[i] >> below) as usize] as u32) << below;
                    top | ((x[i] ^ flips_from(x[i], DIGITS, self.keys[i], TABLED_DIGITS)) & ((1 << below) - 1))
                })
            }
            block => {
                let keys = Self::keys_of(self.roots, self.dimensions, block);
                std::array::from_fn(|i| scramble(x[i], DIGITS, keys[i]))
            }
        }
    }

    /// Point `index` in `[0, 1)^D`, exactly as f32 (24 digits).
    #[inline(always)]
    pub fn point(&self, index: u64) -> [f32; D] {
        self.digits(index).map(unit)
    }
}

/// 24 digits as the f32 `x / 2^24` in `[0, 1)`: exact.
#[inline(always)]
pub fn unit(digits: u32) -> f32 {
    digits as f32 * (1.0 / (1u32 << DIGITS) as f32)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Whether the points (coordinates as 32-bit fractions) form a `(t, m, s)`-net in base 2:
    /// every elementary interval of volume `2^(t - m)` holds exactly `2^t` of the `2^m` points.
    pub(crate) fn is_net(points: &[Vec<u32>], t: u32) -> bool {
        let m = points.len().trailing_zeros();
        assert_eq!(points.len(), 1 << m);
        let s = points[0].len();
        // Every split of m - t digits among the s coordinates.
        let mut splits = vec![vec![]];
        for _ in 0..s {
            splits = splits
                .into_iter()
                .flat_map(|split: Vec<u32>| {
                    let used: u32 = split.iter().sum();
                    (0..=(m - t - used)).map(move |q| [split.clone(), vec![q]].concat())
                })
                .collect();
        }
        splits.into_iter().filter(|split| split.iter().sum::<u32>() == m - t).all(|split| {
            let mut counts = std::collections::HashMap::new();
            for point in points {
                let cell: Vec<u32> =
                    point.iter().zip(&split).map(|(&x, &q)| if q == 0 { 0 } else { x >> (32 - q) }).collect();
                *counts.entry(cell).or_insert(0u32) += 1;
            }
            counts.len() == 1 << (m - t) && counts.values().all(|&c| c == 1 << t)
        })
    }

    fn block(dimensions: &[usize], start: u32, m: u32, key: Option<u64>) -> Vec<Vec<u32>> {
        (start..start + (1 << m))
            .map(|p| {
                dimensions
                    .iter()
                    .map(|&d| match key {
                        None => sobol(d, p),
                        Some(key) => scramble(sobol(d, p) >> 8, 24, key ^ d as u64) << 8,
                    })
                    .collect()
            })
            .collect()
    }

    /// The first values of dimension 1 (Joe & Kuo's dimension 2, the polynomial `x + 1`):
    /// `m = 1, 3, 5, 15, 17, 51`, the well-known second coordinate of Sobol's sequence.
    #[test]
    fn direction_numbers_follow_the_recurrence() {
        let m: Vec<u32> = (0..6).map(|k| DIRECTIONS[1][k] >> (31 - k)).collect();
        assert_eq!(m, [1, 3, 5, 15, 17, 51]);
        // Dimension 2 (x^2 + x + 1, m = 1, 3): m_3 = 1 ^ 4 ^ 6 = 3, m_4 = 3 ^ 12 ^ 6 = 9.
        let m: Vec<u32> = (0..4).map(|k| DIRECTIONS[2][k] >> (31 - k)).collect();
        assert_eq!(m, [1, 3, 3, 9]);
        for d in 0..DIMENSIONS {
            for k in 0..32 {
                let m = DIRECTIONS[d][k] >> (31 - k);
                assert!(m % 2 == 1 && (m as u64) < 1u64 << (k + 1), "dimension {d}, k = {k}: m = {m}");
            }
        }
    }

    /// Sobol's guarantees, which wrong direction numbers break: dimensions (0, 1) are a
    /// (0, 2)-sequence (every aligned block of 2^m points a (0, m, 2)-net), the first four
    /// dimensions a (3, 4)-sequence (t = sum of the polynomials' degrees less one: 0 + 0 + 1 + 2),
    /// and Owen scrambling keeps both (24 digits scrambled).
    #[test]
    fn sobol_points_are_nets_scrambled_or_not() {
        for key in [None, Some(0x1234_5678_9abc_def0), Some(7)] {
            for m in 1..=9 {
                for start in [0, 1 << m, 5 << m] {
                    assert!(is_net(&block(&[0, 1], start, m, key), 0), "dims 0,1 m = {m} at {start} {key:?}");
                }
                if m >= 3 {
                    assert!(is_net(&block(&[0, 1, 2, 3], 0, m, key), 3), "dims 0..4, m = {m} {key:?}");
                }
                // Each dimension with van der Corput's: t = its polynomial's degree less one.
                for (d, &(degree, _, _)) in JOE_KUO.iter().enumerate().map(|(i, e)| (i + 1, e)) {
                    if m >= degree {
                        assert!(is_net(&block(&[0, d], 0, m, key), degree - 1), "dims 0, {d}, m = {m} {key:?}");
                    }
                }
            }
        }
    }

    /// Scrambling is a bijection of the 24-digit values (a permutation of the digit tree's
    /// leaves) that depends on the key.
    #[test]
    fn scrambling_permutes_the_values() {
        for key in [1u64, 2, 0xdead_beef] {
            let mut seen = vec![false; 1 << 16];
            for x in 0..1u32 << 16 {
                let y = scramble(x, 16, key);
                assert!(!seen[y as usize], "{x} collides");
                seen[y as usize] = true;
            }
        }
        assert_ne!(scramble(12345, 24, 1), scramble(12345, 24, 2));
    }

    /// A scrambled coordinate is uniform over keys, digit by digit: over 40,000 keys every one
    /// of its 24 digits is 1 about half the time (within 5 standard errors), and pairs of digits
    /// of a point are independent (the four combinations of digits 1 and 2, and of 1 and 24,
    /// about a quarter each).
    #[test]
    fn scrambled_digits_are_fair_coins() {
        let keys = 40_000u64;
        for x in [0u32, 1, 0x00ff_ffff, 0x0055_5555] {
            let mut ones = [0u32; 24];
            let mut pairs = [[0u32; 4]; 2];
            for key in 0..keys {
                let y = scramble(x, 24, splitmix64(key));
                for (i, count) in ones.iter_mut().enumerate() {
                    *count += (y >> (23 - i)) & 1;
                }
                let (d1, d2, d24) = ((y >> 23) & 1, (y >> 22) & 1, y & 1);
                pairs[0][(2 * d1 + d2) as usize] += 1;
                pairs[1][(2 * d1 + d24) as usize] += 1;
            }
            let half = keys as f64 / 2.0;
            for (i, &count) in ones.iter().enumerate() {
                assert!((count as f64 - half).abs() < 5.0 * half.sqrt() / 2.0f64.sqrt(), "x = {x}, digit {i}: {count}");
            }
            let quarter = keys as f64 / 4.0;
            for pair in pairs {
                assert!(pair.iter().all(|&c| (c as f64 - quarter).abs() < 5.0 * (quarter * 0.75).sqrt()), "{pair:?}");
            }
        }
    }

    /// Two points share their scrambled digits down to exactly where their digits part (the
    /// nested property: the scramble of a digit depends on the digits above it only).
    #[test]
    fn scrambling_is_nested() {
        let key = 99;
        for (a, b) in [(0x00ab_cdefu32, 0x00ab_cd00u32), (0x0080_0000, 0x0000_0000), (0x0012_3456, 0x0012_3457)] {
            let common = (a ^ b).leading_zeros() - 8;
            let (sa, sb) = (scramble(a, 24, key), scramble(b, 24, key));
            assert_eq!((sa ^ sb).leading_zeros() - 8, common, "{a:x} {b:x}");
        }
    }

    /// The tabled first 12 digits and the hashed rest are exactly [`scramble`] of the Sobol'
    /// coordinate, in the first block of `2^32` indices and past it (its own keys there).
    #[test]
    fn points_are_the_scrambled_sobol_coordinates() {
        let sequence = Sequence::new(11, [(Purpose::LightPoint, 0), (Purpose::Emission, 3)]);
        for index in (0..1u64 << 20).step_by(997).chain([u32::MAX as u64, (1 << 32) + 5, (7 << 32) + 12345]) {
            let keys = Sequence::keys_of(sequence.roots, sequence.dimensions, index >> 32);
            let expected: [u32; 2] = std::array::from_fn(|i| {
                scramble(sobol(sequence.dimensions[i], index as u32) >> (32 - DIGITS), DIGITS, keys[i])
            });
            assert_eq!(sequence.digits(index), expected, "index {index}");
        }
    }

    /// Indices past 2^32 are a fresh scramble of the first block, not a repeat of it.
    #[test]
    fn blocks_past_two_to_the_thirty_two_are_new_scrambles() {
        let sequence = Sequence::new(3, [(Purpose::LightPoint, 0), (Purpose::LightPoint, 1)]);
        let first: Vec<[u32; 2]> = (0..64).map(|p| sequence.digits(p)).collect();
        let next: Vec<[u32; 2]> = (0..64).map(|p| sequence.digits((1 << 32) + p)).collect();
        assert_ne!(first, next);
        // Each block is a (0, 6, 2)-net on its own.
        for points in [&first, &next] {
            let points: Vec<Vec<u32>> = points.iter().map(|p| vec![p[0] << 8, p[1] << 8]).collect();
            assert!(is_net(&points, 0));
        }
    }
}
