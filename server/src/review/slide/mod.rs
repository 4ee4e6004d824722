//! A scan's whole-slide image: its focused stills registered, placed and blended
//! ([`stitch`]), cut into a Deep Zoom pyramid ([`pyramid`]), built on first request and kept under
//! `data_dir/slides/` keyed, like recordings, by the sites stored and the job's state. With
//! images in a bucket, a built slide is shared there too, so a replica copies it rather than
//! stitching it again.

pub mod ome_tiff;
pub mod pyramid;
pub mod stitch;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::{Review, ReviewError};
use crate::jobs::Access;
use crate::jobs::grid::Placed;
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
    /// Its stored stage position was far from its grid place: drawn where the grid puts it.
    #[serde(default)]
    pub out_of_place: bool,
    /// The rescan this field's newest version came from (none: the scan's own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub job: Option<String>,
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
    /// A slide pixel at the sample, µm (the stills' pixel size at the scale the slide was
    /// built), when the microscope said.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_size_um: Option<f64>,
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
    let (mut corners, pairs) = stitch::place_robust(fields, &registered);
    // No placement leaves a field more than its own size from its grid place, so the canvas is
    // bounded by the grid whatever was registered.
    for (c, f) in corners.iter_mut().zip(fields) {
        c[0] = c[0].clamp(
            f.predicted_px[0] - f.width as f64,
            f.predicted_px[0] + f.width as f64,
        );
        c[1] = c[1].clamp(
            f.predicted_px[1] - f.height as f64,
            f.predicted_px[1] + f.height as f64,
        );
    }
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
            class: super::quality::site_class(d).into(),
            outcome: format!("{:?}", d.outcome).to_lowercase(),
            pairs: pairs.iter().filter(|p| p.a == i || p.b == i).count(),
            out_of_place: false,
            job: None,
        })
        .collect();
    let info = SlideInfo {
        width_px: width,
        height_px: height,
        fields: placed,
        pairs_registered: pairs.len(),
        tiles,
        build_s: started.elapsed().as_secs_f64(),
        pixel_size_um: None,
    };
    std::fs::write(dir.join("slide.dzi"), pyramid::dzi_xml(width, height))
        .map_err(|e| e.to_string())?;
    let json = serde_json::to_vec(&info).map_err(|e| e.to_string())?;
    std::fs::write(dir.join("slide.json"), json).map_err(|e| e.to_string())?;
    Ok(info)
}

/// Stored sites a running scan adds before its slide is built again: a tenth of the grid, at
/// least 5.
fn rebuild_every(grid_sites: u32) -> usize {
    (grid_sites as usize / 10).max(5)
}

/// The number of stored sites a built slide's directory was made from (`{job}-v1-{n}-{state}`).
fn built_sites(dir: &Path, job_id: &str) -> Option<usize> {
    let name = dir.file_name()?.to_str()?;
    let rest = name.strip_prefix(job_id)?.strip_prefix("-v1-")?;
    rest.split('-').next()?.parse().ok()
}

/// The scale a slide is built at and the memory it is admitted for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScalePlan {
    /// Times each still is halved before stitching (0: full resolution).
    pub halvings: u32,
    /// Memory the build is estimated to need, bytes.
    pub estimate_bytes: u64,
}

/// The least halving of `fields` stills of `width` × `height` on `grid` whose build fits within
/// `budget_bytes`: the decoded fields, the canvas (bounded by the grid, with room for a field to
/// stray its own size), its pyramid's smaller levels and blending bands, and one still decoded
/// at full size. Past six halvings it stops and is admitted alone.
pub fn plan_scale(
    grid: &bloodscan_protocol::api::Grid,
    fields: usize,
    width: usize,
    height: usize,
    budget_bytes: u64,
) -> ScalePlan {
    let keep = (1.0 - grid.overlap).max(0.05);
    let estimate = |halvings: u32| {
        let (w, h) = (
            (width >> halvings).max(1) as f64,
            (height >> halvings).max(1) as f64,
        );
        let canvas_w = (f64::from(grid.columns) * keep + 2.0 + grid.overlap) * w;
        let canvas_h = (f64::from(grid.rows) * keep + 2.0 + grid.overlap) * h;
        let fields_bytes = fields as f64 * w * h * 3.0;
        // The canvas, its pyramid's smaller levels (a third more), and a band of 256 rows of
        // f32 sums and weights (16 bytes a pixel) on each core.
        let bands = 2.0 * 256.0 * canvas_w * 16.0;
        let canvas_bytes = canvas_w * canvas_h * 3.0 * (1.0 + 1.0 / 3.0) + bands;
        (fields_bytes + canvas_bytes) as u64
            + super::derived::decode_bytes(width, height)
            + 32 * 1024 * 1024
    };
    let mut halvings = 0;
    while halvings < 6 && estimate(halvings) > budget_bytes {
        halvings += 1;
    }
    ScalePlan {
        halvings,
        estimate_bytes: estimate(halvings),
    }
}

