//! The cluster: a coordinator serving seeded path batches over gRPC to `relight-worker`s.
//!
//! - [`scheduler`]: the pure lease/merge state machine (simulated in tests/scheduler_simulation.rs).
pub mod scheduler;
