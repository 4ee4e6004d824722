//! Focus curves: a metric sampled against z, its peak, and whether that peak can be trusted.

use std::fmt;

use crate::error::{FocusError, Result};

/// One sample of a focus curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurvePoint {
    /// Stage height in µm.
    pub z_um: f64,
    /// Metric value at that height.
    pub value: f64,
    /// When the sample was taken, in seconds on the procedure's clock, if known.
    pub t_s: Option<f64>,
}

impl CurvePoint {
    /// A sample without a timestamp.
    pub fn new(z_um: f64, value: f64) -> Self {
        Self {
            z_um,
            value,
            t_s: None,
        }
    }
}

/// A focus curve: finite samples sorted by z (the sweep direction is not kept here).
#[derive(Debug, Clone, PartialEq)]
pub struct FocusCurve {
    points: Vec<CurvePoint>,
}

/// Samples needed before a curve can be analysed.
pub const MIN_CURVE_SAMPLES: usize = 5;

impl FocusCurve {
    /// Validates (finite z and values, at least 2 samples, a non-zero z span) and sorts by z.
    pub fn new(mut points: Vec<CurvePoint>) -> Result<Self> {
        if points.len() < 2 {
            return Err(FocusError::TooFewSamples {
                what: "a focus curve",
                needed: 2,
                got: points.len(),
            });
        }
        if let Some((index, p)) = points
            .iter()
            .enumerate()
            .find(|(_, p)| !p.z_um.is_finite() || !p.value.is_finite())
        {
            return Err(FocusError::NonFiniteSample {
                index,
                z_um: p.z_um,
                value: p.value,
            });
        }
        points.sort_by(|a, b| a.z_um.total_cmp(&b.z_um));
        let span_um = points[points.len() - 1].z_um - points[0].z_um;
        if span_um <= 0.0 {
            return Err(FocusError::DegenerateRange { span_um });
        }
        Ok(Self { points })
    }

    /// Builds a curve from parallel z and value slices.
    pub fn from_xy(z_um: &[f64], values: &[f64]) -> Result<Self> {
        if z_um.len() != values.len() {
            return Err(FocusError::LengthMismatch {
                left: z_um.len(),
                right: values.len(),
            });
        }
        Self::new(
            z_um.iter()
                .zip(values)
                .map(|(&z, &v)| CurvePoint::new(z, v))
                .collect(),
        )
    }

    /// The samples, sorted by z.
    pub fn points(&self) -> &[CurvePoint] {
        &self.points
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Always false: a curve has at least two samples.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Lowest and highest z.
    pub fn z_range_um(&self) -> (f64, f64) {
        (self.points[0].z_um, self.points[self.points.len() - 1].z_um)
    }

    /// Linear interpolation at `z_um`; `None` outside the sampled range.
    pub fn interpolate(&self, z_um: f64) -> Option<f64> {
        let (lo, hi) = self.z_range_um();
        if !(lo..=hi).contains(&z_um) {
            return None;
        }
        let i = self.points.partition_point(|p| p.z_um < z_um);
        if i == 0 {
            return Some(self.points[0].value);
        }
        let (a, b) = (self.points[i - 1], self.points[i]);
        let dz = b.z_um - a.z_um;
        Some(if dz > 0.0 {
            a.value + (b.value - a.value) * (z_um - a.z_um) / dz
        } else {
            b.value
        })
    }

    fn values(&self) -> impl Iterator<Item = f64> + '_ {
        self.points.iter().map(|p| p.value)
    }

    fn argmax(&self) -> usize {
        // First maximum, so results do not depend on float ties in iteration order.
        let mut best = 0;
        for (i, p) in self.points.iter().enumerate() {
            if p.value > self.points[best].value {
                best = i;
            }
        }
        best
    }

    fn argmin(&self) -> usize {
        let mut best = 0;
        for (i, p) in self.points.iter().enumerate() {
            if p.value < self.points[best].value {
                best = i;
            }
        }
        best
    }

