//! The batch scheduler: which batch is leased to whom, until when, and what came back.
//!
//! Pure and deterministic: no clock (callers pass `now` in milliseconds), no I/O, no threads,
//! so the test suite drives it through thousands of seeded fault schedules (a fake clock and
//! network: drops, delays, duplicates, crashes, stalls) and checks its invariants.
//!
//! Rules:
//! - A batch is Pending, Leased (to one or more workers, each with a deadline) or Done.
//! - `lease` renews the deadlines of the batches a worker says it is still tracing, expires
//!   overdue leases, then hands out Pending batches in id order; when none are Pending it
//!   re-leases straggling batches speculatively (at most `max_holders` workers per batch).
//! - With a [`LookAhead`] (streaming frames), ids are in frame order and a Pending batch is
//!   handed out only if its frames end within the look-ahead of the lowest frame still held
//!   ([`Scheduler::frame_floor`]): so a straggler cannot let the held span, and the
//!   coordinator's memory, grow; it is re-leased speculatively instead, as at the job's end.
//! - Every expired lease costs the batch one attempt; past `max_attempts` the job fails with a
//!   message naming the batch.
//! - A result is accepted only from a worker the batch was leased to in this run. The first
//!   accepted result is merged and its digest kept; a later one for the same batch is compared
//!   with it: equal bits are dropped as a duplicate, different bits blocklist the sender.
//! - A worker that holds no batch and has not been heard from for `evict_after_millis` is
//!   forgotten, and when every place is taken a registration evicts the longest silent worker
//!   holding none: registrations that never lease (a leaked token, a buggy client) once filled
//!   the table for good and kept real workers out. A worker holding a batch is never evicted.
//! - Verification (`audit.rs`): every worker registers with a key (its identity, kept in a
//!   file on its machine); the first `probation` results of an identity, and those the caller
//!   samples, are audited (at most `max_audits` in the run) by a worker of another identity or by the coordinator. A result for a
//!   done batch with different bits opens a dispute the coordinator settles with its own trace
//!   (`settle`): an identity whose bits differ from the coordinator's is caught — blocklisted
//!   for the run, across re-registrations, and every batch it merged goes back to pending (the
//!   caller takes its results out of the sum exactly). The job is done when every batch is done
//!   and no audit is open.

use super::audit::{Audits, IdentityIndex};
use super::trust::{DoneBatch, SavedIdentity, Trust, MAX_IDENTITIES};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

pub type WorkerId = u64;
pub type BatchId = u64;
pub type Digest = [u8; 32];
/// What a worker presents at registration to say who it is (BLAKE3 of its key file's bytes).
pub type WorkerKey = [u8; 32];

/// The identity of batches restored from a checkpoint (trusted: never caught).
pub const RESUMED: IdentityIndex = 0;

/// How long a lease lasts without a heartbeat, by default (`relight serve --lease-seconds`, and
/// the local workers of `relight render --local-workers`).
pub const DEFAULT_LEASE_SECONDS: u64 = 15;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Config {
    /// A lease lasts this long without renewal.
    pub lease_millis: u64,
    /// Expired leases a batch may have before the job fails.
    pub max_attempts: u32,
    /// Most workers holding one batch at once (2 = one speculative copy).
    pub max_holders: usize,
    /// Most batches one worker may hold at once.
    pub max_batches_per_worker: usize,
    /// Most workers that may register.
    pub max_workers: usize,
    /// A leased batch gets a speculative second copy only after being out this long.
    pub speculate_after_millis: u64,
    /// A worker holding no batch is forgotten after this long without a call.
    pub evict_after_millis: u64,
    /// Results of each identity audited before its results are only sampled (0: none).
    pub probation: u64,
    /// An audit nobody took in this long is traced by the coordinator.
    pub audit_wait_millis: u64,
    /// Most audits probation and sampling open in the run (the cost bound on a healthy cluster;
    /// disputes are never bounded).
    pub max_audits: u64,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            lease_millis: DEFAULT_LEASE_SECONDS * 1000,
            max_attempts: 8,
            max_holders: 2,
            max_batches_per_worker: 4,
            max_workers: 4096,
            speculate_after_millis: 10_000,
            evict_after_millis: 90_000,
            probation: 0,
            audit_wait_millis: 10_000,
            max_audits: u64::MAX,
        }
    }
}

