//! Blobs in an S3-compatible object store, through the `object_store` crate: the same names and
//! layout as on disk (`<root>/ab/cd/abcd…`) under a key prefix. A PUT is atomic (an object is
//! whole or absent), and the store acknowledges it only once it is durable, so a commit needs
//! no rename.

use std::io;
use std::sync::Arc;
use std::time::Duration;

use futures_util::future::BoxFuture;
use futures_util::{StreamExt, TryStreamExt};
use object_store::aws::{AmazonS3, AmazonS3Builder};
use object_store::path::Path as ObjectPath;
use object_store::{
    BackoffConfig, ClientOptions, ObjectStore, ObjectStoreExt, PutPayload, RetryConfig,
};

use crate::jobs::blobs::{BlobEntry, BlobStore, SharedCache, StagedBlob};

/// The S3 client `config` names, with the `AWS_*` environment for what it leaves out.
pub fn s3_client(config: &S3Config) -> Result<AmazonS3, object_store::Error> {
    // A store that does not answer fails a request within seconds (the agent retries its
    // upload later; nothing acknowledged depends on it) rather than object_store's default
    // of retrying for three minutes while the request and its staged file wait.
    let retry = RetryConfig {
        backoff: BackoffConfig {
            init_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(2),
            base: 2.0,
        },
        max_retries: 3,
        retry_timeout: Duration::from_secs(10),
    };
    let client = ClientOptions::new()
        .with_connect_timeout(Duration::from_secs(5))
        .with_timeout(Duration::from_secs(60));
    let mut builder = AmazonS3Builder::from_env()
        .with_bucket_name(&config.bucket)
        .with_retry(retry)
        .with_client_options(client);
    if let Some(endpoint) = &config.endpoint {
        builder = builder
            .with_allow_http(endpoint.starts_with("http://"))
            .with_endpoint(endpoint);
    }
    // Over TLS the body's own SHA-256 in the signature is a second hash of every image (the
    // staging already verified it against its name) for nothing TLS does not already give;
    // over plain HTTP the signed hash is what keeps a body damaged on the way out of the store.
    let tls = config
        .endpoint
        .as_deref()
        .is_none_or(|e| e.starts_with("https://"));
    builder = builder.with_unsigned_payload(tls);
    if let Some(region) = &config.region {
        builder = builder.with_region(region);
    }
    if let Some((id, secret)) = &config.credentials {
        builder = builder
            .with_access_key_id(id)
            .with_secret_access_key(secret);
    }
    builder.build()
}

/// Files made from stored data (thumbnails, recordings) kept beside the blobs in the same
/// bucket, under `<prefix>/derived/`, so every replica finds what any one made.
#[derive(Debug, Clone)]
pub struct ObjectCache {
    store: Arc<dyn ObjectStore>,
    root: String,
}

impl ObjectCache {
    /// The cache of the blob store `blobs`: its bucket, under its root's `derived/`.
    pub fn beside(blobs: &ObjectBlobStore) -> ObjectCache {
        ObjectCache {
            store: blobs.store.clone(),
            root: format!("{}/derived", blobs.root),
        }
    }

    fn key(&self, name: &str) -> ObjectPath {
        ObjectPath::from(format!("{}/{name}", self.root))
    }
}

impl SharedCache for ObjectCache {
    fn get<'a>(&'a self, name: &'a str) -> BoxFuture<'a, io::Result<Option<Vec<u8>>>> {
        Box::pin(async move {
            match self.store.get(&self.key(name)).await {
                Ok(got) => Ok(Some(got.bytes().await.map_err(io_error)?.to_vec())),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(io_error(e)),
            }
        })
    }

    // A chunk at a time: a large recording never sits in memory whole.
    fn get_to_file<'a>(
        &'a self,
        name: &'a str,
        path: &'a std::path::Path,
    ) -> BoxFuture<'a, io::Result<bool>> {
        Box::pin(async move {
            use tokio::io::AsyncWriteExt;
            let got = match self.store.get(&self.key(name)).await {
                Ok(got) => got,
                Err(object_store::Error::NotFound { .. }) => return Ok(false),
                Err(e) => return Err(io_error(e)),
            };
            let mut file = tokio::fs::File::create(path).await?;
            let mut chunks = got.into_stream();
            while let Some(chunk) = chunks.next().await {
                file.write_all(&chunk.map_err(io_error)?).await?;
            }
            file.flush().await?;
            Ok(true)
        })
    }

    // Streamed in parts; the object appears only once complete.
    fn put_file<'a>(
        &'a self,
        name: &'a str,
        path: &'a std::path::Path,
    ) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            let mut file = tokio::fs::File::open(path).await?;
            let mut upload =
                object_store::buffered::BufWriter::new(self.store.clone(), self.key(name));
            let copied = tokio::io::copy(&mut file, &mut upload).await;
            match copied {
                Ok(_) => {
                    use tokio::io::AsyncWriteExt;
                    upload.shutdown().await
                }
                Err(e) => {
                    let _ = upload.abort().await;
                    Err(e)
                }
            }
        })
    }

    // A PUT is atomic: readers see all or nothing.
    fn put<'a>(&'a self, name: &'a str, bytes: Vec<u8>) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            self.store
                .put(&self.key(name), PutPayload::from(bytes))
                .await
                .map(drop)
                .map_err(io_error)
        })
    }
}

