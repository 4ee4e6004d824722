//! `bloodscan-agent sharpness` as a person runs it: files in, `PATH<TAB>VALUE` lines out.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{agent as run, assert_refused, single_value};

use std::path::PathBuf;

fn data(name: &str) -> PathBuf {
    // At run time, not compile time: a test binary reused from a build of another checkout
    // (a shared CARGO_TARGET_DIR) must read this checkout's files.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("../focus/tests/data")
        .join(name)
}

fn reference(section: &str, image: &str, metric: &str) -> f64 {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("reference.json")).unwrap()).unwrap();
    json[section][image][metric].as_f64().unwrap()
}

#[test]
fn scores_png_and_jpeg_files_one_line_each() {
    let (png, jpg) = (data("cells.png"), data("cells.jpg"));
    let out = run(&[
        "sharpness",
        "--metric",
        "laplacian",
        png.to_str().unwrap(),
        jpg.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 2, "{stdout}");
    let (path, value) = lines[0].split_once('\t').unwrap();
    assert_eq!(path, png.to_str().unwrap());
    let mantissa = value.split('e').next().unwrap();
    assert!(
        mantissa.chars().filter(char::is_ascii_digit).count() >= 9,
        "{value}"
    );
    let got: f64 = value.parse().unwrap();
    let want = reference("images", "cells.png", "laplacian");
    assert!(((got - want) / want).abs() < 1e-6, "{got} vs SciPy {want}");
}

#[test]
fn binning_and_jpeg_size_follow_the_flags() {
    let png = data("cells.png");
    let out = run(&[
        "sharpness",
        "--metric",
        "tenengrad",
        "--bin",
        "2",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    let got: f64 = single_value(&out);
    let want = reference("binned", "cells.png@2", "tenengrad");
    assert!(((got - want) / want).abs() < 1e-6, "{got} vs SciPy {want}");

    let jpg = data("cells.jpg");
    let out = run(&["sharpness", "--metric", "jpeg-size", jpg.to_str().unwrap()]);
    let got: f64 = single_value(&out);
    assert_eq!(got, std::fs::metadata(&jpg).unwrap().len() as f64);
}

#[test]
fn bad_input_gives_one_line_and_non_zero_exit() {
    let dir = std::env::temp_dir().join(format!("bloodscan-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = dir.join("notes.txt");
    std::fs::write(&text, "not an image").unwrap();
    let truncated = dir.join("broken.jpg");
    let jpeg = std::fs::read(data("cells.jpg")).unwrap();
    std::fs::write(&truncated, &jpeg[..40]).unwrap();
    let missing = dir.join("missing.png");
    let good = data("cells.png");

    for (args, needle) in [
        (vec![text.to_str().unwrap()], "not a JPEG or PNG"),
        (vec![missing.to_str().unwrap()], "cannot read"),
        (vec![truncated.to_str().unwrap()], "cannot decode JPEG"),
    ] {
        let out = run(&[&["sharpness"][..], &args].concat());
        assert_refused(&out, 1, needle);
    }

    // A bad file among good ones: the good ones are still scored, the exit status says failure.
    let out = run(&["sharpness", good.to_str().unwrap(), text.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(String::from_utf8(out.stdout).unwrap().lines().count(), 1);

    let out = run(&["sharpness", "--metric", "sharpest", good.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8(out.stderr)
            .unwrap()
            .contains("unknown metric `sharpest`")
    );
    let out = run(&["sharpness", "--bin", "0", good.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    std::fs::remove_dir_all(&dir).unwrap();
}
