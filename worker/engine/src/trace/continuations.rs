//! Continuations: `S` walks go on from each first hit (docs/method.md §4, "Continuations").
//!
//! A reuse path pays for its first hit far more than for a bounce: the `s` shadow rays of the
//! mixture weights (4), one per position that can produce the hit, and a deposit into each of
//! the `f` frames it serves. Everything after the first hit is one more walk, and most of the
//! variance: in the counting regime of the collision estimator (few deposits per patch and
//! frame) each hit adds about equally, so of a path's variance its first hit carries `a = 1`
//! and its continuation `b = l - 1`, `l` the mean walk length (measured across seeds, with
//! `S = 2, 3`: `b / a` = 5.0 on the paper's room, where `l - 1` = 6.05; 2.3 on the closed room,
//! 1.4: docs/qmc.md). So with `S` independent continuations, each carrying `1 / S` of the power,
//! each depositing its share of the first hit too (so the first hit is deposited whole: the
//! walk's loop stays as it was), a path has the same mean (each continuation is
//! an unbiased estimate of the same conditional expectation given the first hit), variance
//! `a + b / S` and cost `c0 + S c1`, with, in nearest-hit rays,
//!
//! ```text
//! c0 = 1 + s SHADOW_RAY_COST + f DEPOSIT_COST            (the first hit)
//! c1 = (l - 1) (1 + f DEPOSIT_COST)                       (one continuation)
//! ```
//!
//! and error^2 x time against one continuation is `(a + b)(c0 + c1) / ((a + b / S)(c0 + S c1))`,
//! best near `S* = sqrt(b c0 / (a c1))`. Classical has `s = 0`, `f = 1`, so `c0 / c1 = 1 / (l - 1)
//! = a / b` and `S* = 1`: a continuation only pays where the first hit costs more than a bounce,
//! which is what reuse makes it. `continuations = "auto"` evaluates the prediction for `S = 1
//! ..= 16` from a small deterministic pilot of the job as set (after `reuse_window`'s choice)
//! and takes the best if it beats one continuation by [`MARGIN`]. Unbiased for any `S` chosen
//! before the trace: it never looks at a deposit.

use super::{Renderer, Scratch};
use crate::accum::TraceStats;
use crate::job::{Method, MAX_CONTINUATIONS};

/// What one deposit into one frame costs (a hit's three channels), as a fraction of a
/// nearest-hit ray: measured on the paper's room (11,115 patches), one thread, from the time a
/// further continuation adds per hit with 30 and with 300 frames served (234 and 1,330 ns):
/// 4.1 ns per frame against 112 ns a ray.
pub const DEPOSIT_COST: f64 = 0.036;
/// The pilot walks at most this many paths, and casts at most about [`PILOT_SHADOW_RAYS`].
const PILOT_WALKS: u64 = 4096;
const PILOT_SHADOW_RAYS: u64 = 1 << 22;
/// ... and at most this share of the job's paths (`1 / 16`), at least [`PILOT_LEAST`].
const PILOT_SHARE: u64 = 16;
const PILOT_LEAST: u64 = 16;
/// More than one continuation only if predicted this much better than one.
pub const MARGIN: f64 = 1.05;

/// What `continuations = "auto"` chose, and why.
#[derive(Clone, Debug, PartialEq)]
pub struct ContinuationsChoice {
    pub chosen: u32,
    /// `S = 1, 2, ...` and each one's predicted error^2 x time gain over `S = 1`.
    pub candidates: Vec<(u32, f64)>,
    /// What the pilot measured: paths walked, mean walk length `l`, shadow rays `s` and frames
    /// deposited into `f` per path.
    pub pilot_paths: u64,
    pub mean_path_length: f64,
    pub shadow_rays_per_path: f64,
    pub frames_per_path: f64,
}

impl ContinuationsChoice {
    /// One line for stderr.
    pub fn describe(&self) -> String {
        // The chosen and a few beyond it (run.json has them all).
        let shown = (self.chosen as usize + 2).max(4);
        let candidates: Vec<String> =
            self.candidates.iter().take(shown).map(|(s, gain)| format!("{s} {gain:.2}")).collect();
        format!(
            "continuations = \"auto\": chose {}; predicted error^2 x time gain over 1 (pilot of {} paths: l = {:.2}, {:.1} shadow rays and {:.1} frames per path): {}",
            self.chosen,
            self.pilot_paths,
            self.mean_path_length,
            self.shadow_rays_per_path,
            self.frames_per_path,
            candidates.join(", ")
        )
    }
}

/// The prediction of the module head for `S` continuations against one.
pub fn predicted_gain(continuations: u32, l: f64, shadow_rays: f64, frames: f64) -> f64 {
    let s = continuations as f64;
    let (a, b) = (1.0, (l - 1.0).max(0.0));
    let c0 = 1.0 + shadow_rays * super::SHADOW_RAY_COST + frames * DEPOSIT_COST;
    let c1 = b * (1.0 + frames * DEPOSIT_COST);
    (a + b) * (c0 + c1) / ((a + b / s) * (c0 + s * c1))
}

