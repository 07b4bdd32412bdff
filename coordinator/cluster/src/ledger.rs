//! The results that may still be taken back, by ledger shard: so that an identity caught
//! returning a wrong result (`Scheduler::settle`) has every result of its shard whose frames are
//! all still held taken back out of the rolling sum exactly (integer subtraction), and those
//! batches traced again by others.
//!
//! Shards: identity `i` (1, 2, ...: the scheduler's index of its key, kept in the checkpoint, so
//! the assignment survives a resume) belongs to shard `(i - 1) mod SHARDS` for the whole job
//! ([`shard_of`]). With at most [`SHARDS`] identities each has a shard of its own (per-identity
//! take-back); with more, a catch takes back the revocable results of every identity of the
//! caught one's shard, honest ones included: those are traced again (about 1/`SHARDS` of the
//! revocable work, only when a key is caught), and their identities stay trusted and keep merging.
//!
//! A result stays revocable only while none of its frames were written: once the sum's first
//! held frame passes its span's first frame, it is final and leaves the ledger
//! ([`Ledger::forget_before`]). The scheduler keeps a batch's frames held while its audit is
//! open (`Scheduler::frames_final`), so a result found wrong by its audit is always revocable.
//!
//! Memory: per shard, one subtotal per span of its revocable results (results of one span share
//! a subtotal: a full-reuse job keeps one array of the sum's size per shard, at most [`SHARDS`]
//! whatever the number of identities; with a reuse window, batches' spans overlap and each
//! distinct span is a subtotal of its own), so at most `budget::ledger_subtotals` subtotals of
//! each held frame.

use super::audit::IdentityIndex;
use super::scheduler::{BatchId, Digest, RESUMED};
use relight_engine::Partial;
use std::collections::{BTreeMap, BTreeSet};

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

/// One shard's revocable results of one span: their sum and which batches (and authors) they were.
pub struct Subtotal {
    pub partial: Partial,
    pub batches: Vec<(BatchId, Digest, IdentityIndex)>,
}

/// A span `(first frame, frames)`.
type Span = (usize, usize);

#[derive(Default)]
pub struct Ledger {
    subtotals: BTreeMap<(Shard, Span), Subtotal>,
    /// Identities taken out: nothing of theirs is merged again (a verdict given before they
    /// were caught may reach the sum after).
    caught: BTreeSet<IdentityIndex>,
}

impl Ledger {
    pub fn new() -> Ledger {
        Ledger::default()
    }

    pub fn is_caught(&self, identity: IdentityIndex) -> bool {
        self.caught.contains(&identity)
    }

    /// Records `result` (already merged into the sum) under `identity`'s shard.
    pub fn record(&mut self, identity: IdentityIndex, batch: BatchId, digest: Digest, result: &Partial) {
        if identity == RESUMED {
            return;
        }
        let span = (result.frame_offset, result.frames);
        let subtotal = self.subtotals.entry((shard_of(identity), span)).or_insert_with(|| Subtotal {
            partial: Partial::zeroed_span(result.patches, span.0, span.1),
            batches: Vec::new(),
        });
        // Never overflows: each value is at most the sum's, which did not overflow.
        subtotal.partial.merge(result);
        subtotal.batches.push((batch, digest, identity));
    }

    /// Forgets the results whose first frame is before `frame` (written: they are final).
    pub fn forget_before(&mut self, frame: usize) {
        self.subtotals.retain(|(_, span), _| span.0 >= frame);
    }

    /// Forgets `identity`'s results from now on and hands back its shard's revocable subtotals
    /// (other identities' results in them included).
    pub fn take(&mut self, identity: IdentityIndex) -> Vec<Subtotal> {
        self.caught.insert(identity);
        let shard = shard_of(identity);
        let spans: Vec<_> = self.subtotals.keys().filter(|(s, _)| *s == shard).copied().collect();
        spans.into_iter().filter_map(|key| self.subtotals.remove(&key)).collect()
    }

    /// Every subtotal, in (shard, span) order: what a checkpoint keeps.
    pub fn entries(&self) -> Vec<(Shard, &Partial)> {
        self.subtotals.iter().map(|((shard, _), s)| (*shard, &s.partial)).collect()
    }

    /// The ledger a checkpoint kept: `subtotals` (shard, their sum, their batches; checked by
    /// `rebuild.rs`) and the identities caught.
    pub fn restore(subtotals: Vec<(Shard, Subtotal)>, caught: impl IntoIterator<Item = IdentityIndex>) -> Ledger {
        let subtotals = subtotals
            .into_iter()
            .map(|(shard, s)| {
                assert!((shard as usize) < SHARDS, "shard {shard} of {SHARDS}");
                ((shard, (s.partial.frame_offset, s.partial.frames)), s)
            })
            .collect();
        Ledger { subtotals, caught: caught.into_iter().collect() }
    }

    /// Bytes held by the subtotals.
    pub fn bytes(&self) -> usize {
        self.subtotals.values().map(|s| s.partial.values.len() * 8).sum()
    }

    /// How many subtotals there are (at most [`SHARDS`] per distinct span).
    pub fn len(&self) -> usize {
        self.subtotals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.subtotals.is_empty()
    }
}
