//! What a job costs, computed before it is paid: the patches a `patch_size` makes, the bytes of
//! the sum (patches x frames x 3 x 8), of every thread's partial sums, of the pictures and of
//! local worker processes, checked against stated limits and the machine's memory before any of
//! it is allocated. A job that does not fit gets one line naming the key, the size it implies
//! and the fix (`patch_size` 1e-6 once aborted allocating 240 GB; 1e-4 grew until killed).

use crate::error::{InputError, Result};
use crate::files::human_bytes;
use crate::job::{Job, Method};
use crate::scene::MAX_PATCHES;

/// Bytes per patch of the scene, its BVH with the build's scratch, and the walk's tables: 550
/// measured at the peak of a 1,002,506-patch scene's BVH build (538.8 MiB with one frame on one
/// thread), and a margin.
pub const SCENE_BYTES_PER_PATCH: u128 = 640;
/// One accumulator: a patch's three channels in one frame, a `u64` each.
pub const ACCUMULATOR_BYTES: u128 = 24;
/// Per camera pixel: the view's 2 x 2 supersamples, what each sees (36 bytes) and its ray (24).
pub const VIEW_BYTES_PER_PIXEL: u128 = 4 * 60;
/// Per pixel and frame: the picture (12 bytes), its emitter mask (1) and its value among those
/// the exposure's percentile is taken of (4); the first [`EXPOSURE_FRAMES`] are held until the
/// exposure is known, then each frame's while it is written.
pub const FRAME_BYTES_PER_PIXEL: u128 = 17;
/// The PNG exposure is taken from the first this many frames (`relight_output`'s writer): their
/// pictures are held until then.
pub const EXPOSURE_FRAMES: usize = 8;
/// Most bytes of accumulators a default batch's span takes (one thread's partial sums, one
/// result: `plan`'s span cap), and at most [`BATCH_MEMORY_SHARE`] of the memory available, but
/// never fewer frames than two positions and their reach.
pub const BATCH_BYTES: u64 = 12 << 20;
/// A default batch's span takes at most this share of the memory available: a run holds a few
/// dozen of them at once (each thread's, the frames not yet final, the results received).
pub const BATCH_MEMORY_SHARE: u64 = 16;
/// Most bytes of results a coordinator receives at once (`relight_cluster`'s receive budget).
pub const RECEIVE_BYTES: u128 = 256 << 20;
/// The memory a run may take where the machine's is unknown (no `/proc/meminfo`).
pub const DEFAULT_MEMORY_LIMIT: u64 = 16 << 30;
/// Most threads a process traces with, whatever the machine: a multiple of the cores beyond
/// which more threads add only memory (each holds partial sums of its own).
pub const MAX_THREADS: usize = 1024;
/// Threads per core at most (tracing is CPU-bound: more never ran faster).
pub const THREADS_PER_CORE: usize = 4;
/// Most local worker processes (`relight render --local-workers`).
pub const MAX_LOCAL_WORKERS: usize = 64;
/// Shards of a coordinator's ledger of revocable results (`relight_cluster::ledger`): worker
/// identity `i` belongs to shard `(i - 1) mod LEDGER_SHARDS`, and the ledger keeps per shard its
/// results' sum frame by frame, so its memory is at most this many copies of each held frame
/// ([`ledger_subtotals`]) whatever the number of keys or results. 4: a full-reuse ledger holds at most
/// 4 sums besides the sum itself (not one per key: 1,000 keys on the 11k-patch paper room once
/// planned 8 GB), a catch traces again about a quarter of the revocable work (only when a key is
/// caught), and clusters of up to 4 keys keep a shard per key, taking back a caught key's results
/// alone. `relight serve`'s size check plans for all of them; while it runs, the coordinator's
/// look-ahead shrinks as the ledger grows (its bytes against the held sum's), so the sum and the
/// ledger together stay within the share of memory the look-ahead is given.
pub const LEDGER_SHARDS: usize = 4;
/// Most batches a job is cut into: the plan, the scheduler and the checkpoint hold a few
/// dozen bytes per batch (`--batch-size 1` on a long job once asked for terabytes of them).
pub const MAX_BATCHES: u64 = 1 << 24;

/// The cores this process may use.
pub fn cores() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

