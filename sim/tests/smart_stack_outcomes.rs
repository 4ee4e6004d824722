//! Every outcome of the smart stack, forced on purpose, and every loop shown bounded.

// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_microscope::hardware::{
    Camera, Clock, HardwareError, PreviewFrame, Resolution, Stage, Steps3, Still, Travel,
};
use bloodscan_microscope::procedures::Hardware;
use bloodscan_microscope::procedures::smart_stack::{SiteMemory, SmartStackSettings, smart_stack};
use bloodscan_protocol::{StackDiagnostics, StackOutcome};
use bloodscan_sim::scenario::{SampleKind, Scenario};
use bloodscan_sim::{SimMicroscope, SimTruth};

fn scenario(kind: SampleKind) -> Scenario {
    let mut s = Scenario::default_blood();
    s.sample.kind = kind;
    s
}

/// Runs one site at the origin, starting the sweep around the stage's z of 0.
fn site(
    sc: Scenario,
    settings: &SmartStackSettings,
    memory: &mut SiteMemory,
) -> (StackDiagnostics, SimTruth) {
    let m = SimMicroscope::new(sc);
    let (mut stage, mut camera, clock) = (m.stage(), m.camera(), m.clock());
    let mut hw = Hardware {
        stage: &mut stage,
        camera: &mut camera,
        clock: &clock,
    };
    let name = if settings.improvements.carry_offset {
        "smart"
    } else {
        "smart-paper"
    };
    let (diag, _) = smart_stack(&mut hw, name, settings, 0, memory);
    (diag, m.truth())
}

/// True defocus of the focused image, from the focus motor position now (the stack moved
/// upward throughout, so the play offset is the one its images had).
fn focused_error_um(d: &StackDiagnostics, truth: &SimTruth) -> f64 {
    (d.focused_z_steps().unwrap() as f64 - truth.focus_motor_z_steps()) * truth.step_um()[2]
}

/// The most images any run may take: every attempt's stack plus all its extensions.
fn capture_bound(s: &SmartStackSettings) -> usize {
    (s.stack.images + s.max_extensions as usize) * (s.max_restarts as usize + 1)
}

#[test]
fn a_clean_site_is_accepted_centred_and_in_focus() {
    let s = SmartStackSettings::paper();
    let (d, truth) = site(Scenario::default_blood(), &s, &mut SiteMemory::default());
    assert_eq!(d.outcome, StackOutcome::Accepted, "{:?}", d.decisions);
    assert!(d.warnings.is_empty(), "{:?}", d.warnings);
    let dof = Scenario::default_blood().optics.depth_of_field_um();
    assert!(
        focused_error_um(&d, &truth).abs() <= dof,
        "error {} µm",
        focused_error_um(&d, &truth)
    );
    assert!(
        (3..=5).contains(&d.sharpest_index.unwrap()),
        "{:?}",
        d.sharpest_index
    );
    assert!(
        d.initial_sweep.as_ref().unwrap().clear
            && d.second_curve.is_some()
            && d.lag_steps.is_some()
    );
    let fit = d.fit.as_ref().unwrap();
    assert_eq!(fit.order, 4);
    assert!(
        fit.peak_interior
            && fit.approach_gradient.unwrap() > 0.0
            && fit.regression_gradient.unwrap() < 0.0
    );
}

#[test]
fn a_stack_started_above_focus_restarts_lower() {
    // A wrong learned offset puts the stack 15 µm above focus.
    let s = SmartStackSettings::improved();
    let mut memory = SiteMemory {
        offset_steps: Some(300.0),
        ..SiteMemory::default()
    };
    let (d, truth) = site(Scenario::default_blood(), &s, &mut memory);
    assert!(d.restarts >= 1, "{:?}", d.decisions);
    assert!(d.decisions.iter().any(|x| x.text.contains("restart")));
    assert_eq!(d.outcome, StackOutcome::Accepted, "{:?}", d.decisions);
    assert!(focused_error_um(&d, &truth).abs() <= 0.6);
    assert!(d.stack.len() <= capture_bound(&s));
}

