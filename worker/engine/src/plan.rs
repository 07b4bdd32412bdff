//! Plans that fit the farm: how many path ids a batch gets by default, from what a pilot measured.
//!
//! A batch's result is `rows x span x 3` values (a row per patch, or per side) whatever its length, so its cost to whoever
//! sums it is fixed while its trace time grows with its paths. The default batch size:
//! - takes about a target time: [`TARGET_THREAD_SECONDS`] of one worker thread in a cluster (the
//!   pilot's seconds per path measure it), so a long job keeps any number of worker threads busy,
//!   and at most a [`MIN_BATCHES`]-th of the job, so a short one still spreads over a farm;
//! - is at least what keeps the summer's cost per result (values x measured seconds per value)
//!   under [`MAX_OVERHEAD`] of the trace time it represents ([`MAX_RESULT_OVERHEAD`] for a
//!   cluster's coordinator);
//! - is at most what keeps a batch's span within [`BATCH_BYTES`] of accumulators (worker and
//!   coordinator memory) and a 16th of the memory available (`budget::max_span`), but never below
//!   two positions plus the window;
//! - is a whole number of positions when it spans more than one (batches then never straddle a
//!   position, and their spans stay least).
//!
//! Where the bounds disagree, memory wins (the span), then the overhead, then the target. The
//! result never depends on the batch size, so neither the pilot's timing nor these choices can
//! change a bit; a checkpoint keeps the size chosen, and `--resume` reuses it.

use crate::accum::{add_values, Partial};
pub use crate::budget::{BATCH_BYTES, MAX_BATCHES};
use crate::rolling::RollingSum;
use crate::trace::{Renderer, Scratch};
use serde::Serialize;
use std::time::Instant;

/// Seconds of one worker thread a cluster batch should take.
pub const TARGET_THREAD_SECONDS: f64 = 20.0;
/// Wall seconds an in-process batch should take on all its threads.
pub const IN_PROCESS_SECONDS: f64 = 1.0;
/// A short job is still cut into at least this many batches (where the overhead bound allows).
pub const MIN_BATCHES: u64 = 64;
/// Most of a batch's trace time its result may cost whoever sums it in-process.
pub const MAX_OVERHEAD: f64 = 0.01;
/// Most of a batch's trace time its result may cost the coordinator: half of the 1 % the
/// coordinator may take of a cluster's CPU, the other half its start (scene, BVH, pilot), the
/// frames' outputs, the RPC framing and the kernel's network that the probe leaves out, and its
/// serving loop (docs/cluster-benchmark.md splits them).
pub const MAX_RESULT_OVERHEAD: f64 = 0.005;
/// Wall seconds the pilot traces for, at most, and the share of the job it may take.
const PILOT_SECONDS: f64 = 0.25;
const PILOT_SHARE: f64 = 0.01;
/// Positions the pilot samples.
const PILOT_POSITIONS: usize = 4;

/// What the pilot measured: one thread's seconds per path, on a deterministic sample (paths
/// `0, 1, ...` of a few positions spread over the animation), and the accumulators they filled.
pub struct Pilot {
    pub path_seconds: f64,
    pub paths: u64,
    /// The last sampled position's partial (a batch of one position's span).
    pub sample: Partial,
}

/// The plan chosen and why, as `run.json` records it.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PlanReport {
    pub batch_size: u64,
    pub batches: u64,
    /// Which bound set the size: `given`, `resumed`, `target time`, `job spread`, `whole job`,
    /// `overhead`, `threads busy`, `span cap`, `batch count cap`, `one batch` (full reuse in-process).
    pub bound: &'static str,
    /// Most frames a batch's result covers.
    pub max_span: usize,
    /// The pilot's seconds per path on one thread, and the summer's measured seconds per value.
    pub pilot_path_seconds: f64,
    pub value_seconds: f64,
    pub target_thread_seconds: f64,
    /// CPU seconds of the planning thread the pilot and the cost probe took (part of a run's start).
    pub pilot_cpu_seconds: f64,
    pub probe_cpu_seconds: f64,
}

