//! The cluster: a coordinator serving seeded path batches over gRPC to `relight-worker`s.
//!
//! - [`scheduler`]: the pure lease/merge state machine (simulated in tests/scheduler_simulation.rs).
//! - [`service`]: the gRPC service over the shared state; results become `Partial`s here.
//! - [`auth`]: the bearer-token interceptor (constant-time compare).
//! - [`checkpoint`]: atomic checkpoints of the sum and the done batches; `--resume`.
//! - [`metrics`]: Prometheus text metrics on an opt-in address.
//! - [`live`]: the live page (and the viewer of OUT) on that address; [`progress`] and
//!   [`roster`]: what it shows.
//! - [`serve`]: running it all: listener, health, TLS, progress, local workers.
pub mod auth;
pub mod checkpoint;
pub mod live;
pub mod metrics;
pub mod progress;
pub mod roster;
pub mod scheduler;
pub mod serve;
pub mod service;