#[test]
fn a_stack_started_below_focus_extends_upward() {
    // A wrong learned offset puts the stack 5 µm below focus: the paper extends upward.
    let s = SmartStackSettings::improved();
    let mut memory = SiteMemory {
        offset_steps: Some(-100.0),
        ..SiteMemory::default()
    };
    let (d, truth) = site(Scenario::default_blood(), &s, &mut memory);
    assert!(
        d.extensions >= 5,
        "{} extensions: {:?}",
        d.extensions,
        d.decisions
    );
    assert_eq!(d.outcome, StackOutcome::Accepted);
    assert!(focused_error_um(&d, &truth).abs() <= 0.6);
    // Every dropped image is marked, and the final stack is exactly `images` long.
    assert_eq!(
        d.stack.iter().filter(|i| i.in_final_stack).count(),
        s.stack.images
    );
    assert_eq!(d.stack.len(), s.stack.images + d.extensions as usize);
}

#[test]
fn extending_past_the_break_height_trips_the_failsafe_and_goes_no_higher() {
    let s = SmartStackSettings {
        break_above_um: 2.0,
        ..SmartStackSettings::improved()
    };
    let mut memory = SiteMemory {
        offset_steps: Some(-200.0),
        ..SiteMemory::default()
    };
    let (d, _) = site(Scenario::default_blood(), &s, &mut memory);
    assert_eq!(
        d.outcome,
        StackOutcome::FailsafeTripped,
        "{:?}",
        d.decisions
    );
    assert!(d.warnings.iter().any(|w| w.contains("break height")));
    let last_stack_move = d
        .moves
        .iter()
        .filter(|m| m.purpose.contains("stack"))
        .map(|m| m.to_z_steps)
        .max()
        .unwrap();
    let highest_image = d.stack.iter().map(|i| i.z_steps).max().unwrap();
    assert!(highest_image <= last_stack_move);
}

#[test]
fn an_inverted_jpeg_peak_fails_the_paper_and_switches_smart_to_the_laplacian() {
    let (d, _) = site(
        scenario(SampleKind::Edge),
        &SmartStackSettings::paper(),
        &mut SiteMemory::default(),
    );
    assert_eq!(d.outcome, StackOutcome::Failed);
    // What the sweep showed is a note: the failure (no usable peak) is the outcome.
    assert!(
        d.notes.iter().any(|w| w.contains("inverted")),
        "{:?}",
        d.notes
    );

    let (d, truth) = site(
        scenario(SampleKind::Edge),
        &SmartStackSettings::improved(),
        &mut SiteMemory::default(),
    );
    assert_eq!(
        d.outcome,
        StackOutcome::Accepted,
        "{:?} {:?}",
        d.warnings,
        d.error
    );
    // Judged by the Laplacian: a note on the method, not a doubt about the image.
    assert!(
        d.notes.iter().any(|w| w.contains("binned Laplacian")),
        "{:?}",
        d.notes
    );
    assert!(d.warnings.is_empty(), "{:?}", d.warnings);
    assert_eq!(d.second_curve.as_ref().unwrap().metric, "laplacian");
    assert!(
        focused_error_um(&d, &truth).abs() <= 0.6,
        "{}",
        focused_error_um(&d, &truth)
    );
}

#[test]
fn an_empty_slide_is_no_sample_after_one_sweep_not_a_failure() {
    for s in [SmartStackSettings::paper(), SmartStackSettings::improved()] {
        let (d, truth) = site(scenario(SampleKind::Empty), &s, &mut SiteMemory::default());
        assert_eq!(d.outcome, StackOutcome::NoSample, "{:?}", d.decisions);
        assert!(
            d.notes
                .iter()
                .any(|w| w.starts_with("no sample in this field")),
            "{:?}",
            d.notes
        );
        assert_eq!(d.error, None, "a finding about the slide, not a fault");
        assert!(d.stack.is_empty());
        assert!(d.second_curve.is_none(), "decided within the one sweep");
        assert!(d.modelled_s <= 8.0, "{} s", d.modelled_s);
        assert_eq!(truth.collisions(), 0);
    }
}

/// A camera that sees only a flat grey field: no metric can ever find a peak.
struct Blind<C: Camera>(C);

