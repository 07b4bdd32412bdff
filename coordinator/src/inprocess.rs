//! The in-process render: the job's batches in frame order on a pool (each spread over every
//! thread), every frame written by a writer thread as soon as it is final. A bounded queue lies
//! between them, so frames waiting to be written are few, and the trace waits if writing lags.

use crate::progress;
use relight_engine::rolling::FinalFrames;
use relight_engine::{render, Job, Renderer, TraceStats};
use relight_output::FrameWriter;
use std::path::Path;
use std::time::Instant;

/// Groups of final frames waiting for the writer at most (each a batch's worth).
const WRITER_QUEUE: usize = 1;

/// A finished in-process render: its counters, trace seconds (waits on the writer included), the
/// seconds the writer took after the trace, and the PNG exposure (with a camera); its outputs are
/// written.
pub struct Rendered {
    pub stats: TraceStats,
    pub trace_seconds: f64,
    pub output_seconds: f64,
    pub png_exposure: Option<f32>,
}

/// Renders `job` into `out` on `threads` threads in batches of `batch_size` path ids.
pub fn render(
    renderer: &Renderer,
    job: &Job,
    out: &Path,
    threads: usize,
    batch_size: u64,
    show_progress: bool,
) -> Result<Rendered, String> {
    let mut writer = FrameWriter::create(out, renderer, job.camera.as_ref())?;
    std::thread::scope(|scope| {
        let (queue, frames) = std::sync::mpsc::sync_channel::<FinalFrames>(WRITER_QUEUE);
        let writing = scope.spawn(move || -> Result<FrameWriter, String> {
            for finals in frames {
                writer.write(&finals)?;
            }
            Ok(writer)
        });
        let traced = progress::shown(renderer.total_paths(), show_progress, |counts| {
            let mut emit = |finals| queue.send(finals).map_err(|_| "the frame writer stopped".to_string());
            render::stream(renderer, threads, batch_size, counts, &mut emit)
        });
        drop(queue);
        let traced_at = Instant::now();
        // A writer's failure explains why the trace could not hand it frames: report it first.
        let writer = writing.join().map_err(|_| "the frame writer panicked".to_string())??;
        let (stats, trace_seconds) = traced?;
        let png_exposure = writer.finish()?;
        Ok(Rendered { stats, trace_seconds, output_seconds: traced_at.elapsed().as_secs_f64(), png_exposure })
    })
}
