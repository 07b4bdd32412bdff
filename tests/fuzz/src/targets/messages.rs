//! The coordinator's handling of worker messages, through its own gRPC service methods: each
//! message's bytes decoded as tonic decodes them (prost; a Submit stream through
//! `tonic::codec::Streaming` with the server's message size limit, gRPC framing included),
//! then `Register`, `GetJob`, `Lease` (the heartbeat) or `Submit` (shape, lease and chunk
//! order, the canonical value decoding, assembly, path count, plausibility, verdict, merge).
//! Every execution starts from a fresh coordinator state of one of the fixtures' runs.
//!
//! An input: a fixture byte (`& 7 == 7`: the large run, whose results are two chunks), then
//! records `[kind][length u32 LE][payload]` (kind % 4: Register, GetJob, Lease, Submit; a
//! Submit's payload is the gRPC request body). Seeds are recorded sessions of real workers:
//! register, lease, submit each batch's real result, heartbeat, duplicate submissions, and a
//! second worker. Oracle: the scheduler's done batches are exactly the sum's merged batches.

use crate::driver::{Outcome, Target};
use crate::fixture::Fixture;
use crate::mutate::Rng;
use bytes::Bytes;
use prost::Message;
use relight_cluster::service::{Service, State};
use relight_proto::v1::coordinator_server::Coordinator;
use relight_proto::v1::{GetJobRequest, LeaseRequest, RegisterRequest, ResultChunk};
use relight_proto::{MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use std::sync::Arc;
use tonic::codec::{Codec, Streaming};
use tonic::Request;

/// Live bytes one execution may reach: the large run's state (its sum, 2.3 MB), one result
/// being received (2.3 MB), a Submit body of up to a few MB, tonic's buffers.
const MEMORY_LIMIT: usize = 64 << 20;
/// Longest input: a recorded session of the large run is about 1 MB.
const MAX_INPUT: usize = 4 << 20;

const REGISTER: u8 = 0;
const GET_JOB: u8 = 1;
const LEASE: u8 = 2;
const SUBMIT: u8 = 3;

const WORDS: [&[u8]; 6] = [&[0, 0, 0, 0, 0], &[1], &[2], &[3], &[0xff, 0xff, 0xff, 0xff], &[0x80]];

pub struct Messages {
    small: Fixture,
    large: Fixture,
    runtime: tokio::runtime::Runtime,
}

impl Messages {
    pub fn new() -> Messages {
        let runtime = tokio::runtime::Builder::new_current_thread().build().expect("a runtime");
        Messages { small: Fixture::small(), large: Fixture::large(), runtime }
    }
}

impl Default for Messages {
    fn default() -> Self {
        Messages::new()
    }
}

/// A record of the input format.
pub fn record(kind: u8, payload: &[u8], out: &mut Vec<u8>) {
    out.push(kind);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(payload);
}

/// A Submit's request body: each chunk as a gRPC frame (uncompressed, length big-endian).
pub fn grpc_body(chunks: &[ResultChunk]) -> Vec<u8> {
    let mut body = Vec::new();
    for chunk in chunks {
        let bytes = chunk.encode_to_vec();
        body.push(0);
        body.extend_from_slice(&(bytes.len() as u32).to_be_bytes());
        body.extend_from_slice(&bytes);
    }
    body
}

fn register_request(name: &str) -> RegisterRequest {
    RegisterRequest {
        protocol_version: PROTOCOL_VERSION,
        engine_version: relight_engine::ENGINE_VERSION.to_string(),
        name: name.to_string(),
        threads: 2,
        // One key per worker name: each is an identity of its own to the verification.
        worker_key: name.as_bytes().to_vec(),
    }
}

/// Workers' sessions with the run of `fixture`, recorded: `workers` workers register, fetch
/// the job and lease `per_lease` batches each; every batch's real result is submitted by the
/// worker holding it (and again, a duplicate, if `duplicate`), with heartbeats between; a last
/// heartbeat names every batch (all cancelled: summed).
fn session(fixture: &Fixture, first_byte: u8, workers: u64, per_lease: u64, duplicate: bool) -> Vec<u8> {
    let mut out = vec![first_byte];
    // A fresh scheduler numbers workers from 1.
    for w in 1..=workers {
        record(REGISTER, &register_request(&format!("fuzz/{w}")).encode_to_vec(), &mut out);
        record(GET_JOB, &GetJobRequest { worker_id: w }.encode_to_vec(), &mut out);
    }
    // A fresh scheduler leases the lowest pending batches first, up to 4 a worker.
    let batches = fixture.plan.len() as u64;
    let mut holder = vec![0u64; batches as usize];
    for w in 1..=workers {
        let lease = LeaseRequest { worker_id: w, max_batches: per_lease as u32, working_on: vec![] };
        record(LEASE, &lease.encode_to_vec(), &mut out);
        for b in (w - 1) * per_lease..(w * per_lease).min(batches) {
            holder[b as usize] = w;
        }
    }
    for b in 0..batches {
        let w = holder[b as usize];
        let heartbeat = LeaseRequest { worker_id: w, max_batches: 0, working_on: vec![b] };
        record(LEASE, &heartbeat.encode_to_vec(), &mut out);
        let body = grpc_body(&fixture.chunks(w, b));
        record(SUBMIT, &body, &mut out);
        if duplicate {
            record(SUBMIT, &body, &mut out);
        }
    }
    let last = LeaseRequest { worker_id: 1, max_batches: 4, working_on: (0..batches).collect() };
    record(LEASE, &last.encode_to_vec(), &mut out);
    out
}

/// Runs the records of `input` against `service`, as the coordinator's gRPC server would.
async fn play(service: &Service, mut rest: &[u8]) {
    while let [kind, a, b, c, d, tail @ ..] = rest {
        let length = (u32::from_le_bytes([*a, *b, *c, *d]) as usize).min(tail.len());
        let (payload, tail) = tail.split_at(length);
        rest = tail;
        match kind % 4 {
            REGISTER => {
                if let Ok(m) = RegisterRequest::decode(payload) {
                    let _ = service.register(Request::new(m)).await;
                }
            }
            GET_JOB => {
                if let Ok(m) = GetJobRequest::decode(payload) {
                    let _ = service.get_job(Request::new(m)).await;
                }
            }
            LEASE => {
                if let Ok(m) = LeaseRequest::decode(payload) {
                    let _ = service.lease(Request::new(m)).await;
                }
            }
            _ => {
                let body = http_body_util::Full::new(Bytes::copy_from_slice(payload));
                let decoder = tonic_prost::ProstCodec::<ResultChunk, ResultChunk>::default().decoder();
                let stream = Streaming::new_request(decoder, body, None, Some(MAX_MESSAGE_BYTES));
                let _ = service.submit(Request::new(stream)).await;
            }
        }
    }
}

/// The scheduler's done batches and the sum's merged batches are the same (digests included).
fn agree(state: &State) -> Result<(), String> {
    let mut done = state.scheduler.lock().expect("scheduler lock").done_batches();
    let merged = state.sum.lock().expect("sum lock").merged.clone();
    let mut merged: Vec<_> = merged.into_iter().map(|(batch, digest, _)| (batch, digest)).collect();
    done.sort();
    merged.sort();
    if done != merged {
        return Err(format!(
            "the scheduler has {} batches done, the sum {} merged: {:?} vs {:?}",
            done.len(),
            merged.len(),
            done.iter().map(|d| d.0).collect::<Vec<_>>(),
            merged.iter().map(|d| d.0).collect::<Vec<_>>()
        ));
    }
    Ok(())
}

impl Target for Messages {
    fn name(&self) -> &'static str {
        "messages"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        vec![
            session(&self.small, 0, 1, 4, false),
            session(&self.small, 0, 1, 4, true),
            session(&self.small, 0, 2, 4, false),
            session(&self.small, 0, 3, 1, false),
            session(&self.small, 0, 2, 2, true),
            session(&self.large, 7, 1, 4, false),
        ]
    }

    fn dictionary(&self) -> &[&'static [u8]] {
        &WORDS
    }

    /// Seven mutants of a large-run input in eight run against the small run instead (a
    /// large execution costs about 15 ms, a small one well under 1 ms).
    fn fix_up(&self, rng: &mut Rng, input: &mut Vec<u8>) {
        if input.first().is_some_and(|&b| b & 7 == 7) && !rng.chance(8) {
            input[0] = 0;
        }
    }

    fn max_len(&self) -> usize {
        MAX_INPUT
    }

    fn memory_limit(&self) -> usize {
        MEMORY_LIMIT
    }

    fn execute(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let Some((&which, records)) = input.split_first() else {
            return Ok(Outcome::Refused);
        };
        let fixture = if which & 7 == 7 { &self.large } else { &self.small };
        let service = Service { state: Arc::new(fixture.state()) };
        self.runtime.block_on(play(&service, records));
        agree(&service.state)?;
        Ok(if service.state.all_merged() { Outcome::Accepted } else { Outcome::Refused })
    }
}
