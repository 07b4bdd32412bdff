//! Classical accumulators, frame-major: one slab of `patches x 3` values per frame.
//!
//! A classical path deposits into its own frame only, at the patches its walk hits. In a
//! patch-major [`Partial`] those deposits scatter over all `patches x frames x 24` bytes (8 MiB
//! for the paper scene's 30 frames), so most of them miss the caches and evict the BVH's lines;
//! in the slab of their frame (24 bytes a patch: 267 KB there) they stay in L2. A thread traces
//! classical paths into [`FrameSlabs`], and [`FrameSlabs::into_partial`] lays the sums out
//! patch-major once at the end: the same integers, so the same bits.

use crate::accum::{add_values, deposit_frame, prefetch_values, Accumulate, Bases, Partial, TraceStats};

/// Exact accumulators over the frames `frame_offset..frame_offset + frames`, frame-major: the
/// values of `(patch, frame)` are `values[((frame - frame_offset) patches + patch) 3..][..3]`.
/// One array with the huge-page hint ([`crate::pages`]), as a [`Partial`]'s: slabs of their own
/// would each fault in their pages one by one (on a 107k-patch scene, 47 thousand page faults
/// more than the partial's, a fifth of a short job's trace time).
#[derive(Debug)]
pub struct FrameSlabs {
    patches: usize,
    frame_offset: usize,
    frames: usize,
    values: Vec<u64>,
    pub stats: TraceStats,
    /// Set if any addition overflowed (as [`Partial::overflowed`]).
    overflowed: bool,
}

impl FrameSlabs {
    /// Zero accumulators for frames `frame_offset..frame_offset + frames`.
    pub fn zeroed_span(patches: usize, frame_offset: usize, frames: usize) -> FrameSlabs {
        let values = crate::pages::zeroed_u64s(patches * frames * 3);
        FrameSlabs { patches, frame_offset, frames, values, stats: TraceStats::default(), overflowed: false }
    }

    /// Where `(patch, frame)`'s three channels start in `values`.
    #[inline(always)]
    fn slot(&self, patch: usize, frame: usize) -> usize {
        ((frame - self.frame_offset) * self.patches + patch) * 3
    }

    /// Adds another thread's accumulators over the same frames; exact, in any order.
    pub fn merge(&mut self, other: FrameSlabs) {
        assert_eq!(
            (self.patches, self.frame_offset, self.frames),
            (other.patches, other.frame_offset, other.frames),
            "slabs of different spans"
        );
        self.overflowed |= add_values(&mut self.values, &other.values) | other.overflowed;
        self.stats.add(&other.stats);
    }

    /// The same sums as a patch-major [`Partial`] over the same frames. One frame's slab is
    /// already that layout and becomes the partial's values; over more frames the sums are
    /// held twice while they are copied (no more than two threads' accumulators held before).
    pub fn into_partial(self) -> Partial {
        let FrameSlabs { patches, frame_offset, frames, values, stats, overflowed } = self;
        let values = if frames == 1 { values } else { patch_major(patches, frames, &values) };
        Partial { patches, frames, frame_offset, values, stats, overflowed }
    }
}

/// Patches copied together by [`patch_major`]: their values in the patch-major array
/// (`PATCH_BLOCK x frames x 24` bytes, 92 KB for 30 frames) stay in cache while every frame
/// adds its part, so each line of the result is written once, not once per frame.
const PATCH_BLOCK: usize = 128;

/// Frame-major `values` of `patches x frames` patch-major.
fn patch_major(patches: usize, frames: usize, values: &[u64]) -> Vec<u64> {
    let mut out = crate::pages::zeroed_u64s(patches * frames * 3);
    for block in (0..patches).step_by(PATCH_BLOCK) {
        let block = block..(block + PATCH_BLOCK).min(patches);
        for frame in 0..frames {
            for patch in block.clone() {
                let (from, to) = ((frame * patches + patch) * 3, (patch * frames + frame) * 3);
                out[to..to + 3].copy_from_slice(&values[from..from + 3]);
            }
        }
    }
    out
}

