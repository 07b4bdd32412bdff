//! `relight-probe`: sends hostile RPCs to a running coordinator for `tests/hostile/run.py`.
//!
//!     relight-probe --coordinator http://HOST:PORT --token-file FILE < cases.jsonl
//!
//! Each stdin line is one case (JSON: which RPC, with which token, and the message's fields,
//! however wrong); each stdout line is its outcome: the gRPC status the coordinator answered
//! (or the transport error), the seconds it took, and whether the coordinator still answers a
//! health check afterwards. The probe registers once and leases one batch first, so that
//! cases may name "its" worker id and batch.

use relight_proto::v1::coordinator_client::CoordinatorClient;
use relight_proto::v1::{Batch, GetJobRequest, LeaseRequest, RegisterRequest, ResultChunk, Stats};
use serde_json::{json, Value};
use std::io::BufRead;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

/// Deadline of one case's RPC.
const DEADLINE: Duration = Duration::from_secs(10);

struct Probe {
    url: String,
    token: String,
    channel: Channel,
    worker: u64,
    batch: Batch,
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let (Some(url), Some(token_file)) = (flag("--coordinator"), flag("--token-file")) else {
        eprintln!("usage: relight-probe --coordinator URL --token-file FILE < cases.jsonl");
        std::process::exit(2);
    };
    let token = std::fs::read_to_string(&token_file).expect("the token file").trim().to_string();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("a runtime");
    runtime.block_on(async move {
        let mut probe = Probe::start(url, token).await;
        for line in std::io::stdin().lock().lines().map_while(Result::ok) {
            let case: Value = serde_json::from_str(&line).expect("a JSON case per line");
            let outcome = probe.run(&case).await;
            println!("{outcome}");
        }
    });
}

impl Probe {
    async fn start(url: String, token: String) -> Probe {
        let channel = tonic::transport::Endpoint::from_shared(url.clone()).unwrap().connect().await.expect("connect");
        let mut probe = Probe { url, token, channel, worker: 0, batch: Batch::default() };
        let mut client = probe.client("good");
        probe.worker = client
            .register(register(relight_proto::PROTOCOL_VERSION, relight_engine::ENGINE_VERSION, 5, 1))
            .await
            .expect("the probe registers")
            .into_inner()
            .worker_id;
        let lease = LeaseRequest { worker_id: probe.worker, max_batches: 1, working_on: vec![] };
        probe.batch = client.lease(lease).await.expect("the probe leases").into_inner().batches[0].clone();
        probe
    }

