//! The checkpoint reader as `relight serve --resume` runs it: `checkpoint::decode` (magic,
//! checksum, lengths, bounds), `resume::check_same_run` against this run's key, `resume::restore`
//! (consistency, the ledger rebuilt) and `Scheduler::restore_trusted`. Seeds are real RLCKPT07
//! checkpoints of the small fixture (every subset of its batches done by up to five identities,
//! the first two batches' sharing a ledger shard (`ledger::shard_of`), the sum,
//! digests and ledger as the coordinator makes them, a caught identity, an open audit, disputed
//! in half of them). Three mutants in four get their SHA-256 recomputed, as a tool that edits a
//! checkpoint would, so that they reach the checks behind the checksum. Oracles: a checkpoint
//! accepted re-encodes to exactly its bytes, and the scheduler keeps the verification it resumed.

use crate::driver::{Outcome, Target};
use crate::fixture::Fixture;
use crate::mutate::Rng;
use relight_cluster::checkpoint::{self, Key, Parts};
use relight_cluster::scheduler::{Config, Scheduler};
use relight_cluster::trust::{Counters, SavedAudit, SavedIdentity, Trust};
use relight_cluster::{resume, sum::Sum};
use relight_engine::rolling::RollingSum;
use sha2::{Digest as _, Sha256};
use std::path::Path;

/// Live bytes one execution may reach: a checkpoint of the small run is under 2 KiB; its
/// decoded copy, the plan and messages fit many times over.
const MEMORY_LIMIT: usize = 16 << 20;

const WORDS: [&[u8]; 9] =
    [b"RLCKPT07", b"RLCKPT06", b"RLCKPT05", b"RLCKPT04", b"RLCKPT03", b"RLCKPT02", b"RLCKPT01", b"engine = ", b" = "];

pub struct CheckpointTarget {
    fixture: Fixture,
    key: Key,
}

impl CheckpointTarget {
    pub fn new() -> CheckpointTarget {
        let fixture = Fixture::small();
        let key = fixture.key();
        CheckpointTarget { fixture, key }
    }

    /// The checkpoint with the batches in `done` summed (in order), as `serve` writes it.
    pub fn checkpoint(&self, done: &[u64]) -> Vec<u8> {
        let f = &self.fixture;
        let spans = relight_engine::render::spans(&f.renderer, &f.plan);
        let mut sum = Sum::new(RollingSum::new(f.renderer.rows(), f.renderer.frames(), spans), Vec::new());
        for &batch in done {
            sum.add(batch, f.digest(batch), &f.results[batch as usize], author(batch)).expect("no overflow");
        }
        let trust = trust(done);
        let done = sum.done_batches(&f.plan);
        let parts = Parts { done: &done, trust: &trust, ledger: sum.ledger.entries() };
        let mut bytes = Vec::new();
        checkpoint::encode_to(&mut bytes, &self.key, &parts, &sum.rolling).expect("writing to memory");
        bytes
    }
}

/// The author of `batch` in a seed: identities 1, 5, 2, 6 and 4 in turn (shards 0, 0, 1, 1, 3 of
/// the ledger's 4: the first two batches' authors share a shard), never the caught 3.
fn author(batch: u64) -> u32 {
    [1, 5, 2, 6, 4][batch as usize % 5]
}

/// The verification of a checkpoint with `done` batches (authors [`author`]): identity 3 caught,
/// the first done batch under an open audit, disputed by identity 1 or 2 if even.
fn trust(done: &[u64]) -> Trust {
    let reason =
        |i: u8| (i == 3).then(|| "its result for batch 2 differs from the coordinator's own trace of it".into());
    let identities = (0..7u8).map(|i| SavedIdentity { key: [i * 41; 32], caught: reason(i) }).collect();
    let audits = done
        .first()
        .map(|&batch| {
            let disputed = batch % 2 == 0;
            let claims = if disputed { vec![(2 - batch as u32 % 2, [7; 32])] } else { Vec::new() };
            SavedAudit { batch, disputed, claims }
        })
        .into_iter()
        .collect();
    Trust { identities, audits, counters: Counters { chosen: 1, opened_total: 2, disputes: 1, ..Counters::default() } }
}

impl Default for CheckpointTarget {
    fn default() -> Self {
        CheckpointTarget::new()
    }
}

/// Recomputes the trailing SHA-256 of everything before it.
pub fn reseal(bytes: &mut [u8]) {
    if bytes.len() >= 32 {
        let body = bytes.len() - 32;
        let hash = Sha256::digest(&bytes[..body]);
        bytes[body..].copy_from_slice(&hash);
    }
}

impl Target for CheckpointTarget {
    fn name(&self) -> &'static str {
        "checkpoint"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        let batches = self.fixture.plan.len() as u64;
        (0..1u64 << batches)
            .map(|set| self.checkpoint(&(0..batches).filter(|b| set >> b & 1 == 1).collect::<Vec<_>>()))
            .collect()
    }

    fn dictionary(&self) -> &[&'static [u8]] {
        &WORDS
    }

    fn max_len(&self) -> usize {
        64 << 10
    }

    fn memory_limit(&self) -> usize {
        MEMORY_LIMIT
    }

    fn fix_up(&self, rng: &mut Rng, input: &mut Vec<u8>) {
        if !rng.chance(4) {
            reseal(input);
        }
    }

    fn execute(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let path = Path::new("fuzz/checkpoint.bin");
        let refused = |message: String| {
            if message.contains('\n') {
                Err(format!("a refusal of several lines: {message:?}"))
            } else {
                Ok(Outcome::Refused)
            }
        };
        let saved = match checkpoint::decode(input) {
            Ok(saved) => saved,
            Err(why) => return refused(why),
        };
        if let Err(why) = resume::check_same_run(path, &saved.key, &self.key) {
            return refused(why);
        }
        let (key, done, trust) = (saved.key.clone(), saved.done.clone(), saved.trust.clone());
        let f = &self.fixture;
        let spans = relight_engine::render::spans(&f.renderer, &f.plan);
        let sum = match resume::restore(saved, spans, f.renderer.most_weight_per_hit()) {
            Ok(sum) => sum,
            Err(why) => return refused(why),
        };
        if sum.done_batches(&f.plan) != done {
            return Err("the resumed sum lists other batches than its checkpoint".into());
        }
        let mut again = Vec::new();
        let parts = Parts { done: &done, trust: &trust, ledger: sum.ledger.entries() };
        checkpoint::encode_to(&mut again, &key, &parts, &sum.rolling).expect("writing to memory");
        if again != input {
            return Err("an accepted checkpoint does not re-encode to its own bytes".into());
        }
        let mut scheduler = Scheduler::new(f.plan.len(), Config::default());
        scheduler.restore_trusted(&done, &trust, 0);
        if scheduler.trust() != trust {
            return Err("the scheduler does not keep the verification it resumed".into());
        }
        Ok(Outcome::Accepted)
    }
}
