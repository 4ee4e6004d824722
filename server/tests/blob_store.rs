//! The `BlobStore` conformance suite, written once and run against every implementation (as
//! `job_store.rs` is for the job stores): local disk, and S3 through `object_store` against a
//! real S3 server on loopback (moto, from PyPI; `scripts/s3` starts it).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io;
use std::path::PathBuf;
use std::sync::Arc;

use bloodscan_server::jobs::blobs::{BlobStore, StageError, StagedBlob, stage};
use bloodscan_server::storage::blobs::LocalDiskStore;
use bloodscan_server::storage::objects::{ObjectBlobStore, S3Config};
use common::{fresh_dir, jpeg_like, sha256_hex};

/// A store under test and a staging directory beside it.
trait Fixture: Sized {
    /// A fresh, empty store.
    async fn open(name: &str) -> (Arc<dyn BlobStore>, PathBuf);
    /// Whether the store is there to test (a skip is said on stderr; CI never skips).
    fn available() -> bool {
        true
    }
}

/// Files on the local disk.
struct Disk;

impl Fixture for Disk {
    async fn open(name: &str) -> (Arc<dyn BlobStore>, PathBuf) {
        let dir = fresh_dir(&format!("blobstore-{name}"));
        let store = LocalDiskStore::open(dir.join("blobs")).unwrap();
        let staging = dir.join("staging");
        std::fs::create_dir_all(&staging).unwrap();
        (Arc::new(store), staging)
    }
}

/// The S3 server's endpoint (`scripts/s3` prints it; `scripts/test` sets this).
const S3_ENDPOINT: &str = "BLOODSCAN_TEST_S3_ENDPOINT";

/// A bucket on the S3 server [`S3_ENDPOINT`] names, a fresh key prefix per case.
struct S3;

impl Fixture for S3 {
    async fn open(name: &str) -> (Arc<dyn BlobStore>, PathBuf) {
        let endpoint = std::env::var(S3_ENDPOINT).unwrap();
        let prefix = format!("{name}-{}", uuid::Uuid::new_v4().simple());
        let mut config = S3Config::from_url(&format!("s3://bloodscan-test/{prefix}")).unwrap();
        config.endpoint = Some(endpoint);
        config.region = Some("us-east-1".into());
        config.credentials = Some(("bloodscan-test".into(), "bloodscan-test-secret".into()));
        let store = ObjectBlobStore::s3(&config).unwrap();
        store.check().await.unwrap();
        let staging = fresh_dir(&format!("blobstore-s3-{name}"));
        (Arc::new(store), staging)
    }

    fn available() -> bool {
        if std::env::var_os(S3_ENDPOINT).is_some() {
            return true;
        }
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs the S3 cases: set {S3_ENDPOINT} (scripts/s3 starts a server)"
        );
        eprintln!("skipped: {S3_ENDPOINT} is not set");
        false
    }
}

/// `bytes` streamed into `staging` in small chunks, as an upload arrives for `store`.
async fn staged(store: &dyn BlobStore, staging: &std::path::Path, bytes: &[u8]) -> StagedBlob {
    let chunks: Vec<Result<bytes::Bytes, io::Error>> = bytes
        .chunks(1000)
        .map(|c| Ok(bytes::Bytes::copy_from_slice(c)))
        .collect();
    let body = futures_util::stream::iter(chunks);
    stage(
        staging,
        body,
        1 << 24,
        &sha256_hex(bytes),
        16,
        store.keeps_staged_file(),
    )
    .await
    .unwrap()
}

fn files_in(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir).unwrap().count()
}

