//! A TCP proxy that makes a network worse, for tests/netns.rs (this kernel has no netem qdisc):
//! every chunk read is written on after `--delay-ms` (each way, so twice that is added to the
//! round trip), and a seeded schedule stalls some connections for a while and resets others
//! (both sockets closed with an RST).
//!
//!     netproxy --to ADDR --listen ADDR [--listen ADDR ...] [--delay-ms 25] [--seed 1]
//!              [--stall-share 0.3] [--reset-share 0.3] [--stats FILE]
//!
//! Per connection, with probability `--stall-share` it stalls (forwards nothing either way) for
//! `STALL` once, at a random time in its first seconds; with probability `--reset-share` it is
//! reset at a random time in its first seconds. `--stats FILE` is rewritten every half second
//! with the counts so far (connections, stalls, resets, bytes each way) as JSON.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio::time::Instant;

/// How long a stall lasts.
const STALL: Duration = Duration::from_millis(1500);
/// Stalls and resets fall within this long of a connection's start.
const TROUBLE_WINDOW_MILLIS: u64 = 8_000;
/// Chunks in flight per direction (then the reader waits: memory stays bounded).
const IN_FLIGHT: usize = 256;
/// Largest chunk read at once.
const CHUNK: usize = 64 * 1024;

struct Options {
    to: SocketAddr,
    listen: Vec<SocketAddr>,
    delay: Duration,
    seed: u64,
    stall_share: f64,
    reset_share: f64,
    stats: Option<std::path::PathBuf>,
}

fn options() -> Result<Options, String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut o = Options {
        to: "127.0.0.1:1".parse().expect("an address"),
        listen: vec![],
        delay: Duration::from_millis(25),
        seed: 1,
        stall_share: 0.3,
        reset_share: 0.3,
        stats: None,
    };
    for pair in args.chunks(2) {
        let value = pair.get(1).ok_or(format!("{}: give a value", pair[0]))?;
        let bad = |e: &dyn std::fmt::Display| format!("{} {value}: {e}", pair[0]);
        let address = || value.parse::<SocketAddr>().map_err(|e| bad(&e));
        let number = || value.parse::<f64>().map_err(|e| bad(&e));
        match pair[0].as_str() {
            "--to" => o.to = address()?,
            "--listen" => o.listen.push(address()?),
            "--delay-ms" => o.delay = Duration::from_secs_f64(number()? / 1e3),
            "--seed" => o.seed = number()? as u64,
            "--stall-share" => o.stall_share = number()?,
            "--reset-share" => o.reset_share = number()?,
            "--stats" => o.stats = Some(value.into()),
            other => return Err(format!("{other}: unknown option")),
        }
    }
    if o.listen.is_empty() {
        return Err("give at least one --listen address".into());
    }
    Ok(o)
}

#[derive(Default)]
struct Counts {
    connections: AtomicU64,
    stalls: AtomicU64,
    resets: AtomicU64,
    bytes_up: AtomicU64,
    bytes_down: AtomicU64,
}

impl Counts {
    fn json(&self) -> String {
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed);
        format!(
            "{{\"connections\": {}, \"stalls\": {}, \"resets\": {}, \"bytes_up\": {}, \"bytes_down\": {}}}\n",
            get(&self.connections),
            get(&self.stalls),
            get(&self.resets),
            get(&self.bytes_up),
            get(&self.bytes_down)
        )
    }
}

/// SplitMix64: the connection's trouble from (seed, connection number) alone.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// What goes wrong on one connection: when it stalls and when it is reset, if ever.
struct Trouble {
    stall_at: Option<Instant>,
    reset_at: Option<Instant>,
}

impl Trouble {
    fn draw(o: &Options, connection: u64, start: Instant) -> Trouble {
        let draw = |k: u64| mix(o.seed ^ mix(connection * 4 + k));
        let unit = |k: u64| (draw(k) >> 11) as f64 / (1u64 << 53) as f64;
        let at = |k: u64| start + Duration::from_millis(draw(k) % TROUBLE_WINDOW_MILLIS);
        Trouble {
            stall_at: (unit(0) < o.stall_share).then(|| at(1)),
            reset_at: (unit(2) < o.reset_share).then(|| at(3)),
        }
    }
}

