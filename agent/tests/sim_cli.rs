//! The simulator's commands as a person runs them: `sim zseries`, `sim scan` and `evaluate`
//! (every file it writes, and refusals before any motion).

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{agent, assert_refused};

#[test]
fn zseries_writes_a_curve_and_the_stills() {
    let dir = std::env::temp_dir().join(format!("bloodscan-zseries-{}", std::process::id()));
    let out = agent(&[
        "sim",
        "zseries",
        "--from-um",
        "-4",
        "--to-um",
        "4",
        "--step-um",
        "2",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(dir.join("curve.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    for col in [
        "z_um",
        "jpeg_size_bytes",
        "true_focus_um",
        "laplacian_binned",
    ] {
        assert!(header.contains(&col), "{header:?}");
    }
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 5);
    for (row, want) in rows.iter().zip([-4.0, -2.0, 0.0, 2.0, 4.0]) {
        assert!(
            (row[0] - want).abs() < 0.1,
            "achieved {} for {want}",
            row[0]
        );
    }
    let stills = std::fs::read_dir(&dir)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "jpg")
        })
        .count();
    assert_eq!(stills, 5);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn zseries_bad_input_is_a_one_line_error() {
    let dir = std::env::temp_dir().join(format!("bloodscan-zseries-bad-{}", std::process::id()));
    let scenario = dir.with_extension("toml");
    std::fs::write(&scenario, "[optics]\nnumerical_aperture = 1.2\n").unwrap();
    let cases: [(Vec<&str>, &str); 3] = [
        (
            vec!["--from-um", "4", "--to-um", "-4", "--step-um", "1"],
            "--to-um",
        ),
        (
            vec!["--from-um", "0", "--to-um", "1", "--step-um", "0"],
            "--step-um",
        ),
        (
            vec![
                "--from-um",
                "0",
                "--to-um",
                "1",
                "--step-um",
                "1",
                "--scenario",
                scenario.to_str().unwrap(),
            ],
            "numerical_aperture",
        ),
    ];
    for (args, needle) in cases {
        let out = agent(
            &[
                &["sim", "zseries", "--out", dir.to_str().unwrap()][..],
                &args,
            ]
            .concat(),
        );
        assert_refused(&out, 1, needle);
    }
    std::fs::remove_file(&scenario).unwrap();
}

#[test]
fn sim_scan_writes_openflexure_named_stills_with_their_positions() {
    let dir = std::env::temp_dir().join(format!("bloodscan-scan-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = sim_scan(&dir, "2", &["--save", "focused:1"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let scan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("scan.json")).unwrap()).unwrap();
    assert_eq!(scan["sites"].as_array().unwrap().len(), 2);
    let mut images: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "jpeg"))
        .collect();
    images.sort();
    assert_eq!(images.len(), 6, "{images:?}");
    let mut focused = 0;
    for path in &images {
        let name = path.file_stem().unwrap().to_str().unwrap();
        let xyz: Vec<i64> = name.split('_').map(|v| v.parse().unwrap()).collect();
        let bytes = std::fs::read(path).unwrap();
        let exif = exif::Reader::new()
            .read_from_container(&mut std::io::Cursor::new(&bytes))
            .unwrap();
        let field = exif
            .get_field(exif::Tag::UserComment, exif::In::PRIMARY)
            .unwrap();
        let exif::Value::Undefined(raw, _) = &field.value else {
            panic!()
        };
        let meta: serde_json::Value = serde_json::from_slice(raw).unwrap();
        let pos = &meta["instrument"]["state"]["stage"]["position"];
        assert_eq!(
            [
                pos["x"].as_i64().unwrap(),
                pos["y"].as_i64().unwrap(),
                pos["z"].as_i64().unwrap()
            ],
            [xyz[0], xyz[1], xyz[2]]
        );
        focused += usize::from(meta["bloodscan"]["focused"].as_bool().unwrap());
    }
    assert_eq!(focused, 2, "one focused image per site");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `sim scan --nx NX --ny 1 --out DIR` plus `extra`.
fn sim_scan(dir: &std::path::Path, nx: &str, extra: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_bloodscan-agent"))
        .args(["sim", "scan", "--nx", nx, "--ny", "1", "--out"])
        .arg(dir)
        .args(extra)
        .output()
        .unwrap()
}

fn stills_in(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "jpeg")
        })
        .count()
}

