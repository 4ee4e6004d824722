//! Files a crash leaves behind (blob files no row names, half-written uploads, thumbnails and
//! recordings) are swept at start-up and periodically, once older than the grace period; what
//! a row names, and anything recent, stays.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use bloodscan_server::storage::blobs::LocalDiskStore;
use common::*;

const HOUR: Duration = Duration::from_secs(3600);

/// Writes `bytes` at `path`, last modified `age` ago.
fn plant(path: &Path, bytes: &[u8], age: Duration) -> PathBuf {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, bytes).unwrap();
    let file = std::fs::File::options().write(true).open(path).unwrap();
    file.set_modified(SystemTime::now() - age).unwrap();
    path.to_owned()
}

fn blob_path(data: &Path, bytes: &[u8]) -> PathBuf {
    LocalDiskStore::open(data.join("blobs"))
        .unwrap()
        .path_of(&sha256_hex(bytes))
}

#[tokio::test]
async fn orphans_and_stale_temporary_files_go_and_everything_else_stays() {
    let t = start("sweep").await;
    let data = t.server.state.config.data_dir.clone();
    let job = t.submit(&spec(1, 1)).await;
    let m = t.microscope("m", "100x-oil").await;
    let lease = t.claim(&m).await.unwrap();
    assert_eq!(t.upload_site(&m, &lease, 0).await.status, 201);
    // The stored images age past the grace period: a row names them, so they stay.
    let kept: Vec<PathBuf> = site_images(&job, 0)
        .iter()
        .map(|b| {
            let path = blob_path(&data, b);
            let bytes = std::fs::read(&path).unwrap();
            plant(&path, &bytes, 2 * HOUR)
        })
        .collect();
    // A blob committed just before a crash (no row), old and recent.
    let orphan = jpeg_like("orphan", 5000);
    let orphan = plant(&blob_path(&data, &orphan), &orphan, 2 * HOUR);
    let recent = jpeg_like("recent", 5000);
    let recent = plant(&blob_path(&data, &recent), &recent, Duration::ZERO);
    // Temporary files a crash cut off, old and recent.
    let stale = [
        plant(
            &data.join("staging/cut-off.part"),
            b"half an upload",
            2 * HOUR,
        ),
        plant(
            &data.join("thumbs/ab/.x.tmp"),
            b"half a thumbnail",
            2 * HOUR,
        ),
        plant(
            &data.join("recordings/J-3-live.77-1.part"),
            b"half",
            2 * HOUR,
        ),
    ];
    let fresh = plant(
        &data.join("recordings/J-3-live.77-2.part"),
        b"being written",
        Duration::ZERO,
    );
    // A slide whose build a crash cut off goes whole; one being built and one finished stay.
    let half_slide = data.join("slides/J-v1-4-running.k1.part");
    plant(&half_slide.join("slide_files/0/0_0.jpg"), b"tile", 2 * HOUR);
    let dir_file = std::fs::File::open(&half_slide).unwrap();
    dir_file.set_modified(SystemTime::now() - 2 * HOUR).unwrap();
    let building = plant(
        &data.join("slides/J-v1-4-running.k2.part/slide_files/0/0_0.jpg"),
        b"tile",
        Duration::ZERO,
    );
    let built = plant(&data.join("slides/J-v1-4-done/slide.json"), b"{}", 2 * HOUR);
    // Not the sweep's: a finished recording and a cached thumbnail, however old.
    let finished = plant(&data.join("recordings/J-3-live.rrd"), b"rrd", 2 * HOUR);
    let thumb = plant(&data.join("thumbs/ab/ab12.jpg"), b"jpg", 2 * HOUR);

    let report = bloodscan_server::sweep::run(&t.server.state.sweeper(), HOUR)
        .await
        .unwrap();
    assert_eq!(report.orphan_blobs, 1, "{report:?}");
    assert_eq!(report.temporary_files, 4, "{report:?}");
    assert!(!half_slide.exists(), "the cut-off slide build stayed");
    assert!(!orphan.exists());
    for path in &stale {
        assert!(!path.exists(), "{} stayed", path.display());
    }
    for path in kept
        .iter()
        .chain([&recent, &fresh, &finished, &thumb, &building, &built])
    {
        assert!(path.exists(), "{} went", path.display());
    }
    // The stored site still reads back whole.
    let sha = sha256_hex(&site_images(&job, 0)[0]);
    let image = t
        .http
        .get(t.url(&format!("/blobs/{sha}")))
        .bearer_auth(&t.reviewer)
        .send()
        .await
        .unwrap();
    assert_eq!(image.status(), 200);
    // A second sweep finds nothing more.
    let again = bloodscan_server::sweep::run(&t.server.state.sweeper(), HOUR)
        .await
        .unwrap();
    assert!(again.is_empty(), "{again:?}");
}

#[tokio::test]
async fn the_server_sweeps_at_start_up() {
    // A store the server has started on once (planted into a store it never saw, the files
    // would be an empty database over images, which it refuses to start on).
    let first = start("sweep-start").await;
    let config = (*first.server.state.config).clone();
    first.server.stop().await.unwrap();
    let data = &config.data_dir;
    let orphan = jpeg_like("left by a crash", 5000);
    let planted = [
        plant(&blob_path(data, &orphan), &orphan, 2 * HOUR),
        plant(&data.join("thumbs/cd/.y.tmp"), b"half", 2 * HOUR),
    ];
    let server = bloodscan_server::start(config.clone()).await.unwrap();
    // The first sweep runs in the background as the server starts: wait for it, boundedly.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    while planted.iter().any(|p| p.exists()) {
        assert!(
            tokio::time::Instant::now() < deadline,
            "not swept: {planted:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The orphan waits in the trash; the temporary file is gone.
    let trashed = data.join("blobs/trash").join(sha256_hex(&orphan));
    assert!(
        trashed.exists(),
        "{} is not in the trash",
        trashed.display()
    );
    server.stop().await.unwrap();
}