impl Accumulate for FrameSlabs {
    #[inline(always)]
    fn prefetch(&self, patch: usize, frames: std::ops::Range<usize>) {
        for frame in frames {
            let at = self.slot(patch, frame);
            prefetch_values(&self.values, at..at + 3);
        }
    }

    /// [`Partial::deposit`]'s integers, frame by frame (the scalar additions: a classical hit
    /// serves one frame).
    #[inline(always)]
    fn deposit(&mut self, patch: usize, first: usize, bases: Bases, throughput: [f64; 3], _avx: bool) {
        assert!(bases.len() % 3 == 0, "bases come in threes, not {}", bases.len());
        for (i, base) in bases.values.chunks_exact(3).enumerate() {
            let at = self.slot(patch, first + i);
            let values: &mut [u64; 3] = (&mut self.values[at..at + 3]).try_into().expect("three channels");
            let carried = deposit_frame(values, base.try_into().expect("three channels"), throughput);
            self.overflowed |= carried;
        }
    }

    fn stats_mut(&mut self) -> &mut TraceStats {
        &mut self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::{RngCore, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// The same deposits, split among two `FrameSlabs` and merged, give exactly the partial that
    /// takes them directly, including untouched frames and a carry out of the top bit.
    #[test]
    fn slabs_give_the_partials_integers() {
        let (patches, offset, frames) = (37, 5, 6);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(3);
        let mut unit = || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let mut direct = Partial::zeroed_span(patches, offset, frames);
        let mut halves =
            [FrameSlabs::zeroed_span(patches, offset, frames), FrameSlabs::zeroed_span(patches, offset, frames)];
        for n in 0..5_000 {
            // Frame offset + 4 never receives anything; runs of one frame and of two.
            let first = offset + [0, 1, 2, 3, 5][n % 5];
            let count = if n % 7 == 0 && first < offset + 3 { 2 } else { 1 };
            let bases: Vec<f64> = (0..3 * count).map(|_| unit()).collect();
            let (patch, throughput) = ((n * 13) % patches, [unit(), unit(), unit()]);
            Accumulate::deposit(&mut direct, patch, first, Bases::new(&bases), throughput, false);
            Accumulate::deposit(&mut halves[n % 2], patch, first, Bases::new(&bases), throughput, false);
            halves[n % 2].stats.hits += 1;
            direct.stats.hits += 1;
        }
        let [mut sum, other] = halves;
        sum.merge(other);
        assert_eq!(sum.into_partial(), direct);

        // An overflow in a slab is reported by the partial.
        let mut near_top = FrameSlabs::zeroed_span(1, 0, 1);
        near_top.values[0] = u64::MAX;
        Accumulate::deposit(&mut near_top, 0, 0, Bases::new(&[1.0, 0.0, 0.0]), [1.0; 3], false);
        assert!(near_top.into_partial().overflowed);
    }

    /// One frame's slab becomes the partial as it is; spans without deposits give zeros.
    #[test]
    fn single_frames_and_empty_spans() {
        let mut one = FrameSlabs::zeroed_span(4, 9, 1);
        let mut direct = Partial::zeroed_span(4, 9, 1);
        for sums in [&mut one as &mut dyn Accumulate, &mut direct] {
            sums.deposit(2, 9, Bases::new(&[0.5, 0.25, 1.0]), [1.0, 0.5, 0.25], false);
        }
        assert_eq!(one.into_partial(), direct);
        for frames in [0, 1, 3] {
            assert_eq!(FrameSlabs::zeroed_span(4, 2, frames).into_partial(), Partial::zeroed_span(4, 2, frames));
        }
    }

    /// A merge of slabs whose sums wrap is reported, and spans must agree.
    #[test]
    fn merges_report_overflow_and_refuse_other_spans() {
        let mut a = FrameSlabs::zeroed_span(2, 0, 1);
        let mut b = FrameSlabs::zeroed_span(2, 0, 1);
        a.values[5] = u64::MAX;
        b.values[5] = 1;
        a.merge(b);
        assert!(a.into_partial().overflowed);
        let refused =
            std::panic::catch_unwind(|| FrameSlabs::zeroed_span(2, 0, 1).merge(FrameSlabs::zeroed_span(2, 1, 1)));
        assert!(refused.is_err());
    }
}
