//! # relight — the front door
//!
//! The `relight` command: `relight render JOB --out DIR` reads a job, traces it in this process
//! on all cores (or the given thread count) and writes `radiosity.npy`, per-frame EXR/PNG and
//! `run.json`. A thin layer over the other crates: the engine (`relight_engine`, with the
//! in-process render `relight_engine::render`), the outputs (`relight_output`), the cluster
//! (`relight_cluster`: `relight serve`, `--local-workers`) and the studies and bench
//! (`relight_study`).
//!
//! - [`cli`]: argument parsing and the commands.
//! - [`failure`]: how a command fails, and its exit code.
//! - [`inprocess`]: the in-process render, frames written by a writer thread as they are final.
//! - [`progress`]: the progress bar.
//! - `study`: the commands `study` and `bench` (feature `study`, on by default; a coordinator
//!   deployment builds without it, and so without plotters).
//! - [`view`]: `relight view` (the pages themselves are `relight_view`'s).
//! - [`patches`]: `relight patches`, the job's patches as JSON for other tools.

pub mod cli;
pub mod failure;
pub mod inprocess;
pub mod patches;
pub mod progress;
#[cfg(feature = "study")]
pub mod study;
pub mod view;
