//! The cluster: a coordinator serving seeded path batches over gRPC to `relight-worker`s.
//!
//! - [`scheduler`]: the pure lease/merge state machine (simulated in tests/scheduler_simulation.rs).
//! - [`service`]: the gRPC service over the shared state; results become `Partial`s here.
//! - [`auth`]: the bearer-token interceptor (constant-time compare).
//! - [`checkpoint`]: atomic checkpoints of the sum and the done batches; `--resume`.
//! - [`metrics`]: Prometheus text metrics on an opt-in address.
//! - [`serve`]: running it all: listener, health, TLS, progress, local workers.
pub mod auth;
pub mod checkpoint;
pub mod metrics;
pub mod scheduler;
pub mod serve;
pub mod service;
