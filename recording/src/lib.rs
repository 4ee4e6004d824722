//! Rerun recordings for reviewing focus quality: a scan's mosaic, each site's stack images,
//! curves against z, moves, decisions and warnings (written as `.rrd` by the server, or streamed
//! live by an agent), and the fleet's focus quality over time. The one crate that uses `rerun`.
//!
//! Images are the stored stills themselves, logged as the JPEGs they were uploaded as (full
//! resolution, never re-encoded), so a reviewer judges focus on what the microscope saw.
//!
//! Entity paths (`k` is the site index, four digits; mosaic units are still pixels):
//! - `mosaic/site_k` — the focused image, placed by stage position (static);
//!   `mosaic/outlines` — a box per site coloured by outcome (static);
//!   `mosaic/stage_path` — the stage's path through the scan (static);
//!   `mosaic/stage` — where the stage is, on `scan_time` and `site`.
//! - `stage/{x_steps, y_steps, z_steps}` — the stage position on `scan_time`.
//! - `sites/site_k/stack` — each kept stack image, on the `z_steps` timeline.
//! - `sites/site_k/sweeps/{initial_sweep, second_curve}` (preview-frame sizes) and
//!   `sites/site_k/stack_curve/{stack_jpeg_size, chebyshev_fit}` (still sizes and their fit) —
//!   scalars on the `z_steps` timeline (plots against z), two plots since the two sizes differ
//!   tenfold.
//! - `sites/site_k/log` — moves and decisions, then warnings, on `scan_time`, `site` and
//!   `z_steps` (the height when it happened), so the log follows the curves' cursor.
//! - `fleet/{fraction_centred, restarts_per_site, lag_um, drift_um_per_min}/NAME` — one series
//!   per microscope, on `scan_started` and `scan`.

mod live;

use std::path::Path;

use bloodscan_focus::ChebyshevFit;
use bloodscan_protocol::{CurveRecord, RecordIx, StackDiagnostics, StackOutcome};
use rerun::RecordingStream;
use rerun::blueprint::{
    Blueprint, BlueprintActivation, Horizontal, Spatial2DView, TextLogView, TimePanel,
    TimeSeriesView, Vertical,
};

pub use live::LiveStream;

/// Timeline of z heights, in motor steps: the curves' x axis.
pub const Z_TIMELINE: &str = "z_steps";
/// Timeline of modelled scan time.
pub const SCAN_TIME_TIMELINE: &str = "scan_time";
/// Timeline of site indices.
pub const SITE_TIMELINE: &str = "site";

/// Why a recording could not be made.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The Rerun SDK refused (a sink could not be opened, a flush failed).
    #[error("rerun: {0}")]
    Rerun(String),
    /// Writing or renaming the file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}

fn rerun_err(e: impl std::fmt::Display) -> RecordingError {
    RecordingError::Rerun(e.to_string())
}

/// One kept image of a stack.
#[derive(Debug, Clone)]
pub struct StackImageInput {
    /// Its record in `diagnostics.stack` (not its position in the final stack).
    pub record_index: RecordIx,
    /// Its height, steps.
    pub z_steps: i64,
    /// The still as stored (logged as it is, never re-encoded).
    pub jpeg: Vec<u8>,
}

/// One stored site.
#[derive(Debug, Clone)]
pub struct SiteInput {
    /// Site in scan order.
    pub site_index: u32,
    /// Stage x, steps.
    pub x_steps: i64,
    /// Stage y, steps.
    pub y_steps: i64,
    /// The focus procedure's record.
    pub diagnostics: StackDiagnostics,
    /// The focused still as stored, if kept.
    pub focused_jpeg: Option<Vec<u8>>,
    /// Kept stack images.
    pub stack: Vec<StackImageInput>,
}

/// What a scan's recording needs before its first site: whose scan, and where every site lies.
#[derive(Debug, Clone)]
pub struct ScanHeader {
    /// The job id (the recording id too).
    pub job_id: String,
    /// The sample.
    pub sample_id: String,
    /// Overlap between neighbouring fields, 0–1 (places the mosaic's fields).
    pub overlap: f64,
    /// Width and height of the stored stills, pixels: the mosaic's unit.
    pub image_px: (u32, u32),
    /// Every stored site as (index, x steps, y steps), in scan order.
    pub sites: Vec<(u32, i64, i64)>,
}

fn site_path(k: u32) -> String {
    format!("sites/site_{k:04}")
}

