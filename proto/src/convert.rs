//! Every conversion between wire messages and engine types, used by both ends: the coordinator
//! (`relight-cluster`'s service) and the worker (`relight-worker`'s client).
//!
//! - [`job_reply`] / [`job_of`]: a job as sent, `(Bundle, Job)` <-> [`JobReply`], checked
//!   against its content hash on arrival.
//! - [`Stats`] <-> [`TraceStats`] (`From` both ways).
//! - [`chunks`] / [`Assembly`]: a batch's [`Partial`] <-> its stream of [`ResultChunk`]s of at
//!   most [`MAX_CHUNK_VALUES`] values in the block encoding of [`values`], reassembled, decoded
//!   and checked chunk by chunk, with the result's digest ([`Received`]).

use crate::v1::{JobReply, ResultChunk, Stats};
use crate::{values, MAX_CHUNK_VALUES};
use relight_engine::identity::Identity;
use relight_engine::{Bundle, Continuations, Job, Method, Overrides, Partial, Sampling, TraceStats};

/// The job as the coordinator sends it: the bundle's texts, with the command-line settings
/// that replaced the job file's (`method`, `paths`, `seed`, `sampling`, `continuations`), the plan's batch size (a worker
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
        sampling: Some(job.sampling.name().to_string()),
        continuations: Some(job.continuations.name()),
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
    let sampling = reply.sampling.as_deref().map(str::parse::<Sampling>).transpose()?;
    let continuations = reply.continuations.as_deref().map(str::parse::<Continuations>).transpose()?;
    Ok((bundle, Overrides { method, paths: reply.paths, seed: reply.seed, sampling, continuations }))
}

/// The counters in `TraceStats::to_words` order, as the wire's `Stats` has them.
impl From<&TraceStats> for Stats {
    fn from(s: &TraceStats) -> Stats {
        let [paths, rays_nearest, rays_shadow, hits, escaped, truncated] = s.to_words();
        Stats { paths, rays_nearest, rays_shadow, hits, escaped, truncated }
    }
}

impl From<&Stats> for TraceStats {
    fn from(s: &Stats) -> TraceStats {
        TraceStats::from_words([s.paths, s.rays_nearest, s.rays_shadow, s.hits, s.escaped, s.truncated])
    }
}

