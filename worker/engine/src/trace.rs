//! The estimators: classical shooting random walk and path reuse (docs/method.md §2, §3; the paper's (1)–(5)).
//!
//! Path ids: the job's paths are numbered `g = j * N + p` for position `j` in `0..n` and index
//! `p` in `0..N`. Path `(j, p)` starts at light point `(s_p, t_p)` — drawn from a stream of `p`
//! alone, so every position uses the same N light points (the paper's coherence) — at pose `j`;
//! the rest of its walk draws from the stream of `(j, p)`. A batch is any range of ids.
//!
//! - Classical: path `(j, p)` deposits into frame `j` only, with power `Phi_j / N`.
//! - Reuse: path `(j, p)` deposits into every frame `k`, weighted by
//!   `w_k(y) = F(x_k, y) / sum_m F(x_m, y)` (4), where `y` is the first hit and
//!   `F(x, y) = max(0, cos theta_x) |cos theta_y| V(x, y) / (pi r^2)` (5) is exactly the density
//!   with which the sampling step produces `y` from `x`. `V(x_j, y) = 1` by construction; the
//!   other `n - 1` visibilities are any-hit shadow rays, skipped where `cos theta_x <= 0`.
//!   `pi` cancels in (4) and is not computed. The weights are computed in f64 with `r^2` clamped
//!   away from 0, and where every `F` vanishes numerically the path keeps weight 1 for its own
//!   frame: weights remain a partition of unity that is 0 wherever a technique cannot produce
//!   `y`, which is all the balance heuristic needs to stay unbiased.
//!
//! Everything after the first hit is shared by all frames: traced once, deposited `n` times.
//! With `continuations = S` (`trace/continuations.rs`, docs/method.md §4) `S` independent walks go
//! on from the first hit, each carrying `1 / S` of the path's power from the first hit on.
//! Russian roulette survives with `q = max_c rho_i[c]` and scales the throughput by `rho_i / q`.
//! Patches are two-sided: a walk reflects about the normal facing the side it arrived from, and with
//! `sides = "split"` deposits into that side's row (`sides.rs`). The reuse weights count only the
//! positions that reach the first hit on that side (the side rule, docs/method.md §5).

use crate::accum::{Accumulate, Bases, Partial, TraceStats};
use crate::bvh::{Accel, PacketScratch, Plane, ShadowTarget};
use crate::job::{Job, Method, ReuseWindow, Sampling, WalkMode};
use crate::light::Light;
use crate::rng::Stream;
use crate::rolling::FinalFrames;
use crate::sampling::{cosine_disk, lift, lift_with};
use crate::scene::Scene;
use crate::sides::{Arrival, Sides};
use crate::slabs::FrameSlabs;
pub use auto_window::{Candidate, WindowChoice, SHADOW_RAY_COST};
pub use continuations::ContinuationsChoice;
use glam::Vec3;
use mixture::PoseTable;
pub use mixture::{FirstHit, MixturePilot};
use rayon::prelude::*;
use starts::Starts;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use surfaces::{DirectSurfaces, SharedSurfaces, Surface, SurfaceTable, Surfaces};

mod auto_window;
mod continuations;
mod mixture;
mod starts;
mod surfaces;

/// A walk is stopped after this many hits (counted in `TraceStats::truncated`); with
/// `rho <= 0.99` the chance of reaching it is below `1e-4000`.
pub const MAX_BOUNCES: u32 = 1 << 20;
/// Paths per unit of parallel work and per progress update.
pub const CHUNK: u64 = 128;

