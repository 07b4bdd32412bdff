//! The coordinator's gRPC service: registration, the job, leases and result submission, over
//! the shared [`State`]. Wire types stop here: results become `Partial`s before they are judged.

use super::receive::{Buffers, Incoming, Received};
use super::scheduler::{BatchId, Digest, Scheduler, Verdict};
use super::sum::Sum;
use relight_engine::Partial;
use relight_proto::v1::coordinator_server::Coordinator;
use relight_proto::v1::{
    Batch, GetJobRequest, JobReply, LeaseReply, LeaseRequest, RegisterReply, RegisterRequest, ResultChunk, SubmitReply,
};
use relight_proto::PROTOCOL_VERSION;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tokio::sync::{Notify, Semaphore};
use tonic::{Request, Response, Status, Streaming};

/// Most results being received at once (each holds one batch's accumulators in memory).
pub const MAX_CONCURRENT_SUBMITS: usize = 4;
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
    /// Bytes of the results merged (the rest of `received_bytes` was sent again or refused).
    pub merged_bytes: AtomicU64,
    pub refused: AtomicU64,
    pub duplicates: AtomicU64,
}

/// Everything the service shares with the serve loop.
pub struct State {
    pub scheduler: Mutex<Scheduler>,
    /// The sum and the batches in it. Lock order: scheduler, then sum; no code path holds both
    /// but checkpoints' readers of neither (a merge takes the sum alone, after the verdict).
    pub sum: Mutex<Sum>,
    pub plan: Vec<Range<u64>>,
    /// Per batch, the frames its result covers `(first, count)`.
    pub spans: Vec<(usize, usize)>,
    pub job: JobReply,
    pub patches: usize,
    pub frames: usize,
    pub start: Instant,
    pub done: Notify,
    pub meters: Meters,
    /// The workers' names, addresses and merged work, for the live page.
    pub roster: super::roster::Roster,
    /// Where warnings go (always shown).
    pub log: Box<dyn Fn(String) + Send + Sync>,
    /// Whether routine events (joins) are logged too.
    pub verbose: bool,
    /// What a hit's deposits can add up to over the frames, in whole units
    /// (`Renderer::most_weight_per_hit`), for the plausibility bound.
    pub weight_per_hit: u64,
    submits: Semaphore,
    /// Value buffers of results being received, reused.
    pub buffers: Buffers,
}

impl State {
    pub fn new(
        scheduler: Scheduler,
        sum: Sum,
        plan: Vec<Range<u64>>,
        spans: Vec<(usize, usize)>,
        job: JobReply,
        log: Box<dyn Fn(String) + Send + Sync>,
    ) -> State {
        let (patches, frames) = (sum.partial.patches, sum.partial.frames);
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
            meters: Meters::default(),
            roster: super::roster::Roster::default(),
            log,
            verbose: true,
            weight_per_hit: 1,
            submits: Semaphore::new(MAX_CONCURRENT_SUBMITS),
            buffers: Buffers::default(),
        }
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

    /// Whether every batch of the plan is in the sum.
    pub fn all_merged(&self) -> bool {
        self.sum.lock().expect("sum lock poisoned").merged.len() == self.plan.len()
    }