/// Most threads: [`THREADS_PER_CORE`] per core, at least 4, at most [`MAX_THREADS`].
pub fn max_threads() -> usize {
    (THREADS_PER_CORE * cores()).clamp(4, MAX_THREADS)
}

/// Most local workers: [`THREADS_PER_CORE`] per core, at least 4, at most [`MAX_LOCAL_WORKERS`].
pub fn max_local_workers() -> usize {
    (THREADS_PER_CORE * cores()).clamp(4, MAX_LOCAL_WORKERS)
}

/// A `--threads` value, checked: 1 to [`max_threads`].
pub fn check_threads(flag: &str, threads: usize) -> std::result::Result<usize, String> {
    let most = max_threads();
    if (1..=most).contains(&threads) {
        Ok(threads)
    } else {
        Err(format!(
            "{flag} {threads}: use 1 to {most} ({THREADS_PER_CORE} per core of this machine's {}, at most {MAX_THREADS})",
            cores()
        ))
    }
}

/// A `--local-workers` value, checked: 0 to [`max_local_workers`].
pub fn check_local_workers(workers: usize) -> std::result::Result<usize, String> {
    let most = max_local_workers();
    if workers <= most {
        Ok(workers)
    } else {
        Err(format!(
            "--local-workers {workers}: use 0 to {most} ({THREADS_PER_CORE} per core of this machine's {}, at most \
             {MAX_LOCAL_WORKERS}); to use more machines, run `relight serve` and start workers there",
            cores()
        ))
    }
}

/// A `--batch-size` for `total_paths`, checked: at most [`MAX_BATCHES`] batches.
pub fn check_batches(total_paths: u64, batch_size: u64) -> std::result::Result<(), String> {
    let batches = total_paths.div_ceil(batch_size.max(1));
    if batches <= MAX_BATCHES {
        return Ok(());
    }
    Err(format!(
        "--batch-size {batch_size}: {total_paths} paths make {batches} batches, more than {MAX_BATCHES}: use --batch-size {} \
         or more",
        total_paths.div_ceil(MAX_BATCHES)
    ))
}

/// Frames a batch's paths reach on either side of its positions: none for classical, the window
/// for windowed reuse; `None` where a batch reaches every frame (full reuse, or a window as wide
/// as the animation), so no frame is final before the last batch.
pub fn reach(method: Method, window: Option<u32>, frames: usize) -> Option<usize> {
    match method {
        Method::Classical => Some(0),
        Method::Reuse => window.map(|w| w as usize).filter(|&w| 2 * w + 1 < frames),
    }
}

fn job_reach(job: &Job) -> Option<usize> {
    reach(job.method, job.reuse_window.frames(), job.frames())
}

/// The most frames a default batch's span covers: [`BATCH_BYTES`] of accumulators of `rows` rows,
/// and a [`BATCH_MEMORY_SHARE`]th of `memory`, but at least two positions and their reach (fewer
/// would multiply the values per frame sent and merged); every frame where a batch reaches them all.
pub fn max_span(frames: usize, reach: Option<usize>, rows: u128, memory: Memory) -> usize {
    let Some(reach) = reach else { return frames };
    let frame_bytes = (rows * ACCUMULATOR_BYTES).max(1);
    let bytes = BATCH_BYTES.min(memory.bytes / BATCH_MEMORY_SHARE) as u128;
    ((bytes / frame_bytes) as usize).max(2 + 2 * reach).min(frames)
}

/// The largest batch size whose span is within `span` frames: whole positions up to the span
/// less the reach (where a batch reaches every frame: the whole job).
pub fn largest_within_span(total_paths: u64, paths: u64, reach: Option<usize>, span: usize) -> u64 {
    let total = total_paths.max(1);
    match reach {
        None => total,
        Some(reach) => ((span.saturating_sub(2 * reach)).max(1) as u64).saturating_mul(paths).min(total),
    }
}

/// The largest batch a default plan makes for `job` of `rows` rows (`plan::batch_size` caps its
/// span at [`max_span`]): what the size check assumes before the pilot has chosen one.
pub fn default_batch_bound(job: &Job, rows: u128, memory: Memory) -> u64 {
    let reach = job_reach(job);
    let total = (job.frames() as u64).saturating_mul(job.paths);
    largest_within_span(total, job.paths, reach, max_span(job.frames(), reach, rows, memory))
}

