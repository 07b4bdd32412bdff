//! Which SIMD paths run: AVX2 + FMA where the CPU has them (detected at run time), else the
//! SSE baseline. Both give the same bits everywhere they are used (box tests, leaf tests,
//! deposits); `RELIGHT_SIMD=sse` forces the baseline, so that one machine can check that.
//! Also the one cache hint the engine uses, [`prefetch`].

/// Whether this CPU has AVX2 and FMA.
pub fn avx_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether a test that compares the AVX2 paths with the baseline can run here. Where the CPU
/// lacks AVX2 + FMA it says so on stderr — written to the stream itself, which the test
/// harness does not capture, so the skip shows in every `cargo test` run — and the test checks
/// only what the baseline can.
pub fn avx_or_report_skip(test: &str) -> bool {
    use std::io::Write;
    let here = avx_available();
    if !here {
        let _ =
            writeln!(std::io::stderr(), "skipped: {test}: this CPU has no AVX2 + FMA, so its AVX2 paths are untested");
    }
    here
}

/// Whether to take the AVX2 paths: where the CPU has them, unless `RELIGHT_SIMD=sse` asks for
/// the baseline.
pub fn use_avx() -> bool {
    avx_available() && std::env::var("RELIGHT_SIMD").map_or(true, |v| v != "sse")
}

/// Asks the cache for the line holding `address` (a hint: never faults, changes no value).
#[inline(always)]
pub fn prefetch<T>(address: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: prefetching never faults, whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(address as *const i8)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = address;
}
