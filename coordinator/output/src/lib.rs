//! The files a render writes: `radiosity.npy`, `frames/frame.NNNN.{exr,png}`, `run.json`.
//!
//! - [`npy`], [`image`]: their formats; [`writer`]: each frame's outputs as it is final
//!   (`FrameWriter`); [`write_atomic`]: `run.json` (and checkpoints) written whole or not at all.

pub mod image;
pub mod npy;
pub mod writer;

pub use writer::FrameWriter;

use relight_engine::plan::PlanReport;
use serde::Serialize;
use std::path::Path;

/// Wall-clock seconds per phase.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Timings {
    pub total: f64,
    pub load: f64,
    pub bvh_build: f64,
    pub trace: f64,
    pub output: f64,
}

/// The contents of `run.json` (and of `--json` on stdout).
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    pub engine_version: &'static str,
    pub job: String,
    pub method: &'static str,
    pub walk: &'static str,
    pub seed: u64,
    pub frames: usize,
    pub patches: usize,
    /// `"one"` (a value per patch) or `"split"` (a value per side), the job's `sides`; `rows`
    /// is the second axis of `radiosity.npy` and `patch_rows` says which row is which.
    pub sides: &'static str,
    pub rows: usize,
    pub patch_rows: &'static str,
    /// N, paths per light position.
    pub paths: u64,
    /// n * N path ids traced.
    pub total_paths: u64,
    pub batch_size: u64,
    pub rays_nearest: u64,
    pub rays_shadow: u64,
    pub rays_escaped: u64,
    pub truncated_paths: u64,
    /// Hits (deposits) per path, `l` measured.
    pub mean_path_length: f64,
    /// Area-weighted mean reflectance and `l = 1 / (1 - rho_mean)`.
    pub mean_reflectance: f64,
    pub expected_path_length: f64,
    /// Paper (8): `l n / (l + n - 1)` with the measured `l`.
    pub expected_reuse_speedup: f64,
    pub rays_per_second: f64,
    pub threads: usize,
    pub wall_seconds: Timings,
    /// Peak resident memory of this process, MiB (Linux `VmHWM`; absent elsewhere).
    pub peak_rss_mib: Option<f64>,
    /// Reuse only: mixture overlap per frame (pilot of 256 paths per position) and the
    /// predicted equal-error gain over classical per frame; warnings where reuse is weak.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub mixture_overlap: Vec<f64>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub predicted_reuse_gain: Vec<f64>,
    /// `qmc` or `mc`.
    pub sampling: &'static str,
    /// The job's `reuse_window` (`auto`, `full` or W) and, with `auto`, what the pilot chose
    /// (`classical`, `full` or W: the run is that) and every candidate's predicted equal-time
    /// efficiency over classical.
    pub reuse_window: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reuse_window_chosen: Option<String>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub reuse_window_candidates: Vec<WindowCandidate>,
    /// The job's `continuations` (`auto` or S), the number the run used (walks continued from
    /// each first hit) and, with `auto` on reuse, every S's predicted error^2 x time gain over 1.
    pub continuations: String,
    pub continuations_used: u32,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub continuations_candidates: Vec<ContinuationsCandidate>,
    pub warnings: Vec<String>,
    /// The exposure the PNG frames were tone-mapped with (their linear values are scaled by it
    /// before the sRGB curve; when the job has a camera): from the first `writer::EXPOSURE_FRAMES`
    /// frames. The viewer (`relight view`) starts from it, so its view from the job's camera
    /// matches them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub png_exposure: Option<f32>,
    /// How the job was cut into batches and why (`relight_engine::plan`).
    pub plan: PlanReport,
    /// Present when the run went through the cluster (`serve`, `--local-workers`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cluster: Option<ClusterReport>,
}

/// A reuse window `auto` weighed, and its predicted equal-time efficiency over classical.
#[derive(Clone, Debug, Serialize)]
pub struct WindowCandidate {
    pub window: String,
    pub predicted_gain: f64,
}