/// What the estimator needs besides the scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Settings {
    pub method: Method,
    /// `N`, paths per light position.
    pub paths: u64,
    pub seed: u64,
    pub walk: WalkMode,
    /// Where a path's first numbers come from: scrambled Sobol' points or its stream (`starts.rs`).
    pub sampling: Sampling,
    /// Windowed reuse: mix only positions within this many frames (None: all of them).
    pub window: Option<u32>,
    /// `reuse_window = "auto"`: [`Renderer::new`] chooses `method` and `window` from a pilot
    /// (`trace/auto_window.rs`) and keeps what it chose in [`Renderer::window_choice`].
    pub auto_window: bool,
    /// One accumulator row per patch, or one per side (`sides.rs`).
    pub sides: Sides,
    /// Walks continued from each first hit (`trace/continuations.rs`); 1 is the paper's path.
    pub continuations: u32,
    /// `continuations = "auto"`: [`Renderer::new`] chooses `continuations` (after the window)
    /// and keeps what it chose in [`Renderer::continuations_choice`].
    pub auto_continuations: bool,
}

/// Here rather than in `job.rs`, so that the estimator depends on the job file and not the reverse.
impl Job {
    /// What the estimator needs of the job.
    pub fn settings(&self) -> Settings {
        Settings {
            method: self.method,
            paths: self.paths,
            seed: self.seed,
            walk: self.walk,
            sampling: self.sampling,
            window: self.reuse_window.frames(),
            auto_window: self.reuse_window == ReuseWindow::Auto && self.method == Method::Reuse,
            sides: self.sides,
            continuations: self.continuations.walks().unwrap_or(1),
            auto_continuations: self.continuations.walks().is_none(),
        }
    }
}

/// A scene, its BVH and light, ready to trace paths. Tracing is pure: the same ids give the
/// same bits on any thread count, batch split or machine.
pub struct Renderer {
    pub scene: Scene,
    pub accel: Accel,
    pub light: Light,
    pub settings: Settings,
    /// Per patch, what a walk reads at each bounce (`surfaces.rs`).
    surfaces: Surfaces,
    /// The planes rays leaving patches ignore ([`Accel::ray_planes`]; [`Surface::plane`]).
    ray_planes: Vec<Plane>,
    light_planes: Vec<Plane>,
    /// The poses, one array per coordinate, for the reuse weights (`mixture.rs`).
    poses: PoseTable,
    /// `Phi_k[c] / Phi_ref` per frame.
    relative_power: Vec<[f64; 3]>,
    phi_ref: f64,
    /// Squared distances are clamped to at least this in the weights.
    min_r2: f64,
    /// Whether deposits take the AVX2 path ([`Partial::deposit`]; the same integers).
    avx: bool,
    /// Every path's light point, emission disk point and walk stream (`starts.rs`).
    starts: Starts,
    /// What `reuse_window = "auto"` chose (`auto_window.rs`), already applied to `settings`.
    pub window_choice: Option<WindowChoice>,
    /// What `continuations = "auto"` chose (`continuations.rs`), already applied to `settings`.
    pub continuations_choice: Option<ContinuationsChoice>,
}

/// What a walk tells of its nearest-hit rays: nothing (`()`, compiled away), or each ray
/// ([`Renderer::walk_rays`]).
trait RayLog {
    fn ray(&mut self, origin: Vec3, direction: Vec3, skip: &Plane);
}

impl RayLog for () {
    #[inline(always)]
    fn ray(&mut self, _: Vec3, _: Vec3, _: &Plane) {}
}

impl RayLog for Vec<(Vec3, Vec3, Plane)> {
    fn ray(&mut self, origin: Vec3, direction: Vec3, skip: &Plane) {
        self.push((origin, direction, *skip));
    }
}

/// The random numbers of one bounce, in the order the walk uses them: roulette, the discrete
/// walk's re-emission point, the direction's disk point ([`cosine_disk`]).
#[derive(Clone, Copy)]
struct Draws {
    survival: f32,
    spot: Option<[f32; 3]>,
    disk: [f32; 3],
}

impl Draws {
    #[inline(always)]
    fn new(rng: &mut Stream, walk: WalkMode) -> Draws {
        let survival = rng.next_f32();
        let spot = (walk == WalkMode::Discrete).then(|| [(); 3].map(|_| rng.next_f32()));
        Draws { survival, spot, disk: cosine_disk(rng) }
    }
}

/// Live counters for a progress display (relaxed atomics; they never feed the result).
#[derive(Debug, Default)]
pub struct Progress {
    pub paths: AtomicU64,
    pub rays: AtomicU64,
}

