//! relight's wire: the gRPC types and stubs generated from `relight.proto` at build time
//! ([`v1`]), the protocol's limits, and every conversion between wire messages and engine types
//! ([`convert`]), in one place that both ends (the coordinator's service in `relight-cluster`,
//! the worker's client in `relight-worker`) use.
//!
//! The engine (`relight_engine`) never sees wire types: this crate depends on it, not the
//! reverse.

pub mod convert;

pub mod values;

pub mod v1 {
    tonic::include_proto!("relight.v1");
}

/// Bumped on any incompatible change of `relight.proto`'s meaning.
/// 2: values travel as `ResultChunk.encoded` ([`values`]), not packed varints.
pub const PROTOCOL_VERSION: u32 = 2;
/// Most accumulator values one `ResultChunk` carries (a multiple of [`values::BLOCK`]; at most
/// 8 bytes each and a header byte per block encoded, well inside [`MAX_MESSAGE_BYTES`]).
pub const MAX_CHUNK_VALUES: usize = 1 << 18;
const _: () = assert!(MAX_CHUNK_VALUES % values::BLOCK == 0);
const _: () = assert!(MAX_CHUNK_VALUES * 8 + MAX_CHUNK_VALUES / values::BLOCK + 1024 < MAX_MESSAGE_BYTES);
/// The explicit message size limit both sides set (decode and encode).
pub const MAX_MESSAGE_BYTES: usize = 4 << 20;