fn flat_jpeg(w: u32, h: u32) -> Vec<u8> {
    let grey = vec![180u8; (w * h * 3) as usize];
    bloodscan_sim::render::encode_jpeg(&grey, w as usize, h as usize, 90, false).unwrap()
}

impl<C: Camera> Camera for Blind<C> {
    fn capture_still(&mut self, r: Resolution) -> Result<Still, HardwareError> {
        let mut s = self.0.capture_still(r)?;
        s.jpeg = flat_jpeg(r.width, r.height);
        Ok(s)
    }
    fn next_preview_frame(&mut self) -> Result<PreviewFrame, HardwareError> {
        let mut f = self.0.next_preview_frame()?;
        let r = self.0.preview_resolution();
        f.jpeg = flat_jpeg(r.width, r.height);
        Ok(f)
    }
    fn preview_resolution(&self) -> Resolution {
        self.0.preview_resolution()
    }
}

#[test]
fn a_camera_that_sees_nothing_ends_the_site_in_bounded_work() {
    let m = SimMicroscope::new(Scenario::default_blood());
    let (mut stage, clock) = (m.stage(), m.clock());
    let mut camera = Blind(m.camera());
    let s = SmartStackSettings::improved();
    let mut hw = Hardware {
        stage: &mut stage,
        camera: &mut camera,
        clock: &clock,
    };
    let t0 = clock.now_s();
    let (d, _) = smart_stack(&mut hw, "smart", &s, 0, &mut SiteMemory::default());
    assert_ne!(d.outcome, StackOutcome::Accepted);
    // The outcome flags it; the record says why (a blind camera's flat sweep is `no_sample`,
    // with its reason as a note).
    assert!(!d.warnings.is_empty() || !d.notes.is_empty() || d.error.is_some());
    assert!(d.stack.len() <= capture_bound(&s));
    assert!(
        clock.now_s() - t0 < 600.0,
        "took {} s of modelled time",
        clock.now_s() - t0
    );
}

/// A stage that starts failing after a number of calls, like a motor board that drops off USB.
struct Failing<S: Stage> {
    inner: S,
    calls_left: usize,
}

impl<S: Stage> Failing<S> {
    fn tick(&mut self) -> Result<(), HardwareError> {
        if self.calls_left == 0 {
            return Err(HardwareError::Disconnected {
                device: "test stage",
                message: "gone".into(),
            });
        }
        self.calls_left -= 1;
        Ok(())
    }
}

impl<S: Stage> Stage for Failing<S> {
    fn position(&mut self) -> Result<Steps3, HardwareError> {
        self.tick()?;
        self.inner.position()
    }
    fn start_move_to(&mut self, target: Steps3) -> Result<(), HardwareError> {
        self.tick()?;
        self.inner.start_move_to(target)
    }
    fn is_moving(&mut self) -> Result<bool, HardwareError> {
        self.tick()?;
        self.inner.is_moving()
    }
    fn wait_until_stopped(&mut self, timeout_s: f64) -> Result<Steps3, HardwareError> {
        self.tick()?;
        self.inner.wait_until_stopped(timeout_s)
    }
    fn stop(&mut self) -> Result<Steps3, HardwareError> {
        self.inner.stop()
    }
    fn travel(&self) -> Travel {
        self.inner.travel()
    }
}

/// One `smart` site on a fresh microscope whose stage fails after `calls` calls; returns the
/// record, the calls left, and the microscope (to inspect afterwards).
fn site_with_failing_stage(calls: usize) -> (StackDiagnostics, usize, SimMicroscope) {
    let m = SimMicroscope::new(Scenario::default_blood());
    let (mut camera, clock) = (m.camera(), m.clock());
    let mut stage = Failing {
        inner: m.stage(),
        calls_left: calls,
    };
    let mut hw = Hardware {
        stage: &mut stage,
        camera: &mut camera,
        clock: &clock,
    };
    let (d, _) = smart_stack(
        &mut hw,
        "smart",
        &SmartStackSettings::improved(),
        0,
        &mut SiteMemory::default(),
    );
    (d, stage.calls_left, m)
}

