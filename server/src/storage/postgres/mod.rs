//! PostgreSQL: a connection pool, the migrations in `migrations/postgres/` applied at start-up,
//! and the jobs domain's store on it. Unlike SQLite's one writer, every replica and connection
//! writes; row locks (`FOR UPDATE`, `SKIP LOCKED` for the claim and the reaper) keep the
//! lifecycle's steps atomic between them.

mod accounts;
mod jobs;
mod logins;

pub use accounts::PostgresAccountStore;
pub use jobs::PostgresJobStore;
pub use logins::PostgresLoginFailures;

use std::str::FromStr;
use std::time::Duration;

use sqlx::PgPool;
use sqlx::postgres::{PgConnectOptions, PgPoolOptions};

/// The PostgreSQL migrations, embedded in the binary.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

/// Why PostgreSQL could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum PgError {
    /// The URL does not parse as a PostgreSQL connection string.
    #[error("database URL {url}: {source}")]
    Url {
        /// The URL, its password masked.
        url: String,
        /// Why.
        source: sqlx::Error,
    },
    /// The server did not answer or refused us.
    #[error("cannot reach PostgreSQL at {url}: {source}")]
    Connect {
        /// The URL, its password masked.
        url: String,
        /// Why.
        source: sqlx::Error,
    },
    /// A migration failed.
    #[error("migrating PostgreSQL at {url}: {source}")]
    Migrate {
        /// The URL, its password masked.
        url: String,
        /// Why.
        source: sqlx::migrate::MigrateError,
    },
}

/// `url` with any password replaced by `***`, for messages and logs.
pub fn masked(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut parsed) if parsed.password().is_some() => {
            // Cannot fail: the URL has a password, so it has a host.
            let _ = parsed.set_password(Some("***"));
            parsed.to_string()
        }
        _ => url.to_owned(),
    }
}

/// How to reach the database: its URL and the most connections this process opens.
#[derive(Debug, Clone)]
pub struct PgConfig {
    /// `postgres://user:password@host:port/database`, with any libpq options.
    pub url: String,
    /// Most pooled connections (`--database-pool`). PostgreSQL does most with a few active
    /// connections per core: on a 2-core database, two replica processes of 4 or 8 beat two of
    /// 32 by 1.2–1.3× durable and 2× with `fsync` off (the queue benchmark's medians).
    pub max_connections: u32,
    /// The schema to work in, when not the URL's default (the tests give each case its own).
    pub schema: Option<String>,
}

impl PgConfig {
    /// The defaults for `url`.
    pub fn new(url: &str) -> PgConfig {
        PgConfig {
            url: url.to_owned(),
            max_connections: 16,
            schema: None,
        }
    }
}

/// Longest a request waits for a pooled connection (or a new one to a database that is down).
pub const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(1);

/// How long a pooled connection may sit idle before it is checked on its way out of the pool.
const PING_WHEN_IDLE_FOR: Duration = Duration::from_secs(1);

/// Connects, creating the schema if one is named, and migrates.
pub async fn open(config: &PgConfig) -> Result<PgPool, PgError> {
    let url = masked(&config.url);
    let mut options = PgConnectOptions::from_str(&config.url).map_err(|source| PgError::Url {
        url: url.clone(),
        source,
    })?;
    if let Some(schema) = &config.schema {
        let pool = PgPoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(options.clone())
            .await
            .map_err(|source| PgError::Connect {
                url: url.clone(),
                source,
            })?;
        // A schema name is an identifier, not a value: quoted, with quotes doubled.
        let create = format!(
            "CREATE SCHEMA IF NOT EXISTS \"{}\"",
            schema.replace('"', "\"\"")
        );
        sqlx::query(sqlx::AssertSqlSafe(create))
            .execute(&pool)
            .await
            .map_err(|source| PgError::Connect {
                url: url.clone(),
                source,
            })?;
        pool.close().await;
        options = options.options([("search_path", schema.as_str())]);
    }
    let pool = PgPoolOptions::new()
        .max_connections(config.max_connections)
        // A database that is down fails a request within a second (a 503 with Retry-After),
        // rather than every request waiting out sqlx's reconnection attempts.
        .acquire_timeout(ACQUIRE_TIMEOUT)
        // sqlx pings every connection it hands out, a round trip per request beside the one
        // it already makes on release: only a connection idle long enough to have gone stale
        // (the server restarted, a proxy dropped it) is pinged before use.
        .test_before_acquire(false)
        .before_acquire(|conn, meta| {
            Box::pin(async move {
                if meta.idle_for >= PING_WHEN_IDLE_FOR {
                    sqlx::Connection::ping(conn).await?;
                }
                Ok(true)
            })
        })
        .connect_with(options)
        .await
        .map_err(|source| PgError::Connect {
            url: url.clone(),
            source,
        })?;
    MIGRATOR
        .run(&pool)
        .await
        .map_err(|source| PgError::Migrate { url, source })?;
    Ok(pool)
}