    /// The highest sample with sub-sample refinements.
    pub fn peak(&self) -> Peak {
        let index = self.argmax();
        let p = self.points[index];
        let neighbours = (index > 0 && index + 1 < self.points.len())
            .then(|| (self.points[index - 1], p, self.points[index + 1]));
        let z_parabola_um = neighbours
            .and_then(|(a, b, c)| vertex((a.z_um, a.value), (b.z_um, b.value), (c.z_um, c.value)));
        let background = self.background();
        let z_gaussian_um = neighbours.and_then(|(a, b, c)| {
            let (ya, yb, yc) = (
                a.value - background,
                b.value - background,
                c.value - background,
            );
            (ya > 0.0 && yb > 0.0 && yc > 0.0)
                .then(|| vertex((a.z_um, ya.ln()), (b.z_um, yb.ln()), (c.z_um, yc.ln())))
                .flatten()
        });
        let z_fit_um = self.gaussian_fit_above_half(index, background);
        Peak {
            index,
            z_sample_um: p.z_um,
            value: p.value,
            z_parabola_um,
            z_gaussian_um,
            z_fit_um,
            z_um: z_fit_um
                .or(z_gaussian_um)
                .or(z_parabola_um)
                .unwrap_or(p.z_um),
        }
    }

    /// Weighted least-squares fit of ln(value − background) by a parabola over the contiguous
    /// samples above half height around `index` (weights y², Guo 2011): exact for a Gaussian,
    /// and it averages noise over the whole top of the peak instead of three samples.
    fn gaussian_fit_above_half(&self, index: usize, background: f64) -> Option<f64> {
        let pts = &self.points;
        let half = background + (pts[index].value - background) / 2.0;
        let mut lo = index;
        while lo > 0 && pts[lo - 1].value > half {
            lo -= 1;
        }
        let mut hi = index;
        while hi + 1 < pts.len() && pts[hi + 1].value > half {
            hi += 1;
        }
        // Both sides must fall below half height inside the range, and enough samples remain.
        if lo == 0 || hi + 1 == pts.len() || hi - lo + 1 < 4 {
            return None;
        }
        let (z0, scale) = (
            pts[index].z_um,
            (pts[hi].z_um - pts[lo].z_um).max(f64::MIN_POSITIVE),
        );
        let (mut m, mut r) = (
            nalgebra::Matrix3::<f64>::zeros(),
            nalgebra::Vector3::<f64>::zeros(),
        );
        for p in &pts[lo..=hi] {
            let y = p.value - background;
            if y <= 0.0 {
                return None;
            }
            let u = (p.z_um - z0) / scale;
            let basis = nalgebra::Vector3::new(1.0, u, u * u);
            let w = y * y;
            m += w * basis * basis.transpose();
            r += w * y.ln() * basis;
        }
        let c = m.lu().solve(&r)?;
        if c[2] >= 0.0 {
            return None;
        }
        let z = z0 + scale * (-c[1] / (2.0 * c[2]));
        (z >= pts[lo].z_um && z <= pts[hi].z_um).then_some(z)
    }

    /// The background level: the lower of the medians of the first and last tenth (≥ 2 samples).
    pub fn background(&self) -> f64 {
        let (low, high) = self.end_levels();
        low.min(high)
    }

    /// Medians of the first and last tenth of the samples (at least two samples each).
    fn end_levels(&self) -> (f64, f64) {
        let k = (self.points.len() / 10).max(2).min(self.points.len());
        let first: Vec<f64> = self.points[..k].iter().map(|p| p.value).collect();
        let last: Vec<f64> = self.points[self.points.len() - k..]
            .iter()
            .map(|p| p.value)
            .collect();
        (median(first), median(last))
    }

    /// A robust estimate of per-sample noise: MAD of second differences, scaled for Gaussian noise.
    pub fn noise(&self) -> f64 {
        let v: Vec<f64> = self.values().collect();
        if v.len() < 3 {
            return 0.0;
        }
        let d2: Vec<f64> = v
            .windows(3)
            .map(|w| (w[0] - 2.0 * w[1] + w[2]).abs())
            .collect();
        // For i.i.d. noise σ, the second difference has σ√6; MAD/0.6745 estimates its σ.
        median(d2) / 0.674_489_75 / 6f64.sqrt()
    }

