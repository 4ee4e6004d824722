//! Where images live, as the domain sees it: content-addressed blobs behind [`BlobStore`] (the
//! engines in `storage` implement it, as they do `JobStore`), an upload streamed to a temporary
//! file, hashed and bounded as it arrives ([`stage`]) and then committed, and [`SharedCache`],
//! the files derived from blobs that every replica can share.

use std::io;
use std::path::{Path, PathBuf};

use futures_util::future::BoxFuture;
use futures_util::{Stream, StreamExt};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

/// The file at a blob store's root holding its store identity (`jobs::identity`).
pub const IDENTITY_FILE: &str = "STORE_ID";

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
    // Made before the file, so the file is removed however staging ends.
    let mut staged = StagedBlob {
        path,
        sha256: String::new(),
        size_bytes: 0,
        head: Vec::new(),
        committed: false,
    };
    let mut file = tokio::fs::File::create(staged.path()).await?;
    let mut hasher = Sha256::new();
    while let Some(chunk) = body.next().await {
        let chunk = chunk.map_err(|e| StageError::Body(e.to_string()))?;
        staged.size_bytes += chunk.len() as u64;
        let room = head_bytes.saturating_sub(staged.head.len());
        staged
            .head
            .extend_from_slice(&chunk[..room.min(chunk.len())]);
        if staged.size_bytes > limit_bytes {
            return Err(StageError::TooLarge { limit_bytes });
        }
        hasher.update(&chunk);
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
    /// Moves a blob aside into the store's trash (the first phase of removal, undone by
    /// [`BlobStore::restore`]); one already gone is no error. The trashed copy is dated now.
    fn trash<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>>;
    /// The blobs in the trash, each dated when it was trashed.
    fn trashed(&self) -> BoxFuture<'_, io::Result<Vec<BlobEntry>>>;
    /// Puts a trashed blob back where it was; one not in the trash is no error.
    fn restore<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>>;
    /// Deletes a trashed blob for good (the second phase); one already gone is no error.
    fn purge<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>>;
    /// The identity this store was marked with at its first start, if any.
    fn identity(&self) -> BoxFuture<'_, io::Result<Option<String>>>;
    /// Marks the store with `id` unless it is marked already; the identity it then carries.
    fn mark_identity<'a>(&'a self, id: &'a str) -> BoxFuture<'a, io::Result<String>>;
    /// True when the store holds at least one blob (trash not counted).
    fn holds_blobs(&self) -> BoxFuture<'_, io::Result<bool>> {
        Box::pin(async move {
            for shard in 0..=255u8 {
                if !self.list(&format!("{shard:02x}")).await?.is_empty() {
                    return Ok(true);
                }
            }
            Ok(false)
        })
    }
    /// Where the store is, for messages (a directory or `s3://bucket/prefix`).
    fn location(&self) -> String;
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

/// Files made from stored blobs (thumbnails, slides, recordings) kept where every replica finds
/// them: a pure cache, so any failure only costs making the file again.
pub trait SharedCache: Send + Sync + std::fmt::Debug + 'static {
    /// The bytes cached under `name` (`thumbs/ab/abcd….jpg`), if any.
    fn get<'a>(&'a self, name: &'a str) -> BoxFuture<'a, io::Result<Option<Vec<u8>>>>;
    /// Copies the entry `name` into a new file at `path`; false when it is not cached.
    fn get_to_file<'a>(&'a self, name: &'a str, path: &'a Path) -> BoxFuture<'a, io::Result<bool>>;
    /// Caches the file at `path` under `name`; the entry appears only once complete.
    fn put_file<'a>(&'a self, name: &'a str, path: &'a Path) -> BoxFuture<'a, io::Result<()>>;
    /// Caches `bytes` under `name` atomically.
    fn put<'a>(&'a self, name: &'a str, bytes: Vec<u8>) -> BoxFuture<'a, io::Result<()>>;
    /// The bytes cached under `name`, or None when they are not there or the cache fails
    /// (logged): what misses it is made again.
    fn lookup<'a>(&'a self, name: &'a str) -> BoxFuture<'a, Option<Vec<u8>>> {
        Box::pin(async move {
            match self.get(name).await {
                Ok(found) => found,
                Err(e) => {
                    tracing::warn!(error = %e, object = name, "reading the shared cache; making it here");
                    None
                }
            }
        })
    }
}
