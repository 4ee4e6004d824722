//! The SQLite database: one writer connection and a read pool, both with the same pragmas, and
//! the migrations applied at start-up.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{Sqlite, SqlitePool, Transaction};

/// The migrations in `migrations/`, embedded in the binary.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Why the database could not be opened or used.
#[derive(Debug, thiserror::Error)]
pub enum DbError {
    /// SQLite or sqlx failed.
    #[error("database: {0}")]
    Sqlx(#[from] sqlx::Error),
    /// A migration failed.
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
}

/// Both pools. Writes go through the single writer so SQLite never sees two writers from us;
/// `BEGIN IMMEDIATE` still guards against other processes (the admin CLI).
#[derive(Debug, Clone)]
pub struct Db {
    writer: SqlitePool,
    reader: SqlitePool,
}

/// How hard a commit waits for the disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// `synchronous=FULL`: every commit is fsynced before it is acknowledged; survives power loss.
    #[default]
    Full,
    /// `synchronous=NORMAL` (WAL): survives a process crash; a power cut may lose the last
    /// commits. Blobs are fsynced either way.
    Normal,
}

impl Db {
    /// Opens (creating if missing) `data_dir/bloodscan.sqlite3` and applies the migrations.
    pub async fn open(data_dir: &Path) -> Result<Db, DbError> {
        Db::open_with(data_dir, Durability::Full).await
    }

    /// [`Db::open`] with a chosen durability.
    pub async fn open_with(data_dir: &Path, durability: Durability) -> Result<Db, DbError> {
        let options = SqliteConnectOptions::from_str("sqlite:")?
            .filename(data_dir.join("bloodscan.sqlite3"))
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(match durability {
                Durability::Full => SqliteSynchronous::Full,
                Durability::Normal => SqliteSynchronous::Normal,
            })
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        // No ping before each acquire: a local file does not drop connections, and the ping is
        // a worker-thread round trip on every query.
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .test_before_acquire(false)
            .connect_with(options.clone())
            .await?;
        MIGRATOR.run(&writer).await?;
        let reader = SqlitePoolOptions::new()
            .max_connections(8)
            .test_before_acquire(false)
            .connect_with(options.read_only(true))
            .await?;
        Ok(Db { writer, reader })
    }

    /// A writing transaction, taking SQLite's write lock up front.
    ///
    /// A deferred transaction that reads then writes fails with SQLITE_BUSY_SNAPSHOT instead of
    /// waiting on the busy timeout; `BEGIN IMMEDIATE` waits.
    pub async fn write(&self) -> Result<Transaction<'static, Sqlite>, sqlx::Error> {
        self.writer.begin_with("BEGIN IMMEDIATE").await
    }

    /// The read pool.
    pub fn reader(&self) -> &SqlitePool {
        &self.reader
    }

    /// Closes both pools, waiting for connections in use.
    pub async fn close(&self) {
        self.writer.close().await;
        self.reader.close().await;
    }
}
