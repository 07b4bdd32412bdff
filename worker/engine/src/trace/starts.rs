//! The numbers a path starts with (docs/method.md §7): its light point `(s, t)`, the disk point
//! of its emission direction, and its walk stream, for either sampling.
//!
//! - `sampling = "mc"`: the light point from the stream of `(seed, p)`, shared by every
//!   position, the disk point by rejection from the walk stream of `(seed, j, p)` (the bits of
//!   relight 0.5.0).
//! - `sampling = "qmc"`: path `(j, p)` takes point `g = j M + p` of ONE 4-D Owen-scrambled
//!   Sobol' sequence (`qmc.rs`), scrambled per seed only, `M` = the job's `N` rounded up to a
//!   power of two: dimensions 0 and 1 are its light point, 2 and 3 its emission direction
//!   through the concentric map. Path reuse estimates frame k from all `n N` paths of all
//!   positions (the mixture of eqs. (4)-(5), docs/method.md §2), so what its direct term needs
//!   evenly spread is the union of every position's starts, not each position's alone: the
//!   union of positions' blocks is one net of `n M` points (`n N` used), where independent
//!   scrambles per position were no better than `n` independent nets (docs/qmc.md measures the
//!   difference). Each position's block `j M .. j M + N` is aligned, so it is a digital shift of
//!   the sequence's first `N` points, scrambled: a net of the same quality for classical, which
//!   uses one position's paths only. A contiguous `j N + p` breaks that alignment when `N` is
//!   no power of two (measured worse, docs/qmc.md); a strided `p n + j` would put one position's
//!   points in one stratum. Indices `g >= 2^32` take the fresh scramble of their block of `2^32`
//!   (`qmc.rs`): with `M <= 2^32` a block never splits a position, so positions in different
//!   blocks are independent replicas of one another, each still a net. Each point is uniform,
//!   so every path keeps its position's density, which is all the mixture estimator needs:
//!   unbiased; the correlations between paths change the variance only. The walk after the
//!   first hit draws from the path's stream, as with `mc`: the first bounce's roulette and
//!   direction as further dimensions measured no gain that paid (docs/qmc.md).
//!
//! Either way a path's numbers depend on `(seed, j, p)` and the job's `N` alone: never on a
//! batch, a thread, a worker or the number of positions.

use super::Settings;
use crate::job::Sampling;
use crate::qmc::{unit, Purpose, Sequence};
use crate::rng::{Stream, StreamKind, StreamPrefix};
use crate::sampling::{concentric_disk, cosine_disk};

/// At most this many `mc` light points are kept drawn ([`Starts::light_points`], 8 bytes each):
/// a job with more paths per position draws the rest per path.
const LIGHT_POINT_TABLE: u64 = 1 << 20;

/// What every path of a job starts from.
pub(super) struct Starts {
    sampling: Sampling,
    seed: u64,
    /// With `mc`, the light points of the first [`LIGHT_POINT_TABLE`] indices, drawn once rather
    /// than once per position (they depend on `p` alone); the same bits. Empty with `qmc`, whose
    /// light point is of the path's index `g`.
    pub(super) light_points: Vec<(f32, f32)>,
    /// `M`: the paths per position rounded up to a power of two, the stride of `g = j M + p`.
    block: u64,
    /// The `qmc` sequence: Sobol' dimensions 0 and 1 the light point, 2 and 3 the emission
    /// direction, scrambled per seed.
    sequence: Sequence<4>,
    /// Per position `j`, what the walk streams of `(j, p)` share ([`StreamPrefix`]).
    walk_streams: Vec<StreamPrefix>,
    /// Per position `j`, what the streams of the further continuations of `(j, p)` share.
    continuation_streams: Vec<StreamPrefix>,
}

impl Starts {
    pub(super) fn new(settings: &Settings, positions: usize) -> Starts {
        let (sampling, seed) = (settings.sampling, settings.seed);
        let block = settings.paths.next_power_of_two();
        // Job limits (`job.rs`: 2^40 paths, 10^5 frames) keep every index below 2^57.
        assert!(
            (positions as u64).checked_mul(block).is_some(),
            "{positions} positions of {block} indices overflow the path index"
        );
        let mut starts = Starts {
            sampling,
            seed,
            light_points: Vec::new(),
            block,
            sequence: Sequence::new(
                seed,
                [(Purpose::LightPoint, 0), (Purpose::LightPoint, 1), (Purpose::Emission, 2), (Purpose::Emission, 3)],
            ),
            walk_streams: (0..positions as u64).map(|j| StreamPrefix::new(seed, StreamKind::Walk, j)).collect(),
            continuation_streams: (0..positions as u64)
                .map(|j| StreamPrefix::new(seed, StreamKind::Continuation, j))
                .collect(),
        };
        if sampling == Sampling::Mc {
            starts.light_points =
                (0..settings.paths.min(LIGHT_POINT_TABLE)).map(|p| starts.drawn_mc_light_point(p)).collect();
        }
        starts
    }

