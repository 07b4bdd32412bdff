//! The verification state a checkpoint resumes (`trust.rs`), checked against its done batches and
//! sum before anything of it is used, and the ledger rebuilt from it: so that a caught key stays
//! refused, an open audit is traced again before its frames are final, and a result of an
//! identity caught after the resume is taken back out of the sum exactly (with its ledger shard's,
//! `ledger::shard_of`: each shard's frames and batches are checked against its authors' done
//! batches; its values cannot be recomputed, only bounded by the held sum), as if the run had
//! never stopped (docs/reliability.md, "Verified results"). Every refusal is one line naming the
//! field; a checkpoint a tool edited and re-checksummed cannot make the ledger subtract values the
//! sum does not hold (`RollingSum::take_back_frames` asserts that).

use super::audit::IdentityIndex;
use super::ledger::{shard_of, Ledger, Listed, Shard};
use super::scheduler::{BatchId, Digest, RESUMED};
use super::trust::{DoneBatch, LedgerEntry, Trust};
use relight_engine::rolling::RollingSum;
use std::collections::BTreeMap;

/// Distinct keys, open audits in batch order and of done batches only.
pub fn check_identities(trust: &Trust, done: &[DoneBatch]) -> Result<(), String> {
    let mut seen = BTreeMap::new();
    for (index, identity) in trust.identities.iter().enumerate().skip(1) {
        if let Some(before) = seen.insert(identity.key, index) {
            return Err(format!("identities {before} and {index} have the same key"));
        }
    }
    for pair in trust.audits.windows(2) {
        if pair[1].batch <= pair[0].batch {
            return Err(format!(
                "open audits out of order or repeated (batch {} after {})",
                pair[1].batch, pair[0].batch
            ));
        }
    }
    for audit in &trust.audits {
        let Ok(at) = done.binary_search_by_key(&audit.batch, |b| b.id) else {
            return Err(format!("an open audit of batch {}, which is not done", audit.batch));
        };
        if trust.identities[done[at].author as usize].caught.is_some() {
            return Err(format!("an open audit of batch {}, whose author was caught (a catch closes it)", audit.batch));
        }
    }
    Ok(())
}

/// What a ledger holds for these done batches: per shard, every result of an identity (not the
/// trusted index 0) reaching a held frame, with its digest, author and paths, and the held frames
/// they reach together `(first, frames)`.
type Expected = BTreeMap<Shard, ((usize, usize), BTreeMap<BatchId, (Digest, IdentityIndex, u64)>)>;

fn expected(
    done: &[DoneBatch],
    trust: &Trust,
    first_held: usize,
    spans: &[(usize, usize)],
) -> Result<Expected, String> {
    let mut expected = Expected::new();
    for batch in done {
        let span = spans[batch.id as usize];
        if batch.author == RESUMED || span.0 + span.1 <= first_held {
            continue;
        }
        if trust.identities[batch.author as usize].caught.is_some() {
            return Err(format!(
                "batch {} of caught identity {} is in frames still held (a catch takes those out)",
                batch.id, batch.author
            ));
        }
        let paths = batch.paths.1 - batch.paths.0;
        let (first, end) = (span.0.max(first_held), span.0 + span.1);
        let (hull, batches) = expected.entry(shard_of(batch.author)).or_insert(((first, 0), BTreeMap::new()));
        let hull_end = (hull.0 + hull.1).max(end);
        hull.0 = hull.0.min(first);
        hull.1 = hull_end - hull.0;
        batches.insert(batch.id, (batch.digest, batch.author, paths));
    }
    Ok(expected)
}

/// The ledger of a checkpoint checked by `resume::check_consistent`, whose sum resumed as
/// `rolling` (`spans`: each batch's frames): per shard, its frames must be exactly the held
/// frames its done batches reach, its batches exactly those, each counting its paths, the
/// shard's counters their sum, and all shards together within the held sum; an open audit's
/// frames must be held.
pub fn ledger(
    done: &[DoneBatch],
    trust: &Trust,
    entries: Vec<LedgerEntry>,
    rolling: &RollingSum,
    spans: &[(usize, usize)],
) -> Result<Ledger, String> {
    let first_held = rolling.first_held();
    for audit in &trust.audits {
        if spans[audit.batch as usize].0 < first_held {
            return Err(format!(
                "an open audit of batch {}, whose frames were written (frames before {first_held})",
                audit.batch
            ));
        }
    }
    let expected = expected(done, trust, first_held, spans)?;
    let stored: Vec<_> = entries.iter().map(|e| (e.shard, e.span())).collect();
    let wanted: Vec<_> = expected.iter().map(|(shard, (hull, _))| (*shard, *hull)).collect();
    if stored != wanted {
        let at = stored.iter().zip(&wanted).take_while(|(a, b)| a == b).count();
        return Err(format!(
            "its ledger has {} shards, its done batches make {}; the first that differs: {} where they make {}",
            stored.len(),
            wanted.len(),
            stored.get(at).map_or("none".into(), |(i, s)| format!("shard {i} frames {}+{}", s.0, s.1)),
            wanted.get(at).map_or("none".into(), |(i, s)| format!("shard {i} frames {}+{}", s.0, s.1)),
        ));
    }
    for (entry, (_, batches)) in entries.iter().zip(expected.values()) {
        check_listed(entry, batches)?;
    }
    check_within_held(&entries, rolling)?;
    let shards = entries
        .into_iter()
        .zip(expected.into_values())
        .map(|(entry, (_, batches))| {
            let listed = entry
                .batches
                .iter()
                .map(|&(batch, stats)| {
                    let (digest, author, _) = batches[&batch];
                    Listed { batch, digest, author, span: spans[batch as usize], stats }
                })
                .collect();
            (entry, listed)
        })
        .collect();
    let caught = trust.identities.iter().enumerate().filter(|(_, s)| s.caught.is_some());
    Ok(Ledger::restore(shards, caught.map(|(i, _)| i as IdentityIndex)))
}