/// The frames a sum holds at once with batches of `batch_paths`: every frame where a batch
/// reaches them all (full reuse); else the frames not yet final, about two batches' spans (the
/// batch being merged and the frames the one before left unfinished; a coordinator's look-ahead
/// adds what its workers hold, within a quarter of the memory: `serve.rs`).
pub fn frames_held(job: &Job, batch_paths: u64) -> usize {
    match job_reach(job) {
        None => job.frames(),
        Some(_) => (2 * batch_span(job, batch_paths)).min(job.frames()),
    }
}

/// Where a full-reuse job holds every frame and a window would stream them: the fix. `auto` is
/// bounded before its pilot, so as the full reuse it may choose.
fn full_reuse_fix(job: &Job) -> Option<&'static str> {
    let window_streams = reach(job.method, Some(4), job.frames()).is_some();
    let full = job.method == Method::Reuse && job.reuse_window.frames().is_none() && window_streams;
    full.then_some(match job.reuse_window {
        crate::job::ReuseWindow::Auto => {
            "reuse_window = \"auto\" may choose full reuse, and full reuse holds every frame's sum at once: \
             use reuse_window = 4 (frames then stream out as they are final)"
        }
        _ => "full reuse holds every frame's sum at once: use reuse_window = 4 (frames then stream out as they are final)",
    })
}

/// What to do about a sum of too many frames ([`frames_held`]).
fn frames_fix(job: &Job) -> &'static str {
    match (full_reuse_fix(job), job_reach(job)) {
        (Some(fix), _) => fix,
        (None, None) => "use fewer frames (render the animation as several jobs) or a larger patch_size",
        (None, Some(_)) => "use a smaller --batch-size or a larger patch_size",
    }
}

/// The most frames a batch of `batch_paths` consecutive path ids deposits into (its partial
/// sums' span, `Renderer::frame_span`): the positions it starts from, widened by what their
/// paths reach (none for classical, the window for windowed reuse, every frame for full reuse).
pub fn batch_span(job: &Job, batch_paths: u64) -> usize {
    let n = job.frames();
    let positions = (batch_paths.div_ceil(job.paths).saturating_add(1)).min(n as u64) as usize;
    let reach = match job.method {
        Method::Classical => 0,
        // `auto` may choose full reuse: its span bounds every choice's.
        Method::Reuse => job.reuse_window.frames().map_or(n, |w| (w as usize).min(n)),
    };
    (positions + 2 * reach).min(n)
}

/// How many copies of one held frame a coordinator's ledger may keep for `identities` worker
/// keys (`relight_cluster::ledger`: per shard its results' sum frame by frame, the keys in at
/// most [`LEDGER_SHARDS`] shards): one per shard, and never more than the batches covering it
/// (each batch is in one shard).
pub fn ledger_subtotals(job: &Job, batch_paths: u64, identities: usize) -> u128 {
    let shards = identities.min(LEDGER_SHARDS) as u128;
    let span = batch_span(job, batch_paths) as u128;
    let covering = (span * job.paths.max(1) as u128).div_ceil(batch_paths.max(1) as u128).max(1);
    shards.min(covering)
}

/// How one process of a run holds sums and pictures.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Holder {
    /// Threads tracing, each with partial sums of its own.
    pub threads: usize,
    /// Path ids per batch (the span of a partial sum follows from it, [`batch_span`]).
    pub batch_paths: u64,
    /// Whether it holds the whole sum besides its threads' partials.
    pub sum: bool,
    /// Results it receives at once (a coordinator: `service::MAX_CONCURRENT_SUBMITS`).
    pub receiving: usize,
    /// Whether it draws the job's pictures.
    pub pictures: bool,
    /// Worker identities whose revocable results it keeps besides the sum (a coordinator's
    /// ledger, in at most [`LEDGER_SHARDS`] shards), each shard up to the frames the sum holds.
    pub ledger_identities: usize,
}

/// What a run holds on this machine: its main process and its local workers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Run {
    pub main: Holder,
    pub local_workers: usize,
    pub worker: Holder,
}

impl Run {
    /// One process that traces `total_paths` on `threads` threads in batches of `batch_paths`:
    /// the first batch's partial sums become the sum, so it holds one more only with more batches.
    pub fn in_process(threads: usize, batch_paths: u64, total_paths: u64) -> Run {
        let sum = batch_paths < total_paths;
        let main = Holder { threads, batch_paths, sum, receiving: 0, pictures: true, ledger_identities: 0 };
        Run { main, ..Run::default() }
    }

