//! relight's wire types and gRPC stubs, generated from `relight.proto` at build time.
//!
//! Wire types stay at the edge: the engine (`relight_engine`) never sees them; the coordinator
//! and worker convert at their gRPC layers.

pub mod v1 {
    tonic::include_proto!("relight.v1");
}

/// Bumped on any incompatible change of `relight.proto`'s meaning.
pub const PROTOCOL_VERSION: u32 = 1;
/// Most accumulator values one `ResultChunk` carries (at most ~10 bytes each as varints).
pub const MAX_CHUNK_VALUES: usize = 1 << 18;
/// The explicit message size limit both sides set (decode and encode).
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;