    /// Where the curve crosses `level` walking out from sample `from`, by linear interpolation.
    fn crossings(&self, from: usize, level: f64) -> (Option<f64>, Option<f64>) {
        let pts = &self.points;
        let low = (0..from).rev().find(|&i| pts[i].value < level).map(|i| {
            let (a, b) = (pts[i], pts[i + 1]);
            a.z_um + (level - a.value) / (b.value - a.value) * (b.z_um - a.z_um)
        });
        let high = (from + 1..pts.len())
            .find(|&i| pts[i].value < level)
            .map(|i| {
                let (a, b) = (pts[i - 1], pts[i]);
                a.z_um + (level - a.value) / (b.value - a.value) * (b.z_um - a.z_um)
            });
        (low, high)
    }

    /// Full analysis of the curve's peak against `criteria`.
    pub fn analyse(&self, criteria: &PeakCriteria) -> Result<CurveAnalysis> {
        criteria.validate()?;
        let n = self.points.len();
        if n < MIN_CURVE_SAMPLES {
            return Err(FocusError::TooFewSamples {
                what: "curve analysis",
                needed: MIN_CURVE_SAMPLES,
                got: n,
            });
        }
        let peak = self.peak();
        let background = self.background();
        let noise = self.noise();
        let prominence = peak.value - background;
        let relative_prominence = if background.abs() > 0.0 {
            prominence / background.abs()
        } else {
            f64::INFINITY
        };
        let half_level = background + prominence / 2.0;
        let (half_low, half_high) = self.crossings(peak.index, half_level);
        let fwhm_um = half_low.zip(half_high).map(|(a, b)| b - a);
        let imin = self.argmin();
        let minimum = self.points[imin];
        let (z_lo, z_hi) = self.z_range_um();
        let span_um = z_hi - z_lo;
        let margin = ((n as f64 * criteria.edge_fraction).ceil() as usize).max(1);
        let significant = |height: f64| {
            height > criteria.min_prominence_noise * noise
                && height > criteria.min_relative_prominence * background.abs()
        };

        let verdict =
            if imin >= margin && imin < n - margin && significant(background - minimum.value) {
                PeakVerdict::Inverted {
                    z_min_um: minimum.z_um,
                    depth: background - minimum.value,
                }
            } else if !significant(prominence) {
                PeakVerdict::Absent
            } else if peak.index < margin {
                PeakVerdict::Misshapen(Misshapen::AtRangeEdge { side: Side::Low })
            } else if peak.index >= n - margin {
                PeakVerdict::Misshapen(Misshapen::AtRangeEdge { side: Side::High })
            } else if let (Some(a), Some(b)) = (half_low, half_high) {
                let above = self
                    .points
                    .iter()
                    .filter(|p| p.z_um >= a && p.z_um <= b)
                    .count();
                let fwhm = b - a;
                // The tallest sample beyond one FWHM of either half-height crossing.
                let second = self
                    .points
                    .iter()
                    .filter(|p| p.z_um < a - fwhm || p.z_um > b + fwhm)
                    .max_by(|p, q| p.value.total_cmp(&q.value));
                if above < criteria.min_samples_above_half {
                    PeakVerdict::Misshapen(Misshapen::TooNarrow {
                        samples_above_half: above,
                    })
                } else if fwhm > criteria.max_fwhm_fraction * span_um {
                    PeakVerdict::Misshapen(Misshapen::TooBroad { fwhm_um: fwhm })
                } else if let Some(s) = second
                    .filter(|s| s.value - background > criteria.max_secondary_ratio * prominence)
                {
                    PeakVerdict::Misshapen(Misshapen::SecondaryPeak {
                        z_um: s.z_um,
                        ratio: (s.value - background) / prominence,
                    })
                } else {
                    PeakVerdict::Clear
                }
            } else {
                let side = if half_low.is_none() {
                    Side::Low
                } else {
                    Side::High
                };
                PeakVerdict::Misshapen(Misshapen::NoFallOff { side })
            };

        Ok(CurveAnalysis {
            peak,
            background,
            prominence,
            relative_prominence,
            noise,
            fwhm_um,
            half_max_low_um: half_low,
            half_max_high_um: half_high,
            minimum: minimum.z_um,
            verdict,
        })
    }

