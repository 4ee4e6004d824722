//! The simulated microscope reproduces the paper's observations (default blood scenario, 100×).

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_focus::{FocusCurve, GreyImage, Metric, PeakCriteria, PeakVerdict};
use bloodscan_microscope::hardware::{Camera, HardwareError, Resolution, Stage, Steps3};
use bloodscan_sim::scenario::{SampleKind, Scenario};
use bloodscan_sim::{SimMicroscope, zseries};

/// A number read off one z-series row.
type RowMetric = dyn Fn(&zseries::ZSeriesRow) -> f64;

fn series(
    scenario: Scenario,
    heights: &[f64],
    still: Resolution,
) -> (Vec<zseries::ZSeriesRow>, Vec<Vec<u8>>) {
    let microscope = SimMicroscope::new(scenario);
    let mut stills = Vec::new();
    let rows = zseries::run(&microscope, heights, still, |_, _, jpeg| {
        stills.push(jpeg.to_vec());
        Ok(())
    })
    .unwrap();
    (rows, stills)
}

fn curve(rows: &[zseries::ZSeriesRow], value: impl Fn(&zseries::ZSeriesRow) -> f64) -> FocusCurve {
    let z: Vec<f64> = rows.iter().map(|r| r.z_um).collect();
    let v: Vec<f64> = rows.iter().map(value).collect();
    FocusCurve::from_xy(&z, &v).unwrap()
}

#[test]
fn jpeg_size_peaks_at_focus_with_the_papers_width_and_falls_to_background() {
    let heights = zseries::heights(-100.0, 100.0, 2.0).unwrap();
    let (rows, _) = series(
        Scenario::default_blood(),
        &heights,
        Resolution::new(320, 240),
    );
    let c = curve(&rows, |r| r.jpeg_size_bytes as f64);
    let a = c.analyse(&PeakCriteria::default()).unwrap();
    assert_eq!(a.verdict, PeakVerdict::Clear, "{a:?}");
    let dof = Scenario::default_blood().optics.depth_of_field_um();
    assert!(
        a.peak.z_um.abs() <= dof,
        "peak at {} µm, depth of field {dof} µm",
        a.peak.z_um
    );
    let fwhm = a.fwhm_um.unwrap();
    assert!((15.0..=40.0).contains(&fwhm), "FWHM {fwhm} µm (paper ~25)");
    // Beyond ±100 µm the curve is within a tenth of the peak's height of its background.
    for r in rows.iter().filter(|r| r.z_um.abs() >= 95.0) {
        assert!(
            (r.jpeg_size_bytes as f64 - a.background) < 0.1 * a.prominence,
            "{r:?} vs {a:?}"
        );
    }
}

#[test]
fn a_stack_centred_on_focus_is_sharpest_in_the_middle_beyond_frame_noise() {
    // Five repeats at each end and at the centre of a 9 × 0.5 µm stack.
    let heights: Vec<f64> = [-2.0, 0.0, 2.0].iter().flat_map(|&z| [z; 5]).collect();
    let (rows, _) = series(Scenario::default_blood(), &heights, Resolution::DOWNSAMPLED);
    let stats = |z: f64, f: &RowMetric| {
        let v: Vec<f64> = rows
            .iter()
            .filter(|r| r.requested_z_um == z)
            .map(f)
            .collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt();
        (mean, sd)
    };
    let metrics: [(&str, &RowMetric); 2] = [
        ("still JPEG size", &|r| r.still_jpeg_size_bytes as f64),
        ("binned Laplacian", &|r| r.laplacian_binned),
    ];
    for (name, f) in metrics {
        let (centre, sd_c) = stats(0.0, f);
        for end in [-2.0, 2.0] {
            let (m, sd) = stats(end, f);
            let noise = sd.max(sd_c).max(1e-9);
            assert!(
                centre - m > 5.0 * noise,
                "{name}: centre {centre} vs {end} µm {m} (frame noise {noise})"
            );
        }
    }
}

#[test]
fn a_sparse_sample_inverts_the_jpeg_curve_while_the_laplacian_peaks() {
    let mut scenario = Scenario::default_blood();
    scenario.sample.kind = SampleKind::Edge;
    let heights = zseries::heights(-60.0, 60.0, 2.0).unwrap();
    let (rows, _) = series(scenario, &heights, Resolution::DOWNSAMPLED);
    let jpeg = curve(&rows, |r| r.jpeg_size_bytes as f64)
        .analyse(&PeakCriteria::default())
        .unwrap();
    match jpeg.verdict {
        PeakVerdict::Inverted { z_min_um, .. } => {
            assert!(z_min_um.abs() <= 3.0, "minimum at {z_min_um}")
        }
        other => panic!("JPEG curve of an edge judged {other}"),
    }
    let lap = curve(&rows, |r| r.laplacian_binned)
        .analyse(&PeakCriteria::default())
        .unwrap();
    assert!(lap.peak.z_um.abs() <= 2.0, "{:?}", lap.peak);
    assert!(lap.prominence > 5.0 * lap.background, "{lap:?}");
}

