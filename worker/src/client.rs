//! The worker loop: connect, register, fetch and verify the job, then lease, trace, heartbeat
//! and submit until the coordinator says the job is done.

use crate::connect::{self, Bearer, Client, Dial};
use crate::exit::{ExitCode, Failure};
use crate::pipeline::{self, Pipeline, Upload};
use relight_engine::identity::Identity as RunIdentity;
use relight_engine::{budget, Partial, Renderer};
use relight_proto::convert;
use relight_proto::v1::{GetJobRequest, JobReply, LeaseRequest, RegisterReply, RegisterRequest};
use relight_proto::PROTOCOL_VERSION;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::{Code, Request, Status};

/// Deadline of every unary RPC.
const RPC_DEADLINE: Duration = Duration::from_secs(30);
/// Attempts to deliver one result before dropping it (its lease then expires and it is redone).
const SUBMIT_ATTEMPTS: u32 = 5;

/// How a worker works; how it reaches the coordinator is its [`Dial`]'s.
#[derive(Clone, Debug)]
pub struct Config {
    /// The coordinator, as named in messages.
    pub coordinator: String,
    /// The shared token.
    pub token: String,
    /// Threads to trace with. Results do not depend on it.
    pub threads: usize,
    /// Batches held for tracing at once (the one tracing and those leased ahead), at least 1.
    pub max_batches: u32,
    /// How long to keep trying to reach the coordinator before giving up.
    pub connect_timeout: Duration,
    /// Only errors on stderr.
    pub quiet: bool,
    /// This worker's key (the bytes of its key file, `key.rs`): who it is to the coordinator
    /// across reconnections and restarts.
    pub key: Vec<u8>,
}

/// A worker's run, once the job is done.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Finished {
    /// Batches this worker traced whose results the coordinator took.
    pub accepted_batches: u64,
}

/// Errors that end the worker, as opposed to those it rides out.
fn fatal(status: &Status) -> Option<Failure> {
    let failure = |exit, message: String| Some(Failure::new(exit, message));
    match status.code() {
        Code::Unauthenticated => {
            failure(ExitCode::WrongToken, format!("the coordinator refused the token: {}", status.message()))
        }
        Code::FailedPrecondition => failure(ExitCode::IncompatibleVersion, status.message().to_string()),
        Code::PermissionDenied => {
            failure(ExitCode::Blocklisted, format!("the coordinator stopped this worker: {}", status.message()))
        }
        _ => None,
    }
}

fn with_deadline<T>(message: T) -> Request<T> {
    let mut request = Request::new(message);
    request.set_timeout(RPC_DEADLINE);
    request
}

/// The job, verified against its content hash, and its renderer.
pub struct Prepared {
    pub hash: Vec<u8>,
    pub renderer: Arc<Renderer>,
}

/// The renderer of the job the coordinator sent, checked against its content hash, its
/// identity and its plan, and refused if this worker's sums cannot fit its memory.
pub fn prepare(reply: &JobReply, threads: usize) -> Result<Prepared, Failure> {
    let failed = |message: String| Failure::new(ExitCode::Failed, message);
    let (bundle, overrides) = convert::job_of(reply).map_err(failed)?;
    let mut job = bundle.job().map_err(|e| failed(format!("the coordinator's job is invalid here: {e}")))?;
    job.apply(&overrides).map_err(failed)?;
    // Every input that changes the bits, as this worker resolves them, must be the coordinator's:
    // an override it did not send (or sent and this worker does not apply) would mix sums.
    let incompatible = |message: String| Failure::new(ExitCode::IncompatibleVersion, message);
    let theirs = RunIdentity::parse(&reply.identity)
        .map_err(|e| incompatible(format!("the coordinator's job identity: {e}")))?;
    if let Some(d) = RunIdentity::of(&bundle, &job).first_difference(&theirs) {
        return Err(incompatible(format!(
            "this worker resolves the job to {} = {}, the coordinator to {} = {}: use the same relight release",
            d.key, d.this, d.key, d.written
        )));
    }
    // Refused before the faces are split if this worker's partial sums cannot fit its memory.
    let scene = bundle
        .scene_for(&job, &budget::Run::worker(threads, reply.batch_size))
        .map_err(|e| failed(format!("the coordinator's job cannot be traced here: {e}")))?;
    let renderer = Renderer::new(scene, job.light.clone(), job.settings());
    if renderer.total_paths() != reply.total_paths {
        return Err(Failure::new(
            ExitCode::IncompatibleVersion,
            format!(
                "this worker plans {} paths, the coordinator {}: versions differ",
                renderer.total_paths(),
                reply.total_paths
            ),
        ));
    }
    Ok(Prepared { hash: reply.content_hash.clone(), renderer: Arc::new(renderer) })
}

/// How a session with the coordinator ended.
enum SessionEnd {
    Done,
    /// The coordinator forgot us (it restarted): register again.
    Reregister,
}

