//! A deterministic simulation of the batch scheduler: a fake clock and network, and a seeded
//! fault schedule per run — lost replies, lost and duplicated results, delays, stalls longer
//! than a lease, crashes, late joiners, floods of registrations that never lease (which evict
//! idle workers; those register again, as the real worker does on "unknown worker"). Thousands
//! of schedules; after each, the invariants:
//! every batch summed exactly once, the sum exact, no honest worker blocklisted, and the
//! scheduler says done.

use relight_cluster::ledger::shard_of;
use relight_cluster::scheduler::{
    Caught, Config, Digest, JobFailure, LookAhead, Refusal, Scheduler, Verdict, WorkerKey,
};
use relight_engine::rng::splitmix64;
use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap};

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = splitmix64(self.0);
        self.0
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
    fn chance(&mut self, percent: u64) -> bool {
        self.below(100) < percent
    }
}

fn digest_of(batch: u64) -> Digest {
    let mut d = [0u8; 32];
    d[..8].copy_from_slice(&splitmix64(batch).to_le_bytes());
    d
}

/// The bits a corrupting worker `w` returns for `batch`: wrong, and its own.
fn wrong_digest(batch: u64, w: usize) -> Digest {
    let mut d = digest_of(batch);
    d[31] ^= 1 + w as u8;
    d
}

/// Simulated worker `w`'s key (kept across its restarts).
fn key_of(w: usize) -> WorkerKey {
    let mut k = [0u8; 32];
    k[..8].copy_from_slice(&(w as u64 + 1).to_le_bytes());
    k
}

#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    /// The worker asks for work / heartbeats.
    Poll(usize),
    /// The worker finished tracing a batch (in its registration number `.2`).
    Finish(usize, u64, u32),
    /// A result arrives at the coordinator (possibly late, possibly twice), with its bits.
    Arrive(usize, u64, u32, Digest),
}

struct SimWorker {
    id: Option<u64>,
    tracing: Vec<u64>,
    crashed: bool,
    stalls: bool,
    /// Registrations so far: an evicted worker registers again and drops what it traced.
    generation: u32,
    /// Every K-th result it traces has wrong bits.
    corrupt_every: Option<u64>,
    traced: u64,
    /// Told it is blocklisted: it exits (and may be restarted, registering with its key again).
    stopped: bool,
}

/// What the schedules did, over all of them (to show the faults were felt).
#[derive(Default)]
struct Tally {
    reregistered: u64,
    caught: u64,
    refused_again: u64,
    revoked: u64,
    /// Honest results taken back with a caught identity of their ledger shard (traced again).
    shard_mates: u64,
    /// Results of caught identities kept because their frames were written before the catch.
    kept_final: u64,
    audits: u64,
    /// Wrong results that survived (merged after probation, not sampled, never caught, or final).
    escaped: u64,
}

impl SimWorker {
    fn new(corrupt_every: Option<u64>) -> SimWorker {
        SimWorker {
            id: None,
            tracing: vec![],
            crashed: false,
            stalls: false,
            generation: 0,
            corrupt_every,
            traced: 0,
            stopped: false,
        }
    }
}

/// One merged result in the simulated sum.
#[derive(Clone, Debug)]
struct Merged {
    worker: usize,
    /// Its author's identity (its key's index): the ledger shard it is taken back with.
    identity: u32,
    digest: Digest,
    /// Whether the scheduler opened an audit for it (probation or sampled).
    audited: bool,
    /// Its identity was caught after its frames were written: it stays, final.
    kept_final: bool,
}

type Queue = BinaryHeap<Reverse<(u64, u64, Event)>>;

/// One schedule being run: the scheduler, the simulated workers, the events to come (ordered
/// by time, then by when they were queued), and what was merged.
struct Sim {
    rng: Rng,
    lease: u64,
    batches: usize,
    scheduler: Scheduler,
    workers: Vec<SimWorker>,
    queue: Queue,
    seq: u64,
    /// Per batch, the results merged and not taken back out.
    sum: BTreeMap<u64, Vec<Merged>>,
    /// Frames written (with a look-ahead): results reaching only later frames may be taken back.
    written: usize,
    probation: u64,
    audit_percent: u64,
    chosen_audits: u64,
    merges_by_worker: BTreeMap<usize, u64>,
    caught_workers: BTreeSet<usize>,
    tally: Tally,
    /// Where the schedule streams frames: batches in frame order, leased within a look-ahead.
    look_ahead: Option<LookAhead>,
    /// The most frames a batch handed out may end past the floor: the cap, or one batch's span.
    most_ahead: Option<usize>,
}

