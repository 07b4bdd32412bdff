//! A deterministic simulation of the batch scheduler: a fake clock and network, and a seeded
//! fault schedule per run — lost replies, lost and duplicated results, delays, stalls longer
//! than a lease, crashes and restarts (a restarted worker registers again with its key), late
//! joiners, floods of registrations that never lease (which evict idle workers; those register
//! again, as the real worker does on "unknown worker"), and corrupting workers (every K-th
//! result of theirs has wrong bits) against probation, sampled audits and the coordinator's own
//! trace. Ten thousand schedules; after each, the invariants: every batch summed exactly once;
//! only verified bits in the sum (a wrong result survives only if it was merged after its
//! identity's probation, not sampled, and its identity was never caught); a caught identity
//! leaves nothing in the sum and is refused when it registers again; no honest worker caught;
//! the scheduler says done.

use relight_cluster::scheduler::{Caught, Config, Digest, Scheduler, Verdict, WorkerKey};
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

impl SimWorker {
    fn new(corrupt_every: Option<u64>, stalls: bool) -> SimWorker {
        SimWorker {
            id: None,
            tracing: vec![],
            crashed: false,
            stalls,
            generation: 0,
            corrupt_every,
            traced: 0,
            stopped: false,
        }
    }
}

/// What the schedules did, over all of them (to show the faults were felt).
#[derive(Default)]
struct Tally {
    reregistered: u64,
    caught: u64,
    refused_again: u64,
    revoked: u64,
    audits: u64,
    /// Wrong results that survived (merged after probation, not sampled, never caught).
    escaped: u64,
    /// Schedules with a corrupting worker whose probation covered its first wrong result.
    certain: u64,
}

/// One merged result in the simulated sum.
#[derive(Clone, Debug)]
struct Merged {
    worker: usize,
    digest: Digest,
    /// Whether the scheduler opened an audit for it (probation or sampled).
    audited: bool,
}

