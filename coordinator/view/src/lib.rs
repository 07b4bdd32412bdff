//! The viewer: the scene's patches coloured by their radiosity in a web page, frame by frame
//! (`relight view OUT`, and `/view/` on the live page of `relight serve`).
//!
//! - [`scene_file`]: `OUT/mesh.bin` and `OUT/view.json`, written by `render` and `serve` before
//!   the trace: the patches' triangles, rows and corners, the light per frame, the camera.
//! - [`out_folder`]: an output folder as the viewer reads it, and which frames are final.
//! - [`routes`]: the HTTP endpoints (`/api/scene`, `/api/mesh`, `/api/frame/K`, ...).
//! - [`access`]: loopback without a token, elsewhere the token (bearer or login cookie).
//! - [`http`]: the bounded HTTP/1.1 server (hyper + axum).
//! - [`assets`]: the pages and the vendored three.js, built into the binary.
//!
//! `relight view` itself is the CLI's (`relight::view`); this crate depends on the engine and the
//! output formats alone, so the cluster's live page can serve the viewer too.
pub mod access;
pub mod assets;
pub mod http;
pub mod out_folder;
pub mod routes;
pub mod scene_file;