    /// The index `g = j M + p` of path `(j, p)` in the `qmc` sequence.
    #[inline(always)]
    fn index(&self, j: usize, p: u64) -> u64 {
        debug_assert!(p < self.block);
        j as u64 * self.block + p
    }

    /// Path `(j, p)`'s light point `(s, t)`, centred on the emitter, its emission disk point
    /// (`(a, b, z)`, lifted about the light's normal by the caller) and its walk stream, which
    /// the rest of the walk draws from.
    #[inline(always)]
    pub(super) fn start(&self, j: usize, p: u64) -> ((f32, f32), [f32; 3], Stream) {
        let mut rng = self.walk_streams[j].stream(p);
        let ((s, t), disk) = match self.sampling {
            Sampling::Mc => {
                let st = match self.light_points.get(p as usize) {
                    Some(&st) => st,
                    None => self.drawn_mc_light_point(p),
                };
                (st, cosine_disk(&mut rng))
            }
            Sampling::Qmc => {
                let [s, t, a, b] = self.sequence.digits(self.index(j, p));
                ((unit(s) - 0.5, unit(t) - 0.5), concentric_disk([a, b]))
            }
        };
        ((s, t), disk, rng)
    }

    /// The stream of continuation `c` (1 to 15) of path `(j, p)`; continuation 0 draws from the
    /// path's walk stream, so one continuation is the path of relight 0.7.0, bit for bit.
    #[inline]
    pub(super) fn continuation_stream(&self, j: usize, p: u64, c: u32) -> Stream {
        debug_assert!((1..crate::job::MAX_CONTINUATIONS).contains(&c));
        self.continuation_streams[j].stream(p * crate::job::MAX_CONTINUATIONS as u64 + c as u64)
    }

    fn drawn_mc_light_point(&self, p: u64) -> (f32, f32) {
        let mut stream = Stream::new(self.seed, StreamKind::LightPoint, 0, p);
        let (s, t) = (stream.next_f32(), stream.next_f32());
        (s - 0.5, t - 0.5)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::{Method, WalkMode};
    use crate::qmc::sobol;
    use crate::qmc::tests::is_net;
    use crate::sides::Sides;

    fn starts(paths: u64, positions: usize, seed: u64) -> Starts {
        let settings = Settings {
            method: Method::Reuse,
            paths,
            seed,
            walk: WalkMode::HitPoint,
            sampling: Sampling::Qmc,
            window: None,
            auto_window: false,
            sides: Sides::One,
            continuations: 1,
            auto_continuations: false,
        };
        Starts::new(&settings, positions)
    }

    /// The 4-D start (light point, emission digits) of path `(j, p)` as 32-bit fractions.
    fn start(starts: &Starts, j: usize, p: u64) -> Vec<u32> {
        starts.sequence.digits(starts.index(j, p)).iter().map(|&x| x << (32 - crate::qmc::DIGITS)).collect()
    }

    /// The union of every position's starts is one scrambled 4-D net (Sobol's first four
    /// dimensions are a (3, 4)-sequence, `qmc.rs`), and so is each position's block alone, for
    /// classical: 8 positions of 32 paths, 256 points, with three seeds. Independent scrambles
    /// per position (relight 0.6.0) fail the first assertion.
    #[test]
    fn every_positions_starts_together_are_one_net() {
        for seed in [1, 2, 0xfeed] {
            let starts = starts(32, 8, seed);
            let union: Vec<Vec<u32>> =
                (0..8).flat_map(|j| (0..32).map(move |p| (j, p))).map(|(j, p)| start(&starts, j, p)).collect();
            assert!(is_net(&union, 3), "seed {seed}: the union is no net");
            for j in 0..8 {
                let own: Vec<Vec<u32>> = (0..32).map(|p| start(&starts, j, p)).collect();
                assert!(is_net(&own, 3), "seed {seed}: position {j} is no net");
            }
        }
    }

    /// With `N` no power of two, position `j`'s paths are the first `N` of its aligned block of
    /// `M`, and Sobol' points of an aligned block are the first block's up to a digital shift
    /// (`x(j M + p) = x(j M) XOR x(p)` for `p < M`, the generator matrices' columns of `j M`
    /// and `p` being disjoint): each position's starts are exactly as well spread as the
    /// sequence's first `N`, which a contiguous `j N + p` is not.
    #[test]
    fn positions_take_aligned_blocks() {
        let starts = starts(24, 5, 9);
        assert_eq!(starts.block, 32);
        for j in 0..5 {
            for p in 0..24 {
                let g = starts.index(j, p);
                assert_eq!(g, 32 * j as u64 + p);
                for d in 0..4 {
                    assert_eq!(sobol(d, g as u32), sobol(d, 32 * j as u32) ^ sobol(d, p as u32), "j {j} p {p} d {d}");
                }
            }
        }
    }
}
