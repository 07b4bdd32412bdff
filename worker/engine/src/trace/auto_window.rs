//! `reuse_window = "auto"` (the default for reuse): before the trace, a pilot of first hits
//! predicts the equal-time efficiency of classical, of windowed reuse with `W = 1, 2, 4, 8, ...`
//! and of full reuse, and the job runs with the best (docs/method.md §4). It only picks `W`
//! before any path of the job is traced and `W` is then fixed, so every frame's weights stay a
//! partition of unity and the estimate unbiased; the pilot is sequential and deterministic, so
//! every process of a run (coordinator, workers) chooses the same.
//!
//! The prediction, per frame `k` and candidate `W`: frame `k`'s weights over the pilot's paths
//! of its techniques `T_k` have an effective sample size `ESS_k = (sum w)^2 / sum w^2`
//! (Kish), worth `ESS_k / P` positions' paths (`P` pilot paths per position), where classical
//! has 1. A path costs `l` nearest-hit rays (the pilot's classical walks) plus `s_W` shadow rays
//! of [`SHADOW_RAY_COST`] each (`s_W`: the positions within `2W` that can produce its first hit,
//! as the render casts them). So frame `k`'s error^2 x time against classical is
//! `gain_k = (ESS_k / P) l / (l + s_W c)` (the paper's (8) with the measured overlap, as the run
//! summary's `predicted_reuse_gain`), and the job's, for frames of similar variance, their
//! harmonic mean. A reuse candidate is chosen only if it beats classical by [`MARGIN`].

use super::{MixtureScratch, Renderer, Settings};
use crate::accum::TraceStats;
use crate::job::Method;

/// What one shadow ray of the reuse loop costs, with its share of the deposits, as a fraction
/// of a nearest-hit ray of the classical pipeline (measured, docs/performance.md: 0.22 on the
/// paper's scene, n = 30).
pub const SHADOW_RAY_COST: f64 = 0.22;
/// The pilot casts at most about this many shadow rays (`P n^2`): `P` shrinks for long animations.
const PILOT_SHADOW_RAYS: u64 = 1 << 22;
/// Pilot paths per position: at least, at most.
const PILOT_PATHS: (u64, u64) = (16, 256);
/// The pilot costs at most about `1/PILOT_SHARE` of the cheapest candidate's trace (classical),
/// above the minimum: its time counts against auto at equal time. A pilot path costs its walk
/// (at least one ray) and its densities (`r` shadow rays of [`SHADOW_RAY_COST`]), a classical
/// path at least one ray, so `P <= N / (PILOT_SHARE (1 + r c))` (measured: the closed-room
/// study, 200 paths per position and a 256-path pilot, put auto at 0.42-0.71 of full reuse with
/// the same bits; on rooms_in_a_row, n = 64, the 16-path minimum at N = 200 put auto at 0.62 of
/// the window it chose, and `N / 16` alone would give N = 2,000 a pilot of 125, 8 times that:
/// docs/qmc.md).
const PILOT_SHARE: u64 = 16;
/// A reuse candidate must be predicted this much better than classical (the pilot's estimate
/// is noisy; classical is never worse than itself).
pub const MARGIN: f64 = 1.1;

/// One of the choices `auto` weighs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Candidate {
    Classical,
    /// Windowed reuse, `W` frames either side.
    Window(u32),
    Full,
}

impl Candidate {
    /// As run.json and stderr name it: `classical`, `full` or `W`.
    pub fn name(self) -> String {
        match self {
            Candidate::Classical => "classical".into(),
            Candidate::Window(w) => w.to_string(),
            Candidate::Full => "full".into(),
        }
    }

    /// The window's reach in frames (0 for classical, `n` for full).
    fn reach(self, n: usize) -> usize {
        match self {
            Candidate::Classical => 0,
            Candidate::Window(w) => (w as usize).min(n),
            Candidate::Full => n,
        }
    }
}

/// What `auto` chose, and why.
#[derive(Clone, Debug)]
pub struct WindowChoice {
    pub chosen: Candidate,
    /// Every candidate and its predicted equal-time efficiency over classical (1 for classical).
    pub candidates: Vec<(Candidate, f64)>,
    /// Pilot paths per position.
    pub pilot_paths: u64,
    /// Nearest-hit rays per classical pilot path (`l`).
    pub mean_path_length: f64,
}

impl WindowChoice {
    /// One line for stderr: what was chosen and each candidate's predicted gain.
    pub fn describe(&self) -> String {
        let candidates: Vec<String> =
            self.candidates.iter().map(|(window, gain)| format!("{} {gain:.2}", window.name())).collect();
        let chosen = match self.chosen {
            Candidate::Classical => "classical (the run is classical)".to_string(),
            Candidate::Full => "full reuse".to_string(),
            Candidate::Window(w) => format!("reuse_window = {w}"),
        };
        format!(
            "reuse_window = \"auto\": chose {chosen}; predicted error^2 x time gain over classical (pilot of {} paths per position, l = {:.2}): {}",
            self.pilot_paths,
            self.mean_path_length,
            candidates.join(", ")
        )
    }
}

