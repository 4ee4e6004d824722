//! The classic OpenFlexure autofocus routines, reproduced (including their timing habits) so
//! the evaluation can compare against what clinics run today.

use bloodscan_focus::{GreyImage, Metric, PeakCriteria};

use super::{Hardware, ProcedureError, Recorder, move_z, sweep};
use crate::hardware::Resolution;

/// Settings of the 7-point Laplacian autofocus (OpenFlexure v2 `autofocus`).
#[derive(Debug, Clone, PartialEq)]
pub struct LaplacianAutofocus {
    /// Total z range searched, steps (centred on the current z).
    pub range_steps: i64,
    /// Points visited.
    pub points: usize,
    /// Wait after each move, s.
    pub settle_s: f64,
    /// Software backlash compensation: approach every target from this far below, steps.
    pub backlash_steps: i64,
    /// Modelled cost of scoring one frame on the Pi with OpenFlexure's NumPy code, s (ours is
    /// ~1 ms; the classic procedure keeps the cost so its timing matches the paper's).
    pub score_cost_s: f64,
    /// Binning before the Laplacian.
    pub bin: usize,
}

impl Default for LaplacianAutofocus {
    fn default() -> Self {
        Self {
            range_steps: 2000,
            points: 7,
            settle_s: 0.5,
            backlash_steps: 256,
            score_cost_s: 0.45,
            bin: 2,
        }
    }
}

/// Visits `points` heights upward, scores a still at each, and moves to the best (from below).
pub fn laplacian_autofocus(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &LaplacianAutofocus,
) -> Result<i64, ProcedureError> {
    if s.points < 3 || s.range_steps <= 0 {
        return Err(ProcedureError::Invalid(
            "Laplacian autofocus needs ≥ 3 points over a positive range".into(),
        ));
    }
    let centre = hw.stage.position()?.z_steps;
    let (lo, hi) = (centre - s.range_steps / 2, centre + s.range_steps / 2);
    move_z(
        hw,
        rec,
        lo - s.backlash_steps,
        "laplacian autofocus: below the range",
    )?;
    let mut best = (f64::NEG_INFINITY, lo);
    for i in 0..s.points {
        let z = lo + (hi - lo) * i as i64 / (s.points as i64 - 1);
        move_z(hw, rec, z, "laplacian autofocus: point")?;
        hw.clock.sleep(s.settle_s);
        let still = hw.camera.capture_still(Resolution::DOWNSAMPLED)?;
        let score = Metric::Laplacian.score(&GreyImage::from_jpeg(&still.jpeg)?.binned(s.bin)?)?;
        hw.clock.sleep(s.score_cost_s);
        if score > best.0 {
            best = (score, z);
        }
    }
    move_z(
        hw,
        rec,
        best.1 - s.backlash_steps,
        "laplacian autofocus: below the best",
    )?;
    move_z(hw, rec, best.1, "laplacian autofocus: to the best")?;
    rec.decide(
        hw.clock,
        format!(
            "laplacian autofocus: best of {} points at z {}",
            s.points, best.1
        ),
    );
    Ok(best.1)
}

/// Settings of the JPEG-size fast autofocus (OpenFlexure `fast_autofocus`).
#[derive(Debug, Clone, PartialEq)]
pub struct FastAutofocus {
    /// Sweep range, steps.
    pub dz_steps: i64,
}

impl Default for FastAutofocus {
    fn default() -> Self {
        Self { dz_steps: 2000 }
    }
}

/// Down dz/2, sweep up dz measuring, back down dz, then up to the peak: the final approach is
/// always from below.
pub fn fast_autofocus(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &FastAutofocus,
) -> Result<i64, ProcedureError> {
    if s.dz_steps <= 0 {
        return Err(ProcedureError::Invalid(
            "fast autofocus needs a positive range".into(),
        ));
    }
    let centre = hw.stage.position()?.z_steps;
    let (lo, hi) = (centre - s.dz_steps / 2, centre + s.dz_steps / 2);
    let sw = sweep(hw, rec, lo, hi, "fast autofocus")?;
    let peak = sw.largest_frame_z().unwrap_or(centre);
    let (record, _) = sw.record("fast autofocus sweep", &PeakCriteria::default());
    if rec.diag().initial_sweep.is_none() {
        rec.diag().initial_sweep = Some(record);
    }
    move_z(hw, rec, lo, "fast autofocus: back to the bottom")?;
    move_z(hw, rec, peak, "fast autofocus: up to the peak")?;
    rec.decide(hw.clock, format!("fast autofocus: peak at z {peak}"));
    Ok(peak)
}

/// Settings of the looping autofocus (OpenFlexure v3 `looping_autofocus`), bounded.
#[derive(Debug, Clone, PartialEq)]
pub struct LoopingAutofocus {
    /// Sweep range, steps.
    pub dz_steps: i64,
    /// Fixed backlash allowance, steps.
    pub backlash_steps: i64,
    /// Most sweeps before giving up (v3 uses 10).
    pub max_tries: usize,
}

impl Default for LoopingAutofocus {
    fn default() -> Self {
        Self {
            dz_steps: 2000,
            backlash_steps: 200,
            max_tries: 10,
        }
    }
}

/// Sweeps until the peak is not within dz/5 of either end, re-centring each time; then moves
/// below and up to the peak. Returns the peak and whether a real peak (above background) was
/// found away from the ends.
pub fn looping_autofocus(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &LoopingAutofocus,
) -> Result<(i64, bool), ProcedureError> {
    if s.dz_steps <= 0 || s.max_tries == 0 {
        return Err(ProcedureError::Invalid(
            "looping autofocus needs a positive range and tries".into(),
        ));
    }
    let mut centre = hw.stage.position()?.z_steps;
    for attempt in 1..=s.max_tries {
        let lo = centre - s.dz_steps / 2;
        move_z(hw, rec, lo - s.backlash_steps, "looping autofocus: below")?;
        let sw = sweep(hw, rec, lo, lo + s.dz_steps, "looping autofocus")?;
        let peak = sw.largest_frame_z().unwrap_or(centre);
        let edge = s.dz_steps / 5;
        if peak - lo < edge || lo + s.dz_steps - peak < edge {
            rec.decide(
                hw.clock,
                format!(
                    "looping autofocus: try {attempt} peak at z {peak}, near an end: re-centre"
                ),
            );
            centre = peak;
            continue;
        }
        move_z(
            hw,
            rec,
            peak - s.dz_steps / 2 - s.backlash_steps,
            "looping autofocus: below the peak",
        )?;
        move_z(hw, rec, peak, "looping autofocus: up to the peak")?;
        // OpenFlexure moves to the largest frame even when the sweep holds no peak at all (a
        // noise maximum then passes the edge test): the motion is kept, the claim is not.
        let absent = sw
            .record("looping autofocus sweep", &PeakCriteria::default())
            .1
            .is_none_or(|a| a.verdict == bloodscan_focus::PeakVerdict::Absent);
        if absent {
            rec.warn(format!(
                "looping autofocus: no peak above background in try {attempt}; moved to the largest frame"
            ));
            return Ok((peak, false));
        }
        rec.decide(
            hw.clock,
            format!("looping autofocus: peak at z {peak} after {attempt} tries"),
        );
        return Ok((peak, true));
    }
    rec.warn(format!(
        "looping autofocus: no peak away from the sweep ends in {} tries",
        s.max_tries
    ));
    move_z(hw, rec, centre, "looping autofocus: gave up, last peak")?;
    Ok((centre, false))
}
