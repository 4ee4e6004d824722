//! Metric values against independent NumPy/SciPy numbers (`tests/data/reference.py`).

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use bloodscan_focus::{GreyImage, Metric};
use serde_json::Value;

fn data(name: &str) -> PathBuf {
    // At run time, not compile time: a test binary reused from a build of another checkout
    // (a shared CARGO_TARGET_DIR) must read this checkout's files.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("tests/data")
        .join(name)
}

fn reference() -> Value {
    serde_json::from_str(&std::fs::read_to_string(data("reference.json")).unwrap()).unwrap()
}

fn load_png(name: &str) -> GreyImage {
    let (w, h, rgb) = load_rgb(name);
    GreyImage::from_rgb8(w, h, &rgb).unwrap()
}

fn load_rgb(name: &str) -> (usize, usize, Vec<u8>) {
    let bytes = std::fs::read(data(name)).unwrap();
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb, "{name}");
    buf.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, buf)
}

fn assert_close(what: &str, got: f64, want: f64, rel: f64) {
    let err = (got - want).abs() / want.abs().max(1e-12);
    assert!(
        err <= rel,
        "{what}: got {got}, SciPy {want}, relative error {err:.2e} > {rel:.0e}"
    );
}

/// f32 grey with f64 accumulation: agreement to 1e-6 is ~7 significant digits.
const REL: f64 = 1e-6;

#[test]
fn every_metric_matches_scipy_on_every_image() {
    let r = reference();
    let images = r["images"].as_object().unwrap();
    assert_eq!(images.len(), 4);
    for (name, want) in images {
        let img = load_png(name);
        for m in Metric::ALL.into_iter().filter(|m| !m.needs_encoded_frame()) {
            let w = want[m.name()]
                .as_f64()
                .unwrap_or_else(|| panic!("{name} lacks {m}"));
            assert_close(&format!("{name} {m}"), m.score(&img).unwrap(), w, REL);
        }
    }
}

#[test]
fn rgb8_path_matches_scipy_for_every_metric() {
    let r = reference();
    for (name, want) in r["images"].as_object().unwrap() {
        let (w, h, rgb) = load_rgb(name);
        for m in Metric::ALL.into_iter().filter(|m| !m.needs_encoded_frame()) {
            let got = m.score_rgb8(w, h, &rgb).unwrap();
            assert_close(
                &format!("{name} {m} (rgb8)"),
                got,
                want[m.name()].as_f64().unwrap(),
                REL,
            );
        }
    }
    assert!(Metric::Laplacian.score_rgb8(2, 2, &[0; 12]).is_err());
    assert!(Metric::Laplacian.score_rgb8(3, 3, &[0; 26]).is_err());
    assert_eq!(
        Metric::LaplacianOfm.score_rgb8(3, 3, &[7; 27]).unwrap(),
        0.0
    );
}

#[test]
fn binned_metrics_match_scipy() {
    let r = reference();
    for (key, want) in r["binned"].as_object().unwrap() {
        let (name, k) = key.split_once('@').unwrap();
        let img = load_png(name).binned(k.parse().unwrap()).unwrap();
        for m in Metric::ALL.into_iter().filter(|m| !m.needs_encoded_frame()) {
            assert_close(
                &format!("{key} {m}"),
                m.score(&img).unwrap(),
                want[m.name()].as_f64().unwrap(),
                REL,
            );
        }
    }
}

#[test]
fn jpeg_path_matches_pillow_decode_within_idct_rounding() {
    let r = reference();
    let want = &r["jpeg"]["cells.jpg"];
    let bytes = std::fs::read(data("cells.jpg")).unwrap();
    assert_eq!(
        Metric::JpegSize.score_jpeg(&bytes, 1).unwrap(),
        want["jpeg-size"].as_f64().unwrap()
    );
    // Decoders may differ by ±1 grey level on some pixels (IDCT and upsampling rounding), so
    // the sums of squares agree loosely; a wrong colour conversion or orientation would not.
    for m in [
        Metric::Laplacian,
        Metric::NormalizedVariance,
        Metric::Brenner,
        Metric::Tenengrad,
    ] {
        assert_close(
            &format!("cells.jpg {m}"),
            m.score_jpeg(&bytes, 1).unwrap(),
            want[m.name()].as_f64().unwrap(),
            0.005,
        );
    }
}