/// A number of continuations `auto` weighed, and its predicted gain over one.
#[derive(Clone, Debug, Serialize)]
pub struct ContinuationsCandidate {
    pub continuations: u32,
    pub predicted_gain: f64,
}

/// What a finished serve reports besides the sum (in `run.json` as `cluster`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct ClusterReport {
    pub batches: usize,
    pub resumed_batches: usize,
    /// Frames already written when the run resumed.
    pub resumed_frames: usize,
    /// The most frames whose sums the coordinator held at once.
    pub peak_frames_held: usize,
    pub expired_leases: u64,
    pub refused_results: u64,
    pub duplicate_results: u64,
    pub merge_seconds: f64,
    pub received_bytes: u64,
    /// Received bytes beyond one copy of each merged result: results sent again (after a lost
    /// lease, a reset connection or a retry), duplicates and refusals.
    pub resent_bytes: u64,
    pub trace_seconds: f64,
    /// Seconds the outputs took after the last batch (frames are written as they are final).
    pub output_seconds: f64,
    pub merged_batches: u64,
    pub bytes_per_batch: f64,
    pub merge_seconds_per_batch: f64,
    /// CPU seconds of the coordinator process and of its local workers (Linux; else absent).
    pub coordinator_cpu_seconds: Option<f64>,
    pub local_workers_cpu_seconds: Option<f64>,
    /// The coordinator's CPU seconds split: before it served a lease (the job, the scene, the BVH,
    /// the pilot and the cost probe, the outputs' headers), its results' receive path (decode,
    /// digest, checks, merge: the threads' CPU time there; the kernel's network and the RPC
    /// framing are not in it), and the batches it traced itself to verify results (audits no
    /// worker of another identity took, and disputes).
    pub startup_cpu_seconds: Option<f64>,
    pub results_cpu_seconds: f64,
    pub audit_cpu_seconds: f64,
    pub local_workers: usize,
    pub verification: VerificationReport,
}

/// What the cluster verified and what it trusted (docs/reliability.md, "Verified results").
#[derive(Clone, Debug, Default, Serialize)]
pub struct VerificationReport {
    /// Each worker identity's first results re-traced by another, and the chance of any later one.
    pub probation: u64,
    pub audit_rate: f64,
    /// Most audits probation and sampling could open (the cost bound: a share of the batches).
    pub max_audits: u64,
    /// Audits opened; closed by a worker of another identity with equal bits; traced by the
    /// coordinator itself (disputes, and audits no other identity could take); disputes.
    pub audits: u64,
    pub confirmed_by_workers: u64,
    pub traced_by_coordinator: u64,
    pub disputes: u64,
    /// Identities caught returning wrong results, and batches taken out of the sum for them.
    pub caught_identities: u64,
    pub revoked_batches: u64,
    /// Of those, batches partly written when taken back (counted by this coordinator process:
    /// their first frames were written and stay final; traced again, they add their held frames).
    pub revoked_partly_written: u64,
    /// Results in the sum that no second trace checked: trusted on their identity's audits.
    pub unchecked_results: u64,
    /// Batches trusted only for having been restored from a checkpoint (0 since checkpoint
    /// format 06, whose batches keep their authors and audits).
    pub resumed_batches_trusted: usize,
}

pub fn write_summary(out: &Path, summary: &RunSummary) -> Result<(), String> {
    let text = serde_json::to_string_pretty(summary).expect("the summary serialises");
    write_atomic(&out.join("run.json"), format!("{text}\n").as_bytes())
}

/// Writes a file atomically: a temporary file, fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), String> {
    write_atomic_with(path, |file| std::io::Write::write_all(file, bytes))
}

/// [`write_atomic`] with the contents streamed by `write` through a buffer.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<(), String> {
    let tmp = path.with_extension("tmp");
    let result = (|| {
        let mut file = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
        write(&mut file)?;
        let file = file.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| format!("{}: cannot write: {e}", path.display()))
}

/// Peak resident set size of this process in MiB, from /proc/self/status (Linux).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}
