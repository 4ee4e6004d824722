//! The server with its images in S3 (moto on loopback, `scripts/s3`): uploads land in the
//! bucket, not the data directory, and are served back from it; an unreachable store stops the
//! start with a message that names it.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use bloodscan_server::storage::blobs::BlobStore;
use bloodscan_server::storage::objects::{ObjectBlobStore, S3Config};
use bloodscan_server::{BlobsConfig, ServerConfig};
use common::*;

const S3_ENDPOINT: &str = "BLOODSCAN_TEST_S3_ENDPOINT";

/// A fresh prefix in the test bucket, or None (with the skip said) where no server runs.
fn s3_config(label: &str) -> Option<S3Config> {
    let Ok(endpoint) = std::env::var(S3_ENDPOINT) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs the S3 tests: set {S3_ENDPOINT} (scripts/s3 starts a server)"
        );
        eprintln!("skipped: {S3_ENDPOINT} is not set");
        return None;
    };
    let prefix = format!("{label}-{}", uuid::Uuid::new_v4().simple());
    let mut config = S3Config::from_url(&format!("s3://bloodscan-test/{prefix}")).unwrap();
    config.endpoint = Some(endpoint);
    config.region = Some("us-east-1".into());
    config.credentials = Some(("bloodscan-test".into(), "bloodscan-test-secret".into()));
    Some(config)
}

#[tokio::test]
async fn uploads_go_to_the_bucket_and_come_back_from_it() {
    let Some(s3) = s3_config("server") else {
        return;
    };
    let t = start_with("s3-server", |c| c.blobs = BlobsConfig::S3(s3.clone())).await;
    let token = t.microscope("m1", "100x-oil").await;
    let job = t.submit(&spec(1, 1)).await;
    let lease = t.claim(&token).await.unwrap();
    let r = t.upload_site(&token, &lease, 0).await;
    assert!(r.status.is_success(), "{}", r.body);
    let bucket = ObjectBlobStore::s3(&s3).unwrap();
    for bytes in site_images(&job, 0) {
        let sha = sha256_hex(&bytes);
        assert_eq!(bucket.read(&sha).await.unwrap(), bytes, "in the bucket");
        let served = t
            .http
            .get(t.url(&format!("/blobs/{sha}")))
            .bearer_auth(&t.reviewer)
            .send()
            .await
            .unwrap();
        assert!(served.status().is_success());
        assert_eq!(served.bytes().await.unwrap().to_vec(), bytes, "served back");
    }
    let on_disk = t.server.state.config.data_dir.join("blobs");
    assert!(
        !on_disk.exists() || std::fs::read_dir(&on_disk).unwrap().next().is_none(),
        "nothing under {}",
        on_disk.display()
    );
}

#[tokio::test]
async fn an_unreachable_store_stops_the_start_and_says_where() {
    let mut s3 = S3Config::from_url("s3://nowhere/blobs").unwrap();
    // A loopback port nothing listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    s3.endpoint = Some(format!("http://127.0.0.1:{port}"));
    s3.region = Some("us-east-1".into());
    s3.credentials = Some(("x".into(), "y".into()));
    let mut config = ServerConfig::new(fresh_dir("s3-unreachable"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.blobs = BlobsConfig::S3(s3);
    let e = bloodscan_server::start(config)
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("s3://nowhere/blobs") && e.contains(&format!("127.0.0.1:{port}")),
        "{e}"
    );
}
