//! Every conversion between wire messages and engine types, used by both ends: the coordinator
//! (`relight-cluster`'s service) and the worker (`relight-worker`'s client).
//!
//! - [`job_reply`] / [`job_of`]: a job as sent, `(Bundle, Job)` <-> [`JobReply`], checked
//!   against its content hash on arrival.
//! - [`Stats`] <-> [`TraceStats`] (`From` both ways).
//! - [`chunks`] / [`Assembly`]: a batch's [`Partial`] <-> its stream of [`ResultChunk`]s of at
//!   most [`MAX_CHUNK_VALUES`] values, reassembled and checked chunk by chunk.

use crate::v1::{JobReply, ResultChunk, Stats};
use crate::MAX_CHUNK_VALUES;
use relight_engine::identity::Identity;
use relight_engine::{Bundle, Job, Method, Overrides, Partial, TraceStats};

/// The job as the coordinator sends it: the bundle's texts, with the command-line settings
/// that replaced the job file's (`method`, `paths`, `seed`), the plan's batch size (a worker
/// sizes its memory by it), its path count and the run's identity, which a worker checks
/// against its own.
pub fn job_reply(bundle: &Bundle, job: &Job, batch_size: u64, total_paths: u64) -> JobReply {
    JobReply {
        content_hash: bundle.content_hash().to_vec(),
        job_path: bundle.job_path.display().to_string(),
        job_text: bundle.job_text.clone(),
        files: bundle.files.clone().into_iter().collect(),
        method: Some(job.method.name().to_string()),
        paths: Some(job.paths),
        seed: Some(job.seed),
        batch_size,
        total_paths,
        identity: Identity::of(bundle, job).to_text(),
    }
}

/// A job as a worker receives it: the bundle (verified against its content hash) and the
/// overrides to apply to the job it parses.
pub fn job_of(reply: &JobReply) -> Result<(Bundle, Overrides), String> {
    let bundle = Bundle {
        job_path: reply.job_path.clone().into(),
        job_text: reply.job_text.clone(),
        files: reply.files.clone().into_iter().collect(),
    };
    if bundle.content_hash().as_slice() != reply.content_hash.as_slice() {
        return Err("the job received does not match its content hash: refusing to trace it".into());
    }
    let method = reply.method.as_deref().map(str::parse::<Method>).transpose()?;
    Ok((bundle, Overrides { method, paths: reply.paths, seed: reply.seed }))
}

impl From<&TraceStats> for Stats {
    fn from(s: &TraceStats) -> Stats {
        Stats {
            paths: s.paths,
            rays_nearest: s.rays_nearest,
            rays_shadow: s.rays_shadow,
            hits: s.hits,
            escaped: s.escaped,
            truncated: s.truncated,
        }
    }
}

impl From<&Stats> for TraceStats {
    fn from(s: &Stats) -> TraceStats {
        TraceStats {
            paths: s.paths,
            rays_nearest: s.rays_nearest,
            rays_shadow: s.rays_shadow,
            hits: s.hits,
            escaped: s.escaped,
            truncated: s.truncated,
        }
    }
}

/// Splits a batch's partial into chunks of at most [`MAX_CHUNK_VALUES`] values (one, empty, if
/// it has none); the last carries the counters.
pub fn chunks(worker: u64, batch: u64, partial: &Partial) -> Vec<ResultChunk> {
    let pieces: Vec<&[u64]> = partial.values.chunks(MAX_CHUNK_VALUES).collect();
    let count = pieces.len().max(1) as u32;
    let chunk = |index: usize, values: &[u64]| ResultChunk {
        worker_id: worker,
        batch_id: batch,
        chunk_index: index as u32,
        chunk_count: count,
        patches: partial.patches as u64,
        frames: partial.frames as u64,
        frame_offset: partial.frame_offset as u64,
        offset: (index * MAX_CHUNK_VALUES) as u64,
        values: values.to_vec(),
        stats: None,
    };
    let mut out: Vec<ResultChunk> = pieces.iter().enumerate().map(|(i, values)| chunk(i, values)).collect();
    if out.is_empty() {
        out.push(chunk(0, &[]));
    }
    out.last_mut().expect("at least one chunk").stats = Some(Stats::from(&partial.stats));
    out
}

/// The shape a batch's result must have: every patch, over the frames the batch's paths reach.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    pub patches: usize,
    pub frame_offset: usize,
    pub frames: usize,
}

impl Shape {
    /// Accumulator values of a result of this shape.
    pub fn values(&self) -> usize {
        self.patches * self.frames * 3
    }
}

/// One result being received, checked chunk by chunk against the shape it must have: chunks
/// in order, of one worker and batch, no more values than the shape holds; then complete, with
/// counters. Which batches and workers may send results is the caller's to check.
pub struct Assembly {
    pub worker: u64,
    pub batch: u64,
    chunk_count: u32,
    next_chunk: u32,
    filled: usize,
    values: Vec<u64>,
    stats: Option<TraceStats>,
    shape: Shape,
}