/// Classical, `W = 1, 2, 4, ...` below `n - 1` (a window of `n - 1` or more is full reuse) and
/// up to `most` (the pilot's reach), and full reuse if the pilot reaches every position.
fn candidates(n: usize, most: Option<u32>) -> Vec<Candidate> {
    let mut all = vec![Candidate::Classical];
    let mut w = 1usize;
    while w < n - 1 && most.is_none_or(|most| w <= most as usize) {
        all.push(Candidate::Window(w as u32));
        w *= 2;
    }
    if most.is_none() {
        all.push(Candidate::Full);
    }
    all
}

/// The widest window the pilot weighs: every position (None) if `P_min n^2` shadow rays fit the
/// pilot's budget, else the widest power of two `W` with `P_min n (4W + 1)` in it (a path needs
/// the densities of `|m - j| <= 2W`), at least 1: a long animation's pilot stays bounded.
fn pilot_reach(n: usize) -> Option<u32> {
    let (n, least) = (n as u64, PILOT_PATHS.0);
    if least * n * n <= PILOT_SHADOW_RAYS {
        return None;
    }
    let mut w = 1u64;
    while least * n * (4 * (2 * w) + 1) <= PILOT_SHADOW_RAYS {
        w *= 2;
    }
    Some(w as u32)
}

/// Per candidate: per frame the sums of the pilot's weights and their squares, and the shadow
/// rays its paths would cast.
struct Tally {
    candidate: Candidate,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    shadow_rays: u64,
}

impl Tally {
    /// Adds a first hit of a path from `j` with visible densities `density` of the positions
    /// `lo..lo + density.len()` (0 where one cannot produce the hit or is hidden; `prefix` their
    /// running sums) and `producing`, the other positions that can (each a shadow ray the render
    /// would cast, if in reach). The densities cover at least `|m - j| <= 2W` of this candidate.
    fn add(&mut self, j: usize, (lo, density): (usize, &[f64]), prefix: &[f64], producing: &[usize]) {
        let n = self.sum.len();
        let reach = self.candidate.reach(n);
        let (density, prefix) = (|m: usize| density[m - lo], |m: usize| prefix[m - lo]);
        self.shadow_rays += producing.iter().filter(|&&m| m.abs_diff(j) <= 2 * reach).count() as u64;
        let (k_lo, k_hi) = (j.saturating_sub(reach), (j + reach).min(n - 1));
        let mut served = false;
        for k in k_lo..=k_hi {
            let (t_lo, t_hi) = (k.saturating_sub(reach), (k + reach).min(n - 1));
            let total = prefix(t_hi + 1) - prefix(t_lo);
            if density(k) > 0.0 && total > 0.0 {
                let w = density(k) / total;
                self.sum[k] += w;
                self.sum_sq[k] += w * w;
                served = true;
            }
        }
        if !served {
            // As the render does: the path keeps its own frame with weight 1.
            self.sum[j] += 1.0;
            self.sum_sq[j] += 1.0;
        }
    }

    /// Per frame `(ESS_k / P) l / (l + s c)`, or None where no pilot weight reached frame `k`.
    fn gains(&self, pilot: u64, l: f64) -> Vec<Option<f64>> {
        let n = self.sum.len();
        let s = self.shadow_rays as f64 / (n as u64 * pilot) as f64;
        let cost = l / (l + s * SHADOW_RAY_COST);
        (0..n)
            .map(|k| (self.sum_sq[k] > 0.0).then(|| self.sum[k] * self.sum[k] / self.sum_sq[k] / pilot as f64 * cost))
            .collect()
    }
}

/// The harmonic mean of the frames' gains, over the frames some candidate reaches (`reached`);
/// a reached frame this candidate does not reach makes it 0.
fn harmonic_mean(gains: &[Option<f64>], reached: &[bool]) -> f64 {
    let (mut count, mut inverse) = (0usize, 0.0f64);
    for (gain, _) in gains.iter().zip(reached).filter(|(_, &r)| r) {
        match gain {
            Some(g) if *g > 0.0 => inverse += 1.0 / g,
            _ => return 0.0,
        }
        count += 1;
    }
    if count == 0 {
        0.0
    } else {
        count as f64 / inverse
    }
}

