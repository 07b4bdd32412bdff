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
    /// Hits (a ray reaching a patch: each deposits into it), summed over paths; a first hit counts
    /// once however many continuations share its deposit.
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

    /// Takes back counters `add`ed before.
    pub fn subtract(&mut self, other: &TraceStats) {
        let (mine, theirs) = (self.to_words(), other.to_words());
        assert!(mine.iter().zip(&theirs).all(|(a, b)| a >= b), "subtracting counters never added");
        *self = TraceStats::from_words(std::array::from_fn(|i| mine[i] - theirs[i]));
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
        let values = crate::pages::zeroed_u64s(patches * frames * 3);
        Partial { patches, frames, frame_offset, values, stats: TraceStats::default(), overflowed: false }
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
        // Not asserted per deposit (this is the walk's innermost step): a value outside [0, 1]
        // saturates below, deterministically, and the coordinator bounds every result's sums
        // (`check_plausible` in relight-cluster's service).
        let scaled = deposit * SCALE;
        // `scaled.round() as u64` (half away from zero) without libm's call and with the
        // one-instruction signed conversions: on [0, 2^53) the integer part converts exactly and
        // `scaled - whole` is exact, so the result is the same for every input (NaN and
        // negatives give 0, huge values saturate, as `as u64` does).
        if !(0.0..9.0e15).contains(&scaled) {
            return if scaled.is_nan() { 0 } else { scaled as u64 };
        }
        // SAFETY: 0 <= scaled < 9e15 is finite and within i64's range.
        let whole: i64 = unsafe { scaled.to_int_unchecked() };
        (whole + (scaled - whole as f64 >= 0.5) as i64) as u64
    }

    /// Where `(patch, frame)`'s three channels start in `values`.
    #[inline(always)]
    fn slot(&self, patch: usize, frame: usize) -> usize {
        (patch * self.frames + frame - self.frame_offset) * 3
    }

    /// Asks the cache for the accumulators of `patch` over `frames` (a hint: no effect on
    /// values). They are contiguous, patch-major.
    #[inline(always)]
    pub fn prefetch(&self, patch: usize, frames: std::ops::Range<usize>) {
        prefetch_values(&self.values, self.slot(patch, frames.start)..self.slot(patch, frames.end));
    }

    /// Adds one hit's deposits on `patch` (the walk's step 3) into the frames
    /// `first..first + bases.len() / 3`: `quantise(bases[3 i + c] * throughput[c])` into channel
    /// `c` of frame `first + i` (a base of 0, for a frame the path does not serve, adds 0). The
    /// frames' accumulators are one contiguous run, patch-major. `avx`: take the AVX2 path (four
    /// values per register, the same integers: `tests::avx_deposits_equal_scalar_ones`); only
    /// where the CPU has AVX2.
    #[inline(always)]
    pub fn deposit(&mut self, patch: usize, first: usize, bases: Bases, throughput: [f64; 3], avx: bool) {
        let Bases { values: bases, unit } = bases;
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (avx, unit); // the AVX2 path's inputs
        let start = self.slot(patch, first);
        let run = &mut self.values[start..start + bases.len()];
        // One frame (every classical deposit): three additions, inline.
        if let (Ok(one), Ok(base)) = (<&mut [u64; 3]>::try_from(&mut *run), <&[f64; 3]>::try_from(bases)) {
            self.overflowed |= deposit_frame(one, base, throughput);
            return;
        }
        assert!(bases.len() % 3 == 0, "bases come in threes, not {}", bases.len());
        #[cfg(target_arch = "x86_64")]
        if avx {
            // Every value is in the vector path's range when bases and throughput lie in [0, 1].
            let in_range = unit && throughput.iter().all(|t| (0.0..=1.0).contains(t));
            // SAFETY: callers pass `avx` only where the CPU has AVX2 (`crate::simd::use_avx`).
            let [r, g, b] = throughput;
            self.overflowed |= unsafe {
                if in_range {
                    deposit_avx::<false>(run, bases, r, g, b)
                } else {
                    deposit_avx::<true>(run, bases, r, g, b)
                }
            };
            return;
        }
        self.overflowed |= deposit_scalar(run, bases, throughput, 0);
    }

    /// Adds another partial whose frames this one covers; commutative and associative, exactly.
    pub fn merge(&mut self, other: &Partial) {
        let pairs: Vec<_> = self.aligned(other).collect();
        let mut carry_any = false;
        for (mine, theirs) in pairs {
            carry_any |= add_values(&mut self.values[mine], &other.values[theirs]);
        }
        self.overflowed |= carry_any | other.overflowed;
        self.stats.add(&other.stats);
    }

    /// Adds `other` (a result from the network) unless an accumulator would overflow: then this
    /// partial is left exactly as it was (the additions are undone: wrapping addition and
    /// subtraction are inverse) and the answer is false. One pass when nothing overflows.
    pub fn try_merge(&mut self, other: &Partial) -> bool {
        let pairs: Vec<_> = self.aligned(other).collect();
        let mut carried = false;
        for (mine, theirs) in &pairs {
            carried |= add_values(&mut self.values[mine.clone()], &other.values[theirs.clone()]);
        }
        if carried {
            for (mine, theirs) in pairs {
                self.values[mine].iter_mut().zip(&other.values[theirs]).for_each(|(a, b)| *a = a.wrapping_sub(*b));
            }
            return false;
        }
        self.overflowed |= other.overflowed;
        self.stats.add(&other.stats);
        true
    }

    /// Takes `other` — a sum of results merged into this one before — back out, exactly: the
    /// sums are integers, so a wrong result found later leaves no trace (the cluster's
    /// verification, docs/reliability.md). Asserts that every value was there to take.
    pub fn subtract(&mut self, other: &Partial) {
        let pairs: Vec<_> = self.aligned(other).collect();
        for (mine, theirs) in pairs {
            for (a, b) in self.values[mine].iter_mut().zip(&other.values[theirs]) {
                assert!(*a >= *b, "subtracting a value never added");
                *a -= *b;
            }
        }
        self.stats.subtract(&other.stats);
    }

    /// The summed deposit at `(patch, frame, channel)` in units of `Phi_ref / N`.
    pub fn units(&self, patch: usize, frame: usize, channel: usize) -> f64 {
        Self::units_of(self.values[self.slot(patch, frame) + channel])
    }

    /// A fixed-point sum in units of `Phi_ref / N`.
    #[inline(always)]
    pub fn units_of(value: u64) -> f64 {
        value as f64 / SCALE
    }
}

