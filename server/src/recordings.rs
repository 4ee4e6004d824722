//! Rerun recordings on demand: a scan's (from its stored sites, with thumbnails for images) and
//! the fleet's focus quality, written by `bloodscan-recording` and cached under
//! `data_dir/recordings/` keyed by what they were made from. Each version is built once (a
//! second request waits for the first), and a recording is handed out as a file already open,
//! so a newer version replacing it cannot pull it from under a download.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use futures_util::{StreamExt, TryStreamExt};

use bloodscan_protocol::api::JobState;
use bloodscan_recording::{FleetPoint, ScanInput, SiteInput, StackImageInput};

use crate::http::ApiError;
use crate::quality::quality;
use crate::state::AppState;
use crate::thumbnails;

fn dir(state: &AppState) -> Result<PathBuf, ApiError> {
    let dir = state.config.data_dir.join("recordings");
    std::fs::create_dir_all(&dir)
        .map_err(|e| ApiError::Internal(format!("creating {}: {e}", dir.display())))?;
    Ok(dir)
}

/// A recording made, open for reading (a newer version may replace the name meanwhile).
#[derive(Debug)]
pub struct Recording {
    /// The file, open.
    pub file: tokio::fs::File,
    /// Where it was when opened.
    pub path: PathBuf,
}

/// The recording at `path`, open, if it has been made.
async fn open_made(path: &Path) -> Result<Option<Recording>, ApiError> {
    match tokio::fs::File::open(path).await {
        Ok(file) => Ok(Some(Recording {
            file,
            path: path.to_owned(),
        })),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(ApiError::Internal(format!(
            "opening {}: {e}",
            path.display()
        ))),
    }
}

