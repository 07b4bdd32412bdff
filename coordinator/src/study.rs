//! `relight study` and `relight bench` (the `study` feature, on by default): the commands of
//! `relight-study`, which brings plotters and its font. A coordinator deployment builds
//! without them (`--no-default-features`, as `deploy/docker/Dockerfile` does).

use relight_engine::{budget, Bundle};
use relight_study::Failure;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// The job whose scene and light to use.
    job: PathBuf,
    /// Where to write the triangles and rays.
    #[arg(long, default_value = "bench")]
    out: PathBuf,
    /// Number of rays of each kind.
    #[arg(long, default_value_t = 1_000_000)]
    rays: usize,
}

#[derive(clap::Args, Debug)]
pub struct StudyArgs {
    /// The study file (TOML).
    study: PathBuf,
    /// Output folder for points.csv/json, summary.json, report.md and the charts.
    #[arg(long, default_value = "study")]
    out: PathBuf,
    /// Threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long)]
    quiet: bool,
}

pub fn run_study(args: StudyArgs) -> Result<(), Failure> {
    let threads =
        budget::check_threads("--threads", args.threads.unwrap_or_else(budget::cores)).map_err(Failure::Input)?;
    relight_study::run(&args.study, &args.out, threads, args.quiet)
}

pub fn run_bench(args: BenchArgs) -> Result<(), Failure> {
    let bundle = Bundle::load(&args.job)?;
    let renderer = relight_engine::prepare(&bundle, &bundle.job()?)?;
    let report = relight_study::bench::run(&renderer, args.rays.max(1), &args.out).map_err(Failure::Other)?;
    println!("{}", serde_json::to_string(&report).expect("serialises"));
    Ok(())
}
