//! `relight study STUDY.toml --out DIR`: accuracy against speed, measured and charted.
//!
//! Every point is a real in-process render (all threads, the normal code path) whose trace time
//! is measured and whose per-frame MSE of the radiosity `B` is taken against a reference the
//! project computes itself:
//! - `reference = "solve"`: the deterministic form-factor solve (convex scenes, discrete walk:
//!   exact up to the stated quadrature error), recomputed for every set of light positions;
//! - `reference = "converged"`: the mean of `reference_runs` independent high-sample reuse
//!   renders; its own variance (from their spread) is subtracted from every MSE and stated.
//!
//! Charts: (1) time vs MSE per method for chosen frames (the paper's Fig. 2); (2) MSE per frame
//! at equal time; (3) equal-error speed-up vs n against `l n / (l + n - 1)` (8); (4) speed-up vs
//! how far apart the positions are, with the point where reuse stops paying; (5) windowed vs
//! full reuse vs classical on long animations; (6) `sampling.rs`: qmc against mc. Equal-error speed-up of reuse over classical for
//! frame k: `(MSE_c T_c) / (MSE_r T_r)` from renders of the same N (MSE x T does not depend on N).
//!
//! - `report.rs`: the outputs: points, charts, `summary.json`, `report.md`.
//! - [`charts`]: the SVG/PNG charts (plotters and its font live only in this crate).
//! - [`bench`](mod@bench): `relight bench`, ray throughput with fixed rays and the walks' own rays.
//!
//! Failures are [`Failure`]s: bad input (the study file, its job or scene: exit code 2 in the
//! CLI) or anything else (an output that cannot be written, a render that fails: exit code 1).

pub mod bench;
pub mod charts;
mod clock;
mod report;
mod sampling;

use relight_engine::light::{Light, LightPose};
use relight_engine::scene::Scene;
use relight_engine::{reference, Bundle, Continuations, Method, Renderer, Sampling, Settings, Sides, WalkMode};
use sampling::SAMPLING_VARIANTS;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    job: String,
    reference: ReferenceKind,
    #[serde(default = "default_ref_paths")]
    reference_paths: u64,
    #[serde(default = "default_ref_runs")]
    reference_runs: u64,
    paths: Vec<u64>,
    /// Classical renders of the sweep use this many times the paths, so both methods cover
    /// the same range of time (the equal-error ratio does not depend on N).
    #[serde(default = "default_factor")]
    classical_paths_factor: u64,
    #[serde(default = "default_seeds")]
    seeds: Vec<u64>,
    /// 1-based frame numbers for chart 1.
    frames: Vec<usize>,
    #[serde(default)]
    n_values: Vec<usize>,
    #[serde(default)]
    spreads: Vec<f64>,
    #[serde(default)]
    long: Option<LongFile>,
    /// The sampling sweep (`sampling.rs`): reuse with `qmc` and `mc` at each of these N.
    #[serde(default)]
    sampling_paths: Vec<u64>,
    #[serde(default = "default_sampling_seeds")]
    sampling_seeds: Vec<u64>,
    /// The windows sweep (chart 7): on the job's own light, over `seeds` at the middle N,
    /// classical, full reuse, each of these windows and `auto`.
    #[serde(default)]
    windows: Vec<u32>,
    /// How a converged reference is rendered: `reuse` (full reuse, default) or `classical`
    /// (for scenes where full reuse is the slow way).
    #[serde(default = "default_reference_method")]
    reference_method: Method,
    /// The spread sweep's positions: `centroid` (scaled about their centre, default) or `along`
    /// (the job's positions as a walk, its first `spread` share, `spread <= 1`: for scenes whose
    /// walls a scaled walk would cross).
    #[serde(default)]
    spread_mode: SpreadMode,
    /// What the points time: `wall` seconds (default) or the process's `cpu` seconds (`clock.rs`).
    #[serde(default)]
    clock: clock::Clock,
}

/// How the spread sweep places its positions ([`spread_light`], [`along_light`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
enum SpreadMode {
    #[default]
    Centroid,
    Along,
}

/// How a study's reference is computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
enum ReferenceKind {
    /// The deterministic form-factor solve (convex scenes, discrete walk).
    Solve,
    /// The mean of `reference_runs` high-sample reuse renders.
    Converged,
}