#[test]
fn capture_failures_give_the_full_resolution_laplacian_false_peaks_only() {
    let mut scenario = Scenario::default_blood();
    scenario.camera.capture_failure_rate = 0.35;
    scenario.seed = 3;
    let heights = zseries::heights(-24.0, 24.0, 3.0).unwrap();
    let (rows, stills) = series(scenario, &heights, Resolution::FULL);
    let z: Vec<f64> = rows.iter().map(|r| r.z_um).collect();
    let score = |m: Metric, bin: usize| -> Vec<f64> {
        stills
            .iter()
            .map(|j| m.score_jpeg(j, bin).unwrap())
            .collect()
    };
    let full = score(Metric::Laplacian, 1);
    let binned = score(Metric::Laplacian, 4);
    let size = score(Metric::JpegSize, 1);
    // As in the paper: the glitches dominate the full-resolution 3×3 Laplacian, whose highest
    // value lands on a failed frame far from focus; binning and JPEG size still peak at focus.
    let argmax = |v: &[f64]| (0..v.len()).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap();
    assert!(
        z[argmax(&full)].abs() > 6.0,
        "full-res Laplacian peaks at {} µm: {full:?}",
        z[argmax(&full)]
    );
    for (name, v) in [("binned Laplacian", &binned), ("JPEG size", &size)] {
        let i = argmax(v);
        assert!(z[i].abs() <= 3.0, "{name} peaks at {} µm: {v:?}", z[i]);
        let elsewhere = (0..v.len())
            .filter(|&k| z[k].abs() > 6.0)
            .map(|k| v[k])
            .fold(f64::MIN, f64::max);
        assert!(
            v[i] > 1.5 * elsewhere || name == "JPEG size",
            "{name}: focus {} vs elsewhere {elsewhere}",
            v[i]
        );
    }
    // JPEG size is barely affected: no local maximum far from focus at all.
    let false_peaks = (1..size.len() - 1)
        .filter(|&i| z[i].abs() > 6.0 && size[i] > size[i - 1] && size[i] > size[i + 1])
        .count();
    assert_eq!(false_peaks, 0, "JPEG size {size:?}");
}

#[test]
fn a_direction_reversal_loses_the_backlash_and_the_same_moves_without_one_do_not() {
    let mut scenario = Scenario::default_blood();
    scenario.stage.backlash_steps = Some([150.0, 120.0, 137.0]);
    scenario.stage.position_noise_um = 0.0;
    let microscope = SimMicroscope::new(scenario);
    let (mut stage, truth) = (microscope.stage(), microscope.truth());
    let step = truth.step_um();
    for (axis, backlash) in [(0usize, 150.0), (1, 120.0), (2, 137.0)] {
        let unit = |n: i64| match axis {
            0 => Steps3::new(n, 0, 0),
            1 => Steps3::new(0, n, 0),
            _ => Steps3::z(n),
        };
        stage.move_by(unit(1000), 60.0).unwrap();
        let a = truth.physical_um()[axis];
        stage.move_by(unit(500), 60.0).unwrap();
        let b = truth.physical_um()[axis];
        assert!(
            (b - a - 500.0 * step[axis]).abs() < 1e-9,
            "same direction lost {} steps",
            500.0 - (b - a) / step[axis]
        );
        stage.move_by(unit(-500), 60.0).unwrap();
        let c = truth.physical_um()[axis];
        let lost = 500.0 - (b - c) / step[axis];
        assert!(
            (lost - backlash).abs() < 1e-6,
            "axis {axis}: reversal lost {lost} steps, configured {backlash}"
        );
    }
}

#[test]
fn moves_beyond_the_travel_are_refused_and_leave_the_stage_unchanged() {
    let microscope = SimMicroscope::new(Scenario::default_blood());
    let mut stage = microscope.stage();
    let before = (stage.position().unwrap(), microscope.truth().physical_um());
    let err = stage.start_move_to(Steps3::new(70_000, 0, 0)).unwrap_err();
    assert!(matches!(err, HardwareError::OutOfTravel { .. }), "{err}");
    assert_eq!(stage.position().unwrap(), before.0);
    assert_eq!(microscope.truth().physical_um(), before.1);
}

#[test]
fn driving_the_objective_into_the_slide_is_an_error_and_counted() {
    let microscope = SimMicroscope::new(Scenario::default_blood());
    let mut stage = microscope.stage();
    let err = stage.move_by(Steps3::z(10_000), 60.0).unwrap_err();
    assert!(matches!(err, HardwareError::Collision { .. }), "{err}");
    assert_eq!(microscope.truth().collisions(), 1);
    let strike = Scenario::default_blood().stage.strike_above_focus_um;
    assert!((microscope.truth().defocus_um() - strike).abs() < 0.5);
}

