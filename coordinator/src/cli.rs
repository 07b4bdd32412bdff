//! Command-line interface. Exit codes: 0 done, 2 bad input (one line on stderr naming the file
//! and line or key), 1 any other failure (e.g. the output folder cannot be written).

pub use crate::failure::Failure;
use crate::inprocess;
use clap::{Parser, Subcommand};
use relight_cluster as cluster;
use relight_engine::plan::{self, PlanReport};
use relight_engine::{
    budget, Bundle, Continuations, Method, Overrides, Sampling, TraceStats, ENGINE_VERSION, SHADOW_RAY_COST,
};
use relight_output::{self as output, ClusterReport, RunSummary, Timings};
use std::path::{Path, PathBuf};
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
    /// Coordinate a cluster: serve the job's batches to `relight-worker`s, then write the outputs.
    Serve(ServeArgs),
    /// Accuracy against speed: sweep renders, measure MSE against a reference, write charts.
    #[cfg(feature = "study")]
    Study(crate::study::StudyArgs),
    /// Ray throughput with fixed incoherent rays (writes them for docs/bench/embree.py).
    #[cfg(feature = "study")]
    Bench(crate::study::BenchArgs),
    /// Walk around a run's radiosity in a web page: serve the viewer of OUT (prints its URL).
    View(crate::view::ViewArgs),
    /// Write the job's patches (corners, normal, area, reflectance; radiosity.npy's order) and light poses as JSON.
    Patches(PatchesArgs),
}