/// Per-thread scratch: the frames a path deposits into and their base deposit per channel,
/// and the buffers of the mixture weights.
#[derive(Default)]
pub struct Scratch {
    /// The frames a path deposits into, `first_frame..first_frame + bases.len() / 3`, and per
    /// frame and channel `w_k Phi_k / Phi_ref` (zero for a frame it does not serve).
    first_frame: usize,
    bases: Vec<f64>,
    mixture: MixtureScratch,
}

/// Buffers of [`Renderer::mixture_weights`]: the densities `F(x_m, y)` of the positions in
/// reach, the shadow rays that decide their visibility, and the weights of the frames served.
#[derive(Default)]
pub struct MixtureScratch {
    densities: Vec<f64>,
    /// The light points whose visibility a shadow ray decides; each one's plane is its
    /// position's in `light_planes`, so the plane index is the position.
    targets: Vec<ShadowTarget>,
    blocked: Vec<bool>,
    packets: PacketScratch,
    weights: Vec<f64>,
}

impl Renderer {
    /// The renderer of `light` (in world coordinates) in `scene`, with `settings`.
    pub fn new(scene: Scene, light: Light, settings: Settings) -> Renderer {
        assert!(settings.paths > 0, "a job has at least one path per position");
        assert!(!(settings.auto_window && settings.window.is_some()), "auto chooses the window itself");
        assert!(
            (1..=crate::job::MAX_CONTINUATIONS).contains(&settings.continuations),
            "{} continuations per first hit",
            settings.continuations
        );
        let light = light.relative_to(scene.origin);
        let accel = Accel::build(&scene);
        let (ray_planes, plane_of_patch) = accel.ray_planes(&scene);
        let surfaces = Surfaces::new(&scene, &plane_of_patch);
        let light_planes = light.poses.iter().map(|p| accel.plane(p.normal, p.centre)).collect();
        let poses = PoseTable::new(&light);
        let phi_ref = light.reference_power();
        let relative_power = light
            .poses
            .iter()
            .map(|p| [p.power.x as f64 / phi_ref, p.power.y as f64 / phi_ref, p.power.z as f64 / phi_ref])
            .collect();
        let min_r2 = (scene.scale() as f64 * 1e-7).powi(2);
        let avx = crate::simd::use_avx();
        let starts = Starts::new(&settings, light.poses.len());
        Renderer {
            scene,
            accel,
            light,
            settings,
            surfaces,
            ray_planes,
            light_planes,
            poses,
            relative_power,
            phi_ref,
            min_r2,
            avx,
            starts,
            window_choice: None,
            continuations_choice: None,
        }
        .with_window_chosen()
        .with_continuations_chosen()
    }

    /// With `auto_window`, the pilot's choice applied (classical, a window or full reuse).
    fn with_window_chosen(mut self) -> Renderer {
        if !self.settings.auto_window || self.settings.method != Method::Reuse || self.frames() < 2 {
            return self;
        }
        let choice = self.choose_window();
        match choice.chosen {
            Candidate::Classical => self.settings.method = Method::Classical,
            Candidate::Window(w) => self.settings.window = Some(w),
            Candidate::Full => self.settings.window = None,
        }
        self.window_choice = Some(choice);
        self
    }

    pub fn frames(&self) -> usize {
        self.light.poses.len()
    }

    pub fn patches(&self) -> usize {
        self.scene.patches.len()
    }

    /// The accumulator rows: one per patch, or two with `sides = "split"` (front `2 i`, back
    /// `2 i + 1`). Every `Partial` of the job, and the outputs, have this many.
    pub fn rows(&self) -> usize {
        self.patches() * self.settings.sides.per_patch()
    }

    /// The mean length `l` of a walk (hits per walk, its first hit included) from a trace's
    /// counters: a path's hits are its first hit and `S` continuations of `l - 1` hits each (the
    /// first hit counted once; exact where every path hits, as in a closed scene).
    pub fn mean_walk_length(&self, stats: &TraceStats) -> f64 {
        let per_path = stats.hits as f64 / stats.paths.max(1) as f64;
        1.0 + (per_path - 1.0).max(0.0) / self.settings.continuations as f64
    }

