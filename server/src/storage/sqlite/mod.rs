//! The SQLite database: one writer connection shared by group commit, a read pool, both with
//! the same pragmas, and the migrations applied at start-up.
//!
//! Every writing transaction is a savepoint inside a group transaction on the one writer
//! connection. Savepoints nest and stay open until the group commits (COMMIT ends them all):
//! releasing one would cost a round trip to the connection's thread, and rolling back the
//! innermost one undoes exactly the current transaction. A transaction that finishes while
//! others are queued for the writer leaves the group open for them and waits; the last of the
//! group commits once and every member learns the outcome. One fsync then makes many
//! transactions durable, and no caller is answered before the commit that holds its work.
//!
//! Each statement is a round trip to the connection's thread, and on a busy two-core machine
//! that, not SQLite, is what a transaction costs. The hot paths therefore open their savepoint in
//! the round trip of their first statement ([`Db::write_fused`]). When that statement does not
//! report back (an error, a cancelled request) it is not known whether the savepoint was
//! opened, and rolling back "the innermost savepoint" could undo an earlier member's work; so
//! every fused opening also counts itself in a private in-memory marker row, which settles it.

mod accounts;
mod jobs;

pub use accounts::SqliteAccountStore;
pub use jobs::SqliteJobStore;

use std::ops::{Deref, DerefMut};
use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteConnection, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{AssertSqlSafe, Connection, SqlitePool};
use tokio::sync::{Mutex, OwnedMutexGuard, oneshot};

use crate::metrics::WriteCounters;

/// The migrations in `migrations/`, embedded in the binary.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Most transactions one commit makes durable: bounds how long the first of a group waits.
const MAX_GROUP: usize = 64;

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

/// The writer and the read pool. Writes go through the single writer so SQLite never sees two
/// writers from us; `BEGIN IMMEDIATE` still guards against other processes (the admin CLI).
#[derive(Debug, Clone)]
pub struct Db {
    writer: Arc<Writer>,
    reader: SqlitePool,
    counters: WriteCounters,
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

/// The outcome of a group's commit, as its members receive it.
type GroupOutcome = Result<(), Arc<str>>;

/// Opens a fused transaction's savepoint and counts the opening in the marker row, ahead of its
/// first statement in the same round trip.
const FUSED_PREFIX: &str = "SAVEPOINT member; UPDATE temp.bloodscan_marks SET n = n + 1;\n";

/// Where the holder's savepoint stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Member {
    /// None open (between transactions, or a fused one before its first statement).
    Closed,
    /// Open; `fused` if it was opened by a fused statement (and counted in the marker row).
    Open { fused: bool },
    /// A fused first statement was sent and did not report success: the marker row tells
    /// whether the savepoint was opened.
    Unsure,
}

/// The writer connection and the group being built on it.
struct Slot {
    conn: SqliteConnection,
    /// `BEGIN IMMEDIATE` was issued and the group is not yet committed.
    in_group: bool,
    /// The holder's savepoint: if its turn ends without a commit, it is rolled back.
    member: Member,
    /// The marker row's count of fused openings, as this side knows it…
    marks: i64,
    /// …and as of the last commit (a rolled-back group takes it back there).
    marks_committed: i64,
    /// Members whose savepoints were released, waiting for the group's commit.
    followers: Vec<oneshot::Sender<GroupOutcome>>,
    /// `close` ran: no more transactions.
    closed: bool,
    counters: WriteCounters,
}

/// Shared by every handle on the database.
struct Writer {
    slot: Arc<Mutex<Slot>>,
    /// Transactions queued for the slot (not counting members waiting for their commit).
    queued: AtomicUsize,
}