    /// Judges a received result and merges it: the checks, then the scheduler's verdict under
    /// the scheduler's lock alone, then the merge under the sum's lock alone (leases and
    /// heartbeats never wait for a merge). Its buffer goes back to the pool either way.
    fn judge(&self, received: Received) -> Result<&'static str, String> {
        let Received { worker, batch, partial, digest, channel_totals, bytes } = received;
        let verdict =
            self.check(batch, &partial, &channel_totals).map(|()| self.scheduler().submit(worker, batch, digest));
        let outcome = match verdict {
            Err(why) | Ok(Verdict::Refused(why)) => Err(why),
            Ok(Verdict::Merge) => self.merge(batch, digest, &partial).map(|()| {
                self.meters.merged_bytes.fetch_add(bytes, Ordering::Relaxed);
                self.roster.merged(worker, partial.stats.paths);
                "merged"
            }),
            Ok(Verdict::Duplicate) => {
                self.meters.duplicates.fetch_add(1, Ordering::Relaxed);
                Ok("duplicate of the merged result (equal bits): dropped")
            }
            Ok(Verdict::Mismatch) => {
                Err(format!("result for batch {batch} differs from the merged one: worker {worker} is blocklisted"))
            }
        };
        self.buffers.give_back(partial.values, MAX_CONCURRENT_SUBMITS);
        outcome
    }

    /// The checks that need the whole result: its path count and plausibility.
    fn check(&self, batch: u64, partial: &Partial, channel_totals: &[u128; 3]) -> Result<(), String> {
        let range = &self.plan[batch as usize];
        if partial.stats.paths != range.end - range.start {
            return Err(format!(
                "result for batch {batch} claims {} paths, the batch has {}",
                partial.stats.paths,
                range.end - range.start
            ));
        }
        check_plausible_totals(partial, channel_totals, range.end - range.start, 1, self.weight_per_hit)
    }

    /// Adds a batch the scheduler judged new to the sum (the one place a result enters it). If
    /// it would overflow, the sum is left as it was and the batch goes back to pending.
    fn merge(&self, batch: BatchId, digest: Digest, partial: &Partial) -> Result<(), String> {
        let start = Instant::now();
        let added = self.sum.lock().expect("sum lock poisoned").add(batch, digest, partial);
        if let Err(why) = added {
            self.scheduler().revoke(batch);
            return Err(why);
        }
        self.meters.merge_nanos.fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
        self.meters.merged_batches.fetch_add(1, Ordering::Relaxed);
        if self.all_merged() {
            self.done.notify_waiters();
        }
        Ok(())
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
        let address = super::connections::peer_address(&request);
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
        let retry_after_millis = if batches.is_empty() && !grant.done { 500 } else { 0 };
        Ok(Response::new(LeaseReply { batches, done: grant.done, retry_after_millis, cancelled: grant.cancelled }))
    }

    async fn submit(&self, request: Request<Streaming<ResultChunk>>) -> Result<Response<SubmitReply>, Status> {
        let _permit = self.state.submits.acquire().await.map_err(|_| Status::unavailable("shutting down"))?;
        let mut stream = request.into_inner();
        let mut incoming: Option<Incoming> = None;
        while let Some(chunk) = stream.message().await? {
            let worker = chunk.worker_id;
            self.state.meters.received_bytes.fetch_add(prost::Message::encoded_len(&chunk) as u64, Ordering::Relaxed);
            let result = match incoming.as_mut() {
                Some(result) => result,
                None => {
                    incoming.insert(Incoming::start(&self.state, &chunk).map_err(|m| self.state.refuse(worker, m))?)
                }
            };
            result.add(&chunk).map_err(|m| self.state.refuse(worker, m))?;
        }
        let result = incoming.ok_or_else(|| Status::invalid_argument("empty result stream"))?;
        let worker = result.worker();
        let received = result.finish(&self.state).map_err(|m| self.state.refuse(worker, m))?;
        match self.state.judge(received) {
            Ok(message) => Ok(Response::new(SubmitReply { accepted: true, message: message.into() })),
            Err(message) => Err(self.state.refuse(worker, message)),
        }
    }
}

/// Rejects values no honest sum of `batches` batches of `paths` paths in all can hold: per
/// channel, all deposits of a hit sum to at most `weight_per_hit` units over every frame (one for
/// classical and full reuse, whose weights of a path sum to 1; the window's frames for windowed
/// reuse; powers are relative to the largest), so a batch's channel total is at most
/// `(hits * weight_per_hit + frames) * 2^FRACTION_BITS` (rounding included); hits are at most
/// `paths * MAX_BOUNCES`. (A result is one batch; a checkpoint's sum is its done batches.)
pub fn check_plausible(partial: &Partial, paths: u64, batches: u64, weight_per_hit: u64) -> Result<(), String> {
    let totals = std::array::from_fn(|c| partial.values.iter().skip(c).step_by(3).map(|&v| v as u128).sum());
    check_plausible_totals(partial, &totals, paths, batches, weight_per_hit)
}

/// [`check_plausible`] with the channel totals already summed (a result's, while it was decoded:
/// [`Incoming::add`]).
fn check_plausible_totals(
    partial: &Partial,
    channel_totals: &[u128; 3],
    paths: u64,
    batches: u64,
    weight_per_hit: u64,
) -> Result<(), String> {
    let stats = &partial.stats;
    let max_hits = paths.saturating_mul(relight_engine::trace::MAX_BOUNCES as u64);
    if stats.hits > max_hits || stats.rays_nearest < stats.hits || stats.escaped > stats.rays_nearest {
        return Err(format!("implausible counters {stats:?} for {paths} paths"));
    }
    let unit = 1u128 << relight_engine::accum::FRACTION_BITS;
    let bound = (stats.hits as u128 * weight_per_hit as u128 + batches as u128 * partial.frames as u128) * unit;
    match channel_totals.iter().position(|&total| total > bound) {
        Some(channel) => Err(format!("values of channel {channel} exceed what {} hits can deposit", stats.hits)),
        None => Ok(()),
    }
}