    /// What the pilots of `auto` chose (`reuse_window`, then `continuations`), a line each for
    /// stderr.
    pub fn choices_described(&self) -> Vec<String> {
        let window = self.window_choice.as_ref().map(WindowChoice::describe);
        window.into_iter().chain(self.continuations_choice.as_ref().map(ContinuationsChoice::describe)).collect()
    }

    /// `n * N`: the number of path ids of the job.
    pub fn total_paths(&self) -> u64 {
        self.frames() as u64 * self.settings.paths
    }

    /// Traces the paths with ids in `range` on the current rayon pool; adds each finished chunk
    /// to `progress`. The result does not depend on the pool's size.
    pub fn trace_range(&self, range: Range<u64>, progress: Option<&Progress>) -> Partial {
        assert!(range.end <= self.total_paths(), "path ids {range:?} beyond the job's {}", self.total_paths());
        let patches = self.rows();
        let (offset, frames) = self.frame_span(&range);
        // A classical path deposits into one frame: frame-major slabs keep its deposits in a
        // small array (`slabs.rs`), laid out patch-major once at the end. That costs a pass over
        // every accumulator, which pays only when there are more paths than accumulators (or
        // one frame, which needs no pass): on the 107k-patch paper scene at 2000 paths per
        // frame (60k paths, 3.2M accumulators) slabs took 0.61 s to trace, the partial 0.42 s.
        let slabs_pay = frames == 1 || range.end - range.start >= (patches * frames) as u64;
        match self.settings.method {
            Method::Classical if slabs_pay => self
                .trace_into(range, progress, || FrameSlabs::zeroed_span(patches, offset, frames), FrameSlabs::merge)
                .into_partial(),
            Method::Classical | Method::Reuse => self.trace_into(
                range,
                progress,
                || Partial::zeroed_span(patches, offset, frames),
                |sum, partial| sum.merge(&partial),
            ),
        }
    }

    /// [`Renderer::trace_range`] into accumulators of kind `A`, made by `zeroed` and summed by
    /// `merge`.
    fn trace_into<A: Accumulate + Send>(
        &self,
        range: Range<u64>,
        progress: Option<&Progress>,
        zeroed: impl Fn() -> A + Sync,
        merge: impl Fn(&mut A, A),
    ) -> A {
        let chunks = (range.end - range.start).div_ceil(CHUNK);
        // One accumulator per pool thread (integer sums: which thread adds what cannot change
        // the total), so memory is threads x patches x frames however fine the chunks are.
        let slots: Vec<Mutex<Option<(A, Scratch)>>> =
            (0..rayon::current_num_threads()).map(|_| Mutex::new(None)).collect();
        (0..chunks).into_par_iter().for_each(|chunk| {
            let slot = rayon::current_thread_index().unwrap_or(0) % slots.len();
            let mut guard = slots[slot].lock().expect("a tracing thread panicked");
            let (sums, scratch) = guard.get_or_insert_with(|| (zeroed(), Scratch::default()));
            let start = range.start + chunk * CHUNK;
            let end = (start + CHUNK).min(range.end);
            let rays_before = sums.stats_mut().rays();
            for id in start..end {
                self.trace_path(id, sums, scratch);
            }
            if let Some(progress) = progress {
                progress.paths.fetch_add(end - start, Ordering::Relaxed);
                progress.rays.fetch_add(sums.stats_mut().rays() - rays_before, Ordering::Relaxed);
            }
        });
        let mut total: Option<A> = None;
        for slot in slots {
            if let Some((sums, _)) = slot.into_inner().expect("a tracing thread panicked") {
                match total.as_mut() {
                    None => total = Some(sums),
                    Some(total) => merge(total, sums),
                }
            }
        }
        total.unwrap_or_else(zeroed)
    }

