//! Judging one stack, pure: the Chebyshev fit over its scores, the paper's criteria made
//! quantitative, and what to do next (accept, restart lower, extend upward).

use bloodscan_focus::{ChebyshevFit, CurveAnalysis, TurningKind};
use bloodscan_protocol::FitRecord;

use super::settings::SmartStackSettings;
use crate::procedures::{NOMINAL_Z_STEP_UM, ProcedureError};

/// What the stack is judged by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StackMetric {
    /// JPEG size of the stills (the paper's).
    JpegSize,
    /// Laplacian of the stills after 2×2 binning (sparse samples).
    Laplacian,
}

/// One image of the current stack, as measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Shot {
    /// Reported z at capture, steps.
    pub z_steps: i64,
    /// The still's JPEG size, bytes.
    pub still_size_bytes: f64,
    /// The preview frame's JPEG size right after it, bytes (the sweep's metric).
    pub preview_size_bytes: f64,
    /// The still's binned Laplacian, when measured.
    pub laplacian: Option<f64>,
    /// The stack metric's value.
    pub score: f64,
    /// Its record in the site's diagnostics.
    pub record: usize,
}

/// What a judged stack calls for.
#[derive(Debug, Clone, PartialEq)]
pub enum Next {
    /// The peak is central and clear.
    Accept,
    /// Start again with the stack centred on this z (steps), for this reason.
    Restart(String, f64),
    /// Add one image above (dropping the lowest), for this reason.
    Extend(String),
    /// Add this many images below (dropping as many at the top), approached from below again,
    /// for this reason: far cheaper than a restart when the peak sits just low.
    ExtendDown(String, usize),
}

/// The fit and what it calls for.
#[derive(Debug, Clone)]
pub struct Verdict {
    /// The fit over the stack's scores, in µm (the focus crate's space).
    pub fit: ChebyshevFit,
    /// Where the fit is highest, steps (the stage's space).
    pub peak_z_steps: f64,
    /// The next action.
    pub next: Next,
}

/// A peak must rise above both stack ends by this many residual RMS of the fit…
const PEAK_RISE_RESIDUALS: f64 = 3.0;
/// …and by this fraction of its value.
const PEAK_RISE_FRACTION: f64 = 0.002;

/// The paper's criteria over the current stack, made quantitative: a peak counts only if the
/// fit rises above both ends of the stack by more than its own residual noise (the paper's
/// "gradient of the approach to and regression from the peak"). `sweep` is the JPEG-size
/// reference (none when the stack is judged by the Laplacian).
pub fn judge(
    shots: &[Shot],
    s: &SmartStackSettings,
    sweep: Option<&CurveAnalysis>,
) -> Result<Verdict, ProcedureError> {
    // The fit speaks µm; every height below is in steps.
    let z: Vec<f64> = shots.iter().map(|s| s.z_steps as f64).collect();
    let z_um: Vec<f64> = z.iter().map(|z| z * NOMINAL_Z_STEP_UM).collect();
    let v: Vec<f64> = shots.iter().map(|s| s.score).collect();
    let fit = ChebyshevFit::fit(&z_um, &v, s.fit_order)?;
    let max = fit.maximum();
    let peak_z_steps = max.z_um / NOMINAL_Z_STEP_UM;
    let at = |z_steps: f64| fit.eval(z_steps * NOMINAL_Z_STEP_UM);
    let dz = s.stack.dz_steps as f64;
    let (bottom, top) = (z[0], z[z.len() - 1]);
    let centre = z[z.len() / 2];
    let half_span = (top - bottom) / 2.0;
    let maxima = fit
        .turning_points()
        .iter()
        .filter(|t| t.kind == TurningKind::Maximum)
        .count();
    let threshold =
        (PEAK_RISE_RESIDUALS * fit.residual_rms()).max(PEAK_RISE_FRACTION * max.value.abs());
    let clear = maxima == 1
        && max.interior
        && max.value - at(bottom) > threshold
        && max.value - at(top) > threshold;
    // Is the stack as sharp as the sweep said focus is? (Preview sizes: the sweep's metric.)
    // Without a JPEG reference (a Laplacian site) only the fit's shape is judged.
    let best_preview = shots
        .iter()
        .map(|s| s.preview_size_bytes)
        .fold(f64::MIN, f64::max);
    let similar =
        sweep.is_none_or(|sw| best_preview - sw.background >= s.min_similarity * sw.prominence);
    // Below the stack: aim the next stack at a clear peak, or a full stack lower.
    let below = bottom - half_span - dz;
    // Above the centre the stack extends (one image) until the peak is central, as the paper
    // does; below it, the central three are accepted (a lower image would need a reversal).
    let accept_above = 0.5 * dz;
    let next = if !max.interior && peak_z_steps <= bottom {
        Next::Restart(
            format!("fitted peak at or below the stack bottom (z {peak_z_steps:.0})"),
            below,
        )
    } else if !max.interior {
        Next::Extend("sharpness still rising at the top of the stack".into())
    } else if !similar && fit.approach_gradient().is_none_or(|g| g <= 0.0) {
        Next::Restart(
            "stack far less sharp than the sweep's peak and not rising".into(),
            below,
        )
    } else if !similar {
        Next::Extend("stack less sharp than the sweep's peak".into())
    } else if !clear && peak_z_steps < centre {
        Next::Restart(
            format!("no clear peak ({maxima} maxima, rise under the noise) and the fit leans low"),
            below,
        )
    } else if !clear {
        Next::Extend(format!(
            "no clear peak ({maxima} maxima, rise under the noise) and the fit leans high"
        ))
    } else if peak_z_steps > centre + accept_above {
        Next::Extend(format!(
            "fitted peak z {peak_z_steps:.0} above the centre image z {centre:.0}"
        ))
    } else if s.improvements.accept_central_three && peak_z_steps < centre - 1.5 * dz {
        // Outside the central three, low: re-centre by adding images below.
        let k = ((centre - peak_z_steps) / dz).round().max(1.0) as usize;
        Next::ExtendDown(
            format!("fitted peak z {peak_z_steps:.0} low in the stack: re-centre"),
            k.min(shots.len() - 1),
        )
    } else {
        Next::Accept
    };
    Ok(Verdict {
        fit,
        peak_z_steps,
        next,
    })
}

