//! LabThings-FastAPI's own `ThingClient` drives the Rust v3 double and the framework server
//! (`tests/openflexure/server.py`) through the same script (`tests/openflexure/thing_client.py`),
//! and sees the same things: Thing Descriptions, properties, actions polled by their links,
//! blobs, refusals and the MJPEG stream.
//!
//! The interpreter is `BLOODSCAN_PYTHON` or `python3`, with `tests/openflexure/requirements.txt`
//! installed (as `.ci/run` does).

#![cfg(unix)]
// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use bloodscan_microscope::hardware::openflexure::ApiVersion;
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::fault::Fault;
use bloodscan_sim::openflexure_double;
use bloodscan_sim::realtime::RealtimeSim;
use bloodscan_sim::scenario::Scenario;
use serde_json::Value;

#[path = "../../tests/openflexure/framework.rs"]
mod framework;

/// What the ThingClient script saw at `url`.
fn drive(url: &str) -> Value {
    let out = Command::new(framework::python())
        .arg(framework::scripts(env!("CARGO_MANIFEST_DIR")).join("thing_client.py"))
        .arg(url)
        .output()
        .expect("a Python interpreter runs");
    assert!(
        out.status.success(),
        "ThingClient against {url} failed (is tests/openflexure/requirements.txt installed?):\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn thing_client_sees_the_double_as_it_sees_the_framework() {
    let framework = framework::start(env!("CARGO_MANIFEST_DIR"), &[]);
    let sim = RealtimeSim::new(SimMicroscope::new(Scenario::default_blood()), 4.0).unwrap();
    let double =
        openflexure_double::spawn(sim, ApiVersion::V3, Fault::None, ([127, 0, 0, 1], 0).into())
            .unwrap();

    let real = drive(&framework.url);
    let ours = drive(&double.url());
    drop(framework);

    assert_eq!(ours, real, "the double and the framework differ");
    // And what they agree on is what the OpenFlexure server does.
    assert_eq!(
        real["relative_move"],
        serde_json::json!({"x": 100, "y": 0, "z": -200})
    );
    assert_eq!(
        real["absolute_z_only"],
        serde_json::json!({"x": 100, "y": 0, "z": 0})
    );
    assert_eq!(
        real["extra_argument"],
        serde_json::json!([422, "extra_forbidden"])
    );
    assert_eq!(real["stream"]["content_length"], false);
}
