//! `relight view OUT`: serve the viewer of an output folder until Ctrl-C.

use crate::failure::Failure;
use axum::routing::get;
use axum::Router;
use relight_view::access::{self, Access};
use relight_view::out_folder::OutFolder;
use relight_view::{http, routes};
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(clap::Args, Debug)]
pub struct ViewArgs {
    /// The --out folder of `relight render` or `relight serve` (also while a cluster job runs).
    pub out: PathBuf,
    /// Address to listen on. Off loopback the page needs the token (--token-file).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: IpAddr,
    /// Port (0: any free port). The page's URL is printed on stdout.
    #[arg(long, default_value_t = 7879)]
    pub port: u16,
    /// File holding the token the page asks for (needed when --host is not loopback).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
}

pub fn run(args: ViewArgs) -> Result<(), Failure> {
    let folder = OutFolder::open(&args.out).map_err(Failure::Input)?;
    let token =
        args.token_file.as_deref().map(relight_cluster::auth::read_token).transpose().map_err(Failure::Input)?;
    let address = SocketAddr::new(args.host, args.port);
    Access::new(address, token.as_deref()).map_err(Failure::Input)?; // refuse before binding
    let listener =
        std::net::TcpListener::bind(address).map_err(|e| Failure::Other(format!("cannot listen on {address}: {e}")))?;
    listener.set_nonblocking(true).map_err(|e| Failure::Other(e.to_string()))?;
    let bound = listener.local_addr().map_err(|e| Failure::Other(e.to_string()))?;
    let access = Arc::new(Access::new(bound, token.as_deref()).map_err(Failure::Input)?);
    let status = folder.status().map_err(Failure::Input)?;
    if folder.rebuilt {
        eprintln!(
            "relight: {} has no view.json (an older run): rebuilt it from the job in run.json",
            args.out.display()
        );
    }
    eprintln!(
        "relight: viewing {} ({} frames, {} final, {} patches); Ctrl-C stops",
        args.out.display(),
        status.frames,
        status.final_frames,
        folder.info.patches
    );
    let url = format!("http://{bound}/");
    println!("{url}");
    let guarded = Router::new()
        .route("/", get(routes::page))
        .merge(routes::data_routes(Arc::new(folder)))
        .layer(axum::middleware::from_fn_with_state(access.clone(), access::guard));
    let app = guarded.merge(routes::asset_routes()).merge(access::login_routes(access));
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Failure::Other(format!("cannot start the network runtime: {e}")))?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::from_std(listener).map_err(|e| Failure::Other(e.to_string()))?;
        tokio::select! {
            _ = http::serve(listener, app) => {}
            _ = tokio::signal::ctrl_c() => {}
        }
        Ok(())
    })
}