/// Why a session ended early: the connection or the coordinator's answer (ridden out unless
/// [`fatal`]), or a failure of this worker's own.
enum Interrupted {
    Lost(Status),
    Failed(Failure),
}

impl From<Status> for Interrupted {
    fn from(status: Status) -> Interrupted {
        Interrupted::Lost(status)
    }
}

/// The worker's state across sessions (a worker that loses its coordinator connects again and
/// keeps its prepared job if the job is the same).
struct Worker<'a> {
    config: &'a Config,
    bearer: Bearer,
    pool: Arc<rayon::ThreadPool>,
    /// The last job prepared, by content hash.
    prepared: Option<Prepared>,
    /// When the coordinator last answered a registration: a connection that keeps failing after
    /// it is up (e.g. TLS refused, the coordinator gone for good) ends the worker in time.
    last_answer: Instant,
    /// Batches whose results the coordinator took.
    accepted: u64,
}

/// Runs a worker until the job is done, connecting with `dial` (and again after a lost
/// connection, for up to `connect_timeout` without an answer).
pub async fn run(config: &Config, dial: &dyn Dial) -> Result<Finished, Failure> {
    let bearer = Bearer::new(&config.token)?;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(config.threads.max(1)).build();
    let pool = Arc::new(pool.map_err(|e| Failure::new(ExitCode::Failed, e.to_string()))?);
    let mut worker = Worker { config, bearer, pool, prepared: None, last_answer: Instant::now(), accepted: 0 };
    let started = Instant::now();
    loop {
        let mut client = worker.connect(dial).await?;
        match worker.session(&mut client).await {
            Ok(SessionEnd::Done) => {
                if !config.quiet {
                    eprintln!(
                        "relight-worker: the job is done ({:.1} s, {} batches traced and accepted)",
                        started.elapsed().as_secs_f64(),
                        worker.accepted
                    );
                }
                return Ok(Finished { accepted_batches: worker.accepted });
            }
            Ok(SessionEnd::Reregister) => continue,
            Err(Interrupted::Failed(failure)) => return Err(failure),
            Err(Interrupted::Lost(status)) => worker.ride_out(&status).await?,
        }
    }
}