async fn a_committed_blob_reads_back_whole<F: Fixture>() {
    let (store, staging) = F::open("whole").await;
    let bytes = jpeg_like("whole", 300_000);
    let sha = sha256_hex(&bytes);
    assert!(!store.contains(&sha).await.unwrap());
    let mut blob = staged(store.as_ref(), &staging, &bytes).await;
    assert_eq!(blob.head(), &bytes[..16]);
    store.commit(&mut blob).await.unwrap();
    drop(blob);
    assert_eq!(files_in(&staging), 0, "nothing left in staging");
    assert!(store.contains(&sha).await.unwrap());
    assert_eq!(store.read(&sha).await.unwrap(), bytes);
    let listed = store.list(&sha[..2]).await.unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!(listed[0].sha256, sha);
    assert_eq!(listed[0].size_bytes, bytes.len() as u64);
}

async fn committing_a_present_blob_keeps_it<F: Fixture>() {
    let (store, staging) = F::open("again").await;
    let bytes = jpeg_like("again", 50_000);
    let sha = sha256_hex(&bytes);
    for _ in 0..2 {
        let mut blob = staged(store.as_ref(), &staging, &bytes).await;
        store.commit(&mut blob).await.unwrap();
    }
    assert_eq!(files_in(&staging), 0);
    assert_eq!(store.read(&sha).await.unwrap(), bytes);
    assert_eq!(store.list(&sha[..2]).await.unwrap().len(), 1);
}

async fn an_uncommitted_blob_is_absent<F: Fixture>() {
    let (store, staging) = F::open("absent").await;
    let bytes = jpeg_like("absent", 20_000);
    let sha = sha256_hex(&bytes);
    // A crash between staging and commit: the staged file goes, the store never saw it.
    drop(staged(store.as_ref(), &staging, &bytes).await);
    assert_eq!(files_in(&staging), 0);
    assert!(!store.contains(&sha).await.unwrap());
    let e = store.read(&sha).await.unwrap_err();
    assert_eq!(e.kind(), io::ErrorKind::NotFound, "{e}");
    assert!(store.list(&sha[..2]).await.unwrap().is_empty());
}

async fn staging_refuses_a_wrong_hash_and_an_oversized_body<F: Fixture>() {
    let (store, staging) = F::open("refused").await;
    let bytes = jpeg_like("refused", 10_000);
    let body =
        || futures_util::stream::iter([Ok::<_, io::Error>(bytes::Bytes::from(bytes.clone()))]);
    let wrong = sha256_hex(b"other bytes");
    let e = stage(&staging, body(), 1 << 20, &wrong, 0, true)
        .await
        .unwrap_err();
    assert!(matches!(e, StageError::HashMismatch { .. }), "{e}");
    let e = stage(&staging, body(), 9_999, &sha256_hex(&bytes), 0, true)
        .await
        .unwrap_err();
    assert!(
        matches!(e, StageError::TooLarge { limit_bytes: 9_999 }),
        "{e}"
    );
    assert_eq!(files_in(&staging), 0, "a refused upload leaves no file");
    assert!(!store.contains(&sha256_hex(&bytes)).await.unwrap());
}

