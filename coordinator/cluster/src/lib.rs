//! The cluster: a coordinator serving seeded path batches over gRPC to `relight-worker`s.
//!
//! - [`scheduler`]: the pure lease/merge state machine (simulated in tests/scheduler_simulation.rs).
//! - [`service`]: the gRPC service over the shared state: judges results and merges them.
//! - [`buffers`]: the value buffers results are decoded into, reused from result to result.
//! - [`sum`]: the running sum and the batches in it, under one lock.
//! - [`auth`]: the bearer-token interceptor (constant-time compare); [`connections`]: at most
//!   so many at once, each closed when idle (no request for `--idle-seconds`).
//! - [`checkpoint`]: atomic checkpoints of the sum, the done batches and the verification's state
//!   ([`trust`]); [`resume`]: whether one may be resumed (the same run's identity and plan, a
//!   possible state).
//! - [`metrics`]: Prometheus text metrics on an opt-in address.
//! - [`live`]: the live page (and the viewer of OUT) on that address; [`progress`] and
//!   [`roster`]: what it shows.
//! - [`serve`]: running it all: listener, health, TLS, progress; [`local`]: local worker
//!   processes, which die with their coordinator.
pub mod audit;
pub mod auth;
pub mod buffers;
pub mod checkpoint;
pub mod connections;
pub mod ledger;
pub mod live;
pub mod local;
pub mod metrics;
pub mod progress;
pub mod rebuild;
pub mod resume;
pub mod roster;
pub mod scheduler;
pub mod serve;
pub mod service;
pub mod sum;
pub mod trust;
pub mod verify;
