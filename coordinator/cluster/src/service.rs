//! The coordinator's gRPC service: registration, the job, leases and result submission, over
//! the shared [`State`]. Wire types stop here: results become `Partial`s before they are judged.

use super::audit::IdentityIndex;
use super::auth::TokenCheck;
use super::buffers::Buffers;
use super::scheduler::{BatchId, Config, Digest, Refusal, Scheduler, Verdict};
use super::sum::{AddError, Sum};
use relight_engine::rolling::RollingSum;
use relight_engine::{render, Bundle, Job, Partial, Renderer, TraceStats};
use relight_proto::convert::{self, Assembly, Received, Shape};
use relight_proto::v1::coordinator_server::{Coordinator, CoordinatorServer};
use relight_proto::v1::{
    Batch, GetJobRequest, JobReply, LeaseReply, LeaseRequest, RegisterReply, RegisterRequest, ResultChunk, SubmitReply,
};
use relight_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tokio::sync::{Notify, Semaphore};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};

/// Most results being received at once (each holds one batch's accumulators in memory).
pub const MAX_CONCURRENT_SUBMITS: usize = 4;
/// Most MiB of results being received at once (one result at least, however large), and of
/// value buffers kept for reuse: with a million patches a result of ten frames is 244 MiB, and
/// four of them would outweigh the sum.
pub const RECEIVE_BUDGET_MIB: u32 = (relight_engine::budget::RECEIVE_BYTES >> 20) as u32;
/// Most batches one Lease call may ask for.
pub const MAX_LEASE_BATCHES: u32 = 16;
/// Largest worker key a registration may present (a key file's bytes).
pub const MAX_WORKER_KEY_BYTES: usize = 4096;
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
    /// Identities caught returning wrong results (`verify.rs`).
    pub caught: AtomicU64,
    /// Batches taken back for them that were partly written (their first frames written and
    /// kept, the rest held: traced again, they add their held frames alone; `verify.rs`).
    pub revoked_partly_written: AtomicU64,
    /// CPU nanoseconds of the threads receiving results (decode, digest, checks, merge), and of
    /// this process while it traced batches to verify them (`verify::audit_one`).
    pub results_cpu_nanos: AtomicU64,
    pub audit_cpu_nanos: AtomicU64,
}

impl Meters {
    /// Runs `work` (a synchronous step of receiving a result) and counts its thread's CPU time.
    fn receiving<T>(&self, work: impl FnOnce() -> T) -> T {
        let (seconds, value) = relight_engine::cpu::thread_seconds_of(work);
        self.results_cpu_nanos.fetch_add((seconds * 1e9) as u64, Ordering::Relaxed);
        value
    }
}

/// Everything the service shares with the serve loop.
pub struct State {
    pub scheduler: Mutex<Scheduler>,
    /// The frames not yet written and the batches in the sum (the serve loop takes the final
    /// frames out and writes them). Lock order: scheduler, then sum; no code path holds both (a
    /// merge takes the sum alone, after the verdict; checkpoints and the serve loop's take too).
    pub sum: Mutex<Sum>,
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
    /// Value buffers of results being received, reused.
    pub buffers: Buffers,
    /// How results are verified, and the draws of which to audit (`verify.rs`).
    pub verification: super::verify::Settings,
    pub sampler: super::verify::Sampler,
}

