//! The diagnostics record is a contract between agent, server and reviewers: its JSON round-trips,
//! unknown fields are refused, and the final-stack helpers mean what they say.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_protocol::{FinalIx, RecordIx, StackDiagnostics, StackImage, StackOutcome};

fn record() -> StackDiagnostics {
    let image = |z_steps, in_final_stack| StackImage {
        z_steps,
        jpeg_size_bytes: 1000 + z_steps as u64,
        t_s: 0.5,
        in_final_stack,
        rejected: None,
    };
    StackDiagnostics {
        method: "smart".into(),
        outcome: StackOutcome::Accepted,
        focused_index: Some(1),
        sharpest_index: Some(1),
        fitted_peak_z_steps: Some(31.0),
        initial_sweep: None,
        second_curve: None,
        lag_steps: Some(-3.5),
        // One image dropped by an extension: the final stack is z 20, 30, 40.
        stack: vec![
            image(10, false),
            image(20, true),
            image(30, true),
            image(40, true),
        ],
        fit: None,
        moves: Vec::new(),
        decisions: Vec::new(),
        restarts: 0,
        extensions: 1,
        retakes: 0,
        warnings: vec!["a warning".into()],
        notes: vec!["a note".into()],
        z_step: None,
        time_spent: None,
        pixel_size_um: None,
        field_of_view_um: None,
        modelled_s: 12.5,
        wall_s: 0.01,
        error: None,
    }
}

#[test]
fn json_round_trips_and_names_outcomes_in_snake_case() {
    let d = record();
    let json = serde_json::to_value(&d).unwrap();
    assert_eq!(json["outcome"], "accepted");
    assert_eq!(
        serde_json::to_value(StackOutcome::FailsafeTripped).unwrap(),
        "failsafe_tripped"
    );
    let back: StackDiagnostics = serde_json::from_value(json).unwrap();
    assert_eq!(back, d);
}

#[test]
fn unknown_fields_are_refused() {
    let mut json = serde_json::to_value(record()).unwrap();
    json["surprise"] = serde_json::json!(1);
    let err = serde_json::from_value::<StackDiagnostics>(json).unwrap_err();
    assert!(err.to_string().contains("surprise"), "{err}");
}

#[test]
fn the_focused_index_counts_the_final_stack_only() {
    let d = record();
    assert_eq!(
        d.final_indices(),
        vec![RecordIx(1), RecordIx(2), RecordIx(3)]
    );
    assert_eq!(d.focused_record(), Some(RecordIx(2)));
    assert_eq!(d.final_of(RecordIx(3)), Some(FinalIx(2)));
    assert_eq!(
        d.final_of(RecordIx(0)),
        None,
        "a dropped record has no final place"
    );
    assert_eq!(d.focused_z_steps(), Some(30));
    let none = StackDiagnostics {
        focused_index: Some(7),
        ..record()
    };
    assert_eq!(none.focused_z_steps(), None);
}

#[test]
fn a_stack_extended_downward_is_ordered_lowest_first() {
    let mut d = record();
    // Captured last, placed lowest.
    d.stack.push(StackImage {
        z_steps: 0,
        jpeg_size_bytes: 1,
        t_s: 9.0,
        in_final_stack: true,
        rejected: None,
    });
    let finals = d.final_indices();
    assert_eq!(finals[0].get(), d.stack.len() - 1);
    let z: Vec<i64> = finals.iter().map(|&k| d.stack[k.get()].z_steps).collect();
    assert!(z.windows(2).all(|w| w[0] <= w[1]), "{z:?}");
}

#[test]
fn every_outcome_is_named_as_serde_writes_it() {
    for outcome in bloodscan_protocol::StackOutcome::ALL {
        assert_eq!(
            serde_json::to_value(outcome).unwrap(),
            serde_json::Value::String(outcome.as_str().into())
        );
    }
}