    /// A worker: the scene, and partial sums of `threads` threads plus the result it uploads
    /// and that result's encoded copy.
    pub fn worker(threads: usize, batch_paths: u64) -> Run {
        Run { main: Holder { threads: threads + 2, batch_paths, ..Holder::default() }, ..Run::default() }
    }

    /// The least any run holds: the scene alone.
    pub fn scene_only() -> Run {
        Run::default()
    }
}

/// The machine's memory available to a run, and where that figure comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Memory {
    pub bytes: u64,
    pub source: &'static str,
}

impl Memory {
    /// `RELIGHT_MEMORY_LIMIT` (bytes, or with a K/M/G/T suffix, binary) if set; else the least
    /// of Linux's `MemAvailable` and the cgroup's `memory.max` less `memory.current` (a
    /// container's limit); else [`DEFAULT_MEMORY_LIMIT`].
    pub fn available() -> Memory {
        if let Some(bytes) = std::env::var("RELIGHT_MEMORY_LIMIT").ok().and_then(|v| parse_bytes(&v)) {
            return Memory { bytes, source: "RELIGHT_MEMORY_LIMIT" };
        }
        let system = meminfo_available().map(|bytes| Memory { bytes, source: "available on this machine" });
        let cgroup = cgroup_available().map(|bytes| Memory { bytes, source: "left under this container's memory.max" });
        match (system, cgroup) {
            (Some(a), Some(b)) => std::cmp::min_by_key(a, b, |m| m.bytes),
            (a, b) => a.or(b).unwrap_or(Memory { bytes: DEFAULT_MEMORY_LIMIT, source: "relight's default limit" }),
        }
    }
}

/// `123`, `64K`, `512M`, `2G`, `1T` (binary units; a trailing `iB` or `B` is allowed).
pub fn parse_bytes(text: &str) -> Option<u64> {
    let text = text.trim();
    let digits = text.trim_end_matches(|c: char| c.is_ascii_alphabetic());
    let unit = text[digits.len()..].to_ascii_uppercase();
    let shift = match unit.trim_end_matches("IB").trim_end_matches('B') {
        "" => 0,
        "K" => 10,
        "M" => 20,
        "G" => 30,
        "T" => 40,
        _ => return None,
    };
    digits.trim().parse::<u64>().ok()?.checked_mul(1 << shift)
}

fn meminfo_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    line.split_whitespace().nth(1)?.parse::<u64>().ok()?.checked_mul(1024)
}

fn cgroup_available() -> Option<u64> {
    let max: u64 = std::fs::read_to_string("/sys/fs/cgroup/memory.max").ok()?.trim().parse().ok()?;
    let current: u64 = std::fs::read_to_string("/sys/fs/cgroup/memory.current").ok()?.trim().parse().ok()?;
    Some(max.saturating_sub(current))
}

/// The patches a `patch_size` makes, checked against [`MAX_PATCHES`] before any is made; the
/// fix names the least `patch_size` that fits (cells per face fall with its square).
pub fn check_patch_count(job: &Job, patches: u128) -> Result<()> {
    if patches <= MAX_PATCHES as u128 {
        return Ok(());
    }
    let count = format!("{} patches, more than the {MAX_PATCHES} relight takes", large(patches));
    Err(match job.patch_size {
        Some(size) => {
            let least = size as f64 * (patches as f64 / MAX_PATCHES as f64).sqrt() * 1.05;
            InputError::key(
                &job.path,
                "patch_size",
                format!("{size} splits the scene into {count}: use {least:.2e} or more"),
            )
        }
        None => InputError::file(&job.scene_path, format!("{count}: use a scene with fewer faces")),
    })
}

/// One thing a run holds, what it is, the key that sets its size and the fix.
struct Part {
    bytes: u128,
    key: String,
    what: String,
    fix: String,
}

