//! The `openflexure` backend against the real frameworks: `tests/openflexure/server.py`, an
//! OpenFlexure-v3-shaped server on LabThings-FastAPI 0.0.10, and `server_v2.py`, the v2 routes on
//! LabThings 1.3.2 (Flask: a POST that blocks up to 1 s, UUID ids, no `timeStarted`), both
//! installed from PyPI by `.ci/run`, with a simulated camera whose blur grows with the distance
//! from a focus height. The backend runs the smart stack over a 3 × 3 grid with focus at the
//! start height and 600–900 steps away, on each.
//!
//! The server's camera costs time per frame as OpenFlexure's simulated camera does, more the
//! more blurred (by that camera's σ = |dz|/25 px), so the stream falls from 10 fps in focus to
//! about 1 fps far out; a starved run holds it to 2 fps. The simulation's depth of field is ±25
//! steps (blur under half a pixel, `DOF_STEPS` in the server); every site must be accepted, none
//! failed for lack of frames, with its focused image within it and the p95 within 5 steps.
//!
//! The same server with `--fault` misbehaves as broken hardware does (a move that never ends,
//! one that loses steps, a still that is not a JPEG, a process that dies mid-move): the site fails
//! with that reason, the stage is left stopped and nothing is kept as if focused.
//!
//! The interpreter is `BLOODSCAN_PYTHON` or `python3`; without labthings-fastapi it fails, with
//! the command that installs it.

#![cfg(unix)]
// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use bloodscan_microscope::device::{Device, OpenflexureDevice, Rig, RigOptics};
use bloodscan_microscope::hardware::Steps3;
use bloodscan_microscope::procedures::method::MethodFocus;
use bloodscan_microscope::procedures::scan::{ScanPlan, SiteResult, run_scan};
use bloodscan_microscope::procedures::sink::{self, Flow};
use bloodscan_microscope::procedures::{Hardware, NOMINAL_Z_STEP_UM};
use bloodscan_protocol::{Method, StackOutcome};

/// The simulation's depth of field, steps (the server's `DOF_STEPS`).
const DOF_STEPS: i64 = 25;
/// The target for the focused images' p95 distance from focus, steps.
const P95_STEPS: i64 = 5;

#[path = "../../tests/openflexure/framework.rs"]
mod framework;

/// A 3 × 3 smart-stack scan of `images`-image stacks through the backend; every site's result.
fn scan(focus_z: i64, images: usize) -> Vec<SiteResult> {
    scan_with(focus_z, images, &[])
}

/// [`scan`] on a server started with `args` besides its focus.
fn scan_with(focus_z: i64, images: usize, args: &[&str]) -> Vec<SiteResult> {
    let focus = focus_z.to_string();
    let mut all = vec!["--focus-z", &focus];
    all.extend_from_slice(args);
    let server = framework::start(env!("CARGO_MANIFEST_DIR"), &all);
    scan_through(&server, 3, images)
}

/// [`scan_with`] through the v2 server on LabThings 1.x (`server_v2.py`).
fn scan_v2(focus_z: i64, images: usize, args: &[&str]) -> Vec<SiteResult> {
    let focus = focus_z.to_string();
    let mut all = vec!["--focus-z", &focus];
    all.extend_from_slice(args);
    let server = framework::start_v2(env!("CARGO_MANIFEST_DIR"), &all);
    scan_through(&server, 3, images)
}

/// The backend on `server`, its API probed.
fn open(server: &framework::Framework) -> Rig {
    let device = Device::Openflexure(OpenflexureDevice {
        url: server.url.clone(),
        api: None,
        optics: RigOptics::default(),
    });
    device.open().unwrap()
}

/// An `n` × `n` smart-stack scan through the backend on `server`, stacks of `images` images
/// 10 steps apart; every site's result.
fn scan_through(server: &framework::Framework, n: u32, images: usize) -> Vec<SiteResult> {
    let mut rig = open(server);
    let plan = ScanPlan {
        nx: n,
        ny: n,
        overlap: 0.4,
        fov_um: rig.fov_um,
        xy_step_um: rig.xy_step_um,
        centre: Steps3::default(),
    };
    let sites = plan.sites(&rig.stage.travel()).unwrap();
    let mut focus = MethodFocus::configured(
        Method::Smart,
        bloodscan_microscope::hardware::Resolution::DOWNSAMPLED,
        images,
        10,
    );
    let mut hw = Hardware {
        stage: rig.stage.as_mut(),
        camera: rig.camera.as_mut(),
        clock: rig.clock.as_ref(),
    };
    let mut results = Vec::new();
    let mut keep = sink::from_fn(|site: &SiteResult| {
        results.push(site.clone());
        Ok::<_, bloodscan_microscope::procedures::ProcedureError>(Flow::Continue)
    });
    run_scan(&mut hw, &sites, 0, 0, &mut focus, &mut keep).unwrap();
    results
}

