//! The worker loop: connect, register, fetch and verify the job, then lease, trace, heartbeat
//! and submit until the coordinator says the job is done.

use crate::Args;
use relight_engine::identity::Identity as RunIdentity;
use relight_engine::{budget, Bundle, Job, Method, Overrides, Partial, Renderer, Sampling};
use relight_proto::v1::coordinator_client::CoordinatorClient;
use relight_proto::v1::{GetJobRequest, JobReply, LeaseRequest, RegisterRequest, ResultChunk, Stats};
use relight_proto::{values, MAX_CHUNK_VALUES, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::codegen::InterceptedService;
use tonic::metadata::MetadataValue;
use tonic::service::Interceptor;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Code, Request, Status};

/// Deadline of every unary RPC.
const RPC_DEADLINE: Duration = Duration::from_secs(30);
/// Deadline of one result upload.
const SUBMIT_DEADLINE: Duration = Duration::from_secs(120);
/// Attempts to deliver one result before dropping it (its lease then expires and it is redone).
const SUBMIT_ATTEMPTS: u32 = 5;

pub struct Failure {
    pub code: i32,
    pub message: String,
}

fn fail(code: i32, message: impl Into<String>) -> Failure {
    Failure { code, message: message.into() }
}

#[derive(Clone)]
struct Bearer(MetadataValue<tonic::metadata::Ascii>);

impl Interceptor for Bearer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        request.metadata_mut().insert("authorization", self.0.clone());
        Ok(request)
    }
}

type Client = CoordinatorClient<InterceptedService<Channel, Bearer>>;

/// Errors that end the worker, as opposed to those it rides out.
fn fatal(status: &Status) -> Option<Failure> {
    match status.code() {
        Code::Unauthenticated => Some(fail(3, format!("the coordinator refused the token: {}", status.message()))),
        Code::FailedPrecondition => Some(fail(4, status.message().to_string())),
        Code::PermissionDenied => Some(fail(5, format!("the coordinator stopped this worker: {}", status.message()))),
        _ => None,
    }
}

/// Largest token or PEM file read: regular files only ([`relight_engine::files`]).
const MAX_SECRET_FILE_BYTES: u64 = 1 << 20;

fn read_file(path: &std::path::Path) -> Result<Vec<u8>, Failure> {
    relight_engine::files::read_capped(path, MAX_SECRET_FILE_BYTES, "token or PEM file")
        .map_err(|e| fail(2, e.to_string()))
}

fn endpoint(args: &Args) -> Result<Endpoint, Failure> {
    let mut endpoint = Endpoint::from_shared(args.coordinator.clone())
        .map_err(|e| fail(2, format!("--coordinator {}: {e}: give a URL like http://host:7878", args.coordinator)))?
        .connect_timeout(Duration::from_secs(5))
        .timeout(SUBMIT_DEADLINE)
        .tcp_keepalive(Some(Duration::from_secs(30)))
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20))
        .keep_alive_while_idle(true);
    if args.coordinator.starts_with("https://") || args.tls_ca.is_some() {
        let mut tls = ClientTlsConfig::new();
        if let Some(ca) = &args.tls_ca {
            tls = tls.ca_certificate(Certificate::from_pem(read_file(ca)?));
        }
        if let (Some(cert), Some(key)) = (&args.tls_cert, &args.tls_key) {
            tls = tls.identity(Identity::from_pem(read_file(cert)?, read_file(key)?));
        }
        endpoint = endpoint.tls_config(tls).map_err(|e| fail(2, format!("TLS: {e}")))?;
    }
    Ok(endpoint)
}

