//! The real-hardware backends against their doubles, over a real pseudo-terminal and real
//! sockets: protocol, backlash through the tty, bounded moves, faults as typed errors, and scans
//! whose outcomes match the direct simulator's.
//!
//! Everything here runs in real time, so the tests take turns (one lock) rather than compete for
//! the CPU and distort each other's timing.

#![cfg(unix)]
// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use bloodscan_microscope::hardware::openflexure::{ApiVersion, OpenFlexure};
use bloodscan_microscope::hardware::sangaboard::{Firmware, SangaboardStage};
use bloodscan_microscope::hardware::{
    Camera, Clock, HardwareError, RealClock, Resolution, Stage, Steps3, Travel,
};
use bloodscan_protocol::Method;
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::evaluate::{EvalMethod, StackShape, Via, evaluate_via};
use bloodscan_sim::fault::Fault;
use bloodscan_sim::realtime::RealtimeSim;
use bloodscan_sim::scenario::Scenario;
use bloodscan_sim::{openflexure_double, sangaboard_double};

static TURN: Mutex<()> = Mutex::new(());

fn turn() -> MutexGuard<'static, ()> {
    TURN.lock().unwrap_or_else(|p| p.into_inner())
}

fn sim(speed: f64) -> RealtimeSim {
    let mut scenario = Scenario::default_blood();
    scenario.seed = 7;
    RealtimeSim::new(SimMicroscope::new(scenario), speed).unwrap()
}

fn travel() -> Travel {
    Travel {
        min: Steps3::new(-60_000, -60_000, -30_000),
        max: Steps3::new(60_000, 60_000, 30_000),
    }
}

fn loopback() -> std::net::SocketAddr {
    ([127, 0, 0, 1], 0).into()
}

/// Physical z of the simulated stage, µm.
fn physical_z_um(sim: &RealtimeSim) -> f64 {
    sim.truth().physical_um()[2]
}

#[test]
fn the_sangaboard_backend_moves_the_stage_and_a_reversal_loses_the_backlash() {
    let _turn = turn();
    let sim = sim(4.0);
    let board = sangaboard_double::spawn(sim.clone(), Fault::None).unwrap();
    let mut stage = SangaboardStage::open(board.path(), travel()).unwrap();
    assert_eq!(
        stage.firmware(),
        &Firmware::Sangaboard(sangaboard_double::FIRMWARE.into())
    );
    // Take up the slack upwards, then measure an upward move and a reversal of the same size.
    stage.move_to(Steps3::z(1000), 10.0).unwrap();
    let z0 = physical_z_um(&sim);
    assert_eq!(
        stage.move_to(Steps3::z(2000), 10.0).unwrap(),
        Steps3::z(2000)
    );
    let z1 = physical_z_um(&sim);
    stage.start_move_to(Steps3::z(1000)).unwrap();
    assert!(stage.is_moving().unwrap(), "moving? during the move");
    assert_eq!(stage.wait_until_stopped(10.0).unwrap(), Steps3::z(1000));
    let z2 = physical_z_um(&sim);
    let step_um = sim.truth().step_um()[2];
    let backlash_steps = sim.truth().backlash_steps()[2];
    let up_steps = (z1 - z0) / step_um;
    let down_steps = (z1 - z2) / step_um;
    assert!((up_steps - 1000.0).abs() < 15.0, "up {up_steps}");
    assert!(
        (1000.0 - down_steps - backlash_steps).abs() < 15.0,
        "down {down_steps} with backlash {backlash_steps}"
    );
}

