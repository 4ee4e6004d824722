//! `bloodscan-agent sim zseries` as a person runs it.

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
