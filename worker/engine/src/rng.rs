//! Per-path random streams (docs/method.md §7).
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
    /// Continuation `c >= 1` of path `(j, p)` from its first hit (index `p * 16 + c`).
    Continuation = 3,
}

/// A path's random stream.
pub struct Stream(Xoshiro256PlusPlus);

/// What the streams of one (seed, kind, position) share: the first three steps of the hash
/// [`Stream::new`] mixes, so that a walk's stream costs one step and the generator's seeding
/// (a renderer keeps one prefix per position).
#[derive(Clone, Copy, Debug)]
pub struct StreamPrefix(u64);

impl StreamPrefix {
    pub fn new(seed: u64, kind: StreamKind, position: u64) -> Self {
        StreamPrefix(splitmix64(splitmix64(splitmix64(seed) ^ kind as u64) ^ position))
    }

    /// The stream of `index`: exactly [`Stream::new`]'s.
    #[inline]
    pub fn stream(self, index: u64) -> Stream {
        Stream::seeded(splitmix64(self.0 ^ index))
    }
}

impl Stream {
    pub fn new(seed: u64, kind: StreamKind, position: u64, index: u64) -> Self {
        StreamPrefix::new(seed, kind, position).stream(index)
    }

    /// `Xoshiro256PlusPlus::seed_from_u64(h)`, inlined: that fills the state with the next four
    /// outputs of a SplitMix64 generator started at `h`, which are `splitmix64(h + k * phi)` for
    /// `k = 0..4`, little-endian (`tests::seeding_matches_the_crate`). The crate's call fills
    /// bytewise and costs several times more (`docs/engine-notes.md#seeding`).
    #[inline]
    fn seeded(h: u64) -> Self {
        const PHI: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut seed = [0u8; 32];
        for (k, bytes) in seed.chunks_exact_mut(8).enumerate() {
            bytes.copy_from_slice(&splitmix64(h.wrapping_add(PHI.wrapping_mul(k as u64))).to_le_bytes());
        }
        Stream(Xoshiro256PlusPlus::from_seed(seed))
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The inlined seeding gives the crate's generator, and a prefix's streams are the full
    /// hash's, over seeds, kinds, positions and indices with high bits set too.
    #[test]
    fn seeding_matches_the_crate() {
        let mut mixer = Xoshiro256PlusPlus::seed_from_u64(3);
        for round in 0..2000u64 {
            let (seed, position, index) = (mixer.next_u64(), mixer.next_u64() >> (round % 64), mixer.next_u64());
            for kind in [StreamKind::LightPoint, StreamKind::Walk] {
                let mut h = splitmix64(seed);
                h = splitmix64(h ^ kind as u64);
                h = splitmix64(h ^ position);
                h = splitmix64(h ^ index);
                let mut expected = Xoshiro256PlusPlus::seed_from_u64(h);
                let mut stream = StreamPrefix::new(seed, kind, position).stream(index);
                let mut direct = Stream::new(seed, kind, position, index);
                for _ in 0..4 {
                    let value = expected.next_u64();
                    assert_eq!(stream.next_u64(), value);
                    assert_eq!(direct.next_u64(), value);
                }
            }
        }
    }
}
