//! Who may read the web pages (`relight view`, and the live page of `relight serve`).
//!
//! - Bound to a loopback address, nobody needs a token: only this machine can connect. Requests
//!   must still name a loopback host (`Host: 127.0.0.1`, `localhost` or `[::1]`, any port, so
//!   that an SSH tunnel's local port works), so that a web page elsewhere cannot read them
//!   through a DNS name rebound to 127.0.0.1.
//! - Bound to any other address, every request carries the token: `Authorization: Bearer
//!   TOKEN` (scripts), or the session cookie that `POST /login` with the token sets (browsers).
//!   The cookie holds a random session key drawn at start, never the token; no page contains
//!   the token; a wrong token costs its sender a second (one guess at a time).

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

pub const SESSION_COOKIE: &str = "relight_session";
/// Longest login form accepted.
pub const MAX_LOGIN_BYTES: usize = 4096;
/// The wait after a wrong token (guesses are taken one at a time).
const WRONG_TOKEN_DELAY: Duration = Duration::from_secs(1);

/// The access rule of one listener.
pub struct Access {
    /// `None` on loopback: no token needed.
    secrets: Option<Secrets>,
    /// Serialises wrong guesses.
    guesses: tokio::sync::Mutex<()>,
}

struct Secrets {
    token: [u8; 32],
    session: String,
    session_digest: [u8; 32],
}

