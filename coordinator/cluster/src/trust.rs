//! What a checkpoint keeps of the verification (docs/reliability.md, "Verified results"), so that
//! a run resumed after a coordinator kill gives the guarantees of one never interrupted: every
//! identity (its key, and why it was caught), each done batch's author and path range, the open
//! audits (with a dispute's claims), the audit counters, and the ledger's shards (each
//! shard's results over the held frames they reach, and its batches: `ledger.rs`), from which a caught
//! identity's shard's results are taken back exactly. Plain data: the scheduler snapshots and restores its part
//! (`Scheduler::trust`, `Scheduler::restore_trusted`), the sum its ledger; `checkpoint.rs`
//! encodes it, `resume.rs` checks it is possible.

use super::audit::IdentityIndex;
use super::ledger::Shard;
use super::scheduler::{BatchId, Digest, WorkerKey};
use relight_engine::{Partial, TraceStats};
use std::ops::Range;

/// Most identities a run knows (`Scheduler::register_keyed` refuses new keys beyond): a
/// checkpoint lists them all.
pub const MAX_IDENTITIES: usize = 1 << 16;
/// Most bytes of the reason an identity was caught (the scheduler's own sentence, ~90 bytes).
pub const MAX_REASON_BYTES: usize = 1024;
/// Most differing results an open audit keeps (`Audits::dispute`): one per identity and digest.
pub const MAX_CLAIMS: usize = 64;

/// A merged batch: which paths, the digest of its result and who returned it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DoneBatch {
    pub id: BatchId,
    /// Its path ids (the plan's batch `id`; written so that a checkpoint describes its batches
    /// whatever the plan's sizes, and checked against the resuming run's plan).
    pub paths: (u64, u64),
    pub digest: Digest,
    pub author: IdentityIndex,
}

impl DoneBatch {
    pub fn range(&self) -> Range<u64> {
        self.paths.0..self.paths.1
    }
}

/// One identity of the run: its key, and why it was caught (it stays blocklisted).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SavedIdentity {
    pub key: WorkerKey,
    pub caught: Option<String>,
}

/// An open audit of a done batch: whether different bits came (the coordinator must trace it)
/// and the identities that sent them, with their digests.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SavedAudit {
    pub batch: BatchId,
    pub disputed: bool,
    pub claims: Vec<(IdentityIndex, Digest)>,
}

/// The verification's counters (run.json's `cluster.verification`, and the audit budget spent).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Audits opened by probation or sampling: what the budget bounds.
    pub chosen: u64,
    pub opened_total: u64,
    pub confirmed_by_workers: u64,
    pub traced_by_coordinator: u64,
    pub disputes: u64,
    /// Batches taken back out of the sum after catches (the caught identities' and, with more
    /// identities than ledger shards, those of the identities sharing their shards).
    pub revoked: u64,
}

impl Counters {
    pub const WORDS: usize = 6;

    pub fn to_words(self) -> [u64; Self::WORDS] {
        [
            self.chosen,
            self.opened_total,
            self.confirmed_by_workers,
            self.traced_by_coordinator,
            self.disputes,
            self.revoked,
        ]
    }

    pub fn from_words(w: [u64; Self::WORDS]) -> Counters {
        let [chosen, opened_total, confirmed_by_workers, traced_by_coordinator, disputes, revoked] = w;
        Counters { chosen, opened_total, confirmed_by_workers, traced_by_coordinator, disputes, revoked }
    }
}

/// The scheduler's part: identities (index 0 is the trusted one of batches whose author is not
/// known), open audits in batch order, counters.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Trust {
    pub identities: Vec<SavedIdentity>,
    pub audits: Vec<SavedAudit>,
    pub counters: Counters,
}

impl Trust {
    /// Keeps the audits of batches in `done` alone (in id order): a batch judged a moment before
    /// the checkpoint and not yet merged into the sum is not in it, and is traced again after a
    /// resume (its audit with it).
    pub fn keep_audits_of(&mut self, done: &[DoneBatch]) {
        self.audits.retain(|a| done.binary_search_by_key(&a.batch, |b| b.id).is_ok());
    }
}

impl Default for Trust {
    fn default() -> Self {
        Trust {
            identities: vec![SavedIdentity { key: [0; 32], caught: None }],
            audits: Vec::new(),
            counters: Counters::default(),
        }
    }
}

/// One shard of the ledger: its results' sum over the held frames they reach (`ledger.rs`),
/// and per batch in it (in the order merged) its id and counters.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LedgerEntry {
    pub shard: Shard,
    pub partial: Partial,
    pub batches: Vec<(BatchId, TraceStats)>,
}

impl LedgerEntry {
    pub fn span(&self) -> (usize, usize) {
        (self.partial.frame_offset, self.partial.frames)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn audits_of_batches_not_yet_merged_are_left_out() {
        let done: Vec<DoneBatch> =
            [1, 4].iter().map(|&id| DoneBatch { id, paths: (0, 1), digest: [0; 32], author: 1 }).collect();
        let audit = |batch| SavedAudit { batch, disputed: false, claims: Vec::new() };
        let mut trust = Trust { audits: vec![audit(1), audit(3), audit(4)], ..Trust::default() };
        trust.keep_audits_of(&done);
        assert_eq!(trust.audits, vec![audit(1), audit(4)]);
    }
}