/// Where the grid puts a site's field, slide pixels: its cell at the grid's pitch (a tile's
/// unshared part), moved by how far the stage position strays from the fitted lattice, in pixels
/// at the lattice's scale. A position out of place is not followed (false returned): its field is
/// drawn at its cell, so no stored position can stretch the slide beyond its grid.
fn grid_place_px(
    grid: &bloodscan_protocol::api::Grid,
    lattice: Option<&crate::jobs::grid::Lattice>,
    site: &crate::jobs::SiteRecord,
    width_px: usize,
    height_px: usize,
) -> ([f64; 2], bool) {
    let keep = (1.0 - grid.overlap).max(0.05);
    let (col, row) = crate::jobs::grid::cell(grid, site.site_index);
    let pitch_px = [keep * width_px as f64, keep * height_px as f64];
    let Some(lattice) = lattice else {
        return ([col as f64 * pitch_px[0], row as f64 * pitch_px[1]], true);
    };
    let pitches =
        [lattice.x.pitch_steps, lattice.y.pitch_steps].map(|p| p.filter(|p| p.abs() >= 1.0));
    // Pixels per step on each axis; an axis the sites never step along borrows the other's.
    let scale = [
        pitches[0].map(|p| pitch_px[0] / p.abs()),
        pitches[1].map(|p| pitch_px[1] / p.abs()),
    ];
    let scale = [scale[0].or(scale[1]), scale[1].or(scale[0])];
    let in_place = lattice.holds(grid, site.site_index, site.x_steps, site.y_steps);
    let (ex, ey) = lattice.expected(grid, site.site_index);
    let sign = |p: Option<f64>| {
        if p.is_some_and(|p| p < 0.0) {
            -1.0
        } else {
            1.0
        }
    };
    let mut at = [
        sign(pitches[0]) * col as f64 * pitch_px[0],
        sign(pitches[1]) * row as f64 * pitch_px[1],
    ];
    if in_place {
        for (axis, stray) in [site.x_steps as f64 - ex, site.y_steps as f64 - ey]
            .into_iter()
            .enumerate()
        {
            let px = stray * scale[axis].unwrap_or(0.0);
            at[axis] += px.clamp(-pitch_px[axis], pitch_px[axis]);
        }
    }
    (at, in_place)
}

