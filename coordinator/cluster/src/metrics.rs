//! Prometheus metrics on an opt-in address (`relight serve --metrics ADDR`): `GET /metrics` in
//! the text format, without a token (bind it to a private address), served with the live page
//! (`live.rs`).

use super::progress::Progress;
use super::service::State;
use std::fmt::Write as _;
use std::sync::atomic::Ordering;

/// The metrics text for the current state.
pub fn render(state: &State) -> String {
    let progress = Progress::of(state);
    let (stats, held) = {
        let sum = state.sum.lock().expect("lock");
        (sum.rolling.stats(), sum.rolling.held_frames())
    };
    let b = &progress.batches;
    let m = &state.meters;
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
        let _ = writeln!(out, "# HELP relight_{name} {help}\n# TYPE relight_{name} {kind}\nrelight_{name} {value}");
    };
    metric("batches", "gauge", "Batches in the job.", b.total as f64);
    metric("batches_done", "gauge", "Batches summed.", b.done as f64);
    metric("batches_leased", "gauge", "Batches leased to workers now.", b.leased as f64);
    metric("batches_pending", "gauge", "Batches waiting for a worker.", b.pending as f64);
    metric(
        "leases_expired_total",
        "counter",
        "Leases that expired (dead or stalled workers).",
        b.expired_leases as f64,
    );
    metric(
        "results_refused_total",
        "counter",
        "Results refused (forged, wrong shape, not leased).",
        m.refused.load(Ordering::Relaxed) as f64,
    );
    metric(
        "results_duplicate_total",
        "counter",
        "Duplicate results dropped (equal bits).",
        m.duplicates.load(Ordering::Relaxed) as f64,
    );
    metric("paths", "gauge", "Path ids in the job.", progress.paths_total as f64);
    metric("paths_done", "gauge", "Path ids summed.", progress.paths_done as f64);
    metric("frames", "gauge", "Frames in the job.", state.frames as f64);
    let written = state.frames_written.load(Ordering::Relaxed) as f64;
    metric("frames_written", "gauge", "Frames final and written to the outputs.", written);
    metric("frames_held", "gauge", "Frames whose sums the coordinator holds now.", held as f64);
    metric("rays_total", "counter", "Rays traced in summed batches (nearest and shadow).", stats.rays() as f64);
    metric("workers_alive", "gauge", "Workers heard from within three lease periods.", progress.workers_alive as f64);
    let blocklisted = progress.workers_blocklisted as f64;
    metric("workers_blocklisted", "gauge", "Workers blocklisted for mismatching results.", blocklisted);
    let eta = progress.eta_seconds.unwrap_or(f64::NAN);
    metric("eta_seconds", "gauge", "Estimated seconds until every batch is summed.", eta);
    metric(
        "merge_seconds_total",
        "counter",
        "Time spent merging results.",
        m.merge_nanos.load(Ordering::Relaxed) as f64 * 1e-9,
    );
    metric(
        "received_bytes_total",
        "counter",
        "Result bytes received.",
        m.received_bytes.load(Ordering::Relaxed) as f64,
    );
    out
}
