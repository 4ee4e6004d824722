//! Rerun recordings on demand: a scan's (from its stored sites, with the stills as uploaded) and
//! the fleet's focus quality, written by `bloodscan-recording` and cached under
//! `data_dir/recordings/` keyed by what they were made from. Each version is built once (a
//! second request waits for the first), and a recording is handed out as a file already open,
//! so a newer version replacing it cannot pull it from under a download.

use std::path::{Path, PathBuf};

use bloodscan_protocol::api::{JobState, JobView};
use bloodscan_recording::{FleetPoint, ScanHeader, ScanWriter, SiteInput, StackImageInput};

use super::{Review, ReviewError};
use crate::jobs::{Access, Scope};

/// What a scan's derived file (recording, slide) is made from, as a name:
/// `{job}-{version}-{sites stored}-{final state or live}`. Stacks are immutable once stored, so
/// the count of stored sites and the final state name the content.
pub fn content_key(job: &JobView, version: &str, sites: usize) -> String {
    format!(
        "{}-{version}-{sites}-{}",
        job.id,
        if job.state.is_final() {
            job.state.as_str()
        } else {
            "live"
        }
    )
}

fn dir(review: &Review) -> Result<PathBuf, ReviewError> {
    let dir = review.cache_dir.join("recordings");
    std::fs::create_dir_all(&dir)
        .map_err(|e| ReviewError::Internal(format!("creating {}: {e}", dir.display())))?;
    Ok(dir)
}

/// Memory a recording's writer holds besides the stills, bytes (the SDK's batches).
const RECORDING_OVERHEAD_BYTES: u64 = 64 * 1024 * 1024;

/// A recording made, open for reading (a newer version may replace the name meanwhile).
#[derive(Debug)]
pub struct Recording {
    /// The file, open.
    pub file: tokio::fs::File,
    /// Where it was when opened.
    pub path: PathBuf,
}

/// The recording at `path`, open, if it has been made.
async fn open_made(path: &Path) -> Result<Option<Recording>, ReviewError> {
    match tokio::fs::File::open(path).await {
        Ok(file) => Ok(Some(Recording {
            file,
            path: path.to_owned(),
        })),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(ReviewError::Internal(format!(
            "opening {}: {e}",
            path.display()
        ))),
    }
}

/// A scan's recording, open: made now unless one of the same sites is cached.
pub async fn scan(review: &Review, who: &Access, job_id: &str) -> Result<Recording, ReviewError> {
    let job = review.queue.job(who, job_id).await?;
    let sites = review.queue.site_records(who, job_id, None).await?;
    // `v2`: full-resolution stills (older files held thumbnails).
    let key = format!("{}.rrd", content_key(&job, "v2", sites.len()));
    let dir = dir(review)?;
    let path = dir.join(&key);
    if let Some(file) = open_made(&path).await? {
        return Ok(file);
    }
    let gate = review.builds.gate(&key);
    let _building = gate.lock().await;
    // Whoever held the gate before may have made it, here or on another replica.
    if let Some(file) = open_made(&path).await? {
        return Ok(file);
    }
    if let Some(file) = fetch_shared(review, &key, &path).await? {
        return Ok(file);
    }
    // The stills themselves, as uploaded: read site by site, so memory holds one site's.
    // The first still sizes the mosaic before any site is written, and is then written itself.
    let mut first_still = match sites.iter().flat_map(|s| s.images.first()).next() {
        Some(img) => Some((img.sha256.clone(), review.read_blob(&img.sha256).await?)),
        None => None,
    };
    // Written site by site: one site's stills (as JPEGs, twice: read and encoded) at a time,
    // and the SDK's buffers.
    let still_bytes = first_still
        .as_ref()
        .map_or(0, |(_, jpeg)| jpeg.len() as u64);
    let most_images = sites.iter().map(|s| s.images.len()).max().unwrap_or(0) as u64;
    let _admitted = review
        .derived
        .admit(
            "recordings",
            2 * still_bytes * most_images + RECORDING_OVERHEAD_BYTES,
        )
        .await?;
    let header = ScanHeader {
        job_id: job.id.clone(),
        sample_id: job.spec.sample_id.clone(),
        overlap: job.spec.grid.overlap,
        image_px: first_still
            .as_ref()
            .and_then(|(_, jpeg)| jpeg_size(jpeg))
            .unwrap_or((832, 624)),
        sites: sites
            .iter()
            .map(|s| (s.site_index, s.x_steps, s.y_steps))
            .collect(),
    };
    let target = path.clone();
    let mut writer = blocking(move || ScanWriter::create(&target, &header)).await?;
    for s in &sites {
        let mut stack = Vec::with_capacity(s.images.len());
        for img in &s.images {
            let jpeg = match first_still.take_if(|(sha, _)| *sha == img.sha256) {
                Some((_, jpeg)) => jpeg,
                None => review.read_blob(&img.sha256).await?,
            };
            stack.push(StackImageInput {
                record_index: img.record_index,
                z_steps: img.z_steps,
                jpeg,
            });
        }
        let focused_jpeg = s.focused_image().and_then(|f| {
            stack
                .iter()
                .find(|i| i.record_index == f.record_index)
                .map(|i| i.jpeg.clone())
        });
        let site = SiteInput {
            site_index: s.site_index,
            x_steps: s.x_steps,
            y_steps: s.y_steps,
            diagnostics: s.diagnostics.clone(),
            focused_jpeg,
            stack,
        };
        writer = blocking(move || writer.site(&site).map(|()| writer)).await?;
    }
    blocking(move || writer.finish()).await?;
    let file = open_made(&path).await?.ok_or_else(|| {
        ReviewError::Internal(format!("the recording {} vanished", path.display()))
    })?;
    share(review, &key, &path).await;
    // Older recordings of this job are superseded (downloads of them hold them open).
    remove_superseded(&dir, job_id, &key);
    Ok(file)
}