impl ReferenceKind {
    fn name(self) -> &'static str {
        match self {
            ReferenceKind::Solve => "solve",
            ReferenceKind::Converged => "converged",
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LongFile {
    from: [f32; 3],
    to: [f32; 3],
    frames: Vec<usize>,
    window: u32,
    /// More windows to compare (besides `window`), and `auto`.
    #[serde(default)]
    windows: Vec<u32>,
    paths: u64,
}

impl LongFile {
    /// `window` and `windows`, ascending, once each.
    fn windows(&self) -> Vec<u32> {
        let mut all: Vec<u32> = std::iter::once(self.window).chain(self.windows.iter().copied()).collect();
        all.sort_unstable();
        all.dedup();
        all
    }
}

fn default_ref_paths() -> u64 {
    20_000
}
fn default_ref_runs() -> u64 {
    4
}
fn default_factor() -> u64 {
    1
}
fn default_seeds() -> Vec<u64> {
    vec![1]
}
fn default_reference_method() -> Method {
    Method::Reuse
}
fn default_sampling_seeds() -> Vec<u64> {
    vec![1, 2, 3, 4]
}

/// One measured render.
#[derive(Clone, Debug, Serialize)]
pub struct Point {
    pub experiment: String,
    pub method: &'static str,
    pub window: Option<u32>,
    /// `qmc` or `mc` (`Sampling::name`).
    pub sampling: &'static str,
    /// Walks continued from each first hit, and whether `continuations = "auto"` chose them
    /// (only the sampling sweep's `default` renders; every other render uses 1, the paper's path).
    pub continuations: u32,
    pub auto_continuations: bool,
    /// With method `auto`: what it chose (`classical`, `full` or W).
    pub chosen: Option<String>,
    pub n: usize,
    pub spread: f64,
    pub paths: u64,
    pub seed: u64,
    pub trace_seconds: f64,
    pub rays_nearest: u64,
    pub rays_shadow: u64,
    pub mean_path_length: f64,
    /// Per frame: MSE of B over patches and channels, (W/m^2)^2, reference noise subtracted.
    pub mse: Vec<f64>,
}

struct Study {
    scene: Scene,
    light: Light,
    walk: WalkMode,
    sampling: Sampling,
    clock: clock::Clock,
    threads: usize,
    out: PathBuf,
    points: Vec<Point>,
    log: Vec<String>,
    /// The factored radiosity system (form factors do not depend on the light).
    solver: std::cell::OnceCell<reference::Solver>,
    classical_factor: u64,
    /// The form factors' largest row-sum error (the solve's stated accuracy).
    rows: std::cell::OnceCell<f64>,
}

/// A reference radiosity `[frame][patch][rgb]` and its own per-element variance (0 for solves).
struct Reference {
    b: Vec<f64>,
    variance: f64,
}

/// Why a study stopped.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Failure {
    /// The study file, its job or its scene is wrong (the message names the file and line or key).
    Input(String),
    /// Anything else: an output that cannot be written, a render that failed.
    Other(String),
}

impl std::fmt::Display for Failure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Failure::Input(message) | Failure::Other(message) => f.write_str(message),
        }
    }
}

impl From<relight_engine::InputError> for Failure {
    fn from(e: relight_engine::InputError) -> Failure {
        Failure::Input(e.to_string())
    }
}

fn err(path: &Path, m: impl std::fmt::Display) -> String {
    format!("{}: {m}", path.display())
}

/// Runs the study of `study_path`, writing its outputs into `out`.
pub fn run(study_path: &Path, out: &Path, threads: usize, quiet: bool) -> Result<(), Failure> {
    let (file, mut study) = load(study_path, out, threads)?;
    let bar = progress_bar(renders(&file), quiet);
    let say = |m: String| announce(bar.as_ref(), m);
    say(format!("reference ({})", file.reference.name()));
    let base = study.light.clone();
    let reference = study.reference(&file, &base)?;
    study.log.push(study.reference_note(&file, &reference));
    if file.clock == clock::Clock::Cpu {
        study.log.push("times: the process's CPU seconds (user + system, every thread), not wall seconds".into());
    }
    study.sweep(&file, &base, &reference, &say)?;
    study.sweep_n(&file, &base, &reference, &say)?;
    study.sweep_spread(&file, &base, &say)?;
    study.sweep_long(&file, &base, &say)?;
    study.sweep_sampling(&file, &base, &reference, &say)?;
    study.sweep_windows(&file, &base, &reference, &say)?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    study.write(&file)
}

