//! Files nobody will read again: blob files no row names (a crash between commit and record, or
//! a lease lost while the body streamed in), and the temporary files of uploads, thumbnails and
//! recordings and the half-built slide directories that a crash cut off. Swept at start-up and
//! then periodically; anything younger than the grace period is left, since a write may still
//! be on its way to it.
//!
//! Nothing a database could still name is deleted at once. A sweep first checks that the
//! database is still the store's own (its identity, `jobs::identity`), counts before it moves
//! anything, and refuses when it would take more than a small share of the store (a database
//! restored from an old backup, or not this store's). Orphans then go to the store's trash, and
//! only after the retention period for good; a trashed blob the database names again (a
//! restored backup) is put back.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use crate::gates::CommitGate;
use crate::jobs::{BlobEntry, BlobStore, Queue};

/// When the orphan and temporary files are swept, how old they must be, how long trashed
/// blobs are kept, and how much of the store one sweep may take.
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

/// What a sweep works on: the database (through the queue), the blob store, the gate commits
/// take against it, the identity both must still carry, and the directories of temporary files.
#[derive(Debug, Clone)]
pub struct Sweeper {
    /// The jobs domain, which names the blobs still wanted.
    pub queue: Queue,
    /// The blob store swept.
    pub blobs: Arc<dyn BlobStore>,
    /// Held exclusively while one shard is judged and trashed.
    pub gate: CommitGate,
    /// The identity the server started with.
    pub store_id: String,
    /// When and how much.
    pub config: SweepConfig,
    /// Holds `thumbs/`, `recordings/` and `slides/`.
    pub data_dir: PathBuf,
    /// Uploads being staged.
    pub staging_dir: PathBuf,
}

/// What one sweep did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SweepReport {
    /// Blob files no row named, moved to the trash.
    pub orphan_blobs: u64,
    /// Trashed blobs the database names again, put back.
    pub restored_blobs: u64,
    /// Trashed blobs past the retention period, deleted.
    pub purged_blobs: u64,
    /// Temporary files of uploads, thumbnails and recordings, and half-built slide directories.
    pub temporary_files: u64,
    /// Bytes freed (temporary files and purged blobs) or moved aside (trashed blobs).
    pub bytes: u64,
}

impl SweepReport {
    /// True when nothing was moved or removed.
    pub fn is_empty(&self) -> bool {
        self.orphan_blobs == 0
            && self.temporary_files == 0
            && self.restored_blobs == 0
            && self.purged_blobs == 0
    }
}

/// Why a sweep stopped.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// Listing or removing files.
    #[error("sweeping {what}: {source}")]
    Io {
        /// What was being swept.
        what: String,
        /// The error.
        source: std::io::Error,
    },
    /// Asking the store which blobs it records.
    #[error(transparent)]
    Store(#[from] crate::jobs::JobError),
    /// The database or the blob store is no longer the one the server started with.
    #[error("not sweeping: the {which} carries store identity {found:?}, not {expected}")]
    NotThisStore {
        /// The database or the blob store.
        which: &'static str,
        /// What it carries now.
        found: Option<String>,
        /// The identity the server started with.
        expected: String,
    },
    /// Removing the orphans would take too much of the store to be a crash's leftovers.
    #[error(
        "not sweeping: {orphans} of {total} blobs are named by no row, more than a crash leaves; \
         is the database restored from an old backup, or another store's? Nothing was moved"
    )]
    TooMuch {
        /// Blobs old enough and named by no row.
        orphans: u64,
        /// Blobs in the store.
        total: u64,
    },
}

/// True when `orphans` of `total` is more than a sweep may take at once.
pub fn too_much(orphans: u64, total: u64, config: &SweepConfig) -> bool {
    orphans > config.orphans_always_allowed
        && orphans as f64 > config.max_orphan_share * total as f64
}

