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
//! full reuse vs classical on long animations. Equal-error speed-up of reuse over classical for
//! frame k: `(MSE_c T_c) / (MSE_r T_r)` from renders of the same N (MSE x T does not depend on N).
//!
//! - [`charts`]: the SVG/PNG charts (plotters and its font live only in this crate).
//! - [`bench`]: `relight bench`, ray throughput with fixed rays and the walks' own rays.

pub mod bench;
pub mod charts;
mod sampling;

use crate::charts::{write_chart, Chart, Series};
use relight_engine::light::{Light, LightPose};
use relight_engine::scene::Scene;
use relight_engine::{reference, Bundle, Method, Renderer, Sampling, Settings, Sides, WalkMode};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    job: String,
    reference: String,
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

fn err(path: &Path, m: impl std::fmt::Display) -> String {
    format!("{}: {m}", path.display())
}

pub fn run(study_path: &Path, out: &Path, threads: usize, quiet: bool) -> Result<(), String> {
    let text = relight_engine::obj::read_text(study_path).map_err(|e| e.to_string())?;
    let file: StudyFile = toml::from_str(&text).map_err(|e| err(study_path, e.message().trim()))?;
    let job_path = study_path.parent().unwrap_or(Path::new(".")).join(&file.job);
    let bundle = Bundle::load(&job_path).map_err(|e| e.to_string())?;
    let job = bundle.job().map_err(|e| e.to_string())?;
    let scene = bundle.scene(&job).map_err(|e| e.to_string())?;
    std::fs::create_dir_all(out).map_err(|e| err(out, format!("cannot create: {e}")))?;
    if job.sides != Sides::One {
        // The references (form-factor solve, converged runs compared patch by patch) and the
        // MSE are one value per patch; a per-side solve is not implemented.
        return Err(err(
            &job_path,
            "sides = \"split\": studies compare one value per patch with their reference; use sides = \"one\" (the default)",
        ));
    }
    if file.reference == "solve" && job.walk != WalkMode::Discrete {
        return Err(err(
            &job_path,
            "reference = \"solve\" needs walk = \"discrete\" (the solve is the discrete walk's limit)",
        ));
    }
    let mut study = Study {
        scene,
        light: job.light.clone(),
        walk: job.walk,
        sampling: job.sampling,
        threads,
        out: out.to_path_buf(),
        points: vec![],
        log: vec![],
        solver: Default::default(),
        classical_factor: file.classical_paths_factor.max(1),
        rows: Default::default(),
    };
    let renders = 2 * file.paths.len() * file.seeds.len()
        + 2 * file.n_values.len()
        + 3 * file.spreads.len()
        + file.long.as_ref().map_or(0, |l| (3 + l.windows().len()) * l.frames.len())
        + 2 * file.sampling_paths.len() * file.sampling_seeds.len();
    let bar = (!quiet).then(|| {
        let bar = indicatif::ProgressBar::new(renders as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} renders  {msg}  ETA {eta}",
            )
            .expect("valid template"),
        );
        bar.enable_steady_tick(std::time::Duration::from_millis(200));
        bar
    });
    // Announces the next render and counts the previous one done.
    let say = |bar: &Option<indicatif::ProgressBar>, m: String| {
        if let Some(b) = bar {
            if !m.starts_with("reference") {
                b.inc(1);
            }
            b.set_message(m);
        }
    };
    say(&bar, format!("reference ({})", file.reference));
    let base = study.light.clone();
    let reference = study.reference(&file, &base)?;
    study.log.push(match study.rows.get() {
        Some(rows) => format!(
            "reference: deterministic form-factor solve; quadrature accuracy: form-factor rows sum to 1 within {rows:.1e} (closed room)"
        ),
        None => format!(
            "reference: mean of {} reuse renders of N = {} per position; RMS of its own error {:.3e} W/m^2 (subtracted from every MSE)",
            file.reference_runs.max(2),
            file.reference_paths,
            reference.variance.sqrt()
        ),
    });
    // 1 and 2: the sweep over N.
    for &paths in &file.paths {
        for &seed in &file.seeds {
            for method in [Method::Classical, Method::Reuse] {
                let n_paths = if method == Method::Classical { paths * study.classical_factor } else { paths };
                say(&bar, format!("sweep: {} N={n_paths} seed={seed}", method.name()));
                let p = study.measure("sweep", &base, method, None, n_paths, seed, 0.0, &reference)?;
                study.points.push(p);
            }
        }
    }
    // 3: n.
    let middle = *file.paths.get(file.paths.len() / 2).unwrap_or(&1000);
    for &n in &file.n_values {
        let n = n.min(base.poses.len()).max(1);
        let light = base.first(n);
        let sub =
            Reference { b: reference.b[..n * study.scene.patches.len() * 3].to_vec(), variance: reference.variance };
        for method in [Method::Classical, Method::Reuse] {
            say(&bar, format!("n = {n}: {}", method.name()));
            let p = study.measure("n", &light, method, None, middle, 1, 0.0, &sub)?;
            study.points.push(p);
        }
    }
    // 4: spread (needs a reference per set of positions: solve only).
    if !file.spreads.is_empty() && file.reference != "solve" {
        study
            .log
            .push("spread sweep skipped: it needs reference = \"solve\" (one reference per set of positions)".into());
    } else {
        for &spread in &file.spreads {
            let light = spread_light(&base, spread);
            let r = study.solve_reference(&light);
            for method in [Method::Classical, Method::Reuse] {
                say(&bar, format!("spread x{spread}: {}", method.name()));
                let p = study.measure("spread", &light, method, None, middle, 1, spread, &r)?;
                study.points.push(p);
            }
            say(&bar, format!("spread x{spread}: auto"));
            let p = study.measure_auto("spread", &light, middle, spread, &r)?;
            study.points.push(p);
        }
    }
    // 5: long animations.
    if let Some(long) = &file.long {
        if file.reference != "solve" {
            study.log.push("long-animation sweep skipped: it needs reference = \"solve\"".into());
        } else {
            for &n in &long.frames {
                let light = line_light(&base.poses[0], long.from, long.to, n);
                let r = study.solve_reference(&light);
                let windows = long.windows().into_iter().map(|w| (Method::Reuse, Some(w)));
                for (method, window) in [(Method::Classical, None), (Method::Reuse, None)].into_iter().chain(windows) {
                    say(&bar, format!("long n = {n}: {} {window:?}", method.name()));
                    let p = study.measure("long", &light, method, window, long.paths, 1, 0.0, &r)?;
                    study.points.push(p);
                }
                say(&bar, format!("long n = {n}: auto"));
                let p = study.measure_auto("long", &light, long.paths, 0.0, &r)?;
                study.points.push(p);
            }
        }
    }
    // 6: sampling.
    for &paths in &file.sampling_paths {
        for &seed in &file.sampling_seeds {
            for sampling in [Sampling::Qmc, Sampling::Mc] {
                say(&bar, format!("sampling: {} N={paths} seed={seed}", sampling.name()));
                let p =
                    study.measure_with("sampling", &base, Method::Reuse, None, sampling, paths, seed, &reference)?;
                study.points.push(p);
            }
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    study.write(&file)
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
        self.renderer_with(light, method, window, self.sampling, paths, seed)
    }

    fn renderer_with(
        &self,
        light: &Light,
        method: Method,
        window: Option<u32>,
        sampling: Sampling,
        paths: u64,
        seed: u64,
    ) -> Renderer {
        let settings =
            Settings { method, paths, seed, walk: self.walk, sampling, window, auto_window: false, sides: Sides::One };
        Renderer::new(self.scene.clone(), light.clone(), settings)
    }

    fn trace(&self, r: &Renderer) -> Result<(relight_engine::Partial, f64), String> {
        relight_engine::render::trace_all(r, self.threads, r.total_paths().max(1), &relight_engine::Progress::default())
    }

    fn radiosity64(r: &Renderer, partial: &relight_engine::Partial) -> Vec<f64> {
        let patches = r.patches();
        r.irradiance(partial)
            .iter()
            .enumerate()
            .map(|(i, h)| h * r.scene.patches[(i / 3) % patches].reflectance[i % 3] as f64)
            .collect()
    }

    fn reference(&self, file: &StudyFile, light: &Light) -> Result<Reference, String> {
        match file.reference.as_str() {
            "solve" => Ok(self.solve_reference(light)),
            "converged" => {
                let runs = file.reference_runs.max(2);
                let mut estimates = Vec::new();
                for run in 0..runs {
                    let r = self.renderer(light, Method::Reuse, None, file.reference_paths, 1_000_000 + run);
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
            other => Err(format!("reference = \"{other}\": use \"solve\" or \"converged\"")),
        }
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

    #[allow(clippy::too_many_arguments)]
    fn measure(
        &self,
        experiment: &str,
        light: &Light,
        method: Method,
        window: Option<u32>,
        paths: u64,
        seed: u64,
        spread: f64,
        reference: &Reference,
    ) -> Result<Point, String> {
        let r = self.renderer(light, method, window, paths, seed);
        self.measured(experiment, r, spread, reference)
    }

    /// [`Study::measure`] with a sampling other than the job's.
    #[allow(clippy::too_many_arguments)]
    fn measure_with(
        &self,
        experiment: &str,
        light: &Light,
        method: Method,
        window: Option<u32>,
        sampling: Sampling,
        paths: u64,
        seed: u64,
        reference: &Reference,
    ) -> Result<Point, String> {
        let r = self.renderer_with(light, method, window, sampling, paths, seed);
        self.measured(experiment, r, 0.0, reference)
    }

    /// A render with `reuse_window = "auto"` (seed 1): its point's method is `auto`, its window
    /// what auto chose (classical: none), `chosen` its name. The pilot's time counts.
    fn measure_auto(
        &self,
        experiment: &str,
        light: &Light,
        paths: u64,
        spread: f64,
        reference: &Reference,
    ) -> Result<Point, String> {
        let settings = Settings {
            method: Method::Reuse,
            paths,
            seed: 1,
            walk: self.walk,
            sampling: self.sampling,
            window: None,
            auto_window: true,
            sides: Sides::One,
        };
        let start = Instant::now();
        let r = Renderer::new(self.scene.clone(), light.clone(), settings);
        let pilot_seconds = start.elapsed().as_secs_f64();
        let chosen = r.window_choice.as_ref().map(|c| c.chosen.name());
        let mut p = self.measured(experiment, r, spread, reference)?;
        (p.method, p.window, p.chosen) = ("auto", None, chosen);
        p.trace_seconds += (pilot_seconds - self.bvh_seconds(light)).max(0.0);
        Ok(p)
    }

    /// Seconds to prepare a renderer of `light` without a pilot (what [`Study::measure_auto`]
    /// takes off its preparation time to leave the pilot's).
    fn bvh_seconds(&self, light: &Light) -> f64 {
        let start = Instant::now();
        drop(self.renderer(light, Method::Reuse, None, 1, 1));
        start.elapsed().as_secs_f64()
    }

    /// Traces `r` and measures its time and per-frame MSE against `reference`.
    fn measured(&self, experiment: &str, r: Renderer, spread: f64, reference: &Reference) -> Result<Point, String> {
        let (method, window, paths, seed) = (r.settings.method, r.settings.window, r.settings.paths, r.settings.seed);
        let start = Instant::now();
        let (partial, _) = self.trace(&r)?;
        let trace_seconds = start.elapsed().as_secs_f64();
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
            chosen: None,
            n: r.frames(),
            spread,
            paths,
            seed,
            trace_seconds,
            rays_nearest: stats.rays_nearest,
            rays_shadow: stats.rays_shadow,
            mean_path_length: stats.hits as f64 / stats.paths.max(1) as f64,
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

    /// Chart 5 and its lines: per n, the speed-up over classical of full reuse, each window and
    /// `auto` (with what it chose), and auto against the best of classical and the fixed choices.
    fn report_long(
        &self,
        long: &LongFile,
        summary: &mut serde_json::Map<String, serde_json::Value>,
        report: &mut Vec<String>,
    ) -> Result<(), String> {
        let series_for = |variant: (&str, Option<u32>), label: String| Series {
            label,
            points: long
                .frames
                .iter()
                .filter_map(|&nn| self.mean_speedup("long", |p| p.n == nn, nn, variant).map(|s| (nn as f64, s)))
                .collect(),
            dashed: false,
        };
        let mut fixed = vec![series_for(("reuse", None), "full reuse".into())];
        fixed.extend(long.windows().into_iter().map(|w| series_for(("reuse", Some(w)), format!("W = {w}"))));
        let auto = series_for(("auto", None), "auto".into());
        for series in &fixed {
            report.push(format!(
                "- Long animations, speed-up over classical, {}: {}",
                series.label,
                table(&series.points)
            ));
        }
        summary.insert("long_full".into(), serde_json::json!(fixed[0].points));
        summary.insert(
            "long_windows".into(),
            serde_json::json!(fixed[1..].iter().map(|s| (s.label.clone(), s.points.clone())).collect::<Vec<_>>()),
        );
        summary.insert("long_auto".into(), serde_json::json!(auto.points));
        let mut against_best = vec![];
        for &(nn, gain) in &auto.points {
            let best =
                fixed.iter().filter_map(|s| s.points.iter().find(|p| p.0 == nn)).map(|p| p.1).fold(1.0, f64::max);
            let chosen =
                self.points.iter().find(|p| p.experiment == "long" && p.method == "auto" && p.n == nn as usize);
            let chosen = chosen.and_then(|p| p.chosen.clone()).unwrap_or_default();
            against_best.push((nn, gain / best));
            report.push(format!(
                "- Long animation n = {nn}: auto chose **{chosen}**, speed-up {gain:.2}; best of classical, full and the windows {best:.2}; auto / best **{:.2}**",
                gain / best
            ));
        }
        summary.insert("long_auto_over_best".into(), serde_json::json!(against_best));
        let classical = Series {
            label: "classical".into(),
            points: long.frames.iter().map(|&nn| (nn as f64, 1.0)).collect(),
            dashed: true,
        };
        let mut series = fixed;
        series.push(Series { label: "auto".into(), points: auto.points, dashed: false });
        series.push(classical);
        report.push("![](fig5_windowed.png)".into());
        write_chart(
            &Chart {
                title: "Long animations: windows, full reuse and auto vs classical".into(),
                x_label: "n (frames)".into(),
                y_label: "speed-up over classical".into(),
                log_x: true,
                log_y: true,
                series,
                markers: vec![],
            },
            &self.out.join("fig5_windowed"),
        )
    }

    fn write(&self, file: &StudyFile) -> Result<(), String> {
        let out = &self.out;
        let json = serde_json::to_string_pretty(&self.points).expect("points serialise");
        std::fs::write(out.join("points.json"), json).map_err(|e| err(out, e))?;
        let mut csv = String::from(
            "experiment,method,window,n,spread,paths,seed,frame,mse,trace_seconds,rays_nearest,rays_shadow,sampling\n",
        );
        for p in &self.points {
            for (k, m) in p.mse.iter().enumerate() {
                csv.push_str(&format!(
                    "{},{},{},{},{},{},{},{},{:e},{},{},{},{}\n",
                    p.experiment,
                    p.method,
                    p.window.map_or(String::new(), |w| w.to_string()),
                    p.n,
                    p.spread,
                    p.paths,
                    p.seed,
                    k + 1,
                    m,
                    p.trace_seconds,
                    p.rays_nearest,
                    p.rays_shadow,
                    p.sampling
                ));
            }
        }
        std::fs::write(out.join("points.csv"), csv).map_err(|e| err(out, e))?;
        let n = self.light.poses.len();
        let l = self.points.iter().find(|p| p.method == "classical").map_or(1.0, |p| p.mean_path_length);
        let mut summary = serde_json::Map::new();
        let mut report = vec!["## Measured".to_string(), String::new()];
        // Chart 1: time vs MSE for chosen frames.
        for &frame in &file.frames {
            let k = frame.saturating_sub(1).min(n - 1);
            let series = ["classical", "reuse"]
                .iter()
                .map(|m| Series {
                    label: m.to_string(),
                    points: sorted(
                        self.points
                            .iter()
                            .filter(|p| p.experiment == "sweep" && p.method == *m)
                            .map(|p| (p.trace_seconds, p.mse[k]))
                            .collect(),
                    ),
                    dashed: false,
                })
                .collect();
            let name = format!("fig1_time_vs_mse_frame{:02}", k + 1);
            write_chart(
                &Chart {
                    title: format!("Time vs MSE, frame {} of {n}", k + 1),
                    x_label: "trace seconds".into(),
                    y_label: "MSE of B (W/m^2)^2".into(),
                    log_x: true,
                    log_y: true,
                    series,
                    markers: vec![],
                },
                &out.join(&name),
            )?;
            let s = self.speedup("sweep", |_| true, k, ("reuse", None));
            summary.insert(format!("speedup_frame_{}", k + 1), serde_json::json!(s));
            report.push(format!(
                "- Frame {} of {n}: equal-error speed-up of reuse over classical **{}**. ![]({name}.png)",
                k + 1,
                fmt(s)
            ));
        }
        // Chart 2: MSE per frame at equal time (scale each method's MSE to 1 s of tracing).
        let per_frame = |m: &str| -> Vec<(f64, f64)> {
            let pts: Vec<&Point> = self.points.iter().filter(|p| p.experiment == "sweep" && p.method == m).collect();
            (0..n)
                .map(|k| {
                    let v: Vec<f64> = pts.iter().map(|p| p.mse[k] * p.trace_seconds).collect();
                    ((k + 1) as f64, v.iter().sum::<f64>() / v.len().max(1) as f64)
                })
                .collect()
        };
        write_chart(
            &Chart {
                title: "MSE per frame at equal time (1 s of tracing)".into(),
                x_label: "frame".into(),
                y_label: "MSE x trace seconds".into(),
                log_x: false,
                log_y: true,
                series: vec![
                    Series { label: "classical".into(), points: per_frame("classical"), dashed: false },
                    Series { label: "reuse".into(), points: per_frame("reuse"), dashed: false },
                ],
                markers: vec![],
            },
            &out.join("fig2_mse_per_frame"),
        )?;
        let all = self.mean_speedup("sweep", |_| true, n, ("reuse", None));
        let middle = self.speedup("sweep", |_| true, n / 2, ("reuse", None));
        let ends = [
            self.speedup("sweep", |_| true, 0, ("reuse", None)),
            self.speedup("sweep", |_| true, n - 1, ("reuse", None)),
        ];
        let expected = l * n as f64 / (l + n as f64 - 1.0);
        summary.insert("mean_path_length".into(), serde_json::json!(l));
        summary.insert("expected_speedup_eq8".into(), serde_json::json!(expected));
        summary.insert("speedup_mean_over_frames".into(), serde_json::json!(all));
        summary.insert("speedup_middle_frame".into(), serde_json::json!(middle));
        summary.insert("speedup_end_frames".into(), serde_json::json!(ends));
        report.push(format!(
            "- n = {n}, measured l = {l:.2}: expected speed-up (8) `l n / (l + n - 1)` = **{expected:.2}**; measured equal-error speed-up, mean over frames **{}**, middle frame ({}) **{}**, end frames (1, {n}) **{}** / **{}**. ![](fig2_mse_per_frame.png)",
            fmt(all), n / 2 + 1, fmt(middle), fmt(ends[0]), fmt(ends[1])
        ));
        // Chart 3: speed-up vs n.
        if !file.n_values.is_empty() {
            let measured: Vec<(f64, f64)> = file
                .n_values
                .iter()
                .filter_map(|&nn| {
                    let nn = nn.min(n).max(1);
                    self.mean_speedup("n", |p| p.n == nn, nn, ("reuse", None)).map(|s| (nn as f64, s))
                })
                .collect();
            let theory: Vec<(f64, f64)> =
                file.n_values.iter().map(|&nn| (nn as f64, l * nn as f64 / (l + nn as f64 - 1.0))).collect();
            summary.insert("speedup_vs_n".into(), serde_json::json!(measured));
            write_chart(
                &Chart {
                    title: "Equal-error speed-up vs number of positions".into(),
                    x_label: "n (positions)".into(),
                    y_label: "speed-up over classical".into(),
                    log_x: true,
                    log_y: false,
                    series: vec![
                        Series { label: "measured".into(), points: measured.clone(), dashed: false },
                        Series { label: "(8): l n / (l + n - 1)".into(), points: theory, dashed: true },
                    ],
                    markers: vec![],
                },
                &out.join("fig3_speedup_vs_n"),
            )?;
            report.push(format!("- Speed-up vs n (mean over frames): {} ![](fig3_speedup_vs_n.png)", table(&measured)));
        }
        // Chart 4: speed-up vs spread.
        if self.points.iter().any(|p| p.experiment == "spread") {
            let measured: Vec<(f64, f64)> = file
                .spreads
                .iter()
                .filter_map(|&s| self.mean_speedup("spread", |p| p.spread == s, n, ("reuse", None)).map(|v| (s, v)))
                .collect();
            let crossing = measured.windows(2).find(|w| w[0].1 >= 1.0 && w[1].1 < 1.0).map(|w| {
                let t = (w[0].1 - 1.0) / (w[0].1 - w[1].1);
                w[0].0 * (w[1].0 / w[0].0).powf(t)
            });
            let auto: Vec<(f64, f64)> = file
                .spreads
                .iter()
                .filter_map(|&s| self.mean_speedup("spread", |p| p.spread == s, n, ("auto", None)).map(|v| (s, v)))
                .collect();
            summary.insert("speedup_vs_spread".into(), serde_json::json!(measured));
            summary.insert("auto_speedup_vs_spread".into(), serde_json::json!(auto));
            summary.insert("reuse_stops_paying_at_spread".into(), serde_json::json!(crossing));
            let markers = crossing.map(|c| vec![(c, format!("reuse stops paying (x{c:.1})"))]).unwrap_or_default();
            write_chart(
                &Chart {
                    title: "Speed-up vs spread of the light positions".into(),
                    x_label: "spread (x the job's positions about their centre)".into(),
                    y_label: "speed-up over classical".into(),
                    log_x: true,
                    log_y: true,
                    series: vec![
                        Series { label: "full reuse".into(), points: measured.clone(), dashed: false },
                        Series { label: "auto".into(), points: auto.clone(), dashed: false },
                        Series {
                            label: "break-even".into(),
                            points: measured.iter().map(|(x, _)| (*x, 1.0)).collect(),
                            dashed: true,
                        },
                    ],
                    markers,
                },
                &out.join("fig4_speedup_vs_spread"),
            )?;
            report.push(format!(
                "- Speed-up vs spread: full reuse {}, auto {}; reuse stops paying at spread x{}. ![](fig4_speedup_vs_spread.png)",
                table(&measured),
                table(&auto),
                crossing.map_or("(not reached)".into(), |c| format!("{c:.2}"))
            ));
        }
        // Chart 5: long animations.
        if let Some(long) = &file.long {
            self.report_long(long, &mut summary, &mut report)?;
        }
        if !file.sampling_paths.is_empty() {
            report.push(sampling::report(&self.points, &mut summary, out)?);
        }
        report.push(String::new());
        report.extend(self.log.iter().map(|l| format!("- {l}")));
        std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&summary).expect("serialises"))
            .map_err(|e| err(out, e))?;
        std::fs::write(out.join("report.md"), report.join("\n") + "\n").map_err(|e| err(out, e))?;
        Ok(())
    }
}

fn sorted(mut points: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    points
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |v| format!("{v:.2}"))
}

fn table(points: &[(f64, f64)]) -> String {
    points.iter().map(|(x, y)| format!("{x}: {y:.2}")).collect::<Vec<_>>().join(", ")
}