#[test]
fn sim_scan_refuses_a_folder_that_is_not_empty_unless_forced_and_then_replaces_only_the_scan() {
    let dir = std::env::temp_dir().join(format!("bloodscan-rescan-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    assert!(sim_scan(&dir, "2", &[]).status.success());
    assert_eq!(stills_in(&dir), 6);
    std::fs::write(dir.join("notes.txt"), "the user's own file").unwrap();

    let refused = sim_scan(&dir, "1", &[]);
    assert!(!refused.status.success());
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(stderr.contains("is not empty"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert_eq!(stills_in(&dir), 6, "nothing touched");

    let forced = sim_scan(&dir, "1", &["--force"]);
    assert!(
        forced.status.success(),
        "{}",
        String::from_utf8_lossy(&forced.stderr)
    );
    // Only the new scan's three stills, and the user's file kept.
    assert_eq!(stills_in(&dir), 3);
    assert!(dir.join("notes.txt").exists());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every still in `dir`, by name, as bytes.
fn stills(dir: &std::path::Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "jpeg"))
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            (name, std::fs::read(&p).unwrap())
        })
        .collect()
}

#[test]
fn sim_scan_with_a_seed_writes_the_same_stills_and_another_seed_other_ones() {
    let base = std::env::temp_dir().join(format!("bloodscan-seeded-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let run = |name: &str, seed: &str| {
        let dir = base.join(name);
        let out = sim_scan(&dir, "2", &["--seed", seed]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        stills(&dir)
    };
    let a = run("a", "7");
    assert_eq!(a.len(), 6);
    assert_eq!(a, run("b", "7"), "same seed, same stills, byte for byte");
    assert_ne!(a, run("c", "8"), "another seed, another slide");
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn compare_writes_every_file_and_key() {
    let dir = std::env::temp_dir().join(format!("bloodscan-eval-{}", std::process::id()));
    let out = agent(&[
        "evaluate",
        "--compare",
        "--sites",
        "2",
        "--seed",
        "9",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A short table for people, the methods side by side; the rest is in the files.
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.starts_with("| 9 × 10 steps | plain | smart-paper | smart |"),
        "{stdout}"
    );
    assert!(stdout.contains("| unflagged misses |"), "{stdout}");
    assert!(
        stdout.contains("| per site: xy move · sweeps · stills · z moves · other |"),
        "{stdout}"
    );
    assert!(stdout.lines().count() <= 13, "{stdout}");
    let all: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("comparison.json")).unwrap())
            .unwrap();
    assert_eq!(all.as_array().unwrap().len(), 3);
    for m in ["plain", "smart-paper", "smart"] {
        let s: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(m).join("summary.json")).unwrap(),
        )
        .unwrap();
        for key in [
            "method",
            "stacks",
            "sharpest_index_histogram",
            "central_three_fraction",
            "focus_error_um",
            "within_half_dof_fraction",
            "unflagged_misses",
            "restarts",
            "extensions",
            "failsafe_trips",
            "warnings",
            "modelled_s_per_site",
            "modelled_min_per_10x10_scan",
            "accepted_out_of_focus",
            "images",
            "dz_steps",
        ] {
            assert!(!s[key].is_null(), "{m}: {key} missing");
        }
        assert_eq!(s["method"], m);
        assert_eq!(s["sharpest_index_histogram"].as_array().unwrap().len(), 9);
        for k in ["median", "p95", "max"] {
            assert!(s["focus_error_um"][k].is_number());
        }
        let csv = std::fs::read_to_string(dir.join(m).join("stacks.csv")).unwrap();
        assert_eq!(csv.lines().count(), 3, "{csv}");
    }
    let png = std::fs::read(dir.join("histogram.png")).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn evaluate_takes_any_stack_a_job_may_ask_for() {
    for (images, dz) in [("3", "10"), ("15", "6")] {
        let dir = std::env::temp_dir().join(format!(
            "bloodscan-eval-shape-{images}-{}",
            std::process::id()
        ));
        let out = agent(&[
            "evaluate",
            "--sites",
            "2",
            "--images",
            images,
            "--dz-steps",
            dz,
            "--out",
            dir.to_str().unwrap(),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            stdout.starts_with(&format!("| {images} × {dz} steps | smart |")),
            "{stdout}"
        );
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        let n: usize = images.parse().unwrap();
        assert_eq!(s["images"], n);
        assert_eq!(s["sharpest_index_histogram"].as_array().unwrap().len(), n);
        // Both sites focused: a 3-image job is judged over 7 and keeps the central 3.
        assert_eq!(s["failed"], 0, "{stdout}");
        assert_eq!(s["accepted_out_of_focus"], 0, "{stdout}");
        let csv = std::fs::read_to_string(dir.join("stacks.csv")).unwrap();
        assert!(
            csv.lines().skip(1).all(|l| l.contains(",accepted,")),
            "{csv}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn bad_evaluation_arguments_fail_before_any_motion() {
    let dir = std::env::temp_dir().join(format!("bloodscan-eval-bad-{}", std::process::id()));
    for (args, needle) in [
        (vec!["--method", "fastest"], "unknown method `fastest`"),
        (vec!["--sites", "0"], "--sites"),
        (vec!["--method", "plain,smart"], "--compare"),
        (vec!["--sites", "100000000"], "--sites"),
        (vec!["--images", "4"], "--images must be odd, 3–31, got 4"),
        (vec!["--images", "33"], "--images must be odd, 3–31, got 33"),
        (vec!["--dz-steps", "0"], "--dz-steps must be 1–200, got 0"),
    ] {
        let out = agent(&[&["evaluate", "--out", dir.to_str().unwrap()][..], &args].concat());
        assert_refused(&out, 1, needle);
    }
    assert!(!dir.join("summary.json").exists());
}
