//! A counting global allocator: the bytes live now, the most live on this thread since its
//! last [`start_execution`] (per thread, so executions on parallel test threads do not see
//! each other's bytes), allocations counted, and a hard cap on the whole process. An execution whose peak exceeds the
//! fuzzer's stated limit is a finding ([`crate::driver`]); a single request that would take the
//! live total past [`HARD_CAP`] is refused (null: the process aborts through
//! `handle_alloc_error`, and the abort handler of [`crate::guard`] saves the input first), so an
//! input that asks for a terabyte is caught, not given the machine.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Live bytes past which any allocation is refused: far above every target's limit, far below
/// what the shared machine can give.
pub const HARD_CAP: usize = 2 << 30;

pub struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static COUNT: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Bytes this thread allocated less those it freed, and the most since the execution
    /// started (const-initialised cells: no destructor, usable inside the allocator).
    static THREAD_LIVE: Cell<isize> = const { Cell::new(0) };
    static THREAD_PEAK: Cell<isize> = const { Cell::new(0) };
    /// This thread's live bytes when the execution started (setup's memory is not the input's).
    static THREAD_BASE: Cell<isize> = const { Cell::new(0) };
}

fn on_thread(change: isize) {
    let _ = THREAD_LIVE.try_with(|live| {
        live.set(live.get() + change);
        let _ = THREAD_PEAK.try_with(|peak| peak.set(peak.get().max(live.get())));
    });
}

fn grow(size: usize) -> bool {
    let live = LIVE.fetch_add(size, Ordering::Relaxed) + size;
    if live > HARD_CAP {
        LIVE.fetch_sub(size, Ordering::Relaxed);
        return false;
    }
    on_thread(size as isize);
    COUNT.fetch_add(1, Ordering::Relaxed);
    true
}

fn shrink(size: usize) {
    LIVE.fetch_sub(size, Ordering::Relaxed);
    on_thread(-(size as isize));
}

// SAFETY: every call goes to the system allocator with the caller's layout; the counters are
// atomics and allocate nothing.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            return std::ptr::null_mut();
        }
        checked(System.alloc(layout), layout.size())
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            return std::ptr::null_mut();
        }
        checked(System.alloc_zeroed(layout), layout.size())
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        System.dealloc(p, layout);
        shrink(layout.size());
    }

    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && !grow(new_size - old) {
            return std::ptr::null_mut();
        }
        let q = System.realloc(p, layout, new_size);
        if q.is_null() {
            if new_size > old {
                shrink(new_size - old);
            }
        } else if new_size < old {
            shrink(old - new_size);
        }
        q
    }
}

/// A system allocation's result: counted back out if it failed.
fn checked(p: *mut u8, size: usize) -> *mut u8 {
    if p.is_null() {
        shrink(size);
    }
    p
}

/// Starts measuring one execution on this thread: its peak is counted from the bytes live now.
pub fn start_execution() {
    let live = THREAD_LIVE.with(Cell::get);
    THREAD_BASE.with(|base| base.set(live));
    THREAD_PEAK.with(|peak| peak.set(live));
}

/// The most bytes this thread's execution had live beyond those live when it started.
pub fn execution_peak() -> usize {
    (THREAD_PEAK.with(Cell::get) - THREAD_BASE.with(Cell::get)).max(0) as usize
}

/// Allocations since the process started.
pub fn allocations() -> usize {
    COUNT.load(Ordering::Relaxed)
}
