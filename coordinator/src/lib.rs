//! # relight — the front door
//!
//! The `relight` command: `relight render JOB --out DIR` reads a job, traces it in this process
//! on all cores (or the given thread count) and writes `radiosity.npy`, per-frame EXR/PNG and
//! `run.json`. The engine lives in `relight_engine` (crate `relight-worker`).
//!
//! - [`cli`]: argument parsing and the commands.
//! - [`render`]: planning path ids into batches, tracing them with progress, exact merge.
//! - [`output`]: the output files and `run.json`; [`npy`], [`image`]: their formats.
//! - [`progress`]: the progress bar.
//! - [`patches`]: `relight patches`, the job's patches as JSON for other tools.

pub mod bench;
pub mod charts;
pub mod cli;
pub mod cluster;
pub mod image;
pub mod npy;
pub mod output;
pub mod patches;
pub mod progress;
pub mod render;
pub mod study;
