//! Reaching the coordinator: the bearer token on every call, the client, and [`Dial`], which
//! opens a connection — over the network for the binary (an `Endpoint`: `Args::endpoint`), over
//! an in-memory pipe in tests (`tests/in_memory.rs`).

use crate::exit::{ExitCode, Failure};
use relight_proto::v1::coordinator_client::CoordinatorClient;
use relight_proto::MAX_MESSAGE_BYTES;
use std::future::Future;
use std::pin::Pin;
use std::time::Duration;
use tonic::codegen::InterceptedService;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::transport::{Channel, Endpoint};
use tonic::{Request, Status};

/// Deadline of one result upload (and so of the connection's requests).
pub const SUBMIT_DEADLINE: Duration = Duration::from_secs(120);

/// Opens a connection to the coordinator (once per session: a worker that loses its
/// coordinator dials again).
pub trait Dial: Send + Sync {
    fn dial(&self) -> Pin<Box<dyn Future<Output = Result<Channel, tonic::transport::Error>> + Send + '_>>;
}

impl Dial for Endpoint {
    fn dial(&self) -> Pin<Box<dyn Future<Output = Result<Channel, tonic::transport::Error>> + Send + '_>> {
        Box::pin(self.connect())
    }
}

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Clone)]
pub struct Bearer(MetadataValue<Ascii>);

impl Bearer {
    /// The token's header value; a token with characters a header cannot carry is refused.
    pub fn new(token: &str) -> Result<Bearer, Failure> {
        let value = format!("Bearer {}", token.trim()).parse::<MetadataValue<Ascii>>();
        value
            .map(Bearer)
            .map_err(|_| Failure::new(ExitCode::BadArguments, "the token has characters not allowed in a header"))
    }
}

impl Interceptor for Bearer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        request.metadata_mut().insert("authorization", self.0.clone());
        Ok(request)
    }
}

/// The coordinator's client, with the token on every call.
pub type Client = CoordinatorClient<InterceptedService<Channel, Bearer>>;

/// A client over `channel`, with the protocol's message size limits.
pub fn client(channel: Channel, bearer: &Bearer) -> Client {
    CoordinatorClient::with_interceptor(channel, bearer.clone())
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}
