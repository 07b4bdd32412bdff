//! Coverage feedback, when the binary is built with SanitizerCoverage's inline 8-bit counters
//! (`tests/fuzz/run.py --coverage`: rustc's stable `-C passes=sancov-module` and `-C llvm-args`
//! flags on relight's own crates; no nightly, no libFuzzer). Every instrumented module registers
//! its counters here before `main`; after each execution the counters are read (bucketed as
//! AFL does: 1, 2, 3, 4-7, 8-15, 16-31, 32-127, 128+) and cleared, and an input that reaches a
//! new (edge, bucket) joins the corpus. Without instrumentation nothing registers and the
//! fuzzer mutates its seeds blind.

use std::sync::atomic::{AtomicUsize, Ordering};

const MAX_REGIONS: usize = 1024;
static REGIONS: [(AtomicUsize, AtomicUsize); MAX_REGIONS] =
    [const { (AtomicUsize::new(0), AtomicUsize::new(0)) }; MAX_REGIONS];
static REGION_COUNT: AtomicUsize = AtomicUsize::new(0);

/// Called by every instrumented module's constructor with its counters.
///
/// # Safety
/// `start..stop` must be the module's counter array, alive for the whole process (it is static).
#[no_mangle]
pub unsafe extern "C" fn __sanitizer_cov_8bit_counters_init(start: *mut u8, stop: *mut u8) {
    let i = REGION_COUNT.fetch_add(1, Ordering::SeqCst);
    if i < MAX_REGIONS && start < stop {
        REGIONS[i].0.store(start as usize, Ordering::SeqCst);
        REGIONS[i].1.store(stop as usize, Ordering::SeqCst);
    }
}

/// The counters of this process and the (edge, bucket) pairs seen so far.
pub struct Coverage {
    regions: Vec<(usize, usize)>,
    seen: Vec<u8>,
}

fn bucket(count: u8) -> u8 {
    match count {
        0 => 0,
        1 => 1,
        2 => 2,
        3 => 4,
        4..=7 => 8,
        8..=15 => 16,
        16..=31 => 32,
        32..=127 => 64,
        _ => 128,
    }
}

impl Coverage {
    pub fn new() -> Coverage {
        let n = REGION_COUNT.load(Ordering::SeqCst).min(MAX_REGIONS);
        let regions: Vec<(usize, usize)> =
            (0..n).map(|i| (REGIONS[i].0.load(Ordering::SeqCst), REGIONS[i].1.load(Ordering::SeqCst))).collect();
        let total = regions.iter().map(|(a, b)| b - a).sum();
        Coverage { regions, seen: vec![0; total] }
    }

    /// Whether the binary was instrumented.
    pub fn guided(&self) -> bool {
        !self.seen.is_empty()
    }

    /// Edges instrumented.
    pub fn edges(&self) -> usize {
        self.seen.len()
    }

    /// Edges reached by any execution so far.
    pub fn reached(&self) -> usize {
        self.seen.iter().filter(|&&s| s != 0).count()
    }

    /// Clears the counters (before an execution).
    pub fn clear(&self) {
        for &(start, stop) in &self.regions {
            // SAFETY: a registered counter array (static, `stop - start` bytes).
            unsafe { std::ptr::write_bytes(start as *mut u8, 0, stop - start) };
        }
    }

    /// Folds the last execution's counters into what was seen; true if it reached anything new.
    pub fn absorb(&mut self) -> bool {
        let mut new = false;
        let mut at = 0;
        for &(start, stop) in &self.regions {
            // SAFETY: as in `clear`; the execution is over, nothing writes them now.
            let counters = unsafe { std::slice::from_raw_parts(start as *const u8, stop - start) };
            let seen = &mut self.seen[at..at + counters.len()];
            for (words, seen) in counters.chunks(8).zip(seen.chunks_mut(8)) {
                if words.iter().all(|&c| c == 0) {
                    continue;
                }
                for (&c, s) in words.iter().zip(seen.iter_mut()) {
                    let b = bucket(c);
                    if b & !*s != 0 {
                        *s |= b;
                        new = true;
                    }
                }
            }
            at += counters.len();
        }
        new
    }
}

impl Default for Coverage {
    fn default() -> Self {
        Coverage::new()
    }
}