fn digest(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

impl Access {
    /// The rule for a listener bound to `bound`: off loopback, `token` is required.
    pub fn new(bound: SocketAddr, token: Option<&str>) -> Result<Access, String> {
        let secrets = match (bound.ip().is_loopback(), token) {
            (true, _) => None,
            (false, None) => {
                return Err(format!(
                    "{bound} is not a loopback address: the pages would be open to the network; give --token-file (or listen on 127.0.0.1)"
                ))
            }
            (false, Some(token)) => {
                let mut key = [0u8; 32];
                getrandom::getrandom(&mut key).map_err(|e| format!("cannot draw a session key: {e}"))?;
                let session: String = key.iter().map(|b| format!("{b:02x}")).collect();
                Some(Secrets { token: digest(token.as_bytes()), session_digest: digest(session.as_bytes()), session })
            }
        };
        Ok(Access { secrets, guesses: tokio::sync::Mutex::new(()) })
    }

    /// Whether requests need the token.
    pub fn needs_token(&self) -> bool {
        self.secrets.is_some()
    }

    /// Whether `headers` may read the pages. Digests are compared, so the time taken says
    /// nothing about the token.
    fn allows(&self, headers: &HeaderMap) -> bool {
        let Some(secrets) = &self.secrets else { return self.names_loopback(headers) };
        let text = |name| headers.get_all(name).iter().filter_map(|v| v.to_str().ok()).collect::<Vec<_>>();
        let bearer = text(header::AUTHORIZATION).into_iter().filter_map(|v| v.strip_prefix("Bearer "));
        let cookies = text(header::COOKIE)
            .into_iter()
            .flat_map(|v| v.split(';'))
            .filter_map(|c| c.trim().strip_prefix(SESSION_COOKIE).and_then(|rest| rest.strip_prefix('=')));
        bearer
            .map(|t| digest(t.trim().as_bytes()) == secrets.token)
            .chain(cookies.map(|c| digest(c.as_bytes()) == secrets.session_digest))
            .any(|ok| ok)
    }

    /// The `Host` header names this machine: `127.x.x.x`, `[::1]` or `localhost`, with or
    /// without a port.
    fn names_loopback(&self, headers: &HeaderMap) -> bool {
        let Some(host) = headers.get(header::HOST).and_then(|h| h.to_str().ok()) else { return false };
        let name = match host.rsplit_once(':') {
            Some((name, port)) if !name.ends_with(':') && port.bytes().all(|b| b.is_ascii_digit()) => name,
            _ => host,
        };
        name == "localhost" || name == "[::1]" || name.parse::<std::net::Ipv4Addr>().is_ok_and(|ip| ip.is_loopback())
    }

    /// `POST /login`'s answer to the form body `token=...`: the session cookie and a redirect
    /// to `/`, or (after a delay) the form again.
    async fn login(&self, form: &[u8]) -> Response {
        let Some(secrets) = &self.secrets else { return redirect_home(None) };
        let given = form_value(form, "token").unwrap_or_default();
        if digest(given.trim().as_bytes()) == secrets.token {
            return redirect_home(Some(&secrets.session));
        }
        let _one_at_a_time = self.guesses.lock().await;
        tokio::time::sleep(WRONG_TOKEN_DELAY).await;
        login_page(StatusCode::UNAUTHORIZED, "That is not the coordinator's token.")
    }
}

fn redirect_home(session: Option<&str>) -> Response {
    let mut response = (StatusCode::SEE_OTHER, [(header::LOCATION, "/")]).into_response();
    if let Some(session) = session {
        let cookie = format!("{SESSION_COOKIE}={session}; HttpOnly; SameSite=Strict; Path=/");
        response.headers_mut().insert(header::SET_COOKIE, cookie.parse().expect("a valid header"));
    }
    response
}

/// The login form (it never holds the token).
fn login_page(status: StatusCode, message: &str) -> Response {
    let page = super::assets::text("login.html").replace("{{message}}", message);
    (status, [(header::CONTENT_TYPE, "text/html; charset=utf-8")], page).into_response()
}

/// The value of `name` in an `application/x-www-form-urlencoded` body.
fn form_value(form: &[u8], name: &str) -> Option<String> {
    let text = std::str::from_utf8(form).ok()?;
    let raw = text.split('&').find_map(|pair| pair.strip_prefix(name)?.strip_prefix('='))?;
    percent_decode(&raw.replace('+', " "))
}

fn percent_decode(text: &str) -> Option<String> {
    let bytes = text.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = std::str::from_utf8(bytes.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// Middleware: lets allowed requests through; others get the login form (pages) or a 401.
pub async fn guard(State(access): State<Arc<Access>>, request: Request, next: Next) -> Response {
    if access.allows(request.headers()) {
        return next.run(request).await;
    }
    if !access.needs_token() {
        let text = "this page answers only requests to a loopback host name (127.0.0.1, localhost)\n";
        return (StatusCode::FORBIDDEN, text).into_response();
    }
    let wants_page =
        request.headers().get(header::ACCEPT).and_then(|v| v.to_str().ok()).is_some_and(|a| a.contains("text/html"));
    if wants_page {
        login_page(StatusCode::UNAUTHORIZED, "")
    } else {
        let text = "the token is needed: send `Authorization: Bearer TOKEN`, or log in at /login\n";
        (StatusCode::UNAUTHORIZED, [(header::WWW_AUTHENTICATE, "Bearer")], text).into_response()
    }
}

/// `GET /login` and `POST /login`, outside the guard.
pub fn login_routes(access: Arc<Access>) -> axum::Router {
    use axum::routing::get;
    let form = |State(access): State<Arc<Access>>| async move {
        if access.needs_token() {
            login_page(StatusCode::OK, "")
        } else {
            redirect_home(None)
        }
    };
    let submit = |State(access): State<Arc<Access>>, body: Body| async move {
        match axum::body::to_bytes(body, MAX_LOGIN_BYTES).await {
            Ok(form) => access.login(&form).await,
            Err(_) => (StatusCode::PAYLOAD_TOO_LARGE, "the login form is too long\n").into_response(),
        }
    };
    axum::Router::new().route("/login", get(form).post(submit)).with_state(access)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(header::HeaderName, &str)]) -> HeaderMap {
        pairs.iter().map(|(k, v)| (k.clone(), v.parse().unwrap())).collect()
    }

    /// Loopback: no token, but only loopback host names, on any port (a tunnel's); a rebound DNS
    /// name is refused.
    #[test]
    fn loopback_needs_no_token_but_a_loopback_host() {
        let access = Access::new("127.0.0.1:8123".parse().unwrap(), None).unwrap();
        assert!(!access.needs_token());
        for host in ["127.0.0.1:8123", "localhost:8123", "[::1]:8123", "127.0.0.7:8123", "localhost:9000", "127.0.0.1"]
        {
            assert!(access.allows(&headers(&[(header::HOST, host)])), "{host}");
        }
        for host in ["evil.example:8123", "evil.example", "10.0.0.1:8123", "127.0.0.1.evil.example:80", "[::2]:8123"] {
            assert!(!access.allows(&headers(&[(header::HOST, host)])), "{host}");
        }
        assert!(!access.allows(&HeaderMap::new()));
    }

    /// Off loopback: the bearer token or the session cookie, nothing else; and no token, no
    /// listener.
    #[test]
    fn elsewhere_the_token_or_its_session_is_needed() {
        let token = "a-token-of-twenty-chars";
        assert!(Access::new("0.0.0.0:8123".parse().unwrap(), None).err().unwrap().contains("--token-file"));
        let access = Access::new("0.0.0.0:8123".parse().unwrap(), Some(token)).unwrap();
        let session = access.secrets.as_ref().unwrap().session.clone();
        assert!(!session.contains(token) && session.len() == 64);
        assert!(access.allows(&headers(&[(header::AUTHORIZATION, &format!("Bearer {token}"))])));
        assert!(access.allows(&headers(&[(header::COOKIE, &format!("a=b; {SESSION_COOKIE}={session}"))])));
        assert!(!access.allows(&headers(&[(header::HOST, "127.0.0.1:8123")])));
        assert!(!access.allows(&headers(&[(header::AUTHORIZATION, "Bearer a-token-of-twenty-charS")])));
        assert!(!access.allows(&headers(&[(header::COOKIE, &format!("{SESSION_COOKIE}={token}"))])));
    }

    #[test]
    fn login_forms_are_decoded() {
        assert_eq!(form_value(b"token=ab%2Bc+d%26e&x=1", "token").as_deref(), Some("ab+c d&e"));
        assert_eq!(form_value(b"x=1", "token"), None);
        assert_eq!(form_value(b"token=%zz", "token"), None);
    }
}