/// A shard's listed batches are those its done batches make, once each, each counting its
/// paths, and their counters sum to the shard's.
fn check_listed(entry: &LedgerEntry, batches: &BTreeMap<BatchId, (Digest, IdentityIndex, u64)>) -> Result<(), String> {
    let mut ids: Vec<BatchId> = entry.batches.iter().map(|b| b.0).collect();
    ids.sort_unstable();
    if !ids.iter().copied().eq(batches.keys().copied()) {
        let at = ids.iter().zip(batches.keys()).take_while(|(a, b)| a == b).count();
        let name = |b: Option<&BatchId>| b.map_or("none".to_string(), |b| format!("batch {b}"));
        return Err(format!(
            "the ledger's shard {} lists {} batches, its done batches reaching held frames are {}; the first \
             that differs: {} where they make {}",
            entry.shard,
            ids.len(),
            batches.len(),
            name(ids.get(at)),
            name(batches.keys().nth(at))
        ));
    }
    let mut sum = [0u128; 6];
    for (batch, stats) in &entry.batches {
        if stats.paths != batches[batch].2 {
            return Err(format!(
                "the ledger counts {} paths for batch {batch}, its plan {}",
                stats.paths, batches[batch].2
            ));
        }
        sum.iter_mut().zip(stats.to_words()).for_each(|(s, w)| *s += w as u128);
    }
    if sum.iter().zip(entry.partial.stats.to_words()).any(|(s, w)| *s != w as u128) {
        return Err(format!("the ledger's shard {} counts other totals than its batches", entry.shard));
    }
    Ok(())
}

/// The shards together never exceed the held sum, value by value and counter by counter: any
/// of them can be taken back without a borrow. One frame at a time (a sweep over the spans).
fn check_within_held(ledger: &[LedgerEntry], held: &RollingSum) -> Result<(), String> {
    let mut counters = [0u128; 6];
    for entry in ledger {
        counters.iter_mut().zip(entry.partial.stats.to_words()).for_each(|(sum, w)| *sum += w as u128);
    }
    if counters.iter().zip(held.stats().to_words()).any(|(sum, w)| *sum > w as u128) {
        return Err("the ledger's subtotals count more than the sum".into());
    }
    let Some(rows) = ledger.first().map(|e| e.partial.patches) else { return Ok(()) };
    let mut by_start: Vec<&LedgerEntry> = ledger.iter().collect();
    by_start.sort_by_key(|e| e.partial.frame_offset);
    let (first, end) =
        (by_start[0].partial.frame_offset, ledger.iter().map(|e| e.span().0 + e.span().1).max().unwrap_or(0));
    let mut frame_sum = vec![0u128; rows * 3];
    let (mut next, mut active): (usize, Vec<&LedgerEntry>) = (0, Vec::new());
    for frame in first..end {
        while next < by_start.len() && by_start[next].partial.frame_offset == frame {
            active.push(by_start[next]);
            next += 1;
        }
        active.retain(|e| e.partial.frame_offset + e.partial.frames > frame);
        frame_sum.fill(0);
        for entry in &active {
            let p = &entry.partial;
            for row in 0..rows {
                let at = (row * p.frames + frame - p.frame_offset) * 3;
                for c in 0..3 {
                    frame_sum[row * 3 + c] += p.values[at + c] as u128;
                }
            }
        }
        for row in 0..rows {
            for c in 0..3 {
                let value = held.held_value(row, frame, c).ok_or("the ledger reaches frames the sum does not hold")?;
                if frame_sum[row * 3 + c] > value as u128 {
                    return Err(format!(
                        "the ledger's subtotals exceed the sum at frame {frame}, row {row}, channel {c}"
                    ));
                }
            }
        }
    }
    Ok(())
}
