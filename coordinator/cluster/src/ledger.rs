//! The results that may still be taken back, by ledger shard: so that an identity caught
//! returning a wrong result (`Scheduler::settle`) has its shard's results taken back out of the
//! held frames of the rolling sum exactly (integer subtraction), and those batches traced again
//! by others.
//!
//! Shards: identity `i` (1, 2, ...: the scheduler's index of its key, kept in the checkpoint, so
//! the assignment survives a resume) belongs to shard `(i - 1) mod SHARDS` for the whole job
//! ([`shard_of`]). With at most [`SHARDS`] identities each has a shard of its own (per-identity
//! take-back); with more, a catch takes back the results of every identity of the caught one's
//! shard, honest ones included: those are traced again (about 1/`SHARDS` of the revocable work,
//! only when a key is caught), and their identities stay trusted and keep merging.
//!
//! Frame by frame: a shard keeps, per held frame its results reach, their sum there (`rows x 3`,
//! as the rolling sum's slabs), and the list of those batches with their spans. A merge adds into
//! the shard's frames (a frame is allocated once, when the first result reaches it). Written
//! frames leave the shard (`Ledger::forget_before`); a batch leaves once all its frames are
//! written. A batch whose first frames were written but not its last stays with its held part: a
//! catch takes that part back too (`RollingSum::take_back_frames`) and the batch is traced
//! again, its written frames keeping their first result (final) and the new result adding its
//! held frames alone. So no written frame is ever taken back, and a shard's frames hold exactly
//! the held parts of its listed batches. The scheduler keeps a batch's frames held while its audit
//! is open (`Scheduler::frames_final`), so a result found wrong by its audit is taken back whole.
//!
//! Memory: per shard at most the held frames, so at most [`SHARDS`] x the held frames whatever
//! the number of results or identities (full reuse: one array of the sum's size per shard).

use super::audit::IdentityIndex;
use super::scheduler::{BatchId, Digest, RESUMED};
use super::trust::LedgerEntry;
use relight_engine::{Partial, TraceStats};
use std::collections::{BTreeSet, VecDeque};

/// Ledger shards (`relight_engine::budget::LEDGER_SHARDS`, which the memory check plans for).
pub const SHARDS: usize = relight_engine::budget::LEDGER_SHARDS;

/// A ledger shard's index, `0 .. SHARDS`.
pub type Shard = u32;

/// The shard of `identity` (not [`RESUMED`], whose results are never revocable): consecutive
/// identities go to consecutive shards, so the first [`SHARDS`] keys each have one alone.
pub fn shard_of(identity: IdentityIndex) -> Shard {
    assert_ne!(identity, RESUMED, "results of resumed batches are final");
    (identity - 1) % SHARDS as Shard
}

/// A batch in a shard.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Listed {
    pub batch: BatchId,
    pub digest: Digest,
    pub author: IdentityIndex,
    /// `(first frame, frames)`.
    pub span: (usize, usize),
    /// Its result's counters (taken back with it).
    pub stats: TraceStats,
}

impl Listed {
    fn end(&self) -> usize {
        self.span.0 + self.span.1
    }
}

/// One shard's results over the held frames they reach.
#[derive(Default)]
pub struct ShardFrames {
    /// The frame of `frames[0]`.
    pub first: usize,
    /// Per frame from `first` on, the sum there of the held parts of `batches`' results.
    pub frames: VecDeque<Vec<u64>>,
    pub batches: Vec<Listed>,
}

impl ShardFrames {
    /// Adds `result`'s frames from `first_held` on (those before were written).
    fn add(&mut self, result: &Partial, first_held: usize) {
        let (start, end) = (result.frame_offset.max(first_held), result.frame_offset + result.frames);
        assert!(start < end, "a result reaching no held frame is final");
        let slab = result.patches * 3;
        if self.frames.is_empty() {
            self.first = start;
        }
        while self.first > start {
            self.frames.push_front(vec![0; slab]);
            self.first -= 1;
        }
        while self.first + self.frames.len() < end {
            self.frames.push_back(vec![0; slab]);
        }
        // Row by row (the result is patch-major): one sequential read, a write stream per frame.
        let width = result.frames * 3;
        let skip = (start - result.frame_offset) * 3;
        let mut slabs: Vec<&mut Vec<u64>> = self.frames.range_mut(start - self.first..end - self.first).collect();
        for (row, run) in result.values.chunks_exact(width).enumerate() {
            for (slab, values) in slabs.iter_mut().zip(run[skip..].chunks_exact(3)) {
                // Never overflows: each value is at most the sum's, which did not overflow.
                slab[row * 3..row * 3 + 3].iter_mut().zip(values).for_each(|(a, b)| *a += b);
            }
        }
    }

    /// The counters of its batches' results.
    pub fn stats(&self) -> TraceStats {
        let mut stats = TraceStats::default();
        self.batches.iter().for_each(|b| stats.add(&b.stats));
        stats
    }