/// Leasing in frame order with a bounded look-ahead: the held span (from the lowest frame still
/// held to the end of the last batch handed out) is at most
/// `max span + workers alive x batches_per_worker x frames_per_batch` frames (enough for every
/// worker to hold its batches), and never more than `cap_frames` (memory), nor less than one
/// batch's span (or nothing could be leased).
#[derive(Clone, Debug, PartialEq)]
pub struct LookAhead {
    /// Per batch, the frames its result covers `(first, count)`; `first` and `first + count`
    /// never decrease with the id.
    pub spans: Vec<(usize, usize)>,
    /// Frames the batches advance by, on average (paths per batch / paths per position).
    pub frames_per_batch: f64,
    /// Batches a worker holds at once (a worker's pipeline: two for tracing, one uploading).
    pub batches_per_worker: usize,
    /// Most frames held at once (from the memory available).
    pub cap_frames: usize,
}

impl LookAhead {
    fn max_span(&self) -> usize {
        self.spans.iter().map(|s| s.1).max().unwrap_or(0)
    }

    fn end(&self, batch: usize) -> usize {
        self.spans[batch].0 + self.spans[batch].1
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
enum State {
    Pending,
    /// Holders and their deadlines, and when the batch was first leased.
    Leased(BTreeMap<WorkerId, u64>, u64),
    /// Merged: the result's digest and its author's identity.
    Done(Digest, IdentityIndex),
}

#[derive(Clone, Debug, Default)]
struct Worker {
    identity: IdentityIndex,
    blocklisted: bool,
    /// Batches ever leased to this worker in this run (results for others are refused).
    leased_ever: BTreeSet<BatchId>,
    last_seen: u64,
}

/// An identity: its key, how many of its results were merged, and why it was caught.
#[derive(Clone, Debug, Default)]
struct Standing {
    key: WorkerKey,
    merged: u64,
    caught: Option<String>,
}

/// What `submit` decided about a result.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// First result for the batch: merge it (under the author's identity).
    Merge,
    /// Same bits as the merged result, from its own identity (or no audit open): drop it.
    Duplicate,
    /// Same bits as the merged result from another identity: its audit passed; drop it.
    Confirmed,
    /// Different bits from the merged result: the coordinator must trace the batch (`settle`).
    Disputed,
    /// Refused without effect.
    Refused(Refusal),
}

/// Why the scheduler refused a registration, a lease or a result. The service maps each to
/// a gRPC status (`service.rs`), and the worker acts on that status (register again, stop).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// The worker id is not registered in this run (e.g. the coordinator restarted).
    UnknownWorker(WorkerId),
    /// The worker's identity was caught returning a wrong result (`Scheduler::settle`).
    Blocklisted { worker: WorkerId, reason: String },
    /// A registration presenting the key of an identity caught in this run.
    KeyCaught { key: String, reason: String },
    /// `Config::max_workers` are registered already.
    TooManyWorkers(usize),
    /// As many keys registered in this run as it keeps (`trust::MAX_IDENTITIES`).
    TooManyKeys(usize),
    /// No such batch in the plan.
    UnknownBatch(BatchId),
    /// A result for a batch that was never leased to the sender in this run.
    NotLeased { worker: WorkerId, batch: BatchId },
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::UnknownWorker(worker) => write!(f, "unknown worker {worker}: register first"),
            Refusal::Blocklisted { worker, reason } => write!(f, "worker {worker} is blocklisted: {reason}"),
            Refusal::KeyCaught { key, reason } => {
                write!(f, "key {key} is blocklisted for this run: {reason}")
            }
            Refusal::TooManyWorkers(most) => write!(f, "the coordinator takes at most {most} workers"),
            Refusal::TooManyKeys(most) => {
                write!(f, "the coordinator takes workers of at most {most} keys in a run: reuse a worker's --key-file")
            }
            Refusal::UnknownBatch(batch) => write!(f, "unknown batch {batch}"),
            Refusal::NotLeased { worker, batch } => write!(f, "batch {batch} was never leased to worker {worker}"),
        }
    }
}

impl std::error::Error for Refusal {}

/// Why a job failed for good.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum JobFailure {
    /// A batch's leases expired more than `Config::max_attempts` times.
    BatchLost { batch: BatchId, times: u32 },
}

impl fmt::Display for JobFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            JobFailure::BatchLost { batch, times } => write!(
                f,
                "batch {batch} was lost {times} times (leases expired on every worker that took it): giving up"
            ),
        }
    }
}

