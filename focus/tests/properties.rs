//! Properties of the focus science on synthetic data with known answers.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_focus::{
    ChebyshevFit, FocusCurve, GreyImage, LagMethod, LagSearch, Metric, Misshapen, PeakCriteria,
    PeakVerdict, TurningKind, curve_lag,
};
use proptest::prelude::*;

/// A small deterministic generator (xorshift64*) with Gaussian samples, for noise in tests.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
}

/// A textured grey image: dark discs with pale centres (blood-cell-like) plus fine noise.
fn textured(seed: u64, w: usize, h: usize) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let mut img = vec![220.0f32; w * h];
    for _ in 0..12 {
        let (cx, cy, r) = (
            rng.uniform() * w as f64,
            rng.uniform() * h as f64,
            3.0 + rng.uniform() * 6.0,
        );
        for y in 0..h {
            for x in 0..w {
                let d = ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)).sqrt();
                if d < r {
                    img[y * w + x] -= if d < r / 3.0 { 40.0 } else { 90.0 };
                }
            }
        }
    }
    for p in &mut img {
        *p = (*p + 6.0 * rng.normal() as f32).clamp(0.0, 255.0);
    }
    img
}

/// Separable Gaussian blur with `reflect` borders.
fn blur(img: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let norm: f64 = k.iter().sum();
    let reflect = |i: isize, n: usize| -> usize {
        let n = n as isize;
        let mut i = i;
        loop {
            if i < 0 {
                i = -i - 1;
            } else if i >= n {
                i = 2 * n - i - 1;
            } else {
                return i as usize;
            }
        }
    };
    let pass = |src: &[f32], horizontal: bool| -> Vec<f32> {
        let mut out = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for (j, kv) in k.iter().enumerate() {
                    let o = j as isize - r;
                    let (sx, sy) = if horizontal {
                        (reflect(x as isize + o, w), y)
                    } else {
                        (x, reflect(y as isize + o, h))
                    };
                    acc += kv * f64::from(src[sy * w + sx]);
                }
                out[y * w + x] = (acc / norm) as f32;
            }
        }
        out
    };
    pass(&pass(img, true), false)
}

fn jpeg_size(img: &[f32], w: usize, h: usize) -> usize {
    let bytes: Vec<u8> = img
        .iter()
        .map(|&v| v.round().clamp(0.0, 255.0) as u8)
        .collect();
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 75)
        .encode(&bytes, w as u16, h as u16, jpeg_encoder::ColorType::Luma)
        .unwrap();
    out.len()
}

const SIGMAS: [f64; 4] = [0.8, 1.6, 3.2, 6.4];