/// What an event's handler asks of the loop.
enum Next {
    /// Check whether the job is done (and keep a worker alive).
    Check,
    /// Go straight to the next event.
    Skip,
}

impl Sim {
    fn new(seed: u64) -> Sim {
        let mut rng = Rng(seed);
        let batches = 1 + rng.below(40) as usize;
        let workers = 1 + rng.below(6) as usize;
        let lease = 1_000;
        let probation = rng.below(4);
        let audit_percent = [0, 2, 10, 50, 100][rng.below(5) as usize];
        let config = Config {
            lease_millis: lease,
            max_attempts: 10_000,
            max_holders: 2,
            max_batches_per_worker: 1 + rng.below(3) as usize,
            max_workers: 64,
            speculate_after_millis: rng.below(2 * lease),
            evict_after_millis: 10 * lease,
            probation,
            audit_wait_millis: rng.below(2 * lease),
            max_audits: if rng.chance(50) { u64::MAX } else { rng.below(6) },
        };
        // Half the schedules stream frames: batches in frame order, leased within a look-ahead.
        let look_ahead = rng.chance(50).then(|| random_look_ahead(&mut rng, batches));
        let scheduler = match &look_ahead {
            Some(look) => Scheduler::with_look_ahead(config, look.clone()),
            None => Scheduler::new(batches, config),
        };
        let most_ahead = look_ahead.as_ref().map(|l| l.cap_frames.max(l.spans.iter().map(|s| s.1).max().unwrap()));
        // Worker 0 is honest and never crashes (the job can always finish); others may corrupt.
        let sim_workers = (0..workers)
            .map(|w| {
                let corrupt = (w > 0 && rng.chance(25)).then(|| 1 + rng.below(4));
                SimWorker { stalls: w > 0 && rng.chance(30), ..SimWorker::new(corrupt) }
            })
            .collect();
        let mut sim = Sim {
            rng,
            lease,
            batches,
            scheduler,
            workers: sim_workers,
            queue: Queue::new(),
            seq: 0,
            sum: BTreeMap::new(),
            written: 0,
            probation,
            audit_percent,
            chosen_audits: 0,
            merges_by_worker: BTreeMap::new(),
            caught_workers: BTreeSet::new(),
            tally: Tally::default(),
            look_ahead,
            most_ahead,
        };
        for w in 0..workers {
            let join = if w == 0 { 0 } else { sim.rng.below(5_000) };
            sim.push(join, Event::Poll(w));
        }
        sim
    }

    fn push(&mut self, at: u64, event: Event) {
        self.seq += 1;
        self.queue.push(Reverse((at, self.seq, event)));
    }