    /// Sun et al. 2004's criteria of this curve given the true focus.
    pub fn sun_criteria(&self, true_focus_um: f64) -> Result<SunCriteria> {
        if !true_focus_um.is_finite() {
            return Err(FocusError::InvalidParameter {
                name: "true_focus_um",
                reason: "must be finite".into(),
            });
        }
        let n = self.points.len();
        if n < 3 {
            return Err(FocusError::TooFewSamples {
                what: "Sun criteria",
                needed: 3,
                got: n,
            });
        }
        let peak = self.peak();
        let pts = &self.points;
        let mut lo = peak.index;
        while lo > 0 && pts[lo - 1].value < pts[lo].value {
            lo -= 1;
        }
        let mut hi = peak.index;
        while hi + 1 < n && pts[hi + 1].value < pts[hi].value {
            hi += 1;
        }
        let false_maxima = (1..n - 1)
            .filter(|&i| i != peak.index)
            .filter(|&i| pts[i].value > pts[i - 1].value && pts[i].value > pts[i + 1].value)
            .count();
        let (w_lo, w_hi) = self.crossings(peak.index, peak.value / 2.0);
        let noise = FocusCurve {
            points: pts[lo..=hi].to_vec(),
        }
        .noise();
        Ok(SunCriteria {
            accuracy_um: (peak.z_um - true_focus_um).abs(),
            range_um: pts[hi].z_um - pts[lo].z_um,
            false_maxima,
            width_um: w_lo.zip(w_hi).map(|(l, h)| h - l),
            noise_level: if peak.value != 0.0 {
                noise / peak.value.abs()
            } else {
                0.0
            },
        })
    }
}

/// Vertex of the parabola through three points; `None` if they are collinear or the vertex
/// falls outside their z span (no local extremum there).
fn vertex(a: (f64, f64), b: (f64, f64), c: (f64, f64)) -> Option<f64> {
    let (x1, y1) = a;
    let (x2, y2) = b;
    let (x3, y3) = c;
    let denom = (x1 - x2) * (x1 - x3) * (x2 - x3);
    if denom == 0.0 {
        return None;
    }
    let ca = (x3 * (y2 - y1) + x2 * (y1 - y3) + x1 * (y3 - y2)) / denom;
    let cb = (x3 * x3 * (y1 - y2) + x2 * x2 * (y3 - y1) + x1 * x1 * (y2 - y3)) / denom;
    if ca == 0.0 {
        return None;
    }
    let xv = -cb / (2.0 * ca);
    (xv >= x1.min(x3) && xv <= x1.max(x3) && xv.is_finite()).then_some(xv)
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        (v[m - 1] + v[m]) / 2.0
    }
}

/// The highest sample of a curve and its sub-sample position estimates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    /// Index of the highest sample (in z order).
    pub index: usize,
    /// z of the highest sample.
    pub z_sample_um: f64,
    /// Value of the highest sample.
    pub value: f64,
    /// Vertex of the parabola through the peak and its neighbours.
    pub z_parabola_um: Option<f64>,
    /// Vertex of the parabola through the logarithms above background (exact for a Gaussian).
    pub z_gaussian_um: Option<f64>,
    /// Centre of a weighted Gaussian fit over all samples above half height (noise-robust).
    pub z_fit_um: Option<f64>,
    /// The best estimate: the fit, else the 3-point Gaussian, else the parabola, else the sample.
    pub z_um: f64,
}

/// Thresholds of the "sufficiently tall, narrow peak" test.
#[derive(Debug, Clone, PartialEq)]
pub struct PeakCriteria {
    /// A peak (or a dip) must rise this many noise σ above the background.
    pub min_prominence_noise: f64,
    /// …and this fraction of the background level.
    pub min_relative_prominence: f64,
    /// Fraction of the samples at each end where a maximum counts as "at the range edge".
    pub edge_fraction: f64,
    /// Largest FWHM, as a fraction of the sampled z span.
    pub max_fwhm_fraction: f64,
    /// Fewest samples at or above half height (fewer is a spike, e.g. a capture failure).
    pub min_samples_above_half: usize,
    /// Largest height of a secondary maximum outside the main peak, relative to the main one.
    pub max_secondary_ratio: f64,
}