fn assert_every_site_focused(results: &[SiteResult], focus_z: i64) {
    let run = std::thread::current().name().unwrap_or("scan").to_string();
    let report: Vec<String> = results
        .iter()
        .map(|r| {
            let d = &r.diagnostics;
            let decisions: Vec<String> = d
                .decisions
                .iter()
                .map(|n| format!("{:.1} s {}", n.t_s, n.text))
                .collect();
            format!(
                "site {}: {:?}, focused z {:?}, {} restarts, error {:?}, warnings {:?}, \
                 decisions {decisions:#?}",
                r.index,
                d.outcome,
                d.focused_z_steps(),
                d.restarts,
                d.error,
                d.warnings
            )
        })
        .collect();
    // The figures, shown with --nocapture: error from focus (µm at the nominal step) and the
    // procedure's time per site on this server's clock.
    let mut errors: Vec<i64> = results
        .iter()
        .filter_map(|r| r.diagnostics.focused_z_steps().map(|z| (z - focus_z).abs()))
        .collect();
    errors.sort_unstable();
    let um = |steps: i64| steps as f64 * NOMINAL_Z_STEP_UM;
    // Nearest rank.
    let p95 = errors
        .get((errors.len() * 95).div_ceil(100).saturating_sub(1))
        .copied()
        .unwrap_or(0);
    let seconds: Vec<f64> = results.iter().map(|r| r.diagnostics.modelled_s).collect();
    let paces: Vec<String> = results
        .iter()
        .map(|r| {
            let d = &r.diagnostics;
            let sweep = d.initial_sweep.as_ref().and_then(|c| c.pace.as_ref());
            let laplacian = d
                .decisions
                .iter()
                .any(|n| n.text.contains("stepwise Laplacian search"));
            sweep.map_or_else(
                || "no sweep".to_string(),
                |p| {
                    format!(
                        "{:.1} Hz, {:.0} µm/s, {} segments, {} across{}{}",
                        p.frame_rate_hz,
                        p.speed_um_per_s,
                        p.segments,
                        p.frames_across_peak,
                        if p.rerun { ", re-run" } else { "" },
                        if laplacian { ", laplacian" } else { "" }
                    )
                },
            )
        })
        .collect();
    println!(
        "{run}: focus at {focus_z}: |focused z - focus| steps {errors:?}; p95 {:.2} µm ({p95} steps), \
         max {:.2} µm; {:.1} s per site (procedure, mean); initial sweeps: {paces:?}",
        um(p95),
        um(errors.last().copied().unwrap_or(0)),
        seconds.iter().sum::<f64>() / seconds.len().max(1) as f64
    );
    assert_eq!(results.len(), 9, "{report:#?}");
    // The first sites sweep; later ones may skip it where their neighbours' peaks agreed
    // with the focal-surface prediction.
    assert!(
        results[..3]
            .iter()
            .all(|r| r.diagnostics.initial_sweep.is_some()),
        "{report:#?}"
    );
    for r in results {
        let d = &r.diagnostics;
        assert_eq!(d.outcome, StackOutcome::Accepted, "{report:#?}");
        let z = d.focused_z_steps().unwrap();
        assert!((z - focus_z).abs() <= DOF_STEPS, "{report:#?}");
        if let Some(sweep) = d.initial_sweep.as_ref() {
            let pace = sweep.pace.as_ref().expect("a sweep records its pace");
            assert!(
                pace.frame_rate_hz > 0.0 && pace.speed_um_per_s > 0.0 && pace.segments >= 1,
                "{pace:?}"
            );
        }
    }
    assert!(p95 <= P95_STEPS, "p95 {p95} steps: {errors:?}");
}

/// One of the conformance scans: its name and how to run and check it.
type Run = (&'static str, fn());

fn v3_at_focus() {
    assert_every_site_focused(&scan(0, 9), 0);
}

fn v3_far_five_images() {
    // The stack of the real server's site that accepted noise: five images of 10 steps.
    assert_every_site_focused(&scan(600, 5), 600);
}

fn v3_starved_far() {
    // A busy Pi or a slow network: the stream never exceeds 2 fps, and far out it gives 1.
    assert_every_site_focused(&scan_with(600, 9, &["--max-fps", "2"]), 600);
}

fn v2_at_focus() {
    assert_every_site_focused(&scan_v2(0, 9, &[]), 0);
}

fn v2_far() {
    assert_every_site_focused(&scan_v2(600, 9, &[]), 600);
}

fn v2_starved_far() {
    assert_every_site_focused(&scan_v2(600, 9, &["--max-fps", "2"]), 600);
}

#[test]
fn scans_through_both_frameworks_focus_every_site_at_focus_far_away_and_starved() {
    // The scans run side by side: each waits on its server's real time, not on a core.
    let runs: [Run; 6] = [
        ("v3, focus at the start", v3_at_focus),
        (
            "v3, focus 600 steps away, 5-image stacks",
            v3_far_five_images,
        ),
        ("v3, 600 steps away, stream held to 2 fps", v3_starved_far),
        ("v2, focus at the start", v2_at_focus),
        ("v2, focus 600 steps away", v2_far),
        ("v2, 600 steps away, stream held to 2 fps", v2_starved_far),
    ];
    let failed: Vec<String> = std::thread::scope(|s| {
        let handles: Vec<_> = runs
            .iter()
            .map(|&(name, run)| {
                let thread = std::thread::Builder::new().name(name.to_string());
                (
                    name,
                    thread.spawn_scoped(s, run).expect("a scan thread starts"),
                )
            })
            .collect();
        handles
            .into_iter()
            .filter_map(|(name, h)| {
                h.join().err().map(|e| {
                    let why = e
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| e.downcast_ref::<&str>().map(|s| (*s).to_string()))
                        .unwrap_or_default();
                    format!("{name}: {why}")
                })
            })
            .collect()
    });
    assert!(failed.is_empty(), "{failed:#?}");
}

