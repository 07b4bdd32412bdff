//! Value buffers kept between the results the coordinator receives: their pages stay mapped, so
//! a result costs no page faults and no zeroing of a fresh `patches x frames x 3` array. A result
//! is decoded into one (`relight_proto::convert::Assembly`) and gives it back once judged.

use std::sync::Mutex;

/// At most `most` buffers kept, one per result received at once, and at most `budget_bytes`
/// in all (a million-patch result is hundreds of MiB: four kept would outweigh the sum).
pub struct Buffers {
    pool: Mutex<Vec<Vec<u64>>>,
    most: usize,
    budget_bytes: usize,
}

impl Buffers {
    pub fn new(most: usize, budget_bytes: usize) -> Buffers {
        Buffers { pool: Mutex::new(Vec::with_capacity(most)), most, budget_bytes }
    }

    /// A kept buffer (its values stale: the caller writes every one), or a new empty one.
    pub fn take(&self) -> Vec<u64> {
        self.pool.lock().expect("buffer pool lock").pop().unwrap_or_default()
    }

    /// Keeps `values`' memory for the next result, unless `most` buffers, or the budget's bytes,
    /// are kept already.
    pub fn give_back(&self, values: Vec<u64>) {
        let mut pool = self.pool.lock().expect("buffer pool lock");
        let kept: usize = pool.iter().map(Vec::capacity).sum();
        if pool.len() < self.most && (kept + values.capacity()) * 8 <= self.budget_bytes {
            pool.push(values);
        }
    }
}
