//! Which SIMD paths run: AVX2 + FMA where the CPU has them (detected at run time), else the
//! SSE baseline. Both give the same bits everywhere they are used (box tests, leaf tests,
//! deposits); `RELIGHT_SIMD=sse` forces the baseline, so that one machine can check that.

/// Whether this CPU has AVX2 and FMA.
pub fn avx_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether to take the AVX2 paths: where the CPU has them, unless `RELIGHT_SIMD=sse` asks for
/// the baseline.
pub fn use_avx() -> bool {
    avx_available() && std::env::var("RELIGHT_SIMD").map_or(true, |v| v != "sse")
}
