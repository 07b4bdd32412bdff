//! Verified results, the coordinator's side (docs/reliability.md, "Verified results"): which
//! results are audited (probation, then a random sample), the coordinator's own trace of a
//! batch (the authority when bits disagree, and the auditor when no other identity can be), and
//! what happens when an identity is caught: its workers are blocklisted for the run, every
//! result it merged is taken back out of the sum exactly, and its batches are traced again.

use super::scheduler::{Caught, WorkerKey};
use super::service::State;
use relight_engine::Renderer;
use std::sync::atomic::{AtomicU64, Ordering};

/// How results are verified.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Settings {
    /// Each identity's first results re-traced by another (certain detection of a fault there).
    pub probation: u64,
    /// The chance that any later result is re-traced (a random sample the worker cannot see).
    pub audit_rate: f64,
    /// Most audits probation and sampling may open, as a share of the batches: the bound on
    /// the verification's cost on a healthy cluster (disputes are traced whatever it is).
    pub budget: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Settings { probation: 1, audit_rate: 0.04, budget: 0.05 }
    }
}

impl Settings {
    /// No audits at all (the scheduler's own `Config::probation` still applies).
    pub const OFF: Settings = Settings { probation: 0, audit_rate: 0.0, budget: 0.0 };

    /// Most audits in a run of `batches` batches: at least one unless the budget is 0 (so a
    /// single worker's first result is checked even in a small job).
    pub fn max_audits(&self, batches: usize) -> u64 {
        if self.budget <= 0.0 {
            return 0;
        }
        ((self.budget * batches as f64).floor() as u64).max(1)
    }

    /// Batches a plan needs so that the probation of `identities` known before the run (local
    /// workers) stays within the budget: each identity's first results are audited whatever the
    /// budget, so 8 local workers on a 64-batch plan re-traced 8 batches, 12.5 % of the job
    /// (docs/cluster-benchmark.md); with `identities x probation / budget` batches they take at
    /// most the budget. None with verification off.
    pub fn batches_for_probation(&self, identities: usize) -> u64 {
        if self.budget <= 0.0 {
            return 0;
        }
        ((identities as u64).saturating_mul(self.probation) as f64 / self.budget).ceil() as u64
    }

    /// [`Settings::max_audits`], but never fewer than every one of `identities` known before
    /// the run (local workers, each an identity of its own) needs for its probation, within the
    /// plan: each local worker's first results are audited for certain (guarantee (3) of
    /// docs/reliability.md), whatever the budget.
    pub fn max_audits_among(&self, batches: usize, identities: usize) -> u64 {
        if self.budget <= 0.0 {
            return 0;
        }
        let probations = (identities as u64).saturating_mul(self.probation);
        self.max_audits(batches).max(probations.min(batches as u64))
    }
}

/// How long an open audit waits for a worker of another identity to lease it before the coordinator
/// traces it itself, milliseconds: two batches' trace time (`batch_seconds`, one worker thread's,
/// times `sharing`, how many tracing threads share each core: local workers share this machine's),
/// since a busy worker asks for work only as it starts its next batch; at least a third of a lease,
/// at most four leases. (A third of a lease alone, 5 s, is shorter than a default batch, about 20 s:
/// the coordinator then traced audits that a local worker would have taken moments later.)
pub fn audit_wait_millis(lease_millis: u64, batch_seconds: f64, sharing: f64) -> u64 {
    let batches = 2000.0 * batch_seconds.max(0.0) * sharing.max(1.0);
    let most = lease_millis.saturating_mul(4);
    (lease_millis / 3).max((batches.min(most as f64)) as u64)
}

/// The coordinator's draws of which results to audit: seeded from the clock and process id, so
/// that no worker can know them in advance. A draw never changes a bit of the output.
pub struct Sampler(AtomicU64);

impl Sampler {
    pub fn new() -> Sampler {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        Sampler(AtomicU64::new(nanos as u64 ^ ((std::process::id() as u64) << 32)))
    }

    /// True with probability `rate` (SplitMix64 steps; `rate` 1 always, 0 never).
    pub fn draw(&self, rate: f64) -> bool {
        let state = self.0.fetch_add(0x9E37_79B9_7F4A_7C15, Ordering::Relaxed);
        let x = relight_engine::rng::splitmix64(state);
        (x >> 11) as f64 * (1.0 / (1u64 << 53) as f64) < rate
    }
}

impl Default for Sampler {
    fn default() -> Self {
        Sampler::new()
    }
}

pub use relight_proto::convert::digest;

/// A key as the logs show it: its first 8 bytes in hex.
pub fn short(key: &WorkerKey) -> String {
    key[..8].iter().map(|b| format!("{b:02x}")).collect()
}

/// The identity a worker's key bytes stand for (what it cannot shed by registering again).
pub fn key_of(bytes: &[u8]) -> WorkerKey {
    relight_proto::convert::key_identity(bytes)
}

