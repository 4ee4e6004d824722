//! A scan's whole-slide image: its focused stills registered, placed and blended
//! ([`stitch`]), cut into a Deep Zoom pyramid ([`pyramid`]), built on first request and kept under
//! `data_dir/slides/` keyed, like recordings, by the sites stored and the job's state. With
//! images in a bucket, a built slide is shared there too, so a replica copies it rather than
//! stitching it again.

pub mod pyramid;
pub mod stitch;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::http::ApiError;
use crate::state::AppState;
use stitch::Field;

/// Where a field went in the slide and how its focus went, for the viewer's outlines.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlacedField {
    /// Site in scan order.
    pub site_index: u32,
    /// Left edge, slide pixels.
    pub x_px: f64,
    /// Top edge, slide pixels.
    pub y_px: f64,
    /// Width, pixels.
    pub width_px: usize,
    /// Height, pixels.
    pub height_px: usize,
    /// `ok`, `warned` or `bad`, as the review page colours sites.
    pub class: String,
    /// The focus outcome in words.
    pub outcome: String,
    /// How many registered pairs this field is in (0: placed by the stage alone).
    pub pairs: usize,
}

/// What a built slide is: its size and fields, as `slide.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SlideInfo {
    /// Width, pixels.
    pub width_px: usize,
    /// Height, pixels.
    pub height_px: usize,
    /// Every field placed.
    pub fields: Vec<PlacedField>,
    /// Neighbouring pairs registered.
    pub pairs_registered: usize,
    /// Tiles written, every level.
    pub tiles: usize,
    /// Time to stitch and tile, s.
    pub build_s: f64,
}

/// A built slide's directory: `slide.dzi`, `slide.json`, `slide_files/{level}/{col}_{row}.jpg`.
#[derive(Debug, Clone)]
pub struct Built {
    /// The directory.
    pub dir: PathBuf,
}

/// Stitches `fields` and writes the pyramid into `dir` (which must exist): the whole job a
/// scan's slide is, without the server around it (the benchmark calls it too).
pub fn build_into(
    dir: &Path,
    fields: &[Field],
    sites: &[(u32, &bloodscan_protocol::StackDiagnostics)],
) -> Result<SlideInfo, String> {
    let started = std::time::Instant::now();
    let registered = stitch::register_all(fields);
    let (corners, pairs) = stitch::place_robust(fields, &registered);
    let (image, at) = pyramid::compose(fields, &corners);
    let (width, height) = (image.width, image.height);
    let tiles_dir = dir.join("slide_files");
    let tiles = pyramid::write_tiles(image, &|level, col, row, jpeg| {
        let level_dir = tiles_dir.join(level.to_string());
        std::fs::create_dir_all(&level_dir)?;
        std::fs::write(level_dir.join(format!("{col}_{row}.jpg")), jpeg)
    })
    .map_err(|e| e.to_string())?;
    let placed = fields
        .iter()
        .zip(&at)
        .zip(sites)
        .enumerate()
        .map(|(i, ((f, c), (site_index, d)))| PlacedField {
            site_index: *site_index,
            x_px: c[0],
            y_px: c[1],
            width_px: f.width,
            height_px: f.height,
            class: crate::quality::site_class(d).into(),
            outcome: format!("{:?}", d.outcome).to_lowercase(),
            pairs: pairs.iter().filter(|p| p.a == i || p.b == i).count(),
        })
        .collect();
    let info = SlideInfo {
        width_px: width,
        height_px: height,
        fields: placed,
        pairs_registered: pairs.len(),
        tiles,
        build_s: started.elapsed().as_secs_f64(),
    };
    std::fs::write(dir.join("slide.dzi"), pyramid::dzi_xml(width, height))
        .map_err(|e| e.to_string())?;
    let json = serde_json::to_vec(&info).map_err(|e| e.to_string())?;
    std::fs::write(dir.join("slide.json"), json).map_err(|e| e.to_string())?;
    Ok(info)
}

/// The directory of `job_id`'s slide, if one has been built (a newer build removes older ones).
pub fn built_dir(state: &AppState, job_id: &str) -> Option<PathBuf> {
    let root = state.config.data_dir.join("slides");
    let prefix = format!("{job_id}-v1-");
    std::fs::read_dir(&root)
        .ok()?
        .flatten()
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with(&prefix) && !name.ends_with(".part")
        })
        .map(|e| e.path())
        .find(|p| p.join("slide.json").exists())
}

