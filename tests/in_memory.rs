//! The cluster in one process over in-memory connections (`tokio::io::duplex`, the way tonic's
//! own examples test services): the real coordinator service (`relight_cluster::service`) and
//! the real worker loop (`relight_worker::run`), with no port and no process. The same runs
//! through processes and ports are in `cluster.rs`.

use relight_cluster::scheduler::Config;
use relight_cluster::service::{self, State};
use relight_engine::{Bundle, Job, Overrides, Partial, Renderer};
use relight_proto::convert;
use relight_proto::v1::{GetJobRequest, LeaseRequest, RegisterRequest};
use relight_worker::{connect, Dial, ExitCode};
use std::future::Future;
use std::path::Path;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::io::DuplexStream;
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tonic::transport::{Channel, Endpoint, Server, Uri};
use tonic::Code;

const TOKEN: &str = "in-memory-token-0123456789";

/// Dials the in-memory coordinator: each connection is a fresh duplex pipe whose other end is
/// handed to the server.
struct InMemory {
    endpoint: Endpoint,
    to_server: mpsc::UnboundedSender<DuplexStream>,
}

impl Dial for InMemory {
    fn dial(&self) -> Pin<Box<dyn Future<Output = Result<Channel, tonic::transport::Error>> + Send + '_>> {
        let to_server = self.to_server.clone();
        Box::pin(self.endpoint.connect_with_connector(tower::service_fn(move |_: Uri| {
            let to_server = to_server.clone();
            async move {
                let (client, server) = tokio::io::duplex(1 << 16);
                to_server.send(server).map_err(|_| std::io::Error::other("the coordinator has stopped"))?;
                Ok::<_, std::io::Error>(hyper_util::rt::TokioIo::new(client))
            }
        })))
    }
}

/// The coordinator's service on in-memory connections, and what it logged.
struct Coordinator {
    state: Arc<State>,
    dial: InMemory,
    log: Arc<Mutex<Vec<String>>>,
}

impl Coordinator {
    /// Serves `job` in batches of `batch_size` path ids (call inside a runtime).
    fn start(bundle: &Bundle, job: &Job, renderer: &Renderer, batch_size: u64) -> Coordinator {
        Coordinator::start_edited(bundle, job, renderer, batch_size, |_| {})
    }

    /// [`Coordinator::start`] with the state changed by `edit` before it is served.
    fn start_edited(
        bundle: &Bundle,
        job: &Job,
        renderer: &Renderer,
        batch_size: u64,
        edit: impl FnOnce(&mut State),
    ) -> Coordinator {
        let log = Arc::new(Mutex::new(Vec::new()));
        let sink = log.clone();
        let log_line = Box::new(move |line: String| sink.lock().unwrap().push(line));
        let mut state = State::of_job(bundle, job, renderer, batch_size, Config::default(), log_line);
        edit(&mut state);
        let state = Arc::new(state);
        let (to_server, connections) = mpsc::unbounded_channel::<DuplexStream>();
        let incoming = tokio_stream::wrappers::UnboundedReceiverStream::new(connections).map(Ok::<_, std::io::Error>);
        let routes = Server::builder().add_service(service::authenticated(state.clone(), TOKEN));
        tokio::spawn(routes.serve_with_incoming(incoming));
        let endpoint = Endpoint::from_static("http://in-memory.invalid");
        Coordinator { state, dial: InMemory { endpoint, to_server }, log }
    }

    /// A raw client with the token, for protocol cases the worker loop never makes.
    async fn client(&self) -> connect::Client {
        connect::client(self.dial.dial().await.unwrap(), &connect::Bearer::new(TOKEN).unwrap())
    }

