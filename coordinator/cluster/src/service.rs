//! The coordinator's gRPC service: registration, the job, leases and result submission, over
//! the shared [`State`]. Wire types stop here: results become `Partial`s before they are judged.

use super::scheduler::{Scheduler, Verdict};
use relight_engine::rolling::RollingSum;
use relight_engine::{Partial, TraceStats};
use relight_proto::v1::coordinator_server::Coordinator;
use relight_proto::v1::{
    Batch, GetJobRequest, JobReply, LeaseReply, LeaseRequest, RegisterReply, RegisterRequest, ResultChunk, SubmitReply,
};
use relight_proto::{MAX_CHUNK_VALUES, PROTOCOL_VERSION};
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tokio::sync::{Notify, Semaphore};
use tonic::{Request, Response, Status, Streaming};

/// Most results being received at once (each holds one batch's accumulators in memory).
pub const MAX_CONCURRENT_SUBMITS: usize = 4;
/// Most MiB of results being received at once (one result at least, however large): with a
/// million patches a result of ten frames is 244 MiB, and four of them would outweigh the sum.
pub const RECEIVE_BUDGET_MIB: u32 = 256;
/// Most batches one Lease call may ask for.
pub const MAX_LEASE_BATCHES: u32 = 16;
/// How often workers must heartbeat, milliseconds.
pub const HEARTBEAT_MILLIS: u32 = 2_000;

/// Counters the progress display, logs and the benchmark read.
#[derive(Debug, Default)]
pub struct Meters {
    pub merge_nanos: AtomicU64,
    pub merged_batches: AtomicU64,
    pub received_bytes: AtomicU64,
    pub refused: AtomicU64,
    pub duplicates: AtomicU64,
}

/// Everything the service shares with the serve loop.
pub struct State {
    pub scheduler: Mutex<Scheduler>,
    /// The frames not yet written (the serve loop takes the final ones out and writes them).
    pub sum: Mutex<RollingSum>,
    pub plan: Vec<Range<u64>>,
    /// Per batch, the frames its result covers `(first, count)`.
    pub spans: Vec<(usize, usize)>,
    pub job: JobReply,
    pub patches: usize,
    pub frames: usize,
    pub start: Instant,
    pub done: Notify,
    /// Signalled when a merge made frames final (the serve loop writes them and lets the
    /// scheduler lease further).
    pub finals: Notify,
    pub meters: Meters,
    /// The workers' names, addresses and merged work, for the live page.
    pub roster: super::roster::Roster,
    /// Where warnings go (always shown).
    pub log: Box<dyn Fn(String) + Send + Sync>,
    /// Whether routine events (joins) are logged too.
    pub verbose: bool,
    /// Frames written to the outputs (for metrics).
    pub frames_written: AtomicU64,
    /// What a hit's deposits can add up to over the frames, in whole units
    /// (`Renderer::most_weight_per_hit`), for the plausibility bound.
    pub weight_per_hit: u64,
    submits: Semaphore,
    /// MiB of results being received ([`RECEIVE_BUDGET_MIB`]).
    receiving: Semaphore,
}

impl State {
    pub fn new(
        scheduler: Scheduler,
        sum: RollingSum,
        plan: Vec<Range<u64>>,
        spans: Vec<(usize, usize)>,
        job: JobReply,
        log: Box<dyn Fn(String) + Send + Sync>,
    ) -> State {
        let (patches, frames) = (sum.patches(), sum.frames());
        State {
            scheduler: Mutex::new(scheduler),
            sum: Mutex::new(sum),
            plan,
            spans,
            job,
            patches,
            frames,
            start: Instant::now(),
            done: Notify::new(),
            finals: Notify::new(),
            meters: Meters::default(),
            roster: super::roster::Roster::default(),
            log,
            verbose: true,
            frames_written: AtomicU64::new(0),
            weight_per_hit: 1,
            submits: Semaphore::new(MAX_CONCURRENT_SUBMITS),
            receiving: Semaphore::new(RECEIVE_BUDGET_MIB as usize),
        }
    }

    /// MiB of [`RECEIVE_BUDGET_MIB`] a result for `batch` takes while it is received (at most all).
    fn receive_mib(&self, batch: u64) -> u32 {
        let values = self.spans.get(batch as usize).map_or(0, |s| s.1) * self.patches * 3;
        ((values * 8).div_ceil(1 << 20) as u32).clamp(1, RECEIVE_BUDGET_MIB)
    }

