//! A counting global allocator: the bytes live now, the most live since the last
//! [`start_execution`], allocations counted, and a hard cap. An execution whose peak exceeds the
//! fuzzer's stated limit is a finding ([`crate::driver`]); a single request that would take the
//! live total past [`HARD_CAP`] is refused (null: the process aborts through
//! `handle_alloc_error`, and the abort handler of [`crate::guard`] saves the input first), so an
//! input that asks for a terabyte is caught, not given the machine.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// Live bytes past which any allocation is refused: far above every target's limit, far below
/// what the shared machine can give.
pub const HARD_CAP: usize = 2 << 30;

pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
static COUNT: AtomicUsize = AtomicUsize::new(0);
/// Live bytes when the execution started (setup's own memory is not the input's).
static BASE: AtomicUsize = AtomicUsize::new(0);

fn grow(size: usize) -> bool {
    let live = LIVE.fetch_add(size, Ordering::Relaxed) + size;
    if live > HARD_CAP {
        LIVE.fetch_sub(size, Ordering::Relaxed);
        return false;
    }
    PEAK.fetch_max(live, Ordering::Relaxed);
    COUNT.fetch_add(1, Ordering::Relaxed);
    true
}

// SAFETY: every call goes to the system allocator with the caller's layout; the counters are
// atomics and allocate nothing.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            return std::ptr::null_mut();
        }
        let p = System.alloc(layout);
        if p.is_null() {
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            return std::ptr::null_mut();
        }
        let p = System.alloc_zeroed(layout);
        if p.is_null() {
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        System.dealloc(p, layout);
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && !grow(new_size - old) {
            return std::ptr::null_mut();
        }
        let q = System.realloc(p, layout, new_size);
        if q.is_null() {
            if new_size > old {
                LIVE.fetch_sub(new_size - old, Ordering::Relaxed);
            }
        } else if new_size < old {
            LIVE.fetch_sub(old - new_size, Ordering::Relaxed);
        }
        q
    }
}

/// Starts measuring one execution: its peak is counted from the bytes live now.
pub fn start_execution() {
    let live = LIVE.load(Ordering::Relaxed);
    BASE.store(live, Ordering::Relaxed);
    PEAK.store(live, Ordering::Relaxed);
}

/// The most bytes the execution had live beyond those live when it started.
pub fn execution_peak() -> usize {
    PEAK.load(Ordering::Relaxed).saturating_sub(BASE.load(Ordering::Relaxed))
}

/// Allocations since the process started.
pub fn allocations() -> usize {
    COUNT.load(Ordering::Relaxed)
}
