//! The progress bar of long runs: paths done, rays/s, ETA (indicatif, on stderr).

use relight_engine::Progress;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

pub struct ProgressBar {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ProgressBar {
    /// Starts a thread that redraws the bar from `progress` until [`ProgressBar::finish`].
    pub fn start(total: u64, progress: Arc<Progress>) -> ProgressBar {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let bar = indicatif::ProgressBar::new(total);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} paths  {msg}  ETA {eta}",
                )
                .expect("the template is valid"),
            );
            let start = Instant::now();
            loop {
                let done = flag.load(Ordering::Relaxed);
                let paths = progress.paths.load(Ordering::Relaxed);
                let rays = progress.rays.load(Ordering::Relaxed);
                let seconds = start.elapsed().as_secs_f64().max(1e-9);
                bar.set_position(paths);
                bar.set_message(format!("{:.2} M rays/s", rays as f64 / seconds / 1e6));
                if done {
                    bar.finish();
                    break;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
        });
        ProgressBar { stop, thread: Some(thread) }
    }

    pub fn finish(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Runs `work` with a fresh [`Progress`] to count into, drawn as a bar of `total` paths while it
/// runs when `show`.
pub fn shown<T>(total: u64, show: bool, work: impl FnOnce(&Progress) -> T) -> T {
    let progress = Arc::new(Progress::default());
    let bar = show.then(|| ProgressBar::start(total, progress.clone()));
    let result = work(&progress);
    if let Some(bar) = bar {
        bar.finish();
    }
    result
}