impl std::fmt::Debug for Writer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Writer")
            .field("queued", &self.queued.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

async fn exec(conn: &mut SqliteConnection, sql: &'static str) -> Result<(), sqlx::Error> {
    sqlx::query(sql).execute(conn).await.map(drop)
}

impl Slot {
    /// Rolls back the savepoint of a turn that ended without committing.
    async fn settle(&mut self) -> Result<(), sqlx::Error> {
        self.resolve().await?;
        let Member::Open { fused } = self.member else {
            return Ok(());
        };
        self.member = Member::Closed;
        match exec(&mut self.conn, "ROLLBACK TO member; RELEASE member").await {
            Ok(()) => {
                // The rollback took the marker row back with the rest.
                self.marks -= i64::from(fused);
                Ok(())
            }
            Err(e) => {
                self.lose_group(&e).await;
                Err(e)
            }
        }
    }

    /// Settles an `Unsure` savepoint from the marker row: opened (the count moved on by one) or
    /// never reached. Anything else loses the group rather than guess.
    async fn resolve(&mut self) -> Result<(), sqlx::Error> {
        if self.member != Member::Unsure {
            return Ok(());
        }
        let read: Result<(i64,), sqlx::Error> =
            sqlx::query_as("SELECT n FROM temp.bloodscan_marks")
                .fetch_one(&mut self.conn)
                .await;
        match read {
            Ok((n,)) if n == self.marks + 1 => {
                self.marks = n;
                self.member = Member::Open { fused: true };
                Ok(())
            }
            Ok((n,)) if n == self.marks => {
                self.member = Member::Closed;
                Ok(())
            }
            Ok((n,)) => {
                let e = sqlx::Error::Protocol(format!(
                    "marker row at {n}, expected {} or {}",
                    self.marks,
                    self.marks + 1
                ));
                self.lose_group(&e).await;
                Err(e)
            }
            Err(e) => {
                self.lose_group(&e).await;
                Err(e)
            }
        }
    }

    /// Rolls the whole group back and tells its members, before anything starts a new one. (SQLite
    /// itself discards the transaction after some errors: disk full, I/O.)
    async fn lose_group(&mut self, e: &sqlx::Error) {
        tracing::error!(error = %e, "write group lost");
        let _ = exec(&mut self.conn, "ROLLBACK").await;
        self.in_group = false;
        self.member = Member::Closed;
        self.marks = self.marks_committed;
        self.tell_followers(&Err(Arc::from(format!("group transaction lost: {e}"))));
    }

    /// Opens a group if none is open.
    async fn open_group(&mut self) -> Result<(), sqlx::Error> {
        if self.closed {
            return Err(sqlx::Error::PoolClosed);
        }
        if !self.in_group {
            if let Err(e) = exec(&mut self.conn, "BEGIN IMMEDIATE").await {
                let _ = exec(&mut self.conn, "ROLLBACK").await;
                return Err(e);
            }
            self.in_group = true;
        }
        Ok(())
    }

    /// Starts the holder's savepoint, opening a group if none is open.
    async fn open_member(&mut self) -> Result<(), sqlx::Error> {
        self.open_group().await?;
        exec(&mut self.conn, "SAVEPOINT member").await?;
        self.member = Member::Open { fused: false };
        Ok(())
    }

    /// Commits the open group, with the holder's transaction when `holder`, and tells every
    /// follower.
    async fn close_group(&mut self, holder: bool) -> GroupOutcome {
        self.member = Member::Closed;
        let members = self.followers.len() + usize::from(holder);
        let outcome = match exec(&mut self.conn, "COMMIT").await {
            Ok(()) => {
                self.marks_committed = self.marks;
                if members > 0 {
                    self.counters.commits.inc();
                    self.counters.transactions.inc_by(members as u64);
                }
                Ok(())
            }
            Err(e) => {
                tracing::error!(error = %e, "group commit failed");
                let _ = exec(&mut self.conn, "ROLLBACK").await;
                self.marks = self.marks_committed;
                Err(Arc::from(e.to_string()))
            }
        };
        self.in_group = false;
        self.tell_followers(&outcome);
        outcome
    }

    fn tell_followers(&mut self, outcome: &GroupOutcome) {
        for follower in self.followers.drain(..) {
            let _ = follower.send(outcome.clone());
        }
    }

    /// Settles and commits whatever is open: the turn of whoever finds a group left behind.
    async fn flush(&mut self) {
        let _ = self.settle().await;
        if self.in_group {
            let _ = self.close_group(false).await;
        }
    }
}

fn commit_error(outcome: GroupOutcome) -> Result<(), sqlx::Error> {
    outcome.map_err(|e| sqlx::Error::Protocol(format!("commit failed: {e}")))
}

/// Counts a task queued for the slot; a task that gives up waiting makes sure the group it may
/// have been expected to continue is closed.
struct Queued {
    writer: Arc<Writer>,
    got_turn: bool,
}

impl Drop for Queued {
    fn drop(&mut self) {
        let left = self.writer.queued.fetch_sub(1, Ordering::SeqCst) - 1;
        if !self.got_turn && left == 0 {
            self.writer.flush_later();
        }
    }
}

impl Writer {
    /// Closes a group nobody is queued to continue, in the background.
    fn flush_later(self: &Arc<Self>) {
        let Ok(runtime) = tokio::runtime::Handle::try_current() else {
            return;
        };
        let slot = self.slot.clone();
        runtime.spawn(async move { slot.lock().await.flush().await });
    }
}

/// One writing transaction: a savepoint in the current group, holding the writer connection.
/// Dropped without [`WriteTx::commit`], its changes are rolled back.
///
/// After a statement fails, drop it or roll it back rather than commit: after some errors
/// (disk full, I/O) SQLite discards the whole group transaction, and the rollback is where
/// that is noticed and told to the group's other members.
pub struct WriteTx {
    turn: Turn,
}

/// The slot while one transaction holds it.
struct Turn {
    slot: OwnedMutexGuard<Slot>,
    writer: Arc<Writer>,
}

impl Drop for Turn {
    fn drop(&mut self) {
        // An open group with nobody queued to continue it would hold SQLite's write lock (and
        // any followers) until the next write: close it now.
        let open = self.slot.in_group || self.slot.member != Member::Closed;
        if open && self.writer.queued.load(Ordering::SeqCst) == 0 {
            self.writer.flush_later();
        }
    }
}

impl Deref for WriteTx {
    type Target = SqliteConnection;
    fn deref(&self) -> &SqliteConnection {
        &self.turn.slot.conn
    }
}

impl DerefMut for WriteTx {
    fn deref_mut(&mut self) -> &mut SqliteConnection {
        &mut self.turn.slot.conn
    }
}

impl std::fmt::Debug for WriteTx {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WriteTx").finish_non_exhaustive()
    }
}