    /// The worker asks for work and heartbeats; it may crash, lose the reply or stall.
    fn poll(&mut self, w: usize, now: u64) -> Result<Next, String> {
        if self.workers[w].stopped {
            // A blocklisted worker restarted by its operator: registers again with its key.
            if self.rng.chance(30) {
                match self.scheduler.register_keyed(now, key_of(w)) {
                    Err(Refusal::KeyCaught { .. }) => self.tally.refused_again += 1,
                    other => return Err(format!("a caught worker registered again: {other:?}")),
                }
            }
            return Ok(Next::Skip);
        }
        if self.workers[w].crashed {
            if self.rng.chance(5) {
                // Restarted after a crash: same key, a new registration.
                let worker = &mut self.workers[w];
                (worker.crashed, worker.id, worker.generation) = (false, None, worker.generation + 1);
                worker.tracing.clear();
                self.push(now + 100, Event::Poll(w));
            } else {
                self.push(now + 1_000, Event::Poll(w));
            }
            return Ok(Next::Skip);
        }
        if w > 0 && self.rng.chance(2) {
            self.workers[w].crashed = true; // a crash: its leases must expire
            self.push(now + 1_000, Event::Poll(w));
            return Ok(Next::Skip);
        }
        let id = match self.workers[w].id {
            Some(id) => id,
            None => match self.scheduler.register_keyed(now, key_of(w)) {
                Ok(id) => {
                    self.workers[w].id = Some(id);
                    id
                }
                Err(Refusal::KeyCaught { .. }) => {
                    self.workers[w].stopped = true;
                    return Ok(Next::Skip);
                }
                Err(why) => return Err(why.to_string()),
            },
        };
        if self.rng.chance(3) {
            // A flood of registrations that never lease (a leaked token): it may evict idle workers.
            for _ in 0..30 {
                let _ = self.scheduler.register(now);
            }
        }
        let working = self.workers[w].tracing.clone();
        let max = 1 + self.rng.below(2) as usize;
        let floor = self.scheduler.frame_floor();
        let grant = match self.scheduler.lease(id, max, &working, now) {
            Ok(grant) => grant,
            Err(Refusal::UnknownWorker(_)) => {
                // Evicted while idle: register again, dropping what it held, as the worker does.
                self.tally.reregistered += 1;
                let worker = &mut self.workers[w];
                (worker.id, worker.generation) = (None, worker.generation + 1);
                worker.tracing.clear();
                self.push(now + 100, Event::Poll(w));
                return Ok(Next::Skip);
            }
            Err(Refusal::Blocklisted { .. }) => {
                self.workers[w].stopped = true; // told why: it exits
                self.push(now + 500, Event::Poll(w));
                return Ok(Next::Skip);
            }
            Err(why) => return Err(why.to_string()),
        };
        self.check_look_ahead(floor, &grant.batches)?;
        if grant.done {
            return Ok(Next::Skip); // the worker exits
        }
        self.workers[w].tracing.retain(|b| !grant.cancelled.contains(b));
        if self.rng.chance(10) {
            // The reply is lost: the lease exists but the worker never hears of it.
        } else {
            for b in grant.batches {
                self.workers[w].tracing.push(b);
                let stall = if self.workers[w].stalls && self.rng.chance(40) { 3 * self.lease } else { 0 };
                let at = now + 50 + self.rng.below(800) + stall;
                self.push(at, Event::Finish(w, b, self.workers[w].generation));
            }
        }
        // Heartbeat well within the lease (a stalled worker's heartbeats stop with it).
        let gap =
            if self.workers[w].stalls && self.rng.chance(20) { 2 * self.lease } else { 200 + self.rng.below(200) };
        self.push(now + gap, Event::Poll(w));
        Ok(Next::Check)
    }

    /// No batch handed out ends more than the look-ahead past the lowest frame held.
    fn check_look_ahead(&self, floor: Option<usize>, batches: &[u64]) -> Result<(), String> {
        let (Some(look), Some(floor), Some(most)) = (&self.look_ahead, floor, self.most_ahead) else { return Ok(()) };
        for &b in batches {
            let end = look.spans[b as usize].0 + look.spans[b as usize].1;
            if end > floor + most {
                return Err(format!("batch {b} ends at frame {end}, past {floor} + {most}"));
            }
        }
        Ok(())
    }

    /// With `percent` chance, the frames already final are written (the serve loop's part).
    fn maybe_write_frames(&mut self, percent: u64) {
        if let Some(done) = self.scheduler.frames_final().filter(|_| self.rng.chance(percent)) {
            // Frames are written in order and never taken back (the rolling sum's rule).
            self.written = self.written.max(done);
            self.scheduler.set_frames_written(self.written);
        }
    }

    /// The worker finished tracing: its result may be lost, delayed or sent twice.
    fn finish(&mut self, w: usize, b: u64, generation: u32, now: u64) -> Next {
        let worker = &mut self.workers[w];
        if worker.crashed || worker.stopped || generation != worker.generation {
            return Next::Skip;
        }
        worker.tracing.retain(|x| *x != b);
        worker.traced += 1;
        let wrong = worker.corrupt_every.is_some_and(|k| worker.traced % k == 0);
        let digest = if wrong { wrong_digest(b, w) } else { digest_of(b) };
        if self.rng.chance(10) {
            return Next::Skip; // the result is lost on the way
        }
        let at = now + self.rng.below(300);
        self.push(at, Event::Arrive(w, b, generation, digest));
        if self.rng.chance(10) {
            let at = now + self.rng.below(3_000);
            self.push(at, Event::Arrive(w, b, generation, digest)); // retried / duplicated
        }
        Next::Check
    }

