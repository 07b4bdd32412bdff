//! Exact accumulators: fixed-point integers, patch-major `[patch][frame][rgb]`.
//!
//! Floating-point addition is not associative, so relight never sums floats across paths. A
//! deposit is a power in units of `Phi_ref / N` (it lies in `[0, 1]`: weights, throughputs and
//! `Phi_k / Phi_ref` are all at most 1); it is rounded once to a multiple of `2^-FRACTION_BITS`
//! and added as a `u64`. Integer sums are exact in any order, so every split of the paths among
//! batches, threads and machines gives the same bits. Headroom: `2^(64-FRACTION_BITS)` units per
//! accumulator, far above the expected `n * l` (a patch can receive at most the whole power of
//! every path of every position); overflow is detected, never wrapped silently.

use serde::{Deserialize, Serialize};

/// Fractional bits of the fixed-point deposit.
pub const FRACTION_BITS: u32 = 36;
const SCALE: f64 = (1u64 << FRACTION_BITS) as f64;

/// Counters of the work a set of paths did; sums of integers, so exact too.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TraceStats {
    /// Paths traced.
    pub paths: u64,
    /// Nearest-hit rays (one per walk segment, including those that escaped).
    pub rays_nearest: u64,
    /// Occlusion (shadow) rays of the reuse weights.
    pub rays_shadow: u64,
    /// Hits (deposits into a patch), summed over paths.
    pub hits: u64,
    /// Rays that left the scene; in a closed room any escape is a leak.
    pub escaped: u64,
    /// Walks stopped by the bounce limit (see `trace::MAX_BOUNCES`).
    pub truncated: u64,
}

impl TraceStats {
    /// The counters in a fixed order (for digests and checkpoints).
    pub fn to_words(&self) -> [u64; 6] {
        [self.paths, self.rays_nearest, self.rays_shadow, self.hits, self.escaped, self.truncated]
    }

    pub fn from_words(w: [u64; 6]) -> TraceStats {
        TraceStats { paths: w[0], rays_nearest: w[1], rays_shadow: w[2], hits: w[3], escaped: w[4], truncated: w[5] }
    }

    /// All rays traced, nearest and shadow.
    pub fn rays(&self) -> u64 {
        self.rays_nearest + self.rays_shadow
    }

    pub fn add(&mut self, other: &TraceStats) {
        self.paths += other.paths;
        self.rays_nearest += other.rays_nearest;
        self.rays_shadow += other.rays_shadow;
        self.hits += other.hits;
        self.escaped += other.escaped;
        self.truncated += other.truncated;
    }
}

/// A partial result: the exact sums of some paths' deposits, and their counters, over the
/// frames `frame_offset .. frame_offset + frames` (a batch of classical or windowed-reuse paths
/// touches only the frames near its positions, so its accumulators — and its result on the
/// wire — stay that small however long the animation).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Partial {
    pub patches: usize,
    /// Frames stored (the span's length).
    pub frames: usize,
    /// First frame stored.
    pub frame_offset: usize,
    /// `values[(patch * frames + (frame - frame_offset)) * 3 + channel]`.
    pub values: Vec<u64>,
    pub stats: TraceStats,
    /// Set if any addition overflowed; such a partial must not be used.
    pub overflowed: bool,
}

impl Partial {
    pub fn zeroed(patches: usize, frames: usize) -> Partial {
        Self::zeroed_span(patches, 0, frames)
    }

    /// Zeroed accumulators for frames `frame_offset .. frame_offset + frames`.
    pub fn zeroed_span(patches: usize, frame_offset: usize, frames: usize) -> Partial {
        Partial {
            patches,
            frames,
            frame_offset,
            values: vec![0; patches * frames * 3],
            stats: TraceStats::default(),
            overflowed: false,
        }
    }

    /// Whether this partial stores every frame of an `n`-frame job.
    pub fn is_full(&self, n: usize) -> bool {
        self.frame_offset == 0 && self.frames == n
    }

