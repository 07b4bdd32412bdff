//! relight's wire: the gRPC types and stubs generated from `relight.proto` at build time
//! ([`v1`]), the protocol's limits, and every conversion between wire messages and engine types
//! ([`convert`]), in one place that both ends (the coordinator's service in `relight-cluster`,
//! the worker's client in `relight-worker`) use.
//!
//! The engine (`relight_engine`) never sees wire types: this crate depends on it, not the
//! reverse.

pub mod convert;

pub mod v1 {
    tonic::include_proto!("relight.v1");
}

/// Bumped on any incompatible change of `relight.proto`'s meaning.
pub const PROTOCOL_VERSION: u32 = 1;
/// Most accumulator values one `ResultChunk` carries (at most ~10 bytes each as varints).
pub const MAX_CHUNK_VALUES: usize = 1 << 18;
/// The explicit message size limit both sides set (decode and encode).
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;
