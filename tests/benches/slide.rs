//! The whole-slide stitcher against the simulator's ground truth: a 10 × 10 `sim scan` (40 %
//! overlap, 832 × 624 stills, the simulated stage's backlash and step error included) stitched by
//! `bloodscan_server::slide`, timed, and each field's placement compared with where the stage
//! really was. Targets: median error ≤ 1 px, ≤ 60 s on 2 cores.
//!
//! `cargo bench -p bloodscan-tests --bench slide` (`-- --grid N` for another size).
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../tests/e2e/harness.rs"]
mod harness;

use std::sync::Arc;

use bloodscan_protocol::StackDiagnostics;
use bloodscan_server::slide::{build_into, stitch};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let grid: u32 = args
        .iter()
        .position(|a| a == "--grid")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let dir = harness::fresh_dir("bench-slide");
    let scan = dir.join("scan");
    let t = std::time::Instant::now();
    let out = std::process::Command::new(harness::agent_bin())
        .args(["sim", "scan", "--save", "focused"])
        .args(["--nx", &grid.to_string(), "--ny", &grid.to_string()])
        .arg("--out")
        .arg(&scan)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    println!(
        "sim scan {grid} × {grid}: {:.1} s",
        t.elapsed().as_secs_f64()
    );

    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(scan.join("scan.json")).unwrap()).unwrap();
    let um_per_px = json["plan"]["um_per_px"].as_f64().unwrap();
    let overlap = json["plan"]["overlap"].as_f64().unwrap();
    let sites = json["sites"].as_array().unwrap();
    let positions: Vec<(i64, i64)> = sites
        .iter()
        .map(|s| {
            let p = &s["position"];
            (
                p["x_steps"].as_i64().unwrap(),
                p["y_steps"].as_i64().unwrap(),
            )
        })
        .collect();
    let (tile_w, tile_h) = bloodscan_protocol::mosaic::tile_steps(&positions, overlap);
    let t = std::time::Instant::now();
    let mut fields = Vec::new();
    let mut truth = Vec::new();
    let mut meta: Vec<(u32, StackDiagnostics)> = Vec::new();
    for (s, &(x, y)) in sites.iter().zip(&positions) {
        let name = s["images"][0].as_str().unwrap();
        let img = image::open(scan.join(name)).unwrap().to_rgb8();
        let (w, h) = (img.width() as f64, img.height() as f64);
        fields.push(stitch::Field {
            width: img.width() as usize,
            height: img.height() as usize,
            rgb: Arc::new(img.into_raw()),
            predicted_px: [x as f64 / (tile_w / w), y as f64 / (tile_h / h)],
        });
        let um = &s["true_stage_um"];
        truth.push([
            um[0].as_f64().unwrap() / um_per_px,
            um[1].as_f64().unwrap() / um_per_px,
        ]);
        meta.push((
            s["site"].as_u64().unwrap() as u32,
            serde_json::from_value(s["diagnostics"].clone()).unwrap(),
        ));
    }
    let decode_s = t.elapsed().as_secs_f64();
    let out_dir = dir.join("slide");
    std::fs::create_dir_all(&out_dir).unwrap();
    let refs: Vec<(u32, &StackDiagnostics)> = meta.iter().map(|(k, d)| (*k, d)).collect();
    let info = build_into(&out_dir, &fields, &refs).unwrap();

    // Placement against truth, with the common offset removed (the slide's origin is arbitrary):
    // the median difference, so one misplaced field does not shift the rest.
    let placed: Vec<[f64; 2]> = info.fields.iter().map(|f| [f.x_px, f.y_px]).collect();
    let offset = |v: &[[f64; 2]], a: usize| {
        let mut d: Vec<f64> = v.iter().zip(&truth).map(|(p, t)| p[a] - t[a]).collect();
        d.sort_by(f64::total_cmp);
        d[d.len() / 2]
    };
    let (dx, dy) = (offset(&placed, 0), offset(&placed, 1));
    let mut errors: Vec<f64> = placed
        .iter()
        .zip(&truth)
        .map(|(p, t)| (p[0] - t[0] - dx).hypot(p[1] - t[1] - dy))
        .collect();
    errors.sort_by(f64::total_cmp);
    let median = errors[errors.len() / 2];
    let p95 = errors[(errors.len() * 95 / 100).min(errors.len() - 1)];
    let worst = errors[errors.len() - 1];
    // The same fields placed by the stage alone, for scale.
    let stage: Vec<[f64; 2]> = fields.iter().map(|f| f.predicted_px).collect();
    let (sx, sy) = (offset(&stage, 0), offset(&stage, 1));
    let mut stage_err: Vec<f64> = stage
        .iter()
        .zip(&truth)
        .map(|(p, t)| (p[0] - t[0] - sx).hypot(p[1] - t[1] - sy))
        .collect();
    stage_err.sort_by(f64::total_cmp);
    println!(
        "{} fields, {} pairs registered, slide {} × {} px, {} tiles",
        info.fields.len(),
        info.pairs_registered,
        info.width_px,
        info.height_px,
        info.tiles
    );
    println!(
        "registration error against the true stage: median {median:.2} px, p95 {p95:.2} px, worst {worst:.2} px (target median ≤ 1 px); by the stage alone: median {:.1} px",
        stage_err[stage_err.len() / 2]
    );
    println!(
        "stitch + blend + tile: {:.1} s (target ≤ 60 s), decoding the stills {decode_s:.1} s",
        info.build_s
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