/// Adds `theirs` to `mine` value by value (the same length); returns whether any carried out.
pub(crate) fn add_values(mine: &mut [u64], theirs: &[u64]) -> bool {
    assert_eq!(mine.len(), theirs.len(), "values added to values of another shape");
    mine.iter_mut().zip(theirs).fold(false, |carried, (a, b)| {
        let (sum, carry) = a.overflowing_add(*b);
        *a = sum;
        carried | carry
    })
}

/// Asks the cache for every line of `values[run]` (a hint: no effect on values; an empty run
/// asks nothing).
#[inline(always)]
pub(crate) fn prefetch_values(values: &[u64], run: std::ops::Range<usize>) {
    if run.start >= run.end {
        return;
    }
    const LINE: usize = 64;
    let base = values.as_ptr();
    // A run no longer than a line (one frame's three values) spans one line or two: its ends
    // name them. The loop below would branch on which, at random for a classical deposit: the
    // walk's worst-predicted branch (`docs/engine-notes.md#prefetch`).
    if run.end - run.start <= LINE / std::mem::size_of::<u64>() {
        crate::simd::prefetch(base.wrapping_add(run.start) as *const u8);
        crate::simd::prefetch(base.wrapping_add(run.end - 1) as *const u8);
        return;
    }
    let (first, last) = (base.wrapping_add(run.start) as usize & !(LINE - 1), base.wrapping_add(run.end - 1) as usize);
    for line in (first..=last).step_by(LINE) {
        crate::simd::prefetch(line as *const u8);
    }
}

/// Where a walk's deposits go ([`crate::trace`]): a [`Partial`], patch-major, where a reuse
/// hit's frames are one run, or [`crate::slabs::FrameSlabs`], frame-major, where the patches of
/// a classical path's one frame are one small array. The same integers either way.
pub trait Accumulate {
    /// Asks the cache for the accumulators of `patch` over `frames`.
    fn prefetch(&self, patch: usize, frames: std::ops::Range<usize>);
    /// [`Partial::deposit`].
    fn deposit(&mut self, patch: usize, first: usize, bases: Bases, throughput: [f64; 3], avx: bool);
    /// The counters of the paths traced into it.
    fn stats_mut(&mut self) -> &mut TraceStats;
}

impl Accumulate for Partial {
    #[inline(always)]
    fn prefetch(&self, patch: usize, frames: std::ops::Range<usize>) {
        Partial::prefetch(self, patch, frames)
    }

