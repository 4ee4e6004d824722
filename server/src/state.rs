//! What every handler shares: the configuration, the domain's queue, the database, the blob
//! store, the clock and the counters, opened from the data directory.

use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::accounts::AccountStore;
use crate::clock::WallClock;
use crate::jobs::JobStore;
use crate::jobs::{BlobStore, SharedCache};
use crate::jobs::{Queue, QueueConfig};
use crate::metrics::Metrics;
use crate::ratelimit;
use crate::review::Review;
use crate::storage::blobs::LocalDiskStore;
use crate::storage::objects::{ObjectBlobStore, ObjectCache};
use crate::storage::postgres::{PostgresAccountStore, PostgresJobStore, PostgresLoginFailures};
use crate::storage::sqlite::{self as db, Db, SqliteAccountStore, SqliteJobStore};
pub use crate::sweep::SweepConfig;
use crate::sweep::Sweeper;

/// Clinics labelled by name in `/metrics` unless configured: a few hundred series at most.
pub const DEFAULT_METRICS_CLINICS: usize = 20;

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
    /// Proxies whose `X-Forwarded-For` names the client (the login limit counts by address).
    pub trusted_proxies: Vec<std::net::IpAddr>,
    /// Open connections and header-read (idle) timeout.
    pub connections: ConnectionLimits,
    /// The largest image frame accepted (the camera's full resolution).
    pub image_limits: crate::jpeg::ImageLimits,
    /// How often orphan and temporary files are swept, and how old they must be.
    pub sweep: SweepConfig,
    /// When set, `/metrics` answers only `Authorization: Bearer` with this token.
    pub metrics_token: Option<String>,
    /// Clinics whose series `/metrics` labels by name (the first made); the rest are `other`.
    pub metrics_clinics: usize,
    /// Where images are kept.
    pub blobs: BlobsConfig,
    /// Where the queue, users, sessions and microscopes are kept.
    pub database: DatabaseConfig,
    /// How much slide, thumbnail and recording work may run at once.
    pub derived: crate::review::derived::DerivedConfig,
}

/// What one client can hold of the server's connections and time.
#[derive(Debug, Clone)]
pub struct ConnectionLimits {
    /// Open connections at most; past this, new ones wait in the kernel's backlog.
    pub max_connections: usize,
    /// A request's headers must arrive within this, and an idle keep-alive connection is
    /// closed after it.
    pub header_read_timeout: Duration,
    /// Longest a shutdown waits for requests in flight.
    pub drain_timeout: Duration,
    /// Open connections one client address may hold; past this its new ones are closed at once.
    pub max_per_address: usize,
    /// Addresses the per-address cap does not apply to (a reverse proxy speaks for many).
    pub unlimited_addresses: Vec<IpAddr>,
    /// How request bodies must arrive.
    pub body: BodyLimits,
}

impl Default for ConnectionLimits {
    fn default() -> Self {
        Self {
            max_connections: 4096,
            header_read_timeout: Duration::from_secs(10),
            drain_timeout: Duration::from_secs(30),
            // A microscope uses one or two; a clinic's NAT shares one address among dozens.
            max_per_address: 256,
            unlimited_addresses: Vec::new(),
            body: BodyLimits::default(),
        }
    }
}

/// The pace a request body must keep: after `grace`, at least `min_bytes_per_s` on average,
/// and all of it within `deadline`. A body that falls behind fails its request (a 4xx), and the
/// connection closes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyLimits {
    /// Slowest average rate accepted once the grace period is over, bytes/s.
    pub min_bytes_per_s: f64,
    /// Time a body may take to start flowing.
    pub grace: Duration,
    /// Longest any body may take.
    pub deadline: Duration,
}

impl Default for BodyLimits {
    fn default() -> Self {
        // 1 KiB/s is far below a 2G link (~6 KB/s); a 6 MB still at it would need 100 min, so
        // the deadline, not the rate, is what bounds a large upload on a slow link.
        Self {
            min_bytes_per_s: 1024.0,
            grace: Duration::from_secs(10),
            deadline: Duration::from_secs(600),
        }
    }
}

/// Where the server keeps its state.
#[derive(Debug, Clone, Default)]
pub enum DatabaseConfig {
    /// `bloodscan.sqlite3` in the data directory.
    #[default]
    DataDir,
    /// A PostgreSQL database, which several replicas may share.
    Postgres(crate::storage::postgres::PgConfig),
}

