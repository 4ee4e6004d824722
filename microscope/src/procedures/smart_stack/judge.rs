//! Judging one stack, pure: the Chebyshev fit over its scores, the paper's criteria made
//! quantitative, and what to do next (accept, restart lower, extend upward).

use bloodscan_focus::{ChebyshevFit, CurveAnalysis, TurningKind};
use bloodscan_protocol::FitRecord;

use super::settings::SmartStackSettings;
use crate::procedures::stack::argmax;
use crate::procedures::{NOMINAL_Z_STEP_UM, ProcedureError};

/// What the stack is judged by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StackMetric {
    /// JPEG size of the stills (the paper's).
    JpegSize,
    /// Laplacian of the stills after 2×2 binning (sparse samples).
    Laplacian,
    /// Laplacian of the stills' stain image after 2×2 binning (weakly stained cells, whose
    /// phase term shifts every achromatic measure's peak).
    Stain,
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
    /// The still's binned stain sharpness, when measured.
    pub stain: Option<f64>,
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
    /// Nothing in this stack shows focus (featureless, or far less sharp than focus looked
    /// elsewhere), for this reason: look where the other evidence says.
    Elsewhere(String),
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

/// What a stack is judged against besides its own images.
#[derive(Debug, Clone, Copy, Default)]
pub struct Evidence<'a> {
    /// The site's JPEG-size sweep (none when the stack is judged by the Laplacian).
    pub sweep: Option<&'a CurveAnalysis>,
    /// The sharpest still the last sites showed at focus, bytes: given when this site's sweep
    /// is weak, so that a stack it misplaced is measured against the slide's own focus.
    pub focus_still_bytes: Option<f64>,
    /// The sharpest stain the last sites showed at focus: given for a stain-judged stack, whose
    /// measure far from focus is noise that can pass for a peak.
    pub focus_stain: Option<f64>,
    /// Leave the Laplacian out of the edge tests (a stain-judged stack: the Laplacian shares the
    /// achromatic bias the stain corrects).
    pub without_laplacian: bool,
}

/// A peak must rise above both stack ends by this many residual σ of the fit (unbiased: at 9
/// images and order 4 exactly the 3 × RMS the judgement used before it counted degrees of
/// freedom; 3σ walked beads' noisy Laplacian stacks to twice the time)…
const PEAK_RISE_RESIDUALS: f64 = 2.0;
/// …and by this fraction of its value.
const PEAK_RISE_FRACTION: f64 = 0.002;
/// A stack whose fit varies by less than this many residual σ over it is featureless: what it
/// shows cannot be told from its noise. (A stack that varies more but whose peak does not
/// clear both ends is walked towards where its fit leans, as the paper does.)
const FEATURELESS_RESIDUALS: f64 = 2.0;
/// A stack whose sharpest still is under this fraction of what the last sites showed at focus
/// is not at focus (sites of the default slide differ by ±8 %; 4 µm of defocus loses 17 %).
const NEIGHBOUR_SIMILARITY: f64 = 0.8;

/// A stain-judged stack whose sharpest stain is under this fraction of what the last sites
/// showed at focus is not at focus: the stain's sharpness falls by half within 2–3 µm of focus
/// (weakly stained smears, 100×), and sites differ by ±20 %.
const STAIN_NEIGHBOUR_SIMILARITY: f64 = 0.5;

/// The residual standard deviation of a fit of `order` through `n` points (unbiased: the
/// residual sum over the degrees of freedom left).
fn residual_sigma(fit: &ChebyshevFit, n: usize, order: usize) -> f64 {
    let dof = n.saturating_sub(order + 1).max(1);
    fit.residual_rms() * (n as f64 / dof as f64).sqrt()
}

/// Which end of the stack a measure's sharpest image is at, when it stands above every
/// interior image by more than `noise`: low (`Some(true)`) or high (`Some(false)`).
fn edge(values: &[f64], noise: f64) -> Option<bool> {
    let n = values.len();
    if n < 3 {
        return None;
    }
    let interior = values[1..n - 1].iter().copied().fold(f64::MIN, f64::max);
    let best = argmax(values)?;
    (best == 0 || best == n - 1)
        .then_some(best == 0)
        .filter(|_| values[best] - interior > noise)
}