/// Times paths of a few positions spread over the animation on this thread (the timing never
/// reaches a result).
pub fn pilot(renderer: &Renderer) -> Pilot {
    let (n, paths) = (renderer.frames(), renderer.settings.paths);
    let positions = n.min(PILOT_POSITIONS);
    let budget = PILOT_SECONDS;
    let most = ((renderer.total_paths() as f64 * PILOT_SHARE) as u64).max(16);
    let (mut seconds, mut traced) = (0.0, 0u64);
    let mut sample = None;
    for m in 0..positions {
        let j = ((2 * m + 1) * n / (2 * positions)) as u64;
        let ids = j * paths..(j + 1) * paths;
        let (offset, frames) = renderer.frame_span(&ids);
        let mut sums = Partial::zeroed_span(renderer.rows(), offset, frames);
        // The accumulators' pages are mapped before the clock starts: a batch's first deposits
        // into fresh pages cost it a page fault each, which its millions of paths repay and the
        // pilot's few thousand do not (the pilot of a fresh process, its accumulators 8 MB, read
        // 12.2 us per path, 2.7 times what the same thread's later pilots and trace read).
        std::hint::black_box(sums.values.as_mut_slice()).fill(0);
        let mut scratch = Scratch::default();
        let share = budget / positions as f64;
        let (start, cpu_start) = (Instant::now(), crate::cpu::thread_seconds());
        for id in ids.take((most / positions as u64).max(1) as usize) {
            renderer.trace_path(id, &mut sums, &mut scratch);
            traced += 1;
            if start.elapsed().as_secs_f64() >= share {
                break;
            }
        }
        // This thread's CPU time where the system keeps it: on a shared machine the wall clock
        // also counts the time other processes held the core (a pilot under load average 6 on 2
        // cores read 13.3 us per path where the workers spent 3.4 us of CPU).
        seconds += match (cpu_start, crate::cpu::thread_seconds()) {
            (Some(a), Some(b)) if b > a => b - a,
            _ => start.elapsed().as_secs_f64(),
        };
        sample = Some(sums);
    }
    Pilot { path_seconds: seconds / traced.max(1) as f64, paths: traced, sample: sample.expect("a job has a frame") }
}

/// Times of a measurement repeated: the least of this many (a shared machine preempts some),
/// within this many seconds (at least one run).
const PROBE_REPEATS: usize = 5;
const PROBE_SECONDS: f64 = 0.25;
/// Values a measurement of the cost per value works on at most (the sample's first patches).
const PROBE_VALUES: usize = 1 << 22;

/// The least seconds `measure` takes over [`PROBE_REPEATS`] runs on this thread: the cost of the
/// work itself, its CPU time where the system keeps it (the wall clock elsewhere). The wall clock
/// counts the time other processes held the core: under load average 10-15 on 2 cores the least
/// of five wall times read 22.8 ns per value where the coordinator's results then cost 7.0.
pub fn least_seconds(mut measure: impl FnMut()) -> f64 {
    let began = Instant::now();
    let mut least = f64::INFINITY;
    for _ in 0..PROBE_REPEATS {
        let start = Instant::now();
        let (cpu, ()) = crate::cpu::thread_seconds_of(&mut measure);
        let seconds = if cpu > 0.0 { cpu } else { start.elapsed().as_secs_f64() };
        least = least.min(seconds);
        if began.elapsed().as_secs_f64() > PROBE_SECONDS {
            break;
        }
    }
    least
}

/// The first patches of `sample`, at most [`PROBE_VALUES`] values: what a cost per value is
/// measured on (a million-patch batch's span is hundreds of MB; its cost per value is that of any
/// part as large as the caches).
pub fn probe_sample(sample: &Partial) -> Partial {
    let per_patch = (sample.frames * 3).max(1);
    let patches = (PROBE_VALUES / per_patch).clamp(1, sample.patches.max(1)).min(sample.patches);
    let values = sample.values[..patches * per_patch].to_vec();
    let (frames, frame_offset, stats) = (sample.frames, sample.frame_offset, sample.stats);
    Partial { patches, frames, frame_offset, values, stats, overflowed: false }
}

/// Seconds per value this process spends on a result it sums in-process: zeroing a partial,
/// merging it into another, and into a rolling sum (measured on `sample`).
pub fn merge_value_seconds(sample: &Partial) -> f64 {
    let sample = &probe_sample(sample);
    let (patches, frames) = (sample.patches, sample.frames);
    let seconds = least_seconds(|| {
        // The sample's span moved to frame 0 (a streaming sum holds no frames before a batch's),
        // and one frame more in the job, so the rolling sum keeps slabs as a streaming job's does.
        let mut copy = Partial::zeroed_span(patches, 0, frames);
        add_values(&mut copy.values, &sample.values);
        let mut rolling = RollingSum::new(patches, frames + 1, vec![(0, frames)]);
        rolling.merge(0, copy);
    });
    seconds / sample.values.len().max(1) as f64
}

