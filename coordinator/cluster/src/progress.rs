//! The job's progress as the metrics and the live page show it: batch counts, paths, rate and
//! ETA, taken under one lock of the scheduler.

use super::scheduler::Counts;
use super::service::State;
use serde::Serialize;

#[derive(Clone, Debug, Serialize)]
pub struct Progress {
    pub batches: Batches,
    pub paths_total: u64,
    pub paths_done: u64,
    pub elapsed_seconds: f64,
    /// Paths summed per second since the coordinator started (resumed batches included).
    pub paths_per_second: f64,
    /// `None` until a batch is summed.
    pub eta_seconds: Option<f64>,
    /// Workers heard from within three lease periods.
    pub workers_alive: usize,
    pub workers_blocklisted: usize,
    pub done: bool,
    /// Why the job failed, if it did.
    pub failure: Option<String>,
}

#[derive(Clone, Copy, Debug, Serialize)]
pub struct Batches {
    pub total: usize,
    pub done: usize,
    pub leased: usize,
    pub pending: usize,
    pub expired_leases: u64,
}

impl Progress {
    pub fn of(state: &State) -> Progress {
        let now = state.now();
        let scheduler = state.scheduler.lock().expect("lock");
        let counts: Counts = scheduler.counts();
        let alive = scheduler.workers_alive(now, 3 * scheduler.config().lease_millis);
        let paths_done = state.done_paths(&scheduler);
        let (done, failure) = (scheduler.is_done(), scheduler.failure().map(ToString::to_string));
        drop(scheduler);
        let paths_total = state.plan.last().map_or(0, |r| r.end);
        let elapsed_seconds = now as f64 / 1000.0;
        let paths_per_second = paths_done as f64 / elapsed_seconds.max(1e-3);
        let eta_seconds = (paths_per_second > 0.0).then(|| (paths_total - paths_done) as f64 / paths_per_second);
        Progress {
            batches: Batches {
                total: state.plan.len(),
                done: counts.done,
                leased: counts.leased,
                pending: counts.pending,
                expired_leases: counts.expired,
            },
            paths_total,
            paths_done,
            elapsed_seconds,
            paths_per_second,
            eta_seconds,
            workers_alive: alive,
            workers_blocklisted: counts.blocklisted,
            done,
            failure,
        }
    }
}