#[test]
fn the_same_seed_gives_the_same_frames() {
    let frames = |seed: u64| {
        let mut s = Scenario::default_blood();
        s.seed = seed;
        let m = SimMicroscope::new(s);
        let mut cam = m.camera();
        (0..3)
            .map(|_| cam.next_preview_frame().unwrap().jpeg)
            .collect::<Vec<_>>()
    };
    assert_eq!(frames(11), frames(11));
    assert_ne!(frames(11), frames(12));
    let grey = GreyImage::from_jpeg(&frames(11)[0]).unwrap();
    assert_eq!((grey.width(), grey.height()), (320, 240));
}

#[test]
fn the_40x_objective_peaks_at_focus_too_with_a_broader_curve() {
    // Within the strike height (150 µm above focus).
    let heights = zseries::heights(-120.0, 120.0, 4.0).unwrap();
    let mut dry = Scenario::default_blood();
    dry.optics = bloodscan_sim::scenario::OpticsConfig::dry_40x();
    let dof = dry.optics.depth_of_field_um();
    let (rows40, _) = series(dry, &heights, Resolution::new(320, 240));
    let a40 = curve(&rows40, |r| r.jpeg_size_bytes as f64)
        .analyse(&PeakCriteria::default())
        .unwrap();
    let (rows100, _) = series(
        Scenario::default_blood(),
        &heights,
        Resolution::new(320, 240),
    );
    let a100 = curve(&rows100, |r| r.jpeg_size_bytes as f64)
        .analyse(&PeakCriteria::default())
        .unwrap();
    assert_eq!(a40.verdict, PeakVerdict::Clear, "{a40:?}");
    // 4 µm sampling: the refined peak within a depth of field plus half a micrometre.
    assert!(
        a40.peak.z_um.abs() <= dof + 0.5,
        "40x peak at {} µm (DoF {dof})",
        a40.peak.z_um
    );
    assert!(
        a40.fwhm_um.unwrap() > a100.fwhm_um.unwrap(),
        "40x FWHM {:?} vs 100x {:?}",
        a40.fwhm_um,
        a100.fwhm_um
    );
}

#[test]
fn a_frame_is_the_same_whatever_number_of_threads_renders_it() {
    let still = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let microscope = SimMicroscope::new(Scenario::default_blood());
            let (mut stage, mut camera) = (microscope.stage(), microscope.camera());
            let z = (microscope.truth().focus_motor_z_steps() + 40.0) as i64;
            stage.move_to(Steps3::new(0, 0, z), 60.0).unwrap();
            let preview = camera.next_preview_frame().unwrap().jpeg;
            let still = camera.capture_still(Resolution::DOWNSAMPLED).unwrap().jpeg;
            (preview, still)
        })
    };
    assert_eq!(still(1), still(3));
}

/// The peak of a measure over a z-series, µm: an order-4 fit within 2.5 µm of its largest value.
fn fitted_peak_um(rows: &[zseries::ZSeriesRow], f: &RowMetric) -> f64 {
    let best = rows
        .iter()
        .max_by(|a, b| f(a).total_cmp(&f(b)))
        .map(|r| r.z_um)
        .unwrap();
    let near: Vec<&zseries::ZSeriesRow> = rows
        .iter()
        .filter(|r| (r.z_um - best).abs() <= 2.5)
        .collect();
    let z: Vec<f64> = near.iter().map(|r| r.z_um).collect();
    let v: Vec<f64> = near.iter().map(|r| f(r)).collect();
    bloodscan_focus::ChebyshevFit::fit(&z, &v, 4)
        .unwrap()
        .maximum()
        .z_um
}

#[test]
fn a_phase_term_shifts_every_achromatic_peak_and_the_stain_peaks_at_focus() {
    let heights = zseries::heights(-6.0, 6.0, 0.5).unwrap();
    let metrics: [(&str, &RowMetric); 3] = [
        ("still JPEG size", &|r| r.still_jpeg_size_bytes as f64),
        ("binned Laplacian", &|r| r.laplacian_binned),
        ("stain", &|r| r.stain_binned),
    ];
    for (absorbance, phase) in [(0.45, 0.0), (0.15, 0.004), (0.08, 0.007)] {
        let mut sc = Scenario::default_blood();
        sc.sample.rbc_absorbance = absorbance;
        sc.sample.phase_strength = phase;
        let (rows, _) = series(sc, &heights, Resolution::DOWNSAMPLED);
        let peaks: Vec<(&str, f64)> = metrics
            .iter()
            .map(|(name, f)| (*name, fitted_peak_um(&rows, *f)))
            .collect();
        // The stain is blind to the phase term: at focus on every slide.
        assert!(
            peaks[2].1.abs() <= 0.3,
            "absorbance {absorbance}, phase {phase}: {peaks:?}"
        );
        for &(name, z) in &peaks[..2] {
            if phase == 0.0 {
                assert!(z.abs() <= 0.3, "{name} on a stained smear: {peaks:?}");
            } else {
                // Beyond two depths of field at 100×.
                assert!(
                    z > 1.1,
                    "{name}, absorbance {absorbance}, phase {phase}: {peaks:?}"
                );
            }
        }
    }
}
