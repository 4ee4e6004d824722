//! Image storage: content-addressed blobs behind a trait (local disk now, an object store
//! later), and the staging that streams an upload to a temporary file, hashing and bounding it
//! as it arrives.

use std::io;
use std::path::{Path, PathBuf};

use futures_util::future::BoxFuture;
use futures_util::{Stream, StreamExt};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

/// Why staging an upload failed.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// The body passed the size limit while streaming.
    #[error("blob exceeds the limit of {limit_bytes} bytes")]
    TooLarge {
        /// The limit.
        limit_bytes: u64,
    },
    /// The bytes do not hash to the name they were sent under.
    #[error("body hashes to {actual}, not {expected}")]
    HashMismatch {
        /// The SHA-256 in the path.
        expected: String,
        /// The SHA-256 of the body.
        actual: String,
    },
    /// The client's stream broke off.
    #[error("reading the body: {0}")]
    Body(String),
    /// The disk failed.
    #[error("staging on disk: {0}")]
    Io(#[from] io::Error),
}

/// A fully received, hash-verified, fsynced upload waiting to be committed. Dropping it
/// uncommitted deletes the temporary file.
#[derive(Debug)]
pub struct StagedBlob {
    path: PathBuf,
    sha256: String,
    size_bytes: u64,
    head: Vec<u8>,
    committed: bool,
}

impl StagedBlob {
    /// The verified SHA-256.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    /// Its size.
    pub fn size_bytes(&self) -> u64 {
        self.size_bytes
    }

    /// Its first bytes, as many as [`stage`] was asked to keep (for checking its headers).
    pub fn head(&self) -> &[u8] {
        &self.head
    }

    /// The temporary file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Marks the file as moved into a store (nothing left to clean up).
    pub fn mark_committed(&mut self) {
        self.committed = true;
    }
}

impl Drop for StagedBlob {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Streams `body` into a new file in `dir`, hashing as it goes, refusing it as soon as it passes
/// `limit_bytes`, and verifying it against `expected_sha256`; its first `head_bytes` are kept in
/// memory. With `durable`, the file is fsynced before this returns (a store that renames it
/// into place needs that; one that copies it elsewhere does not).
pub async fn stage<S, E>(
    dir: &Path,
    mut body: S,
    limit_bytes: u64,
    expected_sha256: &str,
    head_bytes: usize,
    durable: bool,
) -> Result<StagedBlob, StageError>
where
    S: Stream<Item = Result<bytes::Bytes, E>> + Unpin,
    E: std::fmt::Display,
{
    let path = dir.join(format!("{}.part", uuid::Uuid::new_v4()));
    let mut staged = StagedBlob {
        path,
        sha256: String::new(),
        size_bytes: 0,
        head: Vec::new(),
        committed: false,
    };
    let mut file = tokio::fs::File::create(&staged.path).await?;
    let mut hasher = Sha256::new();
    while let Some(chunk) = body.next().await {
        let chunk = chunk.map_err(|e| StageError::Body(e.to_string()))?;
        staged.size_bytes += chunk.len() as u64;
        if staged.size_bytes > limit_bytes {
            return Err(StageError::TooLarge { limit_bytes });
        }
        hasher.update(&chunk);
        let room = head_bytes.saturating_sub(staged.head.len());
        staged
            .head
            .extend_from_slice(&chunk[..room.min(chunk.len())]);
        file.write_all(&chunk).await?;
    }
    if durable {
        file.sync_all().await?;
    } else {
        // tokio's file may still hold the last write: done before anyone reads it back.
        file.flush().await?;
    }
    let actual = hex::encode(hasher.finalize());
    if actual != expected_sha256 {
        return Err(StageError::HashMismatch {
            expected: expected_sha256.to_owned(),
            actual,
        });
    }
    staged.sha256 = actual;
    Ok(staged)
}

/// Where blobs live. `commit` returns only once the blob is durable.
pub trait BlobStore: Send + Sync + std::fmt::Debug + 'static {
    /// Moves a staged blob into the store durably; a blob already present is left as is.
    fn commit<'a>(&'a self, staged: &'a mut StagedBlob) -> BoxFuture<'a, io::Result<()>>;
    /// The blob's bytes.
    fn read<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<Vec<u8>>>;
    /// True when the blob is present.
    fn contains<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<bool>>;
    /// The blobs whose names start with `prefix` (two hex digits: one 256th of the store).
    fn list<'a>(&'a self, prefix: &'a str) -> BoxFuture<'a, io::Result<Vec<BlobEntry>>>;
    /// Removes a blob; one already gone is no error.
    fn remove<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>>;
    /// True when a commit keeps the staged file itself (renamed into place), so staging must
    /// make it durable first; a store that copies it elsewhere and is durable there says false.
    fn keeps_staged_file(&self) -> bool {
        true
    }
}

