//! Per-path random streams (METHOD.md, "Deterministic by construction").
//!
//! A path's numbers come only from the run seed and the path's id: SplitMix64 of a hash of
//! (seed, stream kind, position, index) seeds a Xoshiro256++ generator. No stream depends on
//! the batch, the thread or the worker, so every split of the work draws the same numbers.

use rand_core::{RngCore, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// SplitMix64's finaliser: a bijective 64-bit mixer.
#[inline]
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// What a stream is for; distinct kinds never share numbers.
#[derive(Clone, Copy, Debug)]
#[repr(u64)]
pub enum StreamKind {
    /// The light point `(s_p, t_p)`, shared by all positions (the paper's coherence).
    LightPoint = 1,
    /// The walk of path `(j, p)`: its directions, roulette and re-emission points.
    Walk = 2,
}

/// A path's random stream.
pub struct Stream(Xoshiro256PlusPlus);

impl Stream {
    pub fn new(seed: u64, kind: StreamKind, position: u64, index: u64) -> Self {
        let mut h = splitmix64(seed);
        h = splitmix64(h ^ kind as u64);
        h = splitmix64(h ^ position);
        h = splitmix64(h ^ index);
        Stream(Xoshiro256PlusPlus::seed_from_u64(h))
    }

    /// A uniform number in `[0, 1)` with 24 bits: exactly representable in f32.
    #[inline]
    pub fn next_f32(&mut self) -> f32 {
        (self.0.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
}