    /// The frames the paths with ids in `range` can deposit into, as `(first, count)`: their own
    /// positions for classical, those within the window for windowed reuse, all for full reuse.
    pub fn frame_span(&self, range: &Range<u64>) -> (usize, usize) {
        let n = self.frames();
        if range.start >= range.end {
            return (0, 0);
        }
        let (first, last) =
            ((range.start / self.settings.paths) as usize, ((range.end - 1) / self.settings.paths) as usize);
        let reach = match self.settings.method {
            Method::Classical => 0,
            Method::Reuse => self.settings.window.map_or(n, |w| (w as usize).min(n)),
        };
        let (lo, hi) = (first.saturating_sub(reach), (last + reach).min(n - 1));
        (lo, hi + 1 - lo)
    }

    /// Step 1 of path `(j, p)`: its light point `x_j(s, t)` (with `mc` of `p` alone, shared by
    /// every position; with `qmc` of `j M + p`), its cosine direction at pose `j`, and its walk
    /// stream (`starts.rs`).
    fn start_with_stream(&self, j: usize, p: u64) -> (Vec3, Vec3, (f32, f32), Stream) {
        let ((s, t), disk, rng) = self.starts.start(j, p);
        let pose = &self.light.poses[j];
        (pose.point(s, t), lift(pose.normal, disk), (s, t), rng)
    }

    /// Traces path `id` and adds its deposits to `sums`.
    pub fn trace_path<A: Accumulate>(&self, id: u64, sums: &mut A, scratch: &mut Scratch) {
        let mut stats = TraceStats { paths: 1, ..TraceStats::default() };
        self.walk_path(id, sums, scratch, &mut stats, &mut ());
        sums.stats_mut().add(&stats);
    }

    /// Walks path `id` with the walk compiled for the surfaces' layout, and for AVX2 where the
    /// CPU has it.
    #[inline(always)]
    fn walk_path<A: Accumulate, L: RayLog>(
        &self,
        id: u64,
        sums: &mut A,
        scratch: &mut Scratch,
        stats: &mut TraceStats,
        log: &mut L,
    ) {
        match &self.surfaces {
            Surfaces::Direct(surfaces) => self.walk_with(DirectSurfaces(surfaces), id, sums, scratch, stats, log),
            Surfaces::Shared { of_patch, classes } => {
                self.walk_with(SharedSurfaces { of_patch, classes }, id, sums, scratch, stats, log)
            }
        }
    }

    /// [`Renderer::walk_path`] in one surface layout.
    #[inline(always)]
    fn walk_with<'s, A: Accumulate, S: SurfaceTable<'s>, L: RayLog>(
        &self,
        surfaces: S,
        id: u64,
        sums: &mut A,
        scratch: &mut Scratch,
        stats: &mut TraceStats,
        log: &mut L,
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.avx {
            // SAFETY: `avx` is set only where the CPU has AVX2 and FMA (`simd::use_avx`).
            return unsafe { self.walk_avx(surfaces, id, sums, scratch, stats, log) };
        }
        self.walk::<A, S, L, false>(surfaces, id, sums, scratch, stats, log);
    }

    /// The nearest-hit rays the walks of the paths `ids` trace, in order, as `(origin,
    /// direction, the plane the ray ignores)`: for benchmarks that time the engine, and other
    /// engines, on exactly the rays the pipeline traces.
    pub fn walk_rays(&self, ids: impl Iterator<Item = u64>) -> Vec<(Vec3, Vec3, Plane)> {
        let (mut rays, mut scratch) = (Vec::new(), Scratch::default());
        // The deposits go nowhere: one partial takes them all.
        let mut partial = Partial::zeroed_span(self.rows(), 0, self.frames());
        for id in ids {
            self.walk_path(id, &mut partial, &mut scratch, &mut TraceStats::default(), &mut rays);
        }
        rays
    }