#[test]
fn a_stage_fault_mid_procedure_ends_the_site_as_failed_and_stops_the_stage() {
    // Count the stage calls of a clean site, then fail early, midway and at the very last call.
    let (d, left, _) = site_with_failing_stage(usize::MAX);
    assert_eq!(d.outcome, StackOutcome::Accepted);
    let total = usize::MAX - left;
    for calls in [total / 10, total / 2, total - 1] {
        let (d, _, m) = site_with_failing_stage(calls);
        assert_eq!(d.outcome, StackOutcome::Failed, "after {calls} calls");
        assert!(
            d.error.as_deref().unwrap().contains("disconnected"),
            "{:?}",
            d.error
        );
        assert!(
            !m.stage().is_moving().unwrap(),
            "stage left moving after a fault"
        );
    }
}

#[test]
fn impossible_stacks_are_refused_before_any_motion() {
    let base = SmartStackSettings::paper();
    let mut even = base.clone();
    even.stack.images = 8;
    let mut flat = base.clone();
    flat.stack.dz_steps = 0;
    let mut tiny = base.clone();
    tiny.stack.images = 1;
    for (s, needle) in [(even, "odd"), (flat, "dz"), (tiny, "odd")] {
        let (d, truth) = site(Scenario::default_blood(), &s, &mut SiteMemory::default());
        assert_eq!(d.outcome, StackOutcome::Failed);
        assert!(
            d.error.as_deref().unwrap().contains(needle),
            "{:?}",
            d.error
        );
        assert!(d.moves.is_empty(), "moved before refusing: {:?}", d.moves);
        assert_eq!(truth.physical_um()[2], 0.0);
    }
}

#[test]
fn the_looping_autofocus_recentres_and_stays_within_its_tries() {
    use bloodscan_microscope::procedures::Recorder;
    use bloodscan_microscope::procedures::autofocus::{LoopingAutofocus, looping_autofocus};
    let settings = LoopingAutofocus::default();
    let sweeps = |d: &StackDiagnostics| {
        d.moves
            .iter()
            .filter(|m| m.purpose == "looping autofocus: sweep")
            .count()
    };
    for (start_z, needs_recentring) in [(0, false), (-3000, true)] {
        let m = SimMicroscope::new(Scenario::default_blood());
        let (mut stage, mut camera, clock, truth) = (m.stage(), m.camera(), m.clock(), m.truth());
        stage.move_to(Steps3::z(start_z), 60.0).unwrap();
        let mut hw = Hardware {
            stage: &mut stage,
            camera: &mut camera,
            clock: &clock,
        };
        let mut rec = Recorder::new("looping", &clock);
        let (_, found) = looping_autofocus(&mut hw, &mut rec, &settings).unwrap();
        let d = rec.finish(&clock, StackOutcome::Unverified);
        assert!(found, "from z {start_z}: {:?}", d.decisions);
        assert!(sweeps(&d) <= settings.max_tries);
        assert_eq!(
            sweeps(&d) > 1,
            needs_recentring,
            "from z {start_z}: {:?}",
            d.decisions
        );
        // Within the fast sweep's frame-latency bias of focus, far inside the 100 µm range.
        assert!(
            truth.defocus_um().abs() < 10.0,
            "from z {start_z}: {} µm",
            truth.defocus_um()
        );
    }
    // A focus far beyond reach: bounded tries, a warning, no success claimed.
    let m = SimMicroscope::new(Scenario::default_blood());
    let (mut stage, mut camera, clock) = (m.stage(), m.camera(), m.clock());
    let mut hw = Hardware {
        stage: &mut stage,
        camera: &mut camera,
        clock: &clock,
    };
    let mut rec = Recorder::new("looping", &clock);
    let few = LoopingAutofocus {
        max_tries: 2,
        ..settings
    };
    hw.stage.move_to(Steps3::z(-12_000), 60.0).unwrap();
    let (_, found) = looping_autofocus(&mut hw, &mut rec, &few).unwrap();
    let d = rec.finish(&clock, StackOutcome::Unverified);
    // No peak anywhere in reach: whether it re-centres or not, it must not claim one.
    assert!(!found, "{:?}", d.decisions);
    assert!(sweeps(&d) <= few.max_tries);
    assert!(
        d.warnings.iter().any(|w| w.contains("no peak")),
        "{:?}",
        d.warnings
    );
}