impl Default for PeakCriteria {
    fn default() -> Self {
        Self {
            min_prominence_noise: 6.0,
            min_relative_prominence: 0.02,
            edge_fraction: 0.05,
            max_fwhm_fraction: 0.5,
            min_samples_above_half: 3,
            max_secondary_ratio: 0.5,
        }
    }
}

impl PeakCriteria {
    fn validate(&self) -> Result<()> {
        let checks: [(&'static str, bool); 5] = [
            ("min_prominence_noise", self.min_prominence_noise >= 0.0),
            (
                "min_relative_prominence",
                self.min_relative_prominence >= 0.0,
            ),
            ("edge_fraction", (0.0..0.5).contains(&self.edge_fraction)),
            ("max_fwhm_fraction", self.max_fwhm_fraction > 0.0),
            ("max_secondary_ratio", self.max_secondary_ratio > 0.0),
        ];
        for (name, ok) in checks {
            if !ok {
                return Err(FocusError::InvalidParameter {
                    name,
                    reason: "out of range".into(),
                });
            }
        }
        Ok(())
    }
}

/// Which side of the peak (in z).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Below the peak.
    Low,
    /// Above the peak.
    High,
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::Low => "low",
            Side::High => "high",
        })
    }
}

/// Why a peak that is there cannot be trusted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Misshapen {
    /// The maximum is at one end of the sampled range: the real peak may lie beyond it.
    AtRangeEdge {
        /// Which end.
        side: Side,
    },
    /// The curve never falls to half height on one side within the range.
    NoFallOff {
        /// Which side.
        side: Side,
    },
    /// Too few samples above half height: a spike, such as a capture failure.
    TooNarrow {
        /// Samples at or above half height.
        samples_above_half: usize,
    },
    /// Wider than the criteria allow for the sampled range.
    TooBroad {
        /// The measured FWHM.
        fwhm_um: f64,
    },
    /// Another maximum far from the main one, nearly as tall.
    SecondaryPeak {
        /// Where it is.
        z_um: f64,
        /// Its height above background relative to the main peak's.
        ratio: f64,
    },
}

impl fmt::Display for Misshapen {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Misshapen::AtRangeEdge { side } => write!(f, "maximum at the {side} end of the range"),
            Misshapen::NoFallOff { side } => {
                write!(f, "does not fall to half height on the {side} side")
            }
            Misshapen::TooNarrow { samples_above_half } => {
                write!(
                    f,
                    "spike: only {samples_above_half} samples above half height"
                )
            }
            Misshapen::TooBroad { fwhm_um } => write!(f, "too broad: FWHM {fwhm_um:.1} µm"),
            Misshapen::SecondaryPeak { z_um, ratio } => write!(
                f,
                "secondary peak at {z_um:.1} µm, {:.0}% of the main one",
                ratio * 100.0
            ),
        }
    }
}

/// The outcome of the tall-narrow-peak test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PeakVerdict {
    /// One tall, narrow peak inside the range.
    Clear,
    /// Nothing rises significantly above the background.
    Absent,
    /// A peak is there but its shape is wrong.
    Misshapen(Misshapen),
    /// A significant minimum inside the range where a peak should be (sparse samples, JPEG size).
    Inverted {
        /// Where the minimum is.
        z_min_um: f64,
        /// How far it dips below the background.
        depth: f64,
    },
}

impl fmt::Display for PeakVerdict {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PeakVerdict::Clear => f.write_str("clear peak"),
            PeakVerdict::Absent => f.write_str("no peak above background"),
            PeakVerdict::Misshapen(why) => write!(f, "misshapen peak: {why}"),
            PeakVerdict::Inverted { z_min_um, .. } => {
                write!(
                    f,
                    "inverted: minimum at {z_min_um:.2} µm where a peak should be"
                )
            }
        }
    }
}