impl Assembly {
    /// Starts from a stream's first chunk, for a batch whose result has `shape`.
    pub fn start(first: &ResultChunk, shape: Shape) -> Result<Assembly, String> {
        let (worker, batch) = (first.worker_id, first.batch_id);
        let given = (first.patches, first.frames, first.frame_offset);
        if given != (shape.patches as u64, shape.frames as u64, shape.frame_offset as u64) {
            return Err(format!(
                "result shape {} patches x {} frames from frame {}, batch {batch} covers {} x {} from frame {}",
                first.patches, first.frames, first.frame_offset, shape.patches, shape.frames, shape.frame_offset
            ));
        }
        let max_chunks = shape.values().div_ceil(MAX_CHUNK_VALUES).max(1) as u32;
        if first.chunk_count == 0 || first.chunk_count > max_chunks {
            return Err(format!("{} chunks: a result has 1 to {max_chunks}", first.chunk_count));
        }
        Ok(Assembly {
            worker,
            batch,
            chunk_count: first.chunk_count,
            next_chunk: 0,
            filled: 0,
            values: vec![0; shape.values()],
            stats: None,
            shape,
        })
    }

    /// Adds the next chunk (the first one too).
    pub fn add(&mut self, chunk: ResultChunk) -> Result<(), String> {
        if (chunk.worker_id, chunk.batch_id, chunk.chunk_count) != (self.worker, self.batch, self.chunk_count) {
            return Err("a result stream mixes batches, workers or chunk counts".into());
        }
        if chunk.chunk_index != self.next_chunk || chunk.offset as usize != self.filled {
            return Err(format!("chunk {} at offset {} out of order", chunk.chunk_index, chunk.offset));
        }
        if chunk.values.len() > MAX_CHUNK_VALUES || self.filled + chunk.values.len() > self.values.len() {
            return Err("a chunk carries more values than the result's shape".into());
        }
        self.values[self.filled..self.filled + chunk.values.len()].copy_from_slice(&chunk.values);
        self.filled += chunk.values.len();
        self.next_chunk += 1;
        if let Some(stats) = &chunk.stats {
            self.stats = Some(TraceStats::from(stats));
        }
        Ok(())
    }

    /// The partial, once every chunk and the counters have arrived.
    pub fn finish(self) -> Result<Partial, String> {
        if self.next_chunk != self.chunk_count || self.filled != self.values.len() {
            return Err(format!(
                "incomplete result: {} of {} chunks, {} of {} values",
                self.next_chunk,
                self.chunk_count,
                self.filled,
                self.values.len()
            ));
        }
        let stats = self.stats.ok_or("a result without counters")?;
        Ok(Partial {
            patches: self.shape.patches,
            frames: self.shape.frames,
            frame_offset: self.shape.frame_offset,
            values: self.values,
            stats,
            overflowed: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn partial(patches: usize, frame_offset: usize, frames: usize) -> Partial {
        let mut p = Partial::zeroed_span(patches, frame_offset, frames);
        for (i, v) in p.values.iter_mut().enumerate() {
            *v = (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        }
        p.stats = TraceStats { paths: 7, rays_nearest: 30, rays_shadow: 90, hits: 20, escaped: 3, truncated: 1 };
        p
    }

    fn reassembled(chunks: Vec<ResultChunk>, shape: Shape) -> Result<Partial, String> {
        let mut assembly = Assembly::start(&chunks[0], shape)?;
        for chunk in chunks {
            assembly.add(chunk)?;
        }
        assembly.finish()
    }

    /// Several chunks, one partial chunk, and an empty result: each comes back bit for bit.
    #[test]
    fn chunks_reassemble_to_the_same_partial() {
        for (patches, offset, frames) in [(MAX_CHUNK_VALUES / 3 + 5, 2, 3), (10, 0, 1), (0, 0, 4)] {
            let p = partial(patches, offset, frames);
            let shape = Shape { patches, frame_offset: offset, frames };
            let sent = chunks(4, 9, &p);
            assert_eq!(sent.len(), p.values.len().div_ceil(MAX_CHUNK_VALUES).max(1));
            let got = reassembled(sent, shape).unwrap();
            assert_eq!((got.values, got.stats), (p.values, p.stats), "{patches} x {frames}");
        }
    }

    #[test]
    fn wrong_shapes_missing_and_reordered_chunks_are_refused() {
        let p = partial(MAX_CHUNK_VALUES / 3 + 5, 0, 2);
        let shape = Shape { patches: p.patches, frame_offset: 0, frames: 2 };
        let sent = chunks(1, 2, &p);
        assert!(sent.len() >= 2);
        let other = Shape { frames: 3, ..shape };
        assert!(reassembled(sent.clone(), other).unwrap_err().contains("result shape"));
        assert!(reassembled(sent[..1].to_vec(), shape).unwrap_err().contains("incomplete"));
        let reordered: Vec<ResultChunk> = sent.iter().rev().cloned().collect();
        assert!(Assembly::start(&reordered[0], shape).unwrap().add(reordered[0].clone()).is_err());
        let mut no_counters = sent.clone();
        no_counters.last_mut().unwrap().stats = None;
        assert!(reassembled(no_counters, shape).unwrap_err().contains("counters"));
    }

    #[test]
    fn a_job_crosses_the_wire_and_a_changed_text_is_refused() {
        let bundle = Bundle::embedded();
        let mut job = bundle.job().unwrap();
        job.paths = 123;
        let mut reply = job_reply(&bundle, &job, 456);
        let (received, overrides) = job_of(&reply).unwrap();
        assert_eq!(received, bundle);
        assert_eq!(overrides, Overrides { method: Some(job.method), paths: Some(123), seed: Some(job.seed) });
        assert_eq!(reply.total_paths, 456);
        reply.job_text.push(' ');
        assert!(job_of(&reply).unwrap_err().contains("content hash"));
    }

    #[test]
    fn counters_cross_the_wire_unchanged() {
        let stats = partial(1, 0, 1).stats;
        assert_eq!(TraceStats::from(&Stats::from(&stats)), stats);
    }
}
