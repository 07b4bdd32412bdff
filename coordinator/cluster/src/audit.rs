//! Open audits: merged results waiting for an independent re-trace, the scheduler's part of
//! the verification (`docs/reliability.md`, "Verified results"). Pure bookkeeping, no clock.
//!
//! A result is audited when its worker identity is in probation (its first `probation`
//! results) or when the coordinator drew it at random (rate `p`). An audit is leased to one
//! worker of another identity at a time (never the author's: workers sharing a key share a
//! machine or a build, and their faults). Equal bits from it confirm the result; different bits
//! (or different bits from any second result of the batch) make the audit *disputed*, and the
//! coordinator traces the batch itself: its bits decide who is wrong (`Scheduler::settle`).
//! An audit nobody of another identity can take, or that waited `wait` milliseconds unheld,
//! is traced by the coordinator too. The job is not done while an audit is open: an
//! unconfirmed result never reaches a final frame unchecked.

use super::scheduler::{BatchId, Digest, WorkerId};
use super::trust::{Counters, SavedAudit, MAX_CLAIMS};
use std::collections::BTreeMap;

/// An identity (a worker key), as an index into the scheduler's table of them.
pub type IdentityIndex = u32;

#[derive(Clone, Debug, Default)]
pub struct Audit {
    /// The identity whose merged result is being checked.
    pub author: IdentityIndex,
    /// Workers tracing it (at most one at a time) and their deadlines.
    pub holders: BTreeMap<WorkerId, u64>,
    /// Results that differ from the merged one: (worker, its identity, its digest).
    pub claims: Vec<(WorkerId, IdentityIndex, Digest)>,
    /// Whether different bits arrived: only the coordinator's own trace settles it now.
    pub disputed: bool,
    /// Whether the coordinator has taken it (it is leased to no worker then).
    pub by_coordinator: bool,
    /// When it was opened (milliseconds), for `wait`.
    pub opened: u64,
}

/// Every open audit, by batch.
#[derive(Clone, Debug, Default)]
pub struct Audits {
    open: BTreeMap<BatchId, Audit>,
    /// Audits closed by a worker's equal bits, by the coordinator, and disputes seen.
    pub confirmed_by_workers: u64,
    pub traced_by_coordinator: u64,
    pub disputes: u64,
    pub opened_total: u64,
    /// Audits opened by probation or sampling (not disputes): what `max_audits` bounds.
    pub chosen: u64,
}

impl Audits {
    pub fn is_empty(&self) -> bool {
        self.open.is_empty()
    }

    pub fn len(&self) -> usize {
        self.open.len()
    }

    /// The lowest batch under an open audit: its frames may not be final yet.
    pub fn lowest(&self) -> Option<BatchId> {
        self.open.keys().next().copied()
    }

    pub fn is_open(&self, batch: BatchId) -> bool {
        self.open.contains_key(&batch)
    }

    pub fn open(&mut self, batch: BatchId, author: IdentityIndex, now: u64) {
        self.opened_total += 1;
        self.open.insert(batch, Audit { author, opened: now, ..Audit::default() });
    }

    /// Closes an audit (its result confirmed, settled, or taken out of the sum).
    pub fn close(&mut self, batch: BatchId) -> Option<Audit> {
        self.open.remove(&batch)
    }

    /// A worker of another identity returned the merged result's bits.
    pub fn confirm(&mut self, batch: BatchId) {
        if self.open.remove(&batch).is_some() {
            self.confirmed_by_workers += 1;
        }
    }

    /// Different bits for `batch` from `worker`: the coordinator must trace it.
    pub fn dispute(
        &mut self,
        batch: BatchId,
        author: IdentityIndex,
        claim: (WorkerId, IdentityIndex, Digest),
        now: u64,
    ) {
        if !self.open.contains_key(&batch) {
            self.open(batch, author, now);
        }
        let audit = self.open.get_mut(&batch).expect("opened above");
        audit.holders.remove(&claim.0);
        // One claim per identity and digest is all `settle` needs; at most `MAX_CLAIMS` kept (a
        // checkpoint's bound), the audit is disputed either way.
        let known = audit.claims.iter().any(|c| (c.1, c.2) == (claim.1, claim.2));
        if !known && audit.claims.len() < MAX_CLAIMS {
            audit.claims.push(claim);
        }
        if !audit.disputed {
            audit.disputed = true;
            self.disputes += 1;
        }
    }

    /// Whether `worker` holds the audit of `batch`; renews its deadline if so.
    pub fn renew(&mut self, batch: BatchId, worker: WorkerId, deadline: u64) -> bool {
        match self.open.get_mut(&batch).and_then(|a| a.holders.get_mut(&worker)) {
            Some(d) => {
                *d = deadline;
                true
            }
            None => false,
        }
    }

