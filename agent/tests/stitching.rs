//! A `sim scan` folder as OpenFlexure's own tools read it: `openflexure_metadata` finds each
//! image's position and camera-stage mapping, and `openflexure-stitch` (PyPI) places every
//! field where the stage was and writes the stitched image.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../../tests/stitching/check.rs"]
mod check;

#[test]
fn openflexure_stitch_places_every_field_of_a_sim_scan() {
    let dir = std::env::temp_dir().join(format!("bloodscan-stitch-sim-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let scan = dir.join("scan");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_bloodscan-agent"))
        .args(["sim", "scan", "--nx", "3", "--ny", "3", "--save", "focused"])
        .arg("--out")
        .arg(&scan)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report = check::run(env!("CARGO_MANIFEST_DIR"), &scan, &dir.join("work"));
    // Backlash (about 137 steps, 70 px) and this stage's step size (drawn, a few % from
    // nominal) keep it from where it was sent; with the mapping or the image size misread, the
    // fields land hundreds of pixels off or apart.
    check::judge(&report, 9, 200.0);

    // Against where the simulated stage really was, the stitcher's registration is close.
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(scan.join("scan.json")).unwrap()).unwrap();
    let um_per_px = json["plan"]["um_per_px"].as_f64().unwrap();
    let mut truth = std::collections::BTreeMap::new();
    for site in json["sites"].as_array().unwrap() {
        let um = &site["true_stage_um"];
        let px = [
            um[0].as_f64().unwrap() / um_per_px,
            um[1].as_f64().unwrap() / um_per_px,
        ];
        for name in site["images"].as_array().unwrap() {
            truth.insert(name.as_str().unwrap().to_owned(), px);
        }
    }
    assert_eq!(truth.len(), 9);
    let mut errors = check::errors_against(&report, &truth);
    errors.sort_by(f64::total_cmp);
    let (median, worst) = (errors[errors.len() / 2], errors[errors.len() - 1]);
    eprintln!(
        "openflexure-stitch against the true stage: median {median:.2} px, worst {worst:.2} px"
    );
    assert!(median <= 1.0 && worst <= 3.0, "{errors:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}
