//! The cluster's side of receiving one result: a batch of the plan, leased to its sender, with
//! the batch's shape, decoded (`relight_proto::convert::Assembly`, where the wire's encoding is
//! read) into a value buffer reused from result to result. Nothing here takes a lock but the
//! scheduler's and the buffer pool's, for a moment; judging and merging are the service's.

use super::scheduler::Refusal;
use super::service::{State, MAX_CONCURRENT_SUBMITS};
use relight_proto::convert::{Assembly, Received, Shape};
use relight_proto::v1::ResultChunk;
use std::sync::Mutex;

/// Value buffers kept between results (their pages stay mapped: no page faults and no zeroing
/// of a fresh `patches x frames x 3` array for every result).
#[derive(Default)]
pub struct Buffers(Mutex<Vec<Vec<u64>>>);

impl Buffers {
    fn take(&self) -> Vec<u64> {
        self.0.lock().expect("buffer pool lock").pop().unwrap_or_default()
    }

    /// Keeps `values`' memory for the next result (at most one buffer per result received at
    /// once).
    pub fn give_back(&self, values: Vec<u64>) {
        let mut pool = self.0.lock().expect("buffer pool lock");
        if pool.len() < MAX_CONCURRENT_SUBMITS {
            pool.push(values);
        }
    }
}

/// Starts receiving the result whose first chunk is `first`: refused unless its batch is in
/// the plan, was leased to its worker, and the chunk has the batch's shape.
pub fn start(state: &State, first: &ResultChunk) -> Result<Assembly, String> {
    let (worker, batch) = (first.worker_id, first.batch_id);
    if batch as usize >= state.plan.len() {
        return Err(Refusal::UnknownBatch(batch).to_string());
    }
    if !state.scheduler.lock().expect("scheduler lock poisoned").was_leased(worker, batch) {
        return Err(Refusal::NotLeased { worker, batch }.to_string());
    }
    let (frame_offset, frames) = state.spans[batch as usize];
    Assembly::start(first, Shape { patches: state.patches, frame_offset, frames }, || state.buffers.take())
}

/// The whole result, once every chunk is in; its buffer goes back to the pool on refusal.
pub fn finish(state: &State, assembly: Assembly) -> Result<Received, String> {
    assembly.finish(|values| state.buffers.give_back(values))
}