    #[inline(always)]
    fn deposit(&mut self, patch: usize, first: usize, bases: Bases, throughput: [f64; 3], avx: bool) {
        Partial::deposit(self, patch, first, bases, throughput, avx)
    }

    fn stats_mut(&mut self) -> &mut TraceStats {
        &mut self.stats
    }
}

/// A run of base deposits of one path (per frame and channel, in units of `Phi_ref / N`) and
/// whether every one lies in `[0, 1]`, found once when the run is made: then a deposit with a
/// throughput in `[0, 1]` (every real one) lies in `[0, 2^36]`, and the vector kernel need not
/// check its values one by one.
#[derive(Clone, Copy, Debug)]
pub struct Bases<'a> {
    pub(crate) values: &'a [f64],
    unit: bool,
}

impl<'a> Bases<'a> {
    pub fn new(values: &'a [f64]) -> Bases<'a> {
        Bases { values, unit: values.iter().all(|b| (0.0..=1.0).contains(b)) }
    }

    /// Values, three per frame.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
}

/// [`Partial::deposit`]'s additions, one value at a time, into a run whose first value is
/// channel `channel` (runs of whole frames start at 0); returns whether any carried out.
fn deposit_scalar(run: &mut [u64], bases: &[f64], throughput: [f64; 3], channel: usize) -> bool {
    let mut carried = false;
    for (i, (value, base)) in run.iter_mut().zip(bases).enumerate() {
        carried |= add_deposit(value, base * throughput[(channel + i) % 3]);
    }
    carried
}

/// [`deposit_scalar`] of one frame, its three additions spelled out; returns whether any
/// carried out.
#[inline(always)]
pub(crate) fn deposit_frame(values: &mut [u64; 3], bases: &[f64; 3], throughput: [f64; 3]) -> bool {
    (0..3).fold(false, |carried, c| carried | add_deposit(&mut values[c], bases[c] * throughput[c]))
}

/// Adds `quantise(deposit)` to `value`; returns whether it carried out.
#[inline(always)]
fn add_deposit(value: &mut u64, deposit: f64) -> bool {
    let (sum, carry) = value.overflowing_add(Partial::quantise(deposit));
    *value = sum;
    carry
}

/// [`deposit_scalar`] four values at a time in AVX2 registers, the throughput `(r, g, b)`'s
/// channels rotating from register to register (a run starts at channel 0): twelve values, the
/// rotation's period, per loop turn. The same integers as [`Partial::quantise`]:
/// - `x = base * (throughput * SCALE)`: `throughput * SCALE` is exact (a power of two), and so
///   is scaling `base * throughput` by it wherever that product is normal; where it is not, both
///   orders give `x < 2^-900`, 0 units.
/// - For `0 <= x < 2^51` (every deposit but degenerate ones; with `CHECKED`, a register holding
///   another value takes the scalar path, and without, the caller knows there is none), `x`
///   rounded half away from zero is `trunc(x + 1/2)` where `x >= 1/2`, else 0: the addition is
///   exact or, for `x` just below a power of two, rounds without reaching the next integer; the
///   one `x` it carries past one, the largest double below `1/2`, is below `1/2`. The integer is
///   read from the bits of `q + 2^52`.
///
/// The last values, fewer than four, take masked loads and stores (unchecked) or the scalar path
/// (checked). The throughput comes in three registers, not through memory (an array argument was
/// read back with one wide load the CPU could not forward from its stores).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn deposit_avx<const CHECKED: bool>(run: &mut [u64], bases: &[f64], r: f64, g: f64, b: f64) -> bool {
    use std::arch::x86_64::*;
    assert_eq!(run.len(), bases.len(), "one base per value");
    // The channels of values 4i..4i + 4 are those of `pattern[i % 3]`, scaled to units.
    let (sr, sg, sb) = (r * SCALE, g * SCALE, b * SCALE);
    let pattern = [_mm256_set_pd(sr, sb, sg, sr), _mm256_set_pd(sg, sr, sb, sg), _mm256_set_pd(sb, sg, sr, sb)];
    let magic = _mm256_set1_pd((1u64 << 52) as f64);
    let (half, limit) = (_mm256_set1_pd(0.5), _mm256_set1_pd((1u64 << 51) as f64));
    let mut carries = _mm256_setzero_si256();
    let mut carried = false;
    // `x = base * throughput * SCALE` of four values, and their units when in range.
    let deposits = |bases: __m256d, turn: usize| _mm256_mul_pd(bases, pattern[turn]);
    let in_range = |x: __m256d| {
        _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(x, _mm256_setzero_pd()), _mm256_cmp_pd::<_CMP_LT_OQ>(x, limit))
    };
    let units = |x: __m256d| {
        let rounded = _mm256_round_pd::<{ _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC }>(_mm256_add_pd(x, half));
        let rounded = _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(x, half), rounded);
        _mm256_sub_epi64(_mm256_castpd_si256(_mm256_add_pd(rounded, magic)), _mm256_castpd_si256(magic))
    };
    // `old + units` and whether it carried: units < 2^51, so a carry out leaves `old`'s top bit
    // set and the sum's clear, and no sum without a carry does.
    let add = |old: __m256i, units: __m256i, carries: &mut __m256i| {
        let sum = _mm256_add_epi64(old, units);
        *carries = _mm256_or_si256(*carries, _mm256_andnot_si256(sum, old));
        sum
    };
    let (len, values, bases_at) = (run.len(), run.as_mut_ptr(), bases.as_ptr());
    // Values `at..at + 4`, whose channels are `pattern[turn]`'s. SAFETY (here and in the tail):
    // callers pass `at + 4 <= len`, and the tail's masked lanes stop at `len`.
    let register = |at: usize, turn: usize, carries: &mut __m256i| {
        let x = deposits(_mm256_loadu_pd(bases_at.add(at)), turn);
        if CHECKED && _mm256_movemask_pd(in_range(x)) != 0b1111 {
            let (values, bases) =
                (std::slice::from_raw_parts_mut(values.add(at), 4), std::slice::from_raw_parts(bases_at.add(at), 4));
            return deposit_scalar(values, bases, [r, g, b], turn);
        }
        let slot = values.add(at) as *mut __m256i;
        _mm256_storeu_si256(slot, add(_mm256_loadu_si256(slot), units(x), carries));
        false
    };
    let mut at = 0;
    while at + 12 <= len {
        for turn in 0..3 {
            carried |= register(at + 4 * turn, turn, &mut carries);
        }
        at += 12;
    }
    // Then at most two whole registers, and the last values from channel `turn`.
    let mut turn = 0;
    while at + 4 <= len {
        carried |= register(at, turn, &mut carries);
        (at, turn) = (at + 4, turn + 1);
    }
    if at < len {
        if CHECKED {
            carried |= deposit_scalar(&mut run[at..], &bases[at..], [r, g, b], turn);
        } else {
            // Lanes past the run load 0 (bases and values), add 0 and are not stored.
            let lanes = (len - at) as i64;
            let mask = _mm256_cmpgt_epi64(_mm256_set1_epi64x(lanes), _mm256_set_epi64x(3, 2, 1, 0));
            let x = deposits(_mm256_maskload_pd(bases_at.add(at), mask), turn);
            let slot = values.add(at) as *mut i64;
            let sum = add(_mm256_maskload_epi64(slot, mask), units(x), &mut carries);
            _mm256_maskstore_epi64(slot, mask, sum);
        }
    }
    carried || _mm256_movemask_pd(_mm256_castsi256_pd(carries)) != 0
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
        if !crate::simd::avx_or_report_skip("avx_deposits_equal_scalar_ones") {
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
        let (patches, frames) = (7, 9);
        let mut scalar = Partial::zeroed_span(patches, 3, frames);
        let mut avx = scalar.clone();
        for _ in 0..20_000 {
            let patch = rng.next_u32() as usize % patches;
            let first = rng.next_u32() as usize % frames;
            let count = 1 + rng.next_u32() as usize % (frames - first);
            let bases: Vec<f64> =
                (0..3 * count).map(|_| if rng.next_u32() % 5 == 0 { 0.0 } else { pick(&mut rng) }).collect();
            let throughput = [pick(&mut rng).abs().min(1.0), 1.0, pick(&mut rng).abs().min(1.0)];
            scalar.deposit(patch, 3 + first, Bases::new(&bases), throughput, false);
            avx.deposit(patch, 3 + first, Bases::new(&bases), throughput, true);
        }
        assert_eq!(avx, scalar);
        assert!(scalar.overflowed, "the test should reach an overflow (1e300 deposits saturate)");

        // Carries out of in-range deposits (the vector path's own carry test): accumulators
        // just below 2^64, and just below 2^63, where no carry may be reported.
        for (start, carries) in [(u64::MAX - (1 << 20), true), ((1u64 << 63) - (1 << 20), false)] {
            let (mut scalar, mut avx) = (Partial::zeroed(1, 8), Partial::zeroed(1, 8));
            scalar.values.fill(start);
            avx.values.fill(start);
            for lane in 0..24 {
                let mut bases = vec![0.0; 24];
                bases[lane] = 2.0 * (1u64 << 20) as f64 / SCALE;
                scalar.deposit(0, 0, Bases::new(&bases), [1.0; 3], false);
                avx.deposit(0, 0, Bases::new(&bases), [1.0; 3], true);
                assert_eq!(avx, scalar, "lane {lane} from {start}");
                assert_eq!(avx.overflowed, carries, "lane {lane} from {start}");
                scalar.overflowed = false;
                avx.overflowed = false;
            }
        }
    }

    /// The vector path's rounding at its edges: every deposit of `x` units for `x` at and around
    /// ties (`k + 1/2`), around powers of two and their halves, the largest double below `1/2`,
    /// and up to the top of the unchecked range (`2^36`), with a unit throughput and with
    /// throughputs that move the product off the grid.
    #[test]
    fn avx_rounding_edges_equal_scalar_ones() {
        if !crate::simd::avx_or_report_skip("avx_rounding_edges_equal_scalar_ones") {
            return;
        }
        let around = |x: f64| (0..9u64).map(move |k| f64::from_bits(x.to_bits() + k - 4));
        let mut units: Vec<f64> = vec![0.0, 0.5f64.next_down(), 0.5, 1.0, 1.5, 2.5, 3.5, (1u64 << 36) as f64];
        for e in 0..36 {
            let power = (1u64 << e) as f64;
            units.extend(around(power).chain(around(power - 0.5)).chain(around(power + 0.5)));
        }
        units.extend((0..1000).map(|k| k as f64 + 0.5).flat_map(around));
        let units: Vec<f64> = units.into_iter().filter(|x| (0.0..=(1u64 << 36) as f64).contains(x)).collect();
        for throughput in [[1.0; 3], [0.5, 0.75, 1.0 / 3.0], [0.999_999_999, 1e-3, 0.7]] {
            for chunk in units.chunks(3 * 11) {
                let bases: Vec<f64> = chunk.iter().map(|x| x / SCALE).collect();
                let bases = &bases[..bases.len() / 3 * 3];
                let frames = bases.len() / 3;
                if frames == 0 {
                    continue;
                }
                let (mut scalar, mut avx) = (Partial::zeroed(1, frames), Partial::zeroed(1, frames));
                scalar.deposit(0, 0, Bases::new(bases), throughput, false);
                avx.deposit(0, 0, Bases::new(bases), throughput, true);
                assert_eq!(avx.values, scalar.values, "throughput {throughput:?}, bases {bases:?}");
            }
        }
    }

    /// An overflowing merge leaves the sum as it was; one that fits adds exactly.
    #[test]
    fn subtract_takes_a_merged_part_back_out_exactly() {
        let mut sum = Partial::zeroed_span(2, 0, 4);
        sum.values.iter_mut().enumerate().for_each(|(i, v)| *v = 1000 + i as u64);
        sum.stats.paths = 10;
        let before = sum.clone();
        let mut part = Partial::zeroed_span(2, 1, 2);
        part.values.iter_mut().enumerate().for_each(|(i, v)| *v = (i as u64) << 40);
        part.stats.paths = 3;
        sum.merge(&part);
        assert_ne!(sum, before);
        sum.subtract(&part);
        assert_eq!(sum, before);
    }

    #[test]
    fn try_merge_adds_or_leaves_the_sum_untouched() {
        let mut sum = Partial::zeroed_span(2, 1, 3);
        sum.values.iter_mut().enumerate().for_each(|(i, v)| *v = (i as u64) << 60);
        let before = sum.clone();
        let mut part = Partial::zeroed_span(2, 2, 2);
        part.values.fill(3);
        part.stats.paths = 7;
        part.values[5] = u64::MAX - 1; // patch 0, frame 3, blue: meets 8 << 60 and carries
        assert!(!sum.try_merge(&part));
        assert_eq!(sum, before);
        part.values[5] = 1;
        assert!(sum.try_merge(&part));
        assert_eq!(sum.values[3..6], [before.values[3] + 3, before.values[4] + 3, before.values[5] + 3]);
        assert_eq!(sum.values[..3], before.values[..3]);
        assert_eq!(sum.stats.paths, 7);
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
