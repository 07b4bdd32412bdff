//! # relight_engine — light-source animation in radiosity
//!
//! The light-transport engine of relight: it reads a job (TOML) and its scene (OBJ + MTL),
//! builds the patches and a BVH, and traces shooting random walks for an animated light with
//! either the classical estimator or the paper's path reuse (see `docs/method.md`).
//!
//! Map (one concept per file):
//! - [`error`]: one-line input errors naming file, line or key; [`files`]: reading them (regular
//!   files only, each kind with a size cap).
//! - [`job`]: the job file, validated; [`bundle`]: a job and its files as text (disk, embedded, wire).
//! - [`identity`]: a run's identity, every input that changes the sum's bits (job after its
//!   overrides, scene files, engine), as `key = value` lines: checkpoints and workers compare it.
//! - [`obj`]: the OBJ/MTL reader.
//! - [`budget`]: what a job costs (patches, sums, threads, pictures, processes), checked against
//!   stated limits and the machine's memory before any of it is allocated.
//! - [`scene`]: patches, their validation and `patch_size` splitting.
//! - [`light`]: the rectangular emitter's pose per frame.
//! - [`rng`], [`sampling`]: per-path streams and IEEE-exact sampling; [`qmc`]: Owen-scrambled
//!   Sobol' points, each from its index (randomized quasi-Monte Carlo).
//! - [`bvh`]: nearest-hit, occlusion and shadow-packet queries on our 8-wide BVH (binned SAH).
//! - [`accum`]: exact fixed-point accumulators (`Partial`) and their merge; [`slabs`]: the
//!   frame-major ones classical paths trace into (`FrameSlabs`).
//! - [`pages`]: the huge-page hint for large, randomly accessed arrays (accumulators, BVH, surfaces).
//! - [`simd`]: which SIMD paths run (AVX2 + FMA where present; `RELIGHT_SIMD=sse` forces SSE).
//! - [`trace`]: the classical and reuse estimators; `Renderer::trace_range`; its `mixture.rs`: the
//!   reuse weights (4), (5), the densities of all positions four at a time.
//! - [`render`]: the in-process render: the path ids planned into batches, traced on a pool, summed
//!   whole or streamed frame by frame; [`plan`]: the default batch size from a pilot's timing;
//!   [`rolling`]: the sum of the frames not yet final (`RollingSum`); [`memory`]: what a run may take.
//! - [`sides`]: which side of a patch a ray arrives on; one row per patch or one per side.
//! - [`mod@reference`]: deterministic references — Lambert's polygon formula, a form-factor solve.
//!
//! Invariant: tracing is pure. The bits of a `Partial` depend only on (job, range of path ids);
//! no clock, thread id or global RNG reaches it, and merging is exact integer addition.

pub mod accum;
pub mod budget;
pub mod bundle;
pub mod bvh;
pub mod cpu;
pub mod error;
pub mod files;
pub mod identity;
pub mod job;
pub mod light;
pub mod obj;
pub mod pages;
pub mod plan;
pub mod qmc;
pub mod reference;
pub mod render;
pub mod rng;
pub mod rolling;
pub mod sampling;
pub mod scene;
pub mod sides;
pub mod simd;
pub mod slabs;
pub mod trace;

pub use accum::{Partial, TraceStats};
pub use bundle::{prepare, Bundle};
pub use error::InputError;
pub use job::{Continuations, Job, Method, Overrides, ReuseWindow, Sampling, WalkMode, MAX_CONTINUATIONS};
pub use sides::Sides;
pub use trace::{Candidate, ContinuationsChoice, Progress, Renderer, Settings, WindowChoice, SHADOW_RAY_COST};

/// The engine's version, recorded in every `run.json` and checkpoint and checked between cluster
/// peers. Raised whenever output bits change, so that partial sums of different bits are never mixed.
pub const ENGINE_VERSION: &str = env!("CARGO_PKG_VERSION");