/// The directory of `job_id`'s slide, if one has been built (a newer build removes older ones).
pub fn built_dir(review: &Review, job_id: &str) -> Option<PathBuf> {
    let root = review.cache_dir.join("slides");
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
pub async fn slide(review: &Review, who: &Access, job_id: &str) -> Result<Built, ReviewError> {
    let job = review.queue.job(who, job_id).await?;
    // Each field in its newest version: a rescan's replaces the scan's own.
    let newest = review.queue.newest_sites(who, job_id).await?;
    let rescanned = newest.iter().filter(|(from, _)| from != job_id).count();
    let (from, sites): (Vec<String>, Vec<crate::jobs::SiteRecord>) = newest.into_iter().unzip();
    // Every stored version counts, so a rescan's new field makes a new slide.
    let key = super::recordings::content_key(&job, "v1", sites.len() + rescanned);
    let root = review.cache_dir.join("slides");
    let dir = root.join(&key);
    if dir.join("slide.json").exists() {
        return Ok(Built { dir });
    }
    // A running scan's slide is rebuilt only every few sites: each build stitches every field.
    if !job.state.is_final()
        && let Some(built) = built_dir(review, job_id)
        && built_sites(&built, job_id)
            .is_some_and(|n| sites.len() < n + rebuild_every(job.spec.grid.sites()))
    {
        return Ok(Built { dir: built });
    }
    let gate = review.builds.gate(&format!("slide-{key}"));
    let _building = gate.lock().await;
    if dir.join("slide.json").exists() {
        return Ok(Built { dir });
    }
    // Another replica may have built it: its files are in the shared cache.
    if fetch_shared(review, &key, &root, &dir).await? {
        return Ok(Built { dir });
    }
    // The focused still of each site that kept one; its stage position in still pixels.
    let with_image: Vec<_> = sites
        .iter()
        .zip(&from)
        .filter_map(|(s, from)| s.focused_image().map(|img| (s, img.sha256.clone(), from)))
        .collect();
    if with_image.is_empty() {
        return Err(ReviewError::NotReady(format!(
            "job {job_id} has no focused stills to stitch yet"
        )));
    }
    let mut fields = Vec::with_capacity(with_image.len());
    let mut out_of_place = Vec::new();
    let grid = job.spec.grid;
    let placed: Vec<Placed> = sites.iter().map(crate::jobs::SiteRecord::placed).collect();
    let lattice = crate::jobs::grid::fit(&grid, &placed);
    // Sized before anything is decoded: the fields at a scale that fits the budget, admitted
    // for their estimate (stills arrive in the camera's one size, the first one's header says).
    let first = review.read_blob(&with_image[0].1).await?;
    let (w0, h0) = crate::jpeg::dimensions(&first)
        .map_err(|e| ReviewError::Internal(format!("reading image {}: {e}", with_image[0].1)))?;
    // Decoded first in the loop below rather than read from the store again.
    let mut first = Some(first);
    let plan = plan_scale(
        &grid,
        with_image.len(),
        w0,
        h0,
        review.derived.memory_bytes(),
    );
    let _admitted = review
        .derived
        .admit("whole-slide images", plan.estimate_bytes)
        .await?;
    if plan.halvings > 0 {
        tracing::info!(
            job_id,
            halvings = plan.halvings,
            estimate_bytes = plan.estimate_bytes,
            "whole-slide image built at a reduced scale to fit the derived-work budget"
        );
    }
    for (s, sha, _) in &with_image {
        let jpeg = match first.take() {
            Some(jpeg) => jpeg,
            None => review.read_blob(sha).await?,
        };
        let limits = review.image_limits;
        let halvings = plan.halvings;
        let (w, h, rgb) = tokio::task::spawn_blocking(move || {
            let (w, h, rgb) = crate::jpeg::decode_rgb(&jpeg, limits)?;
            let mut image = pyramid::Rgb {
                width: w,
                height: h,
                data: rgb,
            };
            for _ in 0..halvings {
                image = image.halved();
            }
            Ok::<_, String>((image.width, image.height, image.data))
        })
        .await
        .map_err(|e| ReviewError::Internal(e.to_string()))?
        .map_err(|e| ReviewError::Internal(format!("decoding image {sha}: {e}")))?;
        let (predicted_px, in_place) = grid_place_px(&grid, lattice.as_ref(), s, w, h);
        if !in_place {
            tracing::warn!(
                job_id,
                site_index = s.site_index,
                x_steps = s.x_steps,
                y_steps = s.y_steps,
                "a site's stage position is far from its grid place; drawn where the grid puts it"
            );
        }
        out_of_place.push(!in_place);
        fields.push(Field {
            width: w,
            height: h,
            rgb: Arc::new(rgb),
            predicted_px,
        });
    }
    let meta: Vec<(u32, bloodscan_protocol::StackDiagnostics)> = with_image
        .iter()
        .map(|(s, ..)| (s.site_index, s.diagnostics.clone()))
        .collect();
    let pixel_size_um = with_image
        .iter()
        .find_map(|(s, ..)| s.diagnostics.pixel_size_um)
        .filter(|p| p.is_finite() && *p > 0.0)
        .map(|p| p * f64::from(1u32 << plan.halvings.min(16)));
    let sources: Vec<Option<String>> = with_image
        .iter()
        .map(|(.., from)| (from.as_str() != job_id).then(|| (*from).clone()))
        .collect();
    let tmp = root.join(format!("{key}.{}.part", Review::temp_suffix()));
    let (work_dir, final_dir) = (tmp.clone(), dir.clone());
    let built = tokio::task::spawn_blocking(move || {
        std::fs::create_dir_all(&work_dir).map_err(|e| e.to_string())?;
        let sites: Vec<(u32, &bloodscan_protocol::StackDiagnostics)> =
            meta.iter().map(|(k, d)| (*k, d)).collect();
        let mut info = build_into(&work_dir, &fields, &sites)?;
        for ((placed, out), source) in info.fields.iter_mut().zip(out_of_place).zip(sources) {
            placed.out_of_place = out;
            placed.job = source;
        }
        info.pixel_size_um = pixel_size_um;
        // slide.json again, with the flags build_into cannot know.
        let json = serde_json::to_vec(&info).map_err(|e| e.to_string())?;
        std::fs::write(work_dir.join("slide.json"), json).map_err(|e| e.to_string())?;
        // Whole or not at all: readers look for the finished directory only.
        std::fs::rename(&work_dir, &final_dir).map_err(|e| e.to_string())?;
        Ok::<_, String>(info)
    })
    .await
    .map_err(|e| ReviewError::Internal(e.to_string()))?;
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
            return Err(ReviewError::Internal(format!(
                "stitching job {job_id}: {e}"
            )));
        }
    }
    share(review, &key, &dir).await;
    // Older versions of this job's slide are superseded.
    super::recordings::remove_superseded(&root, job_id, &key);
    Ok(Built { dir })
}