proptest! {
    // A fixed seed: every run checks the same cases, so a failure reproduces.
    #![proptest_config(ProptestConfig {
        cases: 12,
        rng_seed: proptest::test_runner::RngSeed::Fixed(20261212),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn every_metric_decreases_under_increasing_blur(seed in any::<u64>()) {
        let (w, h) = (64, 48);
        let sharp = textured(seed, w, h);
        let series: Vec<Vec<f32>> = std::iter::once(sharp.clone())
            .chain(SIGMAS.iter().map(|&s| blur(&sharp, w, h, s)))
            .collect();
        for m in Metric::ALL {
            let scores: Vec<f64> = series
                .iter()
                .map(|px| {
                    if m.needs_encoded_frame() {
                        jpeg_size(px, w, h) as f64
                    } else {
                        m.score(&GreyImage::new(w, h, px.clone()).unwrap()).unwrap()
                    }
                })
                .collect();
            for pair in scores.windows(2) {
                prop_assert!(pair[1] < pair[0], "{m} not decreasing under blur: {scores:?}");
            }
        }
    }

    #[test]
    fn chebyshev_recovers_a_quartic_and_its_turning_points(
        lo in -50.0f64..50.0, span in 2.0f64..40.0, n in 9usize..40,
        f1 in 0.1f64..0.3, f2 in 0.4f64..0.6, f3 in 0.7f64..0.9, c in -5.0f64..5.0,
    ) {
        // p'(z) = −(z−r1)(z−r2)(z−r3): maxima at r1 and r3, a minimum at r2.
        let (r1, r2, r3) = (lo + f1 * span, lo + f2 * span, lo + f3 * span);
        let (s1, s2, s3) = (r1 + r2 + r3, r1 * r2 + r1 * r3 + r2 * r3, r1 * r2 * r3);
        let p = |z: f64| -(z.powi(4) / 4.0 - s1 * z.powi(3) / 3.0 + s2 * z * z / 2.0 - s3 * z) + c;
        let z: Vec<f64> = (0..n).map(|i| lo + span * i as f64 / (n - 1) as f64).collect();
        let v: Vec<f64> = z.iter().map(|&z| p(z)).collect();
        let fit = ChebyshevFit::fit(&z, &v, 4).unwrap();
        let scale = v.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1.0);
        prop_assert!(fit.residual_rms() < 1e-9 * scale);
        for i in 0..50 {
            let zz = lo + span * i as f64 / 49.0;
            prop_assert!((fit.eval(zz) - p(zz)).abs() < 1e-8 * scale);
            let d = -(zz - r1) * (zz - r2) * (zz - r3);
            prop_assert!((fit.derivative(zz) - d).abs() < 1e-6 * scale / span);
        }
        let tps = fit.turning_points();
        prop_assert_eq!(tps.len(), 3, "{:?}", tps);
        for (tp, (r, kind)) in tps.iter().zip([(r1, TurningKind::Maximum), (r2, TurningKind::Minimum), (r3, TurningKind::Maximum)]) {
            prop_assert!((tp.z_um - r).abs() < 1e-6 * span, "{:?} vs {}", tp, r);
            prop_assert_eq!(tp.kind, kind);
        }
        let max = fit.maximum();
        prop_assert!(max.interior);
        let highest = if p(r1) >= p(r3) { r1 } else { r3 };
        prop_assert!((max.z_um - highest).abs() < 1e-6 * span);
    }

    #[test]
    fn peak_refinement_on_sampled_gaussians(offset in -0.5f64..0.5, sigma in 3.0f64..20.0, step in 0.5f64..3.0, bg in 0.0f64..500.0) {
        let centre = offset * step;
        let n = (12.0 * sigma / step) as usize | 1;
        let z: Vec<f64> = (0..n).map(|i| (i as f64 - (n / 2) as f64) * step).collect();
        let v: Vec<f64> = z.iter().map(|z| bg + 100.0 * (-(z - centre).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
        let peak = FocusCurve::from_xy(&z, &v).unwrap().peak();
        // Log-parabola above background is exact for a Gaussian; the plain parabola is biased
        // towards the sample but stays within a tenth of a step for σ ≥ 1 step.
        prop_assert!((peak.z_gaussian_um.unwrap() - centre).abs() < 1e-6, "{:?}", peak);
        prop_assert!((peak.z_parabola_um.unwrap() - centre).abs() < 0.1 * step, "{:?}", peak);
        if sigma / step >= 2.0 {
            // At least four samples above half height: the least-squares fit applies.
            prop_assert!((peak.z_fit_um.unwrap() - centre).abs() < 1e-6, "{:?}", peak);
        }
        prop_assert!((peak.z_um - centre).abs() < 1e-6);
    }

    #[test]
    fn inverted_fires_on_a_dip_and_not_on_a_clean_peak(seed in any::<u64>(), centre in -30.0f64..30.0) {
        let mut rng = Rng::new(seed);
        let z: Vec<f64> = (0..151).map(|i| i as f64 - 75.0).collect();
        let shape = |z: f64| (-(z - centre).powi(2) / (2.0 * 10.0f64.powi(2))).exp();
        let peak: Vec<f64> = z.iter().map(|&z| 1000.0 + 300.0 * shape(z) + 5.0 * rng.normal()).collect();
        let dip: Vec<f64> = z.iter().map(|&z| 1000.0 - 300.0 * shape(z) + 5.0 * rng.normal()).collect();
        let criteria = PeakCriteria::default();
        let a = FocusCurve::from_xy(&z, &peak).unwrap().analyse(&criteria).unwrap();
        prop_assert_eq!(a.verdict, PeakVerdict::Clear);
        prop_assert!((a.peak.z_um - centre).abs() < 1.0, "{:?}", a.peak);
        let b = FocusCurve::from_xy(&z, &dip).unwrap().analyse(&criteria).unwrap();
        match b.verdict {
            PeakVerdict::Inverted { z_min_um, .. } => prop_assert!((z_min_um - centre).abs() < 5.0),
            other => prop_assert!(false, "dip judged {other}"),
        }
    }

    #[test]
    fn lag_is_recovered_from_shifted_noisy_curves(seed in any::<u64>(), lag in -8.0f64..8.0) {
        let mut rng = Rng::new(seed);
        let f = |z: f64| 1000.0 + 400.0 * (-(z - 3.0).powi(2) / (2.0 * 10.6f64.powi(2))).exp();
        let za: Vec<f64> = (0..151).map(|i| i as f64 - 75.0).collect();
        let va: Vec<f64> = za.iter().map(|&z| f(z) + 3.0 * rng.normal()).collect();
        let reference = FocusCurve::from_xy(&za, &va).unwrap();

        // A whole second sweep, shifted: normalised cross-correlation.
        let zb: Vec<f64> = (0..121).map(|i| i as f64 * 0.8 - 50.0).collect();
        let vb: Vec<f64> = zb.iter().map(|&z| f(z - lag) + 3.0 * rng.normal()).collect();
        let search = LagSearch { max_lag_um: 15.0, min_overlap_um: 40.0, method: LagMethod::Correlation };
        let got = curve_lag(&reference, &FocusCurve::from_xy(&zb, &vb).unwrap(), &search).unwrap();
        prop_assert!((got.lag_um - lag).abs() < 0.3, "correlation: {:?} vs {}", got, lag);
        prop_assert!(got.correlation > 0.95);

        // The smart stack's short second curve on the steep part of the rising flank (on the
        // flat foot of the peak no method can tell a lag): absolute levels.
        let zc: Vec<f64> = (0..40).map(|i| i as f64 * 0.5 - 22.0).collect();
        let vc: Vec<f64> = zc.iter().map(|&z| f(z - lag) + 3.0 * rng.normal()).collect();
        let search = LagSearch { max_lag_um: 15.0, min_overlap_um: 10.0, method: LagMethod::SquaredDifference };
        let got = curve_lag(&reference, &FocusCurve::from_xy(&zc, &vc).unwrap(), &search).unwrap();
        prop_assert!((got.lag_um - lag).abs() < 0.5, "flank: {:?} vs {}", got, lag);
    }
}

fn curve(f: impl Fn(f64) -> f64) -> FocusCurve {
    let z: Vec<f64> = (0..151).map(|i| i as f64 - 75.0).collect();
    let v: Vec<f64> = z.iter().map(|&z| f(z)).collect();
    FocusCurve::from_xy(&z, &v).unwrap()
}

fn bump(z: f64, c: f64, s: f64) -> f64 {
    (-(z - c).powi(2) / (2.0 * s * s)).exp()
}

#[test]
fn misshapen_and_absent_verdicts_say_why() {
    let crit = PeakCriteria::default();
    let wobble = |z: f64| (z * 1.7).sin() * 2.0;
    let verdict = |f: &dyn Fn(f64) -> f64| curve(f).analyse(&crit).unwrap().verdict;

    assert_eq!(verdict(&|z| 1000.0 + wobble(z)), PeakVerdict::Absent);
    assert_eq!(
        verdict(&|z| 1000.0 + wobble(z) + if z == 20.0 { 500.0 } else { 0.0 }),
        PeakVerdict::Misshapen(Misshapen::TooNarrow {
            samples_above_half: 1
        })
    );
    assert!(matches!(
        verdict(&|z| 1000.0 + wobble(z) + 300.0 * bump(z, 80.0, 10.0)),
        PeakVerdict::Misshapen(Misshapen::AtRangeEdge { .. })
    ));
    assert!(matches!(
        verdict(&|z| 1000.0 + wobble(z) + 300.0 * bump(z, -20.0, 6.0) + 250.0 * bump(z, 45.0, 6.0)),
        PeakVerdict::Misshapen(Misshapen::SecondaryPeak { .. })
    ));
    let broad = verdict(&|z| 1000.0 + wobble(z) + 300.0 * bump(z, 0.0, 60.0));
    assert!(
        matches!(broad, PeakVerdict::Misshapen(Misshapen::TooBroad { .. })),
        "{broad:?}"
    );
    let clear = curve(|z| 1000.0 + wobble(z) + 300.0 * bump(z, 5.0, 10.6))
        .analyse(&crit)
        .unwrap();
    assert_eq!(clear.verdict, PeakVerdict::Clear);
    assert!(clear.verdict.to_string().contains("clear"));
}

#[test]
fn sun_criteria_of_a_known_curve() {
    // Zero background, σ = 10: width at half maximum 23.548 µm; one false maximum at +50.
    let c = curve(|z| 100.0 * bump(z, 2.0, 10.0) + 10.0 * bump(z, 50.0, 3.0));
    let s = c.sun_criteria(0.0).unwrap();
    assert!((s.accuracy_um - 2.0).abs() < 1e-6, "{s:?}");
    assert!((s.width_um.unwrap() - 23.548).abs() < 0.05, "{s:?}");
    assert_eq!(s.false_maxima, 1);
    // The minima nearest the peak: the left end, and the valley before the bump at +50.
    assert!(s.range_um > 75.0 && s.range_um < 125.0, "{s:?}");
    assert!(s.noise_level < 1e-3);
}
