//! Files nobody will read again: blob files no row names (a crash between commit and record, or
//! a lease lost while the body streamed in), and the temporary files of uploads, thumbnails and
//! recordings and the half-built slide directories that a crash cut off. Swept at start-up and
//! then periodically; anything younger than the grace period is left, since a write may still
//! be on its way to it.

use std::path::Path;
use std::time::{Duration, SystemTime};

use crate::state::{AppState, SweepConfig};

/// What one sweep removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SweepReport {
    /// Blob files no row named.
    pub orphan_blobs: u64,
    /// Temporary files of uploads, thumbnails and recordings, and half-built slide directories.
    pub temporary_files: u64,
    /// Bytes freed.
    pub bytes: u64,
}

impl SweepReport {
    /// True when nothing was removed.
    pub fn is_empty(&self) -> bool {
        self.orphan_blobs == 0 && self.temporary_files == 0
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
}

/// Removes orphan blobs and stale temporary files older than `grace`.
pub async fn run(state: &AppState, grace: Duration) -> Result<SweepReport, SweepError> {
    let mut report = SweepReport::default();
    let cutoff = SystemTime::now()
        .checked_sub(grace)
        .unwrap_or(SystemTime::UNIX_EPOCH);
    let dir = &state.config.data_dir;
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
    // One 256th of the store at a time: memory stays bounded, and uploads wait only for one
    // shard's decision.
    for shard in 0..=255u8 {
        let prefix = format!("{shard:02x}");
        let io = |source| SweepError::Io {
            what: format!("blobs {prefix}…"),
            source,
        };
        let old: Vec<_> = state
            .blobs
            .list(&prefix)
            .await
            .map_err(io)?
            .into_iter()
            .filter(|b| b.modified <= cutoff)
            .collect();
        if old.is_empty() {
            continue;
        }
        let _exclusive = state.sweep_gate.exclusive().await;
        let names: Vec<String> = old.iter().map(|b| b.sha256.clone()).collect();
        let orphans: std::collections::HashSet<String> = state
            .queue
            .unrecorded_blobs(&names)
            .await?
            .into_iter()
            .collect();
        for entry in old.iter().filter(|b| orphans.contains(&b.sha256)) {
            state
                .blobs
                .remove(&entry.sha256)
                .await
                .map_err(|source| SweepError::Io {
                    what: format!("blob {}", entry.sha256),
                    source,
                })?;
            tracing::info!(sha256 = %entry.sha256, size_bytes = entry.size_bytes, "removed an orphan blob");
            report.orphan_blobs += 1;
            report.bytes += entry.size_bytes;
        }
    }
    Ok(report)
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
pub async fn periodically(
    state: AppState,
    config: SweepConfig,
    mut stopped: tokio::sync::watch::Receiver<bool>,
) {
    let mut tick = tokio::time::interval(config.every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = tick.tick() => match run(&state, config.grace).await {
                Ok(r) if !r.is_empty() => tracing::info!(
                    orphan_blobs = r.orphan_blobs,
                    temporary_files = r.temporary_files,
                    bytes = r.bytes,
                    "swept files nobody will read"
                ),
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "sweeping files"),
            },
            _ = stopped.changed() => break,
        }
    }
}