async fn listing_is_by_prefix_and_removal_is_idempotent<F: Fixture>() {
    let (store, staging) = F::open("prefix").await;
    let mut names = Vec::new();
    for i in 0..12 {
        let bytes = jpeg_like(&format!("prefix-{i}"), 2_000);
        let mut blob = staged(store.as_ref(), &staging, &bytes).await;
        store.commit(&mut blob).await.unwrap();
        names.push(sha256_hex(&bytes));
    }
    let prefix = &names[0][..2];
    let mut expected: Vec<&String> = names.iter().filter(|n| n.starts_with(prefix)).collect();
    expected.sort();
    let mut listed: Vec<String> = store
        .list(prefix)
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.sha256)
        .collect();
    listed.sort();
    assert_eq!(listed.iter().collect::<Vec<_>>(), expected);
    // Removal is two-phase: trashed (twice is no error), listed as trashed, then put back or
    // purged; a trashed blob is not listed among the blobs.
    store.trash(&names[0]).await.unwrap();
    store.trash(&names[0]).await.unwrap();
    assert!(!store.contains(&names[0]).await.unwrap());
    assert!(store.contains(&names[1]).await.unwrap());
    assert!(
        !store
            .list(prefix)
            .await
            .unwrap()
            .iter()
            .any(|e| e.sha256 == names[0])
    );
    let trashed = store.trashed().await.unwrap();
    assert_eq!(
        trashed.iter().map(|e| &e.sha256).collect::<Vec<_>>(),
        [&names[0]]
    );
    // Dated by its trashing, not its commit.
    let age = std::time::SystemTime::now()
        .duration_since(trashed[0].modified)
        .unwrap_or_default();
    assert!(age < std::time::Duration::from_secs(60), "{age:?}");
    store.restore(&names[0]).await.unwrap();
    assert!(store.contains(&names[0]).await.unwrap());
    assert!(store.trashed().await.unwrap().is_empty());
    store.trash(&names[0]).await.unwrap();
    store.purge(&names[0]).await.unwrap();
    store.purge(&names[0]).await.unwrap();
    store.restore(&names[0]).await.unwrap();
    assert!(!store.contains(&names[0]).await.unwrap());
    assert!(store.trashed().await.unwrap().is_empty());
}

async fn the_first_identity_marked_stays_and_blobs_are_seen<F: Fixture>() {
    let (store, staging) = F::open("identity").await;
    assert_eq!(store.identity().await.unwrap(), None);
    assert!(!store.holds_blobs().await.unwrap());
    assert_eq!(store.mark_identity("one").await.unwrap(), "one");
    // A second marking (another replica starting at once) finds the first.
    assert_eq!(store.mark_identity("two").await.unwrap(), "one");
    assert_eq!(store.identity().await.unwrap().as_deref(), Some("one"));
    // The mark is not a blob.
    assert!(!store.holds_blobs().await.unwrap());
    let bytes = jpeg_like("identity", 2_000);
    let mut blob = staged(store.as_ref(), &staging, &bytes).await;
    store.commit(&mut blob).await.unwrap();
    assert!(store.holds_blobs().await.unwrap());
    // A trashed blob is no longer held.
    store.trash(&sha256_hex(&bytes)).await.unwrap();
    assert!(!store.holds_blobs().await.unwrap());
}

async fn concurrent_commits_of_one_blob_leave_it_whole<F: Fixture>() {
    let (store, staging) = F::open("racing").await;
    let bytes = Arc::new(jpeg_like("racing", 200_000));
    let mut tasks = Vec::new();
    for _ in 0..4 {
        let (store, staging, bytes) = (store.clone(), staging.clone(), bytes.clone());
        tasks.push(tokio::spawn(async move {
            let mut blob = staged(store.as_ref(), &staging, &bytes).await;
            store.commit(&mut blob).await.unwrap();
        }));
    }
    for task in tasks {
        task.await.unwrap();
    }
    assert_eq!(store.read(&sha256_hex(&bytes)).await.unwrap(), *bytes);
    assert_eq!(files_in(&staging), 0);
}

/// Instantiates every case of the suite for one fixture.
macro_rules! conformance {
    ($module:ident, $fixture:ty) => {
        mod $module {
            use super::*;

            macro_rules! case {
                ($name:ident) => {
                    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
                    async fn $name() {
                        if <$fixture as Fixture>::available() {
                            super::$name::<$fixture>().await;
                        }
                    }
                };
            }

            case!(a_committed_blob_reads_back_whole);
            case!(committing_a_present_blob_keeps_it);
            case!(an_uncommitted_blob_is_absent);
            case!(staging_refuses_a_wrong_hash_and_an_oversized_body);
            case!(listing_is_by_prefix_and_removal_is_idempotent);
            case!(concurrent_commits_of_one_blob_leave_it_whole);
            case!(the_first_identity_marked_stays_and_blobs_are_seen);
        }
    };
}

conformance!(disk, Disk);
conformance!(s3, S3);