#[test]
fn the_sangaboard_double_answers_as_the_firmware_does() {
    use bloodscan_microscope::hardware::serial::LinePort;
    let _turn = turn();
    let board = sangaboard_double::spawn(sim(4.0), Fault::None).unwrap();
    let mut port = LinePort::open(board.path(), 115_200, "test").unwrap();
    let mut ask = |cmd: &str, lines: usize| -> Vec<String> {
        port.write_line(cmd).unwrap();
        (0..lines)
            .map(|_| port.read_line(Duration::from_secs(5)).unwrap())
            .collect()
    };
    assert_eq!(ask("version", 1), ["Sangaboard Firmware v1.0.1"]);
    assert_eq!(ask("list_modules", 3).last().unwrap(), "--END--");
    // Moves block until done at power-on, and return at once once told not to.
    assert_eq!(ask("blocking_moves?", 1), ["true"]);
    assert_eq!(ask("mr 0 0 400", 1), ["done."]);
    assert_eq!(ask("p?", 1), ["0 0 400"]);
    assert_eq!(ask("blocking_moves false", 1), ["done."]);
    assert_eq!(ask("mrz -800", 1), ["done."]);
    assert_eq!(ask("moving?", 1), ["true"]);
    assert_eq!(ask("notify_on_stop", 1), ["done."]);
    assert_eq!(ask("moving?", 1), ["false"]);
    assert_eq!(ask("p?", 1), ["0 0 -400"]);
    assert_eq!(ask("zero", 1), ["position reset to 0 0 0"]);
    assert_eq!(ask("p?", 1), ["0 0 0"]);
    assert_eq!(ask("release", 1), ["motors released"]);
    assert_eq!(ask("mr 1 2", 1), ["Type 'help' for a list of commands."]);
}

#[test]
fn the_sangaboard_backend_bounds_every_move() {
    let _turn = turn();
    let sim = sim(1.0);
    let board = sangaboard_double::spawn(sim.clone(), Fault::None).unwrap();
    let mut stage = SangaboardStage::open(board.path(), travel()).unwrap();
    // Beyond the travel: refused before anything is sent.
    let err = stage.start_move_to(Steps3::z(30_001)).unwrap_err();
    assert!(matches!(err, HardwareError::OutOfTravel { .. }), "{err}");
    assert_eq!(stage.position().unwrap(), Steps3::default());
    // A move that outlasts its deadline is stopped on the board.
    stage.start_move_to(Steps3::z(20_000)).unwrap();
    let err = stage.wait_until_stopped(0.3).unwrap_err();
    assert!(matches!(err, HardwareError::Timeout { .. }), "{err}");
    let stopped_at = stage.position().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    assert!(!sim.is_moving(), "the board was told to stop");
    assert_eq!(stage.position().unwrap(), stopped_at);
    assert!(stopped_at.z_steps > 0 && stopped_at.z_steps < 20_000);
}

/// Opens a Sangaboard double with `fault` and returns the first error of a short session.
fn sangaboard_fault(fault: Fault) -> HardwareError {
    let sim = sim(2.0);
    let board = sangaboard_double::spawn(sim.clone(), fault).unwrap();
    let mut stage = SangaboardStage::open(board.path(), travel()).unwrap();
    let session = (|| {
        stage.move_to(Steps3::z(3000), 10.0)?;
        stage.move_to(Steps3::z(100), 10.0)?;
        stage.position()
    })();
    session.unwrap_err()
}

#[test]
fn sangaboard_faults_are_typed_errors() {
    let _turn = turn();
    let e = sangaboard_fault(Fault::Silent);
    assert!(matches!(e, HardwareError::Timeout { .. }), "silent: {e}");
    let e = sangaboard_fault(Fault::Garbage);
    assert!(matches!(e, HardwareError::Protocol { .. }), "garbage: {e}");
    let e = sangaboard_fault(Fault::HangUpMidMove);
    assert!(
        matches!(e, HardwareError::Disconnected { .. }),
        "hang-up: {e}"
    );
    let e = sangaboard_fault(Fault::WrongPosition);
    assert!(
        e.to_string().contains("contradicts the move"),
        "wrong position: {e}"
    );
}

#[test]
fn a_port_that_is_not_a_tty_is_refused() {
    let _turn = turn();
    // Not a tty (and, below, no such port): refused before any command, typed.
    let err = SangaboardStage::open(std::path::Path::new("/dev/null"), travel()).unwrap_err();
    assert!(
        matches!(
            err,
            HardwareError::Disconnected { .. } | HardwareError::Timeout { .. }
        ),
        "{err}"
    );
    let err = SangaboardStage::open(std::path::Path::new("/dev/ttyNOPE"), travel()).unwrap_err();
    assert!(matches!(err, HardwareError::Disconnected { .. }), "{err}");
}

