//! The job's running sum and the batches in it, under one lock: whatever reads the sum (a
//! checkpoint, the final output) reads the list of batches that made it in the same moment.

use super::audit::IdentityIndex;
use super::ledger::Ledger;
use super::scheduler::{BatchId, Digest};
use relight_engine::Partial;

pub struct Sum {
    pub partial: Partial,
    /// Batches merged into `partial`, with their digests, in merge order.
    pub merged: Vec<(BatchId, Digest)>,
    /// The same results per identity, to take a caught one's back out.
    pub ledger: Ledger,
}

/// Why a result did not enter the sum.
#[derive(Debug, PartialEq, Eq)]
pub enum AddError {
    /// An accumulator would overflow: the batch must be pending again.
    Overflow(String),
    /// Its identity was caught after its verdict: its batches are pending already.
    Caught,
}

impl Sum {
    pub fn new(partial: Partial, merged: Vec<(BatchId, Digest)>) -> Sum {
        let ledger = Ledger::new(partial.frames);
        Sum { partial, merged, ledger }
    }

    /// Adds one batch's result from `identity`, exactly; refused (and the sum left as it was)
    /// if an accumulator would overflow or the identity was caught. The caller merges a batch
    /// at most once (the scheduler's verdict).
    pub fn add(
        &mut self,
        batch: BatchId,
        digest: Digest,
        result: &Partial,
        identity: IdentityIndex,
    ) -> Result<(), AddError> {
        if self.ledger.is_caught(identity) {
            return Err(AddError::Caught);
        }
        if !self.partial.try_merge(result) {
            return Err(AddError::Overflow(format!("result for batch {batch} overflows the accumulators")));
        }
        self.ledger.record(identity, batch, digest, result);
        self.merged.push((batch, digest));
        Ok(())
    }

    /// Takes every result `identity` merged back out of the sum, exactly; returns their batches.
    pub fn take_out(&mut self, identity: IdentityIndex) -> Vec<BatchId> {
        let Some((subtotal, batches)) = self.ledger.take(identity) else { return Vec::new() };
        self.partial.subtract(&subtotal);
        for entry in &batches {
            let at = self.merged.iter().position(|m| m == entry).expect("a recorded batch is in the sum");
            self.merged.swap_remove(at);
        }
        batches.into_iter().map(|(b, _)| b).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(frames: usize, value: u64) -> Partial {
        let mut p = Partial::zeroed(2, frames);
        p.values.fill(value);
        p.stats.paths = 5;
        p
    }

    #[test]
    fn a_caught_identity_leaves_no_trace_in_the_sum() {
        let mut sum = Sum::new(Partial::zeroed(2, 3), Vec::new());
        sum.add(0, [0; 32], &result(3, 7), 1).unwrap();
        let honest = sum.partial.clone();
        sum.add(1, [1; 32], &result(3, 9), 2).unwrap();
        sum.add(2, [2; 32], &result(3, 11), 2).unwrap();
        let mut taken = sum.take_out(2);
        taken.sort();
        assert_eq!(taken, vec![1, 2]);
        assert_eq!(sum.partial, honest);
        assert_eq!(sum.merged, vec![(0, [0; 32])]);
        assert_eq!(sum.add(3, [3; 32], &result(3, 1), 2), Err(AddError::Caught), "caught: nothing merged again");
        assert_eq!(sum.partial, honest);
    }
}