fn outcome_colour(d: &StackDiagnostics) -> rerun::Color {
    match d.outcome {
        StackOutcome::Failed | StackOutcome::FailsafeTripped => rerun::Color::from_rgb(213, 94, 0),
        _ if !d.warnings.is_empty() => rerun::Color::from_rgb(230, 159, 0),
        StackOutcome::Unverified => rerun::Color::from_rgb(230, 159, 0),
        _ => rerun::Color::from_rgb(0, 158, 115),
    }
}

/// Where a field goes in the mosaic: stage steps to still pixels, from the grid's pitch.
#[derive(Debug, Clone, Copy)]
struct MosaicLayout {
    x0_steps: i64,
    y0_steps: i64,
    steps_per_px: (f64, f64),
}

impl MosaicLayout {
    fn new(header: &ScanHeader) -> MosaicLayout {
        let positions: Vec<(i64, i64)> = header.sites.iter().map(|s| (s.1, s.2)).collect();
        let (tile_w, tile_h) = bloodscan_protocol::mosaic::tile_steps(&positions, header.overlap);
        let (w, h) = (
            f64::from(header.image_px.0.max(1)),
            f64::from(header.image_px.1.max(1)),
        );
        MosaicLayout {
            x0_steps: positions.iter().map(|p| p.0).min().unwrap_or(0),
            y0_steps: positions.iter().map(|p| p.1).min().unwrap_or(0),
            steps_per_px: (tile_w / w, tile_h / h),
        }
    }

    /// The top-left corner of the field at (x, y) steps, pixels.
    fn corner(&self, x_steps: i64, y_steps: i64) -> [f32; 2] {
        [
            ((x_steps - self.x0_steps) as f64 / self.steps_per_px.0) as f32,
            ((y_steps - self.y0_steps) as f64 / self.steps_per_px.1) as f32,
        ]
    }
}

/// A scan's recording being written: the header at [`ScanWriter::create`], then one site at a
/// time (so a server holds one site's stills in memory, not the scan's), then
/// [`ScanWriter::finish`], which puts the file in place. Dropped unfinished, it leaves nothing.
#[derive(Debug)]
pub struct ScanWriter {
    rec: Option<RecordingStream>,
    tmp: std::path::PathBuf,
    path: std::path::PathBuf,
    layout: MosaicLayout,
    image_px: (u32, u32),
    outlines: Vec<([f32; 2], rerun::Color, String)>,
    t_s: f64,
}

impl ScanWriter {
    /// Starts the recording of `header`'s scan at `path`.
    pub fn create(path: &Path, header: &ScanHeader) -> Result<ScanWriter, RecordingError> {
        let first = header.sites.first().map_or(0, |s| s.0);
        let (rec, tmp) = open_rrd(path, "bloodscan", &header.job_id, scan_blueprint(first))?;
        let layout = MosaicLayout::new(header);
        let writer = ScanWriter {
            rec: Some(rec),
            tmp,
            path: path.to_owned(),
            layout,
            image_px: header.image_px,
            outlines: Vec::with_capacity(header.sites.len()),
            t_s: 0.0,
        };
        let rec = writer.rec()?;
        rec.log_static(
            "scan",
            &rerun::TextDocument::new(format!(
                "Scan {} of sample {}: {} sites, stills {} × {} px",
                header.job_id,
                header.sample_id,
                header.sites.len(),
                header.image_px.0,
                header.image_px.1
            )),
        )
        .map_err(rerun_err)?;
        let path: Vec<[f32; 2]> = header
            .sites
            .iter()
            .map(|s| writer.centre(s.1, s.2))
            .collect();
        if path.len() > 1 {
            rec.log_static(
                "mosaic/stage_path",
                &rerun::LineStrips2D::new([path])
                    .with_colors([rerun::Color::from_rgb(86, 180, 233)]),
            )
            .map_err(rerun_err)?;
        }
        Ok(writer)
    }

    fn rec(&self) -> Result<&RecordingStream, RecordingError> {
        self.rec
            .as_ref()
            .ok_or_else(|| RecordingError::Rerun("the recording is already finished".into()))
    }

    /// The centre of the field at (x, y) steps, mosaic pixels.
    fn centre(&self, x_steps: i64, y_steps: i64) -> [f32; 2] {
        let [x, y] = self.layout.corner(x_steps, y_steps);
        [
            x + self.image_px.0 as f32 / 2.0,
            y + self.image_px.1 as f32 / 2.0,
        ]
    }