    /// Path ids in the batches `scheduler` has summed.
    pub fn done_paths(&self, scheduler: &Scheduler) -> u64 {
        scheduler.done_batches().iter().map(|(b, _)| self.plan[*b as usize].end - self.plan[*b as usize].start).sum()
    }

    pub fn now(&self) -> u64 {
        self.start.elapsed().as_millis() as u64
    }

    fn scheduler(&self) -> std::sync::MutexGuard<'_, Scheduler> {
        self.scheduler.lock().expect("scheduler lock poisoned")
    }

    /// Judges and merges an assembled result. Locks: scheduler, then sum (always this order).
    fn judge(&self, worker: u64, batch: u64, partial: Partial) -> Result<&'static str, String> {
        let range = &self.plan[batch as usize];
        if partial.stats.paths != range.end - range.start {
            return Err(format!(
                "result for batch {batch} claims {} paths, the batch has {}",
                partial.stats.paths,
                range.end - range.start
            ));
        }
        check_plausible(&partial, range.end - range.start, self.weight_per_hit)?;
        let digest = partial.digest();
        let mut scheduler = self.scheduler();
        let mut sum = self.sum.lock().expect("sum lock poisoned");
        if sum.would_overflow(&partial) {
            return Err(format!("result for batch {batch} overflows the accumulators"));
        }
        match scheduler.submit(worker, batch, digest) {
            Verdict::Merge => {
                let start = Instant::now();
                sum.merge(batch as usize, partial);
                self.meters.merge_nanos.fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
                self.meters.merged_batches.fetch_add(1, Ordering::Relaxed);
                self.roster.merged(worker, range.end - range.start);
                if sum.final_frames() > sum.first_held() {
                    self.finals.notify_one();
                }
                if scheduler.is_done() {
                    self.done.notify_waiters();
                }
                Ok("merged")
            }
            Verdict::Duplicate => {
                self.meters.duplicates.fetch_add(1, Ordering::Relaxed);
                Ok("duplicate of the merged result (equal bits): dropped")
            }
            Verdict::Mismatch => {
                Err(format!("result for batch {batch} differs from the merged one: worker {worker} is blocklisted"))
            }
            Verdict::Refused(why) => Err(why),
        }
    }

    fn refuse(&self, worker: u64, message: String) -> Status {
        self.meters.refused.fetch_add(1, Ordering::Relaxed);
        (self.log)(format!("refused a result from worker {worker}: {message}"));
        Status::invalid_argument(message)
    }
}

/// The tonic service over the shared state.
#[derive(Clone)]
pub struct Service {
    pub state: Arc<State>,
}

#[tonic::async_trait]
impl Coordinator for Service {
    async fn register(&self, request: Request<RegisterRequest>) -> Result<Response<RegisterReply>, Status> {
        let address = request.remote_addr();
        let r = request.into_inner();
        if r.protocol_version != PROTOCOL_VERSION || r.engine_version != relight_engine::ENGINE_VERSION {
            return Err(Status::failed_precondition(format!(
                "incompatible worker: protocol {} engine {}, the coordinator runs protocol {PROTOCOL_VERSION} engine {}: use the same relight release",
                r.protocol_version,
                r.engine_version,
                relight_engine::ENGINE_VERSION
            )));
        }
        let now = self.state.now();
        let mut scheduler = self.state.scheduler();
        let worker = scheduler.register(now).map_err(Status::resource_exhausted)?;
        let lease_millis = scheduler.config().lease_millis as u32;
        drop(scheduler);
        self.state.roster.joined(worker, &r.name, address, r.threads, now);
        if self.state.verbose {
            (self.state.log)(format!("worker {worker} joined: {} ({} threads)", r.name, r.threads));
        }
        Ok(Response::new(RegisterReply {
            worker_id: worker,
            content_hash: self.state.job.content_hash.clone(),
            lease_millis,
            heartbeat_millis: HEARTBEAT_MILLIS.min(lease_millis / 3).max(1),
        }))
    }