impl State {
    /// The state of a run over `plan` (`spans` its batches' frames), from `scheduler` and `sum`
    /// as a fresh run or a checkpoint left them; `job` is what workers receive.
    pub fn new(
        scheduler: Scheduler,
        sum: Sum,
        plan: Vec<Range<u64>>,
        spans: Vec<(usize, usize)>,
        job: JobReply,
        log: Box<dyn Fn(String) + Send + Sync>,
    ) -> State {
        // A sum has a row per patch side ("patches" on the wire): one per patch, or two with split sides.
        let (patches, frames) = (sum.rolling.patches(), sum.rolling.frames());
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
            // Off unless the run asks (`serve` sets its options'): a state without a serve loop
            // (tests, the fuzzer) has no coordinator to trace audits nobody else takes.
            verification: super::verify::Settings::OFF,
            sampler: super::verify::Sampler::new(),
            receiving: Semaphore::new(RECEIVE_BUDGET_MIB as usize),
            buffers: Buffers::new(MAX_CONCURRENT_SUBMITS, (RECEIVE_BUDGET_MIB as usize) << 20),
        }
    }

    /// The state of a fresh run of `job`: its plan of `batch_size` path ids per batch, every
    /// batch pending (leased in id order, no look-ahead), a zero sum, and the job as workers
    /// receive it.
    pub fn of_job(
        bundle: &Bundle,
        job: &Job,
        renderer: &Renderer,
        batch_size: u64,
        config: Config,
        log: Box<dyn Fn(String) + Send + Sync>,
    ) -> State {
        let plan = render::plan(renderer.total_paths(), batch_size);
        let spans = render::spans(renderer, &plan);
        let sum = Sum::new(RollingSum::new(renderer.rows(), renderer.frames(), spans.clone()), Vec::new());
        let reply = convert::job_reply(bundle, job, batch_size, renderer.total_paths());
        let mut state = State::new(Scheduler::new(plan.len(), config), sum, plan, spans, reply, log);
        state.weight_per_hit = renderer.most_weight_per_hit();
        state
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

    /// Whether every batch of the plan is in the sum and verified as the settings ask (no
    /// audit open).
    pub fn all_merged(&self) -> bool {
        let merged = self.sum.lock().expect("sum lock poisoned").merged.len() == self.plan.len();
        merged && self.scheduler().is_done()
    }

    /// Judges a received result and merges it: the checks, then the scheduler's verdict under
    /// the scheduler's lock alone, then the merge under the sum's lock alone (leases and
    /// heartbeats never wait for a merge). Its buffer goes back to the pool either way.
    fn judge(&self, received: Received) -> Result<&'static str, String> {
        let Received { worker, batch, partial, digest, channel_totals, bytes } = received;
        let verdict = self.check(batch, &partial, &channel_totals).map(|()| {
            let sampled = self.sampler.draw(self.verification.audit_rate);
            let mut scheduler = self.scheduler();
            let verdict = scheduler.submit_sampled(worker, batch, digest, sampled, self.now());
            (verdict, scheduler.identity(worker).unwrap_or(super::scheduler::RESUMED))
        });
        let outcome = match verdict {
            Err(why) => Err(why),
            Ok((Verdict::Refused(refusal), _)) => Err(refusal.to_string()),
            Ok((Verdict::Merge, identity)) => self.merge(batch, digest, &partial, identity).map(|()| {
                self.meters.merged_bytes.fetch_add(bytes, Ordering::Relaxed);
                self.roster.merged(worker, partial.stats.paths);
                "merged"
            }),
            Ok((Verdict::Duplicate, _)) => {
                self.meters.duplicates.fetch_add(1, Ordering::Relaxed);
                Ok("duplicate of the merged result (equal bits): dropped")
            }
            Ok((Verdict::Confirmed, _)) => Ok("confirms the merged result (equal bits): audit passed"),
            Ok((Verdict::Disputed, _)) => {
                (self.log)(format!(
                    "worker {worker}'s result for batch {batch} differs from the merged one: the coordinator traces it"
                ));
                Ok("differs from the merged result: the coordinator traces the batch to decide")
            }
        };
        self.buffers.give_back(partial.values);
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
        check_plausible_totals(
            &partial.stats,
            partial.frames,
            channel_totals,
            range.end - range.start,
            1,
            self.weight_per_hit,
        )
    }

    /// Adds a batch the scheduler judged new to the sum (the one place a result enters it). If
    /// it would overflow, the sum is left as it was and the batch goes back to pending.
    fn merge(&self, batch: BatchId, digest: Digest, partial: &Partial, identity: IdentityIndex) -> Result<(), String> {
        let start = Instant::now();
        let added = self.sum.lock().expect("sum lock poisoned").add(batch, digest, partial, identity);
        match added {
            Err(AddError::Overflow(why)) => {
                self.scheduler().revoke(batch);
                return Err(why);
            }
            Err(AddError::Caught) => {
                // Caught between its verdict and this merge: the catch took out only what the sum
                // held, so this batch goes back to pending here.
                self.scheduler().reopen(&[(batch, identity)]);
                return Err(format!("batch {batch}: this worker's results are no longer taken"));
            }
            Ok(true) => self.finals.notify_one(),
            Ok(false) => {}
        }
        self.meters.merge_nanos.fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
        self.meters.merged_batches.fetch_add(1, Ordering::Relaxed);
        if self.all_merged() {
            self.done.notify_waiters();
        }
        Ok(())
    }

    /// Starts receiving the result whose first chunk is `first`: refused unless its batch is in
    /// the plan, was leased to its worker, and the chunk has the batch's shape. It is decoded
    /// into a buffer of the pool (`relight_proto::convert::Assembly`, where the wire's encoding
    /// is read).
    fn receive(&self, first: &ResultChunk) -> Result<Assembly, String> {
        let (worker, batch) = (first.worker_id, first.batch_id);
        if batch as usize >= self.plan.len() {
            return Err(Refusal::UnknownBatch(batch).to_string());
        }
        if !self.scheduler().was_leased(worker, batch) {
            return Err(Refusal::NotLeased { worker, batch }.to_string());
        }
        let (frame_offset, frames) = self.spans[batch as usize];
        Assembly::start(first, Shape { patches: self.patches, frame_offset, frames }, || self.buffers.take())
    }

    fn refuse(&self, worker: u64, message: String) -> Status {
        self.meters.refused.fetch_add(1, Ordering::Relaxed);
        (self.log)(format!("refused a result from worker {worker}: {message}"));
        Status::invalid_argument(message)
    }
}

