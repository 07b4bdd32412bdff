//! The rolling sum: the exact accumulators of the frames not yet final, and nothing else.
//!
//! Batches are ranges of path ids, and ids ascend with positions (`g = j N + p`), so a plan is
//! in frame order: batch `b` reaches the frames `spans[b] = (first, count)` ([`Renderer::frame_span`]),
//! and `first` never decreases with `b`. Frame `k` is final once every batch whose span covers it
//! is merged; since spans ascend, the frames before `spans[b].0` of the lowest unmerged batch `b`
//! are final. Those are taken out ([`RollingSum::take_final_frames`]), written and freed, so the
//! sum holds patches x (frames not yet final, up to the last merged batch's end) and its memory does
//! not grow with the animation.
//!
//! Two layouts (docs/cluster-benchmark.md has their measured merge costs):
//! - frame-major slabs, one `patches x 3` array per held frame, for classical and windowed reuse:
//!   merging a patch-major batch result scatters each patch's run over the span's slabs (a few
//!   sequential streams), and a final frame leaves the sum as its slab, with no copy;
//! - one patch-major [`Partial`] over every frame where some batch reaches every frame (full reuse,
//!   or a single batch): no frame is final before the last batch, so this is the whole sum, merged
//!   as contiguous runs, and the first full result becomes it without a copy.
//!
//! Integer addition: the merge order never changes a bit.

use crate::accum::{Partial, TraceStats};
use std::collections::VecDeque;
use std::ops::Range;

/// The sum of the merged batches over the frames not yet taken.
#[derive(Debug)]
pub struct RollingSum {
    patches: usize,
    frames: usize,
    /// Per batch, the frames it reaches `(first, count)`, `first` non-decreasing.
    spans: Vec<(usize, usize)>,
    merged: Vec<bool>,
    /// Batches taken back ([`RollingSum::take_back_frames`]) after their first frames were
    /// written: those frames keep their first result (final), a merge again adds the held part.
    partly_written: Vec<bool>,
    /// The lowest batch id not merged (`spans.len()` once all are).
    first_unmerged: usize,
    /// Frames before this one were taken out.
    first_held: usize,
    /// The most frames held at once so far.
    peak_held: usize,
    store: Store,
    stats: TraceStats,
    overflowed: bool,
}

#[derive(Debug)]
enum Store {
    /// `slabs[i]` is frame `first_held + i`, `values[patch * 3 + channel]`.
    Slabs(VecDeque<Vec<u64>>),
    /// Every frame, patch-major; `None` until the first merge and after the take.
    Whole(Option<Partial>),
}

/// Frames taken out of the sum once final, in frame order: `first .. first + len`.
#[derive(Debug)]
pub struct FinalFrames {
    first: usize,
    frames: Frames,
}

#[derive(Debug)]
enum Frames {
    Slabs(Vec<Vec<u64>>),
    Whole(Partial),
}

impl FinalFrames {
    /// The frames held, in order.
    pub fn range(&self) -> Range<usize> {
        let len = match &self.frames {
            Frames::Slabs(slabs) => slabs.len(),
            Frames::Whole(partial) => partial.frames,
        };
        self.first..self.first + len
    }

    pub fn is_empty(&self) -> bool {
        self.range().is_empty()
    }

    /// Frame `frame`'s accumulators, `[patch * 3 + channel]`, where frames are stored
    /// frame-major (classical, windowed reuse).
    pub fn slab(&self, frame: usize) -> Option<&[u64]> {
        match &self.frames {
            Frames::Slabs(slabs) => frame.checked_sub(self.first).and_then(|i| slabs.get(i)).map(Vec::as_slice),
            Frames::Whole(_) => None,
        }
    }

    /// The whole sum, where every frame was held at once (full reuse).
    pub fn whole(&self) -> Option<&Partial> {
        match &self.frames {
            Frames::Whole(partial) => Some(partial),
            Frames::Slabs(_) => None,
        }
    }
}

/// What a checkpoint stores of a rolling sum besides the done batches.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Held {
    /// Frames before this one are final and were written.
    pub first_held: usize,
    /// Frames held from `first_held` on.
    pub frames: usize,
    /// Whether the values are the whole sum, patch-major (else frame-major slabs).
    pub whole: bool,
    pub stats: TraceStats,
    /// In storage order: frame after frame (slabs) or patch-major over every frame (whole).
    pub values: Vec<u64>,
}

