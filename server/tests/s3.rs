//! The server with its images in S3 (moto on loopback, `scripts/s3`): uploads land in the
//! bucket, not the data directory, and are served back from it; an unreachable store stops the
//! start with a message that names it.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use bloodscan_server::jobs::BlobStore;
use bloodscan_server::storage::objects::{ObjectBlobStore, S3Config};
use bloodscan_server::{BlobsConfig, ServerConfig};
use common::*;

#[tokio::test]
async fn uploads_go_to_the_bucket_and_come_back_from_it() {
    let Some(s3) = test_s3("server") else {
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

/// A loopback TCP relay to `upstream` that can be cut: while down it drops every connection.
struct Relay {
    addr: std::net::SocketAddr,
    up: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl Relay {
    async fn to(upstream: &str) -> Relay {
        use std::sync::atomic::Ordering;
        let upstream = upstream
            .trim_start_matches("http://")
            .trim_end_matches('/')
            .to_owned();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let up = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
        let flag = up.clone();
        tokio::spawn(async move {
            while let Ok((mut client, _)) = listener.accept().await {
                if !flag.load(Ordering::SeqCst) {
                    drop(client);
                    continue;
                }
                let upstream = upstream.clone();
                tokio::spawn(async move {
                    if let Ok(mut server) = tokio::net::TcpStream::connect(&upstream).await {
                        let _ = tokio::io::copy_bidirectional(&mut client, &mut server).await;
                    }
                });
            }
        });
        Relay { addr, up }
    }

    fn set_up(&self, up: bool) {
        self.up.store(up, std::sync::atomic::Ordering::SeqCst);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_store_that_stops_answering_gets_503_and_service_resumes_when_it_returns() {
    let Some(mut s3) = test_s3("outage") else {
        return;
    };
    let relay = Relay::to(s3.endpoint.as_deref().unwrap()).await;
    s3.endpoint = Some(format!("http://{}", relay.addr));
    let t = start_with("s3-outage", |c| c.blobs = BlobsConfig::S3(s3.clone())).await;
    let token = t.microscope("m1", "100x-oil").await;
    let job = t.submit(&spec(2, 1)).await;
    let lease = t.claim(&token).await.unwrap();
    let r = t.upload_site(&token, &lease, 0).await;
    assert!(r.status.is_success(), "{}", r.body);
    // The store goes away: an upload is refused as unavailable, to be retried, not lost.
    relay.set_up(false);
    let images = site_images(&job, 1);
    let r = t
        .put_blob(&token, &job, lease.attempt, images[0].clone())
        .await;
    let message = r.error(503, "unavailable");
    assert!(message.contains("try again"), "{message}");
    // It returns: the same upload goes through, and the site is stored.
    relay.set_up(true);
    let r = t.upload_site(&token, &lease, 1).await;
    assert!(r.status.is_success(), "{}", r.body);
    let r = t.complete(&token, &job, lease.attempt, "succeeded").await;
    assert!(r.status.is_success(), "{}", r.body);
}