/// A scan's slide, built now unless one of the same sites is kept.
pub async fn slide(state: &AppState, job_id: &str) -> Result<Built, ApiError> {
    let job = state.queue.job(job_id).await?;
    let sites = state.queue.site_records(job_id, None).await?;
    let key = crate::recordings::content_key(&job, "v1", sites.len());
    let root = state.config.data_dir.join("slides");
    let dir = root.join(&key);
    if dir.join("slide.json").exists() {
        return Ok(Built { dir });
    }
    let gate = state.recording_builds.gate(&format!("slide-{key}"));
    let _building = gate.lock().await;
    if dir.join("slide.json").exists() {
        return Ok(Built { dir });
    }
    // Another replica may have built it: its files are in the shared cache.
    if fetch_shared(state, &key, &root, &dir).await? {
        return Ok(Built { dir });
    }
    // The focused still of each site that kept one; its stage position in still pixels.
    let with_image: Vec<_> = sites
        .iter()
        .filter_map(|s| s.focused_image().map(|img| (s, img.sha256.clone())))
        .collect();
    if with_image.is_empty() {
        return Err(ApiError::NotFound(format!(
            "job {job_id} has no focused stills to stitch yet"
        )));
    }
    let mut fields = Vec::with_capacity(with_image.len());
    let positions: Vec<(i64, i64)> = sites.iter().map(|s| (s.x_steps, s.y_steps)).collect();
    let (tile_w_steps, tile_h_steps) =
        bloodscan_protocol::mosaic::tile_steps(&positions, job.spec.grid.overlap);
    for (s, sha) in &with_image {
        let jpeg = crate::recordings::read_blob(state, sha).await?;
        let limits = state.config.image_limits;
        let (w, h, rgb) =
            tokio::task::spawn_blocking(move || crate::jpeg::decode_rgb(&jpeg, limits))
                .await
                .map_err(|e| ApiError::Internal(e.to_string()))?
                .map_err(|e| ApiError::Internal(format!("decoding image {sha}: {e}")))?;
        let (spx, spy) = (tile_w_steps / w as f64, tile_h_steps / h as f64);
        fields.push(Field {
            width: w,
            height: h,
            rgb: Arc::new(rgb),
            predicted_px: [s.x_steps as f64 / spx, s.y_steps as f64 / spy],
        });
    }
    let meta: Vec<(u32, bloodscan_protocol::StackDiagnostics)> = with_image
        .iter()
        .map(|(s, _)| (s.site_index, s.diagnostics.clone()))
        .collect();
    let tmp = root.join(format!("{key}.{}.part", crate::auth::new_token("")));
    let (work_dir, final_dir) = (tmp.clone(), dir.clone());
    let built = tokio::task::spawn_blocking(move || {
        std::fs::create_dir_all(&work_dir).map_err(|e| e.to_string())?;
        let sites: Vec<(u32, &bloodscan_protocol::StackDiagnostics)> =
            meta.iter().map(|(k, d)| (*k, d)).collect();
        let info = build_into(&work_dir, &fields, &sites)?;
        // Whole or not at all: readers look for the finished directory only.
        std::fs::rename(&work_dir, &final_dir).map_err(|e| e.to_string())?;
        Ok::<_, String>(info)
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))?;
    match built {
        Ok(info) => {
            tracing::info!(
                job_id,
                fields = info.fields.len(),
                pairs = info.pairs_registered,
                tiles = info.tiles,
                build_s = info.build_s,
                "whole-slide image built"
            );
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(ApiError::Internal(format!("stitching job {job_id}: {e}")));
        }
    }
    share(state, &key, &dir).await;
    // Older versions of this job's slide are superseded.
    crate::recordings::remove_superseded(&root, job_id, &key);
    Ok(Built { dir })
}

/// Requests to the shared cache in flight at once while a slide's files move.
const CACHE_CONCURRENCY: usize = 16;

/// The files of a built slide, relative to its directory: `slide.dzi`, `slide.json` and every
/// `slide_files/{level}/{col}_{row}.jpg`.
fn files_of(dir: &Path) -> std::io::Result<Vec<String>> {
    let mut out = vec!["slide.dzi".to_owned(), "slide.json".to_owned()];
    let tiles = dir.join("slide_files");
    for level in std::fs::read_dir(&tiles)? {
        let level = level?;
        let name = level.file_name().to_string_lossy().into_owned();
        for tile in std::fs::read_dir(level.path())? {
            let tile = tile?.file_name().to_string_lossy().into_owned();
            out.push(format!("slide_files/{name}/{tile}"));
        }
    }
    Ok(out)
}

/// True for a name a slide's manifest may list: nothing that could leave its directory.
fn is_slide_file(name: &str) -> bool {
    let digits = |s: &str| !s.is_empty() && s.len() <= 9 && s.bytes().all(|b| b.is_ascii_digit());
    match name {
        "slide.dzi" | "slide.json" => true,
        _ => name
            .strip_prefix("slide_files/")
            .and_then(|rest| rest.split_once('/'))
            .and_then(|(level, tile)| Some((level, tile.strip_suffix(".jpg")?.split_once('_')?)))
            .is_some_and(|(level, (col, row))| digits(level) && digits(col) && digits(row)),
    }
}

