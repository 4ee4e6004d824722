//! The evaluation reproduces the paper's comparison, and its command line behaves.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{agent, assert_refused};

use bloodscan_agent::evaluate::{Method, evaluate};
use bloodscan_agent::sim::scenario::Scenario;

#[test]
fn plain_skews_low_and_the_smart_stacks_centre() {
    let sc = Scenario::default_blood();
    let run = |m| evaluate(&sc, m, 16, 5, |_, _| {}).unwrap().2;
    let plain = run(Method::Plain);
    let h = &plain.sharpest_index_histogram;
    assert!(plain.central_three_fraction < 0.5, "plain {h:?}");
    assert!(
        h[..4].iter().sum::<u64>() > h[5..].iter().sum::<u64>(),
        "plain does not skew low: {h:?}"
    );

    let paper = run(Method::SmartPaper);
    assert!(
        paper.central_three_fraction >= 0.9,
        "smart-paper {:?}",
        paper.sharpest_index_histogram
    );

    let smart = run(Method::Smart);
    assert!(
        smart.central_three_fraction >= 0.95,
        "smart {:?}",
        smart.sharpest_index_histogram
    );
    assert!(
        smart.focus_error_um.p95 <= 0.5,
        "{:?}",
        smart.focus_error_um
    );
    assert_eq!(smart.unflagged_misses, 0);
    assert!(
        smart.modelled_s_per_site < paper.modelled_s_per_site,
        "smart {} s vs paper {} s",
        smart.modelled_s_per_site,
        paper.modelled_s_per_site
    );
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
            "modelled_min_per_10x10x9_scan",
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
fn bad_evaluation_arguments_fail_before_any_motion() {
    let dir = std::env::temp_dir().join(format!("bloodscan-eval-bad-{}", std::process::id()));
    for (args, needle) in [
        (vec!["--method", "fastest"], "unknown method `fastest`"),
        (vec!["--sites", "0"], "--sites"),
        (vec!["--method", "plain,smart"], "--compare"),
        (vec!["--sites", "100000000"], "--sites"),
    ] {
        let out = agent(&[&["evaluate", "--out", dir.to_str().unwrap()][..], &args].concat());
        assert_refused(&out, 1, needle);
    }
    assert!(!dir.join("summary.json").exists());
}

#[test]
fn autofocus_durations_reproduce_the_papers_within_15_percent() {
    // Modelled (virtual-clock) durations: deterministic, not a timing of this machine.
    let sc = Scenario::default_blood();
    for (method, paper_s) in [
        (Method::AutofocusFast, 4.1),
        (Method::AutofocusLaplacian, 14.9),
    ] {
        let s = evaluate(&sc, method, 4, 2, |_, _| {}).unwrap().2;
        let ratio = s.procedure_s_mean / paper_s;
        assert!(
            (0.85..=1.15).contains(&ratio),
            "{method}: {:.2} s vs the paper's {paper_s} s",
            s.procedure_s_mean
        );
    }
}