    /// [`Renderer::walk`] compiled for AVX2, with the nearest-hit traversal inlined into it
    /// ([`Renderer::nearest`]): no call between a hit and the walk's next step, and no spills of
    /// the walk's state around one (the traversal stays behind a call unless inlined here:
    /// `docs/engine-notes.md#walk-avx`). The same IEEE operations (no fused multiply-adds), so
    /// the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn walk_avx<'s, A: Accumulate, S: SurfaceTable<'s>, L: RayLog>(
        &self,
        surfaces: S,
        id: u64,
        sums: &mut A,
        scratch: &mut Scratch,
        stats: &mut TraceStats,
        log: &mut L,
    ) {
        self.walk::<A, S, L, true>(surfaces, id, sums, scratch, stats, log)
    }

    /// The nearest hit along a walk's ray: `AVX`, the traversal inlined into a walk compiled for
    /// AVX2 ([`Renderer::walk_avx`]).
    #[inline(always)]
    fn nearest<const AVX: bool>(&self, origin: Vec3, direction: Vec3, skip: &Plane) -> Option<crate::bvh::Hit> {
        #[cfg(target_arch = "x86_64")]
        if AVX {
            // SAFETY: `AVX` walks are compiled only into `walk_avx`, which is compiled for AVX2 and
            // FMA and runs only where the CPU has them.
            return unsafe { self.accel.nearest_inlined_avx(origin, direction, skip) };
        }
        self.accel.nearest(origin, direction, skip)
    }

    /// One path's walk: its light point, then bounce by bounce the nearest hit, the deposit into
    /// every frame it serves (eqs. (4), (5)) and the next direction. The engine's hot loop, and
    /// its one function over 100 lines: kept whole so that a bounce's state stays in registers
    /// from one ray to the next and every change to it is measured as instructions per ray
    /// (`docs/bench/instructions.sh`) on the loop as it runs.
    #[inline(always)]
    fn walk<'s, A: Accumulate, S: SurfaceTable<'s>, L: RayLog, const AVX: bool>(
        &self,
        surfaces: S,
        id: u64,
        sums: &mut A,
        scratch: &mut Scratch,
        stats: &mut TraceStats,
        log: &mut L,
    ) {
        let n_paths = self.settings.paths;
        let (j, p) = ((id / n_paths) as usize, id % n_paths);
        // Step 1: the light point and a cosine direction at pose j (`starts.rs`).
        let (x, mut direction, (s, t), mut rng) = self.start_with_stream(j, p);
        // The numbers of a bounce are drawn before the ray that reaches it is traced, in the
        // order the walk uses them, so that they are ready when its hit is: the walk's chain
        // from one hit to the next ray then holds only the surface's geometry. A walk that stops
        // draws some it does not use; its stream ends with it, so no bit changes.
        let mut draws = Draws::new(&mut rng, self.settings.walk);
        // Step 2: the first hit y.
        stats.rays_nearest += 1;
        log.ray(x, direction, &self.light_planes[j]);
        let Some(hit) = self.nearest::<AVX>(x, direction, &self.light_planes[j]) else {
            stats.escaped += 1;
            return;
        };
        let mut patch = hit.patch as usize;
        surfaces.prefetch(patch);
        let mut point = x + direction * hit.distance;
        // The frames this path deposits into, with w_k * Phi_k / Phi_ref.
        match self.settings.method {
            Method::Classical => {
                scratch.first_frame = j;
                scratch.bases.clear();
                scratch.bases.extend(self.relative_power[j]);
            }
            Method::Reuse => {
                self.reuse_weights(&FirstHit { pose: j, light_point: (s, t), point, patch, direction }, scratch, stats)
            }
        }
        let (bases, first_frame) = (Bases::new(&scratch.bases), scratch.first_frame);
        let frames = first_frame..first_frame + bases.len() / 3;
        let sides = self.settings.sides;
        // Step 3': `S` walks continue from the first hit, each with `1 / S` of the path's power
        // and each depositing it from the first hit on, so that together they deposit the first
        // hit whole (`continuations.rs`). Walk 0 draws from the path's stream, so `S = 1` is the
        // paper's path, bit for bit; every walk runs the same loop as it did.
        let walks = self.settings.continuations;
        let (first_patch, first_point, first_direction) = (patch, point, direction);
        let share = 1.0 / walks as f64;
        for walk in 0..walks {
            if walk > 0 {
                rng = self.starts.continuation_stream(j, p, walk);
                draws = Draws::new(&mut rng, self.settings.walk);
                (patch, point, direction) = (first_patch, first_point, first_direction);
            }
            let mut throughput = [share; 3];
            let mut bounces = 0u32;
            loop {
                stats.hits += 1;
                // The row this hit deposits into: the patch's, or with split sides the side it
                // arrived on (the side the walk goes on into, below).
                let hit_row = sides.row(patch, || Arrival::of(direction, surfaces.surface(patch).normal));
                // Step 3 comes after the next ray: this hit's accumulators are requested from memory
                // now and added to once that ray is traced, when they have arrived (a classical
                // deposit otherwise waits for a cache miss). Integer sums: the order cannot matter.
                // The next hit's surface is requested before that deposit, for the same reason.
                let hit_throughput = throughput;
                sums.prefetch(hit_row, frames.clone());
                let walks_on = 'bounce: {
                    let Draws { survival, spot, disk } = draws;
                    // Step 4: Russian roulette with q = max_c rho[c].
                    let surface = surfaces.surface(patch);
                    let rho = surface.reflectance;
                    let q = rho[0].max(rho[1]).max(rho[2]);
                    if !(survival < q) {
                        break 'bounce false;
                    }
                    bounces += 1;
                    if bounces == MAX_BOUNCES {
                        stats.truncated += 1;
                        break 'bounce false;
                    }
                    for c in 0..3 {
                        throughput[c] *= rho[c] as f64 / q as f64;
                    }
                    if let Some([u1, u2, u3]) = spot {
                        point = self.scene.patches[patch].uniform_point(u1, u2, u3);
                    }
                    // The normal facing the side the walk arrived from, and its basis factor.
                    let (normal, factor) = (surface.normal, surface.basis_factor);
                    let (facing, factor) = match Arrival::of(direction, normal) {
                        Arrival::Front => (normal, factor),
                        Arrival::Back => (-normal, -factor),
                    };
                    direction = lift_with(facing, factor, disk);
                    draws = Draws::new(&mut rng, self.settings.walk);
                    stats.rays_nearest += 1;
                    let skip = self.ray_plane(surface);
                    log.ray(point, direction, skip);
                    let Some(next) = self.nearest::<AVX>(point, direction, skip) else {
                        stats.escaped += 1;
                        break 'bounce false;
                    };
                    patch = next.patch as usize;
                    surfaces.prefetch(patch);
                    point += direction * next.distance;
                    true
                };
                // Step 3: deposit the hit into every frame the path serves.
                sums.deposit(hit_row, first_frame, bases, hit_throughput, self.avx);
                if !walks_on {
                    break;
                }
            }
            // The first hit is one hit, however many walks share its deposit: the counters keep
            // `hits <= rays_nearest` and one hit's weight per first hit, which the coordinator's
            // plausibility check of a result relies on (relight-cluster `check_plausible`).
            stats.hits -= (walk > 0) as u64;
        }
    }

    /// The plane the rays leaving `surface` ignore.
    #[inline(always)]
    fn ray_plane(&self, surface: &Surface) -> &Plane {
        &self.ray_planes[surface.plane as usize]
    }

    /// Irradiance `H[k][i]` (W/m^2), frame-major `[(frame * rows + row) * 3 + c]`, from the
    /// summed deposits of all `n * N` paths (step 5 without the `rho`). A row is a patch, or
    /// with `sides = "split"` one side of one ([`Renderer::rows`]).
    pub fn irradiance(&self, partial: &Partial) -> Vec<f64> {
        self.frame_major(partial, 0..self.frames(), |_, h| h)
    }

    /// Radiosity `B[k][i] = rho_i H[k][i]` (W/m^2), frame-major, as f32 (step 5).
    pub fn radiosity(&self, partial: &Partial) -> Vec<f32> {
        self.radiosity_frames(partial, 0..self.frames())
    }

    /// Frames `frames` of [`Renderer::radiosity`], frame-major `[frame][patch][rgb]`, so that a
    /// long animation's outputs can be written a block of frames at a time.
    pub fn radiosity_frames(&self, partial: &Partial, frames: Range<usize>) -> Vec<f32> {
        self.frame_major(partial, frames, |rho, h| (rho as f64 * h) as f32)
    }

    /// [`Renderer::radiosity_frames`] of frames taken from a [`crate::rolling::RollingSum`] once final: the same
    /// values, bit for bit, whichever layout held them.
    pub fn radiosity_final(&self, finals: &FinalFrames, frames: Range<usize>) -> Vec<f32> {
        let held = finals.range();
        assert!(held.start <= frames.start && frames.end <= held.end, "frames {frames:?} are not among {held:?}");
        if let Some(whole) = finals.whole() {
            return self.radiosity_frames(whole, frames);
        }
        let unit = self.phi_ref / self.settings.paths as f64;
        let mut out = Vec::with_capacity(frames.len() * self.rows() * 3);
        for k in frames {
            let slab = finals.slab(k).expect("a held frame has its slab");
            for i in 0..self.rows() {
                let patch = &self.scene.patches[self.settings.sides.patch_of(i).0];
                for c in 0..3 {
                    let h = Partial::units_of(slab[i * 3 + c]) * unit / patch.area;
                    out.push((patch.reflectance[c] as f64 * h) as f32);
                }
            }
        }
        out
    }

    /// `value(rho_i[c], H[k][i][c])` for the frames `frames`, frame-major `[k][i][c]` (step 5:
    /// `H = units * (Phi_ref / N) / A_i`).
    fn frame_major<T: Copy + Default>(
        &self,
        partial: &Partial,
        frames: Range<usize>,
        value: impl Fn(f32, f64) -> T,
    ) -> Vec<T> {
        let rows = self.rows();
        assert!(partial.patches == rows && partial.is_full(self.frames()), "the outputs need every frame's sums");
        let unit = self.phi_ref / self.settings.paths as f64;
        let mut out = vec![T::default(); frames.len() * rows * 3];
        for i in 0..rows {
            let patch = &self.scene.patches[self.settings.sides.patch_of(i).0];
            for (line, k) in frames.clone().enumerate() {
                for c in 0..3 {
                    let h = partial.units(i, k, c) * unit / patch.area;
                    out[(line * rows + i) * 3 + c] = value(patch.reflectance[c], h);
                }
            }
        }
        out
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    const SAMPLINGS: [Sampling; 2] = [Sampling::Qmc, Sampling::Mc];

    /// Traces every path of the embedded Cornell box at `paths` per position, classical and
    /// reuse with either sampling, once as built and once after `change`; asserts that the walks hit and that both
    /// partials are the same bits.
    pub(crate) fn assert_same_bits_after(paths: u64, change: impl Fn(&mut Renderer)) {
        let bundle = crate::Bundle::embedded();
        let job = bundle.job().unwrap();
        for (method, sampling) in [Method::Classical, Method::Reuse].into_iter().flat_map(|m| SAMPLINGS.map(|s| (m, s)))
        {
            let settings = Settings { method, paths, sampling, ..job.settings() };
            let mut renderer = Renderer::new(bundle.scene(&job).unwrap(), job.light.clone(), settings);
            let before = renderer.trace_range(0..renderer.total_paths(), None);
            change(&mut renderer);
            let after = renderer.trace_range(0..renderer.total_paths(), None);
            assert!(before.stats.hits > 1000, "{method:?} {sampling:?}: the walks should hit");
            assert_eq!(before, after, "{method:?} {sampling:?}");
        }
    }

    /// Light points past the table are drawn per path with the same bits: a renderer whose table
    /// holds only the first few gives the same partial, classical and reuse.
    #[test]
    fn light_points_past_the_table_give_the_same_bits() {
        assert_same_bits_after(200, |renderer| {
            // Only `mc` light points are tabled (they depend on `p` alone).
            let table = match renderer.settings.sampling {
                Sampling::Mc => 200,
                Sampling::Qmc => 0,
            };
            assert_eq!(renderer.starts.light_points.len(), table);
            renderer.starts.light_points.truncate(7);
        });
    }
}
