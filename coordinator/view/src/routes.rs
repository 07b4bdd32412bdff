//! The viewer's HTTP endpoints over one output folder. Paths are relative to where the page is
//! mounted (`/` for `relight view`, `/view/` on the live page):
//!
//! - `GET ./` — the page; `GET ./assets/NAME` — its scripts and three.js (no token needed).
//! - `GET ./api/scene` — `view.json`, the frames final now, the PNG exposure, the tone map.
//! - `GET ./api/mesh` — `mesh.bin`.
//! - `GET ./api/status` — the frames final now (polled while a job streams them).
//! - `GET ./api/frame/K` — frame `K` (1-based) of `radiosity.npy`: `rows x 3` little-endian
//!   float32, read from the file at its offset (so a 10,000-frame job opens as fast as a
//!   30-frame one); 404 while the frame is not final.

use super::out_folder::OutFolder;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use relight_output::image::tone;
use std::sync::Arc;

#[derive(Clone)]
struct Viewer {
    folder: Arc<OutFolder>,
    mesh: Bytes,
}

/// The run's data (`./api/...`): behind the access guard.
pub fn data_routes(folder: Arc<OutFolder>) -> Router {
    let mesh = Bytes::from_owner(folder.mesh.clone());
    Router::new()
        .route("/api/scene", get(scene))
        .route("/api/mesh", get(mesh_bytes))
        .route("/api/status", get(status))
        .route("/api/frame/{k}", get(frame))
        .with_state(Viewer { folder, mesh })
}

/// The pages' static files (`./assets/NAME`): open, so that the login form has its style; they
/// hold nothing of the run.
pub fn asset_routes() -> Router {
    Router::new()
        .route("/assets/{*name}", get(|Path(name): Path<String>| async move { super::assets::response(&name) }))
        .route("/favicon.ico", get(|| async { StatusCode::NO_CONTENT }))
}

/// The viewer page.
pub async fn page() -> Response {
    super::assets::response("viewer.html")
}

fn json(value: &serde_json::Value) -> Response {
    ([(header::CONTENT_TYPE, "application/json")], value.to_string()).into_response()
}

fn failed(message: String) -> Response {
    (StatusCode::INTERNAL_SERVER_ERROR, format!("{message}\n")).into_response()
}

/// The tone map of the PNG previews (`image::tone`), for the page's shader.
pub fn tone_constants() -> serde_json::Value {
    serde_json::json!({
        "linear_limit": tone::SRGB_LINEAR_LIMIT,
        "linear_slope": tone::SRGB_LINEAR_SLOPE,
        "scale": tone::SRGB_SCALE,
        "offset": tone::SRGB_OFFSET,
        "gamma": tone::SRGB_GAMMA,
    })
}

async fn scene(State(viewer): State<Viewer>) -> Response {
    let folder = viewer.folder.clone();
    let answer = tokio::task::spawn_blocking(move || {
        let status = folder.status()?;
        Ok::<_, String>(serde_json::json!({
            "view": folder.info,
            "status": status,
            "png_exposure": folder.png_exposure(),
            "tone": tone_constants(),
            "title": folder.dir.display().to_string(),
            "rebuilt": folder.rebuilt,
        }))
    })
    .await
    .expect("the scene task does not panic");
    answer.map_or_else(failed, |value| json(&value))
}

async fn mesh_bytes(State(viewer): State<Viewer>) -> Response {
    ([(header::CONTENT_TYPE, "application/octet-stream")], viewer.mesh).into_response()
}

async fn status(State(viewer): State<Viewer>) -> Response {
    let folder = viewer.folder.clone();
    match tokio::task::spawn_blocking(move || folder.status()).await.expect("the status task does not panic") {
        Ok(status) => json(&serde_json::json!(status)),
        Err(message) => failed(message),
    }
}

async fn frame(State(viewer): State<Viewer>, Path(k): Path<String>) -> Response {
    let frames = viewer.folder.info.frames;
    let Some(index) = k.parse::<usize>().ok().filter(|k| (1..=frames).contains(k)).map(|k| k - 1) else {
        return (StatusCode::BAD_REQUEST, format!("frame {k}: the job has frames 1 to {frames}\n")).into_response();
    };
    let folder = viewer.folder.clone();
    match tokio::task::spawn_blocking(move || folder.frame_bytes(index)).await.expect("the frame task does not panic") {
        Ok(Some(bytes)) => ([(header::CONTENT_TYPE, "application/octet-stream")], bytes).into_response(),
        Ok(None) => (StatusCode::NOT_FOUND, format!("frame {k} is not final yet\n")).into_response(),
        Err(message) => failed(message),
    }
}