/// The blobs of one shard (`prefix`) old enough to judge, and how many it holds in all.
async fn old_blobs(
    state: &Sweeper,
    prefix: &str,
    cutoff: SystemTime,
) -> Result<(Vec<BlobEntry>, u64), SweepError> {
    let all = state
        .blobs
        .list(prefix)
        .await
        .map_err(|source| SweepError::Io {
            what: format!("blobs {prefix}…"),
            source,
        })?;
    let total = all.len() as u64;
    Ok((
        all.into_iter().filter(|b| b.modified <= cutoff).collect(),
        total,
    ))
}

/// Those of `names` no row names.
async fn orphans_among(
    state: &Sweeper,
    names: Vec<String>,
) -> Result<std::collections::HashSet<String>, SweepError> {
    Ok(state
        .queue
        .unrecorded_blobs(&names)
        .await?
        .into_iter()
        .collect())
}

/// Fails unless the database and the blob store still carry the identity the server started
/// with.
async fn check_identity(state: &Sweeper) -> Result<(), SweepError> {
    let io = |source| SweepError::Io {
        what: "the store identity".into(),
        source,
    };
    let database = state.queue.store_identity().await?;
    let store = state.blobs.identity().await.map_err(io)?;
    for (which, found) in [("database", database), ("blob store", store)] {
        if found.as_deref() != Some(state.store_id.as_str()) {
            return Err(SweepError::NotThisStore {
                which,
                found,
                expected: state.store_id.clone(),
            });
        }
    }
    Ok(())
}

/// Moves orphan blobs older than `grace` to the trash, puts back trashed blobs the database
/// names, purges trashed ones past the retention period, and removes stale temporary files.
pub async fn run(state: &Sweeper, grace: Duration) -> Result<SweepReport, SweepError> {
    check_identity(state).await?;
    let config = state.config;
    let mut report = SweepReport::default();
    let now = SystemTime::now();
    let cutoff = now.checked_sub(grace).unwrap_or(SystemTime::UNIX_EPOCH);
    let dir = &state.data_dir;
    let temporary = [
        (state.staging_dir.clone(), 0, "part"),
        (dir.join("thumbs"), 1, "tmp"),
        (dir.join("recordings"), 0, "part"),
        // A slide is built in `{key}.{token}.part/` and renamed into place whole.
        (dir.join("slides"), 0, "part"),
    ];
    for (root, depth, extension) in temporary {
        let (files, bytes) = tokio::task::spawn_blocking(move || {
            remove_stale(&root, depth, extension, cutoff).map_err(|source| SweepError::Io {
                what: root.display().to_string(),
                source,
            })
        })
        .await
        .map_err(|e| SweepError::Io {
            what: "temporary files".into(),
            source: std::io::Error::other(e),
        })??;
        report.temporary_files += files;
        report.bytes += bytes;
    }
    // Count before moving anything: a sweep that would empty the store is a wrong database.
    let (mut orphans, mut total) = (0u64, 0u64);
    for shard in 0..=255u8 {
        let (old, all) = old_blobs(state, &format!("{shard:02x}"), cutoff).await?;
        total += all;
        if !old.is_empty() {
            orphans += orphans_among(state, old.into_iter().map(|b| b.sha256).collect())
                .await?
                .len() as u64;
        }
    }
    if too_much(orphans, total, &config) {
        return Err(SweepError::TooMuch { orphans, total });
    }
    // One 256th of the store at a time: memory stays bounded, and uploads wait only for one
    // shard's decision.
    for shard in 0..=255u8 {
        let prefix = format!("{shard:02x}");
        let (old, _) = old_blobs(state, &prefix, cutoff).await?;
        if old.is_empty() {
            continue;
        }
        let _exclusive = state.gate.exclusive().await;
        let orphans = orphans_among(state, old.iter().map(|b| b.sha256.clone()).collect()).await?;
        for entry in old.iter().filter(|b| orphans.contains(&b.sha256)) {
            state
                .blobs
                .trash(&entry.sha256)
                .await
                .map_err(|source| SweepError::Io {
                    what: format!("blob {}", entry.sha256),
                    source,
                })?;
            tracing::info!(sha256 = %entry.sha256, size_bytes = entry.size_bytes, "moved an orphan blob to the trash");
            report.orphan_blobs += 1;
            report.bytes += entry.size_bytes;
        }
    }
    review_trash(state, now, config.retention, &mut report).await?;
    Ok(report)
}