/// The paper's criteria over the current stack, made quantitative, and never satisfied by
/// noise: the fit keeps residual degrees of freedom at every stack size, a peak counts only if
/// it rises above both ends of the stack by more than that residual noise (the paper's
/// "gradient of the approach to and regression from the peak"), a stack whose fit does not
/// vary beyond its noise is featureless, a measure whose sharpest image is an end image sends
/// the stack that way, and the stack must be as sharp as the sweep (and, when the sweep was
/// weak, the last sites) showed focus to be.
pub fn judge(
    shots: &[Shot],
    s: &SmartStackSettings,
    evidence: &Evidence<'_>,
) -> Result<Verdict, ProcedureError> {
    // The fit speaks µm; every height below is in steps.
    let n = shots.len();
    let z: Vec<f64> = shots.iter().map(|s| s.z_steps as f64).collect();
    let z_um: Vec<f64> = z.iter().map(|z| z * NOMINAL_Z_STEP_UM).collect();
    let v: Vec<f64> = shots.iter().map(|s| s.score).collect();
    let order = s.fit_order_for(n);
    let fit = ChebyshevFit::fit(&z_um, &v, order)?;
    let sigma = residual_sigma(&fit, n, order);
    let max = fit.maximum();
    let peak_z_steps = max.z_um / NOMINAL_Z_STEP_UM;
    let at = |z_steps: f64| fit.eval(z_steps * NOMINAL_Z_STEP_UM);
    let dz = s.stack.dz_steps as f64;
    let (bottom, top) = (z[0], z[n - 1]);
    let centre = z[n / 2];
    let half_span = (top - bottom) / 2.0;
    let maxima = fit
        .turning_points()
        .iter()
        .filter(|t| t.kind == TurningKind::Maximum)
        .count();
    let threshold = (PEAK_RISE_RESIDUALS * sigma).max(PEAK_RISE_FRACTION * max.value.abs());
    let clear = maxima == 1
        && max.interior
        && max.value - at(bottom) > threshold
        && max.value - at(top) > threshold;
    let lowest = z.iter().map(|&z| at(z)).fold(f64::MAX, f64::min);
    let featureless_below =
        (FEATURELESS_RESIDUALS * sigma).max(PEAK_RISE_FRACTION * max.value.abs());
    let featureless = max.value - lowest <= featureless_below;
    // Is the stack as sharp as the sweep said focus is? (Preview sizes: the sweep's metric.)
    // Without a JPEG reference (a Laplacian site) only the fit's shape is judged.
    let best_preview = shots
        .iter()
        .map(|s| s.preview_size_bytes)
        .fold(f64::MIN, f64::max);
    let similar = evidence
        .sweep
        .is_none_or(|sw| best_preview - sw.background >= s.min_similarity * sw.prominence);
    let best_still = shots
        .iter()
        .map(|s| s.still_size_bytes)
        .fold(f64::MIN, f64::max);
    let unlike_neighbours = evidence
        .focus_still_bytes
        .filter(|&focus| best_still < NEIGHBOUR_SIMILARITY * focus);
    let best_stain = shots
        .iter()
        .filter_map(|s| s.stain)
        .fold(f64::MIN, f64::max);
    let unlike_stain = evidence
        .focus_stain
        .filter(|&focus| best_stain < STAIN_NEIGHBOUR_SIMILARITY * focus);
    // Every measure the stack has: its own score, and the Laplacian as a second opinion.
    let laplacian: Option<Vec<f64>> = shots
        .iter()
        .map(|s| s.laplacian)
        .collect::<Option<Vec<f64>>>()
        .filter(|_| !evidence.without_laplacian);
    let laplacian_edge = laplacian.as_ref().and_then(|l| {
        let fit = ChebyshevFit::fit(&z_um, l, order).ok()?;
        edge(l, residual_sigma(&fit, n, order))
    });
    let edges = [
        ("its score", edge(&v, sigma)),
        ("the Laplacian", laplacian_edge),
    ];
    let low_edge = edges
        .iter()
        .find(|(_, e)| *e == Some(true))
        .map(|(m, _)| *m);
    let high_edge = edges
        .iter()
        .find(|(_, e)| *e == Some(false))
        .map(|(m, _)| *m);
    // Below the stack: aim the next stack at a clear peak, or a full stack lower.
    let below = bottom - half_span - dz;
    // Above the centre the stack extends (one image) until the peak is central, as the paper
    // does; below it, the central three are accepted (a lower image would need a reversal).
    let accept_above = 0.5 * dz;
    let next = if featureless {
        Next::Elsewhere(format!(
            "featureless stack: its fit varies by {:.0} over the stack, within twice its \
             noise ({featureless_below:.0})",
            max.value - lowest
        ))
    } else if let Some(focus) = unlike_neighbours {
        Next::Elsewhere(format!(
            "the stack's sharpest still ({best_still:.0} bytes) is under {:.0} % of what the \
             last sites showed at focus ({focus:.0})",
            100.0 * NEIGHBOUR_SIMILARITY
        ))
    } else if let Some(focus) = unlike_stain {
        Next::Elsewhere(format!(
            "the stack's sharpest stain ({best_stain:.2}) is under {:.0} % of what the last \
             sites showed at focus ({focus:.2})",
            100.0 * STAIN_NEIGHBOUR_SIMILARITY
        ))
    } else if !max.interior && peak_z_steps < centre {
        // A maximum at an end, not a turning point: the low end (its position may read a
        // fraction of a step inside the range).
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
    } else if let Some(measure) = low_edge {
        // The edge is not a peak: re-centre on the bottom image.
        let why = format!("{measure} puts the sharpest image at the bottom of the stack");
        if s.improvements.accept_central_three {
            Next::ExtendDown(why, (n / 2).max(1))
        } else {
            Next::Restart(why, bottom)
        }
    } else if let Some(measure) = high_edge {
        Next::Extend(format!(
            "{measure} puts the sharpest image at the top of the stack"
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
            k.min(n - 1),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Shots at `z` (steps) scored `score(z)`, with Laplacians `lap(z)`.
    fn shots(z: &[i64], score: impl Fn(f64) -> f64, lap: impl Fn(f64) -> f64) -> Vec<Shot> {
        z.iter()
            .enumerate()
            .map(|(k, &z)| Shot {
                z_steps: z,
                still_size_bytes: score(z as f64),
                preview_size_bytes: 0.0,
                laplacian: Some(lap(z as f64)),
                stain: None,
                score: score(z as f64),
                record: k,
            })
            .collect()
    }

    fn heights(n: i64, centre: i64) -> Vec<i64> {
        (0..n).map(|k| centre + 10 * (k - n / 2)).collect()
    }

    /// A blood smear's still sizes: a peak 8 % above a broad shoulder, at `peak` steps.
    fn smear(peak: f64) -> impl Fn(f64) -> f64 {
        move |z| {
            let d_um = (z - peak) * NOMINAL_Z_STEP_UM;
            120_000.0 + 20_000.0 * (-(d_um * d_um) / 8.0).exp()
        }
    }

    fn judged(shots: &[Shot], images: usize) -> Verdict {
        let mut s = SmartStackSettings::improved();
        s.stack.images = images;
        judge(shots, &s, &Evidence::default()).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn the_fit_keeps_two_degrees_of_freedom_at_every_stack_size() {
        let s = SmartStackSettings::improved();
        for (n, order) in [(5, 2), (7, 4), (9, 4), (15, 4), (31, 4)] {
            assert_eq!(s.fit_order_for(n), order, "{n} images");
            assert!(n >= s.fit_order_for(n) + 1 + 2);
        }
        let mut small = SmartStackSettings::improved();
        small.stack.images = 3;
        assert_eq!(small.judged_images(), 7);
        small.stack.images = 5;
        assert_eq!(small.judged_images(), 7);
        small.stack.images = 9;
        assert_eq!(small.judged_images(), 9);
        for bad in [4, 3, 6] {
            small.min_judged_images = bad;
            assert!(small.validate().is_err(), "{bad} judged images refused");
        }
        small.min_judged_images = 7;
        small.stack.images = 3;
        assert!(
            small.validate().is_ok(),
            "a 3-image job is one the API takes"
        );
    }

    #[test]
    fn a_centred_stack_is_accepted_at_every_size() {
        for n in [5, 9, 15] {
            let z = heights(n, 1000);
            let v = judged(&shots(&z, smear(1000.0), smear(1000.0)), n as usize);
            assert_eq!(v.next, Next::Accept, "{n} images");
            assert!((v.peak_z_steps - 1000.0).abs() < 3.0, "{}", v.peak_z_steps);
        }
    }

    fn scored(z: &[i64], values: &[f64]) -> Vec<Shot> {
        shots(z, |_| 0.0, |_| 10.0)
            .into_iter()
            .zip(values)
            .map(|(s, &v)| Shot {
                score: v,
                still_size_bytes: v,
                ..s
            })
            .collect()
    }

    #[test]
    fn the_real_servers_noise_stack_is_not_a_peak_under_a_fit_that_can_fail() {
        // Five JPEG sizes of noise, 134 steps above focus: an order-4 fit interpolated them.
        let sizes = [24_443.0, 24_427.0, 24_830.0, 22_623.0, 22_836.0];
        let v = judged(&scored(&heights(5, 154), &sizes), 5);
        assert_eq!(v.fit.order(), 2, "a parabola through five points");
        assert!(
            matches!(&v.next, Next::Restart(..) | Next::Elsewhere(..)),
            "{:?}",
            v.next
        );
    }

    #[test]
    fn a_flat_stack_is_featureless() {
        let flat = [
            24_000.0, 24_050.0, 23_980.0, 24_020.0, 24_010.0, 23_990.0, 24_030.0,
        ];
        let v = judged(&scored(&heights(7, 500), &flat), 7);
        assert!(
            matches!(&v.next, Next::Elsewhere(why) if why.starts_with("featureless")),
            "{:?}",
            v.next
        );
    }

    #[test]
    fn the_sharpest_image_at_an_end_is_never_accepted() {
        // JPEG size peaks centrally, but the Laplacian (sharper) says the bottom image.
        let z = heights(9, 1000);
        let lap = |z: f64| 100.0 - 0.5 * (z - 960.0);
        let v = judged(&shots(&z, smear(1000.0), lap), 9);
        assert!(
            matches!(&v.next, Next::ExtendDown(why, 4) if why.contains("Laplacian")),
            "{:?}",
            v.next
        );
        let lap = |z: f64| 100.0 + 0.5 * (z - 960.0);
        let v = judged(&shots(&z, smear(1000.0), lap), 9);
        assert!(
            matches!(&v.next, Next::Extend(why) if why.contains("top")),
            "{:?}",
            v.next
        );
    }

    #[test]
    fn a_stack_far_duller_than_the_last_sites_at_focus_looks_elsewhere() {
        let z = heights(5, 1000);
        let mut s = SmartStackSettings::improved();
        s.stack.images = 5;
        let stack = shots(&z, smear(1000.0), smear(1000.0));
        let seen = |focus| Evidence {
            sweep: None,
            focus_still_bytes: Some(focus),
            focus_stain: None,
            without_laplacian: false,
        };
        let v = judge(&stack, &s, &seen(140_000.0)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(v.next, Next::Accept, "as sharp as the last sites");
        let v = judge(&stack, &s, &seen(200_000.0)).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            matches!(&v.next, Next::Elsewhere(why) if why.contains("last sites")),
            "{:?}",
            v.next
        );
    }
}
