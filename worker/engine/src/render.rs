//! The in-process render: plan the job's path ids into batches, trace them on a rayon pool
//! (reporting into a `Progress` the caller may display), merge the partials exactly: all of them
//! into one sum ([`trace_all`]), or batch after batch in frame order into a [`RollingSum`] that
//! hands out each frame once final ([`stream`]), so memory follows the unfinished span only.

use crate::rolling::{FinalFrames, RollingSum};
use crate::{Partial, Progress, Renderer, TraceStats};
use std::time::Instant;

/// A batch: a contiguous range of path ids.
pub type Batch = std::ops::Range<u64>;

/// Cuts `0..total` into batches of `size` ids (the last may be shorter).
pub fn plan(total: u64, size: u64) -> Vec<Batch> {
    assert!(size > 0, "batch size must be positive");
    (0..total.div_ceil(size)).map(|b| b * size..((b + 1) * size).min(total)).collect()
}

/// Per batch of `plan`, the frames its result covers `(first, count)`.
pub fn spans(renderer: &Renderer, plan: &[Batch]) -> Vec<(usize, usize)> {
    plan.iter().map(|batch| renderer.frame_span(batch)).collect()
}

fn pool(threads: usize) -> Result<rayon::ThreadPool, String> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| format!("cannot start {threads} threads: {e}"))
}

const OVERFLOW: &str =
    "an accumulator overflowed: the job's deposits exceed the fixed-point range (please report this job)";

/// Traces the job's batches of `batch_size` in frame order on `threads` threads (each batch
/// spread over all of them), counting into `progress`; after each batch hands the frames that
/// became final to `emit`, in order, each once. Returns the counters and the trace seconds (which
/// include any wait on `emit`). The frames' sums are those of [`trace_all`], bit for bit.
pub fn stream(
    renderer: &Renderer,
    threads: usize,
    batch_size: u64,
    progress: &Progress,
    emit: &mut dyn FnMut(FinalFrames) -> Result<(), String>,
) -> Result<(TraceStats, f64), String> {
    let pool = pool(threads)?;
    let plan = plan(renderer.total_paths(), batch_size);
    let mut sum = RollingSum::new(renderer.rows(), renderer.frames(), spans(renderer, &plan));
    let start = Instant::now();
    for (index, batch) in plan.into_iter().enumerate() {
        let partial = pool.install(|| renderer.trace_range(batch, Some(progress)));
        sum.merge(index, partial);
        if sum.overflowed() {
            return Err(OVERFLOW.into());
        }
        let finals = sum.take_final_frames();
        if !finals.is_empty() {
            emit(finals)?;
        }
    }
    assert!(sum.is_complete() && sum.first_held() == renderer.frames(), "every frame was handed out");
    Ok((sum.stats(), start.elapsed().as_secs_f64()))
}

/// Traces every batch on `threads` threads, counting into `progress`, and returns the exact sum
/// of every frame and the trace seconds (studies and tests; renders [`stream`]).
pub fn trace_all(
    renderer: &Renderer,
    threads: usize,
    batch_size: u64,
    progress: &Progress,
) -> Result<(Partial, f64), String> {
    let pool = pool(threads)?;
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
        return Err(OVERFLOW.into());
    }
    Ok((sum, seconds))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::Method;

    /// Streamed frames, converted as they leave, are the whole sum's radiosity bit for bit, and
    /// leave in order, each once: classical, windowed and full reuse, several batch sizes.
    #[test]
    fn streamed_frames_equal_the_whole_sum() {
        let bundle = crate::Bundle::embedded();
        let job = bundle.job().unwrap();
        for (method, window) in [(Method::Classical, None), (Method::Reuse, Some(2)), (Method::Reuse, None)] {
            let settings = crate::Settings { method, paths: 60, window, auto_window: false, ..job.settings() };
            let r = Renderer::new(bundle.scene(&job).unwrap(), job.light.clone(), settings);
            let (whole, _) = trace_all(&r, 2, r.total_paths(), &Progress::default()).unwrap();
            let expected = r.radiosity(&whole);
            for batch in [7, 60, 250, r.total_paths()] {
                let mut got = Vec::new();
                let mut emit = |finals: FinalFrames| {
                    assert_eq!(finals.range().start * r.rows() * 3, got.len(), "frames in order");
                    got.extend(r.radiosity_final(&finals, finals.range()));
                    Ok(())
                };
                let (stats, _) = stream(&r, 2, batch, &Progress::default(), &mut emit).unwrap();
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert!(
                    bits(&got) == bits(&expected),
                    "{method:?} {window:?}, batches of {batch}: the radiosity differs"
                );
                assert_eq!(stats, whole.stats);
            }
        }
    }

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
