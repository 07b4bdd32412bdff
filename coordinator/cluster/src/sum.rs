//! The job's rolling sum (the frames not yet written, `relight_engine::rolling`) and the batches
//! in it, under one lock: whatever reads the sum (a checkpoint, the serve loop taking final
//! frames out) reads the list of batches that made it in the same moment. Merges take this lock
//! alone, after the scheduler's verdict (taken under the scheduler's lock alone).

use super::audit::IdentityIndex;
use super::ledger::Ledger;
use super::scheduler::{BatchId, Digest};
use super::trust::DoneBatch;
use relight_engine::rolling::{FinalFrames, RollingSum};
use relight_engine::Partial;

pub struct Sum {
    pub rolling: RollingSum,
    /// Batches merged into `rolling`, with their digests and authors, in merge order (those whose
    /// frames were written included).
    pub merged: Vec<(BatchId, Digest, IdentityIndex)>,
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
    pub fn new(rolling: RollingSum, merged: Vec<(BatchId, Digest, IdentityIndex)>) -> Sum {
        Sum { rolling, merged, ledger: Ledger::new() }
    }

    /// A sum resumed from a checkpoint, with the ledger it kept.
    pub fn resumed(rolling: RollingSum, merged: Vec<(BatchId, Digest, IdentityIndex)>, ledger: Ledger) -> Sum {
        Sum { rolling, merged, ledger }
    }

    /// The batches in the sum in id order, with their path ranges (`plan`) and authors: what a
    /// checkpoint lists.
    pub fn done_batches(&self, plan: &[std::ops::Range<u64>]) -> Vec<DoneBatch> {
        let mut done: Vec<DoneBatch> = self
            .merged
            .iter()
            .map(|&(id, digest, author)| {
                let paths = &plan[id as usize];
                DoneBatch { id, paths: (paths.start, paths.end), digest, author }
            })
            .collect();
        done.sort_unstable_by_key(|b| b.id);
        done
    }

    /// Adds one batch's result from `identity`, exactly; refused (and the sum left as it was)
    /// if an accumulator would overflow or the identity was caught. The caller merges a batch
    /// at most once (the scheduler's verdict). Returns whether frames became final (the serve
    /// loop then writes them).
    pub fn add(
        &mut self,
        batch: BatchId,
        digest: Digest,
        result: &Partial,
        identity: IdentityIndex,
    ) -> Result<bool, AddError> {
        if self.ledger.is_caught(identity) {
            return Err(AddError::Caught);
        }
        if !self.rolling.try_merge(batch as usize, result) {
            return Err(AddError::Overflow(format!("result for batch {batch} overflows the accumulators")));
        }
        self.ledger.record(identity, batch, digest, result, self.rolling.first_held());
        self.merged.push((batch, digest, identity));
        Ok(self.rolling.final_frames() > self.rolling.first_held())
    }

    /// Takes the frames final in the sum and before `limit` (the scheduler's
    /// `frames_final`, which keeps audited batches' frames held) out; their results are final
    /// and leave the ledger.
    pub fn take_final_frames(&mut self, limit: usize) -> FinalFrames {
        let frames = self.rolling.take_final_frames_before(limit);
        self.ledger.forget_before(self.rolling.first_held());
        frames
    }

    /// Of the batches [`Sum::take_out`] would take back for `identity` now, those partly written:
    /// their first frames were written (and keep their result), the rest is held.
    pub fn partly_written_in_shard(&self, identity: IdentityIndex) -> usize {
        let first_held = self.rolling.first_held();
        self.ledger.shard_batches(identity).iter().filter(|b| b.span.0 < first_held).count()
    }

