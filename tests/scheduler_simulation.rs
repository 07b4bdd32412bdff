//! A deterministic simulation of the batch scheduler: a fake clock and network, and a seeded
//! fault schedule per run — lost replies, lost and duplicated results, delays, stalls longer
//! than a lease, crashes, late joiners, floods of registrations that never lease (which evict
//! idle workers; those register again, as the real worker does on "unknown worker"). Thousands
//! of schedules; after each, the invariants:
//! every batch summed exactly once, the sum exact, no honest worker blocklisted, and the
//! scheduler says done.

use relight_cluster::scheduler::{Config, Digest, LookAhead, Scheduler, Verdict};
use relight_engine::rng::splitmix64;
use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap};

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

#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Event {
    /// The worker asks for work / heartbeats.
    Poll(usize),
    /// The worker finished tracing a batch (in its registration number `.2`).
    Finish(usize, u64, u32),
    /// A result arrives at the coordinator (possibly late, possibly twice).
    Arrive(usize, u64, u32),
}

struct SimWorker {
    id: Option<u64>,
    tracing: Vec<u64>,
    crashed: bool,
    stalls: bool,
    /// Registrations so far: an evicted worker registers again and drops what it traced.
    generation: u32,
}

/// What the schedules did, over all of them (to show the floods were felt).
#[derive(Default)]
struct Tally {
    reregistered: u64,
}

/// Runs one schedule; returns (merges per batch, failure).
fn run(seed: u64, tally: &mut Tally) -> Result<(), String> {
    let mut rng = Rng(seed);
    let batches = 1 + rng.below(40) as usize;
    let workers = 1 + rng.below(6) as usize;
    let lease = 1_000;
    let config = Config {
        lease_millis: lease,
        max_attempts: 10_000,
        max_holders: 2,
        max_batches_per_worker: 1 + rng.below(3) as usize,
        max_workers: 64,
        speculate_after_millis: rng.below(2 * lease),
        evict_after_millis: 10 * lease,
    };
    // Half the schedules stream frames: batches in frame order, leased within a look-ahead.
    let look_ahead = rng.chance(50).then(|| {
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
    });
    let mut scheduler = match &look_ahead {
        Some(look) => Scheduler::with_look_ahead(config, look.clone()),
        None => Scheduler::new(batches, config),
    };
    // The most frames a batch handed out may end past the floor: the cap, or one batch's span.
    let most_ahead = look_ahead.as_ref().map(|l| l.cap_frames.max(l.spans.iter().map(|s| s.1).max().unwrap()));
    let mut sim: Vec<SimWorker> = (0..workers)
        .map(|w| SimWorker {
            id: None,
            tracing: vec![],
            crashed: false,
            stalls: w > 0 && rng.chance(30),
            generation: 0,
        })
        .collect();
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
    let mut merged: BTreeMap<u64, u32> = BTreeMap::new();
    let mut sum: u64 = 0;
    let mut steps = 0;
    while let Some(Reverse((now, _, event))) = queue.pop() {
        steps += 1;
        if steps > 200_000 || now > 10_000_000 {
            return Err(format!("no progress: {:?}", scheduler.counts()));
        }
        match event {
            Event::Poll(w) => {
                if sim[w].crashed {
                    continue;
                }
                if w > 0 && rng.chance(2) {
                    sim[w].crashed = true; // a crash: its leases must expire
                    continue;
                }
                let id = match sim[w].id {
                    Some(id) => id,
                    None => {
                        let id = scheduler.register(now).map_err(|e| e.to_string())?;
                        sim[w].id = Some(id);
                        id
                    }
                };
                if rng.chance(3) {
                    // A flood of registrations that never lease (a leaked token): it may evict idle workers.
                    for _ in 0..30 {
                        let _ = scheduler.register(now);
                    }
                }
                let working = sim[w].tracing.clone();
                let floor = scheduler.frame_floor();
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
                    Err(why) => return Err(why),
                };
                if let (Some(look), Some(floor), Some(most)) = (&look_ahead, floor, most_ahead) {
                    for &b in &grant.batches {
                        let end = look.spans[b as usize].0 + look.spans[b as usize].1;
                        if end > floor + most {
                            return Err(format!("batch {b} ends at frame {end}, past {floor} + {most}"));
                        }
                    }
                }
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
                if sim[w].crashed || generation != sim[w].generation {
                    continue;
                }
                sim[w].tracing.retain(|x| *x != b);
                if rng.chance(10) {
                    continue; // the result is lost on the way
                }
                push(&mut queue, now + rng.below(300), Event::Arrive(w, b, generation));
                if rng.chance(10) {
                    push(&mut queue, now + rng.below(3_000), Event::Arrive(w, b, generation));
                    // retried / duplicated
                }
            }
            Event::Arrive(w, b, generation) => {
                if generation != sim[w].generation {
                    continue; // traced before it was evicted: dropped with its session
                }
                let id = sim[w].id.expect("a worker that traced has registered");
                match scheduler.submit(id, b, digest_of(b)) {
                    Verdict::Merge => {
                        *merged.entry(b).or_default() += 1;
                        sum += b + 1;
                        // The frames made final are written, at once or a little later.
                        if let Some(done) = scheduler.frames_final().filter(|_| rng.chance(70)) {
                            scheduler.set_frames_written(done);
                        }
                    }
                    Verdict::Duplicate => {}
                    Verdict::Mismatch => return Err(format!("honest worker {w} blocklisted on batch {b}")),
                    // Evicted after its lease on `b` expired: the batch is someone else's now.
                    Verdict::Refused(why) if why.starts_with("unknown worker") => {}
                    Verdict::Refused(why) => return Err(format!("honest result refused: {why}")),
                }
            }
        }
        if scheduler.is_done() {
            break;
        }
        if let Some(done) = scheduler.frames_final().filter(|_| rng.chance(5)) {
            scheduler.set_frames_written(done);
        }
        // Keep one worker alive so the job can finish: worker 0 never crashes; if every
        // worker stopped polling, a late joiner arrives.
        if queue.is_empty() {
            sim.push(SimWorker { id: None, tracing: vec![], crashed: false, stalls: false, generation: 0 });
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
    for b in 0..batches as u64 {
        if merged.get(&b) != Some(&1) {
            return Err(format!("batch {b} merged {:?} times", merged.get(&b)));
        }
    }
    let expected: u64 = (1..=batches as u64).sum();
    if sum != expected {
        return Err(format!("sum {sum} != {expected}"));
    }
    let id = scheduler.register(0).unwrap();
    let grant = scheduler.lease(id, 1, &[], u64::MAX / 2).unwrap();
    if !grant.done || !grant.batches.is_empty() {
        return Err("a finished job still leases work".into());
    }
    Ok(())
}

#[test]
fn thousands_of_fault_schedules_keep_every_invariant() {
    let (mut failures, mut tally) = (Vec::new(), Tally::default());
    for seed in 0..3_000 {
        if let Err(why) = run(seed, &mut tally) {
            failures.push(format!("seed {seed}: {why}"));
        }
    }
    assert!(tally.reregistered > 100, "floods evicted idle workers only {} times", tally.reregistered);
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
    assert_eq!(s.submit(b, 2, digest_of(7)), Verdict::Mismatch);
    assert!(s.is_blocklisted(b));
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