/// Reads chunks and queues them with the time they may be written.
async fn read_side(mut from: OwnedReadHalf, queue: mpsc::Sender<(Instant, Vec<u8>)>, delay: Duration) {
    let mut buffer = vec![0u8; CHUNK];
    while let Ok(n) = from.read(&mut buffer).await {
        if n == 0 || queue.send((Instant::now() + delay, buffer[..n].to_vec())).await.is_err() {
            break;
        }
    }
}

/// Writes queued chunks when they are due, holding them through the connection's stall.
async fn write_side(
    mut to: OwnedWriteHalf,
    mut queue: mpsc::Receiver<(Instant, Vec<u8>)>,
    stall_at: Option<Instant>,
    bytes: &AtomicU64,
) {
    while let Some((due, chunk)) = queue.recv().await {
        let due = match stall_at {
            Some(at) if due >= at && due < at + STALL => at + STALL,
            _ => due,
        };
        tokio::time::sleep_until(due).await;
        if to.write_all(&chunk).await.is_err() {
            break;
        }
        bytes.fetch_add(chunk.len() as u64, Ordering::Relaxed);
    }
    let _ = to.shutdown().await;
}

/// Forwards one connection both ways until either side closes or its reset time comes.
async fn forward(client: TcpStream, o: Arc<Options>, counts: Arc<Counts>, connection: u64) {
    let Ok(server) = TcpStream::connect(o.to).await else { return };
    let _ = (client.set_nodelay(true), server.set_nodelay(true));
    let trouble = Trouble::draw(&o, connection, Instant::now());
    if trouble.stall_at.is_some() {
        counts.stalls.fetch_add(1, Ordering::Relaxed);
    }
    // Linger 0: closing sends an RST, as a reset does (harmless for ordinary closes here).
    #[allow(deprecated)]
    let _ = (client.set_linger(Some(Duration::ZERO)), server.set_linger(Some(Duration::ZERO)));
    let ((client_read, client_write), (server_read, server_write)) = (client.into_split(), server.into_split());
    let (up_tx, up_rx) = mpsc::channel(IN_FLIGHT);
    let (down_tx, down_rx) = mpsc::channel(IN_FLIGHT);
    let all = async {
        tokio::join!(
            read_side(client_read, up_tx, o.delay),
            read_side(server_read, down_tx, o.delay),
            write_side(server_write, up_rx, trouble.stall_at, &counts.bytes_up),
            write_side(client_write, down_rx, trouble.stall_at, &counts.bytes_down),
        )
    };
    match trouble.reset_at {
        Some(at) => {
            if tokio::time::timeout_at(at, all).await.is_err() {
                counts.resets.fetch_add(1, Ordering::Relaxed); // dropping the halves resets both
            }
        }
        None => {
            all.await;
        }
    }
}

async fn accept_loop(listener: TcpListener, o: Arc<Options>, counts: Arc<Counts>) {
    while let Ok((client, _)) = listener.accept().await {
        let connection = counts.connections.fetch_add(1, Ordering::Relaxed);
        tokio::spawn(forward(client, o.clone(), counts.clone(), connection));
    }
}

fn main() {
    let o = Arc::new(options().unwrap_or_else(|e| {
        eprintln!("netproxy: {e}");
        std::process::exit(2)
    }));
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    runtime.block_on(async {
        let counts = Arc::new(Counts::default());
        for address in &o.listen {
            let listener = TcpListener::bind(address).await.unwrap_or_else(|e| {
                eprintln!("netproxy: cannot listen on {address}: {e}");
                std::process::exit(1)
            });
            tokio::spawn(accept_loop(listener, o.clone(), counts.clone()));
        }
        eprintln!("netproxy: forwarding to {}", o.to);
        loop {
            tokio::time::sleep(Duration::from_millis(500)).await;
            if let Some(path) = &o.stats {
                let temporary = path.with_extension("tmp");
                if std::fs::write(&temporary, counts.json()).is_ok() {
                    let _ = std::fs::rename(&temporary, path);
                }
            }
        }
    });
}