/// Frames a batch of a windowed or classical job reaches on each side of its positions; `None`
/// where a batch reaches every frame ([`crate::budget::reach`]).
fn reach(renderer: &Renderer) -> Option<usize> {
    crate::budget::reach(renderer.settings.method, renderer.settings.window, renderer.frames())
}

/// The most frames a batch of `size` ids can reach (its partial's span, [`Renderer::frame_span`]):
/// the positions it can touch (a whole number where `size` is a multiple of `N`, one where it
/// divides `N`, else up to two more than whole) widened by the reach.
pub fn span_for(renderer: &Renderer, size: u64) -> usize {
    let (n, paths) = (renderer.frames() as u64, renderer.settings.paths);
    let Some(reach) = reach(renderer) else { return n as usize };
    let positions = if size % paths == 0 {
        size / paths
    } else if paths % size == 0 {
        1
    } else {
        size / paths + 2
    };
    (positions + 2 * reach as u64).min(n) as usize
}

/// The most frames a batch's span may cover ([`crate::budget::max_span`]).
pub fn max_span(renderer: &Renderer) -> usize {
    let memory = crate::budget::Memory::available();
    crate::budget::max_span(renderer.frames(), reach(renderer), renderer.rows() as u128, memory)
}

/// What a default batch size is chosen for.
pub struct Target {
    /// Seconds of one thread a batch should take.
    pub thread_seconds: f64,
    /// Seconds of one thread the summer spends per value of a batch's result.
    pub value_seconds: f64,
    /// Batches the job should at least be cut into.
    pub min_batches: u64,
    /// Paths a batch should at least have.
    pub min_paths: u64,
    /// Most of a batch's trace time its result may cost the summer.
    pub max_overhead: f64,
}

/// A cluster batch: about [`TARGET_THREAD_SECONDS`], the coordinator's cost per result (seconds
/// per value, which `value_seconds` measures on a result of the pilot's on the coordinator's own
/// result path) under [`MAX_RESULT_OVERHEAD`], and the job cut into at least `min_batches`
/// (never fewer than [`MIN_BATCHES`]: the verification asks for more when it knows its workers
/// before the run, so that their probation stays within its budget).
pub fn cluster_plan(renderer: &Renderer, min_batches: u64, value_seconds: impl FnOnce(&Partial) -> f64) -> PlanReport {
    let (pilot_cpu_seconds, pilot) = crate::cpu::thread_seconds_of(|| pilot(renderer));
    let (probe_cpu_seconds, value_seconds) = crate::cpu::thread_seconds_of(|| value_seconds(&pilot.sample));
    let target = Target {
        thread_seconds: TARGET_THREAD_SECONDS,
        value_seconds,
        min_batches: min_batches.max(MIN_BATCHES),
        min_paths: crate::trace::CHUNK,
        max_overhead: MAX_RESULT_OVERHEAD,
    };
    PlanReport { pilot_cpu_seconds, probe_cpu_seconds, ..batch_size(renderer, pilot.path_seconds, &target) }
}

/// An in-process batch: about [`IN_PROCESS_SECONDS`] on `threads` threads, at least 16 chunks per
/// thread (so none idles at a batch's end for long), and its fixed cost (every thread's partial
/// zeroed and merged, [`merge_value_seconds`] per value each) under [`MAX_OVERHEAD`]. Full reuse
/// holds every frame anyway: one batch, as before streaming (and no pilot).
pub fn in_process_plan(renderer: &Renderer, threads: usize) -> PlanReport {
    if reach(renderer).is_none() {
        let total = renderer.total_paths().max(1);
        return PlanReport {
            batch_size: total,
            batches: 1,
            bound: "one batch",
            max_span: renderer.frames(),
            ..Default::default()
        };
    }
    let pilot = pilot(renderer);
    let threads = threads.max(1) as u64;
    let target = Target {
        thread_seconds: IN_PROCESS_SECONDS * threads as f64,
        value_seconds: merge_value_seconds(&pilot.sample) * threads as f64,
        min_batches: 1,
        min_paths: 16 * threads * crate::trace::CHUNK,
        max_overhead: MAX_OVERHEAD,
    };
    batch_size(renderer, pilot.path_seconds, &target)
}