/// Where the server keeps images.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum BlobsConfig {
    /// Files under the data directory's `blobs/`.
    #[default]
    DataDir,
    /// An S3-compatible bucket.
    S3(crate::storage::objects::S3Config),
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
            trusted_proxies: Vec::new(),
            connections: ConnectionLimits::default(),
            image_limits: crate::jpeg::ImageLimits::default(),
            sweep: SweepConfig::default(),
            metrics_token: None,
            metrics_clinics: DEFAULT_METRICS_CLINICS,
            blobs: BlobsConfig::DataDir,
            database: DatabaseConfig::DataDir,
            derived: crate::review::derived::DerivedConfig::default(),
        }
    }
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// The database.
    #[error(transparent)]
    Db(#[from] db::DbError),
    /// PostgreSQL.
    #[error(transparent)]
    Postgres(#[from] crate::storage::postgres::PgError),
    /// The database and the blob store do not belong together.
    #[error("refusing to start on {location}: {reason}")]
    Store {
        /// Where the blob store is.
        location: String,
        /// Why.
        reason: crate::jobs::identity::Mismatch,
    },
    /// Reading or writing the store identity.
    #[error("checking the store identity: {0}")]
    Identity(String),
    /// The data directory or the listener.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// The error.
        source: std::io::Error,
    },
}

pub(crate) fn io_context(context: String) -> impl FnOnce(std::io::Error) -> StartError {
    move |source| StartError::Io { context, source }
}

/// Shared by every handler.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The SQLite database, when the server runs on one (closed at shutdown).
    pub db: Option<Db>,
    /// Users, sessions and microscopes.
    pub accounts: Arc<dyn AccountStore>,
    /// The jobs domain.
    pub queue: Queue,
    /// Where images live.
    pub blobs: Arc<dyn BlobStore>,
    /// Where uploads are staged before commit (same filesystem as a local store).
    pub staging_dir: PathBuf,
    /// Time for leases and events.
    pub clock: Arc<dyn WallClock>,
    /// Counters and histograms.
    pub metrics: Metrics,
    /// The configuration in force.
    pub config: Arc<ServerConfig>,
    /// Failed-login counters.
    pub logins: ratelimit::LoginLimiter,
    /// Blob commits against the orphan sweep.
    pub sweep_gate: crate::gates::CommitGate,
    /// The identity the database and the blob store share (checked at start-up).
    pub store_id: String,
    /// What reviewers see: slides, recordings, thumbnails, archives, quality (made within one
    /// budget, cached in the data directory and, with images in a bucket, shared through it).
    pub review: Review,
}

impl AppState {
    /// Opens the data directory: database (migrated), blob store, a clean staging directory.
    pub async fn open(
        config: ServerConfig,
        clock: Arc<dyn WallClock>,
    ) -> Result<AppState, StartError> {
        let dir = &config.data_dir;
        std::fs::create_dir_all(dir).map_err(io_context(format!("creating {}", dir.display())))?;
        let (db, jobs, accounts, metrics, logins): (
            Option<Db>,
            Arc<dyn JobStore>,
            Arc<dyn AccountStore>,
            _,
            ratelimit::LoginLimiter,
        ) = match &config.database {
            DatabaseConfig::DataDir => {
                let db = Db::open_with(dir, config.durability).await?;
                let metrics = Metrics::new(db.write_counters());
                (
                    Some(db.clone()),
                    Arc::new(SqliteJobStore::new(db.clone())),
                    Arc::new(SqliteAccountStore::new(db)),
                    metrics,
                    // One server: the memory count is the whole count.
                    ratelimit::LoginLimiter::new(),
                )
            }
            DatabaseConfig::Postgres(pg) => {
                let pool = crate::storage::postgres::open(pg).await?;
                (
                    None,
                    Arc::new(PostgresJobStore::new(pool.clone())),
                    Arc::new(PostgresAccountStore::new(pool.clone())),
                    Metrics::new(&crate::metrics::WriteCounters::default()),
                    ratelimit::LoginLimiter::new()
                        .with_shared(Arc::new(PostgresLoginFailures::new(pool))),
                )
            }
        };
        let (blobs, shared_cache) = open_blobs(dir, &config.blobs).await?;
        let store_id = check_identity(jobs.as_ref(), blobs.as_ref(), clock.now_ms()).await?;
        tracing::info!(store_id, blobs = %blobs.location(), "store identity");
        let staging_dir = dir.join("staging");
        clean_staging(&staging_dir)
            .map_err(io_context(format!("cleaning {}", staging_dir.display())))?;
        let queue = Queue::new(jobs, clock.clone(), config.queue);
        let review = Review::new(
            queue.clone(),
            blobs.clone(),
            shared_cache,
            dir.clone(),
            config.image_limits,
            crate::review::derived::Budget::new(config.derived),
        );
        Ok(AppState {
            db,
            accounts,
            queue,
            blobs,
            staging_dir,
            clock,
            metrics,
            config: Arc::new(config),
            logins,
            sweep_gate: Default::default(),
            store_id,
            review,
        })
    }
}