#[derive(clap::Args, Debug)]
struct PatchesArgs {
    /// The job whose scene (after `patch_size` splitting) to write.
    job: PathBuf,
    /// The JSON file to write.
    #[arg(long, default_value = "patches.json")]
    out: PathBuf,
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
    /// `qmc` (scrambled Sobol' points, the default) or `mc` (plain Monte Carlo), overriding the
    /// job's `sampling`.
    #[arg(long, value_parser = parse_sampling)]
    pub sampling: Option<Sampling>,
    /// Walks continued from each first hit: `auto` (the default: chosen from a pilot) or 1 to 16
    /// (1: the paper's path), overriding the job's `continuations`.
    #[arg(long, value_parser = parse_continuations)]
    pub continuations: Option<Continuations>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Print the run summary as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// How results are verified (docs/reliability.md, "Verified results"): the same flags for
/// `serve` and `render --local-workers`.
#[derive(clap::Args, Debug)]
struct VerificationArgs {
    /// Each worker identity's first results re-traced by another worker (or this coordinator)
    /// before the job may end: a fault there is caught for certain (docs/reliability.md). Local
    /// workers are each an identity of their own.
    #[arg(long, default_value_t = 1)]
    probation: u64,
    /// The chance that any later result is re-traced too (0 to 1; the cost, as a share of the
    /// trace). A caught worker's results all leave the sum and are traced again.
    #[arg(long, default_value_t = 0.04)]
    audit_rate: f64,
    /// Most batches probation and sampling re-trace, as a share of all (0 to 1): the bound on
    /// the verification's cost on a healthy cluster. Disputes are always traced.
    #[arg(long, default_value_t = 0.05)]
    audit_budget: f64,
}

impl VerificationArgs {
    /// The settings, checked: a share or chance outside 0 to 1 is bad input.
    fn settings(&self) -> Result<cluster::verify::Settings, Failure> {
        let (audit_rate, budget) = (self.audit_rate, self.audit_budget);
        if !(0.0..=1.0).contains(&audit_rate) {
            return Err(Failure::Input(format!("--audit-rate {audit_rate}: give a chance from 0 to 1 (default 0.04)")));
        }
        if !(0.0..=1.0).contains(&budget) {
            return Err(Failure::Input(format!("--audit-budget {budget}: give a share from 0 to 1 (default 0.05)")));
        }
        Ok(cluster::verify::Settings { probation: self.probation, audit_rate, budget })
    }
}

#[derive(clap::Args, Debug)]
struct RenderArgs {
    #[command(flatten)]
    job: JobArgs,
    /// Threads (default: all cores; at most 4 per core, and 1024). The output bits do not depend on it.
    #[arg(long)]
    threads: Option<usize>,
    /// Path ids per batch (default: about a second of all threads in-process, 20 s of one worker
    /// thread with workers; see README). The output bits do not depend on it.
    #[arg(long)]
    batch_size: Option<u64>,
    /// Trace in this many local `relight-worker` processes on loopback instead of in-process
    /// (at most 4 per core, and 64).
    #[arg(long, default_value_t = 0)]
    local_workers: usize,
    /// With --local-workers: continue from `OUT/checkpoint.bin` (after a worker or this process died).
    #[arg(long)]
    resume: bool,
    /// With --local-workers: how their results are verified (an in-process render has no workers to verify).
    #[command(flatten)]
    verification: VerificationArgs,
}

#[derive(clap::Args, Debug)]
struct ServeArgs {
    #[command(flatten)]
    job: JobArgs,
    /// Address to listen on (port 0: any free port, printed on stderr).
    #[arg(long, default_value = "127.0.0.1:7878")]
    listen: std::net::SocketAddr,
    /// File holding the shared token (at least 16 characters).
    #[arg(long)]
    token_file: PathBuf,
    /// TLS certificate and key (PEM); with --tls-client-ca, workers need client certificates.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    #[arg(long, requires = "tls_cert")]
    tls_client_ca: Option<PathBuf>,
    /// Path ids per batch (default: about 20 s of one worker thread, from a pilot; on --resume,
    /// the checkpoint's). The output bits do not depend on it.
    #[arg(long)]
    batch_size: Option<u64>,
    /// A lease lasts this long without a heartbeat, seconds.
    #[arg(long, default_value_t = cluster::scheduler::DEFAULT_LEASE_SECONDS as f64)]
    lease_seconds: f64,
    /// Checkpoint interval, seconds.
    #[arg(long, default_value_t = 10.0)]
    checkpoint_seconds: f64,
    /// Continue from `OUT/checkpoint.bin` (after a crash or kill).
    #[arg(long)]
    resume: bool,
    /// Serve Prometheus metrics at http://ADDR/metrics (no token: use a private address) and the
    /// live page at http://ADDR/live (off loopback it asks for the token).
    #[arg(long)]
    metrics: Option<std::net::SocketAddr>,
    /// A connection without a request this long is closed, seconds (one that sends none at
    /// all: after 10 s at most). Workers make one every 2 s.
    #[arg(long, default_value_t = 300.0)]
    idle_seconds: f64,
    #[command(flatten)]
    verification: VerificationArgs,
}

fn parse_method(s: &str) -> Result<Method, String> {
    s.parse()
}

fn parse_sampling(s: &str) -> Result<Sampling, String> {
    s.parse()
}

fn parse_continuations(s: &str) -> Result<Continuations, String> {
    s.parse()
}

/// This very command line with `--resume` (added if missing), quoted for a POSIX shell: what
/// goes on from the checkpoint after a failure.
fn rerun_command() -> String {
    let mut args: Vec<String> = std::env::args().collect();
    if !args.iter().any(|a| a == "--resume") {
        args.push("--resume".into());
    }
    args.iter().map(|a| shell_quoted(a)).collect::<Vec<_>>().join(" ")
}

fn shell_quoted(arg: &str) -> String {
    let plain = |c: char| c.is_ascii_alphanumeric() || "_-./:=@%+,".contains(c);
    if !arg.is_empty() && arg.chars().all(plain) {
        arg.to_string()
    } else {
        format!("'{}'", arg.replace('\'', "'\\''"))
    }
}

pub fn main() -> i32 {
    let cli = parse_command_line();
    let result = match cli.command {
        Command::Render(args) => run_render(args),
        Command::Serve(args) => run_serve(args),
        #[cfg(feature = "study")]
        Command::Bench(args) => crate::study::run_bench(args).map_err(Failure::from),
        #[cfg(feature = "study")]
        Command::Study(args) => crate::study::run_study(args).map_err(Failure::from),
        Command::View(args) => crate::view::run(args),
        Command::Patches(args) => run_patches(args),
    };
    match result {
        Ok(()) => 0,
        Err(failure) => {
            let (Failure::Input(message) | Failure::Other(message)) = &failure;
            eprintln!("error: {message}");
            failure.code()
        }
    }
}

/// The command line; a mistake in it is one line on stderr (clap's first, which names the flag,
/// and where to look) and exit code 2, like every other bad input. Help and version print whole.
fn parse_command_line() -> Cli {
    Cli::try_parse().unwrap_or_else(|e| {
        use clap::error::ErrorKind::{DisplayHelp, DisplayHelpOnMissingArgumentOrSubcommand, DisplayVersion};
        if matches!(e.kind(), DisplayHelp | DisplayVersion | DisplayHelpOnMissingArgumentOrSubcommand) {
            e.exit()
        }
        let text = e.render().to_string();
        eprintln!("{} (see --help)", text.lines().next().unwrap_or("error: bad arguments"));
        std::process::exit(2)
    })
}

/// Reads the job (or the embedded example) and applies the flags.
pub fn load_job(args: &JobArgs) -> Result<(Bundle, relight_engine::Job), Failure> {
    let bundle = match &args.job {
        Some(path) => Bundle::load(path)?,
        None => Bundle::embedded(),
    };
    let mut job = bundle.job()?;
    let overrides = Overrides {
        method: args.method,
        paths: args.paths,
        seed: args.seed,
        sampling: args.sampling,
        continuations: args.continuations,
    };
    job.apply(&overrides).map_err(Failure::Input)?;
    Ok((bundle, job))
}

/// How a run holds sums given its job and patch count ([`budget::Run`]), for the size check.
type RunOf<'a> = &'a dyn Fn(&relight_engine::Job, u128) -> budget::Run;

/// The scene and renderer of a job, with load and BVH timings; the job is refused before its
/// faces are split unless what `run_of` holds fits this machine.
fn build(
    args: &JobArgs,
    run_of: RunOf,
) -> Result<(Bundle, relight_engine::Job, relight_engine::Renderer, Timings), Failure> {
    let start = Instant::now();
    let (bundle, job) = load_job(args)?;
    let memory = budget::Memory::available();
    let scene =
        bundle.scene_within(&job, &mut |patches| budget::check(&job, patches, &run_of(&job, patches), memory))?;
    let load = start.elapsed().as_secs_f64();
    let bvh_start = Instant::now();
    let renderer = relight_engine::Renderer::new(scene, job.light.clone(), job.settings());
    let timings = Timings { load, bvh_build: bvh_start.elapsed().as_secs_f64(), ..Timings::default() };
    // Before the trace, which may take hours: what reading the scene changed.
    print_scene_notes(&renderer.scene.notes, &args.out);
    Ok((bundle, job, renderer, timings))
}

fn positive(flag: &str, value: Option<u64>) -> Result<Option<u64>, Failure> {
    match value {
        Some(0) => Err(Failure::Input(format!("{flag} 0: use at least 1"))),
        v => Ok(v),
    }
}

/// `--threads`, checked ([`budget::check_threads`]); by default every core.
fn threads(flag: Option<usize>) -> Result<usize, Failure> {
    budget::check_threads("--threads", flag.unwrap_or_else(budget::cores)).map_err(Failure::Input)
}

/// What a coordinator holds: the frames not yet final, the ledger of `identities` worker keys'
/// results not yet final, the results it receives at once, the pictures.
fn coordinator_holds(batch_paths: u64, identities: usize) -> budget::Holder {
    let receiving = cluster::service::MAX_CONCURRENT_SUBMITS;
    budget::Holder { threads: 0, batch_paths, sum: true, receiving, pictures: true, ledger_identities: identities }
}

/// The batch the size check assumes: the one given, else the largest a default plan makes
/// (the pilot chooses it once the scene is built).
fn budget_batch(flag: Option<u64>, job: &relight_engine::Job, patches: u128) -> u64 {
    let rows = patches * job.sides.per_patch() as u128;
    flag.unwrap_or_else(|| budget::default_batch_bound(job, rows, budget::Memory::available()))
}

fn run_render(args: RenderArgs) -> Result<(), Failure> {
    let start = Instant::now();
    let threads = threads(args.threads)?;
    let local_workers = budget::check_local_workers(args.local_workers).map_err(Failure::Input)?;
    let verification = args.verification.settings()?;
    let batch_flag = positive("--batch-size", args.batch_size)?;
    if args.resume && local_workers == 0 {
        return Err(Failure::Input(
            "--resume goes on from the checkpoint of a --local-workers run (an in-process render keeps none): add \
             --local-workers K, or use `relight serve --resume`"
                .into(),
        ));
    }
    let worker_threads = args.threads.unwrap_or((budget::cores() / local_workers.max(1)).max(1));
    let run_of = |job: &relight_engine::Job, patches: u128| {
        let batch = budget_batch(batch_flag, job, patches);
        match local_workers {
            0 => budget::Run::in_process(threads, batch, job.frames() as u64 * job.paths),
            workers => {
                let worker = budget::Run::worker(worker_threads, batch).main;
                // Each local worker is an identity of its own in the ledger.
                budget::Run { main: coordinator_holds(batch, workers), local_workers: workers, worker }
            }
        }
    };
    let (bundle, job, renderer, mut timings) = build(&args.job, &run_of)?;
    let out = &args.job.out;
    if let Some(batch) = batch_flag {
        budget::check_batches(renderer.total_paths(), batch).map_err(Failure::Input)?;
    }
    if local_workers > 0 {
        prepare_out(out, &renderer, &job)?;
        let options = cluster::serve::Options {
            listen: "127.0.0.1:0".parse().expect("a valid address"),
            token: cluster::auth::random_token(),
            tls: None,
            batch_size: batch_flag,
            lease_millis: cluster::scheduler::DEFAULT_LEASE_SECONDS * 1000,
            checkpoint: out.join("checkpoint.bin"),
            checkpoint_every: std::time::Duration::from_secs(30),
            resume: args.resume,
            quiet: args.job.quiet,
            local_workers,
            worker_threads: Some(worker_threads),
            metrics: None,
            out: out.clone(),
            rerun: rerun_command(),
            idle: std::time::Duration::from_secs(300),
            verification,
        };
        let served = cluster::serve::run(&bundle, &job, &renderer, &options)?;
        let run = Run::served(served, threads, timings);
        finish(&args.job, &bundle, &job, &renderer, run, start)?;
        let _ = std::fs::remove_file(out.join("checkpoint.bin"));
        (0..local_workers).for_each(|k| drop(std::fs::remove_file(cluster::local::key_file(out, k))));
        return Ok(());
    }
    let plan = match batch_flag {
        Some(size) => plan::given_plan(&renderer, size, "given").map_err(Failure::Input)?,
        None => plan::in_process_plan(&renderer, threads),
    };
    prepare_out(out, &renderer, &job)?;
    // What auto chose, before the trace (a cluster run says it after any resume check).
    renderer.choices_described().iter().for_each(|line| eprintln!("{line}"));
    let rendered =
        inprocess::render(&renderer, &job, out, threads, plan.batch_size, !args.job.quiet).map_err(Failure::Other)?;
    (timings.trace, timings.output) = (rendered.trace_seconds, rendered.output_seconds);
    let run = Run { stats: rendered.stats, threads, plan, png_exposure: rendered.png_exposure, timings, cluster: None };
    finish(&args.job, &bundle, &job, &renderer, run, start)
}

fn run_serve(args: ServeArgs) -> Result<(), Failure> {
    let start = Instant::now();
    let verification = args.verification.settings()?;
    let batch_flag = positive("--batch-size", args.batch_size)?;
    let run_of = |job: &relight_engine::Job, patches: u128| budget::Run {
        main: coordinator_holds(budget_batch(batch_flag, job, patches), budget::LEDGER_SHARDS),
        ..budget::Run::default()
    };
    let (bundle, job, renderer, timings) = build(&args.job, &run_of)?;
    let token = cluster::auth::read_token(&args.token_file).map_err(Failure::Input)?;
    let out = &args.job.out;
    // At most a week: lease deadlines are milliseconds in a u64, and a longer wait is a mistake.
    let seconds = |flag: &str, s: f64| {
        if s.is_finite() && s > 0.0 && s <= 604_800.0 {
            Ok(std::time::Duration::from_secs_f64(s))
        } else {
            Err(Failure::Input(format!("{flag} {s}: use a positive number of seconds, at most 604800 (a week)")))
        }
    };
    if let Some(batch) = batch_flag {
        budget::check_batches(renderer.total_paths(), batch).map_err(Failure::Input)?;
    }
    let options = cluster::serve::Options {
        listen: args.listen,
        token,
        tls: args.tls_cert.map(|cert| cluster::serve::TlsFiles {
            cert,
            key: args.tls_key.expect("clap requires it"),
            client_ca: args.tls_client_ca,
        }),
        batch_size: batch_flag,
        lease_millis: seconds("--lease-seconds", args.lease_seconds)?.as_millis() as u64,
        checkpoint: out.join("checkpoint.bin"),
        checkpoint_every: seconds("--checkpoint-seconds", args.checkpoint_seconds)?,
        resume: args.resume,
        quiet: args.job.quiet,
        local_workers: 0,
        worker_threads: None,
        metrics: args.metrics,
        out: out.clone(),
        rerun: rerun_command(),
        idle: seconds("--idle-seconds", args.idle_seconds)?,
        verification,
    };
    // A resumed run that cannot rewrite the viewer's files (a full disk) keeps its checkpoint.
    let resumable = args.resume && out.join("checkpoint.bin").exists();
    prepare_out(out, &renderer, &job).map_err(|f| if resumable { kept_for_resume(f, out) } else { f })?;
    let served = cluster::serve::run(&bundle, &job, &renderer, &options)?;
    let run = Run::served(served, 0, timings);
    finish(&args.job, &bundle, &job, &renderer, run, start).map_err(|failure| kept_for_resume(failure, out))?;
    let _ = std::fs::remove_file(out.join("checkpoint.bin"));
    Ok(())
}

/// An output that could not be written (a full disk): the summed batches are in the checkpoint,
/// which stays, so the message names the command that goes on from it.
fn kept_for_resume(failure: Failure, out: &Path) -> Failure {
    match failure {
        Failure::Other(why) => Failure::Other(format!(
            "{why} (the summed batches are kept in {}; make room, then go on with: {})",
            out.join("checkpoint.bin").display(),
            rerun_command()
        )),
        other => other,
    }
}

fn create_out(out: &std::path::Path) -> Result<(), Failure> {
    std::fs::create_dir_all(out)
        .map_err(|e| Failure::Other(format!("{}: cannot create the output folder: {e}", out.display())))
}

/// The output folder, with the viewer's files in it before the trace.
fn prepare_out(out: &Path, renderer: &relight_engine::Renderer, job: &relight_engine::Job) -> Result<(), Failure> {
    create_out(out)?;
    write_view_files(out, renderer, job)
}

/// The viewer's `mesh.bin` and `view.json`, before the trace (a running job can be viewed).
fn write_view_files(out: &Path, renderer: &relight_engine::Renderer, job: &relight_engine::Job) -> Result<(), Failure> {
    relight_view::scene_file::write(out, &renderer.scene, &renderer.light, job.camera.as_ref(), renderer.settings.sides)
        .map_err(Failure::Other)
}

/// A finished render (its outputs written as frames were final): its counters and how it was made.
struct Run {
    stats: TraceStats,
    threads: usize,
    plan: PlanReport,
    png_exposure: Option<f32>,
    timings: Timings,
    cluster: Option<ClusterReport>,
}

impl Run {
    /// A run the coordinator served (`threads` its local workers' own, 0 for `serve`): its
    /// trace and output times and its `cluster` section come from the coordinator's report.
    fn served(served: cluster::serve::Served, threads: usize, mut timings: Timings) -> Run {
        (timings.trace, timings.output) = (served.report.trace_seconds, served.report.output_seconds);
        Run {
            stats: served.stats,
            threads,
            plan: served.plan,
            png_exposure: served.png_exposure,
            timings,
            cluster: Some(served.report),
        }
    }
}

/// Writes `run.json` (the frames' outputs are written by then) and prints the summary.
fn finish(
    args: &JobArgs,
    bundle: &Bundle,
    job: &relight_engine::Job,
    renderer: &relight_engine::Renderer,
    run: Run,
    start: Instant,
) -> Result<(), Failure> {
    let out = &args.out;
    let mut summary = summarise(bundle, job, renderer, run);
    summary.wall_seconds.total = start.elapsed().as_secs_f64();
    assess_reuse(renderer, &mut summary);
    // The scene's notes were shown before the trace; the run's own warnings follow it.
    for warning in &summary.warnings[renderer.scene.notes.len()..] {
        eprintln!("warning: {warning}");
    }
    output::write_summary(out, &summary).map_err(Failure::Other)?;
    if args.json {
        println!("{}", serde_json::to_string(&summary).expect("the summary serialises"));
    } else if !args.quiet {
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

fn summarise(bundle: &Bundle, job: &relight_engine::Job, renderer: &relight_engine::Renderer, run: Run) -> RunSummary {
    let Run { stats, threads, plan, png_exposure, timings: wall_seconds, cluster } = run;
    let l = renderer.mean_walk_length(&stats);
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
        sides: job.sides.name(),
        rows: renderer.rows(),
        patch_rows: job.sides.describe_rows(),
        paths: job.paths,
        total_paths: renderer.total_paths(),
        batch_size: plan.batch_size,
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
        peak_rss_mib: output::peak_rss_mib(),
        mixture_overlap: Vec::new(),
        predicted_reuse_gain: Vec::new(),
        sampling: job.sampling.name(),
        reuse_window: job.reuse_window.name(),
        reuse_window_chosen: renderer.window_choice.as_ref().map(|c| c.chosen.name()),
        reuse_window_candidates: renderer.window_choice.as_ref().map_or(vec![], |c| {
            c.candidates
                .iter()
                .map(|&(window, gain)| output::WindowCandidate { window: window.name(), predicted_gain: gain })
                .collect()
        }),
        continuations: job.continuations.name(),
        continuations_used: renderer.settings.continuations,
        continuations_candidates: renderer.continuations_choice.as_ref().map_or(vec![], |c| {
            c.candidates
                .iter()
                .map(|&(walks, gain)| output::ContinuationsCandidate { continuations: walks, predicted_gain: gain })
                .collect()
        }),
        warnings: renderer.scene.notes.clone(),
        png_exposure,
        plan,
        cluster,
    }
}

/// Pilot paths per position for the mixture overlap.
const OVERLAP_PILOT: u64 = 256;

/// The scene's notes shown on stderr at most; all of them are in `run.json`.
const SHOWN_NOTES: usize = 8;

/// Prints the scene's notes as warnings: one per changed face, and a large scene may have
/// thousands, so only the first [`SHOWN_NOTES`] and a count (`run.json` in `out` lists all).
fn print_scene_notes(notes: &[String], out: &Path) {
    for note in notes.iter().take(SHOWN_NOTES) {
        eprintln!("warning: {note}");
    }
    if notes.len() > SHOWN_NOTES {
        let more = notes.len() - SHOWN_NOTES;
        eprintln!(
            "warning: and {more} more faces like those above: see `warnings` in {}",
            out.join("run.json").display()
        );
    }
}

/// Where reuse is weak, say so: predicted gain per frame
/// `overlap_k |T_k| l / (l + s c)` (the paper's (8) with the measured overlap, the pilot's
/// shadow rays per path `s` — at most `S - 1` for `S` positions in a path's reach, fewer where
/// positions face away or lie on the other side of the first hit — and a shadow-ray cost `c`),
/// and a warning where it is below 1.
fn assess_reuse(renderer: &relight_engine::Renderer, summary: &mut output::RunSummary) {
    if renderer.settings.method != relight_engine::Method::Reuse || renderer.frames() < 2 {
        return;
    }
    let pilot = renderer.mixture_pilot(OVERLAP_PILOT);
    let (overlap, shadow_rays) = (pilot.overlap, pilot.shadow_rays_per_path);
    let l = summary.mean_path_length.max(1.0);
    let n = renderer.frames();
    let gain: Vec<f64> = overlap
        .iter()
        .enumerate()
        .map(|(k, o)| o * renderer.techniques(k).count() as f64 * l / (l + shadow_rays * SHADOW_RAY_COST))
        .collect();
    let weak: Vec<usize> = (0..n).filter(|&k| gain[k] < 1.0).collect();
    if let (Some(first), Some(last)) = (weak.first(), weak.last()) {
        let worst = weak.iter().map(|&k| overlap[k]).fold(f64::INFINITY, f64::min);
        summary.warnings.push(format!(
            "path reuse is likely worse than classical at equal time for {} of {n} frames ({}..{}): mixture overlap as low as {worst:.3} \
             (positions far apart or hidden from each other); use --method classical or a reuse_window",
            weak.len(),
            first + 1,
            last + 1
        ));
    }
    summary.mixture_overlap = overlap;
    summary.predicted_reuse_gain = gain;
}

fn run_patches(args: PatchesArgs) -> Result<(), Failure> {
    let bundle = Bundle::load(&args.job)?;
    let job = bundle.job()?;
    let scene = bundle.scene(&job)?;
    crate::patches::write(&scene, &job.light, job.sides, &args.out).map_err(Failure::Other)
}
