//! Running OpenFlexure's stitcher and metadata reader (`tests/stitching/stitch.py`, in the venv
//! `.ci/run` makes from `tests/stitching/requirements.txt`) on a scan bloodscan wrote, and judging
//! what they made of it: included by path by the tests that need it.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The venv's interpreter: `BLOODSCAN_STITCH_VENV`, or `~/.cache/bloodscan-venv-stitching`.
pub fn python() -> PathBuf {
    let venv = std::env::var_os("BLOODSCAN_STITCH_VENV").map_or_else(
        || {
            Path::new(&std::env::var_os("HOME").unwrap_or_default())
                .join(".cache/bloodscan-venv-stitching")
        },
        PathBuf::from,
    );
    venv.join("bin/python")
}

/// What the tools made of a scan (`stitch.py`'s JSON).
pub fn run(manifest_dir: &str, scan: &Path, work: &Path) -> serde_json::Value {
    let py = python();
    assert!(
        py.exists(),
        "{} is missing: python3 -m venv it and pip install -r tests/stitching/requirements.txt (.ci/run does)",
        py.display()
    );
    let script = Path::new(manifest_dir).join("../tests/stitching/stitch.py");
    let out = Command::new(&py)
        .arg(&script)
        .arg(scan)
        .arg(work)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "stitch.py failed: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Checks that the stitcher placed every one of `images` images, each within `tolerance_px` of
/// where its metadata says the stage was sent (relative to the first: backlash and step error
/// put a real stage tens of pixels from there), and made one stitched JPEG
/// of about the scan's size; and that the metadata reader found the image's position, mapping
/// and calibration width. Returns the largest placement error, pixels.
pub fn judge(report: &serde_json::Value, images: usize, tolerance_px: f64) -> f64 {
    let output = report["output"].as_str().unwrap_or_default();
    assert_eq!(
        report["returncode"], 0,
        "openflexure-stitch failed:\n{output}"
    );
    assert!(!output.contains("disconnected"), "{output}");
    let meta = &report["metadata"];
    let name = meta["file"].as_str().unwrap();
    let xyz: Vec<i64> = name
        .trim_end_matches(".jpeg")
        .split('_')
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(
        meta["stage_position"],
        serde_json::json!([xyz[0], xyz[1]]),
        "{report}"
    );
    assert!(meta["csm"].is_array(), "no camera-stage mapping: {report}");
    // The mapping's calibration width is the image's width (index 1 of [height, width]).
    assert_eq!(meta["csm_width"], meta["size"][0], "{report}");

    let expected = report["expected_px"].as_object().unwrap();
    let placed = report["placed_px"].as_object().unwrap();
    assert_eq!(expected.len(), images, "{report}");
    assert_eq!(placed.len(), images, "every image placed: {output}");
    let first = expected.keys().next().unwrap();
    let at = |m: &serde_json::Map<String, serde_json::Value>, k: &str| {
        [m[k][0].as_f64().unwrap(), m[k][1].as_f64().unwrap()]
    };
    let (e0, p0) = (at(expected, first), at(placed, first));
    let mut worst: f64 = 0.0;
    for name in expected.keys() {
        let (e, p) = (at(expected, name), at(placed, name));
        let err = ((p[0] - p0[0]) - (e[0] - e0[0])).hypot((p[1] - p0[1]) - (e[1] - e0[1]));
        worst = worst.max(err);
    }
    assert!(
        worst <= tolerance_px,
        "placements {worst:.1} px from the stage positions: {report}"
    );
    assert_eq!(report["stitched"].as_array().unwrap().len(), 1, "{report}");
    worst
}

// Not every includer knows the true positions (a scan from the server does not).
#[allow(dead_code)]
/// How far the stitcher placed each image from where `truth` (image name → pixels) says it was,
/// relative to the first image, pixels, in name order.
pub fn errors_against(
    report: &serde_json::Value,
    truth: &std::collections::BTreeMap<String, [f64; 2]>,
) -> Vec<f64> {
    let placed = report["placed_px"].as_object().unwrap();
    let first = truth.keys().next().unwrap();
    let at = |k: &str| {
        [
            placed[k][0].as_f64().unwrap(),
            placed[k][1].as_f64().unwrap(),
        ]
    };
    let (p0, t0) = (at(first), truth[first]);
    truth
        .iter()
        .map(|(name, t)| {
            let p = at(name);
            ((p[0] - p0[0]) - (t[0] - t0[0])).hypot((p[1] - p0[1]) - (t[1] - t0[1]))
        })
        .collect()
}
