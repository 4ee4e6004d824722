//! The z offset between two curves of the same sample: backlash and unexpected shifts.

use crate::curve::FocusCurve;
use crate::error::{FocusError, Result};

/// How two curves are compared at each trial lag.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LagMethod {
    /// Pearson correlation over the overlap: insensitive to gain and offset, needs a feature
    /// (a peak) in the overlap.
    Correlation,
    /// Mean squared difference over the overlap: uses absolute levels, so it also locks onto a
    /// monotonic flank (the smart stack's second, shorter curve).
    SquaredDifference,
}

/// The result of a lag search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lag {
    /// `shifted(z) ≈ reference(z − lag_um)`: positive when features in `shifted` sit higher in z.
    pub lag_um: f64,
    /// Pearson correlation at the chosen lag (for either method), a quality figure.
    pub correlation: f64,
    /// RMS difference at the chosen lag, in the curves' units.
    pub rms_difference: f64,
    /// z extent over which the curves were compared.
    pub overlap_um: f64,
}

/// Settings of a lag search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LagSearch {
    /// Largest |lag| tried.
    pub max_lag_um: f64,
    /// Smallest overlap accepted at any trial lag.
    pub min_overlap_um: f64,
    /// Comparison criterion.
    pub method: LagMethod,
}

/// Grid points at most, so a long finely sampled curve stays cheap.
const MAX_GRID: usize = 4096;

/// Finds the lag of `shifted` relative to `reference` with sub-sample resolution.
pub fn curve_lag(reference: &FocusCurve, shifted: &FocusCurve, search: &LagSearch) -> Result<Lag> {
    if !(search.max_lag_um.is_finite() && search.max_lag_um >= 0.0) {
        return Err(FocusError::InvalidParameter {
            name: "max_lag_um",
            reason: format!("must be finite and ≥ 0, got {}", search.max_lag_um),
        });
    }
    if !(search.min_overlap_um.is_finite() && search.min_overlap_um > 0.0) {
        return Err(FocusError::InvalidParameter {
            name: "min_overlap_um",
            reason: format!("must be finite and > 0, got {}", search.min_overlap_um),
        });
    }
    let step = median_spacing(reference).min(median_spacing(shifted));
    let (r_lo, r_hi) = reference.z_range_um();
    let step = step.max((r_hi - r_lo) / MAX_GRID as f64);
    let grid: Vec<f64> = (0..)
        .map(|i| r_lo + i as f64 * step)
        .take_while(|&z| z <= r_hi)
        .collect();
    let ref_vals: Vec<f64> = grid
        .iter()
        .map(|&z| reference.interpolate(z).unwrap_or(f64::NAN))
        .collect();
    let k_max = (search.max_lag_um / step).floor() as i64;

    let score_at = |lag_um: f64| -> Option<Trial> {
        let (a, b): (Vec<f64>, Vec<f64>) = grid
            .iter()
            .zip(&ref_vals)
            .filter_map(|(&z, &r)| shifted.interpolate(z + lag_um).map(|s| (r, s)))
            .unzip();
        let overlap_um = (a.len().saturating_sub(1)) as f64 * step;
        if a.len() < 3 || overlap_um < search.min_overlap_um {
            return None;
        }
        let correlation = pearson(&a, &b);
        let msd = a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64;
        let score = match search.method {
            LagMethod::Correlation => correlation,
            LagMethod::SquaredDifference => -msd,
        };
        Some(Trial {
            score,
            correlation,
            msd,
            overlap_um,
        })
    };

    let trials: Vec<(i64, Trial)> = (-k_max..=k_max)
        .filter_map(|k| score_at(k as f64 * step).map(|t| (k, t)))
        .collect();
    let best = trials
        .iter()
        .enumerate()
        .max_by(|(_, (_, a)), (_, (_, b))| a.score.total_cmp(&b.score))
        .map(|(i, _)| i)
        .ok_or(FocusError::InsufficientOverlap {
            overlap_um: overlap_extent(reference, shifted),
            needed_um: search.min_overlap_um,
        })?;
    let (k, t) = trials[best];
    // Parabolic refinement between the neighbouring integer lags, when both were scored.
    let mut lag_um = k as f64 * step;
    if best > 0
        && best + 1 < trials.len()
        && trials[best - 1].0 == k - 1
        && trials[best + 1].0 == k + 1
    {
        let (ym, y0, yp) = (trials[best - 1].1.score, t.score, trials[best + 1].1.score);
        let denom = ym - 2.0 * y0 + yp;
        if denom < 0.0 {
            lag_um += step * (0.5 * (ym - yp) / denom).clamp(-0.5, 0.5);
        }
    }
    let refined = score_at(lag_um).unwrap_or(t);
    Ok(Lag {
        lag_um,
        correlation: refined.correlation,
        rms_difference: refined.msd.sqrt(),
        overlap_um: refined.overlap_um,
    })
}

#[derive(Debug, Clone, Copy)]
struct Trial {
    score: f64,
    correlation: f64,
    msd: f64,
    overlap_um: f64,
}

fn overlap_extent(a: &FocusCurve, b: &FocusCurve) -> f64 {
    let (a_lo, a_hi) = a.z_range_um();
    let (b_lo, b_hi) = b.z_range_um();
    (a_hi.min(b_hi) - a_lo.max(b_lo)).max(0.0)
}

fn median_spacing(c: &FocusCurve) -> f64 {
    let mut d: Vec<f64> = c
        .points()
        .windows(2)
        .map(|w| w[1].z_um - w[0].z_um)
        .filter(|&d| d > 0.0)
        .collect();
    d.sort_by(f64::total_cmp);
    // A curve has a non-zero span, so at least one positive spacing exists.
    d.get(d.len() / 2).copied().unwrap_or(1.0)
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    if saa == 0.0 || sbb == 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}
