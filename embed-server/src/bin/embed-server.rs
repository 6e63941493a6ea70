//! `embed-server`: serve promptable embeddings over HTTP.

use std::future::IntoFuture;
use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use embed_server::{ServerState, http};
use tokio::net::TcpListener;

#[derive(Parser)]
#[command(
    version,
    about = "Batched promptable embeddings from a vision-language model"
)]
struct Args {
    /// Address to bind; localhost unless told otherwise.
    #[arg(long, env = "EMBED_SERVER_HOST", default_value = "127.0.0.1")]
    host: std::net::IpAddr,
    /// Port to bind; 0 picks a free one (the log line says which).
    #[arg(long, env = "EMBED_SERVER_PORT", default_value_t = 8080)]
    port: u16,
    /// Seconds in-flight requests get to finish after SIGTERM/SIGINT.
    #[arg(long, env = "EMBED_SERVER_DRAIN_SECS", default_value_t = 30)]
    drain_secs: u64,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let addr = SocketAddr::new(args.host, args.port);
    let listener = TcpListener::bind(addr).await.with_context(|| {
        format!("could not bind {addr}: is another server on that port? try --port")
    })?;
    let bound = listener.local_addr()?;
    let state = ServerState::new();
    state.set_ready(true);
    tracing::info!(addr = %bound, "listening on http://{bound}");

    // On SIGTERM/SIGINT: readiness goes 503, the listener stops accepting,
    // and in-flight requests get `drain_secs` to finish.
    let (signalled_tx, signalled_rx) = tokio::sync::oneshot::channel::<()>();
    let drain_state = state.clone();
    let shutdown = async move {
        shutdown_signal().await;
        tracing::info!("shutting down: readiness off, draining in-flight requests");
        drain_state.set_ready(false);
        let _ = signalled_tx.send(());
    };
    let mut server = tokio::spawn(
        axum::serve(listener, http::router(state))
            .with_graceful_shutdown(shutdown)
            .into_future(),
    );
    let drain = Duration::from_secs(args.drain_secs);
    let drain_deadline = async move {
        match signalled_rx.await {
            Ok(()) => tokio::time::sleep(drain).await,
            Err(_) => std::future::pending().await,
        }
    };
    tokio::select! {
        joined = &mut server => joined.context("server task panicked")?.context("server failed")?,
        () = drain_deadline => tracing::warn!(?drain, "drain deadline passed; exiting with requests in flight"),
    }
    tracing::info!("stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "could not listen for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut sig) => {
                sig.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "could not listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
