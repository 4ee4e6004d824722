//! Images on a local disk: [`LocalDiskStore`], one engine of the domain's `BlobStore`.

use std::io;
use std::path::{Path, PathBuf};

use futures_util::future::BoxFuture;

pub use crate::jobs::blobs::IDENTITY_FILE;
use crate::jobs::blobs::{BlobEntry, BlobStore, StagedBlob};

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