    async fn get_job(&self, request: Request<GetJobRequest>) -> Result<Response<JobReply>, Status> {
        let worker = request.into_inner().worker_id;
        if self.state.scheduler().is_blocklisted(worker) {
            return Err(Status::permission_denied(format!("worker {worker} is blocklisted")));
        }
        Ok(Response::new(self.state.job.clone()))
    }

    async fn lease(&self, request: Request<LeaseRequest>) -> Result<Response<LeaseReply>, Status> {
        let r = request.into_inner();
        let now = self.state.now();
        let max = r.max_batches.min(MAX_LEASE_BATCHES) as usize;
        let grant = self.state.scheduler().lease(r.worker_id, max, &r.working_on, now).map_err(|why| {
            if why.starts_with("unknown worker") {
                Status::not_found(why)
            } else {
                Status::permission_denied(why)
            }
        })?;
        let batches = grant
            .batches
            .iter()
            .map(|&id| {
                let range = &self.state.plan[id as usize];
                Batch { id, start: range.start, end: range.end }
            })
            .collect::<Vec<_>>();
        let retry_after_millis = match (batches.is_empty() && !grant.done, grant.withheld) {
            (false, _) => 0,
            // Batches wait for frames to be written, which takes milliseconds: ask again soon,
            // but keep the calls of many waiting workers to about 500 a second.
            (true, true) => (2 * self.state.scheduler().counts().workers as u32).clamp(50, 500),
            (true, false) => 500,
        };
        Ok(Response::new(LeaseReply { batches, done: grant.done, retry_after_millis, cancelled: grant.cancelled }))
    }

    async fn submit(&self, request: Request<Streaming<ResultChunk>>) -> Result<Response<SubmitReply>, Status> {
        let _permit = self.state.submits.acquire().await.map_err(|_| Status::unavailable("shutting down"))?;
        let mut stream = request.into_inner();
        let mut assembly: Option<Assembly> = None;
        let mut _budget = None;
        while let Some(chunk) = stream.message().await? {
            let worker = chunk.worker_id;
            self.state.meters.received_bytes.fetch_add(prost::Message::encoded_len(&chunk) as u64, Ordering::Relaxed);
            let a = match assembly.as_mut() {
                Some(a) => a,
                None => {
                    // The result's accumulators are allocated once its share of the budget is free.
                    let mib = self.state.receive_mib(chunk.batch_id);
                    let permit = self.state.receiving.acquire_many(mib).await;
                    _budget = Some(permit.map_err(|_| Status::unavailable("shutting down"))?);
                    assembly.insert(Assembly::start(&self.state, &chunk).map_err(|m| self.state.refuse(worker, m))?)
                }
            };
            a.add(chunk).map_err(|m| self.state.refuse(worker, m))?;
        }
        let a = assembly.ok_or_else(|| Status::invalid_argument("empty result stream"))?;
        let (worker, batch) = (a.worker, a.batch);
        let partial = a.finish().map_err(|m| self.state.refuse(worker, m))?;
        match self.state.judge(worker, batch, partial) {
            Ok(message) => Ok(Response::new(SubmitReply { accepted: true, message: message.into() })),
            Err(message) => Err(self.state.refuse(worker, message)),
        }
    }
}

/// Seconds the coordinator spends per value of a result on its own result path — decoding the
/// chunks, assembling them, the plausibility check, the digest, the overflow check and the merge
/// into a rolling sum — measured on `sample` (a result of the pilot's), for the plan's bound on
/// the cost per result (`relight_engine::plan`). The wire's framing is left out.
pub fn result_value_seconds(sample: &Partial) -> f64 {
    use prost::Message;
    let sample = &relight_engine::plan::probe_sample(sample);
    let (patches, frames) = (sample.patches, sample.frames);
    let encoded: Vec<Vec<u8>> = sample
        .values
        .chunks(MAX_CHUNK_VALUES)
        .map(|values| ResultChunk { values: values.to_vec(), ..Default::default() }.encode_to_vec())
        .collect();
    let seconds = relight_engine::plan::least_seconds(|| {
        let mut values = vec![0u64; sample.values.len()];
        let mut filled = 0;
        for bytes in &encoded {
            let chunk = ResultChunk::decode(bytes.as_slice()).expect("a chunk encoded here decodes");
            values[filled..filled + chunk.values.len()].copy_from_slice(&chunk.values);
            filled += chunk.values.len();
        }
        // The span moved to frame 0 (a streaming sum holds no frames before a batch's), and one
        // frame more in the job, so the sum keeps slabs as a streaming job's does.
        let partial = Partial { patches, frames, frame_offset: 0, values, stats: sample.stats, overflowed: false };
        let _ = check_plausible(&partial, sample.stats.paths, 1);
        std::hint::black_box(partial.digest());
        let mut sum = RollingSum::new(patches, frames + 1, vec![(0, frames)]);
        std::hint::black_box(sum.would_overflow(&partial));
        sum.merge(0, partial);
    });
    seconds / sample.values.len().max(1) as f64
}

