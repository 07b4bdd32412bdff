//! The checkpoint reader as `relight serve --resume` runs it: `checkpoint::decode` (magic,
//! checksum, lengths), `resume::check_same_run` against this run's key, `resume::check_consistent`.
//! Seeds are real checkpoints of the small fixture (every subset of its batches done, the sum
//! and digests as the coordinator makes them). Three mutants in four get their SHA-256
//! recomputed, as a tool that edits a checkpoint would, so that they reach the checks behind
//! the checksum. Oracle: a checkpoint accepted re-encodes to exactly its bytes.

use crate::driver::{Outcome, Target};
use crate::fixture::Fixture;
use crate::mutate::Rng;
use relight_cluster::checkpoint::{self, Key};
use relight_cluster::{resume, sum::Sum};
use relight_engine::rolling::RollingSum;
use sha2::{Digest as _, Sha256};
use std::path::Path;

/// Live bytes one execution may reach: a checkpoint of the small run is under 2 KiB; its
/// decoded copy, the plan and messages fit many times over.
const MEMORY_LIMIT: usize = 16 << 20;

const WORDS: [&[u8]; 7] = [b"RLCKPT05", b"RLCKPT04", b"RLCKPT03", b"RLCKPT02", b"RLCKPT01", b"engine = ", b" = "];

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
            sum.add(batch, f.digest(batch), &f.results[batch as usize], 1).expect("no overflow");
        }
        let mut bytes = Vec::new();
        checkpoint::encode_to(&mut bytes, &self.key, &sum.merged, &sum.rolling).expect("writing to memory");
        bytes
    }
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
        let (key, done) = (saved.key.clone(), saved.done.clone());
        let spans = relight_engine::render::spans(&self.fixture.renderer, &self.fixture.plan);
        let rolling = match resume::restore(saved, spans, self.fixture.renderer.most_weight_per_hit()) {
            Ok(rolling) => rolling,
            Err(why) => return refused(why),
        };
        let mut again = Vec::new();
        checkpoint::encode_to(&mut again, &key, &done, &rolling).expect("writing to memory");
        if again != input {
            return Err("an accepted checkpoint does not re-encode to its own bytes".into());
        }
        Ok(Outcome::Accepted)
    }
}
