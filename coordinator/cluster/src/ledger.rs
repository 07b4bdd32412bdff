//! The results that may still be taken back, per worker identity: so that an identity caught
//! returning a wrong result (`Scheduler::settle`) has every result of it whose frames are all
//! still held taken back out of the rolling sum exactly (integer subtraction), and its batches
//! traced again by others.
//!
//! A result stays revocable only while none of its frames were written: once the sum's first
//! held frame passes its span's first frame, it is final and leaves the ledger
//! ([`Ledger::forget_before`]). The scheduler keeps a batch's frames held while its audit is
//! open (`Scheduler::frames_final`), so a result found wrong by its audit is always revocable.
//!
//! Memory: per identity, one subtotal per span of its revocable results (results of one span
//! share a subtotal: a full-reuse job keeps one array of the sum's size per identity; with a
//! reuse window, batches' spans overlap and each distinct span is a subtotal of its own), so at
//! most `budget::ledger_subtotals` subtotals of each held frame.

use super::audit::IdentityIndex;
use super::scheduler::{BatchId, Digest, RESUMED};
use relight_engine::Partial;
use std::collections::{BTreeMap, BTreeSet};

/// One identity's revocable results of one span: their sum and which batches they were.
pub struct Subtotal {
    pub partial: Partial,
    pub batches: Vec<(BatchId, Digest)>,
}

/// A span `(first frame, frames)`.
type Span = (usize, usize);

#[derive(Default)]
pub struct Ledger {
    subtotals: BTreeMap<(IdentityIndex, Span), Subtotal>,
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

    /// Records `result` (already merged into the sum) under `identity`.
    pub fn record(&mut self, identity: IdentityIndex, batch: BatchId, digest: Digest, result: &Partial) {
        if identity == RESUMED {
            return;
        }
        let span = (result.frame_offset, result.frames);
        let subtotal = self.subtotals.entry((identity, span)).or_insert_with(|| Subtotal {
            partial: Partial::zeroed_span(result.patches, span.0, span.1),
            batches: Vec::new(),
        });
        // Never overflows: each value is at most the sum's, which did not overflow.
        subtotal.partial.merge(result);
        subtotal.batches.push((batch, digest));
    }

    /// Forgets the results whose first frame is before `frame` (written: they are final).
    pub fn forget_before(&mut self, frame: usize) {
        self.subtotals.retain(|(_, span), _| span.0 >= frame);
    }

    /// Forgets `identity`'s results from now on and hands back its revocable subtotals.
    pub fn take(&mut self, identity: IdentityIndex) -> Vec<Subtotal> {
        self.caught.insert(identity);
        let spans: Vec<_> = self.subtotals.keys().filter(|(i, _)| *i == identity).copied().collect();
        spans.into_iter().filter_map(|key| self.subtotals.remove(&key)).collect()
    }

    /// Every subtotal, in (identity, span) order: what a checkpoint keeps.
    pub fn entries(&self) -> Vec<(IdentityIndex, &Partial)> {
        self.subtotals.iter().map(|((identity, _), s)| (*identity, &s.partial)).collect()
    }

    /// The ledger a checkpoint kept: `subtotals` (identity, their sum, their batches; checked by
    /// `resume.rs`) and the identities caught.
    pub fn restore(
        subtotals: Vec<(IdentityIndex, Subtotal)>,
        caught: impl IntoIterator<Item = IdentityIndex>,
    ) -> Ledger {
        let subtotals = subtotals
            .into_iter()
            .map(|(identity, s)| ((identity, (s.partial.frame_offset, s.partial.frames)), s))
            .collect();
        Ledger { subtotals, caught: caught.into_iter().collect() }
    }

    /// Bytes held by the subtotals.
    pub fn bytes(&self) -> usize {
        self.subtotals.values().map(|s| s.partial.values.len() * 8).sum()
    }
}
