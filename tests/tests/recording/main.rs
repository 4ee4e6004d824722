//! Rerun recordings checked by Rerun's own command line and reader (the `rerun-sdk` 0.36.3
//! wheel's `rerun` and `rerun.experimental.RrdReader`): a scan a real agent made, downloaded
//! through the API, verifies and holds the mosaic, the stage's path and position, every site's
//! stack (the uploaded JPEGs themselves), curves and log (on the curves' z timeline); the fleet recording holds each metric per
//! microscope; and an agent streaming live to a viewer that is not there still finishes.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../e2e/harness.rs"]
mod harness;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use harness::{AgentProcess, Fleet, Verdict};

const LIMIT: Duration = Duration::from_secs(180);

fn rerun_cli() -> PathBuf {
    let path =
        std::env::var_os("BLOODSCAN_RERUN").map_or_else(|| PathBuf::from("rerun"), PathBuf::from);
    let out = Command::new(&path).arg("--version").output();
    let version = out
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_default();
    assert!(
        version.starts_with("rerun-cli 0.36."),
        "the rerun CLI 0.36.x is needed (pip install rerun-sdk==0.36.3; .ci/run does); found `{version}`"
    );
    path
}

/// `rerun rrd verify FILE` must succeed.
fn verify(file: &Path) {
    let out = Command::new(rerun_cli())
        .args(["rrd", "verify"])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "rerun rrd verify {}: {}{}",
        file.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Entity path → number of chunk lines naming it in `rerun rrd print -v FILE`.
fn entities(file: &Path) -> BTreeMap<String, usize> {
    let out = Command::new(rerun_cli())
        .args(["rrd", "print", "-v"])
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let mut found = BTreeMap::new();
    for word in text.split(|c: char| c.is_whitespace() || c == ',' || c == '\'' || c == '"') {
        // Columns print as `/entity@Archetype:component`: count each entity's mentions.
        let word = word.split('@').next().unwrap_or_default();
        let word =
            word.trim_matches(|c: char| !(c.is_ascii_alphanumeric() || c == '/' || c == '_'));
        if word.starts_with("/mosaic")
            || word.starts_with("/stage/")
            || word.starts_with("/sites/")
            || word.starts_with("/fleet/")
            || word == "/scan"
        {
            *found.entry(word.to_owned()).or_insert(0) += 1;
        }
    }
    assert!(!found.is_empty(), "no entity paths in:\n{text}");
    found
}

/// What the Rerun SDK's reader finds in `file` (`tests/rerun/read_back.py`, run by the Python
/// that has the rerun-sdk wheel: `BLOODSCAN_RERUN_PYTHON` or `python3`).
fn read_back(file: &Path) -> serde_json::Value {
    let python = std::env::var("BLOODSCAN_RERUN_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("rerun/read_back.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(file)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{python} {}: {}",
        script.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

async fn download(fleet: &Fleet, path: &str, to: &Path) {
    let r = fleet
        .http
        .get(format!("{}/api/v1{path}", fleet.base))
        .bearer_auth(&fleet.token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{path}");
    assert_eq!(
        r.headers()["content-type"].to_str().unwrap(),
        "application/vnd.rerun.rrd"
    );
    std::fs::write(to, r.bytes().await.unwrap()).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scans_recording_verifies_and_holds_every_site() {
    let fleet = Fleet::start("rerun-scan", |_| {}).await;
    let _agent = AgentProcess::spawn(&fleet.microscope("scope-1").await);
    let job = fleet.submit_with(2, 2, "all").await;
    fleet
        .wait_for(&job, LIMIT, |v| v["state"] == "succeeded")
        .await;
    let file = fleet.dir.join("scan.rrd");
    download(&fleet, &format!("/jobs/{job}/recording.rrd"), &file).await;
    verify(&file);
    let found = entities(&file);
    for k in 0..4 {
        for path in [
            format!("/mosaic/site_{k:04}"),
            format!("/sites/site_{k:04}/stack"),
            format!("/sites/site_{k:04}/sweeps/initial_sweep"),
            format!("/sites/site_{k:04}/sweeps/second_curve"),
            format!("/sites/site_{k:04}/stack_curve/stack_jpeg_size"),
            format!("/sites/site_{k:04}/stack_curve/chebyshev_fit"),
            format!("/sites/site_{k:04}/log"),
        ] {
            assert!(found.contains_key(&path), "{path} missing from {found:?}");
        }
    }
    for path in [
        "/mosaic/outlines",
        "/mosaic/stage_path",
        "/mosaic/stage",
        "/stage/x_steps",
        "/stage/y_steps",
        "/stage/z_steps",
    ] {
        assert!(found.contains_key(path), "{path} missing from {found:?}");
    }
    let tiles = found
        .keys()
        .filter(|p| p.starts_with("/mosaic/site_"))
        .count();
    assert_eq!(tiles, 4, "one mosaic tile per site: {found:?}");
    // Nothing beyond the four sites.
    assert!(
        !found.keys().any(|p| p.starts_with("/sites/site_0004")),
        "{found:?}"
    );
    // Read back with the Rerun SDK's own reader: every kept still is in the recording as the very
    // JPEG the agent uploaded (same SHA-256), and every log row sits on the curves' z timeline.
    let back = read_back(&file);
    assert_eq!(
        back["media_types"],
        serde_json::json!(["image/jpeg"]),
        "{back}"
    );
    let stacks = fleet.api(&format!("/jobs/{job}/stacks")).await;
    for s in stacks.as_array().unwrap() {
        let k = s["site_index"].as_u64().unwrap();
        let mut uploaded: Vec<&str> = s["images"]
            .as_array()
            .unwrap()
            .iter()
            .map(|sha| sha.as_str().unwrap())
            .collect();
        uploaded.sort_unstable();
        let mut logged: Vec<&str> = back["images"][format!("/sites/site_{k:04}/stack")]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        logged.sort_unstable();
        assert_eq!(logged, uploaded, "site {k}");
        let tile = back["images"][format!("/mosaic/site_{k:04}")][0]
            .as_str()
            .unwrap();
        assert!(
            uploaded.contains(&tile),
            "site {k}'s mosaic tile is one of its stills"
        );
        let log = &back["entities"][format!("/sites/site_{k:04}/log")];
        assert!(log["rows"].as_u64().unwrap() > 0, "{log}");
        assert_eq!(log["rows_with_z"], log["rows"], "site {k}: {log}");
    }
    let stage = &back["entities"]["/mosaic/stage"];
    assert_eq!(stage["rows"], 4, "{stage}");
    assert!(
        stage["timelines"]
            .as_array()
            .unwrap()
            .contains(&serde_json::json!("scan_time")),
        "{stage}"
    );

    // A second download is the cached file, byte for byte.
    let again = fleet.dir.join("scan-again.rrd");
    download(&fleet, &format!("/jobs/{job}/recording.rrd"), &again).await;
    assert_eq!(
        std::fs::read(&file).unwrap(),
        std::fs::read(&again).unwrap()
    );

    // The fleet recording: each metric, for the one microscope.
    let fleet_file = fleet.dir.join("fleet.rrd");
    download(&fleet, "/fleet/recording.rrd", &fleet_file).await;
    verify(&fleet_file);
    let found = entities(&fleet_file);
    for metric in ["fraction_centred", "restarts_per_site", "lag_um"] {
        let path = format!("/fleet/{metric}/scope-1");
        assert!(found.contains_key(&path), "{path} missing from {found:?}");
    }
    // An unknown job is a JSON 404, not an empty recording.
    let r = fleet
        .http
        .get(format!("{}/api/v1/jobs/nope/recording.rrd", fleet.base))
        .bearer_auth(&fleet.token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_streaming_to_a_missing_viewer_still_finishes_its_scan() {
    let fleet = Fleet::start("rerun-live", |_| {}).await;
    let config = fleet.microscope("scope-live").await;
    // Nothing listens on this port: the viewer "went away" before the scan began.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut text = std::fs::read_to_string(&config).unwrap();
    text.push_str(&format!(
        "rerun_connect = \"rerun+http://127.0.0.1:{port}/proxy\"\n"
    ));
    std::fs::write(&config, text).unwrap();
    let agent = AgentProcess::spawn(&config);
    let job = fleet.submit(2, 2).await;
    fleet
        .wait_for(&job, LIMIT, |v| v["state"] == "succeeded")
        .await;
    assert_eq!(fleet.check(&job, 4, 3).await, Verdict::all_once(4));
    drop(agent);
}