/// A blob as the store lists it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlobEntry {
    /// Its name.
    pub sha256: String,
    /// Its length.
    pub size_bytes: u64,
    /// When it was last written.
    pub modified: std::time::SystemTime,
}

/// Blobs as files `root/ab/cd/abcd…` on a local disk.
#[derive(Debug, Clone)]
pub struct LocalDiskStore {
    root: PathBuf,
}

impl LocalDiskStore {
    /// A store rooted at `root` (created if missing).
    pub fn open(root: PathBuf) -> io::Result<Self> {
        std::fs::create_dir_all(&root)?;
        Ok(Self { root })
    }

    /// The path a blob lives at.
    pub fn path_of(&self, sha256: &str) -> PathBuf {
        // Two levels of 256 directories keep any one directory small.
        let (a, rest) = sha256.split_at(2.min(sha256.len()));
        let (b, _) = rest.split_at(2.min(rest.len()));
        self.root.join(a).join(b).join(sha256)
    }
}

/// fsyncs a directory so a rename or a new entry in it survives power loss.
fn sync_dir(dir: &Path) -> io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

impl BlobStore for LocalDiskStore {
    fn commit<'a>(&'a self, staged: &'a mut StagedBlob) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            let target = self.path_of(staged.sha256());
            let from = staged.path().to_owned();
            let root = self.root.clone();
            let done = tokio::task::spawn_blocking(move || -> io::Result<bool> {
                if target.exists() {
                    return Ok(false);
                }
                let shard = target.parent().unwrap_or(&root).to_owned();
                let created = !shard.exists();
                std::fs::create_dir_all(&shard)?;
                std::fs::rename(&from, &target)?;
                sync_dir(&shard)?;
                if created {
                    // New shard directories must reach the disk too.
                    if let Some(parent) = shard.parent() {
                        sync_dir(parent)?;
                    }
                    sync_dir(&root)?;
                }
                Ok(true)
            })
            .await
            .map_err(io::Error::other)??;
            if done {
                staged.mark_committed();
            }
            Ok(())
        })
    }

    fn read<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<Vec<u8>>> {
        Box::pin(async move { tokio::fs::read(self.path_of(sha256)).await })
    }

    fn contains<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<bool>> {
        Box::pin(async move { tokio::fs::try_exists(self.path_of(sha256)).await })
    }

    fn list<'a>(&'a self, prefix: &'a str) -> BoxFuture<'a, io::Result<Vec<BlobEntry>>> {
        let top = self.root.join(prefix);
        Box::pin(async move {
            tokio::task::spawn_blocking(move || list_shards(&top))
                .await
                .map_err(io::Error::other)?
        })
    }

    fn remove<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            match tokio::fs::remove_file(self.path_of(sha256)).await {
                Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
                _ => Ok(()),
            }
        })
    }
}

/// Every blob file under one top-level shard directory (`root/ab/*/`); a missing one is empty.
fn list_shards(top: &Path) -> io::Result<Vec<BlobEntry>> {
    let mut found = Vec::new();
    let shards = match std::fs::read_dir(top) {
        Ok(shards) => shards,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(found),
        Err(e) => return Err(e),
    };
    for shard in shards {
        let shard = shard?;
        if !shard.file_type()?.is_dir() {
            continue;
        }
        for file in std::fs::read_dir(shard.path())? {
            let file = file?;
            let name = file.file_name().to_string_lossy().into_owned();
            // Only blob names: anything else in the tree is not the store's to judge.
            if !crate::hash::is_sha256_hex(&name) {
                continue;
            }
            let meta = file.metadata()?;
            if meta.is_file() {
                found.push(BlobEntry {
                    sha256: name,
                    size_bytes: meta.len(),
                    modified: meta.modified()?,
                });
            }
        }
    }
    Ok(found)
}
