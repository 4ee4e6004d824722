//! The whole-slide stitcher against the simulator's ground truth: 10 × 10 `sim scan`s (40 %
//! overlap, 832 × 624 stills, the simulated stage's backlash and step error included) of three
//! slides (seeds 0, 1, 2) stitched by `bloodscan_server::slide`, timed, and each field's
//! placement compared with where the stage really was. Targets: median error ≤ 1 px, ≤ 60 s
//! on 2 cores.
//!
//! `cargo bench -p bloodscan-tests --bench slide` (`-- --grid N`, `-- --seeds 0,5`).
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../tests/e2e/harness.rs"]
mod harness;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use bloodscan_protocol::StackDiagnostics;
use bloodscan_server::review::slide::{build_into, stitch};

/// What one slide's stitch came to.
struct Outcome {
    seed: u64,
    /// Each field's distance from its true place, px, sorted.
    errors: Vec<f64>,
    /// The same placed by the stage alone, median, px.
    stage_median_px: f64,
    info: bloodscan_server::review::slide::SlideInfo,
    decode_s: f64,
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)]
}

fn arg<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let grid: u32 = arg(&args, "--grid")
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let seeds: Vec<u64> = arg(&args, "--seeds")
        .unwrap_or("0,1,2")
        .split(',')
        .map(|s| s.trim().parse().expect("--seeds: comma-separated numbers"))
        .collect();
    let dir = harness::fresh_dir("bench-slide");
    // The scans, side by side (each is one process).
    let t = std::time::Instant::now();
    let scans: Vec<(u64, PathBuf, std::process::Child)> = seeds
        .iter()
        .map(|&seed| {
            let scan = dir.join(format!("scan-{seed}"));
            let child = std::process::Command::new(harness::agent_bin())
                .args([
                    "sim",
                    "scan",
                    "--save",
                    "focused",
                    "--seed",
                    &seed.to_string(),
                ])
                .args(["--nx", &grid.to_string(), "--ny", &grid.to_string()])
                .arg("--out")
                .arg(&scan)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap();
            (seed, scan, child)
        })
        .collect();
    let scans: Vec<(u64, PathBuf)> = scans
        .into_iter()
        .map(|(seed, scan, child)| {
            let out = child.wait_with_output().unwrap();
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            (seed, scan)
        })
        .collect();
    println!(
        "{} sim scans of {grid} × {grid}: {:.1} s",
        scans.len(),
        t.elapsed().as_secs_f64()
    );
    println!();
    println!(
        "| seed | fields | pairs | slide px | median px | p95 px | worst px | by stage, median px | stitch + blend + tile s |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut pooled = Vec::new();
    let mut slowest_s: f64 = 0.0;
    for (seed, scan) in &scans {
        let o = stitch_one(*seed, scan, &dir.join(format!("slide-{seed}")));
        println!(
            "| {} | {} | {} | {} × {} | {:.2} | {:.2} | {:.2} | {:.1} | {:.1} (decoding {:.1}) |",
            o.seed,
            o.info.fields.len(),
            o.info.pairs_registered,
            o.info.width_px,
            o.info.height_px,
            quantile(&o.errors, 0.5),
            quantile(&o.errors, 0.95),
            o.errors[o.errors.len() - 1],
            o.stage_median_px,
            o.info.build_s,
            o.decode_s
        );
        slowest_s = slowest_s.max(o.info.build_s);
        pooled.extend(o.errors);
    }
    pooled.sort_by(f64::total_cmp);
    println!();
    println!(
        "registration error against the true stage, all {} fields: median {:.2} px, p95 {:.2} px, worst {:.2} px (target median ≤ 1 px); slowest stitch {slowest_s:.1} s (target ≤ 60 s)",
        pooled.len(),
        quantile(&pooled, 0.5),
        quantile(&pooled, 0.95),
        pooled[pooled.len() - 1]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Stitches the scan in `scan` into `out` and measures each field against the truth.
fn stitch_one(seed: u64, scan: &Path, out: &Path) -> Outcome {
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
    std::fs::create_dir_all(out).unwrap();
    let refs: Vec<(u32, &StackDiagnostics)> = meta.iter().map(|(k, d)| (*k, d)).collect();
    let info = build_into(out, &fields, &refs).unwrap();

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
    // The same fields placed by the stage alone, for scale.
    let stage: Vec<[f64; 2]> = fields.iter().map(|f| f.predicted_px).collect();
    let (sx, sy) = (offset(&stage, 0), offset(&stage, 1));
    let mut stage_err: Vec<f64> = stage
        .iter()
        .zip(&truth)
        .map(|(p, t)| (p[0] - t[0] - sx).hypot(p[1] - t[1] - sy))
        .collect();
    stage_err.sort_by(f64::total_cmp);
    Outcome {
        seed,
        errors,
        stage_median_px: stage_err[stage_err.len() / 2],
        info,
        decode_s,
    }
}
