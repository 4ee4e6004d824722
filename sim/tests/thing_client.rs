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

/// How much faster than real time the double's simulator runs.
const SPEED: f64 = 4.0;

#[test]
fn thing_client_sees_the_double_as_it_sees_the_framework() {
    let framework = framework::start(env!("CARGO_MANIFEST_DIR"), &[]);
    let sim = RealtimeSim::new(SimMicroscope::new(Scenario::default_blood()), SPEED).unwrap();
    let double =
        openflexure_double::spawn(sim, ApiVersion::V3, Fault::None, ([127, 0, 0, 1], 0).into())
            .unwrap();

    let mut real = drive(&framework.url);
    let mut ours = drive(&double.url());
    drop(framework);

    // Frame rates differ by design (the double runs the simulator 4× fast, its stream at the
    // scenario's rate); far from focus both must fall as the real camera's does.
    let (real_rates, our_rates) = (real["rates"].take(), ours["rates"].take());
    let rate = |v: &Value, k: &str| v[k].as_f64().unwrap();
    let real_far = rate(&real_rates, "far");
    let our_far = rate(&our_rates, "far") / SPEED;
    println!("stream rates: framework {real_rates}, double {our_rates} (at {SPEED}× speed)");
    assert!(
        rate(&real_rates, "far") < 0.5 * rate(&real_rates, "here"),
        "the framework's stream slows with defocus: {real_rates}"
    );
    assert!(
        our_far < 2.0 * real_far && our_far > 0.5 * real_far,
        "75 µm out the double gives {our_far:.1} fps a simulated second, the framework \
         {real_far:.1}: {our_rates} vs {real_rates}"
    );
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
    assert_eq!(
        real["capture_resolutions"],
        serde_json::json!(["main", "full"])
    );
    assert_eq!(
        real["capture_refused"],
        serde_json::json!([[422, "literal_error"], [422, "extra_forbidden"]])
    );
}