/// A batch size given (`--batch-size`) or kept by a checkpoint (`bound` says which), checked
/// against [`MAX_BATCHES`] (`budget::check_batches`).
pub fn given_plan(renderer: &Renderer, size: u64, bound: &'static str) -> Result<PlanReport, String> {
    let total = renderer.total_paths().max(1);
    crate::budget::check_batches(total, size)?;
    let batches = total.div_ceil(size.max(1));
    Ok(PlanReport { batch_size: size, batches, bound, max_span: span_for(renderer, size), ..Default::default() })
}

/// The batch size for `target`, given one thread's seconds per path (module docs: the bounds
/// and their order).
pub fn batch_size(renderer: &Renderer, path_seconds: f64, target: &Target) -> PlanReport {
    let (total, paths) = (renderer.total_paths().max(1), renderer.settings.paths);
    let path_seconds = path_seconds.max(1e-12);
    let base = (target.thread_seconds / path_seconds).max(1.0) as u64;
    let spread = total.div_ceil(target.min_batches.max(1));
    let (mut size, mut bound) = match (base <= spread, spread >= total) {
        (true, _) => (base, "target time"),
        (false, true) => (spread, "whole job"),
        (false, false) => (spread, "job spread"),
    };
    let least = least_for_overhead(renderer, path_seconds, target.value_seconds, target.max_overhead);
    if size < least {
        (size, bound) = (least, "overhead");
    }
    if size < target.min_paths {
        (size, bound) = (target.min_paths, "threads busy");
    }
    let span = max_span(renderer);
    let most = largest_within_span(renderer, span);
    if size > most {
        (size, bound) = (most, "span cap");
    }
    if size < total.div_ceil(MAX_BATCHES) {
        (size, bound) = (total.div_ceil(MAX_BATCHES), "batch count cap");
    }
    if size >= paths {
        size = size / paths * paths;
    }
    let size = size.clamp(1, total);
    PlanReport {
        batch_size: size,
        batches: total.div_ceil(size),
        bound,
        max_span: span_for(renderer, size),
        pilot_path_seconds: path_seconds,
        value_seconds: target.value_seconds,
        target_thread_seconds: target.thread_seconds,
        ..Default::default()
    }
}

/// The least batch size whose result costs at most `share` of its trace time:
/// `3 patches span(size) value_seconds <= share size path_seconds`. The span grows with
/// the size, so the least size is a fixed point, found by iterating from one path; where the cost
/// of a frame's values exceeds the trace of a position's paths no size meets it: the whole job.
fn least_for_overhead(renderer: &Renderer, path_seconds: f64, value_seconds: f64, share: f64) -> u64 {
    let total = renderer.total_paths().max(1);
    let per_span_frame = 3.0 * renderer.rows() as f64 * value_seconds / (share * path_seconds);
    let mut size = 1u64;
    for _ in 0..64 {
        let needed = (per_span_frame * span_for(renderer, size) as f64).ceil();
        if needed <= size as f64 {
            return size;
        }
        if needed >= total as f64 {
            return total;
        }
        size = needed as u64;
    }
    total
}

