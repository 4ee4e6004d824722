//! A scan handed out as the folder OpenFlexure writes, zipped: every kept still as
//! `x_y_z.jpeg` (its OpenFlexure metadata in the EXIF UserComment, as the agent uploaded it)
//! and `scan.json` with each site's focus diagnostics, which `openflexure-stitch` reads once
//! unzipped. Streamed: one image in memory at a time, whatever the size of the scan.

use std::collections::HashSet;
use std::sync::Arc;

use async_zip::base::write::ZipFileWriter;
use async_zip::{Compression, ZipEntryBuilder};
use bloodscan_protocol::api::{ImageRef, JobView};
use futures_util::StreamExt;
use tokio::io::{AsyncWrite, DuplexStream};

use crate::jobs::BlobStore;
use crate::jobs::SiteRecord;

/// Bytes buffered between the writer and the response: a few network packets' worth, so a
/// slow download holds back reading the next image instead of piling them up.
const PIPE_BYTES: usize = 256 * 1024;

/// The folder every entry sits in, so unzipping makes one folder per scan.
pub fn folder_name(job_id: &str) -> String {
    format!("bloodscan-{job_id}")
}

/// The names of a site's stills, OpenFlexure's `x_y_z.jpeg`; a name already taken (a retake at
/// one height, or another site at the same stage position) gets the record index after, then
/// the site's index, which the stitcher's name pattern still reads as x, y. No two entries share
/// a name, so unzipping overwrites nothing.
fn image_names(
    site_index: u32,
    (x_steps, y_steps): (i64, i64),
    images: &[ImageRef],
    taken: &mut HashSet<String>,
) -> Vec<String> {
    images
        .iter()
        .map(|img| {
            let base = format!("{x_steps}_{y_steps}_{}", img.z_steps);
            let record = img.record_index.0;
            let name = [
                format!("{base}.jpeg"),
                format!("{base}_{record}.jpeg"),
                format!("{base}_{record}_{site_index}.jpeg"),
            ]
            .into_iter()
            .chain((1..).map(|n| format!("{base}_{record}_{site_index}_{n}.jpeg")))
            .find(|name| !taken.contains(name))
            .unwrap_or_default();
            taken.insert(name.clone());
            name
        })
        .collect()
}

/// An entry readable by everyone who unzips it (0644), dated `at_ms` (UTC).
fn entry(name: String, compression: Compression, at_ms: i64) -> ZipEntryBuilder {
    use chrono::{Datelike, Timelike};
    let mut builder = ZipEntryBuilder::new(name.into(), compression).unix_permissions(0o644);
    if let Some(at) = chrono::DateTime::from_timestamp_millis(at_ms) {
        builder = builder.last_modification_date(
            async_zip::ZipDateTimeBuilder::new()
                .year(at.year())
                .month(at.month())
                .day(at.day())
                .hour(at.hour())
                .minute(at.minute())
                .second(at.second())
                .build(),
        );
    }
    builder
}

/// `scan.json`: the job's plan and every stored site's diagnostics, as `sim scan` writes it.
fn scan_json(job: &JobView, sites: &[SiteRecord]) -> Result<Vec<u8>, serde_json::Error> {
    let records: Vec<serde_json::Value> = sites
        .iter()
        .map(|s| {
            serde_json::json!({
                "site": s.site_index,
                "position": { "x_steps": s.x_steps, "y_steps": s.y_steps },
                "attempt": s.attempt,
                "diagnostics": s.diagnostics,
            })
        })
        .collect();
    let doc = serde_json::json!({
        "job_id": job.id,
        "sample_id": job.spec.sample_id,
        "state": job.state,
        "plan": {
            "nx": job.spec.grid.columns,
            "ny": job.spec.grid.rows,
            "overlap": job.spec.grid.overlap,
            "method": job.spec.method,
            "save": job.spec.save_policy.to_string(),
        },
        "sites": records,
    });
    let mut bytes = serde_json::to_vec_pretty(&doc)?;
    bytes.push(b'\n');
    Ok(bytes)
}

