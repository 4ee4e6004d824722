//! A z-series through true focus at the scenario's first site: what the microscope sees at each
//! height, and its focus curve, for people to look at and plot.

use std::io::Write;
use std::path::{Path, PathBuf};

use bloodscan_focus::{DecodedStill, Metric, stain_sharpness};
use thiserror::Error;

use crate::{SimMicroscope, SimTruth};
use bloodscan_microscope::hardware::{Camera, Clock, HardwareError, Resolution, Stage, Steps3};

/// Bounded wait for any single simulated move, s.
const MOVE_TIMEOUT_S: f64 = 120.0;
/// Wait after each move, longer than the preview stream's latency plus one frame, s.
const SETTLE_S: f64 = 0.2;
/// Binning of the 832×624 still for the `laplacian_binned` column.
pub const LAPLACIAN_BIN: usize = 2;

/// Why a z-series failed.
#[derive(Debug, Error)]
pub enum ZSeriesError {
    /// Bad range arguments.
    #[error("{0}")]
    Range(String),
    /// The simulated hardware refused.
    #[error("simulated hardware: {0}")]
    Hardware(#[from] HardwareError),
    /// Writing the output failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Scoring a frame failed.
    #[error("scoring a frame: {0}")]
    Focus(#[from] bloodscan_focus::FocusError),
}

/// One row of `curve.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct ZSeriesRow {
    /// Achieved height relative to true focus (physical z − focal z), µm.
    pub z_um: f64,
    /// Height asked for, µm relative to true focus.
    pub requested_z_um: f64,
    /// The true focal height (physical µm) at this frame's time and place.
    pub true_focus_um: f64,
    /// The z the controller reports, steps.
    pub stage_z_steps: i64,
    /// Byte length of the preview-stream frame (the JPEG metric).
    pub jpeg_size_bytes: usize,
    /// Byte length of the 832×624 still.
    pub still_jpeg_size_bytes: usize,
    /// Laplacian of the still after 2×2 binning.
    pub laplacian_binned: f64,
    /// Sharpness of the still's stain image (colour only) after 2×2 binning.
    pub stain_binned: f64,
}

/// The heights `from, from+step, …` up to `to` inclusive (within rounding).
pub fn heights(from_um: f64, to_um: f64, step_um: f64) -> Result<Vec<f64>, ZSeriesError> {
    if !(from_um.is_finite() && to_um.is_finite() && step_um.is_finite()) {
        return Err(ZSeriesError::Range("heights must be finite".into()));
    }
    if step_um <= 0.0 || to_um < from_um {
        return Err(ZSeriesError::Range(format!(
            "need --step-um > 0 and --to-um ≥ --from-um (got {from_um}..{to_um} by {step_um})"
        )));
    }
    let n = ((to_um - from_um) / step_um + 1e-9).floor() as usize + 1;
    if n > 20_000 {
        return Err(ZSeriesError::Range(format!(
            "{n} frames is too many (at most 20000)"
        )));
    }
    Ok((0..n).map(|i| from_um + i as f64 * step_um).collect())
}

/// Moves upward only (so backlash is taken up once) through `heights` relative to true focus,
/// capturing a preview frame and a still at each; `on_still` receives each still's JPEG.
/// `laplacian_binned` is computed on the still after 2×2 binning.
pub fn run(
    microscope: &SimMicroscope,
    heights: &[f64],
    still_resolution: Resolution,
    mut on_still: impl FnMut(usize, f64, &[u8]) -> Result<(), ZSeriesError>,
) -> Result<Vec<ZSeriesRow>, ZSeriesError> {
    let (mut stage, mut camera, truth) =
        (microscope.stage(), microscope.camera(), microscope.truth());
    let clock = microscope.clock();
    let step_um = truth.step_um()[2];
    let first = heights.first().copied().unwrap_or(0.0);
    // Come from well below so the upward play is engaged before the first frame.
    let here = stage.position()?;
    let below = target_for(&truth, here, first - 30.0, step_um);
    stage.move_to(below, MOVE_TIMEOUT_S)?;
    let engage = target_for(&truth, stage.position()?, first - 10.0, step_um);
    stage.move_to(engage, MOVE_TIMEOUT_S)?;
    let mut rows = Vec::with_capacity(heights.len());
    for (i, &z) in heights.iter().enumerate() {
        let target = target_for(&truth, stage.position()?, z, step_um);
        let reported = stage.move_to(target, MOVE_TIMEOUT_S)?;
        // Frames in flight were exposed before the stage arrived: settle past the latency.
        clock.sleep(SETTLE_S);
        let frame = camera.next_preview_frame()?;
        let still = camera.capture_still(still_resolution)?;
        let decoded = DecodedStill::from_jpeg(&still.jpeg)?;
        let grey = decoded.grey.binned(LAPLACIAN_BIN)?;
        let [x, y, _] = truth.physical_um();
        rows.push(ZSeriesRow {
            z_um: truth.defocus_um(),
            requested_z_um: z,
            true_focus_um: truth.focus_z_um(x, y, still.t_s),
            stage_z_steps: reported.z_steps,
            jpeg_size_bytes: frame.size_bytes(),
            still_jpeg_size_bytes: still.jpeg.len(),
            laplacian_binned: Metric::Laplacian.score(&grey)?,
            stain_binned: stain_sharpness(&decoded.stain, LAPLACIAN_BIN)?,
        });
        on_still(i, z, &still.jpeg)?;
    }
    Ok(rows)
}

/// The motor target that puts the stage `dz_um` above true focus, keeping x and y.
fn target_for(truth: &SimTruth, here: Steps3, dz_um: f64, step_um: f64) -> Steps3 {
    let focus = truth.focus_motor_z_steps();
    Steps3::new(
        here.x_steps,
        here.y_steps,
        (focus + dz_um / step_um).round() as i64,
    )
}

/// Runs a z-series and writes `DIR/curve.csv` and one JPEG still per height.
pub fn write(
    microscope: &SimMicroscope,
    heights: &[f64],
    dir: &Path,
) -> Result<Vec<ZSeriesRow>, ZSeriesError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ZSeriesError::Write { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let rows = run(
        microscope,
        heights,
        Resolution::DOWNSAMPLED,
        |i, z, jpeg| {
            let path = dir.join(format!("still_{i:04}_z{z:+08.2}um.jpg"));
            std::fs::write(&path, jpeg).map_err(io(&path))
        },
    )?;
    let path = dir.join("curve.csv");
    let mut csv = String::from(
        "z_um,jpeg_size_bytes,true_focus_um,laplacian_binned,requested_z_um,stage_z_steps,still_jpeg_size_bytes,stain_binned\n",
    );
    for r in &rows {
        csv.push_str(&format!(
            "{:.4},{},{:.4},{:.9e},{:.4},{},{},{:.9e}\n",
            r.z_um,
            r.jpeg_size_bytes,
            r.true_focus_um,
            r.laplacian_binned,
            r.requested_z_um,
            r.stage_z_steps,
            r.still_jpeg_size_bytes,
            r.stain_binned
        ));
    }
    std::fs::File::create(&path)
        .and_then(|mut f| f.write_all(csv.as_bytes()))
        .map_err(io(&path))?;
    Ok(rows)
}
