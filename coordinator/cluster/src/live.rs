//! The live page of `relight serve`, on the `--metrics` address (same binding rules as the
//! viewer: loopback needs no token, anywhere else every request but `/metrics` does; the page
//! never holds the token):
//!
//! - `GET /live` — batches done/leased/pending, expired leases, refused results, paths/s, ETA,
//!   the workers (id, name, address, threads, paths/s, last heartbeat, held and merged batches,
//!   blocklisted), and the frames already final in the viewer.
//! - `GET /live/status` — the same as JSON (the page polls it every second).
//! - `GET /view/...` — the viewer over OUT, which shows the frames `radiosity.npy` holds so far.
//! - `GET /metrics` — Prometheus, without a token, as before.
//!
//! Served by the same bounded HTTP/1.1 server as `relight view` (hyper + axum) instead of the
//! hand-written `/metrics` responder it replaces.

use super::progress::Progress;
use super::service::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::get;
use axum::Router;
use relight_view::access::{self, Access};
use relight_view::out_folder::OutFolder;
use relight_view::{http, routes};
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;

/// `/live/status`.
#[derive(Serialize)]
struct LiveStatus {
    #[serde(flatten)]
    progress: Progress,
    results_refused: u64,
    results_duplicate: u64,
    workers: Vec<WorkerRow>,
    frames: Frames,
}

#[derive(Serialize)]
struct WorkerRow {
    id: u64,
    name: String,
    address: Option<String>,
    threads: u32,
    /// Paths merged from it per second since it registered.
    paths_per_second: f64,
    last_heartbeat_seconds: f64,
    batches_held: usize,
    batches_merged: u64,
    blocklisted: bool,
}

#[derive(Serialize)]
struct Frames {
    total: usize,
    #[serde(rename = "final")]
    final_frames: usize,
    /// Why the viewer cannot show the run, if it cannot.
    viewer_error: Option<String>,
}

#[derive(Clone)]
struct Live {
    state: Arc<State>,
    folder: Result<Arc<OutFolder>, String>,
}

fn workers(state: &State) -> Vec<WorkerRow> {
    let now = state.now();
    let views = state.scheduler.lock().expect("lock").worker_views();
    let roster = state.roster.entries();
    views
        .into_iter()
        .map(|view| {
            let entry = roster.get(&view.id).cloned().unwrap_or_default();
            let seconds = now.saturating_sub(entry.joined_millis) as f64 / 1000.0;
            WorkerRow {
                id: view.id,
                name: entry.name,
                address: entry.address.map(|a| a.to_string()),
                threads: entry.threads,
                paths_per_second: entry.merged_paths as f64 / seconds.max(1e-3),
                last_heartbeat_seconds: now.saturating_sub(view.last_seen) as f64 / 1000.0,
                batches_held: view.held,
                batches_merged: entry.merged_batches,
                blocklisted: view.blocklisted,
            }
        })
        .collect()
}

async fn status(axum::extract::State(live): axum::extract::State<Live>) -> Response {
    let state = live.state.clone();
    let folder = live.folder.clone();
    let status = tokio::task::spawn_blocking(move || {
        let meters = &state.meters;
        let (final_frames, viewer_error) = match folder.map(|f| f.status()) {
            Ok(Ok(status)) => (status.final_frames, None),
            Ok(Err(e)) | Err(e) => (0, Some(e)),
        };
        LiveStatus {
            progress: Progress::of(&state),
            results_refused: meters.refused.load(std::sync::atomic::Ordering::Relaxed),
            results_duplicate: meters.duplicates.load(std::sync::atomic::Ordering::Relaxed),
            workers: workers(&state),
            frames: Frames { total: state.frames, final_frames, viewer_error },
        }
    })
    .await
    .expect("the status task does not panic");
    ([(header::CONTENT_TYPE, "application/json")], serde_json::to_string(&status).expect("serialises")).into_response()
}

/// The live page's routes over `state`, with the viewer of `out` under `/view/`.
pub fn router(state: Arc<State>, out: &Path, access: Arc<Access>) -> Router {
    let folder = OutFolder::open(out).map(Arc::new);
    let viewer = match &folder {
        Ok(folder) => {
            Router::new().route("/view/", get(routes::page)).nest("/view", routes::data_routes(folder.clone()))
        }
        Err(why) => {
            let why = why.clone();
            let unavailable = move || async move { (StatusCode::SERVICE_UNAVAILABLE, format!("{why}\n")) };
            Router::new().route("/view/", get(unavailable.clone())).route("/view/{*rest}", get(unavailable))
        }
    };
    let metrics_state = state.clone();
    let guarded = Router::new()
        .route("/", get(|| async { Redirect::to("/live") }))
        .route("/live", get(|| async { relight_view::assets::response("live.html") }))
        .route("/live/status", get(status))
        .route("/view", get(|| async { Redirect::to("/view/") }))
        .with_state(Live { state, folder })
        .merge(viewer)
        .layer(axum::middleware::from_fn_with_state(access.clone(), access::guard));
    Router::new()
        .route("/metrics", get(move || async move { metrics(&metrics_state) }))
        .merge(routes::asset_routes())
        .nest("/view", routes::asset_routes())
        .merge(access::login_routes(access))
        .merge(guarded)
}

fn metrics(state: &State) -> Response {
    let body = super::metrics::render(state);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], body).into_response()
}

/// Serves the live page, the viewer of `out` and `/metrics` on `listener` until dropped.
pub async fn serve(listener: tokio::net::TcpListener, state: Arc<State>, out: std::path::PathBuf, token: String) {
    let bound = listener.local_addr().expect("a bound listener has an address");
    let access = Arc::new(Access::new(bound, Some(&token)).expect("with a token every address is allowed"));
    let app = router(state, &out, access);
    http::serve(listener, app).await
}