/// An identity found wrong by `settle`: its workers are blocklisted; the caller takes its results
/// out of the sum and sends the batches taken out back to pending (`Scheduler::reopen`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Caught {
    pub identity: IdentityIndex,
    pub key: WorkerKey,
    pub workers: Vec<WorkerId>,
    /// The batches it had merged (done): those the sum still holds go back to pending.
    pub batches: Vec<BatchId>,
    pub reason: String,
}

/// What `lease` hands back.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Grant {
    pub batches: Vec<BatchId>,
    /// Batches the worker holds that are already done (it may stop tracing them).
    pub cancelled: Vec<BatchId>,
    pub done: bool,
    /// Pending batches exist but none was granted: they lie beyond the look-ahead (or the
    /// worker holds its most). The worker should ask again soon, as frames are written.
    pub withheld: bool,
}

/// Counts for progress displays and metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    pub done: usize,
    pub leased: usize,
    pub pending: usize,
    /// Leases that expired so far.
    pub expired: u64,
    pub workers: usize,
    pub blocklisted: usize,
    /// Audits open now, opened so far, confirmed by workers, traced by the coordinator; disputes.
    pub audits_open: usize,
    pub audits_opened: u64,
    pub audits_confirmed: u64,
    pub audits_by_coordinator: u64,
    pub disputes: u64,
    /// Identities caught, and batches taken back out of the sum because of them.
    pub caught: usize,
    pub revoked_batches: u64,
}

/// A worker as the scheduler sees it (`Scheduler::worker_views`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WorkerView {
    pub id: WorkerId,
    /// When its last lease call (or heartbeat) came, milliseconds.
    pub last_seen: u64,
    pub blocklisted: bool,
    pub held: usize,
}

#[derive(Clone, Debug)]
pub struct Scheduler {
    config: Config,
    states: Vec<State>,
    attempts: Vec<u32>,
    workers: BTreeMap<WorkerId, Worker>,
    next_worker: WorkerId,
    done: usize,
    /// The lowest batch id not done (`states.len()` once all are).
    first_not_done: usize,
    expired: u64,
    /// Every identity that registered (index 0: the checkpoint's), and the index of each key.
    identities: Vec<Standing>,
    by_key: BTreeMap<WorkerKey, IdentityIndex>,
    audits: Audits,
    revoked: u64,
    failure: Option<JobFailure>,
    look_ahead: Option<LookAhead>,
    /// Frames before this one have left the sum (written); the look-ahead counts from the lower
    /// of it and the lowest frame not final.
    written: usize,
    /// The ledger's bytes per byte of the held sum (`set_ledger_share`): the look-ahead's cap is
    /// shared with it.
    ledger_share: f64,
}

impl Scheduler {
    pub fn new(batches: usize, config: Config) -> Scheduler {
        assert!(config.max_holders >= 1 && config.max_batches_per_worker >= 1);
        Scheduler {
            config,
            states: vec![State::Pending; batches],
            attempts: vec![0; batches],
            workers: BTreeMap::new(),
            next_worker: 1,
            done: 0,
            first_not_done: 0,
            expired: 0,
            failure: None,
            identities: vec![Standing::default()],
            by_key: BTreeMap::new(),
            audits: Audits::default(),
            revoked: 0,
            look_ahead: None,
            written: 0,
            ledger_share: 0.0,
        }
    }

    /// A scheduler of the batches `look_ahead.spans`, leasing in frame order within the look-ahead.
    pub fn with_look_ahead(config: Config, look_ahead: LookAhead) -> Scheduler {
        let spans = &look_ahead.spans;
        assert!(spans.windows(2).all(|w| w[0].0 <= w[1].0 && w[0].0 + w[0].1 <= w[1].0 + w[1].1), "batch spans ascend");
        let batches = spans.len();
        Scheduler { look_ahead: Some(look_ahead), ..Scheduler::new(batches, config) }
    }

    /// Marks batches as already summed (a resumed checkpoint), with their digests, as trusted.
    pub fn restore(&mut self, done: &[(BatchId, Digest)]) {
        for &(batch, digest) in done {
            if !matches!(self.states[batch as usize], State::Done(..)) {
                self.states[batch as usize] = State::Done(digest, RESUMED);
                self.done += 1;
            }
        }
        self.advance();
    }

    /// What a checkpoint keeps of the verification: every identity, the open audits, the counters.
    pub fn trust(&self) -> Trust {
        let identities =
            self.identities.iter().map(|s| SavedIdentity { key: s.key, caught: s.caught.clone() }).collect();
        let (audits, counters) = self.audits.saved(self.revoked);
        Trust { identities, audits, counters }
    }