impl AppState {
    /// The sweeper over this server's stores, with the identity it started with.
    pub fn sweeper(&self) -> Sweeper {
        Sweeper {
            queue: self.queue.clone(),
            blobs: self.blobs.clone(),
            gate: self.sweep_gate.clone(),
            store_id: self.store_id.clone(),
            config: self.config.sweep,
            data_dir: self.config.data_dir.clone(),
            staging_dir: self.staging_dir.clone(),
        }
    }
}

/// Checks that the database and the blob store belong together (`jobs::identity`), marking
/// whichever lacks the identity; the identity they share.
pub async fn check_identity(
    jobs: &dyn JobStore,
    blobs: &dyn BlobStore,
    now_ms: i64,
) -> Result<String, StartError> {
    use crate::jobs::identity::{Facts, Verdict, judge};
    let fail = |e: &dyn std::fmt::Display| StartError::Identity(e.to_string());
    let database_id = jobs.store_identity().await.map_err(|e| fail(&e))?;
    let store_id = blobs.identity().await.map_err(|e| fail(&e))?;
    // Counting the store costs listings: only when one side is unmarked.
    let (recorded_blobs, store_holds_blobs) = match (&database_id, &store_id) {
        (Some(_), Some(_)) => (0, false),
        _ => (
            jobs.recorded_blobs().await.map_err(|e| fail(&e))?,
            blobs.holds_blobs().await.map_err(|e| fail(&e))?,
        ),
    };
    let facts = Facts {
        database_id,
        store_id,
        recorded_blobs,
        store_holds_blobs,
    };
    let id = match judge(&facts) {
        Verdict::Matched => return Ok(facts.database_id.unwrap_or_default()),
        Verdict::Refuse(reason) => {
            return Err(StartError::Store {
                location: blobs.location(),
                reason,
            });
        }
        Verdict::Mark(id) => id,
        Verdict::Mint => uuid::Uuid::new_v4().to_string(),
    };
    // The database first: of servers starting together it picks one identity for all.
    let id = jobs
        .claim_store_identity(&id, now_ms)
        .await
        .map_err(|e| fail(&e))?;
    let marked = blobs.mark_identity(&id).await.map_err(|e| fail(&e))?;
    if marked != id {
        return Err(StartError::Store {
            location: blobs.location(),
            reason: crate::jobs::identity::Mismatch::Different {
                database_id: id,
                store_id: marked,
            },
        });
    }
    Ok(id)
}

/// The blob store `config` names, checked to answer before the server takes requests, and the
/// cache of derived files beside it when that is shared (a bucket).
async fn open_blobs(
    dir: &Path,
    config: &BlobsConfig,
) -> Result<(Arc<dyn BlobStore>, Option<Arc<dyn SharedCache>>), StartError> {
    match config {
        BlobsConfig::DataDir => {
            let store = LocalDiskStore::open(dir.join("blobs"))
                .map_err(io_context(format!("opening {}/blobs", dir.display())))?;
            Ok((Arc::new(store), None))
        }
        BlobsConfig::S3(s3) => {
            let at = format!(
                "s3://{}/{} at {}",
                s3.bucket,
                s3.prefix,
                s3.endpoint.as_deref().unwrap_or("AWS")
            );
            let store = ObjectBlobStore::s3(s3)
                .map_err(|e| io_context(format!("configuring {at}"))(std::io::Error::other(e)))?;
            store
                .check()
                .await
                .map_err(io_context(format!("reaching {at}")))?;
            let cache: Arc<dyn SharedCache> = Arc::new(ObjectCache::beside(&store));
            Ok((Arc::new(store), Some(cache)))
        }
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
