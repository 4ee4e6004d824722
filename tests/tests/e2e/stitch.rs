//! A scan downloaded from the server as `scan.zip`, stitched by OpenFlexure's own tool.

use std::time::Duration;

use crate::harness::{AgentProcess, Fleet};

#[path = "../../stitching/check.rs"]
mod check;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_downloaded_as_zip_stitches_with_openflexure_stitch() {
    let fleet = Fleet::start("scan-zip", |_| {}).await;
    let _agent = AgentProcess::spawn(&fleet.microscope("m").await);
    let job = fleet.submit_with(3, 3, "focused").await;
    fleet
        .wait_for(&job, Duration::from_secs(180), |v| {
            v["state"] == "succeeded"
        })
        .await;
    let r = fleet
        .http
        .get(format!("{}/api/v1/jobs/{job}/scan.zip", fleet.base))
        .bearer_auth(&fleet.token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/zip");
    assert!(
        r.headers()["content-disposition"]
            .to_str()
            .unwrap()
            .contains(&format!("bloodscan-{job}.zip"))
    );
    let zip = fleet.dir.join("scan.zip");
    std::fs::write(&zip, r.bytes().await.unwrap()).unwrap();
    // As unzip sees it (Python's zipfile): names unique, files readable by all (0644), dated.
    let listing = std::process::Command::new("python3")
        .args([
            "-c",
            "import json,sys,zipfile\nz=zipfile.ZipFile(sys.argv[1])\nprint(json.dumps([[i.filename,(i.external_attr>>16)&0o7777,list(i.date_time)] for i in z.infolist()]))",
        ])
        .arg(&zip)
        .output()
        .unwrap();
    assert!(
        listing.status.success(),
        "{}",
        String::from_utf8_lossy(&listing.stderr)
    );
    let entries: Vec<(String, u32, Vec<u32>)> = serde_json::from_slice(&listing.stdout).unwrap();
    let names: std::collections::HashSet<&String> = entries.iter().map(|e| &e.0).collect();
    assert_eq!(names.len(), entries.len(), "a name repeats: {entries:?}");
    for (name, mode, date) in &entries {
        assert_eq!(*mode, 0o644, "{name}: mode {mode:o}");
        assert!(date[0] >= 2024, "{name}: dated {date:?}");
    }
    let report = check::run(env!("CARGO_MANIFEST_DIR"), &zip, &fleet.dir.join("stitch"));
    assert_eq!(report["scan_json_sites"], 9, "{report}");
    // The agent's simulated stage has its own backlash and step size; see judge.
    check::judge(&report, 9, 200.0);

    // An unknown job is a JSON 404, not an empty archive.
    let r = fleet
        .http
        .get(format!("{}/api/v1/jobs/nope/scan.zip", fleet.base))
        .bearer_auth(&fleet.token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["error"], "not_found", "{body}");
}
