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
fn the_smart_stack_puts_the_sharpest_image_exactly_central_on_hard_seeds() {
    // Seeds 2 and 5 are where predicting a site from a plane through the last four (the
    // earlier local guess) left 79 % and 76 % of 100 stacks exactly central; carrying the last
    // site's peak along the focal plane gives 85 % and 84 %. Over their first 40 sites the old
    // guess gave 79 % pooled, the new one 86 %.
    let sc = Scenario::default_blood();
    let runs: Vec<_> = std::thread::scope(|scope| {
        let handles: Vec<_> = [2, 5]
            .map(|seed| {
                let sc = &sc;
                scope.spawn(move || {
                    evaluate(sc, EvalMethod::Scan(Method::Smart), 40, seed, |_, _| {})
                        .unwrap()
                        .2
                })
            })
            .into_iter()
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let (mut exact, mut counted) = (0, 0);
    for s in &runs {
        let h = &s.sharpest_index_histogram;
        exact += h[h.len() / 2];
        counted += h.iter().sum::<u64>();
        assert_eq!(s.unflagged_misses, 0, "{h:?}");
    }
    let fraction = exact as f64 / counted as f64;
    assert!(
        fraction >= 0.83,
        "{exact} of {counted} exactly central: {:?}",
        runs.iter()
            .map(|s| &s.sharpest_index_histogram)
            .collect::<Vec<_>>()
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

#[test]
fn an_empty_slide_is_reported_site_by_site_as_no_sample_quickly() {
    let mut sc = Scenario::default_blood();
    sc.sample.kind = bloodscan_sim::scenario::SampleKind::Empty;
    // More sites than a job's stop rule allows to fail in a row: an evaluation runs them all.
    let (rows, diags, s) = evaluate(&sc, EvalMethod::Scan(Method::Smart), 5, 2, |_, _| {}).unwrap();
    assert_eq!((s.stacks, s.no_sample, s.failed), (5, 5, 0), "{s:?}");
    assert_eq!(s.unflagged_misses, 0);
    for (r, d) in rows.iter().zip(&diags) {
        assert!(
            r.procedure_s <= 8.0,
            "site {} took {} s",
            r.site,
            r.procedure_s
        );
        assert_eq!(d.error, None, "a finding about the slide is not an error");
        // The outcome says it; the reason is a note (no doubt about an image: there is none).
        assert!(
            d.notes
                .iter()
                .any(|w| w.starts_with("no sample in this field"))
        );
    }
}

#[test]
fn capture_failures_are_retaken_and_never_pass_unflagged() {
    let mut sc = Scenario::default_blood();
    sc.camera.capture_failure_rate = 0.1;
    let (_, diags, s) = evaluate(&sc, EvalMethod::Scan(Method::Smart), 9, 4, |_, _| {}).unwrap();
    assert_eq!(s.unflagged_misses, 0, "{s:?}");
    assert!(s.focus_error_um.max <= s.depth_of_field_um, "{s:?}");
    let retakes: u32 = diags.iter().map(|d| d.retakes).sum();
    let rejected = diags
        .iter()
        .flat_map(|d| &d.stack)
        .filter(|i| i.rejected.is_some())
        .count();
    assert!(retakes > 0, "9 sites at 10 % must meet a capture failure");
    assert_eq!(
        rejected, retakes as usize,
        "every retake names the still it replaced"
    );
    assert!(
        diags
            .iter()
            .flat_map(|d| &d.stack)
            .all(|i| !(i.rejected.is_some() && i.in_final_stack)),
        "a rejected still stays out of the final stack"
    );
}

#[test]
fn every_stack_size_a_job_may_ask_for_is_centred_and_none_is_accepted_out_of_focus() {
    use bloodscan_sim::evaluate::{StackShape, Via, evaluate_via};
    let sc = Scenario::default_blood();
    // The smallest stack and a small one (both judged over 7, the central 3 or 5 kept) and a
    // large one, on seeds of their own.
    let runs: Vec<_> = std::thread::scope(|scope| {
        let handles: Vec<_> = [(3, 10, 7), (5, 10, 8), (15, 10, 9)]
            .map(|(images, dz_steps, seed)| {
                let sc = &sc;
                scope.spawn(move || {
                    let shape = StackShape { images, dz_steps };
                    let m = EvalMethod::Scan(Method::Smart);
                    let s = evaluate_via(sc, m, 9, seed, shape, Via::Direct, |_, _| {})
                        .unwrap()
                        .2;
                    (images, s)
                })
            })
            .into();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (images, s) in runs {
        assert_eq!(s.images, images);
        assert_eq!(s.sharpest_index_histogram.len(), images);
        assert_eq!(s.failed, 0, "{images} images: {s:?}");
        assert!(
            s.central_three_fraction >= 0.99,
            "{images} images: {:?}",
            s.sharpest_index_histogram
        );
        assert!(s.focus_error_um.p95 <= 0.5, "{images} images: {s:?}");
        assert_eq!(s.unflagged_misses, 0, "{images} images");
        assert_eq!(s.accepted_out_of_focus, 0, "{images} images");
    }
}

/// A scenario file of the repository's suite.
fn suite_scenario(name: &str) -> Scenario {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenarios")
        .join(format!("{name}.toml"));
    Scenario::load(&path).unwrap()
}

#[test]
fn weakly_stained_cells_are_focused_on_their_stain_not_on_the_phase_peak() {
    let sc = suite_scenario("weak-stain");
    let (_, diags, s) = evaluate(&sc, EvalMethod::Scan(Method::Smart), 9, 2, |_, _| {}).unwrap();
    assert!(s.focus_error_um.p95 <= 0.5, "{:?}", s.focus_error_um);
    assert_eq!(s.unflagged_misses, 0, "{s:?}");
    // The first site found the achromatic measures off and said so in a note, not a warning.
    let switched = diags
        .iter()
        .filter(|d| d.notes.iter().any(|n| n.contains("judging by the stain")))
        .count();
    assert!(switched >= 1, "{:?}", diags[0].notes);
    assert!(
        diags.iter().all(|d| d.warnings.is_empty()),
        "{:?}",
        diags[0].warnings
    );
    // The paper's procedure, blind to colour, centres on the phase peak: microns off.
    let (_, _, paper) =
        evaluate(&sc, EvalMethod::Scan(Method::SmartPaper), 4, 2, |_, _| {}).unwrap();
    assert!(
        paper.focus_error_um.median > 1.0,
        "{:?}",
        paper.focus_error_um
    );
}

#[test]
fn a_stage_with_another_step_and_a_short_working_distance_loses_no_site() {
    let sc = suite_scenario("misstated-step");
    let (_, diags, s) = evaluate(&sc, EvalMethod::Scan(Method::Smart), 9, 3, |_, _| {}).unwrap();
    assert_eq!(
        s.failed,
        0,
        "{:?}",
        diags.iter().map(|d| &d.error).collect::<Vec<_>>()
    );
    assert!(s.focus_error_um.p95 <= 0.5, "{:?}", s.focus_error_um);
    // The first sweep met the slide once (a warning there); no later site did.
    let struck: Vec<usize> = (0..diags.len())
        .filter(|&k| {
            diags[k]
                .warnings
                .iter()
                .any(|w| w.contains("met the slide"))
        })
        .collect();
    assert_eq!(struck, vec![0], "{:?}", diags[0].warnings);
    assert!(s.flagged <= 2, "{s:?}");
    // The full sweeps' peak widths gave the stage's real step away (one sweep's width is good
    // to about 20 %; the last full sweep's stands), with one warning.
    let check = diags.last().and_then(|d| d.z_step.clone()).unwrap();
    assert!(
        check.suspect && (check.implied_um - 0.08).abs() < 0.015,
        "{check:?}"
    );
    let warned = diags
        .iter()
        .filter(|d| d.warnings.iter().any(|w| w.contains("z step looks like")))
        .count();
    assert_eq!(warned, 1);
    // The default stage raises no such doubt.
    let (_, diags, _) = evaluate(
        &Scenario::default_blood(),
        EvalMethod::Scan(Method::Smart),
        2,
        3,
        |_, _| {},
    )
    .unwrap();
    assert!(
        diags
            .iter()
            .all(|d| d.z_step.as_ref().is_some_and(|c| !c.suspect))
    );
}
