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
//! - Every expired lease costs the batch one attempt; past `max_attempts` the job fails with a
//!   message naming the batch.
//! - A result is accepted only from a worker the batch was leased to in this run. The first
//!   accepted result is merged and its digest kept; a later one for the same batch is compared
//!   with it: equal bits are dropped as a duplicate, different bits blocklist the sender.
//! - A worker that holds no batch and has not been heard from for `evict_after_millis` is
//!   forgotten, and when every place is taken a registration evicts the longest silent worker
//!   holding none: registrations that never lease (a leaked token, a buggy client) once filled
//!   the table for good and kept real workers out. A worker holding a batch is never evicted.

use std::collections::{BTreeMap, BTreeSet};

pub type WorkerId = u64;
pub type BatchId = u64;
pub type Digest = [u8; 32];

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
}

impl Default for Config {
    fn default() -> Self {
        Config {
            lease_millis: 30_000,
            max_attempts: 8,
            max_holders: 2,
            max_batches_per_worker: 4,
            max_workers: 4096,
            speculate_after_millis: 10_000,
            evict_after_millis: 90_000,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
enum State {
    Pending,
    /// Holders and their deadlines, and when the batch was first leased.
    Leased(BTreeMap<WorkerId, u64>, u64),
    Done(Digest),
}

#[derive(Clone, Debug, Default)]
struct Worker {
    blocklisted: bool,
    /// Batches ever leased to this worker in this run (results for others are refused).
    leased_ever: BTreeSet<BatchId>,
    last_seen: u64,
}

/// What `submit` decided about a result.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// First result for the batch: merge it.
    Merge,
    /// Same bits as the merged result: drop it.
    Duplicate,
    /// Different bits from the merged result: the sender is now blocklisted.
    Mismatch,
    /// Refused without effect (unknown worker or batch, not leased to it, blocklisted).
    Refused(String),
}

/// What `lease` hands back.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Grant {
    pub batches: Vec<BatchId>,
    /// Batches the worker holds that are already done (it may stop tracing them).
    pub cancelled: Vec<BatchId>,
    pub done: bool,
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
    expired: u64,
    failure: Option<String>,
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
            expired: 0,
            failure: None,
        }
    }

    /// Marks batches as already summed (a resumed checkpoint), with their digests.
    pub fn restore(&mut self, done: &[(BatchId, Digest)]) {
        for &(batch, digest) in done {
            if !matches!(self.states[batch as usize], State::Done(_)) {
                self.states[batch as usize] = State::Done(digest);
                self.done += 1;
            }
        }
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    pub fn batches(&self) -> usize {
        self.states.len()
    }

    pub fn is_done(&self) -> bool {
        self.done == self.states.len()
    }

    /// Why the job failed, if it did.
    pub fn failure(&self) -> Option<&str> {
        self.failure.as_deref()
    }

    /// The done batches and their digests (for checkpoints).
    pub fn done_batches(&self) -> Vec<(BatchId, Digest)> {
        self.states
            .iter()
            .enumerate()
            .filter_map(|(i, s)| match s {
                State::Done(d) => Some((i as BatchId, *d)),
                _ => None,
            })
            .collect()
    }

    pub fn register(&mut self, now: u64) -> Result<WorkerId, String> {
        self.evict_idle(now);
        if self.workers.len() >= self.config.max_workers {
            // Every place taken: the longest silent worker that holds nothing makes room.
            let holders = self.holders();
            let silent = self.workers.iter().filter(|(id, _)| !holders.contains(id)).min_by_key(|(_, w)| w.last_seen);
            match silent.map(|(id, _)| *id) {
                Some(id) => {
                    self.workers.remove(&id);
                }
                None => return Err(format!("the coordinator takes at most {} workers", self.config.max_workers)),
            }
        }
        let id = self.next_worker;
        self.next_worker += 1;
        self.workers.insert(id, Worker { last_seen: now, ..Worker::default() });
        Ok(id)
    }

    /// Whether `batch` was leased to `worker` in this run (and the worker is in good standing).
    pub fn was_leased(&self, worker: WorkerId, batch: BatchId) -> bool {
        self.workers.get(&worker).is_some_and(|w| !w.blocklisted && w.leased_ever.contains(&batch))
    }

    pub fn is_blocklisted(&self, worker: WorkerId) -> bool {
        self.workers.get(&worker).is_some_and(|w| w.blocklisted)
    }

    fn check_worker(&self, worker: WorkerId) -> Result<(), String> {
        match self.workers.get(&worker) {
            None => Err(format!("unknown worker {worker}: register first")),
            Some(w) if w.blocklisted => {
                Err(format!("worker {worker} is blocklisted (it returned mismatching results)"))
            }
            Some(_) => Ok(()),
        }
    }

    /// Every worker holding a lease.
    fn holders(&self) -> BTreeSet<WorkerId> {
        let leases = self.states.iter().filter_map(|s| match s {
            State::Leased(holders, _) => Some(holders.keys().copied()),
            _ => None,
        });
        leases.flatten().collect()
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
                        self.failure = Some(format!(
                            "batch {index} was lost {} times (leases expired on every worker that took it): giving up",
                            self.attempts[index]
                        ));
                    }
                }
                if holders.is_empty() {
                    *state = State::Pending;
                }
            }
        }
    }

    /// Renews `worker`'s leases on `working_on`, then grants up to `max` more batches.
    pub fn lease(&mut self, worker: WorkerId, max: usize, working_on: &[BatchId], now: u64) -> Result<Grant, String> {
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
                Some(State::Done(_)) => grant.cancelled.push(batch),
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
        grant.batches = self.pick(worker, room, now);
        for &batch in &grant.batches {
            let state = &mut self.states[batch as usize];
            match state {
                State::Pending => *state = State::Leased(BTreeMap::from([(worker, deadline)]), now),
                State::Leased(holders, _) => {
                    holders.insert(worker, deadline);
                }
                State::Done(_) => unreachable!("picked a done batch"),
            }
            self.workers.get_mut(&worker).expect("checked above").leased_ever.insert(batch);
        }
        Ok(grant)
    }

    fn held_by(&self, worker: WorkerId) -> usize {
        self.states.iter().filter(|s| matches!(s, State::Leased(h, _) if h.contains_key(&worker))).count()
    }

    /// Pending batches first (lowest id); then speculative copies of stragglers leased for at
    /// least `speculate_after_millis`, the one with the fewest holders and lowest id first.
    fn pick(&self, worker: WorkerId, room: usize, now: u64) -> Vec<BatchId> {
        let mut picked: Vec<BatchId> = self
            .states
            .iter()
            .enumerate()
            .filter(|(_, s)| matches!(s, State::Pending))
            .map(|(i, _)| i as BatchId)
            .take(room)
            .collect();
        if picked.is_empty() && room > 0 {
            let mut stragglers: Vec<(usize, BatchId)> = self
                .states
                .iter()
                .enumerate()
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

    /// Judges a result for `batch` from `worker` whose bits hash to `digest`.
    pub fn submit(&mut self, worker: WorkerId, batch: BatchId, digest: Digest) -> Verdict {
        if let Err(message) = self.check_worker(worker) {
            return Verdict::Refused(message);
        }
        let Some(state) = self.states.get_mut(batch as usize) else {
            return Verdict::Refused(format!("unknown batch {batch}"));
        };
        let leased_to_it = self.workers[&worker].leased_ever.contains(&batch);
        if !leased_to_it {
            return Verdict::Refused(format!("batch {batch} was never leased to worker {worker}"));
        }
        match state {
            State::Done(first) if *first == digest => Verdict::Duplicate,
            State::Done(_) => {
                self.workers.get_mut(&worker).expect("checked").blocklisted = true;
                Verdict::Mismatch
            }
            State::Pending | State::Leased(..) => {
                *state = State::Done(digest);
                self.done += 1;
                Verdict::Merge
            }
        }
    }

    /// Takes back a `Merge` verdict whose result could not be merged (it would overflow the
    /// sum): the batch is pending again, and costs an attempt.
    pub fn revoke(&mut self, batch: BatchId) {
        let index = batch as usize;
        if matches!(self.states.get(index), Some(State::Done(_))) {
            self.states[index] = State::Pending;
            self.done -= 1;
            self.attempts[index] += 1;
        }
    }

    pub fn counts(&self) -> Counts {
        let mut counts = Counts { done: self.done, expired: self.expired, ..Counts::default() };
        for state in &self.states {
            match state {
                State::Pending => counts.pending += 1,
                State::Leased(..) => counts.leased += 1,
                State::Done(_) => {}
            }
        }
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
