//! Focal drift across a scan: the fitted focus heights of its sites explained as a tilted plane
//! (the slide) plus a steady drift in time (thermal and mechanical creep), by least squares.
//!
//! A snake scan's time order is not a linear function of position, so tilt and drift can be told
//! apart — weakly along the slow axis; a single row or column cannot separate them at all.

use nalgebra::{DMatrix, DVector};

use crate::error::{FocusError, Result};

/// One site: where and when it was focused, and the height it focused at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriftSample {
    /// Stage x, µm.
    pub x_um: f64,
    /// Stage y, µm.
    pub y_um: f64,
    /// Time since the scan began, minutes.
    pub t_min: f64,
    /// Focus height, µm.
    pub z_um: f64,
}

/// The fitted plane and drift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocalDrift {
    /// Slope of the focal plane along x, µm of z per mm of x.
    pub tilt_x_um_per_mm: f64,
    /// Slope of the focal plane along y, µm of z per mm of y.
    pub tilt_y_um_per_mm: f64,
    /// Focus drift, µm per minute.
    pub drift_um_per_min: f64,
    /// RMS of what the plane and drift leave unexplained, µm.
    pub residual_rms_um: f64,
}

/// Fewest sites a fit of four parameters is worth making from.
pub const MIN_DRIFT_SAMPLES: usize = 6;

impl FocalDrift {
    /// Fits `z = z0 + a·x + b·y + d·t` to the samples.
    pub fn fit(samples: &[DriftSample]) -> Result<Self> {
        let n = samples.len();
        if n < MIN_DRIFT_SAMPLES {
            return Err(FocusError::TooFewSamples {
                what: "a focal drift fit",
                needed: MIN_DRIFT_SAMPLES,
                got: n,
            });
        }
        if let Some(index) = samples.iter().position(|s| {
            ![s.x_um, s.y_um, s.t_min, s.z_um]
                .iter()
                .all(|v| v.is_finite())
        }) {
            return Err(FocusError::NonFiniteSample {
                index,
                z_um: samples[index].z_um,
                value: samples[index].t_min,
            });
        }
        // Centre and scale each column so the conditioning test means something.
        let column = |f: fn(&DriftSample) -> f64| -> (Vec<f64>, f64) {
            let v: Vec<f64> = samples.iter().map(f).collect();
            let mean = v.iter().sum::<f64>() / n as f64;
            let centred: Vec<f64> = v.iter().map(|x| x - mean).collect();
            let scale = centred.iter().map(|x| x.abs()).fold(0.0, f64::max);
            (centred, scale)
        };
        let columns = [column(|s| s.x_um), column(|s| s.y_um), column(|s| s.t_min)];
        let mut a = DMatrix::<f64>::zeros(n, 4);
        for i in 0..n {
            a[(i, 0)] = 1.0;
            for (k, (values, scale)) in columns.iter().enumerate() {
                a[(i, k + 1)] = if *scale > 0.0 { values[i] / scale } else { 0.0 };
            }
        }
        let b = DVector::from_iterator(n, samples.iter().map(|s| s.z_um));
        let qr = a.clone().qr();
        let r = qr.r();
        let diag_max = (0..4).map(|k| r[(k, k)].abs()).fold(0.0, f64::max);
        if (0..4).any(|k| r[(k, k)].abs() <= diag_max * 1e-6) {
            return Err(FocusError::IllConditioned(
                "positions and times do not separate tilt from drift (one row or column?)".into(),
            ));
        }
        let qtb = qr.q().transpose() * &b;
        let c = r
            .solve_upper_triangular(&qtb)
            .ok_or_else(|| FocusError::IllConditioned("singular triangular factor".into()))?;
        let residual = &a * &c - &b;
        let unscale = |k: usize| c[k + 1] / columns[k].1;
        Ok(FocalDrift {
            tilt_x_um_per_mm: unscale(0) * 1000.0,
            tilt_y_um_per_mm: unscale(1) * 1000.0,
            drift_um_per_min: unscale(2),
            residual_rms_um: (residual.norm_squared() / n as f64).sqrt(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A snake over `nx × ny` sites 100 µm apart, one site a minute.
    fn snake(nx: usize, ny: usize, z: impl Fn(f64, f64, f64) -> f64) -> Vec<DriftSample> {
        let mut out = Vec::new();
        for row in 0..ny {
            for k in 0..nx {
                let col = if row % 2 == 0 { k } else { nx - 1 - k };
                let (x_um, y_um, t_min) =
                    (col as f64 * 100.0, row as f64 * 100.0, out.len() as f64);
                out.push(DriftSample {
                    x_um,
                    y_um,
                    t_min,
                    z_um: z(x_um, y_um, t_min),
                });
            }
        }
        out
    }

    #[test]
    fn separates_tilt_from_drift_on_a_snake() {
        // 2 µm/mm along x, -1 µm/mm along y, 0.3 µm/min of drift, a little wobble.
        let samples = snake(5, 4, |x, y, t| {
            12.0 + 0.002 * x - 0.001 * y + 0.3 * t + 0.01 * (x * 0.37 + y * 0.11).sin()
        });
        let fit = FocalDrift::fit(&samples).unwrap();
        assert!((fit.tilt_x_um_per_mm - 2.0).abs() < 0.05, "{fit:?}");
        assert!((fit.tilt_y_um_per_mm + 1.0).abs() < 0.1, "{fit:?}");
        assert!((fit.drift_um_per_min - 0.3).abs() < 0.01, "{fit:?}");
        assert!(fit.residual_rms_um < 0.02, "{fit:?}");
    }

    #[test]
    fn a_still_slide_has_no_drift() {
        let samples = snake(4, 3, |x, y, _| 3.0 + 0.004 * x + 0.002 * y);
        let fit = FocalDrift::fit(&samples).unwrap();
        assert!(fit.drift_um_per_min.abs() < 1e-9, "{fit:?}");
    }

    #[test]
    fn one_row_cannot_separate_them() {
        let samples = snake(8, 1, |x, _, t| x * 0.001 + t);
        assert!(matches!(
            FocalDrift::fit(&samples),
            Err(FocusError::IllConditioned(_))
        ));
        assert!(matches!(
            FocalDrift::fit(&samples[..3]),
            Err(FocusError::TooFewSamples { .. })
        ));
    }
}