fn jpeg_size(jpeg: &[u8]) -> (u32, u32) {
    // The first SOF0/SOF2 marker holds height then width.
    let mut i = 2;
    while i + 9 < jpeg.len() {
        assert_eq!(jpeg[i], 0xff, "marker at {i}");
        let marker = jpeg[i + 1];
        let len = usize::from(u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]));
        if matches!(marker, 0xc0..=0xc2) {
            let h = u16::from_be_bytes([jpeg[i + 5], jpeg[i + 6]]);
            let w = u16::from_be_bytes([jpeg[i + 7], jpeg[i + 8]]);
            return (u32::from(w), u32::from(h));
        }
        i += 2 + len;
    }
    panic!("no frame header");
}

fn openflexure_session(api: ApiVersion) {
    let sim = sim(2.0);
    let served = openflexure_double::spawn(sim.clone(), api, Fault::None, loopback()).unwrap();
    let of = OpenFlexure::connect(&served.url(), None).unwrap();
    assert_eq!(of.api(), api, "probed");
    let clock = RealClock::default();
    let mut stage = of.stage(
        travel(),
        bloodscan_microscope::hardware::RealClock::default(),
    );
    let mut camera = of.camera(clock.clone());

    let still = camera.capture_still(Resolution::DOWNSAMPLED).unwrap();
    assert_eq!(jpeg_size(&still.jpeg), (832, 624));

    // Frames keep arriving during a move, each stamped when it arrived, and those that arrived
    // while LabThings 1.x held the move's request are handed out too.
    let t0 = clock.now_s();
    stage.start_move_to(Steps3::z(2000)).unwrap();
    let mut frames = Vec::new();
    while stage.is_moving().unwrap() {
        frames.push(camera.preview_frame_since(t0).unwrap());
    }
    assert_eq!(stage.wait_until_stopped(10.0).unwrap(), Steps3::z(2000));
    let stopped = clock.now_s();
    while frames.last().is_none_or(|f| f.t_s < stopped) {
        frames.push(camera.preview_frame_since(t0).unwrap());
    }
    assert!(
        frames.len() >= 10,
        "{} frames in a 0.5 s move",
        frames.len()
    );
    assert!(frames.windows(2).all(|w| w[0].t_s < w[1].t_s));
    assert!(frames.iter().all(|f| f.jpeg.starts_with(&[0xff, 0xd8])));
    assert!(frames.last().unwrap().t_s <= clock.now_s());

    // A move past its deadline is cancelled, and the server stops the stage.
    stage.start_move_to(Steps3::z(-20_000)).unwrap();
    let err = stage.wait_until_stopped(0.3).unwrap_err();
    assert!(matches!(err, HardwareError::Timeout { .. }), "{err}");
    std::thread::sleep(Duration::from_millis(100));
    assert!(!sim.is_moving(), "cancelled on the server");
    let at = stage.position().unwrap();
    assert!(at.z_steps < 2000 && at.z_steps > -20_000, "{at}");
    // Beyond the travel: refused here.
    let err = stage.start_move_to(Steps3::new(0, 60_001, 0)).unwrap_err();
    assert!(matches!(err, HardwareError::OutOfTravel { .. }), "{err}");
}

#[test]
fn the_openflexure_backend_speaks_v2() {
    let _turn = turn();
    openflexure_session(ApiVersion::V2);
}

#[test]
fn the_openflexure_backend_speaks_v3() {
    let _turn = turn();
    openflexure_session(ApiVersion::V3);
}

fn openflexure_fault(api: ApiVersion, fault: Fault) -> HardwareError {
    let sim = sim(2.0);
    let served = openflexure_double::spawn(sim, api, fault, loopback()).unwrap();
    let of = OpenFlexure::connect(&served.url(), Some(api)).unwrap();
    let mut stage = of.stage(
        travel(),
        bloodscan_microscope::hardware::RealClock::default(),
    );
    let started = Instant::now();
    let session = (|| {
        stage.move_to(Steps3::z(3000), 10.0)?;
        stage.move_to(Steps3::z(100), 10.0)?;
        stage.position()
    })();
    assert!(started.elapsed() < Duration::from_secs(30), "bounded");
    session.unwrap_err()
}

