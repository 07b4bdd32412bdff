//! The batches a worker holds, in order: leased ahead, tracing, uploading.

use relight_engine::{Partial, Renderer};
use relight_proto::v1::Batch;
use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use tokio::task::JoinHandle;
use tonic::Status;

/// A batch's upload: whether the coordinator took its result.
pub type Upload = Pin<Box<dyn Future<Output = Result<bool, Status>> + Send>>;

/// The batches a worker holds, in order: leased ahead (`queue`), tracing (at most one, on the
/// pool) and uploading (at most one, while the next traces). Holding one leased ahead starts
/// the next trace the moment one ends, with no lease round trip between them; uploading while
/// the next traces keeps the cores busy through the upload. At most `most + 1` batches are
/// held (`most` for tracing, one uploading); the coordinator caps them too.
pub struct Pipeline {
    renderer: Arc<Renderer>,
    pool: Arc<rayon::ThreadPool>,
    /// Batches held for tracing at once: the one tracing and those leased ahead.
    most: usize,
    pub queue: VecDeque<Batch>,
    pub tracing: Option<(u64, JoinHandle<Partial>)>,
    pub upload: Option<(u64, Upload)>,
}

impl Pipeline {
    pub fn new(renderer: Arc<Renderer>, pool: Arc<rayon::ThreadPool>, most: usize) -> Pipeline {
        assert!(most >= 1, "a worker holds at least the batch it traces");
        Pipeline { renderer, pool, most, queue: VecDeque::new(), tracing: None, upload: None }
    }

    /// Starts tracing the next leased batch if none is tracing.
    pub fn start_next(&mut self) {
        if self.tracing.is_some() {
            return;
        }
        if let Some(batch) = self.queue.pop_front() {
            let (r, p) = (self.renderer.clone(), self.pool.clone());
            let handle = tokio::task::spawn_blocking(move || p.install(|| r.trace_range(batch.start..batch.end, None)));
            self.tracing = Some((batch.id, handle));
        }
    }

    /// How many more batches to lease.
    pub fn room(&self) -> usize {
        self.most.saturating_sub(self.queue.len() + self.tracing.is_some() as usize)
    }

    /// The ids of the batches held, for the coordinator to renew their leases.
    pub fn held(&self) -> Vec<u64> {
        let (uploading, tracing) = (self.upload.iter().map(|(id, _)| *id), self.tracing.iter().map(|(id, _)| *id));
        uploading.chain(tracing).chain(self.queue.iter().map(|b| b.id)).collect()
    }

    /// Drops leased-ahead batches that others have finished (a batch tracing runs on).
    pub fn cancel(&mut self, cancelled: &[u64]) {
        self.queue.retain(|batch| !cancelled.contains(&batch.id));
    }

    pub fn is_idle(&self) -> bool {
        self.tracing.is_none() && self.upload.is_none() && self.queue.is_empty()
    }
}

/// The batch that finishes tracing, and its partial (pending forever if none is tracing).
/// Free functions of one field each, so that a `select!` can wait on both at once.
pub async fn traced(tracing: &mut Option<(u64, JoinHandle<Partial>)>) -> Result<(u64, Partial), Status> {
    let Some((id, handle)) = tracing.as_mut() else { return std::future::pending().await };
    let (id, partial) = (*id, handle.await);
    *tracing = None;
    Ok((id, partial.map_err(|e| Status::internal(format!("tracing failed: {e}")))?))
}

/// Whether the upload in flight was taken (pending forever if none is in flight).
pub async fn uploaded(upload: &mut Option<(u64, Upload)>) -> Result<bool, Status> {
    let taken = match upload.as_mut() {
        Some((_, in_flight)) => in_flight.await,
        None => std::future::pending().await,
    };
    *upload = None;
    taken
}