impl Renderer {
    /// The pilot and the choice (module head), on a renderer of full reuse: it walks its pilot
    /// paths as classical ones (for `l`) and takes the densities within the pilot's reach, then
    /// leaves the settings as they were.
    pub(super) fn choose_window(&mut self) -> WindowChoice {
        let n = self.frames();
        let settings = self.settings;
        assert!(n >= 2 && settings.window.is_none() && settings.method == Method::Reuse, "a full reuse renderer");
        let most = pilot_reach(n);
        let rays_per_path = most.map_or(n as u64, |w| 4 * w as u64 + 1).min(n as u64);
        let by_rays = PILOT_SHADOW_RAYS / (n as u64 * rays_per_path);
        let path_cost = 1 + (rays_per_path as f64 * SHADOW_RAY_COST).ceil() as u64;
        let by_cost = settings.paths / (PILOT_SHARE * path_cost);
        let pilot = by_rays.min(by_cost).clamp(PILOT_PATHS.0, PILOT_PATHS.1);
        let pilot = pilot.min(settings.paths);
        let ids = (0..n as u64).flat_map(|j| (0..pilot).map(move |p| j * settings.paths + p));
        self.settings.method = Method::Classical;
        let mean_path_length = (self.walk_rays(ids).len() as f64 / (n as u64 * pilot) as f64).max(1.0);
        self.settings = Settings { window: most, ..settings };
        let choice = self.weigh_candidates(pilot, most, mean_path_length);
        self.settings = settings;
        choice
    }

    /// Each candidate's predicted gain from `pilot` first hits per position, and the best.
    fn weigh_candidates(&self, pilot: u64, most: Option<u32>, mean_path_length: f64) -> WindowChoice {
        let n = self.frames();
        let mut tallies: Vec<Tally> = candidates(n, most)
            .into_iter()
            .filter(|&c| c != Candidate::Classical)
            .map(|candidate| Tally { candidate, sum: vec![0.0; n], sum_sq: vec![0.0; n], shadow_rays: 0 })
            .collect();
        let (mut scratch, mut stats) = (MixtureScratch::default(), TraceStats::default());
        let (mut prefix, mut producing) = (vec![0.0f64; n + 1], Vec::new());
        for j in 0..n {
            for p in 0..pilot {
                let Some(first) = self.first_hit(j, p) else { continue };
                self.weights(&first, &mut scratch, &mut stats);
                // The densities of `lo..`, as `weights` covers them for the pilot's reach.
                let lo = most.map_or(0, |w| j.saturating_sub(2 * w as usize));
                let density = &scratch.densities;
                for (i, d) in density.iter().enumerate() {
                    prefix[i + 1] = prefix[i] + d;
                }
                producing.clear();
                producing.extend(scratch.targets.iter().map(|t| t.plane as usize));
                for tally in &mut tallies {
                    tally.add(j, (lo, density), &prefix, &producing);
                }
            }
        }
        let gains: Vec<Vec<Option<f64>>> = tallies.iter().map(|t| t.gains(pilot, mean_path_length)).collect();
        let reached: Vec<bool> = (0..n).map(|k| gains.iter().any(|g| g[k].is_some())).collect();
        let mut candidates = vec![(Candidate::Classical, 1.0)];
        candidates.extend(tallies.iter().zip(&gains).map(|(t, g)| (t.candidate, harmonic_mean(g, &reached))));
        let best = candidates[1..].iter().copied().fold(None, |best: Option<(Candidate, f64)>, c| match best {
            Some(b) if b.1 >= c.1 => Some(b),
            _ => Some(c),
        });
        let chosen = match best {
            Some((candidate, gain)) if gain > MARGIN => candidate,
            _ => Candidate::Classical,
        };
        WindowChoice { chosen, candidates, pilot_paths: pilot, mean_path_length }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn candidates_double_up_to_full_reuse() {
        assert_eq!(candidates(2, None), vec![Candidate::Classical, Candidate::Full]);
        let names: Vec<String> = candidates(30, None).into_iter().map(Candidate::name).collect();
        assert_eq!(names, ["classical", "1", "2", "4", "8", "16", "full"]);
        let names: Vec<String> = candidates(5000, Some(8)).into_iter().map(Candidate::name).collect();
        assert_eq!(names, ["classical", "1", "2", "4", "8"]);
    }

    /// The pilot's shadow rays stay within its budget however long the animation.
    #[test]
    fn the_pilot_is_bounded() {
        assert_eq!(pilot_reach(30), None);
        assert_eq!(pilot_reach(512), None);
        for n in [513usize, 2_000, 100_000] {
            let w = pilot_reach(n).unwrap() as u64;
            assert!(16 * n as u64 * (4 * w + 1) <= PILOT_SHADOW_RAYS || w == 1, "n = {n}: W = {w}");
        }
        assert!(pilot_reach(2_000).unwrap() >= 16);
    }

    #[test]
    fn a_frame_no_candidate_serves_counts_as_nothing() {
        let reached = [true, false, true];
        assert_eq!(harmonic_mean(&[Some(2.0), None, Some(4.0)], &reached), 2.0 / (0.5 + 0.25));
        assert_eq!(harmonic_mean(&[Some(2.0), None, None], &reached), 0.0);
    }
}
