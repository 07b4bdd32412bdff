//! Memory hints: huge pages for the engine's large, randomly accessed arrays.
//!
//! A classical deposit lands on a random patch's accumulators (8 MiB for the paper scene's 30
//! frames), so with 4 KiB pages most deposits also miss the TLB. [`zeroed_u64s`] and [`copied`] ask
//! Linux to back such an array with 2 MiB pages (transparent huge pages, which most
//! distributions enable in `madvise` mode). It is a hint: no value changes, and it does
//! nothing on other systems or where the kernel declines.
//!
//! The price: a huge page is resident whole once any byte of it is written, so a sparse array
//! (a small batch's accumulators over many patches) takes more memory. Every partial keeps the
//! hint anyway: the trace time it saves outweighs the memory (`docs/engine-notes.md#huge-pages`).

/// The huge page size the hint aims at (x86_64 and aarch64 with 4 KiB base pages).
const HUGE_PAGE: usize = 2 << 20;

/// `len` zeros, with the huge-page hint given before any is touched (a fresh `calloc`'d array
/// is not touched until it is written).
pub fn zeroed_u64s(len: usize) -> Vec<u64> {
    let values = vec![0; len];
    advise(values.as_ptr() as usize, std::mem::size_of_val(values.as_slice()));
    values
}

/// A copy of `items` in a new array given the huge-page hint before it is written.
pub fn copied<T: Copy>(items: &[T]) -> Vec<T> {
    let mut copy = Vec::with_capacity(items.len());
    advise(copy.as_ptr() as usize, std::mem::size_of_val(items));
    copy.extend_from_slice(items);
    copy
}

/// Asks the kernel to back the 2 MiB-aligned pages inside `bytes` bytes from `start` with huge
/// pages.
fn advise(start: usize, bytes: usize) {
    let (first, last) = (start.next_multiple_of(HUGE_PAGE), (start + bytes) / HUGE_PAGE * HUGE_PAGE);
    if first >= last {
        return;
    }
    #[cfg(target_os = "linux")]
    // SAFETY: madvise(MADV_HUGEPAGE) changes no memory contents, and [first, last) lies inside
    // one allocation of the caller's; a failure (old kernel, THP off) leaves everything as it was.
    unsafe {
        libc::madvise(first as *mut libc::c_void, last - first, libc::MADV_HUGEPAGE);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroed_arrays_are_zero_and_as_long_as_asked() {
        for len in [0, 1, 1000, 3 * HUGE_PAGE / 8 + 5] {
            let values = zeroed_u64s(len);
            assert_eq!(values.len(), len);
            assert!(values.iter().all(|&v| v == 0));
        }
    }

    #[test]
    fn copies_equal_their_source_below_and_above_a_huge_page() {
        for len in [0, 7, 4096, 3 * HUGE_PAGE / 4 + 3] {
            let items: Vec<u32> = (0..len as u32).map(|i| i.wrapping_mul(2_654_435_761)).collect();
            assert_eq!(copied(&items), items);
        }
    }

    #[test]
    fn advice_outside_whole_huge_pages_is_skipped() {
        // Spans holding no aligned 2 MiB page return before the system call.
        advise(1, HUGE_PAGE - 2);
        advise(HUGE_PAGE + 1, HUGE_PAGE);
        advise(0, 0);
    }
}