/// A scan's recording, open: made now unless one of the same sites is cached.
pub async fn scan(state: &AppState, job_id: &str) -> Result<Recording, ApiError> {
    let job = state.queue.job(job_id).await?;
    let sites = state.queue.site_records(job_id, None).await?;
    // Stacks are immutable once stored, so the count of stored sites and the final state name
    // a recording's content.
    let key = format!(
        "{job_id}-{}-{}.rrd",
        sites.len(),
        if job.state.is_final() {
            job.state.as_str()
        } else {
            "live"
        }
    );
    let dir = dir(state)?;
    let path = dir.join(&key);
    if let Some(file) = open_made(&path).await? {
        return Ok(file);
    }
    let gate = state.recording_builds.gate(&key);
    let _building = gate.lock().await;
    // Whoever held the gate before may have made it, here or on another replica.
    if let Some(file) = open_made(&path).await? {
        return Ok(file);
    }
    if let Some(file) = fetch_shared(state, &key, &path).await? {
        return Ok(file);
    }
    let mut input = ScanInput {
        job_id: job.id.clone(),
        sample_id: job.spec.sample_id.clone(),
        overlap: job.spec.grid.overlap,
        tile_px: (208, 156),
        sites: Vec::with_capacity(sites.len()),
    };
    // Thumbnails of every kept image, a few at a time so all cores decode (once; then cached).
    let mut wanted: Vec<String> = sites
        .iter()
        .flat_map(|s| s.images.iter().map(|i| i.sha256.clone()))
        .collect();
    wanted.sort_unstable();
    wanted.dedup();
    let made: Vec<Vec<u8>> = futures_util::stream::iter(wanted.clone().into_iter().map(|sha| {
        let state = state.clone();
        async move {
            thumbnails::cached(&state, &sha)
                .await
                .map_err(|e| ApiError::Internal(format!("thumbnail of {sha}: {e}")))
        }
    }))
    .buffered(4)
    .try_collect()
    .await?;
    let thumb: HashMap<String, Vec<u8>> = wanted.into_iter().zip(made).collect();
    let get = |sha: &str| {
        thumb
            .get(sha)
            .cloned()
            .ok_or_else(|| ApiError::Internal(format!("no thumbnail of {sha}")))
    };
    for s in &sites {
        let focused = match s.focused_image() {
            Some(img) => Some(get(&img.sha256)?),
            None => None,
        };
        let mut stack = Vec::with_capacity(s.images.len());
        for img in &s.images {
            stack.push(StackImageInput {
                record_index: img.record_index,
                z_steps: img.z_steps,
                jpeg: get(&img.sha256)?,
            });
        }
        input.sites.push(SiteInput {
            site_index: s.site_index,
            x_steps: s.x_steps,
            y_steps: s.y_steps,
            diagnostics: s.diagnostics.clone(),
            focused_jpeg: focused,
            stack,
        });
    }
    // Thumbnails are 4:3 like the stills; take the real size from the first one.
    if let Some(size) = input
        .sites
        .iter()
        .find_map(|s| s.focused_jpeg.as_deref())
        .and_then(jpeg_size)
    {
        input.tile_px = size;
    }
    let target = path.clone();
    tokio::task::spawn_blocking(move || bloodscan_recording::write_scan(&target, &input))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(|e| ApiError::Internal(format!("writing the recording of {job_id}: {e}")))?;
    let file = open_made(&path)
        .await?
        .ok_or_else(|| ApiError::Internal(format!("the recording {} vanished", path.display())))?;
    share(state, &key, &path).await;
    // Older finished recordings of this job are superseded (downloads of them hold them open);
    // other builds' temporary files are theirs to rename.
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let stem = name.strip_suffix(".rrd");
            if stem.is_some_and(|stem| stem.starts_with(&format!("{job_id}-"))) && name != key {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
    Ok(file)
}

/// The recording `key` from the replicas' shared cache, copied into this one's and open; None
/// when no replica has made it (or there is no shared cache).
async fn fetch_shared(
    state: &AppState,
    key: &str,
    path: &Path,
) -> Result<Option<Recording>, ApiError> {
    let Some(cache) = &state.shared_cache else {
        return Ok(None);
    };
    let bytes = match cache.get(&format!("recordings/{key}")).await {
        Ok(Some(bytes)) => bytes,
        Ok(None) => return Ok(None),
        Err(e) => {
            tracing::warn!(error = %e, key, "reading a shared recording; making it here");
            return Ok(None);
        }
    };
    // Temporary file then rename: a reader opens the whole file or none.
    let tmp = path.with_extension(format!("{}.tmp", crate::auth::new_token("")));
    let written = match tokio::fs::write(&tmp, &bytes).await {
        Ok(()) => tokio::fs::rename(&tmp, path).await,
        Err(e) => Err(e),
    };
    if let Err(e) = written {
        let _ = tokio::fs::remove_file(&tmp).await;
        return Err(ApiError::Internal(format!(
            "writing {}: {e}",
            path.display()
        )));
    }
    open_made(path).await
}

/// Puts the recording just made at `path` in the replicas' shared cache, if there is one.
async fn share(state: &AppState, key: &str, path: &Path) {
    let Some(cache) = &state.shared_cache else {
        return;
    };
    let shared = match tokio::fs::read(path).await {
        Ok(bytes) => cache.put(&format!("recordings/{key}"), bytes).await,
        Err(e) => Err(e),
    };
    // Not fatal: another replica asked for it makes its own.
    if let Err(e) = shared {
        tracing::warn!(error = %e, key, "sharing a recording");
    }
}

/// Width and height of a JPEG, from its header.
fn jpeg_size(jpeg: &[u8]) -> Option<(u32, u32)> {
    let mut decoder =
        zune_jpeg::JpegDecoder::new(zune_jpeg::zune_core::bytestream::ZCursor::new(jpeg));
    decoder.decode_headers().ok()?;
    let (w, h) = decoder.dimensions()?;
    Some((u32::try_from(w).ok()?, u32::try_from(h).ok()?))
}

/// The fleet's focus-quality recording, made now, open.
pub async fn fleet(state: &AppState) -> Result<Recording, ApiError> {
    let series: Vec<(String, Vec<FleetPoint>)> = quality(state)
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
    let running = state.queue.jobs(Some(JobState::Running), 1).await?;
    let path = dir(state)?.join(if running.is_empty() {
        "fleet.rrd"
    } else {
        "fleet-live.rrd"
    });
    let gate = state.recording_builds.gate(&path.to_string_lossy());
    let _building = gate.lock().await;
    let target = path.clone();
    tokio::task::spawn_blocking(move || bloodscan_recording::write_fleet(&target, &series))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(|e| ApiError::Internal(format!("writing the fleet recording: {e}")))?;
    open_made(&path)
        .await?
        .ok_or_else(|| ApiError::Internal(format!("the recording {} vanished", path.display())))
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