/// Reads the study file, its job and scene, and creates the output folder.
fn load(study_path: &Path, out: &Path, threads: usize) -> Result<(StudyFile, Study), Failure> {
    let input = |m: String| Failure::Input(err(study_path, m));
    let text = relight_engine::obj::read_text(study_path)?;
    let file: StudyFile = toml::from_str(&text).map_err(|e| input(e.message().trim().to_string()))?;
    let job_path = study_path.parent().unwrap_or(Path::new(".")).join(&file.job);
    let bundle = Bundle::load(&job_path)?;
    let job = bundle.job()?;
    let scene = bundle.scene(&job)?;
    if job.sides != Sides::One {
        // The references (form-factor solve, converged runs compared patch by patch) and the
        // MSE are one value per patch; a per-side solve is not implemented.
        return Err(Failure::Input(err(
            &job_path,
            "sides = \"split\": studies compare one value per patch with their reference; use sides = \"one\" (the default)",
        )));
    }
    if file.reference == ReferenceKind::Solve && job.walk != WalkMode::Discrete {
        return Err(Failure::Input(err(
            &job_path,
            "reference = \"solve\" needs walk = \"discrete\" (the solve is the discrete walk's limit)",
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| Failure::Other(err(out, format!("cannot create: {e}"))))?;
    let study = Study {
        scene,
        light: job.light.clone(),
        walk: job.walk,
        sampling: job.sampling,
        clock: file.clock,
        threads,
        out: out.to_path_buf(),
        points: vec![],
        log: vec![],
        solver: Default::default(),
        classical_factor: file.classical_paths_factor.max(1),
        rows: Default::default(),
    };
    Ok((file, study))
}

/// Renders a study makes, for its progress bar.
fn renders(file: &StudyFile) -> usize {
    2 * file.paths.len() * file.seeds.len()
        + 2 * file.n_values.len()
        + 3 * file.spreads.len()
        + (3 + file.windows.len()) * file.seeds.len() * usize::from(!file.windows.is_empty())
        + file.long.as_ref().map_or(0, |l| (3 + l.windows().len()) * l.frames.len())
        + 2 * file.sampling_paths.len() * file.sampling_seeds.len()
}

fn progress_bar(renders: usize, quiet: bool) -> Option<indicatif::ProgressBar> {
    (!quiet).then(|| {
        let bar = indicatif::ProgressBar::new(renders as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} renders  {msg}  ETA {eta}",
            )
            .expect("valid template"),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
        bar
    })
}

/// Announces the next render and counts the previous one done.
fn announce(bar: Option<&indicatif::ProgressBar>, m: String) {
    if let Some(b) = bar {
        if !m.starts_with("reference") {
            b.inc(1);
        }
        b.set_message(m);
    }
}

/// One render of a study: which experiment, light, method and sample count.
#[derive(Clone, Copy)]
struct Case<'a> {
    experiment: &'static str,
    light: &'a Light,
    method: Method,
    window: Option<u32>,
    paths: u64,
    seed: u64,
    spread: f64,
}

/// Positions scaled about their centroid by `spread` (1 = as in the job).
fn spread_light(base: &Light, spread: f64) -> Light {
    let n = base.poses.len() as f32;
    let centre = base.poses.iter().map(|p| p.centre).sum::<glam::Vec3>() / n;
    Light::new(
        base.poses
            .iter()
            .map(|p| LightPose::new(centre + (p.centre - centre) * spread as f32, p.u, p.v, p.power))
            .collect(),
    )
}

/// `base`'s positions as a walk (a polyline through them, in order): `n` positions evenly by
/// length along its first `share` (at most all of it), with the first pose's shape and power.
fn along_light(base: &Light, share: f64) -> Light {
    let centres: Vec<glam::Vec3> = base.poses.iter().map(|p| p.centre).collect();
    let lengths: Vec<f32> = centres.windows(2).map(|w| w[0].distance(w[1])).collect();
    let total = lengths.iter().sum::<f32>() * share.clamp(0.0, 1.0) as f32;
    let n = centres.len();
    let at = |mut s: f32| -> glam::Vec3 {
        for (k, &d) in lengths.iter().enumerate() {
            if s <= d || k + 1 == lengths.len() {
                return centres[k].lerp(centres[k + 1], if d > 0.0 { (s / d).min(1.0) } else { 0.0 });
            }
            s -= d;
        }
        centres[0]
    };
    let pose = &base.poses[0];
    Light::new(
        (0..n)
            .map(|k| {
                let s = if n == 1 { 0.0 } else { total * k as f32 / (n - 1) as f32 };
                LightPose::new(at(s), pose.u, pose.v, pose.power)
            })
            .collect(),
    )
}

/// `n` positions evenly from `from` to `to`, with the first pose's shape and power.
fn line_light(pose: &LightPose, from: [f32; 3], to: [f32; 3], n: usize) -> Light {
    let (a, b) = (glam::Vec3::from(from), glam::Vec3::from(to));
    Light::new(
        (0..n)
            .map(|k| {
                LightPose::new(
                    a.lerp(b, if n == 1 { 0.0 } else { k as f32 / (n - 1) as f32 }),
                    pose.u,
                    pose.v,
                    pose.power,
                )
            })
            .collect(),
    )
}

impl Study {
    fn renderer(&self, light: &Light, method: Method, window: Option<u32>, paths: u64, seed: u64) -> Renderer {
        self.renderer_with(light, method, window, (self.sampling, Continuations::Walks(1)), paths, seed)
    }

    /// A renderer of `method` and `window` with `sampling` and `continuations` (`auto`: chosen by
    /// its pilot, which runs here).
    fn renderer_with(
        &self,
        light: &Light,
        method: Method,
        window: Option<u32>,
        (sampling, continuations): (Sampling, Continuations),
        paths: u64,
        seed: u64,
    ) -> Renderer {
        let settings = Settings {
            method,
            paths,
            seed,
            walk: self.walk,
            sampling,
            window,
            auto_window: false,
            sides: Sides::One,
            continuations: continuations.walks().unwrap_or(1),
            auto_continuations: continuations.walks().is_none(),
        };
        Renderer::new(self.scene.clone(), light.clone(), settings)
    }

    fn trace(&self, r: &Renderer) -> Result<(relight_engine::Partial, f64), Failure> {
        relight_engine::render::trace_all(r, self.threads, r.total_paths().max(1), &relight_engine::Progress::default())
            .map_err(Failure::Other)
    }

    fn radiosity64(r: &Renderer, partial: &relight_engine::Partial) -> Vec<f64> {
        let patches = r.patches();
        r.irradiance(partial)
            .iter()
            .enumerate()
            .map(|(i, h)| h * r.scene.patches[(i / 3) % patches].reflectance[i % 3] as f64)
            .collect()
    }

    fn reference(&self, file: &StudyFile, light: &Light) -> Result<Reference, Failure> {
        match file.reference {
            ReferenceKind::Solve => Ok(self.solve_reference(light)),
            ReferenceKind::Converged => {
                let runs = file.reference_runs.max(2);
                let mut estimates = Vec::new();
                for run in 0..runs {
                    let r = self.renderer(light, file.reference_method, None, file.reference_paths, 1_000_000 + run);
                    let (partial, _) = self.trace(&r)?;
                    estimates.push(Self::radiosity64(&r, &partial));
                }
                let k = runs as f64;
                let len = estimates[0].len();
                let mut mean = vec![0.0; len];
                let mut variance = 0.0;
                for i in 0..len {
                    let m = estimates.iter().map(|e| e[i]).sum::<f64>() / k;
                    variance += estimates.iter().map(|e| (e[i] - m).powi(2)).sum::<f64>() / (k - 1.0) / k;
                    mean[i] = m;
                }
                Ok(Reference { b: mean, variance: variance / len as f64 })
            }
        }
    }

    /// The report's line on how the reference was made and how accurate it is.
    fn reference_note(&self, file: &StudyFile, reference: &Reference) -> String {
        match self.rows.get() {
            Some(rows) => format!(
                "reference: deterministic form-factor solve; quadrature accuracy: form-factor rows sum to 1 within {rows:.1e} (closed room)"
            ),
            None => format!(
                "reference: mean of {} {} renders of N = {} per position; RMS of its own error {:.3e} W/m^2 (subtracted from every MSE)",
                file.reference_runs.max(2),
                file.reference_method.name(),
                file.reference_paths,
                reference.variance.sqrt()
            ),
        }
    }

    /// Renders `case` and keeps its measured point.
    fn record(&mut self, case: Case, reference: &Reference) -> Result<(), Failure> {
        let point = self.measure(case, reference)?;
        self.points.push(point);
        Ok(())
    }

    /// Charts 1 and 2: both methods over the file's N and seeds.
    fn sweep(
        &mut self,
        file: &StudyFile,
        base: &Light,
        reference: &Reference,
        say: &dyn Fn(String),
    ) -> Result<(), Failure> {
        for &paths in &file.paths {
            for &seed in &file.seeds {
                for method in [Method::Classical, Method::Reuse] {
                    let paths = if method == Method::Classical { paths * self.classical_factor } else { paths };
                    say(format!("sweep: {} N={paths} seed={seed}", method.name()));
                    let case =
                        Case { experiment: "sweep", light: base, method, window: None, paths, seed, spread: 0.0 };
                    self.record(case, reference)?;
                }
            }
        }
        Ok(())
    }

    /// The middle of the file's N, for the sweeps over n, spread and long animations.
    fn middle_paths(file: &StudyFile) -> u64 {
        *file.paths.get(file.paths.len() / 2).unwrap_or(&1000)
    }

    /// Chart 3: the first n positions of the job, for each n of the file.
    fn sweep_n(
        &mut self,
        file: &StudyFile,
        base: &Light,
        reference: &Reference,
        say: &dyn Fn(String),
    ) -> Result<(), Failure> {
        let paths = Self::middle_paths(file);
        for &n in &file.n_values {
            let n = n.min(base.poses.len()).max(1);
            let light = base.first(n);
            let sub =
                Reference { b: reference.b[..n * self.scene.patches.len() * 3].to_vec(), variance: reference.variance };
            for method in [Method::Classical, Method::Reuse] {
                say(format!("n = {n}: {}", method.name()));
                let case = Case { experiment: "n", light: &light, method, window: None, paths, seed: 1, spread: 0.0 };
                self.record(case, &sub)?;
            }
        }
        Ok(())
    }

    /// Chart 4: the positions spread about their centre, or along their walk (a reference per
    /// set of positions: solved, or converged renders of their own).
    fn sweep_spread(&mut self, file: &StudyFile, base: &Light, say: &dyn Fn(String)) -> Result<(), Failure> {
        let paths = Self::middle_paths(file);
        for &spread in &file.spreads {
            let light = match file.spread_mode {
                SpreadMode::Centroid => spread_light(base, spread),
                SpreadMode::Along => along_light(base, spread),
            };
            say(format!("spread x{spread}: reference"));
            let r = self.reference(file, &light)?;
            for method in [Method::Classical, Method::Reuse] {
                say(format!("spread x{spread}: {}", method.name()));
                let case = Case { experiment: "spread", light: &light, method, window: None, paths, seed: 1, spread };
                self.record(case, &r)?;
            }
            let case = Case {
                experiment: "spread",
                light: &light,
                method: Method::Reuse,
                window: None,
                paths,
                seed: 1,
                spread,
            };
            self.record_auto(case, &r, &format!("spread x{spread}"), say)?;
        }
        Ok(())
    }

    /// Chart 5: long animations along a line, classical, full reuse, each window and `auto`
    /// (solve only).
    fn sweep_long(&mut self, file: &StudyFile, base: &Light, say: &dyn Fn(String)) -> Result<(), Failure> {
        let Some(long) = &file.long else { return Ok(()) };
        if file.reference != ReferenceKind::Solve {
            self.log.push("long-animation sweep skipped: it needs reference = \"solve\"".into());
            return Ok(());
        }
        for &n in &long.frames {
            let light = line_light(&base.poses[0], long.from, long.to, n);
            let r = self.solve_reference(&light);
            let case = Case {
                experiment: "long",
                light: &light,
                method: Method::Reuse,
                window: None,
                paths: long.paths,
                seed: 1,
                spread: 0.0,
            };
            self.compare_windows(case, &long.windows(), &r, &format!("long n = {n}"), say)?;
        }
        Ok(())
    }

    /// Chart 7: on the job's light, per seed, classical, full reuse, each window and `auto`, at
    /// the middle N (equal time from `MSE x T`).
    fn sweep_windows(
        &mut self,
        file: &StudyFile,
        base: &Light,
        reference: &Reference,
        say: &dyn Fn(String),
    ) -> Result<(), Failure> {
        if file.windows.is_empty() {
            return Ok(());
        }
        let paths = Self::middle_paths(file);
        for &seed in &file.seeds {
            let case = Case {
                experiment: "windows",
                light: base,
                method: Method::Reuse,
                window: None,
                paths,
                seed,
                spread: 0.0,
            };
            self.compare_windows(case, &file.windows, reference, &format!("windows seed {seed}"), say)?;
        }
        Ok(())
    }

    /// `case` rendered classical, with full reuse and with each of `windows`, then with `auto`
    /// (charts 5 and 7; `case`'s method and window are set here).
    fn compare_windows(
        &mut self,
        case: Case,
        windows: &[u32],
        reference: &Reference,
        label: &str,
        say: &dyn Fn(String),
    ) -> Result<(), Failure> {
        let windows = windows.iter().map(|&w| (Method::Reuse, Some(w)));
        for (method, window) in [(Method::Classical, None), (Method::Reuse, None)].into_iter().chain(windows) {
            say(format!("{label}: {} {window:?}", method.name()));
            self.record(Case { method, window, ..case }, reference)?;
        }
        self.record_auto(case, reference, label, say)
    }

    /// `case` rendered with `reuse_window = "auto"` (its method and window are auto's), recorded.
    fn record_auto(
        &mut self,
        case: Case,
        reference: &Reference,
        label: &str,
        say: &dyn Fn(String),
    ) -> Result<(), Failure> {
        say(format!("{label}: auto"));
        let point = self.measure_auto(case.experiment, case.light, case.paths, case.seed, case.spread, reference)?;
        self.points.push(point);
        Ok(())
    }

    /// Chart 6 (`sampling.rs`): reuse in each of [`SAMPLING_VARIANTS`] over the file's
    /// `sampling_paths` and `sampling_seeds`.
    fn sweep_sampling(
        &mut self,
        file: &StudyFile,
        base: &Light,
        reference: &Reference,
        say: &dyn Fn(String),
    ) -> Result<(), Failure> {
        for &paths in &file.sampling_paths {
            for &seed in &file.sampling_seeds {
                for variant in SAMPLING_VARIANTS {
                    say(format!("sampling: {} N={paths} seed={seed}", sampling::label(variant)));
                    let watch = self.clock.start();
                    let r = self.renderer_with(base, Method::Reuse, None, variant, paths, seed);
                    let prepare_seconds = watch.seconds();
                    let mut point = self.measured("sampling", r, 0.0, reference)?;
                    if variant.1 == Continuations::Auto {
                        // As with `reuse_window = "auto"`: the pilot's time counts.
                        point.trace_seconds += (prepare_seconds - self.bvh_seconds(base)).max(0.0);
                    }
                    self.points.push(point);
                }
            }
        }
        Ok(())
    }

    fn solve_reference(&self, light: &Light) -> Reference {
        let solver = self.solver.get_or_init(|| {
            let ff = reference::form_factors(&self.scene);
            self.rows.set(ff.row_sum_error()).ok();
            reference::Solver::new(&self.scene, &ff)
        });
        let mut b = Vec::with_capacity(light.poses.len() * self.scene.patches.len() * 3);
        // In the scene's own coordinates, as a renderer takes it (`Scene::origin`).
        for pose in &light.relative_to(self.scene.origin).poses {
            let h = solver.solve(&reference::direct_irradiance(&self.scene, pose));
            for (patch, hh) in self.scene.patches.iter().zip(h) {
                for c in 0..3 {
                    b.push(hh[c] * patch.reflectance[c] as f64);
                }
            }
        }
        Reference { b, variance: 0.0 }
    }

    fn measure(&self, case: Case, reference: &Reference) -> Result<Point, Failure> {
        let Case { experiment, light, method, window, paths, seed, spread } = case;
        let r = self.renderer(light, method, window, paths, seed);
        self.measured(experiment, r, spread, reference)
    }

    /// A render with `reuse_window = "auto"`: its point's method is `auto`, its window what auto
    /// chose (classical: none), `chosen` its name. The pilot's time counts.
    fn measure_auto(
        &self,
        experiment: &str,
        light: &Light,
        paths: u64,
        seed: u64,
        spread: f64,
        reference: &Reference,
    ) -> Result<Point, Failure> {
        let settings = Settings {
            method: Method::Reuse,
            paths,
            seed,
            walk: self.walk,
            sampling: self.sampling,
            window: None,
            auto_window: true,
            sides: Sides::One,
            continuations: 1,
            auto_continuations: false,
        };
        let watch = self.clock.start();
        let r = Renderer::new(self.scene.clone(), light.clone(), settings);
        let pilot_seconds = watch.seconds();
        let chosen = r.window_choice.as_ref().map(|c| c.chosen.name());
        let mut p = self.measured(experiment, r, spread, reference)?;
        (p.method, p.window, p.chosen) = ("auto", None, chosen);
        p.trace_seconds += (pilot_seconds - self.bvh_seconds(light)).max(0.0);
        Ok(p)
    }

    /// Seconds to prepare a renderer of `light` without a pilot (what [`Study::measure_auto`]
    /// takes off its preparation time to leave the pilot's).
    fn bvh_seconds(&self, light: &Light) -> f64 {
        let watch = self.clock.start();
        drop(self.renderer(light, Method::Reuse, None, 1, 1));
        watch.seconds()
    }

    /// Traces `r` and measures its time and per-frame MSE against `reference`.
    fn measured(&self, experiment: &str, r: Renderer, spread: f64, reference: &Reference) -> Result<Point, Failure> {
        let (method, window, paths, seed) = (r.settings.method, r.settings.window, r.settings.paths, r.settings.seed);
        let watch = self.clock.start();
        let (partial, _) = self.trace(&r)?;
        let trace_seconds = watch.seconds();
        let b = Self::radiosity64(&r, &partial);
        let per_frame = r.patches() * 3;
        let mse = (0..r.frames())
            .map(|k| {
                let range = k * per_frame..(k + 1) * per_frame;
                let sum: f64 = b[range.clone()].iter().zip(&reference.b[range]).map(|(x, y)| (x - y).powi(2)).sum();
                (sum / per_frame as f64 - reference.variance).max(0.0)
            })
            .collect();
        let stats = partial.stats;
        Ok(Point {
            experiment: experiment.into(),
            method: method.name(),
            window,
            sampling: r.settings.sampling.name(),
            continuations: r.settings.continuations,
            auto_continuations: r.continuations_choice.is_some(),
            chosen: None,
            n: r.frames(),
            spread,
            paths,
            seed,
            trace_seconds,
            rays_nearest: stats.rays_nearest,
            rays_shadow: stats.rays_shadow,
            mean_path_length: r.mean_walk_length(&stats),
            mse,
        })
    }

    /// Median over matched (same N, seed) pairs of `(MSE_c T_c) / (MSE_r T_r)` for frame `k`, of
    /// the points of `variant`: `("reuse", window)`, or `("auto", None)` for `reuse_window = "auto"`.
    fn speedup(
        &self,
        experiment: &str,
        select: impl Fn(&Point) -> bool,
        k: usize,
        (label, reuse_window): (&str, Option<u32>),
    ) -> Option<f64> {
        let of = |method: &str, window: Option<u32>| -> Vec<&Point> {
            self.points
                .iter()
                .filter(|p| p.experiment == experiment && p.method == method && p.window == window && select(p))
                .collect()
        };
        let (classical, reuse) = (of("classical", None), of(label, reuse_window));
        let mut ratios: Vec<f64> = reuse
            .iter()
            .filter_map(|r| {
                let factor = if experiment == "sweep" { self.classical_factor } else { 1 };
                let c = classical.iter().find(|c| c.paths == r.paths * factor && c.seed == r.seed && c.n == r.n)?;
                let (mc, mr) = (*c.mse.get(k)?, *r.mse.get(k)?);
                (mr > 0.0).then(|| (mc * c.trace_seconds) / (mr * r.trace_seconds))
            })
            .collect();
        ratios.sort_by(f64::total_cmp);
        ratios.get(ratios.len() / 2).copied()
    }

    fn mean_speedup(
        &self,
        experiment: &str,
        select: impl Fn(&Point) -> bool + Copy,
        n: usize,
        variant: (&str, Option<u32>),
    ) -> Option<f64> {
        let values: Vec<f64> = (0..n).filter_map(|k| self.speedup(experiment, select, k, variant)).collect();
        (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
    }
}