impl RollingSum {
    /// An empty sum of `patches` x `frames` for the batches whose spans are `spans`.
    pub fn new(patches: usize, frames: usize, spans: Vec<(usize, usize)>) -> RollingSum {
        assert!(frames > 0, "a job has at least one frame");
        assert!(
            spans.windows(2).all(|w| w[0].0 <= w[1].0) && spans.iter().all(|&(first, count)| first + count <= frames),
            "batch spans ascend and lie within the frames"
        );
        let whole = spans.iter().any(|&(first, count)| first == 0 && count == frames);
        let store = if whole { Store::Whole(None) } else { Store::Slabs(VecDeque::new()) };
        let merged = vec![false; spans.len()];
        RollingSum {
            patches,
            frames,
            partly_written: merged.clone(),
            spans,
            merged,
            first_unmerged: 0,
            first_held: 0,
            peak_held: 0,
            store,
            stats: TraceStats::default(),
            overflowed: false,
        }
    }

    pub fn patches(&self) -> usize {
        self.patches
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Counters of every merged batch (also of those whose frames were taken).
    pub fn stats(&self) -> TraceStats {
        self.stats
    }

    /// Whether any merge overflowed an accumulator (the sum must not be used).
    pub fn overflowed(&self) -> bool {
        self.overflowed
    }

    /// Whether every batch is merged.
    pub fn is_complete(&self) -> bool {
        self.first_unmerged == self.spans.len()
    }

    /// Frames before this one were taken out (and so are final).
    pub fn first_held(&self) -> usize {
        self.first_held
    }

    /// The held value of `row`, `frame`, `channel`; `None` where that frame is not held.
    pub fn held_value(&self, row: usize, frame: usize, channel: usize) -> Option<u64> {
        let offset = frame.checked_sub(self.first_held).filter(|_| row < self.patches && channel < 3)?;
        match &self.store {
            Store::Slabs(slabs) => slabs.get(offset)?.get(row * 3 + channel).copied(),
            Store::Whole(sum) => sum.as_ref()?.values.get((row * self.frames + frame) * 3 + channel).copied(),
        }
    }

    /// Frames held now, from [`RollingSum::first_held`] on.
    pub fn held_frames(&self) -> usize {
        match &self.store {
            Store::Slabs(slabs) => slabs.len(),
            Store::Whole(sum) => sum.as_ref().map_or(0, |s| s.frames),
        }
    }

    /// Frames final so far (taken or not): those before the lowest unmerged batch's span.
    pub fn final_frames(&self) -> usize {
        self.spans.get(self.first_unmerged).map_or(self.frames, |&(first, _)| first)
    }

    /// Checks that batch `batch`'s result may be merged: once, over exactly its span, none of
    /// whose frames were taken (they are final only once every batch reaching them is merged).
    fn check_mergeable(&self, batch: usize, partial: &Partial) {
        let (first, count) = self.spans[batch];
        assert!(!self.merged[batch], "batch {batch} merged twice");
        assert_eq!(
            (partial.patches, partial.frame_offset, partial.frames),
            (self.patches, first, count),
            "batch {batch}'s result does not cover its span"
        );
        assert!(first >= self.first_held || self.partly_written[batch], "batch {batch} reaches frames already taken");
    }

    /// Where batch `batch`'s result goes in the slabs: (its first held frame's slab, frames of
    /// the result skipped: those written before it was taken back).
    fn held_part(&self, batch: usize) -> (usize, usize) {
        let first = self.spans[batch].0;
        (first.saturating_sub(self.first_held), self.first_held.saturating_sub(first))
    }

    /// Counts batch `batch` merged.
    fn merged_batch(&mut self, batch: usize, stats: &TraceStats, overflowed: bool) {
        self.stats.add(stats);
        self.overflowed |= overflowed;
        self.merged[batch] = true;
        self.partly_written[batch] = false;
        while self.merged.get(self.first_unmerged) == Some(&true) {
            self.first_unmerged += 1;
        }
        self.peak_held = self.peak_held.max(self.held_frames());
    }

    /// Adds batch `batch`'s result (one from the network) unless an accumulator would overflow:
    /// then the sum is left exactly as it was (the additions undone, as wrapping addition and
    /// subtraction are inverse, and any slab made for it dropped) and the answer is false. One
    /// pass over the values when nothing overflows. Each batch at most once.
    pub fn try_merge(&mut self, batch: usize, partial: &Partial) -> bool {
        self.check_mergeable(batch, partial);
        let (first, count) = self.spans[batch];
        let held = self.held_part(batch);
        let fits = match &mut self.store {
            Store::Whole(sum) => {
                let fresh = sum.is_none();
                let fits = sum.get_or_insert_with(|| Partial::zeroed(self.patches, self.frames)).try_merge(partial);
                if !fits && fresh {
                    *sum = None;
                }
                fits
            }
            Store::Slabs(slabs) => {
                let before = slabs.len();
                while slabs.len() < first + count - self.first_held {
                    slabs.push_back(crate::pages::zeroed_u64s(self.patches * 3));
                }
                let carried = scatter(slabs, held, partial, u64::overflowing_add);
                if carried {
                    scatter(slabs, held, partial, u64::overflowing_sub);
                    slabs.truncate(before);
                }
                !carried
            }
        };
        if fits {
            self.merged_batch(batch, &partial.stats, partial.overflowed);
        }
        fits
    }

    /// Adds batch `batch`'s result, which covers exactly its span; each batch at most once (an
    /// overflow is recorded: [`RollingSum::overflowed`]). The first result of a whole sum becomes it.
    pub fn merge(&mut self, batch: usize, mut partial: Partial) {
        self.check_mergeable(batch, &partial);
        let (first, count) = self.spans[batch];
        let (stats, overflowed) = (partial.stats, partial.overflowed);
        let held = self.held_part(batch);
        match &mut self.store {
            Store::Whole(sum @ None) if partial.is_full(self.frames) => {
                partial.stats = TraceStats::default();
                *sum = Some(partial);
            }
            Store::Whole(sum) => {
                // The counters are this sum's own (`stats`); the whole partial's are not read.
                let sum = sum.get_or_insert_with(|| Partial::zeroed(self.patches, self.frames));
                sum.merge(&partial);
                self.overflowed |= sum.overflowed;
            }
            Store::Slabs(slabs) => {
                let end = first + count - self.first_held;
                while slabs.len() < end {
                    slabs.push_back(crate::pages::zeroed_u64s(self.patches * 3));
                }
                self.overflowed |= scatter(slabs, held, &partial, u64::overflowing_add);
            }
        }
        self.merged_batch(batch, &stats, overflowed);
    }

    /// The most frames held at once so far (for reports).
    pub fn peak_held_frames(&self) -> usize {
        self.peak_held
    }

    /// The span `(first, count)` of batch `batch`.
    pub fn span(&self, batch: usize) -> (usize, usize) {
        self.spans[batch]
    }

    /// Takes merged results back out frame by frame, exactly (a ledger shard's frames:
    /// `coordinator/cluster/src/ledger.rs`): `frames[i]` (`patches x 3`, as a slab) is the sum,
    /// at frame `first + i`, of the held parts of the results of `batches`, `stats` their
    /// counters; every held frame a batch reaches is among them. A batch whose first frames were
    /// written keeps those (they are final with its first result); merged again, its result adds
    /// its held frames alone. The batches are unmerged, to be merged again.
    pub fn take_back_frames(
        &mut self,
        batches: &[usize],
        first: usize,
        frames: &VecDeque<Vec<u64>>,
        stats: &TraceStats,
    ) {
        let end = first + frames.len();
        assert!(first >= self.first_held, "frames from {first} on were taken: only held frames are taken back");
        for &batch in batches {
            let (start, count) = self.spans[batch];
            assert!(self.merged[batch], "batch {batch} taken back but not merged");
            assert!(start.max(self.first_held) >= first && start + count <= end, "batch {batch} outside the frames");
        }
        for (i, frame) in frames.iter().enumerate() {
            assert_eq!(frame.len(), self.patches * 3, "a frame of the ledger has another shape than the sum's");
            let borrowed = self.subtract_frame(first + i, frame);
            assert!(!borrowed, "subtracting values never added");
        }
        self.stats.subtract(stats);
        for &batch in batches {
            self.merged[batch] = false;
            self.partly_written[batch] = self.spans[batch].0 < self.first_held;
            self.first_unmerged = self.first_unmerged.min(batch);
        }
        self.drop_unreached();
    }

    /// Subtracts `slab` from held frame `frame`; returns whether any value borrowed.
    fn subtract_frame(&mut self, frame: usize, slab: &[u64]) -> bool {
        let mut borrowed = false;
        let mut sub = |a: &mut u64, b: u64| {
            let (value, borrow) = a.overflowing_sub(b);
            *a = value;
            borrowed |= borrow;
        };
        match &mut self.store {
            Store::Slabs(slabs) => {
                let held = slabs.get_mut(frame - self.first_held).expect("the ledger's frames are held");
                held.iter_mut().zip(slab).for_each(|(a, &b)| sub(a, b));
            }
            Store::Whole(sum) => {
                let sum = sum.as_mut().expect("merged batches make the whole sum");
                for (row, values) in slab.chunks_exact(3).enumerate() {
                    let at = (row * self.frames + frame) * 3;
                    sum.values[at..at + 3].iter_mut().zip(values).for_each(|(a, &b)| sub(a, b));
                }
            }
        }
        borrowed
    }

    /// Drops the slabs past the last frame a merged batch reaches (zero after a take-back), and
    /// the whole sum when no batch is merged any more, so that the sum holds what its merged
    /// batches make it hold (as `restore` checks: a checkpoint of a full-reuse run whose every
    /// merged batch was taken back once could not be resumed).
    fn drop_unreached(&mut self) {
        if let Store::Whole(sum) = &mut self.store {
            if !self.merged.contains(&true) {
                assert!(sum.as_ref().is_none_or(|s| s.values.iter().all(|&v| v == 0)), "unmerged values in the sum");
                *sum = None;
            }
            return;
        }
        let reached = (0..self.spans.len())
            .filter(|&b| self.merged[b])
            .map(|b| self.spans[b].0 + self.spans[b].1)
            .max()
            .unwrap_or(0)
            .max(self.first_held);
        if let Store::Slabs(slabs) = &mut self.store {
            let keep = reached - self.first_held;
            assert!(slabs.iter().skip(keep).all(|slab| slab.iter().all(|&v| v == 0)), "unreached frames hold values");
            slabs.truncate(keep);
        }
    }

    /// Takes the frames that became final since the last take, in frame order, and frees them.
    pub fn take_final_frames(&mut self) -> FinalFrames {
        self.take_final_frames_before(usize::MAX)
    }

    /// As [`RollingSum::take_final_frames`], but none from `limit` on (frames the caller may
    /// still take results back out of: `take_back`).
    pub fn take_final_frames_before(&mut self, limit: usize) -> FinalFrames {
        let first = self.first_held;
        let end = self.final_frames().min(limit.max(first));
        let frames = match &mut self.store {
            Store::Slabs(slabs) => {
                assert!(first + slabs.len() >= end, "frames {first}..{end} are final but not all held");
                Frames::Slabs(slabs.drain(..end.saturating_sub(first)).collect())
            }
            Store::Whole(sum) if end == self.frames && first < end => {
                Frames::Whole(sum.take().unwrap_or_else(|| Partial::zeroed(self.patches, self.frames)))
            }
            Store::Whole(_) => Frames::Slabs(Vec::new()),
        };
        let taken = FinalFrames { first, frames };
        self.first_held = taken.range().end;
        taken
    }

    /// What a checkpoint keeps: the held frames' accumulators, where they start, the counters.
    pub fn held(&self) -> Held {
        let (whole, values) = match &self.store {
            Store::Slabs(slabs) => (false, slabs.iter().flatten().copied().collect()),
            Store::Whole(sum) => (true, sum.as_ref().map_or_else(Vec::new, |s| s.values.clone())),
        };
        Held { first_held: self.first_held, frames: self.held_frames(), whole, stats: self.stats, values }
    }

    /// Streams the held values in storage order (as [`Held::values`]) without copying them.
    pub fn for_each_held_chunk(&self, mut write: impl FnMut(&[u64]) -> std::io::Result<()>) -> std::io::Result<()> {
        match &self.store {
            Store::Slabs(slabs) => slabs.iter().try_for_each(|slab| write(slab)),
            Store::Whole(sum) => sum.as_ref().map_or(Ok(()), |s| s.values.chunks(1 << 16).try_for_each(write)),
        }
    }

    /// The layout [`Held::whole`] of this sum.
    pub fn is_whole(&self) -> bool {
        matches!(self.store, Store::Whole(_))
    }

    /// The sum a checkpoint held, with the batches `done` merged into it. Refuses what this plan
    /// could not have produced (a checkpoint of another layout or span).
    pub fn restore(
        patches: usize,
        frames: usize,
        spans: Vec<(usize, usize)>,
        done: &[usize],
        held: Held,
    ) -> Result<RollingSum, String> {
        let mut sum = RollingSum::new(patches, frames, spans);
        if held.whole != sum.is_whole() {
            return Err("its sum has another layout than this plan's".into());
        }
        for &batch in done {
            if batch >= sum.spans.len() || std::mem::replace(&mut sum.merged[batch], true) {
                return Err(format!("done batch {batch} is out of range or repeated"));
            }
        }
        while sum.merged.get(sum.first_unmerged) == Some(&true) {
            sum.first_unmerged += 1;
        }
        let reached = done.iter().map(|&b| sum.spans[b].0 + sum.spans[b].1).max().unwrap_or(0).max(held.first_held);
        let expected_frames = match held.whole {
            true if done.is_empty() || held.first_held == frames => 0,
            true => frames,
            false => reached - held.first_held,
        };
        // A batch not done whose first frames were written but not its last was taken back after
        // them (`take_back_frames`): merged again, it adds its held frames alone. One not done
        // whose every frame was written makes the check below refuse.
        for batch in 0..sum.spans.len() {
            let (first, count) = sum.spans[batch];
            sum.partly_written[batch] =
                !sum.merged[batch] && first < held.first_held && first + count > held.first_held;
        }
        let unwritten = (0..sum.spans.len()).find(|&b| !sum.merged[b] && !sum.partly_written[b]);
        let final_frames = unwritten.map_or(frames, |b| sum.spans[b].0);
        if held.first_held > final_frames || held.frames != expected_frames {
            return Err(format!(
                "it holds frames {}..{}, but its done batches make frames before {} final and reach frame {reached}",
                held.first_held,
                held.first_held + held.frames,
                final_frames
            ));
        }
        if held.values.len() != held.frames * patches * 3 {
            return Err("its accumulators do not match their shape".into());
        }
        sum.first_held = held.first_held;
        sum.stats = held.stats;
        sum.store = if held.whole {
            let values = held.values;
            let partial = (!values.is_empty()).then(|| Partial {
                patches,
                frames,
                frame_offset: 0,
                values,
                stats: TraceStats::default(),
                overflowed: false,
            });
            Store::Whole(partial)
        } else {
            Store::Slabs(held.values.chunks(patches * 3).map(<[u64]>::to_vec).collect())
        };
        Ok(sum)
    }
}

/// Patches per block of [`for_each_block`]: a block's runs over a span of a hundred frames
/// (32 x 100 x 24 bytes) stay in L2 while each frame's slab takes its part.
const BLOCK: usize = 32;

/// Calls `visit(patches, f, runs)` for blocks of [`BLOCK`] patches of the patch-major `partial`
/// and each of its first `frames` frames `f`: `runs` yields, per patch of the block, its three
/// values of frame `f`. So a frame-major store is walked slab by slab within a block (sequential
/// writes, reads from cache): measured faster than patch by patch once spans reach tens of frames.
fn for_each_block<'a>(
    partial: &'a Partial,
    frames: usize,
    mut visit: impl FnMut(std::ops::Range<usize>, usize, &mut dyn Iterator<Item = &'a [u64]>),
) {
    let width = partial.frames * 3;
    for first in (0..partial.patches).step_by(BLOCK) {
        let patches = first..(first + BLOCK).min(partial.patches);
        for f in 0..frames {
            let block = &partial.values[patches.start * width..patches.end * width];
            let mut runs = block.chunks_exact(width).map(|run| &run[f * 3..f * 3 + 3]);
            visit(patches.clone(), f, &mut runs);
        }
    }
}

/// Adds (or, with `u64::overflowing_sub`, takes away) `partial` (patch-major) into the
/// frame-major `slabs`, from its frame `skip` on (those before were written), that frame at
/// `slabs[at]` ([`for_each_block`]), for `(at, skip)`. Returns whether any operation carried
/// out (or borrowed).
fn scatter(
    slabs: &mut VecDeque<Vec<u64>>,
    (at, skip): (usize, usize),
    partial: &Partial,
    op: impl Fn(u64, u64) -> (u64, bool),
) -> bool {
    let frames = partial.frames;
    let (front, back) = slabs.as_mut_slices();
    let mut span: Vec<&mut Vec<u64>> = front.iter_mut().chain(back.iter_mut()).skip(at).take(frames - skip).collect();
    assert_eq!(span.len(), frames - skip, "the slabs of the span are held");
    let mut carried = false;
    for_each_block(partial, frames, |patches, f, runs| {
        if f < skip {
            return;
        }
        let mine = &mut span[f - skip][patches.start * 3..patches.end * 3];
        for (slot, theirs) in mine.chunks_exact_mut(3).zip(runs) {
            for (a, &b) in slot.iter_mut().zip(theirs) {
                let (value, carry) = op(*a, b);
                *a = value;
                carried |= carry;
            }
        }
    });
    carried
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::{RngCore, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// A plan of `batches` batches over `frames` frames, each reaching `reach` frames either side
    /// of `per_batch` positions, and a random partial per batch.
    fn plan(frames: usize, per_batch: usize, reach: usize, patches: usize) -> (Vec<(usize, usize)>, Vec<Partial>) {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(frames as u64 * 31 + reach as u64);
        let spans: Vec<(usize, usize)> = (0..frames.div_ceil(per_batch))
            .map(|b| {
                let (lo, hi) = (b * per_batch, ((b + 1) * per_batch).min(frames) - 1);
                let (lo, hi) = (lo.saturating_sub(reach), (hi + reach).min(frames - 1));
                (lo, hi + 1 - lo)
            })
            .collect();
        let partials = spans
            .iter()
            .map(|&(first, count)| {
                let mut p = Partial::zeroed_span(patches, first, count);
                p.values.iter_mut().for_each(|v| *v = rng.next_u64() >> 8);
                p.stats.paths = 1;
                p
            })
            .collect();
        (spans, partials)
    }

    /// The whole sum of the same partials, patch-major, and frame `k` of it as a slab.
    fn whole(patches: usize, frames: usize, partials: &[Partial]) -> Partial {
        let mut sum = Partial::zeroed(patches, frames);
        partials.iter().for_each(|p| sum.merge(p));
        sum
    }

    fn frame_of(sum: &Partial, k: usize) -> Vec<u64> {
        (0..sum.patches).flat_map(|i| (0..3).map(move |c| sum.values[(i * sum.frames + k) * 3 + c])).collect()
    }

    /// In any merge order, frames come out in order, each once, as soon as every batch reaching
    /// them is merged, equal to the whole sum's; the sum holds no more than the frames from the
    /// first not final to the last merged batch's end.
    #[test]
    fn frames_leave_in_order_once_final_and_equal_the_whole_sum() {
        for (frames, per_batch, reach) in [(40, 3, 2), (17, 1, 0), (25, 4, 4), (9, 2, 8), (12, 12, 0)] {
            let patches = 5;
            let (spans, partials) = plan(frames, per_batch, reach, patches);
            let expected = whole(patches, frames, &partials);
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(frames as u64);
            let mut order: Vec<usize> = (0..spans.len()).collect();
            for i in (1..order.len()).rev() {
                order.swap(i, rng.next_u32() as usize % (i + 1));
            }
            let mut sum = RollingSum::new(patches, frames, spans.clone());
            let mut next = 0;
            for &b in &order {
                sum.merge(b, partials[b].clone());
                let taken = sum.take_final_frames();
                assert_eq!(taken.range().start, next, "frames leave in order");
                for k in taken.range() {
                    let got = match taken.whole() {
                        Some(w) => frame_of(w, k),
                        None => taken.slab(k).unwrap().to_vec(),
                    };
                    assert_eq!(got, frame_of(&expected, k), "frame {k}");
                    assert!(spans.iter().zip(&sum.merged).all(|(&(f, c), &m)| m || !(f..f + c).contains(&k)));
                }
                next = taken.range().end;
                assert_eq!(next, sum.final_frames(), "every final frame is taken");
                let reached = order.iter().take_while(|&&x| x != b).chain([&b]).map(|&x| spans[x].0 + spans[x].1);
                assert!(sum.is_whole() || sum.held_frames() <= reached.max().unwrap().saturating_sub(next));
            }
            assert_eq!(next, frames);
            assert!(sum.is_complete() && !sum.overflowed());
            assert_eq!(sum.stats().paths, spans.len() as u64);
        }
    }

    /// A checkpoint's held part restores to a sum that finishes with the same frames.
    #[test]
    fn a_restored_sum_finishes_like_the_original() {
        let (frames, patches) = (30, 4);
        let (spans, partials) = plan(frames, 2, 3, patches);
        let expected = whole(patches, frames, &partials);
        let mut sum = RollingSum::new(patches, frames, spans.clone());
        let done = [0, 1, 2, 3, 5, 6];
        for &b in &done {
            sum.merge(b, partials[b].clone());
        }
        let first = sum.take_final_frames();
        assert!(!first.is_empty());
        let held = sum.held();
        let mut streamed = Vec::new();
        sum.for_each_held_chunk(|c| Ok(streamed.extend_from_slice(c))).unwrap();
        assert_eq!(streamed, held.values);
        let mut back = RollingSum::restore(patches, frames, spans.clone(), &done, held.clone()).unwrap();
        assert!(RollingSum::restore(patches, frames, spans.clone(), &done[..3], held.clone()).is_err());
        let short = Held { frames: held.frames - 1, ..held };
        assert!(RollingSum::restore(patches, frames, spans.clone(), &done, short).is_err());
        let mut next = first.range().end;
        for b in (0..spans.len()).filter(|b| !done.contains(b)) {
            back.merge(b, partials[b].clone());
            let taken = back.take_final_frames();
            assert_eq!(taken.range().start, next);
            for k in taken.range() {
                assert_eq!(taken.slab(k).unwrap(), frame_of(&expected, k), "frame {k}");
            }
            next = taken.range().end;
        }
        assert_eq!(next, frames);
    }

    /// Where a batch reaches every frame, the first full result becomes the sum and the whole of
    /// it leaves at the end; a result that would overflow leaves either layout exactly as it was
    /// (slabs made for it dropped) and is not counted, and the batch can be merged afterwards.
    #[test]
    fn full_spans_keep_one_sum_and_an_overflow_leaves_the_sum_as_it_was() {
        let (spans, partials) = plan(6, 2, 6, 3);
        let mut sum = RollingSum::new(3, 6, spans.clone());
        assert!(sum.is_whole());
        let mut huge = partials[0].clone();
        huge.values[4] = u64::MAX;
        assert!(sum.try_merge(0, &huge) && sum.held().frames == 6);
        let mut sum = RollingSum::new(3, 6, spans.clone());
        sum.merge(0, partials[0].clone());
        assert!(sum.take_final_frames().is_empty());
        let before = sum.held();
        assert!(!sum.try_merge(1, &huge));
        assert_eq!(sum.held(), before, "an overflowing merge is undone");
        assert!(sum.try_merge(1, &partials[1]));
        sum.merge(2, partials[2].clone());
        let taken = sum.take_final_frames();
        assert_eq!(taken.whole().unwrap().values, whole(3, 6, &partials).values);

        let (spans, partials) = plan(10, 2, 1, 3);
        let mut sum = RollingSum::new(3, 10, spans);
        sum.merge(1, partials[1].clone());
        let before = sum.held();
        let mut huge = partials[2].clone();
        huge.values[0] = u64::MAX; // frame 3, which batch 1 reaches too
        assert!(!sum.try_merge(2, &huge));
        assert_eq!(sum.held(), before, "the sum and its slabs are as they were");
        assert!(sum.try_merge(2, &partials[2]) && sum.try_merge(0, &partials[0]));
        assert_eq!(sum.take_final_frames().range(), 0..5);
        assert_eq!(sum.stats().paths, 3);
    }

    /// A whole sum whose every merged batch is taken back holds nothing, as a fresh one: its
    /// held part restores with no batch done (a checkpoint of it once could not be resumed).
    #[test]
    fn a_whole_sum_with_everything_taken_back_holds_nothing() {
        let (spans, partials) = plan(6, 2, 6, 3);
        let mut sum = RollingSum::new(3, 6, spans.clone());
        sum.merge(0, partials[0].clone());
        sum.merge(1, partials[1].clone());
        let both = [&partials[0], &partials[1]];
        let frames = (0..6).map(|f| shard_frame(&both, 3, f)).collect();
        let mut stats = partials[0].stats;
        stats.add(&partials[1].stats);
        sum.take_back_frames(&[0, 1], 0, &frames, &stats);
        assert_eq!(sum.held(), RollingSum::new(3, 6, spans.clone()).held());
        assert!(RollingSum::restore(3, 6, spans, &[], sum.held()).is_ok());
    }

    fn slabs_of(taken: &FinalFrames) -> Vec<Vec<u64>> {
        taken.range().map(|k| taken.slab(k).expect("frame-major").to_vec()).collect()
    }

    /// The sum at frame `frame` of the parts of `partials` reaching it, as a slab (a ledger
    /// shard's frame).
    fn shard_frame(partials: &[&Partial], patches: usize, frame: usize) -> Vec<u64> {
        let mut slab = vec![0u64; patches * 3];
        for p in partials.iter().filter(|p| (p.frame_offset..p.frame_offset + p.frames).contains(&frame)) {
            for (at, v) in slab.iter_mut().enumerate() {
                *v += p.values[((at / 3) * p.frames + frame - p.frame_offset) * 3 + at % 3];
            }
        }
        slab
    }

    /// A catch taking back a shard's held frames where final results and revocable ones share
    /// frames: the final ones' written frames stay, their held part and the revocable ones leave
    /// exactly, and merged again (the final ones adding their held part alone) every frame comes
    /// out as the whole sum's; a checkpoint taken in between resumes to the same frames.
    #[test]
    fn frames_taken_back_over_written_results_come_back_exact() {
        let (patches, frames) = (5, 12);
        let (spans, partials) = plan(frames, 1, 2, patches);
        let reference = whole(patches, frames, &partials);
        let mut sum = RollingSum::new(patches, frames, spans.clone());
        for b in (0..=6).chain([8, 9]) {
            assert!(sum.try_merge(b, &partials[b]));
        }
        let mut written = slabs_of(&sum.take_final_frames());
        assert_eq!(sum.first_held(), 5, "batch 7 (frames 5..9) is not merged");
        let shard = [5usize, 6, 8, 9];
        let members: Vec<&Partial> = shard.iter().map(|&b| &partials[b]).collect();
        let slabs: VecDeque<Vec<u64>> = (5..12).map(|f| shard_frame(&members, patches, f)).collect();
        let mut stats = TraceStats::default();
        members.iter().for_each(|p| stats.add(&p.stats));
        sum.take_back_frames(&shard, 5, &slabs, &stats);
        let others: Vec<&Partial> = (0..5).map(|b| &partials[b]).collect();
        for f in 5..7 {
            assert_eq!(sum.held_value(0, f, 1), Some(shard_frame(&others, patches, f)[1]), "frame {f}");
        }
        assert_eq!(sum.held_frames(), 2, "no merged batch reaches past frame 6 now");
        assert_eq!(sum.final_frames(), 3, "batch 5 (frames 3..7) is pending again");
        let held = sum.held();
        let done: Vec<usize> = (0..5).collect();
        let mut resumed = RollingSum::restore(patches, frames, spans, &done, held).expect("a partly written batch");
        for sum in [&mut sum, &mut resumed] {
            for b in 5..frames {
                assert!(sum.try_merge(b, &partials[b]));
            }
        }
        assert_eq!(sum.held().values, resumed.held().values);
        written.extend(slabs_of(&sum.take_final_frames()));
        assert_eq!(written.len(), frames);
        for (k, slab) in written.iter().enumerate() {
            assert_eq!(slab, &frame_of(&reference, k), "frame {k}");
        }
    }

    /// The same frame by frame over a whole (full-reuse) sum.
    #[test]
    fn frames_taken_back_from_a_whole_sum_leave_the_others() {
        let (patches, frames) = (4, 6);
        let (spans, partials) = plan(frames, 2, frames, patches);
        let mut sum = RollingSum::new(patches, frames, spans);
        assert!(sum.is_whole());
        partials.iter().enumerate().for_each(|(b, p)| assert!(sum.try_merge(b, p)));
        let slabs: VecDeque<Vec<u64>> = (0..frames).map(|f| shard_frame(&[&partials[1]], patches, f)).collect();
        sum.take_back_frames(&[1], 0, &slabs, &partials[1].stats);
        let kept = whole(patches, frames, &[partials[0].clone(), partials[2].clone()]);
        assert_eq!(sum.held().values, kept.values);
    }
}
