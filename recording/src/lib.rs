//! Rerun recordings for reviewing focus quality: a scan's mosaic, each site's stack images,
//! curves against z, moves, decisions and warnings (written as `.rrd` by the server, or streamed
//! live by an agent), and the fleet's focus quality over time. The one crate that uses `rerun`.
//!
//! Entity paths (`k` is the site index, four digits):
//! - `mosaic/site_k` — the focused image, placed by stage position (static);
//!   `mosaic/outlines` — a box per site coloured by outcome (static).
//! - `sites/site_k/stack` — each kept stack image, on the `z_steps` timeline.
//! - `sites/site_k/curves/{initial_sweep, second_curve, stack_jpeg_size, chebyshev_fit}` —
//!   scalars on the `z_steps` timeline (plots against z).
//! - `sites/site_k/log` — moves and decisions, then warnings, on `scan_time` and `site`.
//! - `fleet/{fraction_centred, restarts_per_site, lag_um, drift_um_per_min}/NAME` — one series
//!   per microscope, on `scan_started` and `scan`.

mod live;

use std::path::Path;

use bloodscan_focus::ChebyshevFit;
use bloodscan_protocol::{CurveRecord, StackDiagnostics, StackOutcome};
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
    pub record_index: u32,
    /// Its height, steps.
    pub z_steps: i64,
    /// JPEG bytes (down-sampled is fine).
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
    /// The focused image (down-sampled is fine), if kept.
    pub focused_jpeg: Option<Vec<u8>>,
    /// Kept stack images.
    pub stack: Vec<StackImageInput>,
}