/// Removes job `job_id`'s older derived files or directories under `root` (recordings,
/// slides: named `{job_id}-…`), all but `keep`; builds under way (`.part`) are their builders'
/// to rename.
pub(crate) fn remove_superseded(root: &Path, job_id: &str, keep: &str) {
    let Ok(entries) = std::fs::read_dir(root) else {
        return;
    };
    let prefix = format!("{job_id}-");
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with(&prefix) && name != keep && !name.ends_with(".part") {
            let path = entry.path();
            let _ = if path.is_dir() {
                std::fs::remove_dir_all(path)
            } else {
                std::fs::remove_file(path)
            };
        }
    }
}

/// The recording `key` from the replicas' shared cache, copied into this one's and open; None
/// when no replica has made it (or there is no shared cache).
async fn fetch_shared(
    review: &Review,
    key: &str,
    path: &Path,
) -> Result<Option<Recording>, ReviewError> {
    let Some(cache) = &review.shared else {
        return Ok(None);
    };
    // Temporary file then rename: a reader opens the whole file or none. `.part`, as the
    // recording writer's own, so a copy a crash cut off is swept like one. Streamed, so a
    // large recording never sits in memory.
    let tmp = path.with_extension(format!("{}.part", Review::temp_suffix()));
    match cache.get_to_file(&format!("recordings/{key}"), &tmp).await {
        Ok(true) => {}
        Ok(false) => return Ok(None),
        Err(e) => {
            // The cache only saves work: a miss is made here.
            let _ = tokio::fs::remove_file(&tmp).await;
            tracing::warn!(error = %e, key, "reading a shared recording; making it here");
            return Ok(None);
        }
    }
    if let Err(e) = tokio::fs::rename(&tmp, path).await {
        let _ = tokio::fs::remove_file(&tmp).await;
        return Err(ReviewError::Internal(format!(
            "writing {}: {e}",
            path.display()
        )));
    }
    open_made(path).await
}

/// Puts the recording just made at `path` in the replicas' shared cache, if there is one.
async fn share(review: &Review, key: &str, path: &Path) {
    let Some(cache) = &review.shared else {
        return;
    };
    let shared = cache.put_file(&format!("recordings/{key}"), path).await;
    // Not fatal: another replica asked for it makes its own.
    if let Err(e) = shared {
        tracing::warn!(error = %e, key, "sharing a recording");
    }
}

/// Runs recording work off the async threads.
async fn blocking<T: Send + 'static>(
    work: impl FnOnce() -> Result<T, bloodscan_recording::RecordingError> + Send + 'static,
) -> Result<T, ReviewError> {
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| ReviewError::Internal(e.to_string()))?
        .map_err(|e| ReviewError::Internal(format!("writing a recording: {e}")))
}

/// Width and height of a JPEG, from its header.
fn jpeg_size(jpeg: &[u8]) -> Option<(u32, u32)> {
    let (w, h) = crate::jpeg::dimensions(jpeg).ok()?;
    Some((u32::try_from(w).ok()?, u32::try_from(h).ok()?))
}

/// The fleet's focus-quality recording, made now, open.
pub async fn fleet(review: &Review, scope: Scope) -> Result<Recording, ReviewError> {
    let series: Vec<(String, Vec<FleetPoint>)> = super::quality::quality(review, scope)
        .await?
        .into_iter()
        .map(|(name, jobs)| {
            let points = jobs
                .iter()
                .map(|j| FleetPoint {
                    started_ms: j.at_ms,
                    fraction_centred: j.centred,
                    restarts_per_site: j.restarts_per_site,
                    lag_um: j.lag_um,
                    drift_um_per_min: j.drift_um_per_min,
                })
                .collect();
            (name, points)
        })
        .collect();
    let running = review
        .queue
        .jobs_in(
            Scope::ALL,
            crate::jobs::JobFilter {
                state: Some(JobState::Running),
                ..Default::default()
            },
            1,
        )
        .await?;
    // One file per scope: a clinic's recording never holds another's microscopes.
    let name = match (scope.all, running.is_empty()) {
        (true, true) => "fleet.rrd".to_owned(),
        (true, false) => "fleet-live.rrd".to_owned(),
        (false, true) => format!("fleet-user{}.rrd", scope.user_id),
        (false, false) => format!("fleet-user{}-live.rrd", scope.user_id),
    };
    let path = dir(review)?.join(name);
    let gate = review.builds.gate(&path.to_string_lossy());
    let _building = gate.lock().await;
    let target = path.clone();
    tokio::task::spawn_blocking(move || bloodscan_recording::write_fleet(&target, &series))
        .await
        .map_err(|e| ReviewError::Internal(e.to_string()))?
        .map_err(|e| ReviewError::Internal(format!("writing the fleet recording: {e}")))?;
    open_made(&path)
        .await?
        .ok_or_else(|| ReviewError::Internal(format!("the recording {} vanished", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_a_jpegs_size_from_its_header() {
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, 80)
            .encode(&[128u8; 40 * 30 * 3], 40, 30, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        assert_eq!(jpeg_size(&out), Some((40, 30)));
        assert_eq!(jpeg_size(b"\xFF\xD8 not a jpeg"), None);
    }
}
