//! The job's running sum and the batches in it, under one lock: whatever reads the sum (a
//! checkpoint, the final output) reads the list of batches that made it in the same moment.

use super::scheduler::{BatchId, Digest};
use relight_engine::Partial;

pub struct Sum {
    pub partial: Partial,
    /// Batches merged into `partial`, with their digests, in merge order.
    pub merged: Vec<(BatchId, Digest)>,
}

impl Sum {
    pub fn new(partial: Partial, merged: Vec<(BatchId, Digest)>) -> Sum {
        Sum { partial, merged }
    }

    /// Adds one batch's result, exactly; refused (and the sum left as it was) if an accumulator
    /// would overflow. The caller merges a batch at most once (the scheduler's verdict).
    pub fn add(&mut self, batch: BatchId, digest: Digest, result: &Partial) -> Result<(), String> {
        if !self.partial.try_merge(result) {
            return Err(format!("result for batch {batch} overflows the accumulators"));
        }
        self.merged.push((batch, digest));
        Ok(())
    }
}