/// A scan's slide as a tiled, pyramidal OME-TIFF (`slide.ome.tiff` beside its Deep Zoom
/// pyramid, made once from the pyramid's full-resolution tiles within the derived-work budget).
pub async fn ome_tiff(review: &Review, who: &Access, job_id: &str) -> Result<PathBuf, ReviewError> {
    let built = slide(review, who, job_id).await?;
    let path = built.dir.join("slide.ome.tiff");
    if path.exists() {
        return Ok(path);
    }
    let gate = review.builds.gate(&format!("ome-{}", built.dir.display()));
    let _building = gate.lock().await;
    if path.exists() {
        return Ok(path);
    }
    let internal = |e: String| ReviewError::Internal(format!("OME-TIFF of job {job_id}: {e}"));
    let info: SlideInfo = serde_json::from_slice(
        &tokio::fs::read(built.dir.join("slide.json"))
            .await
            .map_err(|e| internal(e.to_string()))?,
    )
    .map_err(|e| internal(e.to_string()))?;
    let job = review.queue.job(who, job_id).await?;
    // The full resolution, its halvings (a third more) and a tile being encoded.
    let full_bytes = (info.width_px as u64) * (info.height_px as u64) * 3;
    let _admitted = review
        .derived
        .admit("OME-TIFFs", full_bytes + full_bytes / 3 + (1 << 20))
        .await?;
    let (dir, limits) = (built.dir.clone(), review.image_limits);
    let tmp = built
        .dir
        .join(format!("slide.ome.tiff.{}.part", Review::temp_suffix()));
    let (work, done) = (tmp.clone(), path.clone());
    let written = tokio::task::spawn_blocking(move || {
        let full = full_resolution(&dir, info.width_px, info.height_px, limits)?;
        let about = ome_tiff::Description {
            name: &job.spec.sample_id,
            pixel_size_um: info.pixel_size_um,
        };
        let file = std::fs::File::create(&work).map_err(|e| e.to_string())?;
        let mut out = std::io::BufWriter::new(file);
        ome_tiff::write(&mut out, &ome_tiff::levels(full), &about).map_err(|e| e.to_string())?;
        let file = out.into_inner().map_err(|e| e.to_string())?;
        file.sync_all().map_err(|e| e.to_string())?;
        std::fs::rename(&work, &done).map_err(|e| e.to_string())
    })
    .await
    .map_err(|e| internal(e.to_string()))?;
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(internal(e));
    }
    Ok(path)
}

/// The slide at full resolution, put together from its Deep Zoom tiles (each less its overlap).
fn full_resolution(
    dir: &Path,
    width: usize,
    height: usize,
    limits: crate::jpeg::ImageLimits,
) -> Result<pyramid::Rgb, String> {
    level_image(
        dir,
        pyramid::max_level(width, height),
        width,
        height,
        limits,
    )
}