/// Every `S` up to [`MAX_CONTINUATIONS`] with its gain, and the choice.
fn choose(l: f64, shadow_rays: f64, frames: f64) -> (u32, Vec<(u32, f64)>) {
    let candidates: Vec<(u32, f64)> =
        (1..=MAX_CONTINUATIONS).map(|s| (s, predicted_gain(s, l, shadow_rays, frames))).collect();
    let best = candidates.iter().copied().fold((1, 1.0), |best, c| if c.1 > best.1 { c } else { best });
    let chosen = if best.1 >= MARGIN { best.0 } else { 1 };
    (chosen, candidates)
}

impl Renderer {
    /// With `auto_continuations`, the choice applied (after the window's: the pilot measures the
    /// job as it will run).
    pub(super) fn with_continuations_chosen(mut self) -> Renderer {
        if !self.settings.auto_continuations {
            return self;
        }
        self.settings.continuations = 1;
        // Classical: c0 / c1 = a / b, so one continuation is best whatever l (module head); so is
        // reuse of one position, which is classical (docs/method.md §8, check 1).
        if self.settings.method == Method::Classical || self.frames() < 2 {
            return self;
        }
        let choice = self.pilot_continuations();
        self.settings.continuations = choice.chosen;
        self.continuations_choice = Some(choice);
        self
    }

    /// The pilot: paths spread evenly over the positions, walked as classical ones for `l`, and
    /// their first hits' mixture weights as the job casts them, for `s` and `f`.
    fn pilot_continuations(&mut self) -> ContinuationsChoice {
        let (n, paths) = (self.frames() as u64, self.settings.paths);
        let reach = match self.settings.window {
            Some(w) => (4 * w as u64 + 1).min(n),
            None => n,
        };
        let walks = PILOT_WALKS
            .min(PILOT_SHADOW_RAYS / reach)
            .min(self.total_paths() / PILOT_SHARE)
            .max(PILOT_LEAST)
            .min(self.total_paths());
        let ids = pilot_ids(n, paths, walks);
        let settings = self.settings;
        self.settings.method = Method::Classical;
        let rays = self.walk_rays(ids.iter().copied()).len() as f64;
        self.settings = settings;
        let (mut scratch, mut stats, mut frames) = (Scratch::default(), TraceStats::default(), 0u64);
        for &id in &ids {
            let (j, p) = ((id / paths) as usize, id % paths);
            let Some(first) = self.first_hit(j, p) else { continue };
            self.reuse_weights(&first, &mut scratch, &mut stats);
            frames += (scratch.bases.len() / 3) as u64;
        }
        let count = ids.len() as f64;
        let (l, s, f) = ((rays / count).max(1.0), stats.rays_shadow as f64 / count, frames as f64 / count);
        let (chosen, candidates) = choose(l, s, f);
        ContinuationsChoice {
            chosen,
            candidates,
            pilot_paths: ids.len() as u64,
            mean_path_length: l,
            shadow_rays_per_path: s,
            frames_per_path: f,
        }
    }
}

/// About `walks` path ids spread evenly over the `n` positions: the first `per` paths of every
/// `stride`-th position.
fn pilot_ids(n: u64, paths: u64, walks: u64) -> Vec<u64> {
    let per = (walks / n).clamp(1, paths);
    let stride = (n * per).div_ceil(walks).max(1);
    (0..n).step_by(stride as usize).flat_map(|j| (0..per).map(move |p| j * paths + p)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The model's choices on the four cases docs/qmc.md measured (`l`, `s`, `f` as their pilots
    /// give them), and classical's 1.
    #[test]
    fn the_model_splits_where_the_first_hit_is_dear() {
        // Classical: no shadow rays, one frame.
        assert_eq!(choose(7.0, 0.0, 1.0).0, 1);
        assert_eq!(choose(2.4, 0.0, 1.0).0, 1);
        // One continuation is exactly itself.
        assert!((predicted_gain(1, 7.0, 29.0, 30.0) - 1.0).abs() < 1e-12);
        // The paper's room and the closed room, 30 frames: 2.
        assert_eq!(choose(7.05, 29.0, 30.0).0, 2);
        assert_eq!(choose(2.4, 29.0, 30.0).0, 2);
        // 300 frames: the first hit dearer, more continuations.
        assert!(choose(2.4, 299.0, 300.0).0 >= 3);
        assert!(choose(7.05, 299.0, 300.0).0 >= 2);
        // A walk that ends at its first hit has nothing to continue.
        assert_eq!(choose(1.0, 29.0, 30.0).0, 1);
    }

    #[test]
    fn the_pilot_spreads_over_the_positions_within_its_size() {
        let ids = pilot_ids(30, 1000, 4096);
        assert_eq!(ids.len(), 30 * 136);
        assert_eq!(ids[0], 0);
        assert_eq!(ids[136], 1000);
        let ids = pilot_ids(100_000, 50, 41);
        assert!(ids.len() <= 41 && ids.len() >= 40, "{}", ids.len());
        assert!(*ids.last().unwrap() / 50 > 97_000, "the last positions are in the pilot too");
        assert_eq!(pilot_ids(5, 3, 100).len(), 15);
    }
}