    /// Resumes a checkpoint's state (checked by `resume.rs`): the done batches under their authors,
    /// the identities (a caught key stays refused), each one's results merged so far (its probation
    /// goes on where the checkpoint's results leave it), the open audits, opened again at `now`.
    pub fn restore_trusted(&mut self, done: &[DoneBatch], trust: &Trust, now: u64) {
        assert!(self.done == 0 && self.identities.len() == 1, "restored into a fresh scheduler");
        self.identities =
            trust.identities.iter().map(|s| Standing { key: s.key, merged: 0, caught: s.caught.clone() }).collect();
        self.by_key = self.identities.iter().enumerate().skip(1).map(|(i, s)| (s.key, i as IdentityIndex)).collect();
        for batch in done {
            self.states[batch.id as usize] = State::Done(batch.digest, batch.author);
            self.identities[batch.author as usize].merged += 1;
            self.done += 1;
        }
        let author_of = |batch: BatchId| match self.states[batch as usize] {
            State::Done(_, author) => author,
            _ => unreachable!("an open audit of a batch not done (resume.rs refuses it)"),
        };
        self.audits = Audits::restored(&trust.audits, &trust.counters, now, author_of);
        self.revoked = trust.counters.revoked;
        self.advance();
    }

    fn advance(&mut self) {
        while matches!(self.states.get(self.first_not_done), Some(State::Done(..))) {
            self.first_not_done += 1;
        }
    }

    /// Frames final (every batch reaching them done, and none of those under an open audit: a
    /// result that may still be taken back keeps its frames in the sum): those before the lowest
    /// span of a not-done or audited batch. `None` without a look-ahead.
    pub fn frames_final(&self) -> Option<usize> {
        let look = self.look_ahead.as_ref()?;
        let not_done = look.spans.get(self.first_not_done).map(|s| s.0);
        let audited = self.audits.lowest().map(|batch| look.spans[batch as usize].0);
        let end = || look.spans.iter().map(|s| s.0 + s.1).max().unwrap_or(0);
        Some(not_done.into_iter().chain(audited).min().unwrap_or_else(end))
    }

    /// Tells the scheduler that the frames before `frame` have left the sum (they were written).
    pub fn set_frames_written(&mut self, frame: usize) {
        self.written = frame;
    }

    /// Tells the scheduler the ledger's bytes and the held sum's (`Ledger::bytes`): the ledger
    /// grows with the frames held (each shard's revocable results over them, a copy of each
    /// held frame per shard at most), so the look-ahead's cap is divided by one plus their ratio, and the sum and the
    /// ledger together stay within `LookAhead::cap_frames`' memory.
    pub fn set_ledger_share(&mut self, ledger_bytes: usize, sum_bytes: usize) {
        self.ledger_share = if sum_bytes == 0 { 0.0 } else { ledger_bytes as f64 / sum_bytes as f64 };
    }

    /// The lowest frame the sum may still hold: the look-ahead counts from here.
    pub fn frame_floor(&self) -> Option<usize> {
        self.frames_final().map(|f| f.min(self.written))
    }