/// Checks that `job`, split into `patches` patches, fits `run` on a machine with `memory`: one
/// line naming the key of the largest thing held, its size, the total and the fix.
pub fn check(job: &Job, patches: u128, run: &Run, memory: Memory) -> Result<()> {
    check_patch_count(job, patches)?;
    let parts = parts(job, patches, run);
    let total: u128 = parts.iter().map(|p| p.bytes).sum();
    if total <= memory.bytes as u128 {
        return Ok(());
    }
    // The first of the largest: the sum before partial sums as large.
    let largest = parts.iter().reduce(|a, b| if b.bytes > a.bytes { b } else { a }).expect("the scene is always held");
    Err(InputError::key(
        &job.path,
        &largest.key,
        format!(
            "{}: {} of the {} this run needs, more than the {} {}: {}",
            largest.what,
            human_bytes(largest.bytes),
            human_bytes(total),
            human_bytes(memory.bytes as u128),
            memory.source,
            largest.fix
        ),
    ))
}

/// The bytes of a process holding `holder` and the scene, part by part.
fn holder_parts(job: &Job, patches: u128, holder: &Holder, parts: &mut Vec<Part>) {
    let frames = job.frames() as u128;
    // Accumulators are per row: a patch, or each of its sides (`sides = "split"`).
    let rows = patches * job.sides.per_patch() as u128;
    let rows_are = if job.sides.per_patch() == 1 { "patches" } else { "rows (patch sides)" };
    let scene_key = if job.patch_size.is_some() { "patch_size" } else { "scene" };
    parts.push(Part {
        bytes: patches * SCENE_BYTES_PER_PATCH,
        key: scene_key.into(),
        what: format!("the scene's {patches} patches and their BVH"),
        fix: "use a larger patch_size or a scene with fewer faces".into(),
    });
    // Where full reuse holds every frame, every sum's fix is a window first.
    let full = full_reuse_fix(job);
    let key_or_window = |key: &str| full.map_or(key, |_| "reuse_window").to_string();
    let fix_or_window = |fix: &str| full.map_or_else(|| fix.to_string(), |window| format!("{window}, or {fix}"));
    if holder.sum {
        let held = frames_held(job, holder.batch_paths) as u128;
        let what = match held == frames {
            true => format!("the sum of {frames} frames x {rows} {rows_are} (x 3 channels x 8 bytes)"),
            false => {
                format!("the sum of the {held} frames of {frames} not yet final x {rows} {rows_are} (x 3 x 8 bytes)")
            }
        };
        parts.push(Part {
            bytes: rows * held * ACCUMULATOR_BYTES,
            key: key_or_window("light"),
            what,
            fix: frames_fix(job).into(),
        });
        if holder.ledger_identities > 0 {
            let identities = holder.ledger_identities;
            let subtotals = ledger_subtotals(job, holder.batch_paths, identities);
            parts.push(Part {
                bytes: subtotals * rows * held * ACCUMULATOR_BYTES,
                key: key_or_window("light"),
                what: format!(
                    "the ledger of {} shards of worker identities' results not yet final (up to {subtotals} \
                     subtotals of each of {held} frames x {rows} {rows_are} x 3 x 8 bytes)",
                    identities.min(LEDGER_SHARDS)
                ),
                fix: frames_fix(job).into(),
            });
        }
    }
    // One thread's sums no run can do without; then the other threads', and results received.
    let span = batch_span(job, holder.batch_paths) as u128;
    let sums = format!("{span} frames x {rows} {rows_are} (x 3 channels x 8 bytes)");
    let partial = |count: u128, key: String, what: String, fix: String| Part {
        bytes: count * rows * span * ACCUMULATOR_BYTES,
        key,
        what,
        fix,
    };
    if holder.threads > 0 {
        parts.push(partial(
            1,
            key_or_window("light"),
            format!("the sums of {sums} a thread holds"),
            frames_fix(job).into(),
        ));
    }
    if holder.threads > 1 {
        let more = holder.threads as u128 - 1;
        let fix = fix_or_window("use fewer --threads (each holds sums of its own)");
        parts.push(partial(
            more,
            key_or_window("--threads"),
            format!("the sums of {sums} {more} more threads hold"),
            fix,
        ));
    }
    if holder.receiving > 0 {
        // Results received at once are bounded by bytes too (`service::RECEIVE_BUDGET_MIB`), but
        // one is always received, however large.
        let result = rows * span * ACCUMULATOR_BYTES;
        let count = (holder.receiving as u128).min((RECEIVE_BYTES / result.max(1)).max(1));
        let what = format!("{count} results of {sums} received at once");
        let fix = fix_or_window("use a smaller --batch-size (a result is held whole)");
        parts.push(partial(count, key_or_window("--batch-size"), what, fix));
    }
    if let Some(camera) = job.camera.as_ref().filter(|_| holder.pictures) {
        let pixels = camera.width as u128 * camera.height as u128;
        // The first frames' pictures until the exposure is known, and one more being written.
        let held = frames.min(EXPOSURE_FRAMES as u128 + 1);
        parts.push(Part {
            bytes: pixels * (VIEW_BYTES_PER_PIXEL + held * FRAME_BYTES_PER_PIXEL),
            key: "camera".into(),
            what: format!("{frames} pictures of {} x {} pixels ({held} held at once)", camera.width, camera.height),
            fix: "use a smaller camera.width and camera.height, or fewer frames".into(),
        });
    }
}