/// Runs one schedule.
fn run(seed: u64, tally: &mut Tally) -> Result<(), String> {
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
    let mut scheduler = Scheduler::new(batches, config);
    // Worker 0 is honest and never crashes (the job can always finish); others may corrupt.
    let mut sim: Vec<SimWorker> = (0..workers)
        .map(|w| {
            let corrupt = (w > 0 && rng.chance(25)).then(|| 1 + rng.below(4));
            SimWorker::new(corrupt, w > 0 && rng.chance(30))
        })
        .collect();
    if sim.iter().any(|w| w.corrupt_every.is_some_and(|k| k <= probation)) {
        tally.certain += 1;
    }
    let mut queue: BinaryHeap<Reverse<(u64, u64, Event)>> = BinaryHeap::new();
    let mut seq = 0u64;
    let mut push = |queue: &mut BinaryHeap<Reverse<(u64, u64, Event)>>, at: u64, e: Event| {
        seq += 1;
        queue.push(Reverse((at, seq, e)));
    };
    for w in 0..workers {
        let join = if w == 0 { 0 } else { rng.below(5_000) };
        push(&mut queue, join, Event::Poll(w));
    }
    // The simulated sum: per batch, the results merged and not taken out.
    let mut sum: BTreeMap<u64, Vec<Merged>> = BTreeMap::new();
    let mut merges_by_worker: BTreeMap<usize, u64> = BTreeMap::new();
    let mut caught_workers: BTreeSet<usize> = BTreeSet::new();
    let mut chosen_audits = 0u64;
    let mut steps = 0;
    while let Some(Reverse((now, _, event))) = queue.pop() {
        steps += 1;
        if steps > 200_000 || now > 10_000_000 {
            return Err(format!("no progress: {:?}", scheduler.counts()));
        }
        match event {
            Event::Poll(w) => {
                if sim[w].stopped {
                    // A blocklisted worker restarted by its operator: registers again with its key.
                    if rng.chance(30) {
                        match scheduler.register_keyed(now, key_of(w)) {
                            Err(why) if why.starts_with("blocklisted") => tally.refused_again += 1,
                            other => return Err(format!("a caught worker registered again: {other:?}")),
                        }
                    }
                    continue;
                }
                if sim[w].crashed {
                    if rng.chance(5) {
                        // Restarted after a crash: same key, a new registration.
                        (sim[w].crashed, sim[w].id) = (false, None);
                        sim[w].generation += 1;
                        sim[w].tracing.clear();
                        push(&mut queue, now + 100, Event::Poll(w));
                    } else {
                        push(&mut queue, now + 1_000, Event::Poll(w));
                    }
                    continue;
                }
                if w > 0 && rng.chance(2) {
                    sim[w].crashed = true; // a crash: its leases must expire
                    push(&mut queue, now + 1_000, Event::Poll(w));
                    continue;
                }
                let id = match sim[w].id {
                    Some(id) => id,
                    None => match scheduler.register_keyed(now, key_of(w)) {
                        Ok(id) => {
                            sim[w].id = Some(id);
                            id
                        }
                        Err(why) if why.starts_with("blocklisted") => {
                            sim[w].stopped = true;
                            continue;
                        }
                        Err(why) => return Err(why),
                    },
                };
                if rng.chance(3) {
                    // A flood of registrations that never lease (a leaked token): it may evict idle workers.
                    for _ in 0..30 {
                        let _ = scheduler.register(now);
                    }
                }
                let working = sim[w].tracing.clone();
                let grant = match scheduler.lease(id, 1 + rng.below(2) as usize, &working, now) {
                    Ok(grant) => grant,
                    Err(why) if why.starts_with("unknown worker") => {
                        // Evicted while idle: register again, dropping what it held, as the worker does.
                        tally.reregistered += 1;
                        let worker = &mut sim[w];
                        (worker.id, worker.generation) = (None, worker.generation + 1);
                        worker.tracing.clear();
                        push(&mut queue, now + 100, Event::Poll(w));
                        continue;
                    }
                    Err(why) if why.contains("blocklisted") => {
                        sim[w].stopped = true; // told why: it exits
                        push(&mut queue, now + 500, Event::Poll(w));
                        continue;
                    }
                    Err(why) => return Err(why),
                };
                if grant.done {
                    continue; // the worker exits
                }
                sim[w].tracing.retain(|b| !grant.cancelled.contains(b));
                if rng.chance(10) {
                    // The reply is lost: the lease exists but the worker never hears of it.
                } else {
                    for b in grant.batches {
                        sim[w].tracing.push(b);
                        let stall = if sim[w].stalls && rng.chance(40) { 3 * lease } else { 0 };
                        push(&mut queue, now + 50 + rng.below(800) + stall, Event::Finish(w, b, sim[w].generation));
                    }
                }
                // Heartbeat well within the lease (a stalled worker's heartbeats stop with it).
                let gap = if sim[w].stalls && rng.chance(20) { 2 * lease } else { 200 + rng.below(200) };
                push(&mut queue, now + gap, Event::Poll(w));
            }
            Event::Finish(w, b, generation) => {
                if sim[w].crashed || sim[w].stopped || generation != sim[w].generation {
                    continue;
                }
                sim[w].tracing.retain(|x| *x != b);
                sim[w].traced += 1;
                let wrong = sim[w].corrupt_every.is_some_and(|k| sim[w].traced % k == 0);
                let digest = if wrong { wrong_digest(b, w) } else { digest_of(b) };
                if rng.chance(10) {
                    continue; // the result is lost on the way
                }
                push(&mut queue, now + rng.below(300), Event::Arrive(w, b, generation, digest));
                if rng.chance(10) {
                    push(&mut queue, now + rng.below(3_000), Event::Arrive(w, b, generation, digest));
                    // retried / duplicated
                }
            }
            Event::Arrive(w, b, generation, digest) => {
                if generation != sim[w].generation {
                    continue; // traced before it was evicted: dropped with its session
                }
                let Some(id) = sim[w].id else { continue };
                let sampled = rng.below(100) < audit_percent;
                let opened = scheduler.counts().audits_opened;
                let within_budget = chosen_audits < scheduler.config().max_audits;
                match scheduler.submit_sampled(id, b, digest, sampled, now) {
                    Verdict::Merge => {
                        let audited = scheduler.counts().audits_opened > opened;
                        let index = merges_by_worker.entry(w).or_default();
                        *index += 1;
                        let chosen = *index <= probation || sampled;
                        chosen_audits += (chosen && within_budget) as u64;
                        if audited != (chosen && within_budget) && !caught_workers.contains(&w) {
                            // (A restarted worker keeps its identity's count: the check is per key.)
                            return Err(format!("merge {index} of worker {w}: audited {audited}, sampled {sampled}"));
                        }
                        sum.entry(b).or_default().push(Merged { worker: w, digest, audited });
                    }
                    Verdict::Duplicate | Verdict::Confirmed | Verdict::Disputed => {}
                    // Evicted after its lease on `b` expired, or blocklisted meanwhile.
                    Verdict::Refused(why) if why.starts_with("unknown worker") || why.contains("blocklisted") => {}
                    Verdict::Refused(why) => return Err(format!("honest result refused: {why}")),
                }
            }
        }
        // The coordinator's loop: it traces disputes and audits nobody else takes (the truth).
        while let Some(batch) = scheduler.take_audit(now) {
            tally.audits += 1;
            for caught in scheduler.settle(batch, digest_of(batch)) {
                take_out(&caught, &mut sum, &mut caught_workers, &sim, tally)?;
            }
        }
        if scheduler.is_done() {
            break;
        }
        // Keep one worker alive so the job can finish: worker 0 never crashes; if every
        // worker stopped polling, a late joiner arrives.
        if queue.is_empty() {
            sim.push(SimWorker::new(None, false));
            let w = sim.len() - 1;
            push(&mut queue, now + 100, Event::Poll(w));
        }
    }
    if !scheduler.is_done() {
        return Err(format!("not done: {:?}", scheduler.counts()));
    }
    if let Some(why) = scheduler.failure() {
        return Err(format!("failed: {why}"));
    }
    check_sum(batches, &sum, &caught_workers, tally)?;
    let id = scheduler.register(0).unwrap();
    let grant = scheduler.lease(id, 1, &[], u64::MAX / 2).unwrap();
    if !grant.done || !grant.batches.is_empty() {
        return Err("a finished job still leases work".into());
    }
    Ok(())
}