    /// Adds one site: its field in the mosaic, the stage there on the scan's clock, and
    /// everything [`log_site`] logs.
    pub fn site(&mut self, site: &SiteInput) -> Result<(), RecordingError> {
        let corner = self.layout.corner(site.x_steps, site.y_steps);
        let centre = self.centre(site.x_steps, site.y_steps);
        let rec = self.rec()?;
        if let Some(jpeg) = &site.focused_jpeg {
            let path = format!("mosaic/site_{:04}", site.site_index);
            rec.log_static(
                path.as_str(),
                &rerun::Transform3D::from_translation([corner[0], corner[1], 0.0]),
            )
            .map_err(rerun_err)?;
            rec.log_static(
                path.as_str(),
                &rerun::EncodedImage::from_file_contents(jpeg.clone())
                    .with_media_type(rerun::MediaType::JPEG),
            )
            .map_err(rerun_err)?;
        }
        rec.reset_time();
        rec.set_time_sequence(SITE_TIMELINE, i64::from(site.site_index));
        rec.set_duration_secs(SCAN_TIME_TIMELINE, self.t_s);
        rec.log(
            "mosaic/stage",
            &rerun::Points2D::new([centre])
                .with_radii([self.image_px.0 as f32 / 60.0])
                .with_labels([format!("site {}", site.site_index)]),
        )
        .map_err(rerun_err)?;
        rec.log(
            "stage/x_steps",
            &rerun::Scalars::single(site.x_steps as f64),
        )
        .map_err(rerun_err)?;
        rec.log(
            "stage/y_steps",
            &rerun::Scalars::single(site.y_steps as f64),
        )
        .map_err(rerun_err)?;
        rec.reset_time();
        log_site(rec, site, self.t_s)?;
        self.outlines.push((
            corner,
            outcome_colour(&site.diagnostics),
            format!("site {}", site.site_index),
        ));
        self.t_s += site.diagnostics.modelled_s;
        Ok(())
    }

    /// Logs the outlines and puts the file in place.
    pub fn finish(mut self) -> Result<(), RecordingError> {
        let rec = self
            .rec
            .take()
            .ok_or_else(|| RecordingError::Rerun("the recording is already finished".into()))?;
        let outlines = std::mem::take(&mut self.outlines);
        if !outlines.is_empty() {
            let size = [self.image_px.0 as f32, self.image_px.1 as f32];
            let (mins, rest): (Vec<[f32; 2]>, Vec<(rerun::Color, String)>) =
                outlines.into_iter().map(|(m, c, l)| (m, (c, l))).unzip();
            let (colours, labels): (Vec<rerun::Color>, Vec<String>) = rest.into_iter().unzip();
            let sizes = vec![size; mins.len()];
            rec.log_static(
                "mosaic/outlines",
                &rerun::Boxes2D::from_mins_and_sizes(mins, sizes)
                    .with_colors(colours)
                    .with_labels(labels),
            )
            .map_err(rerun_err)?;
        }
        close_rrd(rec, &self.tmp, &self.path, Ok(()))
    }
}