/// Writes the archive of `job` to `out`: the stills in site order, then `scan.json`.
async fn write<W: AsyncWrite + Unpin>(
    out: W,
    blobs: &dyn BlobStore,
    job: &JobView,
    sites: &[SiteRecord],
) -> std::io::Result<()> {
    let folder = folder_name(&job.id);
    let mut zip = ZipFileWriter::with_tokio(out);
    let mut taken = HashSet::new();
    let zip_error = |e: async_zip::error::ZipError| std::io::Error::other(e.to_string());
    for site in sites {
        for (img, name) in site.images.iter().zip(image_names(
            site.site_index,
            (site.x_steps, site.y_steps),
            &site.images,
            &mut taken,
        )) {
            let jpeg = blobs.read(&img.sha256).await.map_err(|e| {
                std::io::Error::new(
                    e.kind(),
                    format!("image {} of site {}: {e}", img.sha256, site.site_index),
                )
            })?;
            // JPEGs do not compress further: stored, so the archive is written as fast as read.
            let entry = entry(
                format!("{folder}/{name}"),
                Compression::Stored,
                site.stored_ms,
            );
            zip.write_entry_whole(entry, &jpeg)
                .await
                .map_err(zip_error)?;
        }
    }
    let json = scan_json(job, sites).map_err(std::io::Error::other)?;
    let written_ms = sites
        .iter()
        .map(|s| s.stored_ms)
        .max()
        .unwrap_or(job.created_ms);
    let entry = entry(
        format!("{folder}/scan.json"),
        Compression::Deflate,
        written_ms,
    );
    zip.write_entry_whole(entry, &json)
        .await
        .map_err(zip_error)?;
    let mut out = zip.close().await.map_err(zip_error)?.into_inner();
    tokio::io::AsyncWriteExt::shutdown(&mut out).await
}

/// The archive as a byte stream, written while it is read; a failure part-way (a blob gone
/// missing, the store unreachable) ends the stream with an error, so the download fails rather
/// than leaving a truncated archive that looks whole.
pub fn stream(
    blobs: Arc<dyn BlobStore>,
    job: JobView,
    sites: Vec<SiteRecord>,
) -> impl futures_util::Stream<Item = std::io::Result<bytes::Bytes>> + Send + 'static {
    let (writer, reader): (DuplexStream, DuplexStream) = tokio::io::duplex(PIPE_BYTES);
    let (done_tx, done_rx) = tokio::sync::oneshot::channel();
    tokio::spawn(async move {
        let result = write(writer, blobs.as_ref(), &job, &sites).await;
        if let Err(e) = &result {
            tracing::warn!(job_id = %job.id, error = %e, "scan archive stopped part-way");
        }
        // Nobody listening means the download was abandoned; nothing to tell.
        let _ = done_tx.send(result);
    });
    let tail = futures_util::stream::once(async move {
        match done_rx.await {
            Ok(Ok(())) => None,
            Ok(Err(e)) => Some(Err(e)),
            Err(_) => Some(Err(std::io::Error::other("the archive writer stopped"))),
        }
    })
    .filter_map(std::future::ready);
    tokio_util::io::ReaderStream::new(reader).chain(tail)
}

#[cfg(test)]
mod tests {
    use super::*;
    use bloodscan_protocol::RecordIx;

    fn images(list: &[(i64, u32)]) -> Vec<ImageRef> {
        list.iter()
            .map(|&(z_steps, record_index)| ImageRef {
                sha256: "00".repeat(32),
                record_index: RecordIx(record_index),
                z_steps,
            })
            .collect()
    }

    #[test]
    fn names_are_openflexures_and_a_retake_at_one_height_gets_its_record() {
        let mut taken = HashSet::new();
        let names = image_names(
            4,
            (-120, 45),
            &images(&[(10, 0), (20, 1), (20, 3)]),
            &mut taken,
        );
        assert_eq!(
            names,
            ["-120_45_10.jpeg", "-120_45_20.jpeg", "-120_45_20_3.jpeg"]
        );
    }

    #[test]
    fn sites_at_one_stage_position_never_share_a_name() {
        // The finding: three sites stored at (0, 0), each one still at z 0, record 0.
        let mut taken = HashSet::new();
        let names: Vec<String> = (0..4)
            .flat_map(|site| image_names(site, (0, 0), &images(&[(0, 0)]), &mut taken))
            .collect();
        assert_eq!(
            names,
            [
                "0_0_0.jpeg",
                "0_0_0_0.jpeg",
                "0_0_0_0_2.jpeg",
                "0_0_0_0_3.jpeg"
            ]
        );
        // Even a name already used by another pattern moves on.
        let mut taken: HashSet<String> = ["0_0_0_0_1.jpeg".to_owned()].into();
        taken.insert("0_0_0.jpeg".into());
        taken.insert("0_0_0_0.jpeg".into());
        assert_eq!(
            image_names(1, (0, 0), &images(&[(0, 0)]), &mut taken),
            ["0_0_0_0_1_1.jpeg"]
        );
    }
}