/// Puts back every trashed blob the database names, and purges the others trashed longer than
/// `retention` ago.
async fn review_trash(
    state: &Sweeper,
    now: SystemTime,
    retention: Duration,
    report: &mut SweepReport,
) -> Result<(), SweepError> {
    let io = |what: String| move |source| SweepError::Io { what, source };
    let trashed = state
        .blobs
        .trashed()
        .await
        .map_err(io("the trash".into()))?;
    let expired = now.checked_sub(retention).unwrap_or(SystemTime::UNIX_EPOCH);
    for chunk in trashed.chunks(1000) {
        let _exclusive = state.gate.exclusive().await;
        let orphans =
            orphans_among(state, chunk.iter().map(|b| b.sha256.clone()).collect()).await?;
        for entry in chunk {
            if !orphans.contains(&entry.sha256) {
                state
                    .blobs
                    .restore(&entry.sha256)
                    .await
                    .map_err(io(format!("restoring blob {}", entry.sha256)))?;
                tracing::warn!(sha256 = %entry.sha256, "put back a trashed blob the database names");
                report.restored_blobs += 1;
            } else if entry.modified <= expired {
                state
                    .blobs
                    .purge(&entry.sha256)
                    .await
                    .map_err(io(format!("purging blob {}", entry.sha256)))?;
                tracing::info!(sha256 = %entry.sha256, size_bytes = entry.size_bytes, "purged a trashed blob past its retention");
                report.purged_blobs += 1;
                report.bytes += entry.size_bytes;
            }
        }
    }
    Ok(())
}

/// Removes the files (and whole directories) ending `.extension` under `root` (at `depth`
/// directories below it) last written before `cutoff`; returns how many and their bytes.
fn remove_stale(
    root: &Path,
    depth: u32,
    extension: &str,
    cutoff: SystemTime,
) -> std::io::Result<(u64, u64)> {
    let entries = match std::fs::read_dir(root) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok((0, 0)),
        Err(e) => return Err(e),
    };
    let (mut files, mut bytes) = (0, 0);
    for entry in entries {
        let entry = entry?;
        let meta = entry.metadata()?;
        let path = entry.path();
        let named = path.extension().is_some_and(|e| e == extension);
        if meta.is_dir() && named && meta.modified()? <= cutoff {
            let size = tree_bytes(&path)?;
            match std::fs::remove_dir_all(&path) {
                Ok(()) => {
                    files += 1;
                    bytes += size;
                }
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        } else if meta.is_dir() && depth > 0 {
            let (f, b) = remove_stale(&path, depth - 1, extension, cutoff)?;
            files += f;
            bytes += b;
        } else if meta.is_file() && named && meta.modified()? <= cutoff {
            match std::fs::remove_file(&path) {
                Ok(()) => {
                    files += 1;
                    bytes += meta.len();
                }
                // Its writer renamed or removed it meanwhile.
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(e),
            }
        }
    }
    Ok((files, bytes))
}

/// The bytes of every file under `dir`.
fn tree_bytes(dir: &Path) -> std::io::Result<u64> {
    let mut total = 0;
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let meta = entry.metadata()?;
        total += if meta.is_dir() {
            tree_bytes(&entry.path())?
        } else {
            meta.len()
        };
    }
    Ok(total)
}

/// Sweeps now and then every `config.every` until `stopped` changes, logging what went.
pub async fn periodically(state: Sweeper, mut stopped: tokio::sync::watch::Receiver<bool>) {
    let config = state.config;
    let mut tick = tokio::time::interval(config.every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => match run(&state, config.grace).await {
                Ok(r) if !r.is_empty() => tracing::info!(
                    orphan_blobs = r.orphan_blobs,
                    restored_blobs = r.restored_blobs,
                    purged_blobs = r.purged_blobs,
                    temporary_files = r.temporary_files,
                    bytes = r.bytes,
                    "swept files nobody will read"
                ),
                Ok(_) => {}
                Err(e) => tracing::error!(error = %e, "sweeping files"),
            },
            _ = stopped.changed() => break,
        }
    }
}
