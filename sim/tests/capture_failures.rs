//! The readout-line detector on the simulator's stills: every failed still is found, whatever
//! the defocus, the sample or the camera; no clean still is taken for one.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_focus::{GreyImage, readout_line};
use bloodscan_microscope::hardware::Resolution;
use bloodscan_sim::scenario::{SampleKind, Scenario};
use bloodscan_sim::{SimMicroscope, zseries};

fn stills(scenario: Scenario) -> Vec<Vec<u8>> {
    let microscope = SimMicroscope::new(scenario);
    let heights = zseries::heights(-6.0, 6.0, 1.5).unwrap();
    let mut stills = Vec::new();
    zseries::run(
        &microscope,
        &heights,
        Resolution::DOWNSAMPLED,
        |_, _, jpeg| {
            stills.push(jpeg.to_vec());
            Ok(())
        },
    )
    .unwrap();
    stills
}

fn found(jpeg: &[u8]) -> bool {
    let img = GreyImage::from_jpeg(jpeg).unwrap();
    readout_line(&img, img.width() / 20).is_some()
}

#[test]
fn every_failed_still_is_found_and_no_clean_one() {
    for (kind, exposure, read_noise) in [
        (SampleKind::Blood, 0.7, 2.8),
        (SampleKind::Blood, 0.18, 8.0),
        (SampleKind::Beads, 0.7, 2.8),
        (SampleKind::Empty, 0.7, 2.8),
    ] {
        for (seed, rate) in [(3, 1.0), (4, 0.0)] {
            let mut s = Scenario::default_blood();
            s.seed = seed;
            s.sample.kind = kind;
            s.camera.exposure_fraction = exposure;
            s.camera.read_noise_e = read_noise;
            s.camera.capture_failure_rate = rate;
            let all = stills(s);
            let hits = all.iter().filter(|j| found(j)).count();
            let expected = if rate > 0.0 { all.len() } else { 0 };
            assert_eq!(
                hits,
                expected,
                "{kind:?}, exposure {exposure}, failure rate {rate}: {hits} of {} stills flagged",
                all.len()
            );
        }
    }
}