/// The coordinator's service as served: the shared token checked on every call, the protocol's
/// message limits set. (`grpc.health.v1` is served beside it without a token: `serve.rs`.)
pub fn authenticated(state: Arc<State>, token: &str) -> InterceptedService<CoordinatorServer<Service>, TokenCheck> {
    let coordinator = CoordinatorServer::new(Service { state })
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    InterceptedService::new(coordinator, TokenCheck::new(token))
}

/// The gRPC status of a scheduler's refusal, which tells the worker what to do: register again
/// (`NOT_FOUND`), stop (`PERMISSION_DENIED`: exit code 5), or come back later.
pub fn status_of(refusal: &Refusal) -> Status {
    let message = refusal.to_string();
    match refusal {
        Refusal::UnknownWorker(_) => Status::not_found(message),
        Refusal::Blocklisted { .. } | Refusal::KeyCaught { .. } => Status::permission_denied(message),
        Refusal::TooManyWorkers(_) | Refusal::TooManyKeys(_) => Status::resource_exhausted(message),
        Refusal::UnknownBatch(_) | Refusal::NotLeased { .. } => Status::invalid_argument(message),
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
        if r.worker_key.len() > MAX_WORKER_KEY_BYTES {
            return Err(Status::invalid_argument(format!(
                "a worker key of {} bytes: at most {MAX_WORKER_KEY_BYTES}",
                r.worker_key.len()
            )));
        }
        let now = self.state.now();
        let mut scheduler = self.state.scheduler();
        let worker = if r.worker_key.is_empty() {
            scheduler.register(now)
        } else {
            scheduler.register_keyed(now, super::verify::key_of(&r.worker_key))
        }
        .map_err(|refusal| status_of(&refusal))?;
        let lease_millis = scheduler.config().lease_millis;
        drop(scheduler);
        self.state.roster.joined(worker, &r.name, address, r.threads, now);
        if self.state.verbose {
            (self.state.log)(format!("worker {worker} joined: {} ({} threads)", r.name, r.threads));
        }
        Ok(Response::new(RegisterReply {
            worker_id: worker,
            content_hash: self.state.job.content_hash.clone(),
            heartbeat_millis: HEARTBEAT_MILLIS.min((lease_millis / 3) as u32).max(1),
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
        let grant = self
            .state
            .scheduler()
            .lease(r.worker_id, max, &r.working_on, now)
            .map_err(|refusal| status_of(&refusal))?;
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
        let meters = &self.state.meters;
        let mut assembly: Option<Assembly> = None;
        let mut _budget = None;
        while let Some(chunk) = stream.message().await? {
            let worker = chunk.worker_id;
            self.state.meters.received_bytes.fetch_add(prost::Message::encoded_len(&chunk) as u64, Ordering::Relaxed);
            let result = match assembly.as_mut() {
                Some(result) => result,
                None => {
                    // The result's values are allocated once its share of the budget is free.
                    let mib = self.state.receive_mib(chunk.batch_id);
                    let permit = self.state.receiving.acquire_many(mib).await;
                    _budget = Some(permit.map_err(|_| Status::unavailable("shutting down"))?);
                    let started = meters.receiving(|| self.state.receive(&chunk));
                    assembly.insert(started.map_err(|m| self.state.refuse(worker, m))?)
                }
            };
            meters.receiving(|| result.add(&chunk)).map_err(|m| self.state.refuse(worker, m))?;
        }
        let result = assembly.ok_or_else(|| Status::invalid_argument("empty result stream"))?;
        let worker = result.worker;
        let received = meters.receiving(|| result.finish(|values| self.state.buffers.give_back(values)));
        let received = received.map_err(|m| self.state.refuse(worker, m))?;
        match meters.receiving(|| self.state.judge(received)) {
            Ok(message) => Ok(Response::new(SubmitReply { accepted: true, message: message.into() })),
            Err(message) => Err(self.state.refuse(worker, message)),
        }
    }
}

/// Seconds the coordinator spends per value of a result on its own result path — the chunks'
/// messages decoded, their values decoded (summing the channels) and hashed (the digest), the
/// plausibility check and the merge into a rolling sum (overflow checked in the same pass) —
/// measured on `sample` (a result of the pilot's, encoded as a worker does), for the plan's
/// bound on the cost per result (`relight_engine::plan`). The wire's framing is left out.
pub fn result_value_seconds(sample: &Partial) -> f64 {
    use prost::Message;
    let sample = &relight_engine::plan::probe_sample(sample);
    let (patches, frames) = (sample.patches, sample.frames);
    let encoded: Vec<Vec<u8>> = convert::chunks(0, 0, sample).iter().map(Message::encode_to_vec).collect();
    let shape = Shape { patches, frame_offset: sample.frame_offset, frames };
    let mut buffer = Some(vec![0u64; sample.values.len()]);
    let seconds = relight_engine::plan::least_seconds(|| {
        let chunks: Vec<ResultChunk> =
            encoded.iter().map(|bytes| ResultChunk::decode(bytes.as_slice()).expect("a chunk encoded here")).collect();
        let mut assembly =
            Assembly::start(&chunks[0], shape, || buffer.take().unwrap_or_default()).expect("the sample's shape");
        for chunk in &chunks {
            assembly.add(chunk).expect("a canonical encoding");
        }
        let received = assembly.finish(|_| {}).expect("a whole result");
        let totals = &received.channel_totals;
        let _ = check_plausible_totals(&sample.stats, frames, totals, sample.stats.paths, 1, 1);
        // The span moved to frame 0 (a streaming sum holds no frames before a batch's), and one
        // frame more in the job, so the sum keeps slabs as a streaming job's does.
        let mut partial = received.partial;
        partial.frame_offset = 0;
        let mut sum = RollingSum::new(patches, frames + 1, vec![(0, frames)]);
        std::hint::black_box(sum.try_merge(0, &partial));
        buffer = Some(partial.values);
    });
    seconds / sample.values.len().max(1) as f64
}

/// Rejects values no honest sum of `batches` batches of `paths` paths in all can hold: per
/// channel, all deposits of a hit sum to at most `weight_per_hit` units over every frame (one for
/// classical and full reuse, whose weights of a path sum to 1; the window's frames for windowed
/// reuse; powers are relative to the largest), so a batch's channel total is at most
/// `(hits * weight_per_hit + frames) * 2^FRACTION_BITS` (rounding included); hits are at most
/// `paths * MAX_BOUNCES`. (A result is one batch; a checkpoint's sum is its done batches.)
pub fn check_plausible(partial: &Partial, paths: u64, batches: u64, weight_per_hit: u64) -> Result<(), String> {
    let totals = channel_totals(&partial.values);
    check_plausible_totals(&partial.stats, partial.frames, &totals, paths, batches, weight_per_hit)
}

/// Per channel, the sum of `values` (`[.. * 3 + channel]`).
pub fn channel_totals(values: &[u64]) -> [u128; 3] {
    std::array::from_fn(|c| values.iter().skip(c).step_by(3).map(|&v| v as u128).sum())
}

/// [`check_plausible`] of a sum over `frames` frames with counters `stats`, its channel totals
/// already summed (a result's, while it was decoded: [`convert::Assembly::add`]; a checkpoint's
/// held frames, part of its sum's).
pub fn check_plausible_totals(
    stats: &TraceStats,
    frames: usize,
    channel_totals: &[u128; 3],
    paths: u64,
    batches: u64,
    weight_per_hit: u64,
) -> Result<(), String> {
    let max_hits = paths.saturating_mul(relight_engine::trace::MAX_BOUNCES as u64);
    if stats.hits > max_hits || stats.rays_nearest < stats.hits || stats.escaped > stats.rays_nearest {
        return Err(format!("implausible counters {stats:?} for {paths} paths"));
    }
    let unit = 1u128 << relight_engine::accum::FRACTION_BITS;
    let bound = (stats.hits as u128 * weight_per_hit as u128 + batches as u128 * frames as u128) * unit;
    match channel_totals.iter().position(|&total| total > bound) {
        Some(channel) => Err(format!("values of channel {channel} exceed what {} hits can deposit", stats.hits)),
        None => Ok(()),
    }
}