    /// For each patch: the range of this partial's values covering `other`'s frames, and the
    /// range of `other`'s values. Panics unless this partial covers `other`'s frames.
    fn aligned<'a>(
        &'a self,
        other: &'a Partial,
    ) -> impl Iterator<Item = (std::ops::Range<usize>, std::ops::Range<usize>)> + 'a {
        assert_eq!(self.patches, other.patches, "partials of different patch counts");
        assert!(
            other.frame_offset >= self.frame_offset
                && other.frame_offset + other.frames <= self.frame_offset + self.frames,
            "a partial over frames {}..{} cannot take one over {}..{}",
            self.frame_offset,
            self.frame_offset + self.frames,
            other.frame_offset,
            other.frame_offset + other.frames
        );
        let width = other.frames * 3;
        (0..self.patches).map(move |patch| {
            let mine = (patch * self.frames + other.frame_offset - self.frame_offset) * 3;
            (mine..mine + width, patch * width..(patch + 1) * width)
        })
    }

    /// Converts a deposit (units of `Phi_ref / N`, in `[0, 1]`) to fixed point.
    #[inline(always)]
    pub fn quantise(deposit: f64) -> u64 {
        debug_assert!((0.0..=1.0 + 1e-9).contains(&deposit), "deposit {deposit} out of [0, 1]");
        let scaled = deposit * SCALE;
        // `scaled.round() as u64` (half away from zero) without libm's call and with the
        // one-instruction signed conversions: below 2^53 the integer part converts exactly and
        // `scaled - whole` is exact, so the result is the same for every input (NaN and
        // negatives give 0 either way; huge values saturate as `as u64` does).
        if !(scaled < 9.0e15) {
            return if scaled.is_nan() { 0 } else { scaled as u64 };
        }
        let whole = scaled as i64;
        (whole + (scaled - whole as f64 >= 0.5) as i64).max(0) as u64
    }

    /// Asks the cache for the accumulators of `patch` over `frames` (a hint: no effect on
    /// values). They are contiguous, patch-major.
    #[inline(always)]
    pub fn prefetch(&self, patch: usize, frames: std::ops::Range<usize>) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let start = (patch * self.frames + frames.start - self.frame_offset) * 3;
            let end = (patch * self.frames + frames.end - self.frame_offset) * 3;
            let base = self.values.as_ptr() as *const i8;
            // Every cache line of the range, 8 values per line.
            for word in (start..end).step_by(8).chain(std::iter::once(end - 1)) {
                // SAFETY: prefetching never faults, whatever the address.
                unsafe { _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(word * 8)) };
            }
        }
    }

    /// Adds one hit's deposits on `patch`: for each `(frame, base)` of `frames`,
    /// `quantise(base[c] * throughput[c])` per channel (the walk's step 3; with reuse, one entry
    /// per frame the path serves). `avx`: take the AVX2 path (four lanes per frame; the same
    /// integers, tested in `tests::avx_deposits_equal_scalar_ones`); only where the CPU has AVX2.
    #[inline(always)]
    pub fn deposit(&mut self, patch: usize, frames: &[(u32, [f64; 3])], throughput: [f64; 3], avx: bool) {
        #[cfg(target_arch = "x86_64")]
        if avx {
            // SAFETY: callers pass `avx` only where the CPU has AVX2 (`crate::simd::use_avx`).
            return unsafe { self.deposit_avx(patch, frames, throughput) };
        }
        self.deposit_scalar(patch, frames, throughput);
    }

    fn deposit_scalar(&mut self, patch: usize, frames: &[(u32, [f64; 3])], throughput: [f64; 3]) {
        for &(frame, base) in frames {
            let amounts = std::array::from_fn(|c| Partial::quantise(base[c] * throughput[c]));
            self.add_rgb(patch, frame as usize, amounts);
        }
    }

    /// [`Partial::deposit`] with a frame's three channels in the lanes of one AVX2 register.
    /// [`Partial::quantise`] for `0 <= scaled < 2^51` (every deposit but degenerate ones; others
    /// take the scalar path): `trunc` is `(x + 2^52) - 2^52`, less one where that rounded up, and
    /// the integer is read from the bits of `q + 2^52`. All exact, so the same integers.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn deposit_avx(&mut self, patch: usize, frames: &[(u32, [f64; 3])], throughput: [f64; 3]) {
        use std::arch::x86_64::*;
        let magic = _mm256_set1_pd((1u64 << 52) as f64);
        let (one, half, limit) = (_mm256_set1_pd(1.0), _mm256_set1_pd(0.5), _mm256_set1_pd((1u64 << 51) as f64));
        let lanes = _mm256_set_pd(0.0, throughput[2], throughput[1], throughput[0]);
        let scale = _mm256_set1_pd(SCALE);
        for &(frame, base) in frames {
            let scaled = _mm256_mul_pd(_mm256_mul_pd(_mm256_set_pd(0.0, base[2], base[1], base[0]), lanes), scale);
            let in_range = _mm256_and_pd(
                _mm256_cmp_pd::<_CMP_GE_OQ>(scaled, _mm256_setzero_pd()),
                _mm256_cmp_pd::<_CMP_LT_OQ>(scaled, limit),
            );
            if _mm256_movemask_pd(in_range) & 0b111 != 0b111 {
                self.deposit_scalar(patch, &[(frame, base)], throughput);
                continue;
            }
            let nearest = _mm256_sub_pd(_mm256_add_pd(scaled, magic), magic);
            let whole = _mm256_sub_pd(nearest, _mm256_and_pd(_mm256_cmp_pd::<_CMP_GT_OQ>(nearest, scaled), one));
            let up = _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(_mm256_sub_pd(scaled, whole), half), one);
            let units = _mm256_sub_epi64(
                _mm256_castpd_si256(_mm256_add_pd(_mm256_add_pd(whole, up), magic)),
                _mm256_castpd_si256(magic),
            );
            // Scalar adds: masked vector loads and stores of neighbouring frames' slots stall
            // on store forwarding.
            let mut amounts = [0u64; 4];
            _mm256_storeu_si256(amounts.as_mut_ptr() as *mut __m256i, units);
            self.add_rgb(patch, frame as usize, [amounts[0], amounts[1], amounts[2]]);
        }
    }

    /// Adds the fixed-point `amounts` of the three channels at `(patch, frame)`.
    #[inline(always)]
    pub fn add_rgb(&mut self, patch: usize, frame: usize, amounts: [u64; 3]) {
        let start = (patch * self.frames + frame - self.frame_offset) * 3;
        let mut carried = false;
        for (slot, amount) in self.values[start..start + 3].iter_mut().zip(amounts) {
            let (sum, carry) = slot.overflowing_add(amount);
            *slot = sum;
            carried |= carry;
        }
        self.overflowed |= carried;
    }

    /// Adds another partial whose frames this one covers; commutative and associative, exactly.
    pub fn merge(&mut self, other: &Partial) {
        let pairs: Vec<_> = self.aligned(other).collect();
        let mut carry_any = false;
        for (mine, theirs) in pairs {
            for (a, b) in self.values[mine].iter_mut().zip(&other.values[theirs]) {
                let (sum, carry) = a.overflowing_add(*b);
                *a = sum;
                carry_any |= carry;
            }
        }
        self.overflowed |= carry_any | other.overflowed;
        self.stats.add(&other.stats);
    }

    /// Whether adding `other` would overflow any accumulator (checked before merging results
    /// from the network).
    pub fn would_overflow(&self, other: &Partial) -> bool {
        self.aligned(other).any(|(mine, theirs)| {
            self.values[mine].iter().zip(&other.values[theirs]).any(|(a, b)| a.checked_add(*b).is_none())
        })
    }

    /// A 256-bit digest of the shape, counters and values: equal digests mean equal bits
    /// (for honest peers; not a defence against a forger, who is kept out by the token). Four
    /// independent multiply-xorshift lanes over the words, fast enough to run on every result.
    pub fn digest(&self) -> [u8; 32] {
        const K: [u64; 4] =
            [0x9E37_79B9_7F4A_7C15, 0xC2B2_AE3D_27D4_EB4F, 0x1656_67B1_9E37_79F9, 0x85EB_CA77_C2B2_AE63];
        let mut lanes = [0x243F_6A88_85A3_08D3u64, 0x1319_8A2E_0370_7344, 0xA409_3822_299F_31D0, 0x082E_FA98_EC4E_6C89];
        let header = [self.patches as u64, self.frames as u64, self.frame_offset as u64, self.values.len() as u64];
        let stats = self.stats.to_words();
        let words = header.iter().chain(stats.iter()).chain(self.values.iter());
        for (i, &w) in words.enumerate() {
            let lane = &mut lanes[i % 4];
            *lane = (*lane ^ w).wrapping_mul(K[i % 4]).rotate_left(29);
        }
        let mut out = [0u8; 32];
        for (i, lane) in lanes.iter().enumerate() {
            out[i * 8..i * 8 + 8].copy_from_slice(&crate::rng::splitmix64(*lane ^ K[(i + 1) % 4]).to_le_bytes());
        }
        out
    }

    /// The summed deposit at `(patch, frame, channel)` in units of `Phi_ref / N`.
    pub fn units(&self, patch: usize, frame: usize, channel: usize) -> f64 {
        self.values[(patch * self.frames + frame - self.frame_offset) * 3 + channel] as f64 / SCALE
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::{RngCore, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    /// The AVX2 deposits give the scalar ones' integers and overflow flag: random deposits,
    /// ties at half a unit, values near the fast path's bounds, negatives, NaN and infinities.
    #[test]
    fn avx_deposits_equal_scalar_ones() {
        if !crate::simd::avx_available() {
            return;
        }
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(21);
        let special = [
            0.0,
            -0.0,
            0.5 / SCALE,
            1.5 / SCALE,
            2.5 / SCALE,
            1.0,
            2f64.powi(14),
            2f64.powi(15) * 0.999_999_9,
            2f64.powi(15),
            2f64.powi(16) + 0.5 / SCALE,
            -1e-300,
            -3.5 / SCALE,
            f64::NAN,
            f64::INFINITY,
            1e300,
        ];
        let pick = |rng: &mut Xoshiro256PlusPlus| match rng.next_u32() % 4 {
            0 => special[rng.next_u32() as usize % special.len()],
            1 => (rng.next_u64() % 4096) as f64 / SCALE + 0.5 / SCALE,
            _ => (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64,
        };
        let (patches, frames) = (7, 5);
        let mut scalar = Partial::zeroed_span(patches, 3, frames);
        let mut avx = scalar.clone();
        for _ in 0..20_000 {
            let patch = rng.next_u32() as usize % patches;
            let mut served = Vec::new();
            for f in 0..frames as u32 {
                if rng.next_u32() % 3 != 0 {
                    served.push((3 + f, [pick(&mut rng), pick(&mut rng), pick(&mut rng)]));
                }
            }
            let throughput = [pick(&mut rng).abs().min(1.0), 1.0, pick(&mut rng).abs().min(1.0)];
            scalar.deposit(patch, &served, throughput, false);
            avx.deposit(patch, &served, throughput, true);
        }
        assert_eq!(avx, scalar);
        assert!(scalar.overflowed, "the test should reach an overflow (1e300 deposits saturate)");
    }

    #[test]
    fn quantise_rounds_like_f64_round() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let reference = |x: f64| (x * SCALE).round() as u64;
        let ties = (0..1000u64).map(|k| (k as f64 + 0.5) / SCALE);
        let edges = [
            0.0,
            -0.0,
            -1e-300,
            1.0,
            1.0 + 1e-9,
            f64::MIN_POSITIVE,
            0.5 / SCALE,
            f64::NAN,
            -0.7 / SCALE,
            -3.5 / SCALE,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            9.0e15 / SCALE,
            1e20 / SCALE,
            1e30,
        ];
        let random = (0..200_000).map(|_| (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64);
        let nearby = (0..1000u64).map(|k| f64::from_bits((0.5 / SCALE).to_bits() + k - 500));
        for x in ties.chain(edges).chain(random).chain(nearby) {
            assert_eq!(Partial::quantise(x), reference(x), "quantise({x:e})");
        }
    }
}
