//! Nothing stored is lost to a wrong database: the store identity refuses a server whose database
//! is empty, missing or another store's; a sweep refuses to take more than a crash leaves; and
//! what a sweep does take waits in the trash, put back when a database names it again.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use bloodscan_server::storage::blobs::LocalDiskStore;
use bloodscan_server::{ServerConfig, StartError};
use common::*;

const HOUR: Duration = Duration::from_secs(3600);

/// Every blob file under `data/blobs` (shards only, not the trash).
fn blob_files(data: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for shard in std::fs::read_dir(data.join("blobs")).unwrap().flatten() {
        let name = shard.file_name().to_string_lossy().into_owned();
        if name.len() != 2 || !shard.path().is_dir() {
            continue;
        }
        for sub in std::fs::read_dir(shard.path()).unwrap().flatten() {
            out.extend(
                std::fs::read_dir(sub.path())
                    .unwrap()
                    .flatten()
                    .map(|f| f.path()),
            );
        }
    }
    out.sort();
    out
}

fn age(path: &Path, by: Duration) {
    let file = std::fs::File::options().write(true).open(path).unwrap();
    file.set_modified(SystemTime::now() - by).unwrap();
}

/// A server with one stored 2 × 1 scan (two sites' images), stopped; its configuration.
async fn stored_scan(label: &str) -> (ServerConfig, Vec<PathBuf>) {
    let t = start(label).await;
    t.submit(&spec(2, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    for site in 0..2 {
        assert_eq!(t.upload_site(&m, &lease, site).await.status, 201);
    }
    let config = (*t.server.state.config).clone();
    t.server.stop().await.unwrap();
    let blobs = blob_files(&config.data_dir);
    assert!(!blobs.is_empty());
    (config, blobs)
}

/// Starts again on `config`'s data directory.
async fn restart(config: &ServerConfig) -> Result<bloodscan_server::RunningServer, StartError> {
    bloodscan_server::start(config.clone()).await
}

fn remove_database(data: &Path) {
    for name in [
        "bloodscan.sqlite3",
        "bloodscan.sqlite3-wal",
        "bloodscan.sqlite3-shm",
    ] {
        let _ = std::fs::remove_file(data.join(name));
    }
}

#[tokio::test]
async fn a_truncated_or_missing_database_refuses_to_start_and_keeps_every_image() {
    let (config, blobs) = stored_scan("empty-db").await;
    for path in &blobs {
        age(path, 2 * HOUR);
    }
    // The finding: the database truncated to 0 bytes, then started as if new.
    remove_database(&config.data_dir);
    std::fs::write(config.data_dir.join("bloodscan.sqlite3"), b"").unwrap();
    let e = restart(&config).await.unwrap_err();
    assert!(
        matches!(
            e,
            StartError::Store {
                reason: bloodscan_server::jobs::identity::Mismatch::EmptyDatabase,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("Restore it from its backup"), "{e}");
    // And deleted outright.
    remove_database(&config.data_dir);
    let e = restart(&config).await.unwrap_err();
    assert!(matches!(e, StartError::Store { .. }), "{e}");
    assert_eq!(
        blob_files(&config.data_dir),
        blobs,
        "every image is still there"
    );
}

#[tokio::test]
async fn a_database_of_another_store_refuses_to_start() {
    let (a, _) = stored_scan("store-a").await;
    let (b, b_blobs) = stored_scan("store-b").await;
    // B's database over A's images: each carries its own identity.
    remove_database(&a.data_dir);
    for name in [
        "bloodscan.sqlite3",
        "bloodscan.sqlite3-wal",
        "bloodscan.sqlite3-shm",
    ] {
        let from = b.data_dir.join(name);
        if from.exists() {
            std::fs::copy(&from, a.data_dir.join(name)).unwrap();
        }
    }
    let e = restart(&a).await.unwrap_err();
    assert!(
        matches!(
            e,
            StartError::Store {
                reason: bloodscan_server::jobs::identity::Mismatch::Different { .. },
                ..
            }
        ),
        "{e}"
    );
    // B itself still starts, its images intact.
    let server = restart(&b).await.unwrap();
    server.stop().await.unwrap();
    assert_eq!(blob_files(&b.data_dir), b_blobs);
}

#[tokio::test]
async fn a_sweep_that_would_take_most_of_the_store_refuses_and_moves_nothing() {
    let t = start("sweep-too-much").await;
    let job = t.submit(&spec(1, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    assert_eq!(t.upload_site(&m, &lease, 0).await.status, 201);
    let data = t.server.state.config.data_dir.clone();
    let store = LocalDiskStore::open(data.join("blobs")).unwrap();
    // Twenty old files no row names beside the job's few: not what a crash leaves.
    let mut planted = Vec::new();
    for k in 0..20 {
        let bytes = jpeg_like(&format!("unknown {k}"), 3000);
        let path = store.path_of(&sha256_hex(&bytes));
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &bytes).unwrap();
        age(&path, 2 * HOUR);
        planted.push(path);
    }
    let e = bloodscan_server::sweep::run(&t.server.state.sweeper(), HOUR)
        .await
        .unwrap_err();
    assert!(
        matches!(
            e,
            bloodscan_server::sweep::SweepError::TooMuch { orphans: 20, .. }
        ),
        "{e}"
    );
    assert!(planted.iter().all(|p| p.exists()), "nothing was moved");
    assert!(
        !data.join("blobs/trash").exists()
            || std::fs::read_dir(data.join("blobs/trash"))
                .unwrap()
                .next()
                .is_none()
    );
    // The job's own images still read back.
    let sha = sha256_hex(&site_images(&job, 0)[0]);
    let got = t
        .http
        .get(t.url(&format!("/blobs/{sha}")))
        .bearer_auth(&t.reviewer)
        .send()
        .await
        .unwrap();
    assert_eq!(got.status(), 200);
}

#[tokio::test]
async fn a_sweep_against_an_old_backup_is_undone_by_restoring_the_newer_database() {
    // Two sites stored, the database backed up after the first.
    let t = start("backup").await;
    let job = t.submit(&spec(2, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    assert_eq!(t.upload_site(&m, &lease, 0).await.status, 201);
    let config = (*t.server.state.config).clone();
    let data = config.data_dir.clone();
    let backup = data.join("backup");
    std::fs::create_dir_all(&backup).unwrap();
    let db = data.join("bloodscan.sqlite3");
    let snapshot = |to: &Path| {
        // SQLite's own online backup: a consistent copy while the server runs.
        let out = to.join("bloodscan.sqlite3");
        let _ = std::fs::remove_file(&out);
        let status = std::process::Command::new("python3")
            .args([
                "-c",
                "import sqlite3,sys; s=sqlite3.connect(sys.argv[1]); d=sqlite3.connect(sys.argv[2]); s.backup(d); d.close()",
            ])
            .arg(&db)
            .arg(&out)
            .status()
            .unwrap();
        assert!(status.success());
    };
    snapshot(&backup);
    assert_eq!(t.upload_site(&m, &lease, 1).await.status, 201);
    let newer = data.join("newer");
    std::fs::create_dir_all(&newer).unwrap();
    snapshot(&newer);
    t.server.stop().await.unwrap();
    let second: Vec<PathBuf> = site_images(&job, 1)
        .iter()
        .map(|b| {
            LocalDiskStore::open(data.join("blobs"))
                .unwrap()
                .path_of(&sha256_hex(b))
        })
        .collect();
    for path in blob_files(&data) {
        age(&path, 2 * HOUR);
    }
    // The old backup restored: it knows the first site's images only. Its start-up sweep
    // moves the second site's to the trash (a handful: what a crash could leave).
    let restore = |from: &Path| {
        remove_database(&data);
        std::fs::copy(from.join("bloodscan.sqlite3"), &db).unwrap();
    };
    restore(&backup);
    let server = restart(&config).await.unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while second.iter().any(|p| p.exists()) {
        assert!(tokio::time::Instant::now() < deadline, "not swept");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let trash = data.join("blobs/trash");
    for path in &second {
        assert!(
            trash.join(path.file_name().unwrap()).exists(),
            "trashed, not deleted"
        );
    }
    server.stop().await.unwrap();
    // The right database restored: its start-up sweep puts them back.
    restore(&newer);
    let server = restart(&config).await.unwrap();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while !second.iter().all(|p| p.exists()) {
        assert!(tokio::time::Instant::now() < deadline, "not put back");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let report = bloodscan_server::sweep::run(&server.state.sweeper(), HOUR)
        .await
        .unwrap();
    assert!(report.is_empty(), "{report:?}");
    server.stop().await.unwrap();
}

#[tokio::test]
async fn a_trashed_blob_is_purged_only_after_the_retention_period() {
    let t = start_with("retention", |c| {
        c.sweep.retention = Duration::from_secs(2 * 3600)
    })
    .await;
    let data = t.server.state.config.data_dir.clone();
    let store = LocalDiskStore::open(data.join("blobs")).unwrap();
    let bytes = jpeg_like("orphan", 3000);
    let sha = sha256_hex(&bytes);
    let path = store.path_of(&sha);
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, &bytes).unwrap();
    age(&path, 2 * HOUR);
    let report = bloodscan_server::sweep::run(&t.server.state.sweeper(), HOUR)
        .await
        .unwrap();
    assert_eq!(
        (report.orphan_blobs, report.purged_blobs),
        (1, 0),
        "{report:?}"
    );
    let trashed = data.join("blobs/trash").join(&sha);
    assert!(trashed.exists() && !path.exists());
    // Dated by its trashing: a second sweep now keeps it.
    let report = bloodscan_server::sweep::run(&t.server.state.sweeper(), HOUR)
        .await
        .unwrap();
    assert!(report.is_empty(), "{report:?}");
    assert!(trashed.exists());
    // Past the retention period it goes for good.
    age(&trashed, 3 * HOUR);
    let report = bloodscan_server::sweep::run(&t.server.state.sweeper(), HOUR)
        .await
        .unwrap();
    assert_eq!(report.purged_blobs, 1, "{report:?}");
    assert!(!trashed.exists());
}

#[tokio::test]
async fn a_sweep_refuses_once_the_database_is_not_the_stores() {
    let t = start("sweep-identity").await;
    let data = t.server.state.config.data_dir.clone();
    // The store's mark replaced under a running server (another deployment's images mounted).
    std::fs::write(data.join("blobs/STORE_ID"), "someone-else\n").unwrap();
    let e = bloodscan_server::sweep::run(&t.server.state.sweeper(), HOUR)
        .await
        .unwrap_err();
    assert!(
        matches!(
            e,
            bloodscan_server::sweep::SweepError::NotThisStore {
                which: "blob store",
                ..
            }
        ),
        "{e}"
    );
}
