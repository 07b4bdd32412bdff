//! The coordinator's connections: at most [`MAX_CONNECTIONS`] at once, and each closed once it
//! has gone `idle` without a request (or [`FIRST_REQUEST`] after it was accepted without one).
//! Idle connections were never closed: 500 held through a run cost 500 descriptors and tasks,
//! and enough of them would exhaust the process. HTTP/2 keepalive closes connections whose peer
//! is gone, not live ones that never ask anything, so a request is what counts: an
//! authenticated RPC or a health check touches its connection's [`Activity`] (`auth.rs`).

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tokio_stream::{Stream, StreamExt};
use tonic::transport::server::{Connected, TcpConnectInfo};

/// Most connections at once: one per worker the scheduler takes (4,096), and room for probes.
pub const MAX_CONNECTIONS: usize = 4096 + 256;
/// A connection that sends no request this long after it is accepted is closed (at most: an
/// idle timeout below it applies instead).
pub const FIRST_REQUEST: Duration = Duration::from_secs(10);

/// When a connection last carried a request: what its request extensions hold.
#[derive(Clone, Debug)]
pub struct Activity {
    epoch: Instant,
    /// Milliseconds from `epoch` to the last request.
    last: Arc<AtomicU64>,
    requested: Arc<AtomicBool>,
    pub tcp: TcpConnectInfo,
}

impl Activity {
    /// Records a request on this connection, now.
    pub fn touch(&self) {
        self.last.store(self.epoch.elapsed().as_millis() as u64, Ordering::Relaxed);
        self.requested.store(true, Ordering::Relaxed);
    }

    /// The activity of the connection a request came on, plain or TLS.
    pub fn of(extensions: &tonic::Extensions) -> Option<&Activity> {
        let tls = || extensions.get::<tonic::transport::server::TlsConnectInfo<Activity>>().map(|t| t.get_ref());
        extensions.get::<Activity>().or_else(tls)
    }
}

/// Where a request came from: its watched connection's peer (plain or TLS), or what tonic knows of
/// a connection this module did not accept (in-memory transports).
pub fn peer_address<T>(request: &tonic::Request<T>) -> Option<std::net::SocketAddr> {
    Activity::of(request.extensions()).and_then(|activity| activity.tcp.remote_addr()).or_else(|| request.remote_addr())
}

/// Timeouts of idle connections.
#[derive(Clone, Copy, Debug)]
pub struct Timeouts {
    pub first_request: Duration,
    pub idle: Duration,
}

impl Timeouts {
    /// Closes connections `idle` after their last request, and [`FIRST_REQUEST`] (or `idle`, if
    /// less) after they were accepted without one.
    pub fn new(idle: Duration) -> Timeouts {
        Timeouts { first_request: FIRST_REQUEST.min(idle), idle }
    }
}

/// A TCP connection that fails its next read once it has been idle too long.
pub struct Watched {
    stream: TcpStream,
    activity: Activity,
    accepted: u64,
    timeouts: Timeouts,
    timer: Pin<Box<Sleep>>,
    _permit: OwnedSemaphorePermit,
}

impl Watched {
    /// When the connection is idle for good, milliseconds from the epoch.
    fn deadline(&self) -> u64 {
        if self.activity.requested.load(Ordering::Relaxed) {
            self.activity.last.load(Ordering::Relaxed) + self.timeouts.idle.as_millis() as u64
        } else {
            self.accepted + self.timeouts.first_request.as_millis() as u64
        }
    }

    /// Whether the connection is idle past its deadline; else the timer is set for the deadline.
    fn expired(&mut self, cx: &mut Context<'_>) -> bool {
        while self.timer.as_mut().poll(cx).is_ready() {
            let (deadline, now) = (self.deadline(), self.activity.epoch.elapsed().as_millis() as u64);
            if now >= deadline {
                return true;
            }
            let at = tokio::time::Instant::from_std(self.activity.epoch + Duration::from_millis(deadline));
            self.timer.as_mut().reset(at);
        }
        false
    }
}

impl AsyncRead for Watched {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        if self.expired(cx) {
            return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "no request: the connection is idle")));
        }
        Pin::new(&mut self.stream).poll_read(cx, buf)
    }
}

impl AsyncWrite for Watched {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, bytes: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, bytes)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

impl Connected for Watched {
    type ConnectInfo = Activity;

    fn connect_info(&self) -> Activity {
        self.activity.clone()
    }
}

/// Connections waiting to be accepted at most (the kernel drops the rest's first SYN, and they
/// connect a second or more later): a farm's workers may all connect at once.
pub const BACKLOG: u32 = 1024;

/// A listener on `address` with a backlog of [`BACKLOG`].
pub fn listen(address: std::net::SocketAddr) -> io::Result<TcpListener> {
    let socket = if address.is_ipv4() { tokio::net::TcpSocket::new_v4()? } else { tokio::net::TcpSocket::new_v6()? };
    #[cfg(unix)]
    socket.set_reuseaddr(true)?;
    socket.bind(address)?;
    socket.listen(BACKLOG)
}

/// The connections `listener` accepts, each watched for idleness; past [`MAX_CONNECTIONS`] at
/// once a new one is closed as soon as it is accepted (`log` says so, once).
pub fn incoming(
    listener: TcpListener,
    timeouts: Timeouts,
    log: impl Fn(String) + Send + 'static,
) -> impl Stream<Item = io::Result<Watched>> {
    let permits = Arc::new(Semaphore::new(MAX_CONNECTIONS));
    let epoch = Instant::now();
    let mut warned = false;
    tokio_stream::wrappers::TcpListenerStream::new(listener).filter_map(move |accepted| {
        let stream = match accepted {
            Ok(stream) => stream,
            Err(e) => return Some(Err(e)),
        };
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            if !std::mem::replace(&mut warned, true) {
                log(format!("{MAX_CONNECTIONS} connections are open: closing new ones until some close"));
            }
            return None;
        };
        let tcp = stream.connect_info();
        let now = epoch.elapsed().as_millis() as u64;
        let activity = Activity { epoch, last: Arc::new(AtomicU64::new(now)), requested: Default::default(), tcp };
        let timer = Box::pin(tokio::time::sleep(timeouts.first_request));
        Some(Ok(Watched { stream, activity, accepted: now, timeouts, timer, _permit: permit }))
    })
}