    /// A result arrives: merged once (audited in probation or when sampled), dropped as a
    /// duplicate, confirming or disputing an audit.
    fn arrive(&mut self, w: usize, b: u64, generation: u32, digest: Digest, now: u64) -> Result<Next, String> {
        if generation != self.workers[w].generation {
            return Ok(Next::Skip); // traced before it was evicted: dropped with its session
        }
        let Some(id) = self.workers[w].id else { return Ok(Next::Skip) };
        let sampled = self.rng.below(100) < self.audit_percent;
        let opened = self.scheduler.counts().audits_opened;
        let within_budget = self.chosen_audits < self.scheduler.config().max_audits;
        match self.scheduler.submit_sampled(id, b, digest, sampled, now) {
            Verdict::Merge => {
                let audited = self.scheduler.counts().audits_opened > opened;
                let index = self.merges_by_worker.entry(w).or_default();
                *index += 1;
                let chosen = *index <= self.probation || sampled;
                self.chosen_audits += (chosen && within_budget) as u64;
                if audited != (chosen && within_budget) && !self.caught_workers.contains(&w) {
                    // (A restarted worker keeps its identity's count: the check is per key.)
                    return Err(format!("merge {index} of worker {w}: audited {audited}, sampled {sampled}"));
                }
                let identity = self.scheduler.identity(id).ok_or("a merge from an unknown worker")?;
                self.sum.entry(b).or_default().push(Merged { worker: w, identity, digest, audited, kept_final: false });
                // The frames made final are written, at once or a little later.
                self.maybe_write_frames(70);
            }
            Verdict::Duplicate | Verdict::Confirmed | Verdict::Disputed => {}
            // Evicted after its lease on `b` expired, or blocklisted meanwhile.
            Verdict::Refused(Refusal::UnknownWorker(_) | Refusal::Blocklisted { .. }) => {}
            Verdict::Refused(why) => return Err(format!("honest result refused: {why}")),
        }
        Ok(Next::Check)
    }

    /// The coordinator's loop: it traces disputes and audits nobody else takes (the truth).
    fn coordinator_audits(&mut self, now: u64) -> Result<(), String> {
        while let Some(batch) = self.scheduler.take_audit(now) {
            self.tally.audits += 1;
            for caught in self.scheduler.settle(batch, digest_of(batch)) {
                self.take_out(&caught)?;
            }
        }
        Ok(())
    }

    /// A caught identity's results leave the simulated sum where their frames are all held, with
    /// those of every identity of its ledger shard (as `Sum::take_out` does, `ledger::shard_of`;
    /// the others' frames were written: final); their batches go back to pending. Only a
    /// corrupting worker may be caught, and never one whose audited result's frames were written.
    fn take_out(&mut self, caught: &Caught) -> Result<(), String> {
        let w = (0..self.workers.len()).find(|&w| key_of(w) == caught.key).ok_or("an unknown identity was caught")?;
        if self.workers[w].corrupt_every.is_none() {
            return Err(format!("honest worker {w} caught: {}", caught.reason));
        }
        self.tally.caught += 1;
        self.caught_workers.insert(w);
        let first_frame = |b: u64| self.look_ahead.as_ref().map_or(usize::MAX, |l| l.spans[b as usize].0);
        let written = self.written;
        let shard = shard_of(caught.identity);
        let mut taken: Vec<(u64, u32)> = Vec::new();
        for (&batch, results) in self.sum.iter_mut() {
            let revocable = first_frame(batch) >= written;
            for m in results.iter_mut().filter(|m| m.worker == w) {
                m.kept_final = !revocable;
            }
            let (out, kept) = results.drain(..).partition(|m| revocable && shard_of(m.identity) == shard);
            *results = kept;
            taken.extend(out.iter().map(|m: &Merged| (batch, m.identity)));
        }
        let own: Vec<u64> = taken.iter().filter(|t| t.1 == caught.identity).map(|t| t.0).collect();
        let listed: BTreeSet<u64> = caught.batches.iter().copied().collect();
        if let Some(b) = own.iter().find(|b| !listed.contains(b)) {
            return Err(format!("worker {w} caught: the sum held batch {b}, the scheduler did not list it"));
        }
        self.tally.revoked += own.len() as u64;
        self.tally.shard_mates += (taken.len() - own.len()) as u64;
        self.tally.kept_final += (caught.batches.len() - own.len()) as u64;
        self.scheduler.reopen(&taken);
        Ok(())
    }

