//! Least-squares Chebyshev fits of a focus curve (the paper fits order 4 over the stack).

use nalgebra::{DMatrix, DVector};

use crate::error::{FocusError, Result};

/// A Chebyshev series fitted over `[z_min_um, z_max_um]`, mapped to t ∈ [−1, 1].
#[derive(Debug, Clone, PartialEq)]
pub struct ChebyshevFit {
    coefficients: Vec<f64>,
    z_min_um: f64,
    z_max_um: f64,
    residual_rms: f64,
}

/// Whether a turning point is a maximum or a minimum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TurningKind {
    /// Derivative goes from positive to negative.
    Maximum,
    /// Derivative goes from negative to positive.
    Minimum,
}

/// A zero of the derivative inside the fitted range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurningPoint {
    /// Where.
    pub z_um: f64,
    /// The fit's value there.
    pub value: f64,
    /// Maximum or minimum.
    pub kind: TurningKind,
}

/// The highest value of the fit over its range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitMaximum {
    /// Where.
    pub z_um: f64,
    /// The value.
    pub value: f64,
    /// True when it is a turning point inside the range, false when at an end.
    pub interior: bool,
}

/// Points at which the derivative is sampled when bracketing its roots.
const ROOT_SCAN: usize = 1024;

impl ChebyshevFit {
    /// Fits `values` against `z_um` with a series of `order` (order + 1 coefficients) by QR.
    pub fn fit(z_um: &[f64], values: &[f64], order: usize) -> Result<Self> {
        if z_um.len() != values.len() {
            return Err(FocusError::LengthMismatch {
                left: z_um.len(),
                right: values.len(),
            });
        }
        let n = z_um.len();
        let m = order + 1;
        if n < m {
            return Err(FocusError::TooFewSamples {
                what: "a Chebyshev fit of this order",
                needed: m,
                got: n,
            });
        }
        if let Some(index) = (0..n).find(|&i| !z_um[i].is_finite() || !values[i].is_finite()) {
            return Err(FocusError::NonFiniteSample {
                index,
                z_um: z_um[index],
                value: values[index],
            });
        }
        let z_min_um = z_um.iter().copied().fold(f64::INFINITY, f64::min);
        let z_max_um = z_um.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let span_um = z_max_um - z_min_um;
        if span_um <= f64::EPSILON * z_max_um.abs().max(1.0) * 16.0 {
            return Err(FocusError::DegenerateRange { span_um });
        }
        let to_t = |z: f64| (2.0 * (z - z_min_um) / span_um - 1.0).clamp(-1.0, 1.0);
        let mut a = DMatrix::<f64>::zeros(n, m);
        for (i, &z) in z_um.iter().enumerate() {
            let t = to_t(z);
            let (mut prev, mut cur) = (1.0, t);
            a[(i, 0)] = 1.0;
            if m > 1 {
                a[(i, 1)] = t;
            }
            for k in 2..m {
                let next = 2.0 * t * cur - prev;
                a[(i, k)] = next;
                prev = cur;
                cur = next;
            }
        }
        let b = DVector::from_column_slice(values);
        let qr = a.clone().qr();
        let r = qr.r();
        let diag_max = (0..m).map(|k| r[(k, k)].abs()).fold(0.0, f64::max);
        if (0..m).any(|k| r[(k, k)].abs() <= diag_max * 1e-10) {
            return Err(FocusError::IllConditioned(format!(
                "order {order} needs at least {m} distinct z values"
            )));
        }
        let qtb = qr.q().transpose() * &b;
        let coeffs = r
            .solve_upper_triangular(&qtb)
            .ok_or_else(|| FocusError::IllConditioned("singular triangular factor".into()))?;
        let residual = &a * &coeffs - &b;
        let residual_rms = (residual.norm_squared() / n as f64).sqrt();
        Ok(Self {
            coefficients: coeffs.iter().copied().collect(),
            z_min_um,
            z_max_um,
            residual_rms,
        })
    }