/// A caught identity's results leave the simulated sum: exactly the batches the scheduler sent
/// back to pending. Only a corrupting worker may be caught.
fn take_out(
    caught: &Caught,
    sum: &mut BTreeMap<u64, Vec<Merged>>,
    caught_workers: &mut BTreeSet<usize>,
    sim: &[SimWorker],
    tally: &mut Tally,
) -> Result<(), String> {
    let w = (0..sim.len()).find(|&w| key_of(w) == caught.key).ok_or("an unknown identity was caught")?;
    if sim[w].corrupt_every.is_none() {
        return Err(format!("honest worker {w} caught: {}", caught.reason));
    }
    tally.caught += 1;
    caught_workers.insert(w);
    let mut taken: Vec<u64> = Vec::new();
    for (&batch, results) in sum.iter_mut() {
        let before = results.len();
        results.retain(|m| m.worker != w);
        taken.extend(std::iter::repeat_n(batch, before - results.len()));
    }
    tally.revoked += taken.len() as u64;
    let mut revoked = caught.batches.clone();
    revoked.sort_unstable();
    if taken != revoked {
        return Err(format!("worker {w} caught: the sum held {taken:?}, the scheduler revoked {revoked:?}"));
    }
    Ok(())
}

/// Every batch once; a wrong result only where the guarantee allows it (merged after its
/// identity's probation, not sampled, its identity never caught).
fn check_sum(
    batches: usize,
    sum: &BTreeMap<u64, Vec<Merged>>,
    caught: &BTreeSet<usize>,
    tally: &mut Tally,
) -> Result<(), String> {
    for b in 0..batches as u64 {
        let results = sum.get(&b).map_or(&[][..], |v| &v[..]);
        if results.len() != 1 {
            return Err(format!("batch {b} merged {} times", results.len()));
        }
        let one = &results[0];
        if one.digest != digest_of(b) {
            if one.audited {
                return Err(format!("batch {b}: an audited wrong result from worker {} stayed in the sum", one.worker));
            }
            if caught.contains(&one.worker) {
                return Err(format!("batch {b}: a caught worker {}'s result stayed in the sum", one.worker));
            }
            tally.escaped += 1;
        }
    }
    Ok(())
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
         again, {} batches taken back out, {} audits traced by the coordinator, {} wrong results escaped \
         (unaudited, after probation), {} schedules certain (K <= probation)",
        tally.reregistered,
        tally.caught,
        tally.refused_again,
        tally.revoked,
        tally.audits,
        tally.escaped,
        tally.certain
    );
    assert!(tally.reregistered > 100, "floods evicted idle workers only {} times", tally.reregistered);
    assert!(tally.caught > 500 && tally.refused_again > 100 && tally.revoked > 500, "corruption was rarely caught");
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
    let why = scheduler.failure().expect("the job failed");
    assert!(why.contains("batch") && why.contains("giving up"), "{why}");
}

#[test]
fn results_are_refused_unless_leased_and_mismatches_blocklist() {
    let mut s = Scheduler::new(3, Config::default());
    let (a, b) = (s.register(0).unwrap(), s.register(0).unwrap());
    assert!(matches!(s.submit(a, 0, digest_of(0)), Verdict::Refused(_)), "never leased");
    assert!(matches!(s.submit(a, 99, digest_of(0)), Verdict::Refused(_)), "unknown batch");
    let grant = s.lease(a, 1, &[], 0).unwrap();
    assert_eq!(grant.batches, vec![0]);
    assert!(matches!(s.submit(b, 0, digest_of(0)), Verdict::Refused(_)), "leased to another");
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
    assert!(!s.is_done(), "a dispute is open");
    assert_eq!(s.take_audit(20_000), Some(2), "the coordinator traces a dispute at once");
    let caught = s.settle(2, digest_of(2));
    assert_eq!(caught.len(), 1);
    assert_eq!(caught[0].workers, vec![b]);
    assert_eq!(caught[0].batches, vec![1], "b's merged batch goes back to pending");
    assert!(s.is_blocklisted(b));
    assert!(!s.is_done());
    let grant = s.lease(a, 1, &[], 20_001).unwrap();
    assert_eq!(grant.batches, vec![1]);
    assert_eq!(s.submit(a, 1, digest_of(1)), Verdict::Merge);
    assert!(s.is_done());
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