/// Everything the tall-narrow-peak test measured.
#[derive(Debug, Clone, PartialEq)]
pub struct CurveAnalysis {
    /// The peak and its refinements.
    pub peak: Peak,
    /// Background level (lower end median).
    pub background: f64,
    /// Peak value minus background.
    pub prominence: f64,
    /// Prominence relative to the background level.
    pub relative_prominence: f64,
    /// Robust per-sample noise σ.
    pub noise: f64,
    /// Full width at half height above background, if both crossings exist.
    pub fwhm_um: Option<f64>,
    /// Half-height crossing below the peak.
    pub half_max_low_um: Option<f64>,
    /// Half-height crossing above the peak.
    pub half_max_high_um: Option<f64>,
    /// z of the lowest sample.
    pub minimum: f64,
    /// The verdict.
    pub verdict: PeakVerdict,
}

/// Sun et al. 2004's figures of merit for a focus curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SunCriteria {
    /// |estimated peak − true focus| in µm.
    pub accuracy_um: f64,
    /// Distance between the local minima nearest the global maximum, in µm.
    pub range_um: f64,
    /// Local maxima other than the global one.
    pub false_maxima: usize,
    /// Width at 50 % of the maximum value, if the curve falls that far on both sides.
    pub width_um: Option<f64>,
    /// Noise σ between those minima relative to the peak value.
    pub noise_level: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gaussian(z: f64, centre: f64, sigma: f64, amp: f64, bg: f64) -> f64 {
        bg + amp * (-(z - centre).powi(2) / (2.0 * sigma * sigma)).exp()
    }

    fn sampled(centre: f64, step: f64, n: usize, f: impl Fn(f64) -> f64) -> FocusCurve {
        let z: Vec<f64> = (0..n)
            .map(|i| i as f64 * step - (n / 2) as f64 * step + centre)
            .collect();
        let v: Vec<f64> = z.iter().map(|&z| f(z)).collect();
        FocusCurve::from_xy(&z, &v).unwrap()
    }

    #[test]
    fn bad_curves_are_typed_errors() {
        assert!(matches!(
            FocusCurve::from_xy(&[0.0, 1.0], &[1.0]),
            Err(FocusError::LengthMismatch { .. })
        ));
        assert!(matches!(
            FocusCurve::from_xy(&[0.0, f64::NAN], &[1.0, 2.0]),
            Err(FocusError::NonFiniteSample { index: 1, .. })
        ));
        assert!(matches!(
            FocusCurve::from_xy(&[2.0, 2.0, 2.0], &[1.0, 2.0, 3.0]),
            Err(FocusError::DegenerateRange { .. })
        ));
        let short = FocusCurve::from_xy(&[0.0, 1.0, 2.0], &[1.0, 2.0, 1.0]).unwrap();
        assert!(matches!(
            short.analyse(&PeakCriteria::default()),
            Err(FocusError::TooFewSamples { .. })
        ));
    }

    #[test]
    fn interpolation_is_linear_inside_and_none_outside() {
        let c = FocusCurve::from_xy(&[0.0, 2.0, 4.0], &[0.0, 10.0, 0.0]).unwrap();
        assert_eq!(c.interpolate(1.0), Some(5.0));
        assert_eq!(c.interpolate(4.0), Some(0.0));
        assert_eq!(c.interpolate(4.1), None);
    }

    #[test]
    fn clean_gaussian_is_clear_with_right_fwhm() {
        let sigma = 25.0 / 2.354_820_045;
        let c = sampled(3.3, 1.0, 151, |z| gaussian(z, 3.3, sigma, 50.0, 100.0));
        let a = c.analyse(&PeakCriteria::default()).unwrap();
        assert_eq!(a.verdict, PeakVerdict::Clear);
        let fwhm = a.fwhm_um.unwrap();
        assert!((fwhm - 25.0).abs() < 0.1, "{fwhm}");
        assert!((a.peak.z_um - 3.3).abs() < 1e-6, "{}", a.peak.z_um);
    }
}