impl Worker<'_> {
    /// Connects, retrying until `connect_timeout` has passed.
    async fn connect(&self, dial: &dyn Dial) -> Result<Client, Failure> {
        let deadline = Instant::now() + self.config.connect_timeout;
        let mut wait = Duration::from_millis(100);
        loop {
            match dial.dial().await {
                Ok(channel) => return Ok(connect::client(channel, &self.bearer)),
                Err(e) if Instant::now() >= deadline => {
                    return Err(Failure::new(
                        ExitCode::Failed,
                        format!(
                            "cannot reach the coordinator at {} for {} s: {e}",
                            self.config.coordinator,
                            self.config.connect_timeout.as_secs()
                        ),
                    ))
                }
                Err(_) => {
                    tokio::time::sleep(wait).await;
                    wait = (wait * 2).min(Duration::from_secs(2));
                }
            }
        }
    }

    /// After a lost session: fails if the status says to stop or the coordinator has not
    /// answered for `connect_timeout`, else waits a moment before reconnecting.
    async fn ride_out(&self, status: &Status) -> Result<(), Failure> {
        if let Some(failure) = fatal(status) {
            return Err(failure);
        }
        if self.last_answer.elapsed() > self.config.connect_timeout {
            return Err(Failure::new(
                ExitCode::Failed,
                format!(
                    "the coordinator at {} has not answered for {} s: {}",
                    self.config.coordinator,
                    self.config.connect_timeout.as_secs(),
                    status.message()
                ),
            ));
        }
        if !self.config.quiet {
            eprintln!("relight-worker: lost the coordinator ({}), reconnecting", status.message());
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        Ok(())
    }

    /// Registers and prepares the job (unless the one prepared has the same content hash).
    async fn join(&mut self, client: &mut Client) -> Result<RegisterReply, Interrupted> {
        let registered = client
            .register(with_deadline(RegisterRequest {
                protocol_version: PROTOCOL_VERSION,
                engine_version: relight_engine::ENGINE_VERSION.to_string(),
                name: format!("{} pid {}", crate::key::host_name(), std::process::id()),
                threads: self.pool.current_num_threads() as u32,
                worker_key: self.config.key.clone(),
            }))
            .await?
            .into_inner();
        self.last_answer = Instant::now();
        if self.prepared.as_ref().map(|p| &p.hash) != Some(&registered.content_hash) {
            let request = GetJobRequest { worker_id: registered.worker_id };
            let reply = client.get_job(with_deadline(request)).await?.into_inner();
            let threads = self.pool.current_num_threads();
            let prepared = tokio::task::spawn_blocking(move || prepare(&reply, threads))
                .await
                .map_err(|e| Interrupted::Failed(Failure::new(ExitCode::Failed, format!("preparing the job: {e}"))))?;
            self.prepared = Some(prepared.map_err(Interrupted::Failed)?);
        }
        Ok(registered)
    }

    /// One session: join, then lease, trace, upload and heartbeat until the job is done or the
    /// coordinator forgets this worker.
    async fn session(&mut self, client: &mut Client) -> Result<SessionEnd, Interrupted> {
        let registered = self.join(client).await?;
        let worker = registered.worker_id;
        let renderer = self.prepared.as_ref().expect("prepared by join").renderer.clone();
        let mut pipeline = Pipeline::new(renderer, self.pool.clone(), self.config.max_batches.max(1) as usize);
        let mut beat = tokio::time::interval(Duration::from_millis(registered.heartbeat_millis.max(1) as u64));
        beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        beat.reset();
        // When an empty grant said to ask again.
        let mut ask_after = Instant::now();
        loop {
            let wanted = pipeline.room();
            if wanted > 0 && Instant::now() >= ask_after {
                let request =
                    LeaseRequest { worker_id: worker, max_batches: wanted as u32, working_on: pipeline.held() };
                let grant = match client.lease(with_deadline(request)).await {
                    Ok(reply) => reply.into_inner(),
                    Err(s) if s.code() == Code::NotFound => return Ok(SessionEnd::Reregister),
                    Err(s) => return Err(s.into()),
                };
                beat.reset();
                if grant.done {
                    return Ok(SessionEnd::Done);
                }
                pipeline.cancel(&grant.cancelled);
                if grant.batches.is_empty() {
                    ask_after =
                        Instant::now() + Duration::from_millis(grant.retry_after_millis.clamp(50, 5_000) as u64);
                }
                pipeline.queue.extend(grant.batches);
            }
            pipeline.start_next();
            if pipeline.is_idle() {
                tokio::time::sleep_until(ask_after.into()).await;
                continue;
            }
            tokio::select! {
                traced = pipeline::traced(&mut pipeline.tracing) => {
                    let (batch, mut partial) = traced?;
                    crate::faults::apply(batch, &mut partial);
                    pipeline.start_next();
                    // One upload at a time: the previous one ends before this one starts, while the
                    // next batch traces.
                    if let Some((_, upload)) = pipeline.upload.take() {
                        self.accepted += upload.await? as u64;
                    }
                    pipeline.upload = Some((batch, self.upload(client, worker, batch, partial)));
                }
                uploaded = pipeline::uploaded(&mut pipeline.upload) => {
                    self.accepted += uploaded? as u64;
                }
                _ = beat.tick() => {
                    let request = LeaseRequest { worker_id: worker, max_batches: 0, working_on: pipeline.held() };
                    match client.lease(with_deadline(request)).await {
                        Ok(reply) => pipeline.cancel(&reply.into_inner().cancelled),
                        Err(s) if s.code() == Code::NotFound => return Ok(SessionEnd::Reregister),
                        Err(s) if fatal(&s).is_some() => return Err(s.into()),
                        Err(_) => {}
                    }
                }
            }
        }
    }

    /// The upload of a batch's result, to run while the next batch traces.
    fn upload(&self, client: &Client, worker: u64, batch: u64, partial: Partial) -> Upload {
        let (quiet, mut client) = (self.config.quiet, client.clone());
        Box::pin(async move { submit(&mut client, quiet, worker, batch, &partial).await })
    }
}

/// Sends a batch's result; whether the coordinator took it (a refusal is reported and the
/// worker goes on).
async fn submit(client: &mut Client, quiet: bool, worker: u64, batch: u64, partial: &Partial) -> Result<bool, Status> {
    for attempt in 1..=SUBMIT_ATTEMPTS {
        let mut request = Request::new(tokio_stream::iter(convert::chunks(worker, batch, partial)));
        request.set_timeout(connect::SUBMIT_DEADLINE);
        match client.submit(request).await {
            Ok(_) => return Ok(true),
            Err(s) if s.code() == Code::InvalidArgument || s.code() == Code::NotFound => {
                if !quiet {
                    eprintln!("relight-worker: batch {batch} refused: {}", s.message());
                }
                return Ok(false);
            }
            Err(s) if fatal(&s).is_some() || attempt == SUBMIT_ATTEMPTS => return Err(s),
            Err(_) => tokio::time::sleep(Duration::from_millis(200 * attempt as u64)).await,
        }
    }
    Ok(false)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The statuses a coordinator ends a worker with, and the exit code each gives; every other
    /// status is ridden out.
    #[test]
    fn fatal_statuses_give_their_exit_codes() {
        let exit = |status: Status| fatal(&status).map(|f| f.exit);
        assert_eq!(exit(Status::unauthenticated("token")), Some(ExitCode::WrongToken));
        assert_eq!(exit(Status::failed_precondition("version")), Some(ExitCode::IncompatibleVersion));
        assert_eq!(exit(Status::permission_denied("blocklisted")), Some(ExitCode::Blocklisted));
        for ridden_out in [Status::unavailable("gone"), Status::not_found("forgot us"), Status::invalid_argument("x")] {
            assert_eq!(exit(ridden_out), None);
        }
    }
}