    /// Runs events until the job is done or the queue runs dry.
    fn run_events(&mut self) -> Result<(), String> {
        let mut steps = 0;
        while let Some(Reverse((now, _, event))) = self.queue.pop() {
            steps += 1;
            if steps > 200_000 || now > 10_000_000 {
                return Err(format!("no progress: {:?}", self.scheduler.counts()));
            }
            let next = match event {
                Event::Poll(w) => self.poll(w, now)?,
                Event::Finish(w, b, generation) => self.finish(w, b, generation, now),
                Event::Arrive(w, b, generation, digest) => self.arrive(w, b, generation, digest, now)?,
            };
            self.coordinator_audits(now)?;
            if matches!(next, Next::Skip) {
                continue;
            }
            if self.scheduler.is_done() {
                break;
            }
            self.maybe_write_frames(5);
            // Keep one worker alive so the job can finish: worker 0 never crashes; if every
            // worker stopped polling, a late joiner arrives.
            if self.queue.is_empty() {
                self.workers.push(SimWorker::new(None));
                let w = self.workers.len() - 1;
                self.push(now + 100, Event::Poll(w));
            }
        }
        Ok(())
    }

    /// The invariants at the end of a schedule.
    fn check(&mut self) -> Result<(), String> {
        if !self.scheduler.is_done() {
            return Err(format!("not done: {:?}", self.scheduler.counts()));
        }
        if let Some(why) = self.scheduler.failure() {
            return Err(format!("failed: {why}"));
        }
        for b in 0..self.batches as u64 {
            let results = self.sum.get(&b).map_or(&[][..], |v| &v[..]);
            if results.len() != 1 {
                return Err(format!("batch {b} merged {} times", results.len()));
            }
            let one = &results[0];
            if one.digest != digest_of(b) {
                if one.audited {
                    return Err(format!("batch {b}: an audited wrong result from worker {} stayed", one.worker));
                }
                if self.caught_workers.contains(&one.worker) && !one.kept_final {
                    return Err(format!("batch {b}: a caught worker {}'s result stayed in held frames", one.worker));
                }
                self.tally.escaped += 1;
            }
        }
        let id = self.scheduler.register(0).unwrap();
        let grant = self.scheduler.lease(id, 1, &[], u64::MAX / 2).unwrap();
        if !grant.done || !grant.batches.is_empty() {
            return Err("a finished job still leases work".into());
        }
        Ok(())
    }
}

/// A look-ahead over `batches` batches of 1-3 frames each reaching 0-2 frames either side.
fn random_look_ahead(rng: &mut Rng, batches: usize) -> LookAhead {
    let (per_batch, reach) = (1 + rng.below(3) as usize, rng.below(3) as usize);
    let frames = batches * per_batch;
    let spans = (0..batches)
        .map(|b| {
            let (lo, hi) = ((b * per_batch).saturating_sub(reach), ((b + 1) * per_batch + reach).min(frames));
            (lo, hi - lo)
        })
        .collect();
    let batches_per_worker = 1 + rng.below(4) as usize;
    LookAhead { spans, frames_per_batch: per_batch as f64, batches_per_worker, cap_frames: rng.below(12) as usize }
}

/// Runs one schedule and checks its invariants.
fn run(seed: u64, tally: &mut Tally) -> Result<(), String> {
    let mut sim = Sim::new(seed);
    let outcome = sim.run_events().and_then(|()| sim.check());
    let t = &sim.tally;
    tally.reregistered += t.reregistered;
    tally.caught += t.caught;
    tally.refused_again += t.refused_again;
    tally.revoked += t.revoked;
    tally.shard_mates += t.shard_mates;
    tally.kept_final += t.kept_final;
    tally.audits += t.audits;
    tally.escaped += t.escaped;
    outcome
}