/// Traces one audit the scheduler hands the coordinator (a dispute, or an audit no other
/// identity took), settles it with the coordinator's own bits and takes any identity caught out
/// of the sum. Whether there was one. Blocks for the batch's trace (on the calling thread and
/// the engine's thread pool).
pub fn audit_one(state: &State, renderer: &Renderer) -> bool {
    let Some(batch) = state.scheduler.lock().expect("scheduler lock poisoned").take_audit(state.now()) else {
        return false;
    };
    let range = state.plan[batch as usize].clone();
    // The trace runs on the engine's pool: this process's CPU time, not this thread's, is its cost.
    let before = relight_engine::cpu::process_seconds();
    let truth = digest(&renderer.trace_range(range, None));
    if let (Some(a), Some(b)) = (before, relight_engine::cpu::process_seconds()) {
        state.meters.audit_cpu_nanos.fetch_add(((b - a).max(0.0) * 1e9) as u64, Ordering::Relaxed);
    }
    // Both locks, in order: between the verdict and the sum no merge of a caught identity lands.
    let mut scheduler = state.scheduler.lock().expect("scheduler lock poisoned");
    let caught = scheduler.settle(batch, truth);
    let mut sum = state.sum.lock().expect("sum lock poisoned");
    for one in caught {
        // Only results reaching held frames come back out of those frames (the others' frames
        // were all written: their batches are final), with those of the identities sharing its
        // ledger shard (`ledger.rs`); all go back to pending.
        let partly = sum.partly_written_in_shard(one.identity);
        let taken = sum.take_out(one.identity);
        let own = taken.iter().filter(|&&(_, author)| author == one.identity).map(|&(b, _)| b);
        assert!(own.clone().all(|b| one.batches.contains(&b)), "the sum held a batch the scheduler did not list");
        scheduler.reopen(&taken);
        state.meters.revoked_partly_written.fetch_add(partly as u64, Ordering::Relaxed);
        report_caught(state, &one, own.count(), taken.len(), partly);
    }
    true
}

/// Names the caught identity's workers in the log, with why and what was undone: `own` of its
/// results taken back, `taken` in all (its ledger shard's, `ledger::shard_of`), `partly` of them
/// partly written (their written frames stay final).
fn report_caught(state: &State, caught: &Caught, own: usize, taken: usize, partly: usize) {
    let roster = state.roster.entries();
    let names: Vec<String> = caught
        .workers
        .iter()
        .map(|w| match roster.get(w) {
            Some(e) => format!("worker {w} ({}, {})", e.name, e.address.map_or("?".into(), |a| a.to_string())),
            None => format!("worker {w}"),
        })
        .collect();
    state.meters.caught.fetch_add(1, Ordering::Relaxed);
    (state.log)(format!(
        "{} with key {} returned a wrong result: {}; blocklisted for this run (also if it registers again); \
         {own} of its merged results taken back out of the sum, and {} of other keys in its ledger shard {} of {}, \
         their batches traced again ({partly} of them partly written: their written frames stay, their held ones \
         are traced again)",
        names.join(", "),
        short(&caught.key),
        caught.reason,
        taken - own,
        super::ledger::shard_of(caught.identity),
        super::ledger::SHARDS,
    ));
}

#[cfg(test)]
mod tests {
    use super::Settings;

    #[test]
    fn every_local_identity_has_its_probation_audited_within_the_plan() {
        let defaults = Settings::default();
        assert_eq!(defaults.max_audits(64), 3, "5 % of 64 batches");
        assert_eq!(defaults.max_audits_among(64, 0), 3, "no identity known before the run: the budget alone");
        assert_eq!(defaults.max_audits_among(64, 8), 8, "one probation per local worker");
        assert_eq!(Settings { probation: 2, ..defaults }.max_audits_among(64, 8), 16);
        assert_eq!(defaults.batches_for_probation(8), 160, "8 probations within 5 % of the batches");
        assert_eq!(defaults.max_audits_among(160, 8), 8);
        assert_eq!(Settings::OFF.batches_for_probation(8), 0);
        assert_eq!(defaults.max_audits_among(4, 8), 4, "never more audits than batches");
        assert_eq!(Settings::OFF.max_audits_among(64, 8), 0, "a budget of 0 turns verification off");
    }

    #[test]
    fn an_audit_waits_two_batches_of_the_slowest_sharing_within_bounds() {
        use super::audit_wait_millis;
        assert_eq!(audit_wait_millis(15_000, 20.0, 1.0), 40_000, "a default batch: 20 s of one thread");
        assert_eq!(audit_wait_millis(15_000, 4.0, 4.0), 32_000, "8 local workers of one thread on 2 cores");
        assert_eq!(audit_wait_millis(15_000, 0.5, 1.0), 5_000, "short batches: a third of a lease");
        assert_eq!(audit_wait_millis(15_000, 1e9, 1.0), 60_000, "never more than four leases");
    }
}