/// Deep Zoom level `level` (`width` × `height` pixels) put together from its tiles.
fn level_image(
    dir: &Path,
    level: u32,
    width: usize,
    height: usize,
    limits: crate::jpeg::ImageLimits,
) -> Result<pyramid::Rgb, String> {
    use pyramid::{OVERLAP_PX, TILE_PX};
    let mut data = vec![0u8; width * height * 3];
    for row in 0..height.div_ceil(TILE_PX) {
        for col in 0..width.div_ceil(TILE_PX) {
            let file = dir
                .join("slide_files")
                .join(level.to_string())
                .join(format!("{col}_{row}.jpg"));
            let jpeg = std::fs::read(&file).map_err(|e| format!("{}: {e}", file.display()))?;
            let (tw, th, rgb) = crate::jpeg::decode_rgb(&jpeg, limits)?;
            let (left, top) = (
                usize::from(col > 0) * OVERLAP_PX,
                usize::from(row > 0) * OVERLAP_PX,
            );
            let (x0, y0) = (col * TILE_PX, row * TILE_PX);
            let w = (width - x0).min(TILE_PX).min(tw.saturating_sub(left));
            for y in 0..(height - y0).min(TILE_PX).min(th.saturating_sub(top)) {
                let from = ((top + y) * tw + left) * 3;
                let to = ((y0 + y) * width + x0) * 3;
                data[to..to + w * 3].copy_from_slice(&rgb[from..from + w * 3]);
            }
        }
    }
    Ok(pyramid::Rgb {
        width,
        height,
        data,
    })
}

/// Widest preview of a slide the review page shows, pixels.
pub const PREVIEW_MAX_PX: usize = 1200;

/// The built slide's `slide.json`, if one is built (no stitching for it).
pub fn built_info(review: &Review, job_id: &str) -> Option<SlideInfo> {
    let dir = built_dir(review, job_id)?;
    serde_json::from_slice(&std::fs::read(dir.join("slide.json")).ok()?).ok()
}