/// Rejects values no honest batch can produce: per channel, all deposits of a hit sum to at most
/// `weight_per_hit` units over every frame (one for classical and full reuse, whose weights of
/// a path sum to 1; the window's frames for windowed reuse; powers are relative to the
/// largest), so a channel's total is at most `(hits * weight_per_hit + frames) * 2^FRACTION_BITS`
/// (rounding included); hits are at most `paths * MAX_BOUNCES`.
fn check_plausible(partial: &Partial, paths: u64, weight_per_hit: u64) -> Result<(), String> {
    let stats = &partial.stats;
    let max_hits = paths.saturating_mul(relight_engine::trace::MAX_BOUNCES as u64);
    if stats.hits > max_hits || stats.rays_nearest < stats.hits || stats.escaped > stats.rays_nearest {
        return Err(format!("implausible counters {stats:?} for {paths} paths"));
    }
    let unit = 1u128 << relight_engine::accum::FRACTION_BITS;
    let bound = (stats.hits as u128 * weight_per_hit as u128 + partial.frames as u128) * unit;
    for channel in 0..3 {
        let total: u128 = partial.values.iter().skip(channel).step_by(3).map(|&v| v as u128).sum();
        if total > bound {
            return Err(format!("values of channel {channel} exceed what {} hits can deposit", stats.hits));
        }
    }
    Ok(())
}

/// One result being received: validated chunk by chunk.
struct Assembly {
    worker: u64,
    batch: u64,
    chunk_count: u32,
    next_chunk: u32,
    filled: usize,
    values: Vec<u64>,
    stats: Option<TraceStats>,
    patches: usize,
    frames: usize,
    frame_offset: usize,
}

impl Assembly {
    fn start(state: &State, first: &ResultChunk) -> Result<Assembly, String> {
        let (worker, batch) = (first.worker_id, first.batch_id);
        if batch as usize >= state.plan.len() {
            return Err(format!("unknown batch {batch}"));
        }
        if !state.scheduler().was_leased(worker, batch) {
            return Err(format!("batch {batch} was never leased to worker {worker}"));
        }
        let (offset, frames) = state.spans[batch as usize];
        if (first.patches, first.frames, first.frame_offset) != (state.patches as u64, frames as u64, offset as u64) {
            return Err(format!(
                "result shape {} patches x {} frames from frame {}, batch {batch} covers {} x {frames} from frame {offset}",
                first.patches, first.frames, first.frame_offset, state.patches
            ));
        }
        let total = state.patches * frames * 3;
        let max_chunks = total.div_ceil(MAX_CHUNK_VALUES).max(1) as u32;
        if first.chunk_count == 0 || first.chunk_count > max_chunks {
            return Err(format!("{} chunks: a result has 1 to {max_chunks}", first.chunk_count));
        }
        Ok(Assembly {
            worker,
            batch,
            chunk_count: first.chunk_count,
            next_chunk: 0,
            filled: 0,
            values: vec![0; total],
            stats: None,
            patches: state.patches,
            frames,
            frame_offset: offset,
        })
    }

    fn add(&mut self, chunk: ResultChunk) -> Result<(), String> {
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
        if let Some(s) = chunk.stats {
            self.stats =
                Some(TraceStats::from_words([s.paths, s.rays_nearest, s.rays_shadow, s.hits, s.escaped, s.truncated]));
        }
        Ok(())
    }

    fn finish(self) -> Result<Partial, String> {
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
            patches: self.patches,
            frames: self.frames,
            frame_offset: self.frame_offset,
            values: self.values,
            stats,
            overflowed: false,
        })
    }
}
