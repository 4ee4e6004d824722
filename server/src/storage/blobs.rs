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

    /// Where trashed blobs wait out the retention period (never listed as blobs: not a shard).
    fn trash_dir(&self) -> PathBuf {
        self.root.join("trash")
    }

    fn trash_path(&self, sha256: &str) -> PathBuf {
        self.trash_dir().join(sha256)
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

    fn trash<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>> {
        let (from, to, trash) = (
            self.path_of(sha256),
            self.trash_path(sha256),
            self.trash_dir(),
        );
        Box::pin(async move {
            tokio::task::spawn_blocking(move || {
                std::fs::create_dir_all(&trash)?;
                match std::fs::rename(&from, &to) {
                    Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
                    other => other?,
                }
                // Dated by its trashing, which the retention period counts from.
                std::fs::File::options()
                    .write(true)
                    .open(&to)?
                    .set_modified(std::time::SystemTime::now())?;
                sync_dir(&trash)?;
                from.parent().map_or(Ok(()), sync_dir)
            })
            .await
            .map_err(io::Error::other)?
        })
    }

    fn trashed(&self) -> BoxFuture<'_, io::Result<Vec<BlobEntry>>> {
        let trash = self.trash_dir();
        Box::pin(async move {
            tokio::task::spawn_blocking(move || list_files(&trash))
                .await
                .map_err(io::Error::other)?
        })
    }

    fn restore<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>> {
        let (from, to, root) = (
            self.trash_path(sha256),
            self.path_of(sha256),
            self.root.clone(),
        );
        Box::pin(async move {
            tokio::task::spawn_blocking(move || {
                let shard = to.parent().unwrap_or(&root).to_owned();
                std::fs::create_dir_all(&shard)?;
                match std::fs::rename(&from, &to) {
                    Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
                    other => other?,
                }
                sync_dir(&shard)
            })
            .await
            .map_err(io::Error::other)?
        })
    }

    fn purge<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            match tokio::fs::remove_file(self.trash_path(sha256)).await {
                Err(e) if e.kind() != io::ErrorKind::NotFound => Err(e),
                _ => Ok(()),
            }
        })
    }

    fn identity(&self) -> BoxFuture<'_, io::Result<Option<String>>> {
        Box::pin(async move {
            match tokio::fs::read_to_string(self.root.join(IDENTITY_FILE)).await {
                Ok(id) => Ok(Some(id.trim().to_owned())),
                Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
                Err(e) => Err(e),
            }
        })
    }

    fn mark_identity<'a>(&'a self, id: &'a str) -> BoxFuture<'a, io::Result<String>> {
        let root = self.root.clone();
        let id = id.to_owned();
        Box::pin(async move {
            tokio::task::spawn_blocking(move || {
                let path = root.join(IDENTITY_FILE);
                let tmp = root.join(format!("{IDENTITY_FILE}.{}.tmp", uuid::Uuid::new_v4()));
                std::fs::write(&tmp, format!("{id}\n"))?;
                std::fs::File::open(&tmp)?.sync_all()?;
                // A hard link refuses to replace: the first identity written stays.
                let linked = std::fs::hard_link(&tmp, &path);
                std::fs::remove_file(&tmp)?;
                match linked {
                    Ok(()) => sync_dir(&root)?,
                    Err(e) if e.kind() == io::ErrorKind::AlreadyExists => {}
                    Err(e) => return Err(e),
                }
                Ok(std::fs::read_to_string(&path)?.trim().to_owned())
            })
            .await
            .map_err(io::Error::other)?
        })
    }

    fn location(&self) -> String {
        self.root.display().to_string()
    }
}

/// The file (or object) under a store's root that names its identity.
pub const IDENTITY_FILE: &str = "STORE_ID";

/// Every blob-named file directly in `dir`; a missing directory is empty.
fn list_files(dir: &Path) -> io::Result<Vec<BlobEntry>> {
    let mut found = Vec::new();
    let files = match std::fs::read_dir(dir) {
        Ok(files) => files,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(found),
        Err(e) => return Err(e),
    };
    for file in files {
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
    Ok(found)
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
        if shard.file_type()?.is_dir() {
            found.extend(list_files(&shard.path())?);
        }
    }
    Ok(found)
}