/// Splits a batch's partial into chunks of at most [`MAX_CHUNK_VALUES`] values (one, empty, if
/// it has none), each encoded as [`values`] says (continuing the previous chunk's
/// differences); the last carries the counters.
pub fn chunks(worker: u64, batch: u64, partial: &Partial) -> Vec<ResultChunk> {
    let pieces: Vec<&[u64]> = partial.values.chunks(MAX_CHUNK_VALUES).collect();
    let shape = ResultChunk {
        worker_id: worker,
        batch_id: batch,
        chunk_count: pieces.len().max(1) as u32,
        patches: partial.patches as u64,
        frames: partial.frames as u64,
        frame_offset: partial.frame_offset as u64,
        ..Default::default()
    };
    let mut encoder = values::Encoder::default();
    let mut out: Vec<ResultChunk> = pieces
        .iter()
        .enumerate()
        .map(|(i, values)| {
            let mut encoded = Vec::with_capacity(values.len() * 6);
            encoder.encode(values, &mut encoded);
            let (chunk_index, offset, count) = (i as u32, (i * MAX_CHUNK_VALUES) as u64, values.len() as u64);
            ResultChunk { chunk_index, offset, count, encoded: encoded.into(), ..shape.clone() }
        })
        .collect();
    if out.is_empty() {
        out.push(shape);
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

/// A result received whole: its partial, and what the receiving pass learnt on the way.
pub struct Received {
    pub worker: u64,
    pub batch: u64,
    pub partial: Partial,
    /// BLAKE3 of the shape, the canonical encoding of the values and the counters: equal
    /// digests, equal bits (the encoding is canonical).
    pub digest: [u8; 32],
    /// Per channel, the sum of the values (u128: no sum of u64 values overflows it).
    pub channel_totals: [u128; 3],
    /// Its chunks' size on the wire.
    pub bytes: u64,
}

/// One result being received, checked chunk by chunk against the shape it must have (chunks in
/// order, of one worker and batch, each of `MAX_CHUNK_VALUES` values but the last, no more than
/// the shape holds; then complete, with counters) and decoded in one pass over each chunk's
/// bytes, which also sums every channel (`values::Decoder`) and hashes the bytes (the digest).
/// Which batches and workers may send results is the caller's to check.
pub struct Assembly {
    pub worker: u64,
    pub batch: u64,
    chunk_count: u32,
    next_chunk: u32,
    /// Values decoded so far (the buffer's length is the result's, its values past these stale).
    filled: usize,
    decoder: values::Decoder,
    values: Vec<u64>,
    /// Encoded bytes of the chunks received.
    bytes: u64,
    hasher: blake3::Hasher,
    stats: Option<TraceStats>,
    shape: Shape,
}

impl Assembly {
    /// Starts from a stream's first chunk, for a batch whose result has `shape`, decoding into
    /// the buffer `buffer()` gives once the first chunk is accepted (a reused one: every value
    /// is written before the result is used, since `finish` checks they all came, so it is not
    /// zeroed again).
    pub fn start(first: &ResultChunk, shape: Shape, buffer: impl FnOnce() -> Vec<u64>) -> Result<Assembly, String> {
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
        let mut values = buffer();
        values.resize(shape.values(), 0);
        let mut hasher = blake3::Hasher::new();
        for word in [shape.patches, shape.frames, shape.frame_offset, shape.values()] {
            hasher.update(&(word as u64).to_le_bytes());
        }
        Ok(Assembly {
            worker,
            batch,
            chunk_count: first.chunk_count,
            next_chunk: 0,
            filled: 0,
            decoder: values::Decoder::default(),
            values,
            bytes: 0,
            hasher,
            stats: None,
            shape,
        })
    }

    /// Checks the next chunk's place (the first one too) and decodes its values.
    pub fn add(&mut self, chunk: &ResultChunk) -> Result<(), String> {
        if (chunk.worker_id, chunk.batch_id, chunk.chunk_count) != (self.worker, self.batch, self.chunk_count) {
            return Err("a result stream mixes batches, workers or chunk counts".into());
        }
        let (filled, count) = (self.filled, chunk.count as usize);
        if chunk.chunk_index != self.next_chunk || chunk.offset as usize != filled {
            return Err(format!("chunk {} at offset {} out of order", chunk.chunk_index, chunk.offset));
        }
        let last = chunk.chunk_index + 1 == self.chunk_count;
        if count > MAX_CHUNK_VALUES || filled + count > self.values.len() || (!last && count != MAX_CHUNK_VALUES) {
            return Err(format!(
                "chunk {} says {count} values: chunks hold {MAX_CHUNK_VALUES}, the last the rest of the result's",
                chunk.chunk_index
            ));
        }
        self.decoder.decode(&chunk.encoded, &mut self.values[filled..filled + count])?;
        self.filled += count;
        self.bytes += prost::Message::encoded_len(chunk) as u64;
        self.hasher.update(&chunk.encoded);
        self.next_chunk += 1;
        if let Some(stats) = &chunk.stats {
            self.stats = Some(TraceStats::from(stats));
        }
        Ok(())
    }

    /// The whole result, once every chunk and the counters have arrived; on refusal the buffer
    /// goes to `give_back`.
    pub fn finish(mut self, give_back: impl FnOnce(Vec<u64>)) -> Result<Received, String> {
        if self.next_chunk != self.chunk_count || self.filled != self.values.len() {
            let message = format!(
                "incomplete result: {} of {} chunks, {} of {} values",
                self.next_chunk,
                self.chunk_count,
                self.filled,
                self.values.len()
            );
            give_back(self.values);
            return Err(message);
        }
        let Some(stats) = self.stats else {
            give_back(self.values);
            return Err("a result without counters".into());
        };
        for word in stats.to_words() {
            self.hasher.update(&word.to_le_bytes());
        }
        let Shape { patches, frames, frame_offset } = self.shape;
        let partial = Partial { patches, frames, frame_offset, values: self.values, stats, overflowed: false };
        Ok(Received {
            worker: self.worker,
            batch: self.batch,
            partial,
            digest: self.hasher.finalize().into(),
            channel_totals: self.decoder.sums_by_channel(),
            bytes: self.bytes,
        })
    }
}

/// The digest of a result as [`Assembly`] computes it from the wire: BLAKE3 of the shape, the
/// canonical encoding of the values (chunk by chunk, as a worker sends them) and the counters.
/// The coordinator's verification compares its own trace's digest with a worker's by it.
pub fn digest(partial: &Partial) -> [u8; 32] {
    let mut hasher = blake3::Hasher::new();
    for word in [partial.patches, partial.frames, partial.frame_offset, partial.values.len()] {
        hasher.update(&(word as u64).to_le_bytes());
    }
    let (mut encoder, mut encoded) = (values::Encoder::default(), Vec::new());
    for chunk in partial.values.chunks(MAX_CHUNK_VALUES) {
        encoded.clear();
        encoder.encode(chunk, &mut encoded);
        hasher.update(&encoded);
    }
    for word in partial.stats.to_words() {
        hasher.update(&word.to_le_bytes());
    }
    hasher.finalize().into()
}

/// Who a worker key (`RegisterRequest.worker_key`, its key file's bytes) names: their BLAKE3.
pub fn key_identity(bytes: &[u8]) -> [u8; 32] {
    blake3::hash(bytes).into()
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
        let mut assembly = Assembly::start(&chunks[0], shape, Vec::new)?;
        for chunk in &chunks {
            assembly.add(chunk)?;
        }
        assembly.finish(drop).map(|received| received.partial)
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

    /// The digest and channel totals of the receiving pass: the same bits give the same digest,
    /// one value more or other counters another; the totals are the values' own.
    #[test]
    fn the_digest_follows_the_bits_and_the_totals_the_values() {
        let p = partial(MAX_CHUNK_VALUES / 3 + 5, 1, 2);
        let shape = Shape { patches: p.patches, frame_offset: 1, frames: 2 };
        let receive = |p: &Partial| {
            let sent = chunks(4, 9, p);
            let mut assembly = Assembly::start(&sent[0], shape, Vec::new).unwrap();
            sent.iter().for_each(|chunk| assembly.add(chunk).unwrap());
            assembly.finish(drop).ok().unwrap()
        };
        let first = receive(&p);
        assert_eq!(first.digest, receive(&p).digest);
        let totals: [u128; 3] = std::array::from_fn(|c| p.values.iter().skip(c).step_by(3).map(|&v| v as u128).sum());
        assert_eq!(first.channel_totals, totals);
        let mut other = p.clone();
        other.values[MAX_CHUNK_VALUES + 1] = other.values[MAX_CHUNK_VALUES + 1].wrapping_add(1);
        assert_ne!(receive(&other).digest, first.digest, "a value changed");
        let mut other = p.clone();
        other.stats.hits += 1;
        assert_ne!(receive(&other).digest, first.digest, "a counter changed");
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
        assert!(Assembly::start(&reordered[0], shape, Vec::new).unwrap().add(&reordered[0]).is_err());
        let mut no_counters = sent.clone();
        no_counters.last_mut().unwrap().stats = None;
        assert!(reassembled(no_counters, shape).unwrap_err().contains("counters"));
    }

    #[test]
    fn a_job_crosses_the_wire_and_a_changed_text_is_refused() {
        let bundle = Bundle::embedded();
        let mut job = bundle.job().unwrap();
        job.paths = 123;
        job.sampling = Sampling::Mc;
        job.continuations = Continuations::Walks(3);
        let mut reply = job_reply(&bundle, &job, 789, 456);
        let (received, overrides) = job_of(&reply).unwrap();
        assert_eq!(received, bundle);
        let sent = Overrides {
            method: Some(job.method),
            paths: Some(123),
            seed: Some(job.seed),
            sampling: Some(Sampling::Mc),
            continuations: Some(Continuations::Walks(3)),
        };
        assert_eq!(overrides, sent);
        assert_eq!((reply.batch_size, reply.total_paths), (789, 456));
        assert_eq!(reply.identity, Identity::of(&bundle, &job).to_text());
        reply.job_text.push(' ');
        assert!(job_of(&reply).unwrap_err().contains("content hash"));
    }

    #[test]
    fn counters_cross_the_wire_unchanged() {
        let stats = partial(1, 0, 1).stats;
        assert_eq!(TraceStats::from(&Stats::from(&stats)), stats);
    }
}