/// A scan to record.
#[derive(Debug, Clone)]
pub struct ScanInput {
    /// The job id (the recording id too).
    pub job_id: String,
    /// The sample.
    pub sample_id: String,
    /// Overlap between neighbouring fields, 0–1 (sizes the mosaic tiles).
    pub overlap: f64,
    /// Width and height of the mosaic images, pixels.
    pub tile_px: (u32, u32),
    /// The sites in scan order.
    pub sites: Vec<SiteInput>,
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

/// The mosaic: each focused image translated to its stage position, in tile pixels.
fn log_mosaic(rec: &RecordingStream, scan: &ScanInput) -> Result<(), RecordingError> {
    if scan.sites.is_empty() {
        return Ok(());
    }
    let (tw, th) = (f64::from(scan.tile_px.0), f64::from(scan.tile_px.1));
    let positions: Vec<(i64, i64)> = scan.sites.iter().map(|s| (s.x_steps, s.y_steps)).collect();
    let (tile_w, tile_h) = bloodscan_protocol::mosaic::tile_steps(&positions, scan.overlap);
    // Steps per tile pixel along each axis.
    let (sx, sy) = (tile_w / tw, tile_h / th);
    let x0 = scan.sites.iter().map(|s| s.x_steps).min().unwrap_or(0);
    let y0 = scan.sites.iter().map(|s| s.y_steps).min().unwrap_or(0);
    let mut mins = Vec::new();
    let mut colours = Vec::new();
    let mut labels = Vec::new();
    for s in &scan.sites {
        let at = [
            ((s.x_steps - x0) as f64 / sx) as f32,
            ((s.y_steps - y0) as f64 / sy) as f32,
        ];
        mins.push(at);
        colours.push(outcome_colour(&s.diagnostics));
        labels.push(format!("site {}", s.site_index));
        if let Some(jpeg) = &s.focused_jpeg {
            let path = format!("mosaic/site_{:04}", s.site_index);
            rec.log_static(
                path.as_str(),
                &rerun::Transform3D::from_translation([at[0], at[1], 0.0]),
            )
            .map_err(rerun_err)?;
            rec.log_static(
                path.as_str(),
                &rerun::EncodedImage::from_file_contents(jpeg.clone()),
            )
            .map_err(rerun_err)?;
        }
    }
    let sizes = vec![[tw as f32, th as f32]; mins.len()];
    rec.log_static(
        "mosaic/outlines",
        &rerun::Boxes2D::from_mins_and_sizes(mins, sizes)
            .with_colors(colours)
            .with_labels(labels),
    )
    .map_err(rerun_err)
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
            &rerun::EncodedImage::from_file_contents(img.jpeg.clone()),
        )
        .map_err(rerun_err)?;
    }
    log_curve(
        rec,
        &format!("{base}/curves/initial_sweep"),
        "initial sweep",
        samples(&d.initial_sweep),
    )?;
    log_curve(
        rec,
        &format!("{base}/curves/second_curve"),
        "second curve",
        samples(&d.second_curve),
    )?;
    log_curve(
        rec,
        &format!("{base}/curves/stack_jpeg_size"),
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
            &format!("{base}/curves/chebyshev_fit"),
            "Chebyshev fit",
            (lo..=hi).map(|z| (z, f.eval(z as f64))),
        )?;
    }
    // Moves and decisions in the order they happened, on the scan's clock.
    let mut events: Vec<(f64, String)> = d
        .decisions
        .iter()
        .map(|x| (x.t_s, x.text.clone()))
        .chain(d.moves.iter().map(|m| {
            (
                m.t_s,
                format!(
                    "move {} → {} steps: {}",
                    m.from_z_steps, m.to_z_steps, m.purpose
                ),
            )
        }))
        .collect();
    events.sort_by(|a, b| a.0.total_cmp(&b.0));
    let log = format!("{base}/log");
    rec.reset_time();
    rec.set_time_sequence(SITE_TIMELINE, i64::from(site.site_index));
    for (t, text) in events {
        rec.set_duration_secs(SCAN_TIME_TIMELINE, t0_s + t);
        rec.log(
            log.as_str(),
            &rerun::TextLog::new(text).with_level(rerun::TextLogLevel::INFO),
        )
        .map_err(rerun_err)?;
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

/// The default layout: mosaic beside the first site's stack and curves, decisions below.
fn scan_blueprint(first_site: u32) -> Blueprint {
    let site = site_path(first_site);
    Blueprint::new(Horizontal::new([
        Spatial2DView::new("Mosaic").with_origin("mosaic").into(),
        Vertical::new([
            Spatial2DView::new(format!("Stack, site {first_site}"))
                .with_origin(format!("{site}/stack"))
                .into(),
            TimeSeriesView::new(format!("Curves against z, site {first_site}"))
                .with_origin(format!("{site}/curves"))
                .into(),
            TextLogView::new("Moves, decisions, warnings")
                .with_origin("sites")
                .into(),
        ])
        .into(),
    ]))
    .with_time_panel(TimePanel::new().with_timeline(Z_TIMELINE))
}

/// Writes `path` atomically (a temporary file, then a rename) from what `fill` logs.
fn write_rrd(
    path: &Path,
    application: &'static str,
    recording_id: &str,
    blueprint: Blueprint,
    fill: impl FnOnce(&RecordingStream) -> Result<(), RecordingError>,
) -> Result<(), RecordingError> {
    // A name of its own per write: two requests may make the same recording at once.
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("{}-{n}.part", std::process::id()));
    let io = |source| RecordingError::Io {
        path: path.display().to_string(),
        source,
    };
    let rec = rerun::RecordingStreamBuilder::new(application)
        .recording_id(recording_id)
        .save(&tmp)
        .map_err(rerun_err)?;
    blueprint
        .send(
            &rec,
            BlueprintActivation {
                make_active: true,
                make_default: true,
            },
        )
        .map_err(rerun_err)?;
    let filled = fill(&rec);
    rec.flush_blocking().map_err(rerun_err)?;
    drop(rec);
    if let Err(e) = filled {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(io)
}

/// Writes a scan's recording to `path`.
pub fn write_scan(path: &Path, scan: &ScanInput) -> Result<(), RecordingError> {
    let first = scan.sites.first().map_or(0, |s| s.site_index);
    write_rrd(
        path,
        "bloodscan",
        &scan.job_id,
        scan_blueprint(first),
        |rec| {
            rec.log_static(
                "scan",
                &rerun::TextDocument::new(format!(
                    "Scan {} of sample {}: {} sites",
                    scan.job_id,
                    scan.sample_id,
                    scan.sites.len()
                )),
            )
            .map_err(rerun_err)?;
            log_mosaic(rec, scan)?;
            let mut t_s = 0.0;
            for site in &scan.sites {
                log_site(rec, site, t_s)?;
                t_s += site.diagnostics.modelled_s;
            }
            Ok(())
        },
    )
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