/// The largest batch size whose span is within `span` frames ([`crate::budget::largest_within_span`]).
fn largest_within_span(renderer: &Renderer, span: usize) -> u64 {
    crate::budget::largest_within_span(renderer.total_paths(), renderer.settings.paths, reach(renderer), span)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::job::Method;
    use crate::Bundle;

    fn renderer(method: Method, window: Option<u32>, frames: usize, paths: u64) -> Renderer {
        let bundle = Bundle::embedded();
        let mut job = bundle.job().unwrap();
        let pose = job.light.poses[0].clone();
        let centres = (0..frames).map(|_| job.light.exact_centres[0]).collect();
        job.light = crate::light::Light::with_exact_centres(vec![pose; frames], centres);
        let settings = crate::Settings { method, paths, window, auto_window: false, ..job.settings() };
        Renderer::new(bundle.scene(&job).unwrap(), job.light.clone(), settings)
    }

    /// The spans the closed form gives are at least every batch's real one, and equal for some.
    #[test]
    fn span_for_bounds_every_batch_span() {
        for (method, window) in [(Method::Classical, None), (Method::Reuse, Some(2)), (Method::Reuse, None)] {
            let r = renderer(method, window, 20, 100);
            for size in [1, 7, 50, 100, 130, 250, 300, 2000] {
                let spans = crate::render::plan(r.total_paths(), size).iter().map(|b| r.frame_span(b).1).max();
                let bound = span_for(&r, size);
                assert!(spans.unwrap() <= bound, "{method:?} {window:?} size {size}: {spans:?} > {bound}");
                assert!(spans.unwrap() + 1 >= bound || size % 100 == 0, "{method:?} size {size}: a loose bound");
            }
        }
    }

    /// The bounds in their order: a cheap-to-merge, slow-to-trace job gets the target time; a
    /// job whose results cost more than 1 % of any batch gets the span cap (memory first); full
    /// reuse in-process is one batch.
    #[test]
    fn sizes_follow_the_bounds() {
        let r = renderer(Method::Reuse, Some(2), 2000, 10_000);
        let target =
            Target { thread_seconds: 20.0, value_seconds: 1e-12, min_batches: 64, min_paths: 128, max_overhead: 0.01 };
        let plan = batch_size(&r, 1e-4, &target);
        assert_eq!((plan.bound, plan.batch_size), ("target time", 200_000));
        assert_eq!(plan.max_span, 20 + 4);
        let costly = Target { value_seconds: 1e-3, ..target };
        let plan = batch_size(&r, 1e-6, &costly);
        assert_eq!(plan.bound, "span cap");
        assert!(plan.max_span <= max_span(&r) && plan.batches > 1, "{plan:?}");
        let pricey = Target { value_seconds: 1e-9, ..target };
        let plan = batch_size(&r, 1e-6, &pricey);
        let values = 3.0 * r.rows() as f64 * plan.max_span as f64;
        assert!(values * 1e-9 <= 0.01 * plan.batch_size as f64 * 1e-6 * 1.0001, "{plan:?}");
        // Half the share, at least twice the least batch (the span grows with it).
        let dear = Target { thread_seconds: 1e-3, value_seconds: 5e-9, min_batches: 1, ..target };
        let (full, half) = (batch_size(&r, 1e-6, &dear), batch_size(&r, 1e-6, &Target { max_overhead: 0.005, ..dear }));
        assert!(full.bound == "overhead" && half.bound == "overhead", "{full:?} {half:?}");
        assert!(half.batch_size >= 2 * full.batch_size, "{full:?} {half:?}");
        assert_eq!(in_process_plan(&renderer(Method::Reuse, None, 40, 100), 2).batches, 1);
        assert!(given_plan(&r, 1, "given").is_err() && given_plan(&r, 100, "given").is_ok());
    }

    #[test]
    fn the_pilot_times_real_paths() {
        let r = renderer(Method::Reuse, Some(1), 10, 300);
        let pilot = pilot(&r);
        assert!(pilot.paths >= 4 && pilot.path_seconds > 0.0);
        assert!(pilot.sample.stats.hits > 0 && merge_value_seconds(&pilot.sample) > 0.0);
    }
}

#[cfg(test)]
mod measurement {
    use super::*;

    /// A measurement, not a test (timings never pass or fail): the pilot's first reading in a
    /// process against a batch's trace on one thread, the paper room (N = 500,000).
    /// `cargo test -p relight-engine --lib pilot_reads -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn pilot_reads_as_the_trace() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/paper/job.toml");
        let bundle = crate::Bundle::load(&path).unwrap();
        let mut job = bundle.job().unwrap();
        job.paths = 500_000;
        let r = crate::prepare(&bundle, &job).unwrap();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        for round in 0..3 {
            let pilot = pilot(&r);
            let (trace, partial) = pool.install(|| {
                let before = crate::cpu::process_seconds().unwrap();
                let partial = r.trace_range(3 * 500_000..3 * 500_000 + 100_000, None);
                (crate::cpu::process_seconds().unwrap() - before, partial)
            });
            let per_path = trace / partial.stats.paths as f64;
            eprintln!(
                "pilot {round}: {:.2} us per path, a batch's trace {:.2} us",
                pilot.path_seconds * 1e6,
                per_path * 1e6
            );
        }
    }
}