    /// A series from stored coefficients over `[z_min_um, z_max_um]` (as a diagnostics record
    /// keeps it), for evaluating a fit made elsewhere.
    pub fn from_coefficients(coefficients: Vec<f64>, z_min_um: f64, z_max_um: f64) -> Result<Self> {
        let span_um = z_max_um - z_min_um;
        if coefficients.is_empty() || !span_um.is_finite() || span_um <= 0.0 {
            return Err(FocusError::DegenerateRange { span_um });
        }
        if let Some(index) = coefficients.iter().position(|c| !c.is_finite()) {
            return Err(FocusError::NonFiniteSample {
                index,
                z_um: z_min_um,
                value: coefficients[index],
            });
        }
        Ok(Self {
            coefficients,
            z_min_um,
            z_max_um,
            residual_rms: f64::NAN,
        })
    }

    /// The series order.
    pub fn order(&self) -> usize {
        self.coefficients.len() - 1
    }

    /// Coefficients of T₀ … Tₙ over the mapped variable t.
    pub fn coefficients(&self) -> &[f64] {
        &self.coefficients
    }

    /// The fitted z range.
    pub fn domain_um(&self) -> (f64, f64) {
        (self.z_min_um, self.z_max_um)
    }

    /// RMS of the residuals at the fitted samples.
    pub fn residual_rms(&self) -> f64 {
        self.residual_rms
    }

    fn z_to_t(&self, z_um: f64) -> f64 {
        2.0 * (z_um - self.z_min_um) / (self.z_max_um - self.z_min_um) - 1.0
    }

    fn t_to_z(&self, t: f64) -> f64 {
        self.z_min_um + (t + 1.0) / 2.0 * (self.z_max_um - self.z_min_um)
    }

    /// Value at `z_um` (Clenshaw's recurrence; extrapolates outside the range).
    pub fn eval(&self, z_um: f64) -> f64 {
        clenshaw(&self.coefficients, self.z_to_t(z_um))
    }

    /// d(value)/dz at `z_um`, per µm.
    pub fn derivative(&self, z_um: f64) -> f64 {
        clenshaw(
            &derivative_coefficients(&self.coefficients),
            self.z_to_t(z_um),
        ) * 2.0
            / (self.z_max_um - self.z_min_um)
    }

    /// Zeros of the derivative strictly inside the range, in increasing z.
    pub fn turning_points(&self) -> Vec<TurningPoint> {
        let d = derivative_coefficients(&self.coefficients);
        if d.iter().all(|&c| c == 0.0) {
            return Vec::new();
        }
        let f = |t: f64| clenshaw(&d, t);
        let mut out = Vec::new();
        let mut t0 = -1.0;
        let mut f0 = f(t0);
        for i in 1..=ROOT_SCAN {
            let t1 = -1.0 + 2.0 * i as f64 / ROOT_SCAN as f64;
            let f1 = f(t1);
            if f0 != 0.0 && f1 != 0.0 && (f0 < 0.0) != (f1 < 0.0) {
                let t = bisect(&f, t0, t1, f0);
                let kind = if f0 > 0.0 {
                    TurningKind::Maximum
                } else {
                    TurningKind::Minimum
                };
                let z_um = self.t_to_z(t);
                out.push(TurningPoint {
                    z_um,
                    value: self.eval(z_um),
                    kind,
                });
            }
            t0 = t1;
            f0 = f1;
        }
        out
    }

    /// The largest value over the range, at a turning point or an end.
    pub fn maximum(&self) -> FitMaximum {
        let ends = [
            FitMaximum {
                z_um: self.z_min_um,
                value: self.eval(self.z_min_um),
                interior: false,
            },
            FitMaximum {
                z_um: self.z_max_um,
                value: self.eval(self.z_max_um),
                interior: false,
            },
        ];
        self.turning_points()
            .into_iter()
            .filter(|p| p.kind == TurningKind::Maximum)
            .map(|p| FitMaximum {
                z_um: p.z_um,
                value: p.value,
                interior: true,
            })
            .chain(ends)
            .fold(
                ends[0],
                |best, c| if c.value > best.value { c } else { best },
            )
    }

    /// Mean slope from the low end of the range up to the maximum; `None` if the maximum is there.
    pub fn approach_gradient(&self) -> Option<f64> {
        let m = self.maximum();
        (m.z_um > self.z_min_um)
            .then(|| (m.value - self.eval(self.z_min_um)) / (m.z_um - self.z_min_um))
    }