impl WriteTx {
    /// Makes the transaction's changes durable, returning once the commit that holds them has.
    pub async fn commit(self) -> Result<(), sqlx::Error> {
        let WriteTx { mut turn } = self;
        let writer = turn.writer.clone();
        let slot = &mut turn.slot;
        // Whether an interrupted first statement opened the savepoint only matters for the
        // marker count; a commit keeps whatever it did.
        slot.resolve().await?;
        let others_queued = writer.queued.load(Ordering::SeqCst) > 0;
        if !others_queued || slot.followers.len() + 1 >= MAX_GROUP {
            return commit_error(slot.close_group(true).await);
        }
        // Its savepoint stays open inside the group: COMMIT will end it.
        slot.member = Member::Closed;
        let (tell, mut outcome) = oneshot::channel();
        slot.followers.push(tell);
        drop(turn);
        // Whoever holds the slot last commits the group. Should the queued transactions all go
        // away first, this member takes the slot back and commits itself.
        tokio::select! {
            biased;
            told = &mut outcome => {
                return commit_error(told.unwrap_or_else(|_| Err(Arc::from("writer dropped"))));
            }
            mut slot = writer.slot.clone().lock_owned() => {
                slot.flush().await;
            }
        }
        commit_error(
            outcome
                .await
                .unwrap_or_else(|_| Err(Arc::from("writer dropped"))),
        )
    }

    /// Runs the transaction's first statement `sql` through `run` (which binds and executes the
    /// SQL it is handed on the connection), opening the savepoint in the same round trip when it
    /// is not open yet. Whether an interrupted run opened it is settled later from the marker row.
    /// The marker row's update then counts in the run's `rows_affected` and in `changes()` as
    /// seen by `sql`'s first statement: read what was written from `RETURNING` instead.
    pub async fn fused<T>(
        &mut self,
        sql: &'static str,
        run: impl AsyncFnOnce(&mut SqliteConnection, AssertSqlSafe<String>) -> Result<T, sqlx::Error>,
    ) -> Result<T, sqlx::Error> {
        let slot = &mut self.turn.slot;
        if slot.member != Member::Closed {
            return run(&mut slot.conn, AssertSqlSafe(sql.to_owned())).await;
        }
        slot.member = Member::Unsure;
        let ran = run(
            &mut slot.conn,
            AssertSqlSafe(format!("{FUSED_PREFIX}{sql}")),
        )
        .await;
        if ran.is_ok() {
            slot.marks += 1;
            slot.member = Member::Open { fused: true };
        }
        ran
    }