    /// A client sending `auth`: the right token, a wrong one, none, or a malformed header.
    fn client(
        &self,
        auth: &str,
    ) -> CoordinatorClient<
        tonic::service::interceptor::InterceptedService<
            Channel,
            impl Fn(tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> + Clone,
        >,
    > {
        let header = match auth {
            "good" => Some(format!("Bearer {}", self.token)),
            "wrong" => Some("Bearer not-the-token-0000000000000000".to_string()),
            "prefix" => Some(format!("Bearer {}", &self.token[..self.token.len() - 1])),
            "long" => Some(format!("Bearer {}", "x".repeat(60_000))),
            _ => None,
        };
        let header: Option<tonic::metadata::MetadataValue<_>> = header.map(|h| h.parse().expect("ASCII"));
        CoordinatorClient::with_interceptor(self.channel.clone(), move |mut r: tonic::Request<()>| {
            if let Some(h) = &header {
                r.metadata_mut().insert("authorization", h.clone());
            }
            Ok(r)
        })
        .max_encoding_message_size(64 << 20)
        .max_decoding_message_size(64 << 20)
    }

    fn id(&self, case: &Value, key: &str) -> u64 {
        match &case[key] {
            Value::String(s) if s == "me" => self.worker,
            Value::String(s) if s == "mine" => self.batch.id,
            v => v.as_u64().unwrap_or(0),
        }
    }

    async fn run(&mut self, case: &Value) -> Value {
        let start = Instant::now();
        let auth = case["auth"].as_str().unwrap_or("good");
        let rpc = case["rpc"].as_str().unwrap_or("");
        let status = match rpc {
            "raw" => raw(&self.url, case["hex"].as_str().unwrap_or("")).await,
            _ => {
                let call = self.call(rpc, auth, case);
                match tokio::time::timeout(DEADLINE, call).await {
                    Ok(Ok(())) => "Ok".to_string(),
                    Ok(Err(status)) => format!("{:?}", status.code()),
                    Err(_) => "no answer within 10 s".to_string(),
                }
            }
        };
        let seconds = start.elapsed().as_secs_f64();
        json!({ "id": case["id"], "status": status, "seconds": seconds, "healthy": self.healthy().await })
    }

    async fn call(&self, rpc: &str, auth: &str, case: &Value) -> Result<(), tonic::Status> {
        let mut client = self.client(auth);
        let n = |key: &str| case[key].as_u64().unwrap_or(0);
        match rpc {
            "register" => {
                let engine = case["engine"].as_str().unwrap_or(relight_engine::ENGINE_VERSION);
                let request = register(n("protocol") as u32, engine, n("name_len"), n("threads"));
                client.register(request).await.map(|_| ())
            }
            "get_job" => client.get_job(GetJobRequest { worker_id: self.id(case, "worker") }).await.map(|_| ()),
            "lease" => {
                let working_on = vec![n("working_on_value"); n("working_on_count") as usize];
                let request = LeaseRequest {
                    worker_id: self.id(case, "worker"),
                    max_batches: n("max_batches") as u32,
                    working_on,
                };
                client.lease(request).await.map(|_| ())
            }
            "submit" => {
                let chunks = self.chunks(case);
                client.submit(tokio_stream::iter(chunks)).await.map(|_| ())
            }
            other => Err(tonic::Status::invalid_argument(format!("the probe knows no rpc `{other}`"))),
        }
    }

    /// The result stream a case describes: `chunks` (each with its fields, defaulting to a
    /// well-formed single chunk of the probe's batch), repeated `repeat` times.
    fn chunks(&self, case: &Value) -> Vec<ResultChunk> {
        let specs = case["chunks"].as_array().cloned().unwrap_or_default();
        let repeat = case["repeat"].as_u64().unwrap_or(1).max(1) as usize;
        let mut out = Vec::new();
        for _ in 0..repeat {
            for spec in &specs {
                let n = |key: &str, default: u64| spec[key].as_u64().unwrap_or(default);
                let stats = spec["stats"].as_bool().unwrap_or(true).then(|| Stats {
                    paths: n("paths", self.batch.end - self.batch.start),
                    rays_nearest: n("rays", 10),
                    hits: n("hits", 10),
                    ..Stats::default()
                });
                out.push(ResultChunk {
                    worker_id: if spec["worker"].is_null() { self.worker } else { self.id(spec, "worker") },
                    batch_id: if spec["batch"].is_null() { self.batch.id } else { self.id(spec, "batch") },
                    chunk_index: n("index", 0) as u32,
                    chunk_count: n("count", 1) as u32,
                    patches: n("patches", 0),
                    frames: n("frames", 0),
                    frame_offset: n("frame_offset", 0),
                    offset: n("offset", 0),
                    count: n("values_len", 0),
                    encoded: relight_proto::values::encode(&vec![n("fill", 0); n("values_len", 0) as usize]).into(),
                    stats,
                });
            }
        }
        out
    }

    /// Whether the coordinator still answers grpc.health.v1, on a fresh connection.
    async fn healthy(&self) -> bool {
        let check = async {
            let channel = tonic::transport::Endpoint::from_shared(self.url.clone()).ok()?.connect().await.ok()?;
            let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
            let request = tonic_health::pb::HealthCheckRequest { service: String::new() };
            health.check(request).await.ok()
        };
        tokio::time::timeout(Duration::from_secs(5), check).await.ok().flatten().is_some()
    }
}

fn register(protocol: u32, engine: &str, name_len: u64, threads: u64) -> RegisterRequest {
    RegisterRequest {
        protocol_version: protocol,
        engine_version: engine.to_string(),
        name: "n".repeat(name_len as usize),
        threads: threads as u32,
        worker_key: vec![],
    }
}

/// Sends raw bytes on a fresh TCP connection and reads what comes back for a second: how a
/// junk payload (not gRPC, a broken HTTP/2 preface, HTTP/1) is answered.
async fn raw(url: &str, hex: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let address = url.trim_start_matches("http://");
    let bytes: Vec<u8> =
        (0..hex.len() / 2).filter_map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok()).collect();
    let Ok(mut stream) = tokio::net::TcpStream::connect(address).await else { return "cannot connect".into() };
    if stream.write_all(&bytes).await.is_err() {
        return "closed while sending".into();
    }
    let mut reply = vec![0u8; 1 << 16];
    match tokio::time::timeout(Duration::from_secs(1), stream.read(&mut reply)).await {
        Ok(Ok(0)) => "closed".into(),
        Ok(Ok(n)) => format!("{n} bytes back"),
        Ok(Err(e)) => format!("reset ({})", e.kind()),
        Err(_) => "no reply within 1 s".into(),
    }
}
