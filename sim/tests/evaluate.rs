//! The evaluation reproduces the paper's comparison (its command line: `agent/tests/evaluate_cli.rs`).

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_protocol::Method;
use bloodscan_sim::evaluate::{EvalMethod, evaluate};
use bloodscan_sim::scenario::Scenario;

#[test]
fn plain_skews_low_and_the_smart_stacks_centre() {
    let sc = Scenario::default_blood();
    let run = |m| evaluate(&sc, m, 16, 5, |_, _| {}).unwrap().2;
    let plain = run(EvalMethod::Scan(Method::Plain));
    let h = &plain.sharpest_index_histogram;
    assert!(plain.central_three_fraction < 0.5, "plain {h:?}");
    assert!(
        h[..4].iter().sum::<u64>() > h[5..].iter().sum::<u64>(),
        "plain does not skew low: {h:?}"
    );

    let paper = run(EvalMethod::Scan(Method::SmartPaper));
    assert!(
        paper.central_three_fraction >= 0.9,
        "smart-paper {:?}",
        paper.sharpest_index_histogram
    );

    let smart = run(EvalMethod::Scan(Method::Smart));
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
fn autofocus_durations_reproduce_the_papers_within_15_percent() {
    // Modelled (virtual-clock) durations: deterministic, not a timing of this machine.
    let sc = Scenario::default_blood();
    for (method, paper_s) in [
        (EvalMethod::AutofocusFast, 4.1),
        (EvalMethod::AutofocusLaplacian, 14.9),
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