impl Drop for ScanWriter {
    fn drop(&mut self) {
        // Unfinished: the partial file is no recording.
        if let Some(rec) = self.rec.take() {
            drop(rec);
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

fn log_curve(
    rec: &RecordingStream,
    path: &str,
    name: &str,
    points: impl IntoIterator<Item = (i64, f64)>,
) -> Result<usize, RecordingError> {
    rec.log_static(path, &rerun::SeriesLines::new().with_names([name]))
        .map_err(rerun_err)?;
    let mut n = 0;
    for (z, v) in points {
        if v.is_finite() {
            rec.set_time_sequence(Z_TIMELINE, z);
            rec.log(path, &rerun::Scalars::single(v))
                .map_err(rerun_err)?;
            n += 1;
        }
    }
    Ok(n)
}

fn samples(c: &Option<CurveRecord>) -> Vec<(i64, f64)> {
    c.as_ref().map_or_else(Vec::new, |c| {
        c.samples
            .iter()
            .map(|s| (s.z_steps.round() as i64, s.value))
            .collect()
    })
}

/// Everything about one site: its stack images and curves against z, its moves, decisions and
/// warnings against scan time. `t0_s` is the scan time at which the site began.
pub fn log_site(rec: &RecordingStream, site: &SiteInput, t0_s: f64) -> Result<(), RecordingError> {
    let base = site_path(site.site_index);
    let d = &site.diagnostics;
    rec.reset_time();
    rec.set_time_sequence(SITE_TIMELINE, i64::from(site.site_index));
    rec.set_duration_secs(SCAN_TIME_TIMELINE, t0_s);
    for img in &site.stack {
        rec.set_time_sequence(Z_TIMELINE, img.z_steps);
        rec.log(
            format!("{base}/stack").as_str(),
            &rerun::EncodedImage::from_file_contents(img.jpeg.clone())
                .with_media_type(rerun::MediaType::JPEG),
        )
        .map_err(rerun_err)?;
    }
    log_curve(
        rec,
        &format!("{base}/sweeps/initial_sweep"),
        "initial sweep",
        samples(&d.initial_sweep),
    )?;
    log_curve(
        rec,
        &format!("{base}/sweeps/second_curve"),
        "second curve",
        samples(&d.second_curve),
    )?;
    log_curve(
        rec,
        &format!("{base}/stack_curve/stack_jpeg_size"),
        "stack JPEG size",
        d.stack
            .iter()
            .map(|s| (s.z_steps, s.jpeg_size_bytes as f64)),
    )?;
    if let Some(fit) = &d.fit
        && let Ok(f) = ChebyshevFit::from_coefficients(
            fit.coefficients.clone(),
            fit.z_min_steps,
            fit.z_max_steps,
        )
    {
        let (lo, hi) = (
            fit.z_min_steps.ceil() as i64,
            fit.z_max_steps.floor() as i64,
        );
        log_curve(
            rec,
            &format!("{base}/stack_curve/chebyshev_fit"),
            "Chebyshev fit",
            (lo..=hi).map(|z| (z, f.eval(z as f64))),
        )?;
    }
    // Moves and decisions in the order they happened, on the scan's clock and at the height the
    // stage was then (a move at the height it went to), so the log follows the curves' z cursor.
    let mut events: Vec<(f64, Option<i64>, String)> = d
        .decisions
        .iter()
        .map(|x| (x.t_s, None, x.text.clone()))
        .chain(d.moves.iter().map(|m| {
            (
                m.t_s,
                Some(m.to_z_steps),
                format!(
                    "move {} → {} steps: {}",
                    m.from_z_steps, m.to_z_steps, m.purpose
                ),
            )
        }))
        .collect();
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut z_steps = d
        .moves
        .first()
        .map(|m| m.from_z_steps)
        .or_else(|| d.stack.first().map(|s| s.z_steps));
    let log = format!("{base}/log");
    rec.reset_time();
    rec.set_time_sequence(SITE_TIMELINE, i64::from(site.site_index));
    for (t, moved_to, text) in events {
        z_steps = moved_to.or(z_steps);
        rec.set_duration_secs(SCAN_TIME_TIMELINE, t0_s + t);
        if let Some(z) = z_steps {
            rec.set_time_sequence(Z_TIMELINE, z);
        }
        rec.log(
            log.as_str(),
            &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::INFO),
        )
        .map_err(rerun_err)?;
        if moved_to.is_some()
            && let Some(z) = z_steps
        {
            // The stage's height over scan time, not against itself.
            rec.disable_timeline(Z_TIMELINE);
            rec.log("stage/z_steps", &rerun::Scalars::single(z as f64))
                .map_err(rerun_err)?;
        }
    }
    rec.set_duration_secs(SCAN_TIME_TIMELINE, t0_s + d.modelled_s);
    for w in &d.warnings {
        rec.log(
            log.as_str(),
            &rerun::TextLog::new(w.as_str()).with_level(rerun::TextLogLevel::WARN),
        )
        .map_err(rerun_err)?;
    }
    if let Some(e) = &d.error {
        rec.log(
            log.as_str(),
            &rerun::TextLog::new(e.as_str()).with_level(rerun::TextLogLevel::ERROR),
        )
        .map_err(rerun_err)?;
    }
    rec.reset_time();
    Ok(())
}

/// The default layout: the mosaic (with the stage's path and position) beside the first site's
/// stack and its two plots against z, the decisions below; the time panel on z, where the
/// stack and the curves live.
fn scan_blueprint(first_site: u32) -> Blueprint {
    let site = site_path(first_site);
    Blueprint::new(Horizontal::new([
        Spatial2DView::new("Mosaic (still pixels)")
            .with_origin("mosaic")
            .into(),
        Vertical::new([
            Spatial2DView::new(format!("Stack, site {first_site}"))
                .with_origin(format!("{site}/stack"))
                .into(),
            TimeSeriesView::new(format!(
                "Preview-frame JPEG size against z (steps), site {first_site}"
            ))
            .with_origin(format!("{site}/sweeps"))
            .into(),
            TimeSeriesView::new(format!(
                "Still JPEG size and fit against z (steps), site {first_site}"
            ))
            .with_origin(format!("{site}/stack_curve"))
            .into(),
            TextLogView::new("Moves, decisions, warnings")
                .with_origin("sites")
                .into(),
        ])
        .into(),
    ]))
    .with_time_panel(TimePanel::new().with_timeline(Z_TIMELINE))
}

/// A recording stream saving to a temporary file beside `path`, its blueprint sent.
fn open_rrd(
    path: &Path,
    application: &'static str,
    recording_id: &str,
    blueprint: Blueprint,
) -> Result<(RecordingStream, std::path::PathBuf), RecordingError> {
    // A name of its own per write: two requests may make the same recording at once.
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("{}-{n}.part", std::process::id()));
    let rec = rerun::RecordingStreamBuilder::new(application)
        .recording_id(recording_id)
        .save(&tmp)
        .map_err(rerun_err)?;
    let sent = blueprint.send(
        &rec,
        BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    );
    if let Err(e) = sent {
        drop(rec);
        let _ = std::fs::remove_file(&tmp);
        return Err(rerun_err(e));
    }
    Ok((rec, tmp))
}

/// Flushes `rec` and renames its file into place, or removes it when `filled` failed.
fn close_rrd(
    rec: RecordingStream,
    tmp: &Path,
    path: &Path,
    filled: Result<(), RecordingError>,
) -> Result<(), RecordingError> {
    let flushed = rec.flush_blocking().map_err(rerun_err);
    drop(rec);
    if let Err(e) = filled.and(flushed) {
        let _ = std::fs::remove_file(tmp);
        return Err(e);
    }
    std::fs::rename(tmp, path).map_err(|source| RecordingError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Writes `path` atomically (a temporary file, then a rename) from what `fill` logs.
fn write_rrd(
    path: &Path,
    application: &'static str,
    recording_id: &str,
    blueprint: Blueprint,
    fill: impl FnOnce(&RecordingStream) -> Result<(), RecordingError>,
) -> Result<(), RecordingError> {
    let (rec, tmp) = open_rrd(path, application, recording_id, blueprint)?;
    let filled = fill(&rec);
    close_rrd(rec, &tmp, path, filled)
}

/// One scan's focus quality on one microscope.
#[derive(Debug, Clone)]
pub struct FleetPoint {
    /// When the scan started, ms since the epoch.
    pub started_ms: i64,
    /// Fraction of stacks with the sharpest image in the central three.
    pub fraction_centred: f64,
    /// Restarts per site.
    pub restarts_per_site: f64,
    /// Measured lag between the sweep and the second curve, µm.
    pub lag_um: f64,
    /// Focal drift, µm per minute.
    pub drift_um_per_min: f64,
}

/// How one fleet metric is read off a point.
type Metric = fn(&FleetPoint) -> f64;

/// The fleet metrics, as (entity name, value of a point).
const FLEET_SERIES: [(&str, Metric); 4] = [
    ("fraction_centred", |p| p.fraction_centred),
    ("restarts_per_site", |p| p.restarts_per_site),
    ("lag_um", |p| p.lag_um),
    ("drift_um_per_min", |p| p.drift_um_per_min),
];

/// Writes the fleet's focus quality, per microscope (name, its scans oldest first), to `path`.
pub fn write_fleet(path: &Path, fleet: &[(String, Vec<FleetPoint>)]) -> Result<(), RecordingError> {
    let views: Vec<rerun::blueprint::ContainerLike> = FLEET_SERIES
        .iter()
        .map(|(name, _)| {
            TimeSeriesView::new(name.replace('_', " "))
                .with_origin(format!("fleet/{name}"))
                .into()
        })
        .collect();
    let blueprint = Blueprint::new(rerun::blueprint::Grid::new(views))
        .with_time_panel(TimePanel::new().with_timeline("scan_started"));
    write_rrd(path, "bloodscan-fleet", "fleet", blueprint, |rec| {
        for (microscope, points) in fleet {
            for (name, _) in FLEET_SERIES {
                rec.log_static(
                    format!("fleet/{name}/{microscope}").as_str(),
                    &rerun::SeriesLines::new().with_names([microscope.as_str()]),
                )
                .map_err(rerun_err)?;
            }
            for (k, p) in points.iter().enumerate() {
                rec.set_time_sequence("scan", k as i64);
                rec.set_timestamp_secs_since_epoch("scan_started", p.started_ms as f64 / 1000.0);
                for (name, value) in FLEET_SERIES {
                    let v = value(p);
                    if v.is_finite() {
                        rec.log(
                            format!("fleet/{name}/{microscope}").as_str(),
                            &rerun::Scalars::single(v),
                        )
                        .map_err(rerun_err)?;
                    }
                }
            }
            rec.reset_time();
        }
        Ok(())
    })
}
