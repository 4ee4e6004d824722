//! Side by side: OpenFlexure's NumPy/SciPy Laplacian path and ours, RGB8 frames in on both sides.
//!
//! `cargo run --release -p bloodscan-focus --example vs_openflexure [-- --size 832x624 --frames 8]`
//! needs `python3` with NumPy and SciPy (`pip install numpy scipy`). It writes the same frames
//! for both, checks the values agree, and prints each side's pixel rate and the ratio.
//! Ours is timed single-threaded, as is NumPy's path.

use std::process::{Command, ExitCode};
use std::time::Instant;

use bloodscan_focus::Metric;

const REPEATS: usize = 5;

fn frames(w: usize, h: usize, n: usize) -> Vec<u8> {
    // Textured, blood-smear-like frames: soft discs on a light field plus pixel noise.
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let mut out = Vec::with_capacity(n * w * h * 3);
    for f in 0..n {
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (
                    ((x + f * 13) % 60) as i64 - 30,
                    ((y + f * 7) % 60) as i64 - 30,
                );
                let cell = if dx * dx + dy * dy < 400 { 70 } else { 0 };
                let noise = (next() % 12) as u8;
                out.extend_from_slice(&[
                    235 - cell / 3 + noise,
                    230 - cell + noise,
                    232 - cell + noise,
                ]);
            }
        }
    }
    out
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("vs_openflexure: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    let arg = |name: &str, default: &str| -> String {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1).cloned())
            .unwrap_or_else(|| default.to_string())
    };
    let size = arg("--size", "832x624");
    let (w, h) = size
        .split_once('x')
        .and_then(|(a, b)| Some((a.parse::<usize>().ok()?, b.parse::<usize>().ok()?)))
        .ok_or_else(|| format!("--size must be WIDTHxHEIGHT, got {size}"))?;
    let n: usize = arg("--frames", "8")
        .parse()
        .map_err(|_| "--frames must be a number")?;
    let rgb = frames(w, h, n);
    let raw = std::env::temp_dir().join(format!("bloodscan-vs-ofm-{}.raw", std::process::id()));
    std::fs::write(&raw, &rgb).map_err(|e| format!("cannot write {}: {e}", raw.display()))?;
    let script = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/bench/openflexure_laplacian.py"
    );
    let out = Command::new("python3")
        .arg(script)
        .arg(&raw)
        .args([w, h, n, REPEATS].map(|v| v.to_string()))
        .output()
        .map_err(|e| format!("cannot run python3: {e}"))?;
    let _ = std::fs::remove_file(&raw);
    if !out.status.success() {
        return Err(format!(
            "the NumPy side failed (pip install numpy scipy?): {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let numpy: serde_json::Value =
        serde_json::from_slice(&out.stdout).map_err(|e| format!("bad output from python: {e}"))?;

    println!("{n} RGB8 frames of {w}x{h}, best of {REPEATS}, single thread");
    println!(
        "{:<16} {:>14} {:>14} {:>8} {:>12}",
        "metric", "NumPy Mpx/s", "ours Mpx/s", "ratio", "max rel diff"
    );
    for metric in [Metric::LaplacianOfm, Metric::Laplacian] {
        let mut best = f64::INFINITY;
        let mut values = Vec::new();
        for _ in 0..REPEATS {
            let t0 = Instant::now();
            values = rgb
                .chunks_exact(w * h * 3)
                .map(|f| metric.score_rgb8(w, h, f))
                .collect::<Result<Vec<f64>, _>>()
                .map_err(|e| e.to_string())?;
            best = best.min(t0.elapsed().as_secs_f64());
        }
        let ours = (n * w * h) as f64 / best / 1e6;
        let theirs = &numpy[metric.name()];
        let rate = theirs["mpix_per_s"].as_f64().ok_or("python gave no rate")?;
        let max_rel = theirs["values"]
            .as_array()
            .ok_or("python gave no values")?
            .iter()
            .zip(&values)
            .map(|(t, o)| t.as_f64().map_or(f64::INFINITY, |t| ((o - t) / t).abs()))
            .fold(0.0, f64::max);
        println!(
            "{:<16} {rate:>14.1} {ours:>14.1} {:>7.1}x {max_rel:>12.1e}",
            metric.name(),
            ours / rate
        );
        if max_rel > 1e-5 {
            return Err(format!(
                "{metric}: values disagree with NumPy by {max_rel:.1e}"
            ));
        }
    }
    Ok(())
}