#[test]
fn ten_thousand_fault_schedules_keep_every_invariant() {
    let (mut failures, mut tally) = (Vec::new(), Tally::default());
    for seed in 0..10_000 {
        if let Err(why) = run(seed, &mut tally) {
            failures.push(format!("seed {seed}: {why}"));
        }
    }
    eprintln!(
        "10,000 schedules: {} re-registrations after eviction, {} identities caught, {} refused registering \
         again, {} batches taken back out ({} more of honest identities sharing a caught one's ledger shard), {} results of caught identities kept (their frames written), {} audits \
         traced by the coordinator, {} wrong results escaped (unaudited, after probation, or final)",
        tally.reregistered,
        tally.caught,
        tally.refused_again,
        tally.revoked,
        tally.shard_mates,
        tally.kept_final,
        tally.audits,
        tally.escaped
    );
    assert!(tally.reregistered > 100, "floods evicted idle workers only {} times", tally.reregistered);
    assert!(tally.caught > 500 && tally.refused_again > 100 && tally.revoked > 500, "corruption was rarely caught");
    assert!(tally.shard_mates > 50, "catches rarely shared a shard with honest identities");
    assert!(
        failures.is_empty(),
        "{} schedules broke an invariant:\n{}",
        failures.len(),
        failures[..failures.len().min(10)].join("\n")
    );
}

#[test]
fn a_batch_that_is_lost_everywhere_fails_the_job_clearly() {
    let config = Config { lease_millis: 100, max_attempts: 3, ..Config::default() };
    let mut scheduler = Scheduler::new(2, config);
    let mut now = 0;
    for _ in 0..10 {
        let w = scheduler.register(now).unwrap();
        let _ = scheduler.lease(w, 1, &[], now).unwrap(); // leased, then the worker vanishes
        now += 1_000;
        scheduler.expire(now);
    }
    let failure = scheduler.failure().expect("the job failed");
    assert!(matches!(failure, JobFailure::BatchLost { times: 4, .. }), "{failure:?}");
    let why = failure.to_string();
    assert!(why.contains("batch") && why.contains("giving up"), "{why}");
}

#[test]
fn results_are_refused_unless_leased_and_mismatches_blocklist() {
    let mut s = Scheduler::new(3, Config::default());
    let (a, b) = (s.register(0).unwrap(), s.register(0).unwrap());
    assert_eq!(
        s.submit(a, 0, digest_of(0)),
        Verdict::Refused(Refusal::NotLeased { worker: a, batch: 0 }),
        "never leased"
    );
    assert_eq!(s.submit(a, 99, digest_of(0)), Verdict::Refused(Refusal::UnknownBatch(99)), "unknown batch");
    let grant = s.lease(a, 1, &[], 0).unwrap();
    assert_eq!(grant.batches, vec![0]);
    assert_eq!(
        s.submit(b, 0, digest_of(0)),
        Verdict::Refused(Refusal::NotLeased { worker: b, batch: 0 }),
        "leased to another"
    );
    assert_eq!(s.submit(a, 0, digest_of(0)), Verdict::Merge);
    assert_eq!(s.submit(a, 0, digest_of(0)), Verdict::Duplicate);
    // b takes batch 1 and 2, a speculative copy of nothing (0 is done); then b lies about 0?
    let grant = s.lease(b, 3, &[], 0).unwrap();
    assert_eq!(grant.batches, vec![1, 2]);
    assert_eq!(s.submit(b, 1, digest_of(1)), Verdict::Merge);
    let grant = s.lease(a, 1, &[], 1_000).unwrap();
    assert!(grant.batches.is_empty(), "no speculation before speculate_after_millis");
    let grant = s.lease(a, 1, &[], 20_000).unwrap();
    assert_eq!(grant.batches, vec![2], "a straggler is re-leased speculatively");
    assert_eq!(s.submit(a, 2, digest_of(2)), Verdict::Merge);
    assert_eq!(s.submit(b, 2, digest_of(7)), Verdict::Disputed);
    let caught = s.settle(2, digest_of(2));
    assert_eq!(caught.len(), 1, "the coordinator's trace says b was wrong");
    assert_eq!(caught[0].batches, vec![1], "b's merged batch is listed to be taken back out");
    assert!(s.is_blocklisted(b));
    assert!(matches!(s.lease(b, 1, &[], 20_000), Err(Refusal::Blocklisted { worker, .. }) if worker == b));
    assert_eq!(s.lease(99, 1, &[], 20_000), Err(Refusal::UnknownWorker(99)));
    assert!(s.is_done());
}

