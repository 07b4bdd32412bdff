//! One result being received: its chunks checked in order and decoded, in one pass over each
//! chunk's bytes, into a reused buffer, while the pass also sums every channel (for the
//! plausibility check; `values::Decoder`), and the bytes are hashed (the batch's digest). Nothing here takes a lock
//! but the buffer pool's, for a moment; judging and merging are the caller's.

use super::service::State;
use relight_engine::{Partial, TraceStats};
use relight_proto::v1::ResultChunk;
use relight_proto::values::Decoder;
use relight_proto::MAX_CHUNK_VALUES;
use std::sync::Mutex;

/// Value buffers kept between results (their pages stay mapped: no page faults and no zeroing
/// of a fresh `patches x frames x 3` array for every result).
#[derive(Default)]
pub struct Buffers(Mutex<Vec<Vec<u64>>>);

impl Buffers {
    fn take(&self) -> Vec<u64> {
        self.0.lock().expect("buffer pool lock").pop().unwrap_or_default()
    }

    /// Keeps `values`' memory for the next result (at most `most` buffers are kept).
    pub fn give_back(&self, values: Vec<u64>, most: usize) {
        let mut pool = self.0.lock().expect("buffer pool lock");
        if pool.len() < most {
            pool.push(values);
        }
    }
}

/// A received result, checked for its shape and order, before judging.
pub struct Received {
    pub worker: u64,
    pub batch: u64,
    pub partial: Partial,
    /// BLAKE3 of the shape, the canonical encoding of the values and the counters.
    pub digest: [u8; 32],
    /// Per channel, the sum of the values (u128: no sum of u64 values overflows it).
    pub channel_totals: [u128; 3],
    /// Its chunks' size on the wire.
    pub bytes: u64,
}

pub struct Incoming {
    worker: u64,
    batch: u64,
    chunk_count: u32,
    next_chunk: u32,
    /// Values decoded so far (the buffer's length is the result's, its values past these stale).
    filled: usize,
    decoder: Decoder,
    values: Vec<u64>,
    /// Encoded bytes of the chunks received.
    bytes: u64,
    hasher: blake3::Hasher,
    stats: Option<TraceStats>,
    patches: usize,
    frames: usize,
    frame_offset: usize,
}

impl Incoming {
    /// Starts receiving the result whose first chunk is `first`: refused unless its batch was
    /// leased to its worker and its shape is the batch's.
    pub fn start(state: &State, first: &ResultChunk) -> Result<Incoming, String> {
        let (worker, batch) = (first.worker_id, first.batch_id);
        if batch as usize >= state.plan.len() {
            return Err(format!("unknown batch {batch}"));
        }
        if !state.scheduler.lock().expect("scheduler lock poisoned").was_leased(worker, batch) {
            return Err(format!("batch {batch} was never leased to worker {worker}"));
        }
        let (offset, frames) = state.spans[batch as usize];
        if (first.patches, first.frames, first.frame_offset) != (state.patches as u64, frames as u64, offset as u64) {
            return Err(format!(
                "result shape {} patches x {} frames from frame {}, batch {batch} covers {} x {frames} from frame {offset}",
                first.patches, first.frames, first.frame_offset, state.patches
            ));
        }
        let expected = state.patches * frames * 3;
        let max_chunks = expected.div_ceil(MAX_CHUNK_VALUES).max(1) as u32;
        if first.chunk_count == 0 || first.chunk_count > max_chunks {
            return Err(format!("{} chunks: a result has 1 to {max_chunks}", first.chunk_count));
        }
        // Every value is written before the result is used (`finish` checks they all came), so
        // a reused buffer is not zeroed again.
        let mut values = state.buffers.take();
        values.resize(expected, 0);
        let mut hasher = blake3::Hasher::new();
        for word in [state.patches, frames, offset, expected] {
            hasher.update(&(word as u64).to_le_bytes());
        }
        Ok(Incoming {
            worker,
            batch,
            chunk_count: first.chunk_count,
            next_chunk: 0,
            filled: 0,
            decoder: Decoder::default(),
            values,
            bytes: 0,
            hasher,
            stats: None,
            patches: state.patches,
            frames,
            frame_offset: offset,
        })
    }

    pub fn worker(&self) -> u64 {
        self.worker
    }

    /// Checks the next chunk's place and decodes its values into the buffer, summing channels.
    pub fn add(&mut self, chunk: &ResultChunk) -> Result<(), String> {
        if (chunk.worker_id, chunk.batch_id, chunk.chunk_count) != (self.worker, self.batch, self.chunk_count) {
            return Err("a result stream mixes batches, workers or chunk counts".into());
        }
        let (filled, count) = (self.filled, chunk.count as usize);
        if chunk.chunk_index != self.next_chunk || chunk.offset as usize != filled {
            return Err(format!("chunk {} at offset {} out of order", chunk.chunk_index, chunk.offset));
        }
        let last = chunk.chunk_index + 1 == self.chunk_count;
        if count > MAX_CHUNK_VALUES || filled + count > self.values.len() || (!last && count != MAX_CHUNK_VALUES) {
            return Err(format!(
                "chunk {} says {count} values: chunks hold {MAX_CHUNK_VALUES}, the last the rest of the result's",
                chunk.chunk_index
            ));
        }
        self.decoder.decode(&chunk.encoded, &mut self.values[filled..filled + count])?;
        self.filled += count;
        self.bytes += prost::Message::encoded_len(chunk) as u64;
        self.hasher.update(&chunk.encoded);
        self.next_chunk += 1;
        if let Some(s) = chunk.stats {
            self.stats =
                Some(TraceStats::from_words([s.paths, s.rays_nearest, s.rays_shadow, s.hits, s.escaped, s.truncated]));
        }
        Ok(())
    }

    /// The whole result, once every chunk is in; its buffer goes back to the pool on refusal.
    pub fn finish(mut self, state: &State) -> Result<Received, String> {
        if self.next_chunk != self.chunk_count || self.filled != self.values.len() {
            let message = format!(
                "incomplete result: {} of {} chunks, {} of {} values",
                self.next_chunk,
                self.chunk_count,
                self.filled,
                self.values.len()
            );
            state.buffers.give_back(self.values, crate::service::MAX_CONCURRENT_SUBMITS);
            return Err(message);
        }
        let Some(stats) = self.stats else {
            state.buffers.give_back(self.values, crate::service::MAX_CONCURRENT_SUBMITS);
            return Err("a result without counters".into());
        };
        for word in stats.to_words() {
            self.hasher.update(&word.to_le_bytes());
        }
        let channel_totals = self.decoder.sums_by_channel();
        let partial = Partial {
            patches: self.patches,
            frames: self.frames,
            frame_offset: self.frame_offset,
            values: self.values,
            stats,
            overflowed: false,
        };
        let digest = self.hasher.finalize().into();
        Ok(Received { worker: self.worker, batch: self.batch, partial, digest, channel_totals, bytes: self.bytes })
    }
}
