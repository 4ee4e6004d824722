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

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};

use bloodscan_microscope::hardware::openflexure::ApiVersion;
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::fault::Fault;
use bloodscan_sim::openflexure_double;
use bloodscan_sim::realtime::RealtimeSim;
use bloodscan_sim::scenario::Scenario;
use serde_json::Value;

fn python() -> String {
    std::env::var("BLOODSCAN_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn scripts() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/openflexure")
}

/// What the ThingClient script saw at `url`.
fn drive(url: &str) -> Value {
    let out = Command::new(python())
        .arg(scripts().join("thing_client.py"))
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
    // The framework server, on a free port.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let settings = std::env::temp_dir().join(format!("bloodscan-thingclient-{port}"));
    let mut framework = Command::new(python())
        .arg(scripts().join("server.py"))
        .args(["--port", &port.to_string(), "--settings"])
        .arg(&settings)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(framework.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let framework_url = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap()
        .to_string();

    let sim = RealtimeSim::new(SimMicroscope::new(Scenario::default_blood()), 4.0).unwrap();
    let double =
        openflexure_double::spawn(sim, ApiVersion::V3, Fault::None, ([127, 0, 0, 1], 0).into())
            .unwrap();

    let real = drive(&framework_url);
    let ours = drive(&double.url());
    let _ = framework.kill();
    let _ = framework.wait();
    let _ = std::fs::remove_dir_all(&settings);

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