/// The built slide as one JPEG at most [`PREVIEW_MAX_PX`] wide (its Deep Zoom level of that
/// size, made once beside it): the review page's mosaic of the registered fields. None when no
/// slide is built.
pub async fn preview(review: &Review, job_id: &str) -> Result<Option<Vec<u8>>, ReviewError> {
    let Some(dir) = built_dir(review, job_id) else {
        return Ok(None);
    };
    let path = dir.join("preview.jpg");
    if let Ok(bytes) = tokio::fs::read(&path).await {
        return Ok(Some(bytes));
    }
    let Some(info) = built_info(review, job_id) else {
        return Ok(None);
    };
    let internal = |e: String| ReviewError::Internal(format!("slide preview of job {job_id}: {e}"));
    let (mut level, mut w, mut h) = (
        pyramid::max_level(info.width_px, info.height_px),
        info.width_px,
        info.height_px,
    );
    while w > PREVIEW_MAX_PX && level > 0 {
        (w, h, level) = (w.div_ceil(2).max(1), h.div_ceil(2).max(1), level - 1);
    }
    let _admitted = review
        .derived
        .admit("slide previews", (w * h * 3) as u64 + (1 << 20))
        .await?;
    let limits = review.image_limits;
    let tmp = dir.join(format!("preview.jpg.{}.part", Review::temp_suffix()));
    let bytes = tokio::task::spawn_blocking(move || {
        let image = level_image(&dir, level, w, h, limits)?;
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, 85)
            .encode(
                &image.data,
                u16::try_from(image.width).map_err(|e| e.to_string())?,
                u16::try_from(image.height).map_err(|e| e.to_string())?,
                jpeg_encoder::ColorType::Rgb,
            )
            .map_err(|e| e.to_string())?;
        // Whole or not at all, as the slide's other files.
        std::fs::write(&tmp, &jpeg).map_err(|e| e.to_string())?;
        std::fs::rename(&tmp, &path).map_err(|e| e.to_string())?;
        Ok::<_, String>(jpeg)
    })
    .await
    .map_err(|e| internal(e.to_string()))?
    .map_err(internal)?;
    Ok(Some(bytes))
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
async fn share(review: &Review, key: &str, dir: &Path) {
    use futures_util::StreamExt;
    let Some(cache) = &review.shared else {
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
    review: &Review,
    key: &str,
    root: &Path,
    dir: &Path,
) -> Result<bool, ReviewError> {
    use futures_util::StreamExt;
    let Some(cache) = &review.shared else {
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
    let tmp = root.join(format!("{key}.{}.part", Review::temp_suffix()));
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
    use super::{grid_place_px, is_slide_file, plan_scale};
    use crate::jobs::SiteRecord;
    use crate::jobs::grid::{Placed, fit};
    use bloodscan_protocol::api::Grid;

    fn site(site_index: u32, x_steps: i64, y_steps: i64) -> SiteRecord {
        SiteRecord {
            site_index,
            attempt: 1,
            x_steps,
            y_steps,
            diagnostics: serde_json::from_value(serde_json::json!({
                "method": "smart", "outcome": "accepted", "focused_index": null,
                "sharpest_index": null, "fitted_peak_z_steps": null, "initial_sweep": null,
                "second_curve": null, "lag_steps": null, "stack": [], "fit": null, "moves": [],
                "decisions": [], "restarts": 0, "extensions": 0, "retakes": 0, "warnings": [],
                "modelled_s": 0.0, "wall_s": 0.0, "error": null
            }))
            .unwrap(),
            images: vec![],
            stored_ms: 0,
        }
    }

    #[test]
    fn no_stored_position_stretches_a_slide_beyond_its_grid() {
        // The finding's positions on a 2 × 2 grid of 64 × 48 px fields.
        let grid = Grid {
            columns: 2,
            rows: 2,
            overlap: 0.4,
        };
        let sites = [site(0, 0, 0), site(1, 10, 10), site(2, 200_000, 200_000)];
        let placed: Vec<Placed> = sites.iter().map(SiteRecord::placed).collect();
        let lattice = fit(&grid, &placed).unwrap();
        let corners: Vec<[f64; 2]> = sites
            .iter()
            .map(|s| grid_place_px(&grid, Some(&lattice), s, 64, 48).0)
            .collect();
        for c in &corners {
            // Within a field of the grid's own 2 × 2 cells (pitch 38.4 × 28.8 px).
            assert!(
                c[0].abs() <= 2.0 * 64.0 && c[1].abs() <= 2.0 * 48.0,
                "{corners:?}"
            );
        }
        // Three sites are too few for the medians to outvote the stray one, but it is flagged.
        assert!(
            !grid_place_px(&grid, Some(&lattice), &sites[2], 64, 48).1,
            "flagged"
        );
    }

    #[test]
    fn an_honest_grid_is_placed_where_its_stage_put_it() {
        let grid = Grid {
            columns: 3,
            rows: 2,
            overlap: 0.4,
        };
        // 600 × 450 steps a tile step, 1000 × 750 steps a field of 100 × 75 px: 0.1 px a step.
        let sites: Vec<SiteRecord> = (0..6)
            .map(|i| {
                let (c, r) = crate::jobs::grid::cell(&grid, i);
                site(i, 600 * c + if i == 4 { 7 } else { 0 }, 450 * r)
            })
            .collect();
        let placed: Vec<Placed> = sites.iter().map(SiteRecord::placed).collect();
        let lattice = fit(&grid, &placed).unwrap();
        let at = |i: usize| grid_place_px(&grid, Some(&lattice), &sites[i], 100, 75).0;
        assert_eq!(at(1), [60.0, 0.0]);
        assert_eq!(at(3), [120.0, 45.0]);
        // Site 4's 7-step stray is 0.7 px.
        assert!((at(4)[0] - 60.7).abs() < 1e-9, "{:?}", at(4));
    }

    #[test]
    fn a_slide_too_large_for_the_budget_is_planned_at_a_smaller_scale() {
        let grid = Grid {
            columns: 10,
            rows: 10,
            overlap: 0.4,
        };
        let budget = 640 * 1024 * 1024;
        let small = plan_scale(&grid, 100, 832, 624, budget);
        assert_eq!(small.halvings, 0, "{small:?}");
        let full = plan_scale(&grid, 100, 3280, 2464, budget);
        assert!(
            full.halvings >= 1 && full.estimate_bytes <= budget,
            "{full:?}"
        );
        // Each halving quarters the fields and the canvas.
        let at_full = plan_scale(&grid, 100, 3280, 2464, u64::MAX);
        assert_eq!(at_full.halvings, 0);
        assert!(at_full.estimate_bytes > 4 * budget, "{at_full:?}");
    }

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
