//! The official v2 client, `openflexure-microscope-client` 0.1.8 (PyPI), drives the v2 double
//! and the v2 framework server (`tests/openflexure/server_v2.py` on LabThings 1.3.2) through
//! `tests/openflexure/v2_client.py`, and sees the same of both: connecting (API root and
//! extensions), position, absolute and relative moves waited on by their links, a video-port
//! capture, a still-port capture to the card (downloaded and deleted) and the stream.
//!
//! The client's interpreter is `BLOODSCAN_PYTHON` or `python3`, with
//! `tests/openflexure/requirements.txt` installed; the server's `BLOODSCAN_PYTHON_V2`, with
//! `requirements-v2.txt` (as `.ci/run` does).

#![cfg(unix)]
// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use bloodscan_microscope::hardware::Resolution;
use bloodscan_microscope::hardware::openflexure::ApiVersion;
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::fault::Fault;
use bloodscan_sim::openflexure_double;
use bloodscan_sim::realtime::RealtimeSim;
use bloodscan_sim::scenario::Scenario;
use serde_json::{Value, json};

#[path = "../../tests/openflexure/framework.rs"]
mod framework;

/// What the official client saw of the v2 server at `port`, checked against what OpenFlexure's
/// v2 server does.
fn assert_the_official_client_drives(port: u16) {
    let script = framework::scripts(env!("CARGO_MANIFEST_DIR")).join("v2_client.py");
    let out = Command::new(framework::python())
        .arg(script)
        .args(["127.0.0.1", &port.to_string()])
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
fn the_official_v2_client_drives_the_v2_double() {
    let sim = RealtimeSim::new(SimMicroscope::new(Scenario::default_blood()), 2.0).unwrap();
    let double =
        openflexure_double::spawn(sim, ApiVersion::V2, Fault::None, ([127, 0, 0, 1], 0).into())
            .unwrap();
    assert_the_official_client_drives(double.addr().port());
}

#[test]
fn the_official_v2_client_drives_the_v2_framework_server() {
    let server = framework::start_v2(env!("CARGO_MANIFEST_DIR"), &[]);
    let port: u16 = server
        .url
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .expect("the server's port");
    assert_the_official_client_drives(port);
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

/// `ram-capture` as LabThings 1.x answers it at `base`: (status under `*/*`, its message;
/// status and type asking for `image/jpeg`).
fn ram_capture_answers(base: &str) -> (u16, Value, u16, String) {
    let http = reqwest::blocking::Client::new();
    let url = format!("{base}/api/v2/actions/camera/ram-capture");
    let body = json!({"use_video_port": true, "bayer": false});
    let any = http.post(&url).json(&body).send().unwrap();
    let any_status = any.status().as_u16();
    let any_body: Value = any.json().unwrap_or(Value::Null);
    let jpeg = http
        .post(&url)
        .header(reqwest::header::ACCEPT, "image/jpeg")
        .json(&body)
        .send()
        .unwrap();
    let kind = jpeg
        .headers()
        .get(reqwest::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    (
        any_status,
        any_body["message"].clone(),
        jpeg.status().as_u16(),
        kind,
    )
}

#[test]
fn ram_capture_answers_a_jpeg_only_to_a_client_that_asks_for_one() {
    let server = framework::start_v2(env!("CARGO_MANIFEST_DIR"), &[]);
    let real = ram_capture_answers(&server.url);
    let sim = RealtimeSim::new(SimMicroscope::new(Scenario::default_blood()), 2.0).unwrap();
    let double =
        openflexure_double::spawn(sim, ApiVersion::V2, Fault::None, ([127, 0, 0, 1], 0).into())
            .unwrap();
    let ours = ram_capture_answers(&double.url());
    assert_eq!(
        real,
        (
            500,
            json!("Object of type Response is not JSON serializable"),
            200,
            "image/jpeg".to_string()
        )
    );
    assert_eq!(ours, real, "the double answers as the framework does");
}