/// Streaming frames: batches are leased in id order only as far as the look-ahead reaches past
/// the lowest frame still held; a straggler on that frame stops the others at the limit (so the
/// span held, and the coordinator's memory, cannot grow) until it is copied speculatively.
#[test]
fn the_look_ahead_bounds_the_span_and_a_straggler_is_copied() {
    let spans: Vec<(usize, usize)> =
        (0..100).map(|b: usize| (b.saturating_sub(1), if b == 0 { 2 } else { 3 })).collect();
    let config = Config { lease_millis: 60_000, speculate_after_millis: 5_000, ..Config::default() };
    let look = LookAhead { spans, frames_per_batch: 1.0, batches_per_worker: 4, cap_frames: 10 };
    let mut s = Scheduler::with_look_ahead(config, look);
    let (slow, fast) = (s.register(0).unwrap(), s.register(0).unwrap());
    assert_eq!(s.lease(slow, 1, &[], 0).unwrap().batches, vec![0]);
    // Two workers alive x 4 batches x 1 frame + a span of 3 = 11, capped at 10 frames past frame 0.
    assert_eq!(s.look_ahead_frames(2), Some(10));
    let mut leased = Vec::new();
    for t in 1..20 {
        let grant = s.lease(fast, 1, &[], t).unwrap();
        for &b in &grant.batches {
            assert_eq!(s.submit(fast, b, digest_of(b)), Verdict::Merge);
        }
        leased.extend(grant.batches);
    }
    assert_eq!(leased, (1..=8).collect::<Vec<_>>(), "batches ending past frame 10 wait for batch 0");
    assert_eq!(s.frames_final(), Some(0));
    let grant = s.lease(fast, 1, &[], 6_000).unwrap();
    assert_eq!(grant.batches, vec![0], "the straggler holding the lowest frame is copied");
    assert_eq!(s.submit(fast, 0, digest_of(0)), Verdict::Merge);
    assert_eq!(s.frames_final(), Some(8));
    assert!(s.lease(fast, 1, &[], 6_001).unwrap().batches.is_empty(), "frames 0..8 are not written yet");
    s.set_frames_written(8);
    assert_eq!(s.lease(fast, 1, &[], 6_002).unwrap().batches, vec![9]);
    // A merge that overflowed takes its verdict back: the batch's frames are not final after all.
    assert_eq!(s.submit(fast, 9, digest_of(9)), Verdict::Merge);
    assert_eq!(s.frames_final(), Some(9));
    s.revoke(9);
    assert_eq!(s.frames_final(), Some(8), "the look-ahead counts from the revoked batch again");
    assert_eq!(s.lease(fast, 1, &[], 6_003).unwrap().batches, vec![9], "the revoked batch is leased again");
}

/// A flood of registrations that never lease (4,095 of them once filled the table for good, so
/// real workers were refused and the job never finished): a real worker still registers at
/// once (the longest silent worker holding nothing makes room, never one holding a batch), and
/// the flood is forgotten after `evict_after_millis` without a call.
#[test]
fn a_flood_of_idle_registrations_never_keeps_real_workers_out() {
    let config = Config { max_workers: 4096, lease_millis: 1_000, evict_after_millis: 3_000, ..Config::default() };
    let mut s = Scheduler::new(2, config);
    let holder = s.register(0).unwrap();
    assert_eq!(s.lease(holder, 1, &[], 0).unwrap().batches, vec![0]);
    for _ in 0..4095 {
        s.register(1).unwrap();
    }
    assert_eq!(s.counts().workers, 4096, "the table is full");
    let real = s.register(2).expect("a real worker gets in while the table is full");
    assert_eq!(s.lease(real, 1, &[], 2).unwrap().batches, vec![1]);
    assert_eq!(s.submit(real, 1, digest_of(1)), Verdict::Merge);
    // The holder, registered first (the longest silent), kept its place and its lease.
    assert!(s.lease(holder, 0, &[0], 900).is_ok(), "the holder was evicted");
    // Once the flood has been silent for `evict_after_millis`, it is forgotten; the two stay.
    assert!(s.lease(holder, 0, &[0], 1_800).is_ok() && s.lease(real, 0, &[], 1_800).is_ok());
    s.expire(3_500);
    assert_eq!(s.counts().workers, 2, "the flood is evicted, the holder and the real worker stay");
    assert_eq!(s.submit(holder, 0, digest_of(0)), Verdict::Merge);
    assert!(s.is_done());
}

