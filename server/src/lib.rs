//! The bloodscan server: a SQLite job queue with leases and fencing, the agent and coordinator
//! API v1, and content-addressed image storage.
//!
//! Data arrives from agents (claim → heartbeat → blobs → stacks → complete) and leaves to
//! reviewers; it depends only inward, on `bloodscan-protocol`.

pub mod admin;
pub mod api;
pub mod auth;
pub mod clock;
pub mod db;
pub mod error;
pub mod metrics;
pub mod quality;
pub mod queue;
pub mod ratelimit;
pub mod recordings;
pub mod stacks;
pub mod store;
pub mod validate;
pub mod web;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

pub use bloodscan_protocol::API_PREFIX;

use crate::clock::{Clock, SystemClock};
use crate::db::Db;
use crate::metrics::Metrics;
use crate::queue::{Queue, QueueConfig};
use crate::store::{BlobStore, LocalDiskStore};

/// Everything `serve` needs.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Holds `bloodscan.sqlite3`, `blobs/` and `staging/`.
    pub data_dir: PathBuf,
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Lease and retry policy.
    pub queue: QueueConfig,
    /// Largest image accepted, bytes.
    pub blob_limit_bytes: u64,
    /// How often expired leases are reaped.
    pub reap_every: Duration,
    /// SQLite commit durability.
    pub durability: db::Durability,
    /// Mark cookies `Secure` (behind a TLS-terminating proxy).
    pub secure_cookies: bool,
}

impl ServerConfig {
    /// Defaults for a data directory.
    pub fn new(data_dir: PathBuf) -> Self {
        Self {
            data_dir,
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            queue: QueueConfig::default(),
            // A full 8 MP still at OpenFlexure's quality is 2–6 MB.
            blob_limit_bytes: 32 * 1024 * 1024,
            reap_every: Duration::from_secs(1),
            durability: db::Durability::Full,
            secure_cookies: false,
        }
    }
}

/// Shared by every handler.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The database.
    pub db: Db,
    /// The queue over it.
    pub queue: Queue,
    /// Where images live.
    pub store: Arc<dyn BlobStore>,
    /// Where uploads are staged before commit (same filesystem as a local store).
    pub staging_dir: PathBuf,
    /// Time for leases and events.
    pub clock: Arc<dyn Clock>,
    /// Counters and histograms.
    pub metrics: Metrics,
    /// The configuration in force.
    pub config: Arc<ServerConfig>,
    /// Failed-login counters.
    pub logins: ratelimit::LoginLimiter,
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The database.
    #[error(transparent)]
    Db(#[from] db::DbError),
    /// The data directory or the listener.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The error.
        source: std::io::Error,
    },
}

fn io_context(context: String) -> impl FnOnce(std::io::Error) -> StartError {
    move |source| StartError::Io { context, source }
}

impl AppState {
    /// Opens the data directory: database (migrated), blob store, a clean staging directory.
    pub async fn open(config: ServerConfig, clock: Arc<dyn Clock>) -> Result<AppState, StartError> {
        let dir = &config.data_dir;
        std::fs::create_dir_all(dir).map_err(io_context(format!("creating {}", dir.display())))?;
        let db = Db::open_with(dir, config.durability).await?;
        let store = LocalDiskStore::open(dir.join("blobs"))
            .map_err(io_context(format!("opening {}/blobs", dir.display())))?;
        let staging_dir = dir.join("staging");
        clean_staging(&staging_dir)
            .map_err(io_context(format!("cleaning {}", staging_dir.display())))?;
        let queue = Queue::new(db.clone(), clock.clone(), config.queue);
        let metrics = Metrics::new(db.write_counters());
        Ok(AppState {
            db,
            queue,
            store: Arc::new(store),
            staging_dir,
            clock,
            metrics,
            config: Arc::new(config),
            logins: ratelimit::LoginLimiter::new(),
        })
    }
}

/// Uploads cut off by a crash leave `.part` files: no row points at them, so they go.
fn clean_staging(dir: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "part") {
            std::fs::remove_file(&path)?;
        }
    }
    Ok(())
}

/// A running server.
#[derive(Debug)]
pub struct RunningServer {
    /// Where it listens.
    pub addr: SocketAddr,
    /// Its state (for tests and admin work in-process).
    pub state: AppState,
    shutdown: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl RunningServer {
    /// Stops accepting, finishes requests in flight, closes the database.
    pub async fn stop(self) -> std::io::Result<()> {
        self.state.queue.close();
        let _ = self.shutdown.send(true);
        let result = self.task.await.map_err(std::io::Error::other)?;
        self.state.db.close().await;
        result
    }
}

/// Binds and serves in the background, reaping expired leases every `reap_every`.
pub async fn start(config: ServerConfig) -> Result<RunningServer, StartError> {
    start_with_clock(config, Arc::new(SystemClock)).await
}

/// [`start`] with a chosen clock.
pub async fn start_with_clock(
    config: ServerConfig,
    clock: Arc<dyn Clock>,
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
                        Ok(r) if r != queue::Reaped::default() => {
                            tracing::info!(requeued = r.requeued, failed = r.failed, timed_out = r.timed_out, "reaped leases");
                        }
                        Ok(_) => {}
                        Err(e) => tracing::warn!(error = %e, "reaping leases"),
                    }
                }
                _ = reaper_stopped.changed() => break,
            }
        }
    });
    let app = api::router(state.clone());
    let task = tokio::spawn(async move {
        // Connection info gives the login rate limit a client address.
        axum::serve(
            listener,
            app.into_make_service_with_connect_info::<SocketAddr>(),
        )
        .with_graceful_shutdown(async move {
            let _ = stopped.wait_for(|s| *s).await;
        })
        .await
    });
    tracing::info!(%addr, "bloodscan-server listening");
    Ok(RunningServer {
        addr,
        state,
        shutdown,
        task,
    })
}
