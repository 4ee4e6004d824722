//! The bloodscan server: the jobs domain (a queue with leases and fencing) over a store, the
//! agent and coordinator API v1, the pages, and content-addressed image storage.
//!
//! Data arrives from agents (claim → heartbeat → blobs → stacks → complete) and leaves to
//! reviewers. Layers, top down: `app` merges `api` and `web`, which speak HTTP through `http`
//! and call the domain (`jobs`, `auth`, `admin`, `quality`, `recordings`) through the shared
//! `state`; the domain keeps its state in `storage`. Nothing imports a layer above its own.

pub mod accounts;
pub mod admin;
pub mod api;
pub mod app;
pub mod auth;
pub mod clock;
pub mod credentials;
pub mod disk;
pub mod gates;
pub mod hash;
pub mod http;
pub mod jobs;
pub mod jpeg;
pub mod metrics;
pub mod ratelimit;
pub mod review;
pub mod serve;
pub mod state;
pub mod storage;
pub mod sweep;
pub mod validate;
pub mod web;

use std::net::SocketAddr;
use std::sync::Arc;

pub use bloodscan_protocol::API_PREFIX;

use crate::clock::{SystemClock, WallClock};
use crate::state::io_context;
pub use crate::state::{AppState, BlobsConfig, DatabaseConfig, ServerConfig, StartError};

/// A running server.
#[derive(Debug)]
pub struct RunningServer {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Its state (for tests and admin work in-process).
    pub state: AppState,
    shutdown: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl RunningServer {
    /// Stops accepting, finishes requests in flight, closes the database.
    pub async fn stop(self) -> std::io::Result<()> {
        self.state.queue.close();
        let _ = self.shutdown.send(true);
        let served = self.task.await.map_err(std::io::Error::other);
        if let Some(db) = &self.state.db {
            db.close().await;
        }
        served
    }
}

/// Binds and serves in the background, reaping expired leases every `reap_every` and sweeping
/// orphan files (at once, then every `sweep.every`).
pub async fn start(config: ServerConfig) -> Result<RunningServer, StartError> {
    start_with_clock(config, Arc::new(SystemClock)).await
}

/// [`start`] with a chosen clock.
pub async fn start_with_clock(
    config: ServerConfig,
    clock: Arc<dyn WallClock>,
) -> Result<RunningServer, StartError> {
    let listen = config.listen;
    let reap_every = config.reap_every;
    let state = AppState::open(config, clock).await?;
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .map_err(io_context(format!("listening on {listen}")))?;
    let addr = listener
        .local_addr()
        .map_err(io_context("reading the bound address".into()))?;
    let (shutdown, mut stopped) = tokio::sync::watch::channel(false);
    let reaper_queue = state.queue.clone();
    let mut reaper_stopped = shutdown.subscribe();
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(reap_every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    match reaper_queue.reap().await {
                        Ok(r) if !r.is_empty() => {
                            tracing::info!(requeued = r.requeued, failed = r.failed, timed_out = r.timed_out, batches = r.batches, "reaped leases");
                        }
                        Ok(_) => {}
                        Err(e) => tracing::warn!(error = %e, "reaping leases"),
                    }
                }
                _ = reaper_stopped.changed() => break,
            }
        }
    });
    // Jobs other servers on the same database make claimable wake this one's claimers.
    let follower_queue = state.queue.clone();
    let follower_stopped = shutdown.subscribe();
    tokio::spawn(async move { follower_queue.follow_other_servers(follower_stopped).await });
    tokio::spawn(sweep::periodically(state.sweeper(), shutdown.subscribe()));
    let app = app::router(state.clone());
    let mut limits = state.config.connections.clone();
    limits.max_connections = serve::fit_to_descriptors(limits.max_connections);
    // A trusted proxy speaks for every client behind it.
    limits
        .unlimited_addresses
        .extend(state.config.trusted_proxies.iter().copied());
    tracing::info!(
        max_connections = limits.max_connections,
        header_read_timeout_s = limits.header_read_timeout.as_secs_f64(),
        "connection limits"
    );
    let task = tokio::spawn(async move {
        serve::serve(listener, app, limits, async move {
            let _ = stopped.wait_for(|s| *s).await;
        })
        .await;
    });
    tracing::info!(%addr, "bloodscan-server listening");
    Ok(RunningServer {
        addr,
        state,
        shutdown,
        task,
    })
}
