//! The in-process render: plan the job's path ids into batches, trace them on a rayon pool
//! (reporting into a `Progress` the caller may display), merge the partials exactly.

use crate::{Partial, Progress, Renderer};
use std::time::Instant;

/// A batch: a contiguous range of path ids.
pub type Batch = std::ops::Range<u64>;

/// Cuts `0..total` into batches of `size` ids (the last may be shorter).
pub fn plan(total: u64, size: u64) -> Vec<Batch> {
    assert!(size > 0, "batch size must be positive");
    (0..total.div_ceil(size)).map(|b| b * size..((b + 1) * size).min(total)).collect()
}

/// The default in-process batch size: the whole job (batches matter to the cluster; here they
/// would only add merges).
pub fn default_batch_size(total: u64) -> u64 {
    total.max(1)
}

/// Traces every batch on `threads` threads, counting into `progress`, and returns the exact sum
/// and the trace seconds.
pub fn trace_all(
    renderer: &Renderer,
    threads: usize,
    batch_size: u64,
    progress: &Progress,
) -> Result<(Partial, f64), String> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| format!("cannot start {threads} threads: {e}"))?;
    let total = renderer.total_paths();
    let start = Instant::now();
    // The first batch's partial becomes the sum (no extra zeroed copy of the accumulators).
    let mut sum: Option<Partial> = None;
    for batch in plan(total, batch_size) {
        let partial = pool.install(|| renderer.trace_range(batch, Some(progress)));
        match sum.as_mut() {
            None if partial.is_full(renderer.frames()) => sum = Some(partial),
            None => {
                let mut total = Partial::zeroed(renderer.rows(), renderer.frames());
                total.merge(&partial);
                sum = Some(total);
            }
            Some(total) => total.merge(&partial),
        }
    }
    let sum = sum.unwrap_or_else(|| Partial::zeroed(renderer.rows(), renderer.frames()));
    let seconds = start.elapsed().as_secs_f64();
    if sum.overflowed {
        return Err(
            "an accumulator overflowed: the job's deposits exceed the fixed-point range (please report this job)"
                .into(),
        );
    }
    Ok((sum, seconds))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_covers_every_id_once() {
        for (total, size) in [(10, 3), (9, 3), (1, 5), (1000, 128)] {
            let batches = plan(total, size);
            let ids: Vec<u64> = batches.iter().flat_map(|b| b.clone()).collect();
            assert_eq!(ids, (0..total).collect::<Vec<_>>());
            assert!(batches.iter().all(|b| b.end - b.start <= size && b.end > b.start));
        }
    }
}