    /// The whole sum of a finished job: every frame taken out of the rolling sum at once (no
    /// serve loop writes frames here), laid out patch-major as the in-process render's.
    fn sum(&self) -> Partial {
        let mut sum = self.state.sum.lock().unwrap();
        let (patches, frames, stats) = (sum.rolling.patches(), sum.rolling.frames(), sum.rolling.stats());
        let finals = sum.rolling.take_final_frames();
        assert_eq!(finals.range(), 0..frames, "every frame is final and none was taken before");
        if let Some(whole) = finals.whole() {
            return whole.clone();
        }
        let mut partial = Partial::zeroed(patches, frames);
        for frame in 0..frames {
            let slab = finals.slab(frame).expect("a frame-major frame");
            for patch in 0..patches {
                let to = (patch * frames + frame) * 3;
                partial.values[to..to + 3].copy_from_slice(&slab[patch * 3..patch * 3 + 3]);
            }
        }
        partial.stats = stats;
        partial
    }
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

/// The convex room's job (8 positions) with `paths` per position, as `--paths` would set it.
fn job(paths: u64) -> (Bundle, Job, Renderer) {
    job_with(Overrides { paths: Some(paths), ..Overrides::default() })
}

/// The convex room's job with `overrides`, as the flags would set them.
fn job_with(overrides: Overrides) -> (Bundle, Job, Renderer) {
    let bundle = Bundle::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/convex_room/job.toml")).unwrap();
    let mut job = bundle.job().unwrap();
    job.apply(&overrides).unwrap();
    let renderer = relight_engine::prepare(&bundle, &job).unwrap();
    (bundle, job, renderer)
}

fn config(token: &str) -> relight_worker::Config {
    relight_worker::Config {
        key: relight_worker::key::fresh(),
        coordinator: "in-memory".into(),
        token: token.into(),
        threads: 1,
        max_batches: 2,
        connect_timeout: Duration::from_secs(10),
        quiet: true,
    }
}

/// Two real worker loops trace a job of uneven batches through the real service; the sum is
/// the in-process render's, bit for bit, and every batch was merged once: as the job is, and
/// with `--continuations 3`, which reaches the workers on the wire (the job as the convex room has
/// it takes 1), their counters passing the coordinator's plausibility check.
#[test]
fn workers_in_memory_reproduce_the_in_process_sum() {
    for continuations in [None, Some(relight_engine::Continuations::Walks(3))] {
        let (bundle, job, renderer) = job_with(Overrides { paths: Some(3_000), continuations, ..Overrides::default() });
        assert_eq!(renderer.settings.continuations, continuations.map_or(1, |_| 3));
        workers_reproduce_the_in_process_sum(&bundle, &job, &renderer);
    }
}

fn workers_reproduce_the_in_process_sum(bundle: &Bundle, job: &Job, renderer: &Renderer) {
    let expected = relight_tests::trace(renderer, 2, 1 << 40);
    runtime().block_on(async {
        let coordinator = Coordinator::start(bundle, job, renderer, 700);
        let batches = coordinator.state.plan.len() as u64;
        assert!(batches >= 30, "{batches} batches: too few to share between two workers");
        let config = config(TOKEN);
        let both = async {
            tokio::join!(
                relight_worker::run(&config, &coordinator.dial),
                relight_worker::run(&config, &coordinator.dial)
            )
        };
        let (a, b) = tokio::time::timeout(Duration::from_secs(120), both).await.expect("the job ends within 120 s");
        let (a, b) = (a.unwrap(), b.unwrap());
        assert!(a.accepted_batches + b.accepted_batches >= batches, "{a:?} {b:?} of {batches}");
        assert!(coordinator.state.scheduler.lock().unwrap().is_done());
        let merged = coordinator.state.meters.merged_batches.load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(merged, batches, "every batch merged exactly once");
        let sum = coordinator.sum();
        assert!(sum.values == expected.values, "the in-memory cluster's sum differs from the in-process render");
        assert_eq!(sum.stats, expected.stats);
    });
}

/// A worker with the wrong token stops at once with exit code 3 and says why.
#[test]
fn a_wrong_token_ends_the_worker_with_its_exit_code() {
    let (bundle, job, renderer) = job(100);
    runtime().block_on(async {
        let coordinator = Coordinator::start(&bundle, &job, &renderer, 100);
        let failure = relight_worker::run(&config("not-the-token-0123456789"), &coordinator.dial).await.unwrap_err();
        assert_eq!(failure.exit, ExitCode::WrongToken, "{failure}");
        assert!(failure.message.contains("token"), "{failure}");
        assert_eq!(coordinator.state.scheduler.lock().unwrap().counts().workers, 0, "nobody registered");
    });
}

/// A worker that resolves the job to another run than the coordinator's (the coordinator's
/// identity says another seed, as an override this worker did not apply would) stops with exit
/// code 4, naming the key, and traces nothing.
#[test]
fn a_worker_that_resolves_another_run_ends_with_exit_code_4() {
    let (bundle, job, renderer) = job(100);
    runtime().block_on(async {
        let other = Job { seed: job.seed + 1, ..job.clone() };
        let identity = relight_engine::identity::Identity::of(&bundle, &other).to_text();
        let coordinator =
            Coordinator::start_edited(&bundle, &job, &renderer, 100, |state| state.job.identity = identity);
        let failure = relight_worker::run(&config(TOKEN), &coordinator.dial).await.unwrap_err();
        assert_eq!(failure.exit, ExitCode::IncompatibleVersion, "{failure}");
        assert!(failure.message.contains("seed"), "{failure}");
        assert_eq!(coordinator.state.meters.merged_batches.load(std::sync::atomic::Ordering::Relaxed), 0);
    });
}

/// An unknown worker is told to register (NOT_FOUND), an old one is refused (FAILED_PRECONDITION),
/// a result for a batch not leased is refused (INVALID_ARGUMENT), and a worker whose result
/// differs from the merged one opens a dispute; once the coordinator's own trace settles it
/// (`verify::audit_one`, the serve loop's part), the worker is stopped (PERMISSION_DENIED) on its
/// next call.
#[test]
fn protocol_refusals_in_memory() {
    let (bundle, job, renderer) = job(100);
    runtime().block_on(async {
        let coordinator = Coordinator::start(&bundle, &job, &renderer, 100);
        let mut client = coordinator.client().await;
        let lease = |worker_id| LeaseRequest { worker_id, max_batches: 1, working_on: vec![] };
        assert_eq!(client.lease(lease(99)).await.unwrap_err().code(), Code::NotFound);
        let register = |protocol_version| RegisterRequest {
            protocol_version,
            engine_version: relight_engine::ENGINE_VERSION.into(),
            name: "test".into(),
            threads: 1,
            worker_key: vec![],
        };
        assert_eq!(client.register(register(0)).await.unwrap_err().code(), Code::FailedPrecondition);
        let me = client.register(register(relight_proto::PROTOCOL_VERSION)).await.unwrap().into_inner().worker_id;
        let batch = client.lease(lease(me)).await.unwrap().into_inner().batches[0];
        let partial = renderer.trace_range(batch.start..batch.end, None);
        let not_leased = convert::chunks(me, batch.id + 1, &partial);
        let refused = client.submit(tokio_stream::iter(not_leased)).await.unwrap_err();
        assert_eq!(refused.code(), Code::InvalidArgument, "{refused:?}");
        assert!(refused.message().contains("never leased"), "{refused:?}");
        client.submit(tokio_stream::iter(convert::chunks(me, batch.id, &partial))).await.unwrap();
        let mut other = partial.clone();
        other.values[0] += 1;
        let disputed = client.submit(tokio_stream::iter(convert::chunks(me, batch.id, &other))).await.unwrap();
        assert!(disputed.into_inner().message.contains("the coordinator traces"), "a dispute opened");
        assert!(relight_cluster::verify::audit_one(&coordinator.state, &renderer), "the dispute is settled");
        assert_eq!(client.lease(lease(me)).await.unwrap_err().code(), Code::PermissionDenied);
        let get_job = client.get_job(GetJobRequest { worker_id: me }).await.unwrap_err();
        assert_eq!(get_job.code(), Code::PermissionDenied);
        assert!(coordinator.log.lock().unwrap().iter().any(|l| l.contains("blocklisted")), "the mismatch is logged");
    });
}