    /// Drops overdue audit leases (an audit costs no attempt: the batch is in the sum).
    pub fn expire(&mut self, now: u64) {
        for audit in self.open.values_mut() {
            audit.holders.retain(|_, deadline| *deadline > now);
        }
    }

    /// Audits `worker` (of identity `identity`) may take, up to `room`: undisputed, not the
    /// coordinator's, held by nobody, not its own identity's. Leased to it until `deadline`.
    pub fn offer(&mut self, worker: WorkerId, identity: IdentityIndex, room: usize, deadline: u64) -> Vec<BatchId> {
        let free = |a: &Audit| !a.disputed && !a.by_coordinator && a.holders.is_empty() && a.author != identity;
        let picked: Vec<BatchId> = self.open.iter().filter(|(_, a)| free(a)).map(|(b, _)| *b).take(room).collect();
        for batch in &picked {
            self.open.get_mut(batch).expect("listed above").holders.insert(worker, deadline);
        }
        picked
    }

    /// How many audits `worker` holds.
    pub fn held_by(&self, worker: WorkerId) -> usize {
        self.open.values().filter(|a| a.holders.contains_key(&worker)).count()
    }

    /// The audit the coordinator should trace now, if any: a disputed one first, else one that
    /// nobody holds and that waited `wait` milliseconds or that no other identity can take
    /// (`auditor_exists(author)` is false). It is marked as the coordinator's.
    pub fn for_coordinator(
        &mut self,
        now: u64,
        wait: u64,
        auditor_exists: impl Fn(IdentityIndex) -> bool,
    ) -> Option<BatchId> {
        let ready = |a: &Audit| {
            a.disputed || (a.holders.is_empty() && (now >= a.opened.saturating_add(wait) || !auditor_exists(a.author)))
        };
        let batch = self
            .open
            .iter()
            .filter(|(_, a)| !a.by_coordinator)
            .find(|(_, a)| a.disputed)
            .or_else(|| self.open.iter().filter(|(_, a)| !a.by_coordinator).find(|(_, a)| ready(a)))
            .map(|(b, _)| *b)?;
        let audit = self.open.get_mut(&batch).expect("found above");
        audit.by_coordinator = true;
        audit.holders.clear();
        Some(batch)
    }

    /// The open audits and the counters, as a checkpoint keeps them (leases and who took them are
    /// not kept: workers register again after a restart).
    pub fn saved(&self, revoked: u64) -> (Vec<SavedAudit>, Counters) {
        let audits = self
            .open
            .iter()
            .map(|(&batch, a)| SavedAudit {
                batch,
                disputed: a.disputed,
                claims: a.claims.iter().map(|&(_, identity, digest)| (identity, digest)).collect(),
            })
            .collect();
        let counters = Counters {
            chosen: self.chosen,
            opened_total: self.opened_total,
            confirmed_by_workers: self.confirmed_by_workers,
            traced_by_coordinator: self.traced_by_coordinator,
            disputes: self.disputes,
            revoked,
        };
        (audits, counters)
    }

    /// The audits a checkpoint kept, opened again at `now` (`author_of` each batch's author): a
    /// disputed one for the coordinator to trace, the others to lease to another identity.
    pub fn restored(
        saved: &[SavedAudit],
        counters: &Counters,
        now: u64,
        author_of: impl Fn(BatchId) -> IdentityIndex,
    ) -> Audits {
        let open = saved
            .iter()
            .map(|s| {
                // The claimants' workers are gone (worker 0 is never a registered id); their identities decide.
                let claims = s.claims.iter().map(|&(identity, digest)| (0, identity, digest)).collect();
                let audit =
                    Audit { author: author_of(s.batch), claims, disputed: s.disputed, opened: now, ..Audit::default() };
                (s.batch, audit)
            })
            .collect();
        Audits {
            open,
            confirmed_by_workers: counters.confirmed_by_workers,
            traced_by_coordinator: counters.traced_by_coordinator,
            disputes: counters.disputes,
            opened_total: counters.opened_total,
            chosen: counters.chosen,
        }
    }

    /// Forgets what the workers of a caught identity hold or claimed, and the audits of its own
    /// results (those results leave the sum).
    pub fn forget_identity(&mut self, identity: IdentityIndex, workers: &[WorkerId]) {
        self.open.retain(|_, a| a.author != identity);
        for audit in self.open.values_mut() {
            audit.holders.retain(|w, _| !workers.contains(w));
            audit.claims.retain(|(_, i, _)| *i != identity);
        }
    }
}