/// A count as people read it: exact up to a billion, else to three digits (`1.68e20`).
fn large(count: u128) -> String {
    if count < 1_000_000_000 {
        count.to_string()
    } else {
        format!("{:.2e}", count as f64)
    }
}

fn parts(job: &Job, patches: u128, run: &Run) -> Vec<Part> {
    let mut parts = Vec::new();
    holder_parts(job, patches, &run.main, &mut parts);
    if run.local_workers > 0 {
        let mut each = Vec::new();
        holder_parts(job, patches, &run.worker, &mut each);
        let workers = run.local_workers as u128;
        parts.push(Part {
            bytes: workers * each.iter().map(|p| p.bytes).sum::<u128>(),
            key: "--local-workers".into(),
            what: format!("{workers} local workers (each the scene and {} partial sums)", run.worker.threads),
            fix: "use fewer --local-workers or --threads".into(),
        });
    }
    parts
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(extra: &str, light: &str) -> Job {
        let text = format!(
            "scene = \"room.obj\"\npaths = 1000\n{extra}\n[light]\nu = [0.2, 0, 0]\nv = [0, 0, 0.2]\n\
             power = [1, 1, 1]\n{light}\n"
        );
        Job::parse(std::path::Path::new("job.toml"), &text).unwrap()
    }

    const GIB: u64 = 1 << 30;

    #[test]
    fn sizes_follow_the_documented_formulas() {
        let long = job("", "path = { from = [0, 0, 0], to = [1, 0, 0], frames = 100000 }");
        let run = Run::in_process(1, 1000, 1000 * 100_000);
        // 1,000,000 patches x 100,000 frames x 24 bytes = 2.2 TiB for the sum, as much for the
        // partial sums of a batch of full reuse, and 610 MiB for the scene.
        let e = check(&long, 1_000_000, &run, Memory { bytes: 64 * GIB, source: "test" }).unwrap_err().to_string();
        assert!(e.starts_with("job.toml: key `reuse_window`: the sum of 100000 frames x 1000000 patches"), "{e}");
        assert!(
            e.contains("(x 3 channels x 8 bytes): 2.2 TiB of the 4.4 TiB this run needs, more than the 64 GiB test"),
            "{e}"
        );
        assert!(e.ends_with(": reuse_window = \"auto\" may choose full reuse, and full reuse holds every frame's sum at once: use reuse_window = 4 (frames then stream out as they are final)"), "{e}");
        let full = job("reuse_window = \"full\"", "path = { from = [0, 0, 0], to = [1, 0, 0], frames = 100000 }");
        let e = check(&full, 1_000_000, &run, Memory { bytes: 64 * GIB, source: "test" }).unwrap_err().to_string();
        assert!(e.ends_with("GiB test: full reuse holds every frame's sum at once: use reuse_window = 4 (frames then stream out as they are final)"), "{e}");
        assert!(check(&long, 10, &run, Memory { bytes: 64 * GIB, source: "test" }).is_ok());
        // With a window the frames stream: the sum holds two batches' spans (2 x (2 + 8) frames),
        // 458 MiB, a thread 229 MiB, the scene 610 MiB.
        let windowed = job("reuse_window = 4", "path = { from = [0, 0, 0], to = [1, 0, 0], frames = 100000 }");
        assert_eq!(frames_held(&windowed, 1000), 20);
        assert!(check(&windowed, 1_000_000, &run, Memory { bytes: 2 * GIB, source: "test" }).is_ok());
        let e = check(&windowed, 1_000_000, &run, Memory { bytes: GIB, source: "test" }).unwrap_err().to_string();
        assert!(e.contains("the scene's 1000000 patches"), "{e}");
        let small = job("", "positions = [[0, 0, 0]]");
        let threads = check(&small, 1_000_000, &Run::in_process(64, 1000, 1000), Memory { bytes: GIB, source: "test" });
        assert!(threads.unwrap_err().to_string().contains(
            "key `--threads`: the sums of 1 frames x 1000000 patches (x 3 channels x 8 bytes) 63 more threads hold"
        ));
    }

    /// A coordinator's ledger is counted: per shard up to the held frames' sum, so a run whose
    /// sum fits alone is refused naming the ledger when the shards' subtotals do not.
    #[test]
    fn the_ledger_of_revocable_results_is_counted() {
        let windowed = job("reuse_window = 4", "path = { from = [0, 0, 0], to = [1, 0, 0], frames = 100000 }");
        let coordinator = |identities| Run {
            main: Holder { batch_paths: 1000, sum: true, ledger_identities: identities, ..Holder::default() },
            ..Run::default()
        };
        // 1,000,000 patches: the scene 610 MiB, the sum of 20 held frames 458 MiB.
        let memory = Memory { bytes: 1200 << 20, source: "test" };
        assert!(check(&windowed, 1_000_000, &coordinator(0), memory).is_ok());
        let e = check(&windowed, 1_000_000, &coordinator(2), memory).unwrap_err().to_string();
        // A batch of one position spans 10 frames, 10 batches cover a frame: one copy per shard.
        assert_eq!((ledger_subtotals(&windowed, 1000, 2), ledger_subtotals(&windowed, 1000, 9)), (2, 4));
        let most = "(up to 2 subtotals of each of 20 frames x 1000000 patches x 3 x 8 bytes): 915.5 MiB of the";
        assert!(
            e.contains("the ledger of 2 shards of worker identities' results not yet final") && e.contains(most),
            "{e}"
        );
        // Full reuse: one span, a subtotal per identity; classical: the batches covering a frame.
        let full = job("", "positions = [[0, 0, 0], [1, 0, 0]]");
        assert_eq!((ledger_subtotals(&full, 500, 2), ledger_subtotals(&full, 500, 9)), (2, 4));
        // However many keys, at most one subtotal per shard of a full-reuse span.
        assert_eq!((ledger_subtotals(&full, 10, 3), ledger_subtotals(&full, 10, 1000)), (3, LEDGER_SHARDS as u128));
        let classical = job("method = \"classical\"", "positions = [[0, 0, 0], [1, 0, 0]]");
        assert_eq!(ledger_subtotals(&classical, 1000, 8), 2);
    }

    #[test]
    fn a_batch_spans_its_positions_and_their_reach() {
        let frames = "path = { from = [0, 0, 0], to = [1, 0, 0], frames = 50 }";
        assert_eq!(batch_span(&job("method = \"classical\"", frames), 1000), 2);
        assert_eq!(batch_span(&job("method = \"classical\"", frames), 50_000), 50);
        assert_eq!(batch_span(&job("reuse_window = 3", frames), 2500), 4 + 6);
        assert_eq!(batch_span(&job("", frames), 1), 50);
    }

    #[test]
    fn too_many_patches_name_the_least_patch_size_that_fits() {
        let e = check_patch_count(&job("patch_size = 1e-4", "positions = [[0, 0, 0]]"), 3 * 10u128.pow(13));
        let message = e.unwrap_err().to_string();
        assert!(message.starts_with("job.toml: key `patch_size`: 0.0001 splits the scene into 3.00e13 patches"));
        assert!(message.contains("more than the 20000000 relight takes: use 1.29e-1 or more"), "{message}");
    }

    #[test]
    fn byte_counts_parse_with_binary_units() {
        assert_eq!(parse_bytes("123"), Some(123));
        assert_eq!(parse_bytes("64M"), Some(64 << 20));
        assert_eq!(parse_bytes("2GiB"), Some(2 << 30));
        assert_eq!(parse_bytes("1 T"), Some(1 << 40));
        assert_eq!(parse_bytes("lots"), None);
    }
}