    /// The shard's frames as one patch-major partial over them (what a checkpoint keeps).
    fn to_partial(&self, patches: usize) -> Partial {
        let mut partial = Partial::zeroed_span(patches, self.first, self.frames.len());
        for (f, slab) in self.frames.iter().enumerate() {
            for (row, values) in slab.chunks_exact(3).enumerate() {
                let at = (row * partial.frames + f) * 3;
                partial.values[at..at + 3].copy_from_slice(values);
            }
        }
        partial.stats = self.stats();
        partial
    }

    fn from_partial(partial: &Partial, batches: Vec<Listed>) -> ShardFrames {
        let frames = (0..partial.frames)
            .map(|f| {
                let rows = partial.values.chunks_exact(partial.frames * 3);
                rows.flat_map(|run| run[f * 3..f * 3 + 3].iter().copied()).collect()
            })
            .collect();
        ShardFrames { first: partial.frame_offset, frames, batches }
    }
}

#[derive(Default)]
pub struct Ledger {
    shards: Vec<ShardFrames>,
    /// Identities taken out: nothing of theirs is merged again (a verdict given before they
    /// were caught may reach the sum after).
    caught: BTreeSet<IdentityIndex>,
    /// Rows of the results (for the checkpoint's partials).
    patches: usize,
}

impl Ledger {
    pub fn new() -> Ledger {
        Ledger { shards: (0..SHARDS).map(|_| ShardFrames::default()).collect(), ..Ledger::default() }
    }

    pub fn is_caught(&self, identity: IdentityIndex) -> bool {
        self.caught.contains(&identity)
    }

    /// Records `result` (already merged into the sum, whose first held frame is `first_held`)
    /// under `identity`'s shard.
    pub fn record(
        &mut self,
        identity: IdentityIndex,
        batch: BatchId,
        digest: Digest,
        result: &Partial,
        first_held: usize,
    ) {
        if identity == RESUMED {
            return;
        }
        self.patches = result.patches;
        let shard = &mut self.shards[shard_of(identity) as usize];
        shard.add(result, first_held);
        let span = (result.frame_offset, result.frames);
        shard.batches.push(Listed { batch, digest, author: identity, span, stats: result.stats });
    }

    /// Forgets the frames before `frame` (written), the batches all of whose frames are, and the
    /// frames before the first one a remaining batch reaches (no result is in those): a shard's
    /// frames run from its batches' first held frame to their last (`rebuild.rs` checks that).
    pub fn forget_before(&mut self, frame: usize) {
        for shard in &mut self.shards {
            shard.batches.retain(|b| b.end() > frame);
            let from = shard.batches.iter().map(|b| b.span.0.max(frame)).min().unwrap_or(usize::MAX);
            while !shard.frames.is_empty() && shard.first < from {
                let unreached = shard.first >= frame;
                let slab = shard.frames.pop_front().expect("not empty");
                assert!(!unreached || slab.iter().all(|&v| v == 0), "a held frame no batch reaches holds values");
                shard.first += 1;
            }
        }
    }

    /// The batches in `identity`'s shard now (what [`Ledger::take`] would hand back).
    pub fn shard_batches(&self, identity: IdentityIndex) -> &[Listed] {
        &self.shards[shard_of(identity) as usize].batches
    }

    /// Forgets `identity`'s results from now on and hands back its shard (other identities'
    /// results in it included), which is empty after.
    pub fn take(&mut self, identity: IdentityIndex) -> ShardFrames {
        self.caught.insert(identity);
        std::mem::take(&mut self.shards[shard_of(identity) as usize])
    }

    /// Every shard holding frames, in shard order, as a partial over its frames with its
    /// batches' ids and counters: what a checkpoint keeps.
    pub fn entries(&self) -> Vec<LedgerEntry> {
        let held = self.shards.iter().enumerate().filter(|(_, s)| !s.batches.is_empty());
        held.map(|(i, s)| LedgerEntry {
            shard: i as Shard,
            partial: s.to_partial(self.patches),
            batches: s.batches.iter().map(|b| (b.batch, b.stats)).collect(),
        })
        .collect()
    }

    /// The ledger a checkpoint kept: per shard holding frames, its frames (checked by
    /// `rebuild.rs`) and batches, and the identities caught.
    pub fn restore(shards: Vec<(LedgerEntry, Vec<Listed>)>, caught: impl IntoIterator<Item = IdentityIndex>) -> Ledger {
        let mut ledger = Ledger { caught: caught.into_iter().collect(), ..Ledger::new() };
        for (entry, batches) in shards {
            assert!((entry.shard as usize) < SHARDS, "shard {} of {SHARDS}", entry.shard);
            ledger.patches = entry.partial.patches;
            ledger.shards[entry.shard as usize] = ShardFrames::from_partial(&entry.partial, batches);
        }
        ledger
    }

    /// Bytes held by the shards' frames.
    pub fn bytes(&self) -> usize {
        self.shards.iter().flat_map(|s| &s.frames).map(|slab| slab.len() * 8).sum()
    }

    /// Frames held by all shards together (at most [`SHARDS`] x the sum's held frames).
    pub fn frames(&self) -> usize {
        self.shards.iter().map(|s| s.frames.len()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.shards.iter().all(|s| s.batches.is_empty())
    }
}
