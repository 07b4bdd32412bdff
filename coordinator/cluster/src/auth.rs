//! Shared-token authentication: every RPC but grpc.health.v1 carries
//! `authorization: Bearer <token>`, checked in constant time by an interceptor.

use tonic::{Request, Status};

/// Shortest token accepted.
pub const MIN_TOKEN_BYTES: usize = 16;

/// Largest token file read.
pub const MAX_TOKEN_FILE_BYTES: u64 = 64 << 10;

/// Reads a token file (surrounding whitespace ignored): a regular file of at most
/// [`MAX_TOKEN_FILE_BYTES`].
pub fn read_token(path: &std::path::Path) -> Result<String, String> {
    let bytes = relight_engine::files::read_capped(path, MAX_TOKEN_FILE_BYTES, "token file")
        .map_err(|e| format!("{e} (the token file)"))?;
    let text = String::from_utf8_lossy(&bytes);
    let token = text.trim().to_string();
    if token.len() < MIN_TOKEN_BYTES || token.contains(char::is_whitespace) {
        return Err(format!(
            "{}: the token must be at least {MIN_TOKEN_BYTES} characters without spaces (e.g. `openssl rand -hex 32 > {}`)",
            path.display(),
            path.display()
        ));
    }
    Ok(token)
}

/// A fresh random token (for `--local-workers`).
pub fn random_token() -> String {
    use std::hash::{BuildHasher, Hasher};
    (0..4)
        .map(|i| {
            let mut h = std::collections::hash_map::RandomState::new().build_hasher();
            h.write_u64(i);
            h.write_u128(
                std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_nanos(),
            );
            format!("{:016x}", h.finish())
        })
        .collect()
}

/// Compares in time independent of where the inputs differ.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The server-side interceptor.
#[derive(Clone)]
pub struct TokenCheck {
    expected: std::sync::Arc<Vec<u8>>,
}

impl TokenCheck {
    pub fn new(token: &str) -> TokenCheck {
        TokenCheck { expected: std::sync::Arc::new(format!("Bearer {token}").into_bytes()) }
    }
}

impl tonic::service::Interceptor for TokenCheck {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let given = request.metadata().get("authorization").map(|v| v.as_bytes()).unwrap_or(b"");
        if constant_time_eq(given, &self.expected) {
            // An authenticated request: its connection is not idle (`connections.rs`).
            if let Some(activity) = super::connections::Activity::of(request.extensions()) {
                activity.touch();
            }
            Ok(request)
        } else {
            Err(Status::unauthenticated("wrong or missing token: give the coordinator's token with --token-file"))
        }
    }
}
