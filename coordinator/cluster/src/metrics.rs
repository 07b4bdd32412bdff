//! Prometheus metrics on an opt-in address (`relight serve --metrics ADDR`): a minimal
//! text-format endpoint, `GET /metrics`, without a token (bind it to a private address).

use super::service::State;
use std::fmt::Write as _;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Most bytes of a request read; most connections served at once.
const MAX_REQUEST_BYTES: usize = 8192;
const MAX_CONNECTIONS: usize = 16;

/// The metrics text for the current state.
pub fn render(state: &State) -> String {
    let now = state.now();
    let (counts, alive, done_paths) = {
        let s = state.scheduler.lock().expect("lock");
        (s.counts(), s.workers_alive(now, 3 * s.config().lease_millis), state.done_paths(&s))
    };
    let (stats, held) = {
        let sum = state.sum.lock().expect("lock");
        (sum.stats(), sum.held_frames())
    };
    let total: u64 = state.plan.last().map_or(0, |r| r.end);
    let elapsed = now as f64 / 1000.0;
    let rate = done_paths as f64 / elapsed.max(1e-3);
    let eta = if rate > 0.0 { (total - done_paths) as f64 / rate } else { f64::NAN };
    let m = &state.meters;
    let mut out = String::new();
    let mut metric = |name: &str, kind: &str, help: &str, value: f64| {
        let _ = writeln!(out, "# HELP relight_{name} {help}\n# TYPE relight_{name} {kind}\nrelight_{name} {value}");
    };
    metric("batches", "gauge", "Batches in the job.", state.plan.len() as f64);
    metric("batches_done", "gauge", "Batches summed.", counts.done as f64);
    metric("batches_leased", "gauge", "Batches leased to workers now.", counts.leased as f64);
    metric("batches_pending", "gauge", "Batches waiting for a worker.", counts.pending as f64);
    metric("leases_expired_total", "counter", "Leases that expired (dead or stalled workers).", counts.expired as f64);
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
    metric("paths", "gauge", "Path ids in the job.", total as f64);
    metric("frames", "gauge", "Frames in the job.", state.frames as f64);
    metric(
        "frames_written",
        "gauge",
        "Frames final and written to the outputs.",
        state.frames_written.load(Ordering::Relaxed) as f64,
    );
    metric("frames_held", "gauge", "Frames whose sums the coordinator holds now.", held as f64);
    metric("paths_done", "gauge", "Path ids summed.", done_paths as f64);
    metric("rays_total", "counter", "Rays traced in summed batches (nearest and shadow).", stats.rays() as f64);
    metric("workers_alive", "gauge", "Workers heard from within three lease periods.", alive as f64);
    metric("workers_blocklisted", "gauge", "Workers blocklisted for mismatching results.", counts.blocklisted as f64);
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

/// Serves `GET /metrics` on `listener` until the task is dropped.
pub async fn serve(listener: tokio::net::TcpListener, state: Arc<State>) {
    let permits = Arc::new(tokio::sync::Semaphore::new(MAX_CONNECTIONS));
    loop {
        let Ok((mut socket, _)) = listener.accept().await else { continue };
        let Ok(permit) = permits.clone().try_acquire_owned() else { continue };
        let state = state.clone();
        tokio::spawn(async move {
            let _permit = permit;
            // Read the whole request head (it may arrive in pieces): closing a socket with unread
            // bytes resets the connection and the client would lose the reply.
            let mut buffer = vec![0u8; MAX_REQUEST_BYTES];
            let mut n = 0;
            while n < buffer.len() && !buffer[..n].windows(4).any(|w| w == b"\r\n\r\n") {
                match tokio::time::timeout(Duration::from_secs(2), socket.read(&mut buffer[n..])).await {
                    Ok(Ok(0)) | Ok(Err(_)) | Err(_) => break,
                    Ok(Ok(read)) => n += read,
                }
            }
            let request = String::from_utf8_lossy(&buffer[..n]);
            let (status, body) = if request.starts_with("GET /metrics") {
                ("200 OK", render(&state))
            } else {
                ("404 Not Found", "only GET /metrics is served here\n".to_string())
            };
            let reply = format!(
                "HTTP/1.1 {status}\r\nContent-Type: text/plain; version=0.0.4\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = tokio::time::timeout(Duration::from_secs(2), socket.write_all(reply.as_bytes())).await;
            let _ = socket.shutdown().await;
        });
    }
}