/// Where to keep blobs in S3.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct S3Config {
    /// The bucket.
    pub bucket: String,
    /// Key prefix every blob lives under (`blobs` by default).
    pub prefix: String,
    /// The service's URL, for a store that is not AWS (MinIO, Ceph, Garage, moto).
    pub endpoint: Option<String>,
    /// The region (`us-east-1` when not given).
    pub region: Option<String>,
    /// Access key id and secret, when not from the environment.
    pub credentials: Option<(String, String)>,
}

impl S3Config {
    /// The bucket and prefix of `s3://bucket/prefix`; credentials, endpoint and region come
    /// from the usual `AWS_*` variables unless set here.
    pub fn from_url(url: &str) -> Result<S3Config, String> {
        let rest = url
            .strip_prefix("s3://")
            .ok_or_else(|| format!("`{url}` is not an s3://bucket/prefix URL"))?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(format!("`{url}` names no bucket"));
        }
        let prefix = prefix.trim_matches('/');
        Ok(S3Config {
            bucket: bucket.to_owned(),
            prefix: if prefix.is_empty() { "blobs" } else { prefix }.to_owned(),
            endpoint: None,
            region: None,
            credentials: None,
        })
    }
}

/// Blobs in an object store.
#[derive(Debug, Clone)]
pub struct ObjectBlobStore {
    store: Arc<dyn ObjectStore>,
    root: String,
    label: String,
}

/// An object store failure as the I/O error the [`BlobStore`] interface speaks: a missing
/// object is `NotFound`.
fn io_error(e: object_store::Error) -> io::Error {
    match e {
        object_store::Error::NotFound { .. } => io::Error::new(io::ErrorKind::NotFound, e),
        other => io::Error::other(other),
    }
}

impl ObjectBlobStore {
    /// Blobs under `root` (a key prefix) in `store`.
    pub fn new(store: Arc<dyn ObjectStore>, root: &str) -> Self {
        Self {
            label: store.to_string(),
            store,
            root: root.trim_matches('/').to_owned(),
        }
    }

    /// An S3 bucket, configured from `config` and the `AWS_*` environment (credentials).
    pub fn s3(config: &S3Config) -> Result<Self, object_store::Error> {
        Ok(Self::new(Arc::new(s3_client(config)?), &config.prefix))
    }

    /// What the store is, for logs and errors (`AmazonS3(bucket)`).
    pub fn label(&self) -> &str {
        &self.label
    }

    /// The key a blob lives at.
    fn key(&self, sha256: &str) -> ObjectPath {
        let (a, rest) = sha256.split_at(2.min(sha256.len()));
        let (b, _) = rest.split_at(2.min(rest.len()));
        ObjectPath::from(format!("{}/{a}/{b}/{sha256}", self.root))
    }

    /// Where a trashed blob waits out the retention period.
    fn trash_key(&self, sha256: &str) -> ObjectPath {
        ObjectPath::from(format!("{}/trash/{sha256}", self.root))
    }

    fn identity_key(&self) -> ObjectPath {
        ObjectPath::from(format!("{}/{}", self.root, super::blobs::IDENTITY_FILE))
    }

    /// The blob-named objects under `under`.
    async fn entries(&self, under: &ObjectPath) -> io::Result<Vec<BlobEntry>> {
        let objects: Vec<_> = self
            .store
            .list(Some(under))
            .try_collect()
            .await
            .map_err(io_error)?;
        Ok(objects
            .into_iter()
            .filter_map(|meta| {
                let name = meta.location.filename()?.to_owned();
                // Only blob names: anything else under the prefix is not the store's.
                crate::hash::is_sha256_hex(&name).then(|| BlobEntry {
                    sha256: name,
                    size_bytes: meta.size,
                    modified: meta.last_modified.into(),
                })
            })
            .collect())
    }

    /// Fails unless the store answers: a listing of one key.
    pub async fn check(&self) -> io::Result<()> {
        let prefix = ObjectPath::from(self.root.as_str());
        let mut listing = self.store.list(Some(&prefix));
        match listing.next().await {
            Some(Err(e)) => Err(io_error(e)),
            _ => Ok(()),
        }
    }
}

