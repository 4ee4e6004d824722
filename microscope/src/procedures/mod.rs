//! Focus procedures, generic over the hardware traits: the classic OpenFlexure autofocus
//! routines, the plain stack, and the paper's smart stack. Every loop is bounded and every
//! measurement and decision goes into a [`Recorder`] that becomes the site's diagnostics.

pub mod autofocus;
pub mod method;
pub mod scan;
pub mod sink;
pub mod smart_stack;
pub mod stack;

use bloodscan_focus::{CurvePoint, FocusCurve, FocusError, PeakCriteria};
use bloodscan_protocol::{
    CurveRecord, CurveSample, Decision, MoveRecord, RecordIx, StackDiagnostics, StackImage,
    StackOutcome,
};
use thiserror::Error;

use crate::hardware::{Camera, Clock, HardwareError, Resolution, Stage, Steps3};

/// Nominal z movement per step assumed by procedures, µm (the paper's 50 nm half-step).
pub use bloodscan_protocol::NOMINAL_Z_STEP_UM;
/// Longest any single move may take before it counts as a fault, s.
pub const MOVE_TIMEOUT_S: f64 = 30.0;
/// Most preview frames one sweep may read (a bound, not a target).
pub const MAX_SWEEP_FRAMES: usize = 2_000;

/// Why a procedure stopped early, by kind: settings refused before any motion, a fault of the
/// hardware, a measurement too poor to analyse, or a finding about the sample.
#[derive(Debug, Error)]
pub enum ProcedureError {
    /// Impossible settings, caught before any motion.
    #[error("invalid settings: {0}")]
    Invalid(String),
    /// The hardware failed or refused.
    #[error("hardware: {0}")]
    Hardware(#[from] HardwareError),
    /// A measurement could not be analysed (too few frames, a degenerate fit).
    #[error("measurement: {0}")]
    Focus(#[from] FocusError),
    /// A measurement the procedure could not use, said in its own words.
    #[error("measurement: {0}")]
    Measurement(String),
    /// A finding about the sample, not a fault of the microscope (no focus found in range).
    #[error("sample: {0}")]
    Sample(String),
}

/// The hardware a procedure drives.
pub struct Hardware<'a> {
    /// The stage.
    pub stage: &'a mut dyn Stage,
    /// The camera.
    pub camera: &'a mut dyn Camera,
    /// The clock.
    pub clock: &'a dyn Clock,
}

/// Collects measurements and decisions into a [`StackDiagnostics`].
#[derive(Debug)]
pub struct Recorder {
    diag: StackDiagnostics,
    started_s: f64,
    wall: std::time::Instant,
}

impl Recorder {
    /// A new record for `method`, starting now on `clock`.
    pub fn new(method: &str, clock: &dyn Clock) -> Self {
        Self {
            diag: StackDiagnostics::empty(method, StackOutcome::Failed),
            started_s: clock.now_s(),
            wall: std::time::Instant::now(),
        }
    }

    /// Notes a decision.
    pub fn decide(&mut self, clock: &dyn Clock, text: impl Into<String>) {
        self.diag.decisions.push(Decision {
            t_s: clock.now_s(),
            text: text.into(),
        });
    }

    /// Notes a warning for reviewers.
    pub fn warn(&mut self, text: impl Into<String>) {
        self.diag.warnings.push(text.into());
    }

    /// The record so far (for procedures to fill in their fields).
    pub fn diag(&mut self) -> &mut StackDiagnostics {
        &mut self.diag
    }

    /// Finishes the record with `outcome`.
    pub fn finish(mut self, clock: &dyn Clock, outcome: StackOutcome) -> StackDiagnostics {
        self.diag.outcome = outcome;
        self.diag.modelled_s = clock.now_s() - self.started_s;
        self.diag.wall_s = self.wall.elapsed().as_secs_f64();
        self.diag
    }

    /// Finishes the record as failed with `error`.
    pub fn fail(mut self, clock: &dyn Clock, error: &ProcedureError) -> StackDiagnostics {
        self.diag.error = Some(error.to_string());
        self.finish(clock, StackOutcome::Failed)
    }
}

/// Moves z to `z_steps` (x, y unchanged), waits, and records why.
pub fn move_z(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    z_steps: i64,
    purpose: &str,
) -> Result<Steps3, ProcedureError> {
    let here = hw.stage.position()?;
    rec.diag().moves.push(MoveRecord {
        t_s: hw.clock.now_s(),
        from_z_steps: here.z_steps,
        to_z_steps: z_steps,
        purpose: purpose.to_string(),
    });
    Ok(hw.stage.move_to(
        Steps3::new(here.x_steps, here.y_steps, z_steps),
        MOVE_TIMEOUT_S,
    )?)
}

/// A JPEG-size sweep: preview frames during one continuous move, each tagged with z.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    /// Samples in the order taken (z in steps, by time interpolation).
    pub samples: Vec<CurveSample>,
    /// Commanded start, steps.
    pub from_z_steps: i64,
    /// Commanded end, steps.
    pub to_z_steps: i64,
}