#[test]
fn openflexure_faults_are_typed_errors() {
    let _turn = turn();
    for api in [ApiVersion::V2, ApiVersion::V3] {
        let e = openflexure_fault(api, Fault::Silent);
        assert!(
            matches!(e, HardwareError::Timeout { .. }),
            "{api} silent: {e}"
        );
        let e = openflexure_fault(api, Fault::HangUpMidMove);
        assert!(
            matches!(e, HardwareError::Disconnected { .. }),
            "{api} hang-up: {e}"
        );
        let e = openflexure_fault(api, Fault::WrongPosition);
        assert!(
            e.to_string().contains("contradicts the move"),
            "{api} wrong position: {e}"
        );
    }
    // Garbage fails the connection's first position, typed.
    let sim = sim(1.0);
    let served =
        openflexure_double::spawn(sim, ApiVersion::V3, Fault::Garbage, loopback()).unwrap();
    let e = OpenFlexure::connect(&served.url(), None).unwrap_err();
    assert!(matches!(e, HardwareError::Protocol { .. }), "garbage: {e}");
    // Nobody there at all.
    let e = OpenFlexure::connect("http://127.0.0.1:9", None).unwrap_err();
    assert!(matches!(e, HardwareError::Disconnected { .. }), "{e}");
}

/// A few sites through `via`, judged against the simulator's ground truth.
struct Outcome {
    sites: usize,
    /// Stacks whose sharpest image is outside the central three (the paper's criterion).
    off_centre: usize,
    failed: usize,
    median_error_um: f64,
    /// One line per stack, for the failure message.
    rows: String,
}

fn outcomes(via: Via, sites: usize) -> Outcome {
    let (rows, _, summary) = evaluate_via(
        &Scenario::default_blood(),
        EvalMethod::Scan(Method::Smart),
        sites,
        3,
        StackShape::default(),
        via,
        |_, _| {},
    )
    .unwrap();
    let hist = &summary.sharpest_index_histogram;
    let mid = hist.len() / 2;
    let centred: u64 = hist[mid - 1..=mid + 1].iter().sum();
    Outcome {
        sites,
        // A stack without a sharpest image (none kept) counts as off-centre.
        off_centre: rows.len() - centred as usize,
        failed: summary.failed,
        median_error_um: summary.focus_error_um.median,
        rows: rows
            .iter()
            .map(|r| {
                format!(
                    "\n  site {} {:?}: sharpest {:?}, focused {:?}, error {:?} µm, {} restarts, {} extensions",
                    r.site,
                    r.outcome,
                    r.sharpest_index,
                    r.focused_index,
                    r.focus_error_um,
                    r.restarts,
                    r.extensions
                )
            })
            .collect(),
    }
}

#[test]
fn scans_through_the_doubles_match_the_direct_simulator() {
    let _turn = turn();
    let direct = outcomes(Via::Direct, 4);
    assert_eq!(direct.failed, 0, "direct:{}", direct.rows);
    for (via, sites) in [
        (Via::Sangaboard { speed: 2.0 }, 4),
        (
            Via::Openflexure {
                api: ApiVersion::V2,
                speed: 2.0,
            },
            2,
        ),
        (
            Via::Openflexure {
                api: ApiVersion::V3,
                speed: 2.0,
            },
            2,
        ),
    ] {
        let got = outcomes(via, sites);
        assert_eq!(got.failed, 0, "{via:?}:{}", got.rows);
        // Within the noise of a real-time run on a busy machine: at most one stack more
        // off-centre than direct's rate predicts for this many sites, and focus errors of the
        // same order (the depth of field is 0.55 µm).
        let expected = (direct.off_centre * got.sites).div_ceil(direct.sites);
        assert!(
            got.off_centre <= expected + 1,
            "{via:?}: {} of {} stacks off-centre against {} of {} direct:{}",
            got.off_centre,
            got.sites,
            direct.off_centre,
            direct.sites,
            got.rows
        );
        assert!(
            got.median_error_um < direct.median_error_um + 0.5,
            "{via:?}: median error {} µm against {} µm:{}",
            got.median_error_um,
            direct.median_error_um,
            got.rows
        );
    }
}