    /// Mean slope from the maximum to the high end of the range; `None` if the maximum is there.
    pub fn regression_gradient(&self) -> Option<f64> {
        let m = self.maximum();
        (m.z_um < self.z_max_um)
            .then(|| (self.eval(self.z_max_um) - m.value) / (self.z_max_um - m.z_um))
    }
}

fn clenshaw(c: &[f64], t: f64) -> f64 {
    let (mut b1, mut b2) = (0.0, 0.0);
    for &ck in c.iter().skip(1).rev() {
        let b0 = 2.0 * t * b1 - b2 + ck;
        b2 = b1;
        b1 = b0;
    }
    t * b1 - b2 + c.first().copied().unwrap_or(0.0)
}

/// Coefficients of d/dt of a Chebyshev series (order one less).
fn derivative_coefficients(c: &[f64]) -> Vec<f64> {
    let n = c.len();
    if n <= 1 {
        return vec![0.0];
    }
    let mut d = vec![0.0; n + 1];
    for k in (0..n - 1).rev() {
        d[k] = d[k + 2] + 2.0 * (k + 1) as f64 * c[k + 1];
    }
    d[0] /= 2.0;
    d.truncate(n - 1);
    d
}

fn bisect(f: &impl Fn(f64) -> f64, mut lo: f64, mut hi: f64, mut f_lo: f64) -> f64 {
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        let fm = f(mid);
        if fm == 0.0 {
            return mid;
        }
        if (fm < 0.0) == (f_lo < 0.0) {
            lo = mid;
            f_lo = fm;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_coefficients_evaluate_like_the_fit() {
        let z: Vec<f64> = (0..9).map(|k| 100.0 + 10.0 * k as f64).collect();
        let v: Vec<f64> = z
            .iter()
            .map(|z| 5000.0 - (z - 141.0) * (z - 141.0))
            .collect();
        let fit = ChebyshevFit::fit(&z, &v, 4).unwrap();
        let (lo, hi) = fit.domain_um();
        let again = ChebyshevFit::from_coefficients(fit.coefficients().to_vec(), lo, hi).unwrap();
        for z in [100.0, 133.3, 141.0, 180.0] {
            assert!((again.eval(z) - fit.eval(z)).abs() < 1e-9);
        }
        assert!(ChebyshevFit::from_coefficients(vec![1.0], 5.0, 5.0).is_err());
        assert!(ChebyshevFit::from_coefficients(vec![], 0.0, 1.0).is_err());
        assert!(ChebyshevFit::from_coefficients(vec![f64::NAN], 0.0, 1.0).is_err());
    }

    #[test]
    fn derivative_of_t3_is_3u2() {
        // d/dt T3 = 3 U2 = 3 (4t² − 1) = 6 T2 + 3 T0.
        assert_eq!(
            derivative_coefficients(&[0.0, 0.0, 0.0, 1.0]),
            vec![3.0, 0.0, 6.0]
        );
    }

    #[test]
    fn bad_fits_are_typed_errors() {
        assert!(matches!(
            ChebyshevFit::fit(&[0.0, 1.0, 2.0], &[1.0, 2.0, 3.0], 4),
            Err(FocusError::TooFewSamples {
                needed: 5,
                got: 3,
                ..
            })
        ));
        assert!(matches!(
            ChebyshevFit::fit(&[1.0; 6], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 4),
            Err(FocusError::DegenerateRange { .. })
        ));
        assert!(matches!(
            ChebyshevFit::fit(&[0.0, 0.0, 0.0, 1.0, 1.0, 1.0], &[1.0; 6], 4),
            Err(FocusError::IllConditioned(_))
        ));
        assert!(matches!(
            ChebyshevFit::fit(&[0.0, 1.0, 2.0, 3.0, f64::INFINITY], &[1.0; 5], 2),
            Err(FocusError::NonFiniteSample { index: 4, .. })
        ));
        assert!(matches!(
            ChebyshevFit::fit(&[0.0, 1.0], &[1.0], 0),
            Err(FocusError::LengthMismatch { .. })
        ));
    }
}
