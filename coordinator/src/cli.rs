//! Command-line interface. Exit codes: 0 done, 2 bad input (one line on stderr naming the file
//! and line or key), 1 any other failure (e.g. the output folder cannot be written).

use crate::output::{self, RunSummary, Timings};
use crate::render;
use clap::{Parser, Subcommand};
use relight_engine::{Bundle, Method, Overrides, ENGINE_VERSION};
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser, Debug)]
#[command(
    name = "relight",
    version,
    about = "Light-source animation in radiosity: classical and path-reuse shooting random walks"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Render a job in this process (without JOB: the embedded Cornell box animation).
    Render(RenderArgs),
}

#[derive(clap::Args, Debug, Clone)]
pub struct JobArgs {
    /// The job file (TOML). Omit it to render the embedded Cornell box example.
    pub job: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Estimator, overriding the job's `method`.
    #[arg(long, value_parser = parse_method)]
    pub method: Option<Method>,
    /// Paths per light position, overriding the job's `paths`.
    #[arg(long)]
    pub paths: Option<u64>,
    /// Run seed, overriding the job's `seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Print the run summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
struct RenderArgs {
    #[command(flatten)]
    job: JobArgs,
    /// Threads (default: all cores). The output bits do not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// Path ids per batch (default: about 64 batches). The output bits do not depend on it.
    #[arg(long)]
    batch_size: Option<u64>,
}

fn parse_method(s: &str) -> Result<Method, String> {
    s.parse()
}

/// An error and the exit code it maps to.
pub enum Failure {
    Input(String),
    Other(String),
}

impl From<relight_engine::InputError> for Failure {
    fn from(e: relight_engine::InputError) -> Self {
        Failure::Input(e.to_string())
    }
}

pub fn main() -> i32 {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render(args) => run_render(args),
    };
    match result {
        Ok(()) => 0,
        Err(Failure::Input(message)) => {
            eprintln!("error: {message}");
            2
        }
        Err(Failure::Other(message)) => {
            eprintln!("error: {message}");
            1
        }
    }
}

/// Reads the job (or the embedded example) and applies the flags.
pub fn load_job(args: &JobArgs) -> Result<(Bundle, relight_engine::Job), Failure> {
    let bundle = match &args.job {
        Some(path) => Bundle::load(path)?,
        None => Bundle::embedded(),
    };
    let mut job = bundle.job()?;
    job.apply(&Overrides {
        method: args.method,
        paths: args.paths,
        seed: args.seed,
    })
    .map_err(Failure::Input)?;
    Ok((bundle, job))
}

fn run_render(args: RenderArgs) -> Result<(), Failure> {
    let start = Instant::now();
    let (bundle, job) = load_job(&args.job)?;
    let scene = bundle.scene(&job)?;
    let load = start.elapsed().as_secs_f64();
    let bvh_start = Instant::now();
    let settings = relight_engine::Settings {
        method: job.method,
        paths: job.paths,
        seed: job.seed,
        walk: job.walk,
    };
    let renderer = relight_engine::Renderer::new(scene, job.light.clone(), settings);
    let bvh_build = bvh_start.elapsed().as_secs_f64();
    let threads = match args.threads {
        Some(0) => return Err(Failure::Input("--threads 0: use at least 1 thread".into())),
        Some(t) => t,
        None => std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
    };
    let batch_size = match args.batch_size {
        Some(0) => {
            return Err(Failure::Input(
                "--batch-size 0: use at least 1 path id per batch".into(),
            ))
        }
        Some(b) => b,
        None => render::default_batch_size(renderer.total_paths()),
    };
    let out = &args.job.out;
    std::fs::create_dir_all(out).map_err(|e| {
        Failure::Other(format!(
            "{}: cannot create the output folder: {e}",
            out.display()
        ))
    })?;
    let (partial, trace) = render::trace_all(&renderer, threads, batch_size, !args.job.quiet)
        .map_err(Failure::Other)?;
    let output_start = Instant::now();
    let radiosity = renderer.radiosity(&partial);
    output::write_radiosity(out, &renderer, &radiosity).map_err(Failure::Other)?;
    if let Some(camera) = &job.camera {
        output::write_frames(out, &renderer, camera, &radiosity).map_err(Failure::Other)?;
    }
    let timings = Timings {
        total: 0.0,
        load,
        bvh_build,
        trace,
        output: output_start.elapsed().as_secs_f64(),
    };
    let mut summary = summarise(
        &bundle, &job, &renderer, &partial, threads, batch_size, timings,
    );
    summary.wall_seconds.total = start.elapsed().as_secs_f64();
    output::write_summary(out, &summary).map_err(Failure::Other)?;
    if args.job.json {
        println!(
            "{}",
            serde_json::to_string(&summary).expect("the summary serialises")
        );
    } else if !args.job.quiet {
        eprintln!(
            "relight: {} frames x {} patches, {} paths ({}), {:.2} M rays/s; wrote {}",
            summary.frames,
            summary.patches,
            summary.total_paths,
            summary.method,
            summary.rays_per_second / 1e6,
            out.display()
        );
    }
    Ok(())
}

pub fn summarise(
    bundle: &Bundle,
    job: &relight_engine::Job,
    renderer: &relight_engine::Renderer,
    partial: &relight_engine::Partial,
    threads: usize,
    batch_size: u64,
    wall_seconds: Timings,
) -> RunSummary {
    let stats = &partial.stats;
    let l = stats.hits as f64 / stats.paths.max(1) as f64;
    let n = renderer.frames() as f64;
    let rho = renderer.scene.mean_reflectance();
    RunSummary {
        engine_version: ENGINE_VERSION,
        job: bundle.job_path.display().to_string(),
        method: job.method.name(),
        walk: match job.walk {
            relight_engine::WalkMode::HitPoint => "hit_point",
            relight_engine::WalkMode::Discrete => "discrete",
        },
        seed: job.seed,
        frames: renderer.frames(),
        patches: renderer.patches(),
        paths: job.paths,
        total_paths: renderer.total_paths(),
        batch_size,
        rays_nearest: stats.rays_nearest,
        rays_shadow: stats.rays_shadow,
        rays_escaped: stats.escaped,
        truncated_paths: stats.truncated,
        mean_path_length: l,
        mean_reflectance: rho,
        expected_path_length: 1.0 / (1.0 - rho),
        expected_reuse_speedup: l * n / (l + n - 1.0),
        rays_per_second: stats.rays() as f64 / wall_seconds.trace.max(1e-9),
        threads,
        wall_seconds,
    }
}