/// Connects, retrying until `--connect-timeout` has passed.
async fn connect(args: &Args, token: &Bearer) -> Result<Client, Failure> {
    let endpoint = endpoint(args)?;
    let deadline = Instant::now() + Duration::from_secs(args.connect_timeout);
    let mut wait = Duration::from_millis(100);
    loop {
        match endpoint.connect().await {
            Ok(channel) => {
                return Ok(CoordinatorClient::with_interceptor(channel, token.clone())
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES))
            }
            Err(e) if Instant::now() >= deadline => {
                return Err(fail(
                    1,
                    format!("cannot reach the coordinator at {} for {} s: {e}", args.coordinator, args.connect_timeout),
                ))
            }
            Err(_) => {
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(Duration::from_secs(2));
            }
        }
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

/// The renderer of the job the coordinator sent, checked against its content hash and plan.
pub fn prepare(reply: &JobReply, threads: usize) -> Result<Prepared, Failure> {
    let bundle = Bundle {
        job_path: reply.job_path.clone().into(),
        job_text: reply.job_text.clone(),
        files: reply.files.clone().into_iter().collect(),
    };
    if bundle.content_hash().as_slice() != reply.content_hash.as_slice() {
        return Err(fail(1, "the job received does not match its content hash: refusing to trace it"));
    }
    let mut job: Job = bundle.job().map_err(|e| fail(1, format!("the coordinator's job is invalid here: {e}")))?;
    let method = reply.method.as_deref().map(str::parse::<Method>).transpose().map_err(|e| fail(1, e))?;
    let sampling = reply.sampling.as_deref().map(str::parse::<Sampling>).transpose().map_err(|e| fail(1, e))?;
    job.apply(&Overrides { method, paths: reply.paths, seed: reply.seed, sampling }).map_err(|e| fail(1, e))?;
    // Every input that changes the bits, as this worker resolves them, must be the coordinator's:
    // an override it did not send (or sent and this worker does not apply) would mix sums.
    let theirs =
        RunIdentity::parse(&reply.identity).map_err(|e| fail(4, format!("the coordinator's job identity: {e}")))?;
    if let Some(d) = RunIdentity::of(&bundle, &job).first_difference(&theirs) {
        return Err(fail(
            4,
            format!(
                "this worker resolves the job to {} = {}, the coordinator to {} = {}: use the same relight release",
                d.key, d.this, d.key, d.written
            ),
        ));
    }
    // Refused before the faces are split if this worker's partial sums cannot fit its memory.
    let scene = bundle
        .scene_for(&job, &budget::Run::worker(threads, reply.batch_size))
        .map_err(|e| fail(1, format!("the coordinator's job cannot be traced here: {e}")))?;
    let renderer = Renderer::new(scene, job.light.clone(), job.settings());
    if renderer.total_paths() != reply.total_paths {
        return Err(fail(
            4,
            format!(
                "this worker plans {} paths, the coordinator {}: versions differ",
                renderer.total_paths(),
                reply.total_paths
            ),
        ));
    }
    Ok(Prepared { hash: reply.content_hash.clone(), renderer: Arc::new(renderer) })
}

/// Splits a batch's partial into chunks of at most `MAX_CHUNK_VALUES` values, each encoded as
/// `relight_proto::values` says (continuing the previous chunk's differences).
pub fn chunks(worker: u64, batch: u64, partial: &Partial) -> Vec<ResultChunk> {
    let pieces: Vec<&[u64]> = partial.values.chunks(MAX_CHUNK_VALUES).collect();
    let count = pieces.len().max(1) as u32;
    let shape = ResultChunk {
        worker_id: worker,
        batch_id: batch,
        chunk_count: count,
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
    let s = partial.stats;
    out.last_mut().expect("at least one chunk").stats = Some(Stats {
        paths: s.paths,
        rays_nearest: s.rays_nearest,
        rays_shadow: s.rays_shadow,
        hits: s.hits,
        escaped: s.escaped,
        truncated: s.truncated,
    });
    out
}

enum SessionEnd {
    Done,
    /// The coordinator forgot us (it restarted): register again.
    Reregister,
}

pub async fn run(args: Args) -> Result<(), Failure> {
    let token = String::from_utf8_lossy(&read_file(&args.token_file)?).into_owned();
    let value = format!("Bearer {}", token.trim()).parse::<MetadataValue<_>>().map_err(|_| {
        fail(2, format!("{}: the token has characters not allowed in a header", args.token_file.display()))
    })?;
    let bearer = Bearer(value);
    let threads =
        budget::check_threads("--threads", args.threads.unwrap_or_else(budget::cores)).map_err(|e| fail(2, e))?;
    let pool =
        Arc::new(rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(|e| fail(1, e.to_string()))?);
    let mut cache: Option<Prepared> = None;
    let started = Instant::now();
    // When the coordinator last answered a registration: a connection that keeps failing after
    // it is up (e.g. TLS refused, the coordinator gone for good) ends the worker in time.
    let mut last_answer = Instant::now();
    // Batches whose results the coordinator took, for the closing line.
    let mut accepted = 0u64;
    loop {
        let mut client = connect(&args, &bearer).await?;
        match session(&args, &mut client, &pool, threads, &mut cache, &mut last_answer, &mut accepted).await {
            Ok(SessionEnd::Done) => {
                if !args.quiet {
                    eprintln!(
                        "relight-worker: the job is done ({:.1} s, {accepted} batches traced and accepted)",
                        started.elapsed().as_secs_f64()
                    );
                }
                return Ok(());
            }
            Ok(SessionEnd::Reregister) => continue,
            Err(status) => {
                if let Some(failure) = fatal(&status) {
                    return Err(failure);
                }
                if last_answer.elapsed() > Duration::from_secs(args.connect_timeout) {
                    return Err(fail(
                        1,
                        format!(
                            "the coordinator at {} has not answered for {} s: {}",
                            args.coordinator,
                            args.connect_timeout,
                            status.message()
                        ),
                    ));
                }
                if !args.quiet {
                    eprintln!("relight-worker: lost the coordinator ({}), reconnecting", status.message());
                }
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
        }
    }
}

async fn session(
    args: &Args,
    client: &mut Client,
    pool: &Arc<rayon::ThreadPool>,
    threads: usize,
    cache: &mut Option<Prepared>,
    last_answer: &mut Instant,
    accepted: &mut u64,
) -> Result<SessionEnd, Status> {
    let name = format!("pid {}", std::process::id());
    let registered = client
        .register(with_deadline(RegisterRequest {
            protocol_version: PROTOCOL_VERSION,
            engine_version: relight_engine::ENGINE_VERSION.to_string(),
            name,
            threads: threads as u32,
            capabilities: vec!["reuse".into(), "classical".into(), "discrete".into()],
        }))
        .await?
        .into_inner();
    let worker = registered.worker_id;
    *last_answer = Instant::now();
    if cache.as_ref().map(|p| &p.hash) != Some(&registered.content_hash) {
        let reply = client.get_job(with_deadline(GetJobRequest { worker_id: worker })).await?.into_inner();
        let prepared = tokio::task::spawn_blocking(move || prepare(&reply, threads))
            .await
            .map_err(|e| Status::internal(e.to_string()))?;
        *cache = Some(prepared.map_err(|f| Status::failed_precondition(f.message))?);
    }
    let renderer = cache.as_ref().expect("prepared above").renderer.clone();
    let heartbeat = Duration::from_millis(registered.heartbeat_millis.max(1) as u64);
    let mut pipeline = Pipeline::new(renderer, pool.clone(), args.max_batches.max(1) as usize);
    let mut beat = tokio::time::interval(heartbeat);
    beat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    beat.reset();
    // When an empty grant said to ask again.
    let mut ask_after = Instant::now();
    loop {
        let wanted = pipeline.room();
        if wanted > 0 && Instant::now() >= ask_after {
            let request = LeaseRequest { worker_id: worker, max_batches: wanted as u32, working_on: pipeline.held() };
            let grant = match client.lease(with_deadline(request)).await {
                Ok(reply) => reply.into_inner(),
                Err(s) if s.code() == Code::NotFound => return Ok(SessionEnd::Reregister),
                Err(s) => return Err(s),
            };
            beat.reset();
            if grant.done {
                return Ok(SessionEnd::Done);
            }
            pipeline.cancel(&grant.cancelled);
            if grant.batches.is_empty() {
                ask_after = Instant::now() + Duration::from_millis(grant.retry_after_millis.clamp(50, 5_000) as u64);
            }
            pipeline.queue.extend(grant.batches);
        }
        pipeline.start_next();
        if pipeline.is_idle() {
            tokio::time::sleep_until(ask_after.into()).await;
            continue;
        }
        tokio::select! {
            traced = traced(&mut pipeline.tracing) => {
                let (batch, partial) = traced?;
                pipeline.start_next();
                // One upload at a time: the previous one ends before this one starts, while the
                // next batch traces.
                if let Some((_, upload)) = pipeline.upload.take() {
                    *accepted += upload.await? as u64;
                }
                let (args, mut client) = (args.clone(), client.clone());
                let upload: Upload = Box::pin(async move { submit(&args, &mut client, worker, batch, &partial).await });
                pipeline.upload = Some((batch, upload));
            }
            uploaded = uploaded(&mut pipeline.upload) => {
                pipeline.upload = None;
                *accepted += uploaded? as u64;
            }
            _ = beat.tick() => {
                let request = LeaseRequest { worker_id: worker, max_batches: 0, working_on: pipeline.held() };
                match client.lease(with_deadline(request)).await {
                    Ok(reply) => pipeline.cancel(&reply.into_inner().cancelled),
                    Err(s) if s.code() == Code::NotFound => return Ok(SessionEnd::Reregister),
                    Err(s) if fatal(&s).is_some() => return Err(s),
                    Err(_) => {}
                }
            }
        }
    }
}

/// A batch's upload: whether the coordinator took its result.
type Upload = std::pin::Pin<Box<dyn std::future::Future<Output = Result<bool, Status>> + Send>>;

/// The batches a worker holds, in order: leased ahead (`queue`), tracing (at most one, on the
/// pool) and uploading (at most one, while the next traces). Holding one leased ahead starts
/// the next trace the moment one ends, with no lease round trip between them; uploading while
/// the next traces keeps the cores busy through the upload. At most `most + 1` batches are
/// held (`most` for tracing, one uploading); the coordinator caps them too.
struct Pipeline {
    renderer: Arc<Renderer>,
    pool: Arc<rayon::ThreadPool>,
    /// Batches held for tracing at once: the one tracing and those leased ahead.
    most: usize,
    queue: std::collections::VecDeque<relight_proto::v1::Batch>,
    tracing: Option<(u64, tokio::task::JoinHandle<Partial>)>,
    upload: Option<(u64, Upload)>,
}

impl Pipeline {
    fn new(renderer: Arc<Renderer>, pool: Arc<rayon::ThreadPool>, most: usize) -> Pipeline {
        Pipeline { renderer, pool, most, queue: Default::default(), tracing: None, upload: None }
    }

    /// Starts tracing the next leased batch if none is tracing.
    fn start_next(&mut self) {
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
    fn room(&self) -> usize {
        self.most.saturating_sub(self.queue.len() + self.tracing.is_some() as usize)
    }

    /// The ids of the batches held, for the coordinator to renew their leases.
    fn held(&self) -> Vec<u64> {
        let (uploading, tracing) = (self.upload.iter().map(|(id, _)| *id), self.tracing.iter().map(|(id, _)| *id));
        uploading.chain(tracing).chain(self.queue.iter().map(|b| b.id)).collect()
    }

    /// Drops leased-ahead batches that others have finished (a batch tracing runs on).
    fn cancel(&mut self, cancelled: &[u64]) {
        self.queue.retain(|batch| !cancelled.contains(&batch.id));
    }

    fn is_idle(&self) -> bool {
        self.tracing.is_none() && self.upload.is_none() && self.queue.is_empty()
    }
}

/// The batch that finishes tracing, and its partial (pending forever if none is tracing).
async fn traced(tracing: &mut Option<(u64, tokio::task::JoinHandle<Partial>)>) -> Result<(u64, Partial), Status> {
    let Some((id, handle)) = tracing.as_mut() else { return std::future::pending().await };
    let (id, partial) = (*id, handle.await);
    *tracing = None;
    Ok((id, partial.map_err(|e| Status::internal(format!("tracing failed: {e}")))?))
}

/// Whether the upload in flight was taken (pending forever if none is in flight).
async fn uploaded(upload: &mut Option<(u64, Upload)>) -> Result<bool, Status> {
    match upload.as_mut() {
        Some((_, upload)) => upload.await,
        None => std::future::pending().await,
    }
}

/// Sends a batch's result; whether the coordinator took it (a refusal is reported and the
/// worker goes on).
async fn submit(args: &Args, client: &mut Client, worker: u64, batch: u64, partial: &Partial) -> Result<bool, Status> {
    for attempt in 1..=SUBMIT_ATTEMPTS {
        let mut request = Request::new(tokio_stream::iter(chunks(worker, batch, partial)));
        request.set_timeout(SUBMIT_DEADLINE);
        match client.submit(request).await {
            Ok(_) => return Ok(true),
            Err(s) if s.code() == Code::InvalidArgument || s.code() == Code::NotFound => {
                if !args.quiet {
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
