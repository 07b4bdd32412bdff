//! The job's rolling sum (the frames not yet written, `relight_engine::rolling`) and the batches
//! in it, under one lock: whatever reads the sum (a checkpoint, the serve loop taking final
//! frames out) reads the list of batches that made it in the same moment. Merges take this lock
//! alone, after the scheduler's verdict (taken under the scheduler's lock alone).

use super::scheduler::{BatchId, Digest};
use relight_engine::rolling::RollingSum;
use relight_engine::Partial;

pub struct Sum {
    pub rolling: RollingSum,
    /// Batches merged into `rolling`, with their digests, in merge order (those whose frames
    /// were written included).
    pub merged: Vec<(BatchId, Digest)>,
}

impl Sum {
    pub fn new(rolling: RollingSum, merged: Vec<(BatchId, Digest)>) -> Sum {
        Sum { rolling, merged }
    }

    /// Adds one batch's result, exactly; refused (and the sum left as it was) if an accumulator
    /// would overflow. The caller merges a batch at most once (the scheduler's verdict). Returns
    /// whether frames became final (the serve loop then writes them).
    pub fn add(&mut self, batch: BatchId, digest: Digest, result: &Partial) -> Result<bool, String> {
        if !self.rolling.try_merge(batch as usize, result) {
            return Err(format!("result for batch {batch} overflows the accumulators"));
        }
        self.merged.push((batch, digest));
        Ok(self.rolling.final_frames() > self.rolling.first_held())
    }
}