    /// How many frames past [`Scheduler::frame_floor`] a batch handed out may end (see
    /// [`LookAhead`]), with `workers` alive.
    pub fn look_ahead_frames(&self, workers: usize) -> Option<usize> {
        let look = self.look_ahead.as_ref()?;
        let span = look.max_span();
        let wanted =
            span + (workers as f64 * self.config.max_batches_per_worker as f64 * look.frames_per_batch).ceil() as usize;
        let cap = (look.cap_frames as f64 / (1.0 + self.ledger_share)) as usize;
        Some(wanted.min(cap).max(span))
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    pub fn batches(&self) -> usize {
        self.states.len()
    }

    /// Every batch done and no audit open.
    pub fn is_done(&self) -> bool {
        self.done == self.states.len() && self.audits.is_empty()
    }

    /// Why the job failed, if it did.
    pub fn failure(&self) -> Option<&JobFailure> {
        self.failure.as_ref()
    }

    /// The done batches and their digests (for checkpoints).
    pub fn done_batches(&self) -> Vec<(BatchId, Digest)> {
        self.states
            .iter()
            .enumerate()
            .filter_map(|(i, s)| match s {
                State::Done(d, _) => Some((i as BatchId, *d)),
                _ => None,
            })
            .collect()
    }

    /// Registers a worker of an identity of its own (tests and tools; workers present a key).
    pub fn register(&mut self, now: u64) -> Result<WorkerId, Refusal> {
        let mut key = [0xff; 32];
        key[..8].copy_from_slice(&self.next_worker.to_le_bytes());
        self.register_keyed(now, key)
    }

    /// Why the identity of `key` was caught, if it was (it may not register again in this run).
    pub fn caught(&self, key: &WorkerKey) -> Option<&str> {
        self.by_key.get(key).and_then(|&i| self.identities[i as usize].caught.as_deref())
    }

    /// The identity of `key`, added if new.
    fn identity_of(&mut self, key: WorkerKey) -> IdentityIndex {
        let next = self.identities.len() as IdentityIndex;
        let index = *self.by_key.entry(key).or_insert(next);
        if index == next {
            self.identities.push(Standing { key, ..Standing::default() });
        }
        index
    }

    /// Registers a worker presenting `key`; refused if that identity was caught in this run.
    pub fn register_keyed(&mut self, now: u64, key: WorkerKey) -> Result<WorkerId, Refusal> {
        if let Some(why) = self.caught(&key) {
            return Err(Refusal::KeyCaught { key: super::verify::short(&key), reason: why.to_string() });
        }
        self.evict_idle(now);
        if self.workers.len() >= self.config.max_workers {
            // Every place taken: the longest silent worker that holds nothing makes room.
            let holders = self.holders();
            let silent = self.workers.iter().filter(|(id, _)| !holders.contains(id)).min_by_key(|(_, w)| w.last_seen);
            match silent.map(|(id, _)| *id) {
                Some(id) => {
                    self.workers.remove(&id);
                }
                None => return Err(Refusal::TooManyWorkers(self.config.max_workers)),
            }
        }
        if !self.by_key.contains_key(&key) && self.identities.len() >= MAX_IDENTITIES {
            return Err(Refusal::TooManyKeys(MAX_IDENTITIES - 1));
        }
        let id = self.next_worker;
        self.next_worker += 1;
        let identity = self.identity_of(key);
        self.workers.insert(id, Worker { identity, last_seen: now, ..Worker::default() });
        Ok(id)
    }

    /// Whether `batch` was leased to `worker` in this run (and the worker is in good standing).
    pub fn was_leased(&self, worker: WorkerId, batch: BatchId) -> bool {
        self.workers.get(&worker).is_some_and(|w| !w.blocklisted && w.leased_ever.contains(&batch))
    }

    pub fn is_blocklisted(&self, worker: WorkerId) -> bool {
        self.workers.get(&worker).is_some_and(|w| w.blocklisted)
    }

    fn check_worker(&self, worker: WorkerId) -> Result<(), Refusal> {
        match self.workers.get(&worker) {
            None => Err(Refusal::UnknownWorker(worker)),
            Some(w) if w.blocklisted => Err(Refusal::Blocklisted {
                worker,
                reason: self.identities[w.identity as usize]
                    .caught
                    .clone()
                    .unwrap_or_else(|| "it returned a wrong result".into()),
            }),
            Some(_) => Ok(()),
        }
    }

    /// Every worker holding a lease.
    fn holders(&self) -> BTreeSet<WorkerId> {
        let leases = self.states.iter().filter_map(|s| match s {
            State::Leased(holders, _) => Some(holders.keys().copied()),
            _ => None,
        });
        let mut holders: BTreeSet<WorkerId> = leases.flatten().collect();
        holders.extend(self.workers.keys().copied().filter(|&w| self.audits.held_by(w) > 0));
        holders
    }

    /// Forgets the workers that hold no batch and were last heard from `evict_after_millis` ago.
    fn evict_idle(&mut self, now: u64) {
        let after = self.config.evict_after_millis;
        if !self.workers.values().any(|w| w.last_seen.saturating_add(after) < now) {
            return;
        }
        let holders = self.holders();
        self.workers.retain(|id, w| holders.contains(id) || w.last_seen.saturating_add(after) >= now);
    }

    /// Drops overdue leases (each costs its batch an attempt), then forgets idle workers.
    pub fn expire(&mut self, now: u64) {
        self.expire_leases(now);
        self.audits.expire(now);
        self.evict_idle(now);
    }

    fn expire_leases(&mut self, now: u64) {
        for (index, state) in self.states.iter_mut().enumerate() {
            if let State::Leased(holders, _) = state {
                let before = holders.len();
                holders.retain(|_, deadline| *deadline > now);
                let lost = (before - holders.len()) as u32;
                if lost > 0 {
                    self.expired += lost as u64;
                    self.attempts[index] += lost;
                    if self.attempts[index] > self.config.max_attempts && self.failure.is_none() {
                        self.failure =
                            Some(JobFailure::BatchLost { batch: index as BatchId, times: self.attempts[index] });
                    }
                }
                if holders.is_empty() {
                    *state = State::Pending;
                }
            }
        }
    }

    /// Renews `worker`'s leases on `working_on`, then grants up to `max` more batches.
    pub fn lease(&mut self, worker: WorkerId, max: usize, working_on: &[BatchId], now: u64) -> Result<Grant, Refusal> {
        self.check_worker(worker)?;
        // Heard from now: before `expire`, which forgets workers long silent.
        self.workers.get_mut(&worker).expect("checked above").last_seen = now;
        let deadline = now + self.config.lease_millis;
        let mut grant = Grant::default();
        for &batch in working_on {
            match self.states.get_mut(batch as usize) {
                Some(State::Leased(holders, _)) => {
                    if let Some(d) = holders.get_mut(&worker) {
                        *d = deadline;
                    }
                }
                Some(State::Done(..)) if self.audits.renew(batch, worker, deadline) => {}
                Some(State::Done(..)) => grant.cancelled.push(batch),
                _ => {}
            }
        }
        self.expire(now);
        if self.is_done() {
            grant.done = true;
            return Ok(grant);
        }
        if self.failure.is_some() {
            return Ok(grant);
        }
        let held = self.held_by(worker);
        let room = max.min(self.config.max_batches_per_worker.saturating_sub(held));
        // Audits first: the sooner a result is checked, the sooner its frames may be final.
        let identity = self.workers[&worker].identity;
        let audits = self.audits.offer(worker, identity, room, deadline);
        self.workers.get_mut(&worker).expect("checked above").leased_ever.extend(&audits);
        grant.batches = self.pick(worker, room - audits.len(), now);
        grant.withheld = grant.batches.is_empty()
            && audits.is_empty()
            && self.states[self.first_not_done..].contains(&State::Pending);
        for &batch in &grant.batches {
            let state = &mut self.states[batch as usize];
            match state {
                State::Pending => *state = State::Leased(BTreeMap::from([(worker, deadline)]), now),
                State::Leased(holders, _) => {
                    holders.insert(worker, deadline);
                }
                State::Done(..) => unreachable!("picked a done batch"),
            }
            self.workers.get_mut(&worker).expect("checked above").leased_ever.insert(batch);
        }
        grant.batches.splice(0..0, audits);
        Ok(grant)
    }

    fn held_by(&self, worker: WorkerId) -> usize {
        let leased = self.states.iter().filter(|s| matches!(s, State::Leased(h, _) if h.contains_key(&worker))).count();
        leased + self.audits.held_by(worker)
    }

    /// Pending batches first (lowest id; with a look-ahead, only those ending within it); then
    /// speculative copies of stragglers leased for at least `speculate_after_millis`, the one
    /// with the fewest holders and lowest id first.
    fn pick(&self, worker: WorkerId, room: usize, now: u64) -> Vec<BatchId> {
        let limit = self.look_ahead_frames(self.workers_alive(now, 3 * self.config.lease_millis));
        let floor = self.frame_floor().unwrap_or(0);
        let within = |batch: usize| match (&self.look_ahead, limit) {
            (Some(look), Some(limit)) => look.end(batch) <= floor + limit,
            _ => true,
        };
        // Ends ascend with ids, so the first batch beyond the look-ahead ends the search.
        let mut picked: Vec<BatchId> = (self.first_not_done..self.states.len())
            .take_while(|&i| within(i))
            .filter(|&i| matches!(self.states[i], State::Pending))
            .map(|i| i as BatchId)
            .take(room)
            .collect();
        if picked.is_empty() && room > 0 {
            let mut stragglers: Vec<(usize, BatchId)> = self
                .states
                .iter()
                .enumerate()
                .skip(self.first_not_done)
                .filter_map(|(i, s)| match s {
                    State::Leased(h, since)
                        if h.len() < self.config.max_holders
                            && !h.contains_key(&worker)
                            && now >= since + self.config.speculate_after_millis =>
                    {
                        Some((h.len(), i as BatchId))
                    }
                    _ => None,
                })
                .collect();
            stragglers.sort();
            picked = stragglers.into_iter().take(room).map(|(_, b)| b).collect();
        }
        picked
    }

    /// Judges a result for `batch` from `worker` whose bits hash to `digest` (never sampled for
    /// an audit: probation alone decides; see [`Scheduler::submit_sampled`]).
    pub fn submit(&mut self, worker: WorkerId, batch: BatchId, digest: Digest) -> Verdict {
        self.submit_sampled(worker, batch, digest, false, 0)
    }

    /// Judges a result for `batch` from `worker` whose bits hash to `digest`; a first result is
    /// audited if its identity is in probation or `sampled` (the caller's random draw).
    pub fn submit_sampled(
        &mut self,
        worker: WorkerId,
        batch: BatchId,
        digest: Digest,
        sampled: bool,
        now: u64,
    ) -> Verdict {
        if let Err(refusal) = self.check_worker(worker) {
            return Verdict::Refused(refusal);
        }
        let Some(state) = self.states.get_mut(batch as usize) else {
            return Verdict::Refused(Refusal::UnknownBatch(batch));
        };
        let sender = &self.workers[&worker];
        if !sender.leased_ever.contains(&batch) {
            return Verdict::Refused(Refusal::NotLeased { worker, batch });
        }
        let identity = sender.identity;
        match *state {
            State::Done(first, author) if first == digest => {
                if author != identity && self.audits.is_open(batch) {
                    self.audits.confirm(batch);
                    Verdict::Confirmed
                } else {
                    Verdict::Duplicate
                }
            }
            State::Done(_, author) => {
                self.audits.dispute(batch, author, (worker, identity, digest), now);
                Verdict::Disputed
            }
            State::Pending | State::Leased(..) => {
                *state = State::Done(digest, identity);
                self.done += 1;
                let standing = &mut self.identities[identity as usize];
                let chosen = standing.merged < self.config.probation || sampled;
                if chosen && self.audits.chosen < self.config.max_audits {
                    self.audits.chosen += 1;
                    self.audits.open(batch, identity, now);
                }
                standing.merged += 1;
                self.advance();
                Verdict::Merge
            }
        }
    }

    /// The identity `worker` registered with (for the sum's ledger), if it is known.
    pub fn identity(&self, worker: WorkerId) -> Option<IdentityIndex> {
        self.workers.get(&worker).map(|w| w.identity)
    }

    /// The key of an identity.
    pub fn key(&self, identity: IdentityIndex) -> WorkerKey {
        self.identities[identity as usize].key
    }

    /// An audit the coordinator should trace itself now (`Audits::for_coordinator`).
    pub fn take_audit(&mut self, now: u64) -> Option<BatchId> {
        let (workers, identities) = (&self.workers, &self.identities);
        let auditor_exists = |author: IdentityIndex| {
            workers
                .values()
                .any(|w| !w.blocklisted && w.identity != author && identities[w.identity as usize].caught.is_none())
        };
        self.audits.for_coordinator(now, self.config.audit_wait_millis, auditor_exists)
    }

    /// The coordinator traced `batch` itself and its bits hash to `truth`: every identity whose
    /// result for it differs is caught; the audit is closed.
    pub fn settle(&mut self, batch: BatchId, truth: Digest) -> Vec<Caught> {
        let mut wrong: Vec<IdentityIndex> = Vec::new();
        if let Some(State::Done(digest, author)) = self.states.get(batch as usize) {
            if *digest != truth && *author != RESUMED {
                wrong.push(*author);
            }
        }
        if let Some(audit) = self.audits.close(batch) {
            self.audits.traced_by_coordinator += 1;
            wrong.extend(audit.claims.iter().filter(|c| c.2 != truth).map(|c| c.1));
        }
        wrong.sort_unstable();
        wrong.dedup();
        let reason = format!("its result for batch {batch} differs from the coordinator's own trace of it");
        wrong.into_iter().filter_map(|identity| self.catch(identity, &reason)).collect()
    }

    /// Blocklists every worker of `identity` for the rest of the run and sends every batch it
    /// merged back to pending (none if it was caught already).
    fn catch(&mut self, identity: IdentityIndex, reason: &str) -> Option<Caught> {
        let standing = &mut self.identities[identity as usize];
        if standing.caught.is_some() || identity == RESUMED {
            return None;
        }
        standing.caught = Some(reason.to_string());
        let key = standing.key;
        let mut workers = Vec::new();
        for (&id, worker) in self.workers.iter_mut().filter(|(_, w)| w.identity == identity) {
            worker.blocklisted = true;
            workers.push(id);
        }
        let mut batches = Vec::new();
        for (index, state) in self.states.iter_mut().enumerate() {
            match state {
                State::Done(_, author) if *author == identity => batches.push(index as BatchId),
                State::Leased(holders, _) => {
                    holders.retain(|w, _| !workers.contains(w));
                    if holders.is_empty() {
                        *state = State::Pending;
                    }
                }
                _ => {}
            }
        }
        self.audits.forget_identity(identity, &workers);
        Some(Caught { identity, key, workers, batches, reason: reason.to_string() })
    }

    /// Sends the batches the sum took back out after a catch (`Sum::take_out`: the results of the
    /// caught identity's ledger shard reaching frames still held, other identities' among them;
    /// one whose first frames were written keeps those, and traced again adds its held frames
    /// alone), or refused after the catch (`AddError::Caught`), to pending, each `(batch, author)`
    /// as long as it is still done by that author; the others' frames were all written, and stay. An
    /// open audit of a batch taken back from an identity not caught closes (its result left the
    /// sum; it is traced again and judged as a new one).
    pub fn reopen(&mut self, taken: &[(BatchId, IdentityIndex)]) {
        for &(batch, identity) in taken {
            let index = batch as usize;
            if matches!(self.states.get(index), Some(State::Done(_, author)) if *author == identity) {
                self.states[index] = State::Pending;
                self.done -= 1;
                self.revoked += 1;
                self.first_not_done = self.first_not_done.min(index);
                if self.identities[identity as usize].caught.is_none() {
                    self.audits.close(batch);
                }
            }
        }
    }

    /// Takes back a `Merge` verdict whose result could not be merged (it would overflow the
    /// sum): the batch is pending again, and costs an attempt.
    pub fn revoke(&mut self, batch: BatchId) {
        let index = batch as usize;
        if matches!(self.states.get(index), Some(State::Done(..))) {
            self.states[index] = State::Pending;
            self.done -= 1;
            self.attempts[index] += 1;
            self.audits.close(batch);
            // Its frames are not final after all: the look-ahead counts from it again.
            self.first_not_done = self.first_not_done.min(index);
        }
    }

    pub fn counts(&self) -> Counts {
        let mut counts = Counts { done: self.done, expired: self.expired, ..Counts::default() };
        for state in &self.states {
            match state {
                State::Pending => counts.pending += 1,
                State::Leased(..) => counts.leased += 1,
                State::Done(..) => {}
            }
        }
        counts.audits_open = self.audits.len();
        counts.audits_opened = self.audits.opened_total;
        counts.audits_confirmed = self.audits.confirmed_by_workers;
        counts.audits_by_coordinator = self.audits.traced_by_coordinator;
        counts.disputes = self.audits.disputes;
        counts.caught = self.identities.iter().filter(|s| s.caught.is_some()).count();
        counts.revoked_batches = self.revoked;
        counts.workers = self.workers.values().filter(|w| !w.blocklisted).count();
        counts.blocklisted = self.workers.values().filter(|w| w.blocklisted).count();
        counts
    }

    /// Every registered worker: when it was last heard from, whether it is blocklisted, and how
    /// many batches it holds now.
    pub fn worker_views(&self) -> Vec<WorkerView> {
        self.workers
            .iter()
            .map(|(&id, w)| WorkerView {
                id,
                last_seen: w.last_seen,
                blocklisted: w.blocklisted,
                held: self.held_by(id),
            })
            .collect()
    }

    /// Workers heard from within the last `window` milliseconds.
    pub fn workers_alive(&self, now: u64, window: u64) -> usize {
        self.workers.values().filter(|w| !w.blocklisted && w.last_seen + window >= now).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The look-ahead's cap is shared with the ledger: with a ledger twice the held sum's size a
    /// third of the frames, but never less than a batch's span.
    #[test]
    fn the_ledger_shrinks_the_look_ahead() {
        let look = LookAhead {
            spans: (0..100).map(|b| (b, 2)).collect(),
            frames_per_batch: 1.0,
            batches_per_worker: 3,
            cap_frames: 30,
        };
        let mut scheduler = Scheduler::with_look_ahead(Config::default(), look);
        assert_eq!(scheduler.look_ahead_frames(100), Some(30));
        scheduler.set_ledger_share(2000, 1000);
        assert_eq!(scheduler.look_ahead_frames(100), Some(10));
        scheduler.set_ledger_share(100, 1);
        assert_eq!(scheduler.look_ahead_frames(100), Some(2), "one batch's span at least");
    }
}
