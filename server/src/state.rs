//! What every handler shares: the configuration, the domain's queue, the database, the blob
//! store, the clock and the counters, opened from the data directory.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use crate::accounts::AccountStore;
use crate::clock::Clock;
use crate::jobs::JobStore;
use crate::jobs::{Queue, QueueConfig};
use crate::metrics::Metrics;
use crate::ratelimit;
use crate::storage::blobs::{BlobStore, LocalDiskStore};
use crate::storage::objects::{ObjectBlobStore, ObjectCache};
use crate::storage::postgres::{PostgresAccountStore, PostgresJobStore, PostgresLoginFailures};
use crate::storage::sqlite::{self as db, Db, SqliteAccountStore, SqliteJobStore};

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
    pub connections: crate::serve::ConnectionLimits,
    /// The largest image frame accepted (the camera's full resolution).
    pub image_limits: crate::jpeg::ImageLimits,
    /// How often orphan and temporary files are swept, and how old they must be.
    pub sweep: SweepConfig,
    /// When set, `/metrics` answers only `Authorization: Bearer` with this token.
    pub metrics_token: Option<String>,
    /// Where images are kept.
    pub blobs: BlobsConfig,
    /// Where the queue, users, sessions and microscopes are kept.
    pub database: DatabaseConfig,
    /// How much slide, thumbnail and recording work may run at once.
    pub derived: crate::derived::DerivedConfig,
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
            connections: crate::serve::ConnectionLimits::default(),
            image_limits: crate::jpeg::ImageLimits::default(),
            sweep: SweepConfig::default(),
            metrics_token: None,
            blobs: BlobsConfig::DataDir,
            database: DatabaseConfig::DataDir,
            derived: crate::derived::DerivedConfig::default(),
        }
    }
}

/// When the orphan and temporary files are swept (`crate::sweep`), how old they must be, how
/// long trashed blobs are kept, and how much of the store one sweep may take.
#[derive(Debug, Clone, Copy)]
pub struct SweepConfig {
    /// Time between sweeps (the first runs at start-up).
    pub every: Duration,
    /// Files younger than this are left alone.
    pub grace: Duration,
    /// Trashed blobs are deleted for good this long after they were trashed.
    pub retention: Duration,
    /// A sweep refuses when its orphans are more than this share of the store…
    pub max_orphan_share: f64,
    /// …and more than this many.
    pub orphans_always_allowed: u64,
}

impl Default for SweepConfig {
    fn default() -> Self {
        // An upload, thumbnail or recording being written is touched far more often than hourly.
        Self {
            every: Duration::from_secs(3600),
            grace: Duration::from_secs(3600),
            // Long enough to notice a wrong sweep and restore a backup over a holiday.
            retention: Duration::from_secs(14 * 24 * 3600),
            // A crash or a lost lease leaves a handful of orphans, never a twentieth of a store.
            max_orphan_share: 0.05,
            orphans_always_allowed: 10,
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
    /// Thumbnails and recordings every replica shares, beside the images in their bucket; with
    /// images on local disk they are cached in the data directory instead.
    pub shared_cache: Option<ObjectCache>,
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
    /// Recordings being built, one build per version.
    pub recording_builds: crate::gates::NamedGates,
    /// Blob commits against the orphan sweep.
    pub sweep_gate: crate::gates::CommitGate,
    /// The identity the database and the blob store share (checked at start-up).
    pub store_id: String,
    /// The budget slides, thumbnails and recordings are made within.
    pub derived: crate::derived::Budget,
}

impl AppState {
    /// Opens the data directory: database (migrated), blob store, a clean staging directory.
    pub async fn open(config: ServerConfig, clock: Arc<dyn Clock>) -> Result<AppState, StartError> {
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
                    Metrics::new(&db::WriteCounters::default()),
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
        let derived = crate::derived::Budget::new(config.derived);
        Ok(AppState {
            db,
            accounts,
            queue,
            blobs,
            shared_cache,
            staging_dir,
            clock,
            metrics,
            config: Arc::new(config),
            logins,
            recording_builds: Default::default(),
            sweep_gate: Default::default(),
            store_id,
            derived,
        })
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

/// The blob store `config` names, checked to answer before the server takes requests.
/// The blob store, and the cache of derived files beside it when that is shared (a bucket).
async fn open_blobs(
    dir: &Path,
    config: &BlobsConfig,
) -> Result<(Arc<dyn BlobStore>, Option<ObjectCache>), StartError> {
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
            let cache = ObjectCache::beside(&store);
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