#[test]
fn a_v2_move_request_held_for_a_second_loses_none_of_its_frames() {
    let server = framework::start_v2(env!("CARGO_MANIFEST_DIR"), &[]);
    let mut rig = open(&server);
    let clock = rig.clock.as_ref();
    // A 3,000-step move at 1,000 steps/s: LabThings 1.x holds its POST for 1 s.
    let t0 = clock.now_s();
    rig.stage.start_move_to(Steps3::z(3000)).unwrap();
    let held_s = clock.now_s() - t0;
    assert!(held_s > 0.9, "the framework held the request {held_s:.2} s");
    // The frames of that second are still handed out, from the move's start.
    let first = rig.camera.preview_frame_since(t0).unwrap();
    assert!(
        first.t_s - t0 < 0.4,
        "the first frame kept is {:.2} s after the move started",
        first.t_s - t0
    );
    rig.stage.wait_until_stopped(10.0).unwrap();
    // The move is timed from the action's own `timeRequested` (v2 sends no `timeStarted`).
    let (a, b) = rig
        .stage
        .last_move_span_s()
        .expect("a span from the action's timestamps");
    assert!(
        (a - t0).abs() < 0.2 && (b - a - 3.0).abs() < 0.3,
        "{a:.2}..{b:.2} from {t0:.2}"
    );
}

#[test]
fn a_refusal_inside_a_framework_action_reaches_the_backend_in_the_servers_words() {
    use bloodscan_microscope::hardware::HardwareError;
    let server = framework::start(env!("CARGO_MANIFEST_DIR"), &[]);
    let mut rig = open(&server);
    // Inside the agent's travel, beyond the stage's: the action raises, the framework logs it.
    match rig.stage.move_to(Steps3::z(35_000), 10.0) {
        Err(HardwareError::Protocol { message, .. }) => {
            assert!(message.contains("beyond the stage's travel"), "{message}");
            assert!(
                message.contains("/action_invocations/"),
                "names the route: {message}"
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        rig.stage.position().unwrap(),
        Steps3::default(),
        "it did not move"
    );
}

/// One site through a server that misbehaves as `fault` (see `server.py`) after `after` good
/// moves or stills; the site's result and the server, still running unless it died.
fn faulty_site(fault: &str, after: u32) -> (SiteResult, framework::Framework) {
    let after = after.to_string();
    let server = framework::start(
        env!("CARGO_MANIFEST_DIR"),
        &["--fault", fault, "--fault-after", &after],
    );
    let mut results = scan_through(&server, 1, 9);
    assert_eq!(results.len(), 1);
    (results.remove(0), server)
}

/// A failed site: its reason recorded once, no still kept as if it were focused.
fn assert_failed_with(site: &SiteResult, reason: &str) {
    let d = &site.diagnostics;
    assert_eq!(d.outcome, StackOutcome::Failed, "{d:#?}");
    let error = d.error.as_deref().unwrap_or_default();
    assert!(error.contains(reason), "{reason:?} in {error:?}");
    assert!(site.stills.is_empty(), "no still of a failed site is kept");
    assert_eq!(d.focused_z_steps(), None, "{d:#?}");
}

/// The framework stage's own `moving` property.
fn moving(server: &framework::Framework) -> bool {
    let url = format!("{}/stage/moving", server.url);
    let body = reqwest::blocking::get(&url).and_then(|r| r.text()).unwrap();
    serde_json::from_str(&body).unwrap()
}

#[test]
fn a_move_that_never_ends_fails_the_site_within_the_move_limit_and_is_stopped() {
    let (site, server) = faulty_site("hang", 3);
    assert_failed_with(&site, "did not answer within 30 s");
    assert!(
        !moving(&server),
        "the stalled move was cancelled on the server"
    );
}

#[test]
fn a_move_that_loses_steps_fails_the_site_as_a_position_that_contradicts_it() {
    let (site, server) = faulty_site("short", 3);
    assert_failed_with(&site, "position contradicts the move");
    assert!(!moving(&server));
}

#[test]
fn a_still_that_is_not_a_jpeg_fails_the_site() {
    let (site, _server) = faulty_site("garbage", 2);
    assert_failed_with(&site, "not a JPEG");
}

#[test]
fn a_server_that_dies_mid_move_fails_the_site_as_disconnected() {
    let (site, _server) = faulty_site("exit", 3);
    assert_failed_with(&site, "disconnected");
}
