//! Sites recorded on real OpenFlexure servers, replayed through the smart stack's decisions.
//!
//! `cases/openflexure-v3-real-site1-accepted-134-steps-off.json` is the agent's own record of a
//! site on the real OpenFlexure v3 server (its simulated camera), unedited: a weak initial sweep
//! (8 frames, a misshapen peak), a second curve of one frame (lag assumed 0), a stack of five
//! placed by that sweep at z 134…174 whose JPEG sizes are noise around the background, and an
//! order-4 fit through the five points that interpolated them and was accepted 134 steps
//! (≈ 6.7 µm) above focus. The previous site had a clean fit at z 2.
//!
//! The record keeps each still's JPEG size but not the preview frame read after it nor the
//! still's Laplacian. The replay gives every preview frame the size the sweep saw near the stack
//! (7,180 bytes at z 131: the stack passed the sweep-similarity test on the real server) and
//! Laplacians flat within noise, so the judgement rests on the JPEG sizes as it did there.

// A panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_microscope::hardware::Steps3;
use bloodscan_microscope::procedures::Sweep;
use bloodscan_microscope::procedures::smart_stack::decide::{
    Capture, Note, Observation, Purpose, SmartStack, Step,
};
use bloodscan_microscope::procedures::smart_stack::{SiteMemory, SmartStackSettings};
use bloodscan_protocol::{CurveRecord, StackDiagnostics};

const CASE: &str = include_str!("cases/openflexure-v3-real-site1-accepted-134-steps-off.json");

fn case() -> StackDiagnostics {
    serde_json::from_str(CASE).expect("the recorded site parses as a site's diagnostics")
}

fn sweep(record: &CurveRecord) -> Sweep {
    Sweep {
        samples: record.samples.clone(),
        from_z_steps: record.from_z_steps,
        to_z_steps: record.to_z_steps,
        pace: None,
    }
}

/// The job's stack: 5 images of 10 steps, with every improvement. By default a 5-image job is
/// judged over 7 images; the recorded site took 5, so `judged_5` replays exactly those.
fn settings(judged_5: bool) -> SmartStackSettings {
    let mut s = SmartStackSettings::improved();
    s.stack.images = 5;
    s.stack.dz_steps = 10;
    if judged_5 {
        s.min_judged_images = 5;
    }
    s
}

/// Drives the machine through the recorded sweeps; returns the step after the second curve.
fn through_the_sweeps(m: &mut SmartStack, d: &StackDiagnostics, at: Steps3) -> Step {
    let first = d.initial_sweep.as_ref().expect("an initial sweep");
    let second = d.second_curve.as_ref().expect("a second curve");
    let Step::MoveTo { z_steps, .. } = m.decide(Observation::Started { at }).unwrap() else {
        panic!("the site starts below its sweep");
    };
    let Step::Sweep {
        from_z_steps,
        to_z_steps,
        ..
    } = m.decide(Observation::Moved { z_steps }).unwrap()
    else {
        panic!("then sweeps");
    };
    assert_eq!(
        (from_z_steps, to_z_steps),
        (first.from_z_steps, first.to_z_steps),
        "the replay sweeps the recorded range"
    );
    let Step::Sweep { from_z_steps, .. } = m.decide(Observation::Swept(sweep(first))).unwrap()
    else {
        panic!("then the second curve");
    };
    assert_eq!(from_z_steps, second.from_z_steps);
    m.decide(Observation::Swept(sweep(second))).unwrap()
}

fn notes(m: &mut SmartStack) -> Vec<String> {
    m.take_notes()
        .into_iter()
        .map(|n| match n {
            Note::Decide(t) => t,
            Note::Inform(t) => format!("note: {t}"),
            Note::Warn(t) => format!("warning: {t}"),
        })
        .collect()
}

#[test]
fn the_recorded_noise_stack_is_not_accepted() {
    // Judged over the five images it took, as on the real server.
    let d = case();
    assert_eq!(d.outcome, bloodscan_protocol::StackOutcome::Accepted);
    // As it happened: no neighbour to weigh the sweep against, so the stack goes where the
    // sweep put it.
    let mut m = SmartStack::new(settings(true), 2, SiteMemory::default()).unwrap();
    let Step::MoveTo { z_steps, .. } = through_the_sweeps(&mut m, &d, Steps3::z(2)) else {
        panic!("to the stack start");
    };
    assert_eq!(z_steps, d.stack[0].z_steps, "the stack starts where it did");
    let mut next = m.decide(Observation::Moved { z_steps }).unwrap();
    let laplacians = [10.3, 10.1, 10.2, 10.0, 10.2];
    for (k, image) in d.stack.iter().enumerate() {
        let Step::Capture { z_steps, .. } = next else {
            panic!("image {k} of the recorded stack: {next:?}");
        };
        assert_eq!(z_steps, image.z_steps, "image {k} where it was taken");
        next = m
            .decide(Observation::Captured(Capture {
                z_steps,
                record: k,
                still_size_bytes: image.jpeg_size_bytes as f64,
                preview_size_bytes: 7_180.0,
                laplacian: Some(laplacians[k]),
                // The recorded case predates the stain measure.
                stain: None,
                capture_failure: None,
            }))
            .unwrap();
    }
    let said = notes(&mut m);
    match &next {
        // A restart (below the stack, or the Laplacian search of the range).
        Step::MoveTo { purpose, .. } => assert!(
            matches!(
                purpose,
                Purpose::BelowRestartedStack | Purpose::BelowLaplacianSearch
            ),
            "{purpose:?}: {said:?}"
        ),
        Step::Done(end) => assert_ne!(
            end.outcome,
            bloodscan_protocol::StackOutcome::Accepted,
            "{said:?}"
        ),
        other => panic!("neither a restart nor a failure: {other:?}: {said:?}"),
    }
    assert!(
        said.iter().any(|t| t.starts_with("restart")),
        "the reason is recorded: {said:?}"
    );
}

#[test]
fn a_weak_sweep_does_not_overrule_the_last_sites_fitted_peak() {
    let d = case();
    // The previous site, one field to the left, had a clean fit at z 2.
    let memory = SiteMemory {
        focused: vec![(0, 0, 2.0)],
        ..SiteMemory::default()
    };
    let mut m = SmartStack::new(settings(false), 2, memory).unwrap();
    let next = through_the_sweeps(&mut m, &d, Steps3::new(1_000, 0, 2));
    let said = notes(&mut m);
    let Step::MoveTo { z_steps, .. } = next else {
        panic!("to the stack start: {next:?}");
    };
    // Seven images of 10 steps (the central five kept) centred on z 2, started 3 steps low.
    assert!(
        (z_steps - (2 - 30 - 3)).abs() <= 1,
        "stack start {z_steps}: {said:?}"
    );
    assert!(
        said.iter()
            .any(|t| t.contains("whose estimate is weak (8 frames") && t.contains("lag assumed")),
        "which evidence won, and why: {said:?}"
    );
}