impl Sweep {
    /// The samples as a focus curve in µm (nominal step size).
    pub fn curve(&self) -> Result<FocusCurve, FocusError> {
        FocusCurve::new(
            self.samples
                .iter()
                .map(|s| CurvePoint {
                    z_um: s.z_steps * NOMINAL_Z_STEP_UM,
                    value: s.value,
                    t_s: Some(s.t_s),
                })
                .collect(),
        )
    }

    /// The z of the largest frame, as OpenFlexure picks its peak (no interpolation).
    pub fn largest_frame_z(&self) -> Option<i64> {
        self.samples
            .iter()
            .max_by(|a, b| a.value.total_cmp(&b.value))
            .map(|p| p.z_steps.round() as i64)
    }

    /// Analyses the sweep and packs it as a diagnostics record.
    pub fn record(
        &self,
        label: &str,
        criteria: &PeakCriteria,
    ) -> (CurveRecord, Option<bloodscan_focus::CurveAnalysis>) {
        let analysis = self.curve().and_then(|c| c.analyse(criteria)).ok();
        let rec = CurveRecord {
            label: label.to_string(),
            metric: "jpeg-size".into(),
            from_z_steps: self.from_z_steps,
            to_z_steps: self.to_z_steps,
            samples: self.samples.clone(),
            peak_z_steps: analysis.as_ref().map(|a| a.peak.z_um / NOMINAL_Z_STEP_UM),
            fwhm_um: analysis.as_ref().and_then(|a| a.fwhm_um),
            verdict: analysis.as_ref().map_or_else(
                || "too few samples to judge".into(),
                |a| a.verdict.to_string(),
            ),
            clear: analysis
                .as_ref()
                .is_some_and(|a| a.verdict == bloodscan_focus::PeakVerdict::Clear),
        };
        (rec, analysis)
    }
}

/// Sweeps z from `from` to `to` in one move, reading preview frames while it runs. As
/// OpenFlexure does, each frame's z is interpolated linearly in time between the logged move
/// start and end (constant speed assumed; the camera's latency is not known here).
pub fn sweep(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    from_z: i64,
    to_z: i64,
    purpose: &str,
) -> Result<Sweep, ProcedureError> {
    move_z(hw, rec, from_z, &format!("{purpose}: to sweep start"))?;
    let here = hw.stage.position()?;
    rec.diag().moves.push(MoveRecord {
        t_s: hw.clock.now_s(),
        from_z_steps: here.z_steps,
        to_z_steps: to_z,
        purpose: format!("{purpose}: sweep"),
    });
    let t0 = hw.clock.now_s();
    hw.stage
        .start_move_to(Steps3::new(here.x_steps, here.y_steps, to_z))?;
    let mut frames = Vec::new();
    while hw.stage.is_moving()? {
        if frames.len() >= MAX_SWEEP_FRAMES {
            hw.stage.stop()?;
            return Err(ProcedureError::Measurement(format!(
                "the sweep exceeded {MAX_SWEEP_FRAMES} frames"
            )));
        }
        let f = hw.camera.next_preview_frame()?;
        frames.push((f.t_s, f.size_bytes() as f64));
    }
    let end = hw.stage.wait_until_stopped(MOVE_TIMEOUT_S)?;
    // The device's own timing of the move where it gives one: a move noticed only between
    // polls would otherwise look longer than it was and squeeze the time→z mapping.
    let (t0, t1) = hw
        .stage
        .last_move_span_s()
        .filter(|(a, b)| a.is_finite() && b.is_finite() && b > a)
        .unwrap_or((t0, hw.clock.now_s()));
    let span = (t1 - t0).max(1e-9);
    let samples = frames
        .into_iter()
        .filter(|(t, _)| *t >= t0 && *t <= t1)
        .map(|(t, v)| CurveSample {
            z_steps: here.z_steps as f64 + (end.z_steps - here.z_steps) as f64 * (t - t0) / span,
            value: v,
            t_s: t,
        })
        .collect();
    Ok(Sweep {
        samples,
        from_z_steps: here.z_steps,
        to_z_steps: end.z_steps,
    })
}

/// A still just captured and recorded as a stack image.
#[derive(Debug)]
pub struct Captured {
    /// Its record in the site's diagnostics.
    pub record: RecordIx,
    /// Its JPEG size, bytes.
    pub size_bytes: u64,
    /// The JPEG.
    pub jpeg: Vec<u8>,
    /// Reported stage z when taken, steps.
    pub z_steps: i64,
}

/// Captures a still and records it as a stack image.
pub fn capture(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    resolution: Resolution,
) -> Result<Captured, ProcedureError> {
    let z_steps = hw.stage.position()?.z_steps;
    let still = hw.camera.capture_still(resolution)?;
    let size_bytes = still.jpeg.len() as u64;
    let record = RecordIx::from_usize(rec.diag().stack.len())
        .ok_or_else(|| ProcedureError::Measurement("too many captures for one site".into()))?;
    rec.diag().stack.push(StackImage {
        z_steps,
        jpeg_size_bytes: size_bytes,
        t_s: still.t_s,
        in_final_stack: true,
        rejected: None,
    });
    Ok(Captured {
        record,
        size_bytes,
        jpeg: still.jpeg,
        z_steps,
    })
}
