//! The numbers a path starts with (docs/method.md §7): its light point `(s_p, t_p)`, the disk
//! point of its emission direction, and its walk stream, for either sampling.
//!
//! - `sampling = "mc"`: the light point from the stream of `(seed, p)`, the disk point by
//!   rejection from the walk stream of `(seed, j, p)` (the bits of relight 0.5.0).
//! - `sampling = "qmc"`: point `p` of a 4-D Owen-scrambled Sobol' sequence (`qmc.rs`): its
//!   dimensions 0 and 1, scrambled per seed, are the light point, shared by every position (the
//!   paper's coherence); its dimensions 2 and 3, scrambled per (seed, j), the emission direction
//!   through the concentric map, so each position's N (light point, direction) pairs are a 4-D
//!   net and positions' directions are independent replicas of one another. The walk after the
//!   first hit draws from the path's stream, as with `mc`: the first bounce's roulette and
//!   direction as dimensions 4 to 6 of the same points measured no gain (docs/qmc.md).
//!
//! Either way a path's numbers depend on `(seed, j, p)` alone.

use super::Settings;
use crate::job::Sampling;
use crate::qmc::{Purpose, Sequence};
use crate::rng::{Stream, StreamKind, StreamPrefix};
use crate::sampling::{concentric_disk, cosine_disk};

/// At most this many light points are kept drawn ([`Starts::light_points`], 8 bytes each): a
/// job with more paths per position draws the rest per path.
const LIGHT_POINT_TABLE: u64 = 1 << 20;

/// What every path of a job starts from.
pub(super) struct Starts {
    sampling: Sampling,
    seed: u64,
    /// The light points of the first [`LIGHT_POINT_TABLE`] indices, drawn once rather than once
    /// per position (they depend on `p` alone); the same bits.
    pub(super) light_points: Vec<(f32, f32)>,
    /// The light points' sequence (`qmc`).
    light: Sequence<2>,
    /// Per position `j`, what the walk streams of `(j, p)` share ([`StreamPrefix`]).
    walk_streams: Vec<StreamPrefix>,
    /// Per position `j`, its emission directions' sequence (`qmc`; empty with `mc`).
    emission: Vec<Sequence<2>>,
}

/// One sequence per position `j` for `purpose` with `qmc`; none with `mc`.
fn per_position<const D: usize>(
    settings: &Settings,
    positions: usize,
    purpose: Purpose,
    dimensions: [usize; D],
) -> Vec<Sequence<D>> {
    match settings.sampling {
        Sampling::Mc => Vec::new(),
        Sampling::Qmc => (0..positions as u64).map(|j| Sequence::new(settings.seed, purpose, j, dimensions)).collect(),
    }
}

impl Starts {
    pub(super) fn new(settings: &Settings, positions: usize) -> Starts {
        let (sampling, seed) = (settings.sampling, settings.seed);
        let emission = per_position(settings, positions, Purpose::Emission, [2, 3]);
        let mut starts = Starts {
            sampling,
            seed,
            light_points: Vec::new(),
            light: Sequence::new(seed, Purpose::LightPoint, 0, [0, 1]),
            walk_streams: (0..positions as u64).map(|j| StreamPrefix::new(seed, StreamKind::Walk, j)).collect(),
            emission,
        };
        starts.light_points = (0..settings.paths.min(LIGHT_POINT_TABLE)).map(|p| starts.drawn_light_point(p)).collect();
        starts
    }

    /// The light point `(s_p, t_p)` of index `p`, centred on the emitter.
    #[inline(always)]
    pub(super) fn light_point(&self, p: u64) -> (f32, f32) {
        match self.light_points.get(p as usize) {
            Some(&st) => st,
            None => self.drawn_light_point(p),
        }
    }

    fn drawn_light_point(&self, p: u64) -> (f32, f32) {
        let [s, t] = match self.sampling {
            Sampling::Mc => {
                let mut stream = Stream::new(self.seed, StreamKind::LightPoint, 0, p);
                [stream.next_f32(), stream.next_f32()]
            }
            Sampling::Qmc => self.light.point(p),
        };
        (s - 0.5, t - 0.5)
    }

    /// Path `(j, p)`'s emission disk point (`(a, b, z)`, lifted about the light's normal by the
    /// caller) and its walk stream, which the rest of the walk draws from.
    #[inline(always)]
    pub(super) fn emission(&self, j: usize, p: u64) -> ([f32; 3], Stream) {
        let mut rng = self.walk_streams[j].stream(p);
        let disk = match self.sampling {
            Sampling::Mc => cosine_disk(&mut rng),
            Sampling::Qmc => concentric_disk(self.emission[j].digits(p)),
        };
        (disk, rng)
    }
}