impl BlobStore for ObjectBlobStore {
    fn commit<'a>(&'a self, staged: &'a mut StagedBlob) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            let key = self.key(staged.sha256());
            // Content-addressed: a blob already there is these bytes (the staged file goes).
            match self.store.head(&key).await {
                Ok(_) => return Ok(()),
                Err(object_store::Error::NotFound { .. }) => {}
                Err(e) => return Err(io_error(e)),
            }
            let bytes = tokio::fs::read(staged.path()).await?;
            self.store
                .put(&key, PutPayload::from(bytes))
                .await
                .map_err(io_error)?;
            Ok(())
        })
    }

    fn keeps_staged_file(&self) -> bool {
        // The bytes are put into the bucket, which acknowledges only what is durable there.
        false
    }

    fn read<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<Vec<u8>>> {
        Box::pin(async move {
            let got = self.store.get(&self.key(sha256)).await.map_err(io_error)?;
            Ok(got.bytes().await.map_err(io_error)?.to_vec())
        })
    }

    fn contains<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<bool>> {
        Box::pin(async move {
            match self.store.head(&self.key(sha256)).await {
                Ok(_) => Ok(true),
                Err(object_store::Error::NotFound { .. }) => Ok(false),
                Err(e) => Err(io_error(e)),
            }
        })
    }

    fn list<'a>(&'a self, prefix: &'a str) -> BoxFuture<'a, io::Result<Vec<BlobEntry>>> {
        Box::pin(async move {
            let under = ObjectPath::from(format!("{}/{prefix}", self.root));
            self.entries(&under).await
        })
    }

    fn trash<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            // A copy is dated now: the retention period counts from it.
            match self
                .store
                .rename(&self.key(sha256), &self.trash_key(sha256))
                .await
            {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(io_error(e)),
            }
        })
    }

    fn trashed(&self) -> BoxFuture<'_, io::Result<Vec<BlobEntry>>> {
        Box::pin(async move {
            let under = ObjectPath::from(format!("{}/trash", self.root));
            self.entries(&under).await
        })
    }

    fn restore<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            match self
                .store
                .rename(&self.trash_key(sha256), &self.key(sha256))
                .await
            {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(io_error(e)),
            }
        })
    }

    fn purge<'a>(&'a self, sha256: &'a str) -> BoxFuture<'a, io::Result<()>> {
        Box::pin(async move {
            match self.store.delete(&self.trash_key(sha256)).await {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(io_error(e)),
            }
        })
    }

    fn identity(&self) -> BoxFuture<'_, io::Result<Option<String>>> {
        Box::pin(async move {
            match self.store.get(&self.identity_key()).await {
                Ok(got) => {
                    let bytes = got.bytes().await.map_err(io_error)?;
                    Ok(Some(String::from_utf8_lossy(&bytes).trim().to_owned()))
                }
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(io_error(e)),
            }
        })
    }

    fn mark_identity<'a>(&'a self, id: &'a str) -> BoxFuture<'a, io::Result<String>> {
        Box::pin(async move {
            // Put-if-absent: of two replicas marking a new bucket at once, the first one wins.
            let put = self
                .store
                .put_opts(
                    &self.identity_key(),
                    PutPayload::from(format!("{id}\n")),
                    object_store::PutMode::Create.into(),
                )
                .await;
            match put {
                Ok(_) | Err(object_store::Error::AlreadyExists { .. }) => {}
                Err(e) => return Err(io_error(e)),
            }
            self.identity()
                .await?
                .ok_or_else(|| io::Error::other("the identity just written is not there"))
        })
    }

    fn holds_blobs(&self) -> BoxFuture<'_, io::Result<bool>> {
        Box::pin(async move {
            // The top level's "directories" first: only the two-hex-digit shards hold blobs.
            let root = ObjectPath::from(self.root.as_str());
            let top = self
                .store
                .list_with_delimiter(Some(&root))
                .await
                .map_err(io_error)?;
            for shard in top.common_prefixes {
                let name = shard.filename().unwrap_or_default();
                if name.len() == 2
                    && name.bytes().all(|b| b.is_ascii_hexdigit())
                    && !self.entries(&shard).await?.is_empty()
                {
                    return Ok(true);
                }
            }
            Ok(false)
        })
    }

    fn location(&self) -> String {
        format!("{} under {}/", self.label, self.root)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_s3_url_names_bucket_and_prefix() {
        let c = S3Config::from_url("s3://scans/clinic-a/").ok();
        assert_eq!(
            c.map(|c| (c.bucket, c.prefix)),
            Some(("scans".into(), "clinic-a".into()))
        );
        let c = S3Config::from_url("s3://scans").ok();
        assert_eq!(c.map(|c| c.prefix), Some("blobs".into()));
        assert!(S3Config::from_url("https://scans").is_err());
        assert!(S3Config::from_url("s3:///x").is_err());
    }
}