/// The fit as the diagnostics keep it: heights in steps, gradients in bytes per step.
pub fn fit_record(fit: &ChebyshevFit) -> FitRecord {
    let steps = |z_um: f64| z_um / NOMINAL_Z_STEP_UM;
    let per_step = |g: f64| g * NOMINAL_Z_STEP_UM;
    let max = fit.maximum();
    let (z_min_um, z_max_um) = fit.domain_um();
    FitRecord {
        order: fit.order() as u32,
        coefficients: fit.coefficients().to_vec(),
        z_min_steps: steps(z_min_um),
        z_max_steps: steps(z_max_um),
        turning_points: fit
            .turning_points()
            .iter()
            .map(|t| {
                (
                    steps(t.z_um),
                    if t.kind == TurningKind::Maximum {
                        "max"
                    } else {
                        "min"
                    }
                    .to_string(),
                )
            })
            .collect(),
        peak_z_steps: steps(max.z_um),
        peak_interior: max.interior,
        approach_gradient: fit.approach_gradient().map(per_step),
        regression_gradient: fit.regression_gradient().map(per_step),
        residual_rms: fit.residual_rms(),
    }
}

/// An image is an outlier beyond this many robust σ of the fit's residuals…
const OUTLIER_SIGMAS: f64 = 8.0;
/// …and beyond this fraction of the stack's range of scores.
const OUTLIER_OF_RANGE: f64 = 0.15;

/// A stack image far off the fit where the rest lie close to it: a still whose score is not
/// the sample's (a capture failure the image check missed), said as a warning.
pub fn outlier(shots: &[Shot], fit: &ChebyshevFit) -> Option<String> {
    let residuals: Vec<f64> = shots
        .iter()
        .map(|s| s.score - fit.eval(s.z_steps as f64 * NOMINAL_Z_STEP_UM))
        .collect();
    let mut abs: Vec<f64> = residuals.iter().map(|r| r.abs()).collect();
    abs.sort_by(f64::total_cmp);
    // Robust spread: the median absolute residual, as a standard deviation.
    let sigma = 1.4826 * abs.get(abs.len() / 2)?;
    let (lo, hi) = shots.iter().fold((f64::MAX, f64::MIN), |(lo, hi), s| {
        (lo.min(s.score), hi.max(s.score))
    });
    let (k, worst) = residuals
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))?;
    (worst.abs() > OUTLIER_SIGMAS * sigma && worst.abs() > OUTLIER_OF_RANGE * (hi - lo)).then(
        || {
            format!(
                "image {k} lies {:.1}σ off the stack's fit ({worst:+.0}): its still may not show \
             the sample as the others do",
                worst.abs() / sigma.max(f64::MIN_POSITIVE)
            )
        },
    )
}