    /// Takes every result of `identity`'s ledger shard back out of the held frames of the sum,
    /// exactly (`ledger.rs`: with more identities than shards, other identities' results in it
    /// too; a result whose first frames were written keeps those); returns their batches with
    /// their authors, in batch order (the scheduler sends them back to pending:
    /// `Scheduler::reopen`).
    pub fn take_out(&mut self, identity: IdentityIndex) -> Vec<(BatchId, IdentityIndex)> {
        let shard = self.ledger.take(identity);
        let batches: Vec<usize> = shard.batches.iter().map(|b| b.batch as usize).collect();
        if !batches.is_empty() {
            self.rolling.take_back_frames(&batches, shard.first, &shard.frames, &shard.stats());
        }
        for listed in &shard.batches {
            let merged = (listed.batch, listed.digest, listed.author);
            let at = self.merged.iter().position(|m| *m == merged).expect("a recorded batch is in the sum");
            self.merged.swap_remove(at);
        }
        let mut taken: Vec<_> = shard.batches.iter().map(|b| (b.batch, b.author)).collect();
        taken.sort_unstable();
        taken
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Batch `b` of six spans frame `b / 2` (two batches a frame, three frames).
    fn result(batch: u64, value: u64) -> Partial {
        let mut p = Partial::zeroed_span(2, batch as usize / 2, 1);
        p.values.fill(value);
        p.stats.paths = 5;
        p
    }

    fn sum() -> Sum {
        Sum::new(RollingSum::new(2, 3, (0..6).map(|b| (b / 2, 1)).collect()), Vec::new())
    }

    #[test]
    fn a_caught_identity_leaves_no_trace_in_the_held_frames() {
        let (mut honest, mut mixed) = (sum(), sum());
        for (batch, value) in [(0, 7), (1, 8), (2, 9)] {
            honest.add(batch, [batch as u8; 32], &result(batch, value), 1).unwrap();
            mixed.add(batch, [batch as u8; 32], &result(batch, value), 1).unwrap();
        }
        mixed.add(3, [3; 32], &result(3, 11), 2).unwrap();
        mixed.add(4, [4; 32], &result(4, 13), 2).unwrap();
        assert_eq!(mixed.take_out(2), vec![(3, 2), (4, 2)]);
        assert_eq!(mixed.rolling.held(), honest.rolling.held());
        assert_eq!(mixed.merged, honest.merged);
        assert_eq!(mixed.add(3, [3; 32], &result(3, 1), 2), Err(AddError::Caught), "caught: nothing merged again");
        assert_eq!(mixed.rolling.held(), honest.rolling.held());
        assert_eq!(mixed.rolling.final_frames(), 1, "batch 3 is pending again: frame 1 is not final");
    }

    /// A sum of `batches` batches that each reach both of 2 frames (full reuse), and one result.
    fn full(batches: usize) -> Sum {
        Sum::new(RollingSum::new(2, 2, vec![(0, 2); batches]), Vec::new())
    }

    fn full_result(value: u64) -> Partial {
        let mut p = Partial::zeroed_span(2, 0, 2);
        p.values.fill(value);
        p.stats.paths = 5;
        p
    }

    /// The held values of a full sum of the batches in `kept` (batch `b`'s value `b + 1`).
    fn held_of(kept: impl Iterator<Item = u64>) -> Vec<u64> {
        vec![kept.map(|b| b + 1).sum(); 12]
    }

    /// Nine identities in four shards: the ledger keeps one subtotal per shard, a catch takes back
    /// its shard's results alone (an honest shard-mate's with them, not the other shards'), the held
    /// sum is then exactly the sum of the batches not taken, and the shard-mate keeps merging.
    #[test]
    fn more_identities_than_shards_share_them_and_a_catch_takes_back_its_shard_only() {
        use super::super::ledger::{shard_of, SHARDS};
        let identities = 2 * SHARDS as u32 + 1;
        let batches = 3 * identities as u64;
        let author = |b: u64| 1 + (b % identities as u64) as u32;
        let mut sum = full(batches as usize);
        for b in 0..batches {
            sum.add(b, [b as u8; 32], &full_result(b + 1), author(b)).unwrap();
        }
        assert_eq!(sum.ledger.frames(), SHARDS * 2, "each shard holds the 2 frames once, not once per identity");
        assert_eq!(sum.ledger.bytes(), SHARDS * sum.rolling.held().values.len() * 8);
        let (caught, mate) = (3, 3 + SHARDS as u32);
        assert_eq!(shard_of(caught), shard_of(mate));
        let taken = sum.take_out(caught);
        let expected: Vec<_> =
            (0..batches).filter(|&b| [caught, mate].contains(&author(b))).map(|b| (b, author(b))).collect();
        assert_eq!(taken, expected, "the caught identity's shard: its own results and its shard-mate's");
        assert_eq!(sum.rolling.held().values, held_of((0..batches).filter(|b| !taken.contains(&(*b, author(*b))))));
        assert_eq!(sum.merged.len() as u64, batches - taken.len() as u64);
        let mate_batch = taken.iter().find(|t| t.1 == mate).unwrap().0;
        assert_eq!(sum.add(mate_batch, [0; 32], &full_result(mate_batch + 1), mate), Ok(false), "the mate merges");
        let caught_batch = taken.iter().find(|t| t.1 == caught).unwrap().0;
        assert_eq!(sum.add(caught_batch, [0; 32], &full_result(1), caught), Err(AddError::Caught));
        let second = sum.take_out(1);
        assert!(second.iter().all(|&(_, a)| shard_of(a) == shard_of(1)) && second.len() == 9, "{second:?}");
        let gone: Vec<u64> = taken.iter().chain(&second).map(|t| t.0).filter(|&b| b != mate_batch).collect();
        assert_eq!(sum.rolling.held().values, held_of((0..batches).filter(|b| !gone.contains(b))));
    }

    #[test]
    fn written_frames_leave_the_ledger() {
        let mut sum = sum();
        for batch in 0..3 {
            sum.add(batch, [batch as u8; 32], &result(batch, 5), 2).unwrap();
        }
        assert_eq!(sum.take_final_frames(usize::MAX).range(), 0..1);
        assert_eq!(sum.take_out(2), vec![(2, 2)], "batch 0 and 1's frame was written: only batch 2 is taken back");
        assert_eq!((sum.rolling.held().frames, sum.rolling.final_frames()), (0, 1), "frame 1 is held by no batch now");
    }

    #[test]
    fn frames_under_audit_stay_held() {
        let mut sum = sum();
        for batch in 0..4 {
            sum.add(batch, [batch as u8; 32], &result(batch, 5), 1).unwrap();
        }
        assert_eq!(sum.take_final_frames(1).range(), 0..1, "an audit open on frame 1 keeps it held");
        assert_eq!(sum.take_final_frames(usize::MAX).range(), 1..2);
    }

    /// A windowed plan: batch `b` at position `b` of 12 frames reaching 2 frames either side
    /// (spans `b-2 ..= b+2`, clipped), values from a splitmix stream.
    fn windowed() -> (Vec<(usize, usize)>, Vec<Partial>) {
        let spans: Vec<(usize, usize)> =
            (0..12usize).map(|b| (b.saturating_sub(2), (b + 2).min(11) + 1 - b.saturating_sub(2))).collect();
        let results = spans
            .iter()
            .enumerate()
            .map(|(b, &(first, count))| {
                let mut p = Partial::zeroed_span(3, first, count);
                let mut x = b as u64;
                for v in &mut p.values {
                    x = relight_engine::rng::splitmix64(x);
                    *v = x >> 20;
                }
                p.stats.paths = 10 + b as u64;
                p
            })
            .collect();
        (spans, results)
    }

    /// Every frame of a windowed run (all batches merged, frames written as final).
    fn run_windowed(sum: &mut Sum, results: &[Partial], order: &[u64], author: impl Fn(u64) -> u32) -> Vec<Vec<u64>> {
        let mut written = Vec::new();
        for &b in order {
            sum.add(b, [b as u8; 32], &results[b as usize], author(b)).unwrap();
            let taken = sum.take_final_frames(usize::MAX);
            written.extend(taken.range().map(|k| taken.slab(k).unwrap().to_vec()));
        }
        written
    }

    /// With a reuse window a shard keeps each held frame once (not one copy per result): a catch
    /// after frames were written takes back exactly the shard's part of each held frame (results
    /// whose first frames were written included, those frames keeping them), the batches traced
    /// again make every frame the same bits as a run with no catch, and frames written leave.
    #[test]
    fn a_catch_in_a_window_takes_back_the_shards_frames_and_the_frames_come_out_the_same() {
        let (spans, results) = windowed();
        let author = |b: u64| 1 + (b % 2) as u32;
        let mut reference = Sum::new(RollingSum::new(3, 12, spans.clone()), Vec::new());
        let all: Vec<u64> = (0..12).collect();
        let expected = run_windowed(&mut reference, &results, &all, author);
        assert_eq!(expected.len(), 12);

        let mut sum = Sum::new(RollingSum::new(3, 12, spans.clone()), Vec::new());
        // Batch 7 late: frames 5.. stay held, batches 3..=6 have written first frames.
        let early: Vec<u64> = (0..7).chain(8..11).collect();
        let mut written = run_windowed(&mut sum, &results, &early, author);
        assert_eq!(sum.rolling.first_held(), 5);
        assert!(sum.ledger.frames() <= 2 * sum.rolling.held_frames(), "each shard at most the held frames");
        assert_eq!(sum.ledger.bytes(), sum.ledger.frames() * 3 * 3 * 8);
        assert_eq!(sum.partly_written_in_shard(2), 2, "batches 3 and 5 reach frames before 5, written");
        let taken = sum.take_out(2);
        // Identity 2's batches (odd) reaching frame 5 or later: 3 (frames 1..5, 1..4 written) and up.
        assert_eq!(taken, vec![(3, 2), (5, 2), (9, 2)], "the caught shard's batches reaching held frames");
        let kept: Vec<&Partial> = (0..11)
            .filter(|b| !taken.iter().any(|t| t.0 == *b as u64))
            .filter(|&b| b != 7)
            .map(|b| &results[b])
            .collect();
        for frame in 5..sum.rolling.first_held() + sum.rolling.held_frames() {
            for row in 0..3 {
                let value: u64 = kept
                    .iter()
                    .filter(|p| (p.frame_offset..p.frame_offset + p.frames).contains(&frame))
                    .map(|p| p.values[(row * p.frames + frame - p.frame_offset) * 3])
                    .sum();
                assert_eq!(sum.rolling.held_value(row, frame, 0), Some(value), "frame {frame} row {row}");
            }
        }
        // Traced again by the other identity (same results: deterministic), and batch 7 at last.
        written.extend(run_windowed(&mut sum, &results, &[9, 7, 3, 5, 11], |_| 1));
        assert_eq!(written, expected, "the same bits as the run with no catch");
        assert!(sum.ledger.is_empty() && sum.ledger.bytes() == 0, "every frame written: nothing revocable");
    }
}
