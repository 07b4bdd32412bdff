//! Value buffers kept between the results the coordinator receives: their pages stay mapped, so
//! a result costs no page faults and no zeroing of a fresh `patches x frames x 3` array. A result
//! is decoded into one (`relight_proto::convert::Assembly`) and gives it back once judged.

use std::sync::Mutex;

/// At most `most` buffers kept, one per result received at once.
pub struct Buffers {
    pool: Mutex<Vec<Vec<u64>>>,
    most: usize,
}

impl Buffers {
    pub fn new(most: usize) -> Buffers {
        Buffers { pool: Mutex::new(Vec::with_capacity(most)), most }
    }

    /// A kept buffer (its values stale: the caller writes every one), or a new empty one.
    pub fn take(&self) -> Vec<u64> {
        self.pool.lock().expect("buffer pool lock").pop().unwrap_or_default()
    }

    /// Keeps `values`' memory for the next result, unless `most` buffers are kept already.
    pub fn give_back(&self, values: Vec<u64>) {
        let mut pool = self.pool.lock().expect("buffer pool lock");
        if pool.len() < self.most {
            pool.push(values);
        }
    }
}