/// Probation: an identity's first result is audited by a worker of another identity only (two
/// workers of one key never audit each other), and with no other identity about, the
/// coordinator takes it at once; a sampled result after probation is audited too.
#[test]
fn audits_go_to_another_identity_or_the_coordinator() {
    let config = Config { probation: 1, audit_wait_millis: 5_000, ..Config::default() };
    let mut s = Scheduler::new(4, config);
    let (a1, a2) = (s.register_keyed(0, key_of(1)).unwrap(), s.register_keyed(0, key_of(1)).unwrap());
    assert_eq!(s.lease(a1, 1, &[], 0).unwrap().batches, vec![0]);
    assert_eq!(s.submit_sampled(a1, 0, digest_of(0), false, 0), Verdict::Merge);
    assert!(!s.is_done());
    assert_eq!(s.lease(a2, 1, &[], 1).unwrap().batches, vec![1], "a2 shares a1's key: no audit for it");
    assert_eq!(s.take_audit(2), Some(0), "no other identity: the coordinator audits at once");
    assert!(s.settle(0, digest_of(0)).is_empty());
    let b = s.register_keyed(3, key_of(2)).unwrap();
    assert_eq!(s.submit_sampled(a2, 1, digest_of(1), true, 3), Verdict::Merge, "after probation, sampled");
    assert_eq!(s.take_audit(4), None, "another identity exists and the audit is fresh");
    assert_eq!(s.lease(b, 1, &[], 5).unwrap().batches, vec![1], "the audit comes before pending work");
    assert_eq!(s.submit_sampled(b, 1, digest_of(1), false, 6), Verdict::Confirmed);
    assert_eq!(s.counts().audits_open, 0);
}

/// Streaming frames with verification: a merged result under audit keeps its frames from being
/// final (they may not be written while the result may still be taken back); a caught identity's
/// batches go back to pending only where the sum took them back (`reopen`), and the frames
/// before them stop being final again.
#[test]
fn an_open_audit_keeps_its_frames_from_being_final() {
    let look = LookAhead {
        spans: (0..4).map(|b| (b, 1)).collect(),
        frames_per_batch: 1.0,
        batches_per_worker: 4,
        cap_frames: 8,
    };
    let config = Config { probation: 1, audit_wait_millis: 1_000, max_batches_per_worker: 4, ..Config::default() };
    let mut s = Scheduler::with_look_ahead(config, look);
    let (a, b) = (s.register_keyed(0, key_of(1)).unwrap(), s.register_keyed(0, key_of(2)).unwrap());
    assert_eq!(s.lease(a, 2, &[], 0).unwrap().batches, vec![0, 1]);
    assert_eq!(s.lease(b, 2, &[], 0).unwrap().batches, vec![2, 3]);
    assert_eq!(s.submit_sampled(a, 0, digest_of(0), false, 1), Verdict::Merge, "a's first: audited");
    assert_eq!(s.submit_sampled(b, 2, wrong_digest(2, 2), false, 1), Verdict::Merge, "b's first: audited");
    assert_eq!(s.submit_sampled(a, 1, digest_of(1), false, 1), Verdict::Merge);
    assert_eq!(s.submit_sampled(b, 3, digest_of(3), false, 1), Verdict::Merge);
    assert_eq!(s.frames_final(), Some(0), "batch 0's audit is open: frame 0 is not final");
    assert_eq!(s.lease(b, 1, &[], 2).unwrap().batches, vec![0], "b audits a's batch 0");
    assert_eq!(s.submit_sampled(b, 0, digest_of(0), false, 3), Verdict::Confirmed);
    assert_eq!(s.frames_final(), Some(2), "batch 2's audit is still open");
    s.set_frames_written(2);
    assert_eq!(s.take_audit(2_000), Some(2), "nobody took b's audit in time: the coordinator traces it");
    let caught = s.settle(2, digest_of(2));
    assert_eq!((caught.len(), caught[0].batches.clone()), (1, vec![2, 3]));
    s.reopen(&caught[0].batches.iter().map(|&b| (b, caught[0].identity)).collect::<Vec<_>>());
    assert_eq!(s.frames_final(), Some(2), "batches 2 and 3 are pending again");
    assert!(!s.is_done());
    assert_eq!(s.lease(a, 2, &[], 2_001).unwrap().batches, vec![2, 3]);
    assert_eq!(s.submit(a, 2, digest_of(2)), Verdict::Merge);
    assert_eq!(s.submit(a, 3, digest_of(3)), Verdict::Merge);
    assert!(s.is_done());
    assert_eq!(s.frames_final(), Some(4));
}
