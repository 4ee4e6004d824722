//! The official v2 client, `openflexure-microscope-client` 0.1.8 (PyPI), drives the v2 double
//! through `tests/openflexure/v2_client.py`: connecting (API root and extensions), position,
//! absolute and relative moves waited on by their links, a video-port capture, a still-port
//! capture to the card (downloaded and deleted) and the stream.
//!
//! The interpreter is `BLOODSCAN_PYTHON` or `python3`, with `tests/openflexure/requirements.txt`
//! installed (as `.ci/run` does).

#![cfg(unix)]
// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::process::Command;

use bloodscan_microscope::hardware::Resolution;
use bloodscan_microscope::hardware::openflexure::ApiVersion;
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::fault::Fault;
use bloodscan_sim::openflexure_double;
use bloodscan_sim::realtime::RealtimeSim;
use bloodscan_sim::scenario::Scenario;
use serde_json::{Value, json};

#[test]
fn the_official_v2_client_drives_the_v2_double() {
    let sim = RealtimeSim::new(SimMicroscope::new(Scenario::default_blood()), 2.0).unwrap();
    let double =
        openflexure_double::spawn(sim, ApiVersion::V2, Fault::None, ([127, 0, 0, 1], 0).into())
            .unwrap();
    let python = std::env::var("BLOODSCAN_PYTHON").unwrap_or_else(|_| "python3".into());
    let script =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/openflexure/v2_client.py");
    let out = Command::new(python)
        .arg(script)
        .args(["127.0.0.1", &double.addr().port().to_string()])
        .output()
        .expect("a Python interpreter runs");
    assert!(
        out.status.success(),
        "the official client failed (is tests/openflexure/requirements.txt installed?):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        seen["after_absolute"],
        json!({"x": 150, "y": 0, "z": -300}),
        "{seen}"
    );
    assert_eq!(
        seen["after_relative"],
        json!({"x": 0, "y": 0, "z": 0}),
        "{seen}"
    );
    assert_eq!(
        seen["video_port_capture"],
        json!({"size": [832, 624], "under_1_s": true}),
        "{seen}"
    );
    assert_eq!(
        seen["still_port_capture"],
        json!({"size": [Resolution::FULL.width, Resolution::FULL.height]}),
        "{seen}"
    );
    assert_eq!(seen["captures_left"], 0, "{seen}");
    assert_eq!(seen["stream_has_jpeg"], true, "{seen}");
}

#[test]
fn a_v2_still_port_capture_goes_through_the_card_and_is_deleted_after() {
    use bloodscan_microscope::hardware::openflexure::OpenFlexure;
    use bloodscan_microscope::hardware::{Camera, RealClock};
    let sim = RealtimeSim::new(SimMicroscope::new(Scenario::default_blood()), 2.0).unwrap();
    let double =
        openflexure_double::spawn(sim, ApiVersion::V2, Fault::None, ([127, 0, 0, 1], 0).into())
            .unwrap();
    // ram-capture from the still port outlasts LabThings 1.x's 1 s and comes back without an
    // image: the double must be no kinder than that.
    let ram = reqwest::blocking::Client::new()
        .post(format!(
            "{}/api/v2/actions/camera/ram-capture",
            double.url()
        ))
        .json(&json!({"use_video_port": false}))
        .send()
        .unwrap();
    assert_eq!(ram.status(), reqwest::StatusCode::CREATED);
    let of = OpenFlexure::connect(&double.url(), Some(ApiVersion::V2)).unwrap();
    let mut camera = of.camera(RealClock::default());
    // The video port's still comes back whole and at once.
    let quick = camera.capture_still(Resolution::DOWNSAMPLED).unwrap();
    assert!(quick.jpeg.starts_with(&[0xff, 0xd8]));
    // The still port's full frame goes through a temporary capture on the card.
    let full = camera.capture_still(Resolution::FULL).unwrap();
    let image = bloodscan_focus::image::GreyImage::from_jpeg(&full.jpeg).unwrap();
    assert_eq!(
        (image.width(), image.height()),
        (
            Resolution::FULL.width as usize,
            Resolution::FULL.height as usize
        )
    );
    let left: Value = reqwest::blocking::get(format!("{}/api/v2/captures", double.url()))
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(left, json!([]), "the temporary capture was not deleted");
}