/// Puts the slide just built in `dir` into the replicas' shared cache: every file under
/// `slides/{key}/`, then `manifest.json` naming them, last, so a replica that finds the manifest
/// finds every file. Not fatal: a replica that misses it builds its own.
async fn share(state: &AppState, key: &str, dir: &Path) {
    use futures_util::StreamExt;
    let Some(cache) = &state.shared_cache else {
        return;
    };
    let listing = dir.to_owned();
    let files = match tokio::task::spawn_blocking(move || files_of(&listing)).await {
        Ok(Ok(files)) => files,
        Ok(Err(e)) => return tracing::warn!(error = %e, key, "listing a slide to share"),
        Err(e) => return tracing::warn!(error = %e, key, "listing a slide to share"),
    };
    // Owned futures, collected first: a stream of borrowing closures is not `Send` for every
    // lifetime, which axum's handlers need.
    let puts: Vec<_> = files
        .iter()
        .map(|name| {
            let (cache, path) = (cache.clone(), dir.join(name));
            let object = format!("slides/{key}/{name}");
            async move {
                let bytes = tokio::fs::read(path).await?;
                cache.put(&object, bytes).await
            }
        })
        .collect();
    let mut puts = futures_util::stream::iter(puts).buffer_unordered(CACHE_CONCURRENCY);
    let mut failed = None;
    while let Some(r) = puts.next().await {
        if let Err(e) = r {
            failed = Some(e);
            break;
        }
    }
    drop(puts);
    let shared = match failed {
        Some(e) => Err(e),
        None => match serde_json::to_vec(&files) {
            Ok(manifest) => {
                cache
                    .put(&format!("slides/{key}/manifest.json"), manifest)
                    .await
            }
            Err(e) => Err(std::io::Error::other(e)),
        },
    };
    match shared {
        Ok(()) => tracing::info!(key, files = files.len(), "whole-slide image shared"),
        Err(e) => tracing::warn!(error = %e, key, "sharing a whole-slide image"),
    }
}

/// Copies slide `key` from the replicas' shared cache into `dir` (through a `.part` directory
/// renamed whole); false when no replica has shared it, there is no shared cache, or the cache
/// fails (the caller then builds it here).
async fn fetch_shared(
    state: &AppState,
    key: &str,
    root: &Path,
    dir: &Path,
) -> Result<bool, ApiError> {
    use futures_util::StreamExt;
    let Some(cache) = &state.shared_cache else {
        return Ok(false);
    };
    let Some(manifest) = cache.lookup(&format!("slides/{key}/manifest.json")).await else {
        return Ok(false);
    };
    let files: Vec<String> = match serde_json::from_slice(&manifest) {
        Ok(files) => files,
        Err(e) => {
            tracing::warn!(error = %e, key, "a shared slide's manifest is unreadable; building it here");
            return Ok(false);
        }
    };
    if let Some(bad) = files.iter().find(|f| !is_slide_file(f)) {
        tracing::warn!(key, file = %bad, "a shared slide names a file outside it; building it here");
        return Ok(false);
    }
    let tmp = root.join(format!("{key}.{}.part", crate::auth::new_token("")));
    let copies: Vec<_> = files
        .iter()
        .map(|name| {
            let (cache, path) = (cache.clone(), tmp.join(name));
            let (object, name) = (format!("slides/{key}/{name}"), name.clone());
            async move {
                let bytes = cache
                    .get(&object)
                    .await?
                    .ok_or_else(|| std::io::Error::other(format!("{name} is missing")))?;
                if let Some(parent) = path.parent() {
                    tokio::fs::create_dir_all(parent).await?;
                }
                tokio::fs::write(path, bytes).await
            }
        })
        .collect();
    let copied: std::io::Result<()> = async {
        let mut copies = futures_util::stream::iter(copies).buffer_unordered(CACHE_CONCURRENCY);
        while let Some(r) = copies.next().await {
            r?;
        }
        drop(copies);
        tokio::fs::rename(&tmp, dir).await
    }
    .await;
    match copied {
        Ok(()) => {
            tracing::info!(
                key,
                files = files.len(),
                "whole-slide image from the shared cache"
            );
            Ok(true)
        }
        Err(e) => {
            let _ = tokio::fs::remove_dir_all(&tmp).await;
            tracing::warn!(error = %e, key, "copying a shared slide; building it here");
            Ok(false)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::is_slide_file;

    #[test]
    fn a_manifest_names_only_files_inside_the_slide() {
        for ok in ["slide.dzi", "slide.json", "slide_files/12/3_4.jpg"] {
            assert!(is_slide_file(ok), "{ok}");
        }
        for bad in [
            "../x",
            "slide_files/../../etc/passwd",
            "slide_files/1/../../x.jpg",
            "slide_files/1/a_b.jpg",
            "slide_files/1/2_3.png",
            "/slide.json",
            "slide_files/1/2_3.jpg/x",
        ] {
            assert!(!is_slide_file(bad), "{bad}");
        }
    }
}