    /// Discards the transaction's changes.
    pub async fn rollback(self) -> Result<(), sqlx::Error> {
        let WriteTx { mut turn } = self;
        turn.slot.settle().await
    }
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
        let mut conn = SqliteConnection::connect_with(&options).await?;
        MIGRATOR.run(&mut conn).await?;
        // The writer's private marker row (see `Member::Unsure`), in memory.
        sqlx::raw_sql(
            "PRAGMA temp_store = MEMORY;
             CREATE TEMP TABLE bloodscan_marks (n INTEGER NOT NULL);
             INSERT INTO temp.bloodscan_marks VALUES (0)",
        )
        .execute(&mut conn)
        .await?;
        // No ping before each acquire: a local file does not drop connections, and the ping is
        // a worker-thread round trip on every query.
        let reader = SqlitePoolOptions::new()
            .max_connections(8)
            .test_before_acquire(false)
            .connect_with(options.read_only(true))
            .await?;
        let slot = Slot {
            conn,
            in_group: false,
            member: Member::Closed,
            marks: 0,
            marks_committed: 0,
            followers: Vec::new(),
            closed: false,
            counters: WriteCounters::default(),
        };
        let counters = slot.counters.clone();
        Ok(Db {
            counters,
            writer: Arc::new(Writer {
                slot: Arc::new(Mutex::new(slot)),
                queued: AtomicUsize::new(0),
            }),
            reader,
        })
    }

    /// A writing transaction, joining the open group or opening one with `BEGIN IMMEDIATE`.
    ///
    /// A deferred transaction that reads then writes fails with SQLITE_BUSY_SNAPSHOT instead of
    /// waiting on the busy timeout; `BEGIN IMMEDIATE` waits.
    pub async fn write(&self) -> Result<WriteTx, sqlx::Error> {
        let mut turn = self.turn().await;
        turn.slot.open_member().await?;
        Ok(WriteTx { turn })
    }

    /// [`Db::write`] for hot paths: the savepoint opens with the first statement, in its round
    /// trip, so that statement must run through [`WriteTx::fused`] (one run straight on the
    /// connection before it would not be rolled back).
    pub async fn write_fused(&self) -> Result<WriteTx, sqlx::Error> {
        let mut turn = self.turn().await;
        turn.slot.open_group().await?;
        Ok(WriteTx { turn })
    }

    /// Waits for the writer connection, counted as queued meanwhile, and settles what the last
    /// holder left open.
    async fn turn(&self) -> Turn {
        self.writer.queued.fetch_add(1, Ordering::SeqCst);
        let mut queued = Queued {
            writer: self.writer.clone(),
            got_turn: false,
        };
        let slot = self.writer.slot.clone().lock_owned().await;
        queued.got_turn = true;
        let mut turn = Turn {
            slot,
            writer: self.writer.clone(),
        };
        drop(queued);
        // A failure here has been told to the group it ended; this transaction starts afresh.
        let _ = turn.slot.settle().await;
        turn
    }

    /// The read pool.
    pub fn reader(&self) -> &SqlitePool {
        &self.reader
    }

    /// Transactions and commits so far (shared counters, for `/metrics`).
    pub fn write_counters(&self) -> &WriteCounters {
        &self.counters
    }

    /// Commits any open group, checkpoints the WAL into the database file, refuses further
    /// writes and closes the read pool.
    pub async fn close(&self) {
        let mut slot = self.writer.slot.lock().await;
        slot.flush().await;
        if !slot.closed {
            slot.closed = true;
            if let Err(e) = exec(&mut slot.conn, "PRAGMA wal_checkpoint(TRUNCATE)").await {
                tracing::warn!(error = %e, "checkpoint at close");
            }
        }
        drop(slot);
        self.reader.close().await;
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    struct TempDir(std::path::PathBuf);

    impl TempDir {
        fn new() -> TempDir {
            let dir = std::env::temp_dir().join(format!("bloodscan-db-{}", uuid::Uuid::new_v4()));
            std::fs::create_dir_all(&dir).unwrap();
            TempDir(dir)
        }
    }

    impl Drop for TempDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    async fn open(dir: &TempDir, schema: &'static str) -> Db {
        let db = Db::open(&dir.0).await.unwrap();
        let mut tx = db.write().await.unwrap();
        sqlx::raw_sql(schema).execute(&mut *tx).await.unwrap();
        tx.commit().await.unwrap();
        db
    }

    /// Holds the writer until `n` transactions are queued behind it, so they all join one group.
    async fn hold_until_queued(db: &Db, n: usize) -> WriteTx {
        let tx = db.write().await.unwrap();
        while db.writer.queued.load(Ordering::SeqCst) < n {
            tokio::task::yield_now().await;
        }
        tx
    }

    async fn ids(db: &Db, table: &str) -> Vec<i64> {
        let rows: Vec<(i64,)> = sqlx::query_as(sqlx::AssertSqlSafe(format!(
            "SELECT id FROM {table} ORDER BY id"
        )))
        .fetch_all(db.reader())
        .await
        .unwrap();
        rows.into_iter().map(|(id,)| id).collect()
    }

    fn insert(db: &Db, id: i64, commit: bool) -> tokio::task::JoinHandle<Result<(), sqlx::Error>> {
        let db = db.clone();
        tokio::spawn(async move {
            let mut tx = db.write().await?;
            sqlx::query("INSERT INTO t (id) VALUES (?)")
                .bind(id)
                .execute(&mut *tx)
                .await?;
            if commit {
                tx.commit().await
            } else {
                Err(sqlx::Error::RowNotFound) // dropped: a handler that failed half-way
            }
        })
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn queued_transactions_share_one_commit_and_all_are_durable() {
        let dir = TempDir::new();
        let db = open(&dir, "CREATE TABLE t (id INTEGER PRIMARY KEY)").await;
        let first = hold_until_queued(&db, 0).await;
        let tasks: Vec<_> = (1..=10).map(|id| insert(&db, id, true)).collect();
        while db.writer.queued.load(Ordering::SeqCst) < 10 {
            tokio::task::yield_now().await;
        }
        first.commit().await.unwrap();
        for task in tasks {
            task.await.unwrap().unwrap();
        }
        assert_eq!(ids(&db, "t").await, (1..=10).collect::<Vec<_>>());
        // The schema's commit, then one for the held transaction and the ten behind it.
        assert_eq!(db.write_counters().commits.get(), 2);
        assert_eq!(db.write_counters().transactions.get(), 12);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_transaction_dropped_in_a_group_is_rolled_back_alone() {
        let dir = TempDir::new();
        let db = open(&dir, "CREATE TABLE t (id INTEGER PRIMARY KEY)").await;
        let first = hold_until_queued(&db, 0).await;
        let tasks = [
            insert(&db, 1, true),
            insert(&db, 2, false),
            insert(&db, 3, true),
        ];
        while db.writer.queued.load(Ordering::SeqCst) < 3 {
            tokio::task::yield_now().await;
        }
        first.commit().await.unwrap();
        let results: Vec<bool> = futures_results(tasks).await;
        assert_eq!(results, [true, false, true]);
        assert_eq!(ids(&db, "t").await, [1, 3]);
    }

    /// How a fused test transaction's first statement ends.
    #[derive(Clone, Copy)]
    enum Ends {
        Committed,
        /// Ran, then the handler failed: it must be rolled back.
        FailedAfter,
        /// Failed before reaching SQLite (as a cancelled request would): nothing to roll back.
        FailedBefore,
    }

    fn insert_fused(
        db: &Db,
        id: i64,
        ends: Ends,
    ) -> tokio::task::JoinHandle<Result<(), sqlx::Error>> {
        let db = db.clone();
        tokio::spawn(async move {
            let mut tx = db.write_fused().await?;
            tx.fused("INSERT INTO t (id) VALUES (?1)", async |conn, sql| {
                if let Ends::FailedBefore = ends {
                    return Err(sqlx::Error::RowNotFound);
                }
                sqlx::query(sql).bind(id).execute(conn).await?;
                match ends {
                    Ends::Committed => Ok(()),
                    _ => Err(sqlx::Error::RowNotFound),
                }
            })
            .await?;
            tx.commit().await
        })
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_fused_transaction_rolls_back_exactly_what_it_ran() {
        let dir = TempDir::new();
        let db = open(&dir, "CREATE TABLE t (id INTEGER PRIMARY KEY)").await;
        let mut first = hold_until_queued(&db, 0).await;
        sqlx::query("INSERT INTO t (id) VALUES (0)")
            .execute(&mut *first)
            .await
            .unwrap();
        // Whatever order they get the writer in, an earlier member's savepoint is open behind
        // each of them: rolling back one that never opened its own would take that one's row.
        let tasks = [
            insert_fused(&db, 1, Ends::Committed),
            insert_fused(&db, 2, Ends::FailedAfter),
            insert_fused(&db, 3, Ends::FailedBefore),
            insert_fused(&db, 4, Ends::Committed),
            insert(&db, 5, false),
        ];
        while db.writer.queued.load(Ordering::SeqCst) < 5 {
            tokio::task::yield_now().await;
        }
        first.commit().await.unwrap();
        let results: Vec<bool> = futures_results(tasks).await;
        assert_eq!(results, [true, false, false, true, false]);
        assert_eq!(ids(&db, "t").await, [0, 1, 4]);
        // The marker count is still in step: a lone fused transaction that fails after running
        // is rolled back, one that fails before is not mistaken for having run.
        insert_fused(&db, 6, Ends::FailedAfter)
            .await
            .unwrap()
            .unwrap_err();
        insert_fused(&db, 7, Ends::FailedBefore)
            .await
            .unwrap()
            .unwrap_err();
        insert_fused(&db, 8, Ends::Committed)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(ids(&db, "t").await, [0, 1, 4, 8]);
    }

    async fn futures_results<const N: usize>(
        tasks: [tokio::task::JoinHandle<Result<(), sqlx::Error>>; N],
    ) -> Vec<bool> {
        let mut out = Vec::new();
        for task in tasks {
            out.push(task.await.unwrap().is_ok());
        }
        out
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_failed_group_commit_fails_every_member_and_stores_nothing() {
        let dir = TempDir::new();
        // A deferred foreign key is checked at COMMIT, so one member's bad row fails the group.
        let db = open(
            &dir,
            "CREATE TABLE t (id INTEGER PRIMARY KEY);
             CREATE TABLE child (id INTEGER PRIMARY KEY,
                                 parent INTEGER REFERENCES t (id) DEFERRABLE INITIALLY DEFERRED)",
        )
        .await;
        let first = hold_until_queued(&db, 0).await;
        let good = insert(&db, 1, true);
        let bad = {
            let db = db.clone();
            tokio::spawn(async move {
                let mut tx = db.write().await?;
                sqlx::query("INSERT INTO child (id, parent) VALUES (1, 99)")
                    .execute(&mut *tx)
                    .await?;
                tx.commit().await
            })
        };
        while db.writer.queued.load(Ordering::SeqCst) < 2 {
            tokio::task::yield_now().await;
        }
        let first = first.commit().await;
        let results = futures_results([good, bad]).await;
        assert!(first.is_err(), "the held transaction was told it committed");
        assert_eq!(results, [false, false]);
        assert!(ids(&db, "t").await.is_empty());
        assert!(ids(&db, "child").await.is_empty());
        // The writer recovers: the next transaction commits.
        insert(&db, 7, true).await.unwrap().unwrap();
        assert_eq!(ids(&db, "t").await, [7]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_lone_dropped_transaction_releases_the_write_lock() {
        let dir = TempDir::new();
        let db = open(&dir, "CREATE TABLE t (id INTEGER PRIMARY KEY)").await;
        assert!(insert(&db, 1, false).await.unwrap().is_err());
        // Another process (the admin CLI) must get the write lock; its busy timeout is the
        // limit, not a sleep.
        let options = SqliteConnectOptions::new()
            .filename(dir.0.join("bloodscan.sqlite3"))
            .busy_timeout(Duration::from_secs(5));
        let mut other = SqliteConnection::connect_with(&options).await.unwrap();
        sqlx::raw_sql("BEGIN IMMEDIATE; INSERT INTO t (id) VALUES (2); COMMIT")
            .execute(&mut other)
            .await
            .unwrap();
        assert_eq!(ids(&db, "t").await, [2]);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn close_commits_what_is_open_and_refuses_more() {
        let dir = TempDir::new();
        let db = open(&dir, "CREATE TABLE t (id INTEGER PRIMARY KEY)").await;
        insert(&db, 1, true).await.unwrap().unwrap();
        db.close().await;
        assert!(matches!(db.write().await, Err(sqlx::Error::PoolClosed)));
        let reopened = Db::open(&dir.0).await.unwrap();
        assert_eq!(ids(&reopened, "t").await, [1]);
    }
}
