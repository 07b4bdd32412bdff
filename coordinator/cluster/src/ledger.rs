//! The results not yet final, per worker identity: so that an identity caught returning a wrong
//! result (`Scheduler::settle`) can have every result it merged taken back out of the sum
//! exactly (integer subtraction), and its batches traced again by others.
//!
//! Memory: one accumulator array of the sum's size per identity that merged a result (kept
//! until the job ends; with streamed frames, until its frames are final). Time: each merge adds
//! its result twice (to the sum and to its identity's subtotal).

use super::audit::IdentityIndex;
use super::scheduler::{BatchId, Digest, RESUMED};
use relight_engine::Partial;
use std::collections::{BTreeMap, BTreeSet};

/// One identity's merged results: their sum and which batches (with digests) they were.
struct Subtotal {
    partial: Partial,
    batches: Vec<(BatchId, Digest)>,
}

pub struct Ledger {
    /// The sum's frames: a subtotal spans all of them (results of any span merge into it).
    frames: usize,
    subtotals: BTreeMap<IdentityIndex, Subtotal>,
    /// Identities taken out: nothing of theirs is merged again (a verdict given before they
    /// were caught may reach the sum after).
    caught: BTreeSet<IdentityIndex>,
}

impl Ledger {
    pub fn new(frames: usize) -> Ledger {
        Ledger { frames, subtotals: BTreeMap::new(), caught: BTreeSet::new() }
    }

    pub fn is_caught(&self, identity: IdentityIndex) -> bool {
        self.caught.contains(&identity)
    }

    /// Records `result` (already merged into the sum) under `identity`.
    pub fn record(&mut self, identity: IdentityIndex, batch: BatchId, digest: Digest, result: &Partial) {
        if identity == RESUMED {
            return;
        }
        let frames = self.frames;
        let subtotal = self
            .subtotals
            .entry(identity)
            .or_insert_with(|| Subtotal { partial: Partial::zeroed(result.patches, frames), batches: Vec::new() });
        // Never overflows: each value is at most the sum's, which did not overflow.
        subtotal.partial.merge(result);
        subtotal.batches.push((batch, digest));
    }

    /// Forgets `identity`'s results from now on and hands back their sum and batches.
    pub fn take(&mut self, identity: IdentityIndex) -> Option<(Partial, Vec<(BatchId, Digest)>)> {
        self.caught.insert(identity);
        self.subtotals.remove(&identity).map(|s| (s.partial, s.batches))
    }

    /// Bytes held by the subtotals.
    pub fn bytes(&self) -> usize {
        self.subtotals.values().map(|s| s.partial.values.len() * 8).sum()
    }
}
