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
    StackOutcome, SweepPace,
};
use thiserror::Error;

use crate::hardware::{Camera, Clock, HardwareError, Resolution, Stage, Steps3};

/// Nominal z movement per step assumed by procedures, µm (the paper's 50 nm half-step).
pub use bloodscan_protocol::NOMINAL_Z_STEP_UM;
/// Longest any single move may take before it counts as a fault, s.
pub const MOVE_TIMEOUT_S: f64 = 30.0;
/// Most preview frames one sweep may read (a bound, not a target).
pub const MAX_SWEEP_FRAMES: usize = 2_000;
/// Preview frames a paced sweep plans to put across a JPEG-size peak whose width it measured.
pub const FRAMES_ACROSS_PEAK: usize = 5;
/// …and across a peak of the expected width (an upper guess: the sweep only has to find it).
pub const FRAMES_ACROSS_EXPECTED_PEAK: usize = 3;
/// Most moves one paced sweep is made of (a bound: a stream this slow is searched stepwise).
pub const MAX_SWEEP_SEGMENTS: u32 = 160;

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

    /// Notes a warning for reviewers: a doubt about the chosen image (it flags the stack).
    pub fn warn(&mut self, text: impl Into<String>) {
        self.diag.warnings.push(text.into());
    }

    /// Notes what the procedure chose for reviewers, without doubting the result.
    pub fn note(&mut self, text: impl Into<String>) {
        self.diag.notes.push(text.into());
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

/// A JPEG-size sweep: preview frames during one move (or a paced series of them), each tagged
/// with z.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    /// Samples in the order taken (z in steps, by time interpolation).
    pub samples: Vec<CurveSample>,
    /// Commanded start, steps.
    pub from_z_steps: i64,
    /// Commanded end, steps.
    pub to_z_steps: i64,
    /// How it was paced and what the stream gave it (`None` for a stepwise search).
    pub pace: Option<Paced>,
}

/// How a sweep was paced and what the preview stream gave it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Paced {
    /// The plan it ran.
    pub pace: Pace,
    /// From the move's start to its end, s (stops included).
    pub duration_s: f64,
    /// Frames it received during that time.
    pub frames: usize,
    /// The stage's speed while it moved, steps/s (stops excluded), if it moved.
    pub stage_speed_steps_per_s: Option<f64>,
}

impl Paced {
    /// The rate the stream gave the sweep, Hz.
    pub fn frame_rate_hz(&self) -> f64 {
        self.frames as f64 / self.duration_s.max(1e-9)
    }
}

/// How to pace a sweep for the stream it has: one continuous move, or `segments` equal moves
/// each followed by a frame taken at rest, so a slow stream still puts enough frames across
/// the peak.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pace {
    /// Moves the sweep is made of (1: continuous).
    pub segments: u32,
    /// The preview rate planned for, Hz, if it was known.
    pub planned_rate_hz: Option<f64>,
    /// The stage's speed planned for, steps/s, if it was known.
    pub planned_speed_steps_per_s: Option<f64>,
    /// Whether this is the slower re-run of a sweep that got too few frames.
    pub rerun: bool,
}

impl Pace {
    /// One continuous move, as OpenFlexure sweeps.
    pub const CONTINUOUS: Pace = Pace {
        segments: 1,
        planned_rate_hz: None,
        planned_speed_steps_per_s: None,
        rerun: false,
    };

    /// The pace that puts `frames` frames across a peak `peak_width_steps` wide over
    /// `range_steps`, on a stream of `rate_hz` and a stage moving `speed_steps_per_s`.
    /// A continuous move gives `rate · width / speed` frames across it; each stop adds one
    /// taken at rest, so segments of `width / (N − that)` steps give N. Unknown figures give
    /// the continuous move; at most [`MAX_SWEEP_SEGMENTS`].
    pub fn plan(
        range_steps: i64,
        peak_width_steps: f64,
        frames: usize,
        rate_hz: Option<f64>,
        speed_steps_per_s: Option<f64>,
        rerun: bool,
    ) -> Pace {
        let mut pace = Pace {
            planned_rate_hz: rate_hz,
            planned_speed_steps_per_s: speed_steps_per_s,
            rerun,
            ..Pace::CONTINUOUS
        };
        let (Some(rate), Some(speed)) = (rate_hz, speed_steps_per_s) else {
            return pace;
        };
        let usable = |v: f64| v.is_finite() && v > 0.0;
        if !(usable(rate) && usable(speed) && usable(peak_width_steps)) || range_steps == 0 {
            return pace;
        }
        let moving = rate * peak_width_steps / speed;
        let wanted = frames.max(1) as f64;
        if moving >= wanted {
            return pace;
        }
        let segment_steps = (peak_width_steps / (wanted - moving)).max(1.0);
        let segments = (range_steps.unsigned_abs() as f64 / segment_steps).ceil();
        pace.segments = segments.clamp(1.0, f64::from(MAX_SWEEP_SEGMENTS)) as u32;
        pace
    }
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

    /// Samples within `width_steps / 2` of `centre_z_steps`: how well a peak there is sampled.
    pub fn frames_within(&self, centre_z_steps: f64, width_steps: f64) -> usize {
        self.samples
            .iter()
            .filter(|s| (s.z_steps - centre_z_steps).abs() <= width_steps / 2.0)
            .count()
    }

    /// Frames across the peak: those at or above its half height (between its half-height
    /// crossings), or, where it shows none, within `expected_width_steps` of its highest frame.
    pub fn frames_across_peak(
        &self,
        analysis: Option<&bloodscan_focus::CurveAnalysis>,
        expected_width_steps: f64,
    ) -> usize {
        match analysis {
            Some(a) => match (a.half_max_low_um, a.half_max_high_um) {
                (Some(lo), Some(hi)) => self
                    .samples
                    .iter()
                    .filter(|s| (lo..=hi).contains(&(s.z_steps * NOMINAL_Z_STEP_UM)))
                    .count(),
                _ => self.frames_within(a.peak.z_um / NOMINAL_Z_STEP_UM, expected_width_steps),
            },
            None => self
                .samples
                .iter()
                .max_by(|a, b| a.value.total_cmp(&b.value))
                .map_or(0, |p| self.frames_within(p.z_steps, expected_width_steps)),
        }
    }

    /// Analyses the sweep and packs it as a diagnostics record; a paced sweep's frames across
    /// the peak are counted against `expected_width_steps` where it shows no width.
    pub fn record(
        &self,
        label: &str,
        criteria: &PeakCriteria,
    ) -> (CurveRecord, Option<bloodscan_focus::CurveAnalysis>) {
        self.record_expecting(label, criteria, 0.0)
    }

    /// [`Self::record`], counting frames across the peak against `expected_width_steps`.
    pub fn record_expecting(
        &self,
        label: &str,
        criteria: &PeakCriteria,
        expected_width_steps: f64,
    ) -> (CurveRecord, Option<bloodscan_focus::CurveAnalysis>) {
        let analysis = self.curve().and_then(|c| c.analyse(criteria)).ok();
        let pace = self.pace.map(|p| SweepPace {
            planned_rate_hz: p.pace.planned_rate_hz,
            frame_rate_hz: p.frame_rate_hz(),
            speed_um_per_s: (self.to_z_steps - self.from_z_steps).abs() as f64 * NOMINAL_Z_STEP_UM
                / p.duration_s.max(1e-9),
            segments: p.pace.segments,
            frames_across_peak: u32::try_from(
                self.frames_across_peak(analysis.as_ref(), expected_width_steps),
            )
            .unwrap_or(u32::MAX),
            rerun: p.pace.rerun,
        });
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
            pace,
        };
        (rec, analysis)
    }
}

/// Sweeps z from `from` to `to` in one continuous move, reading preview frames while it runs,
/// as OpenFlexure does.
pub fn sweep(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    from_z: i64,
    to_z: i64,
    purpose: &str,
) -> Result<Sweep, ProcedureError> {
    sweep_paced(hw, rec, from_z, to_z, purpose, Pace::CONTINUOUS)
}

/// Sweeps z from `from` to `to` at `pace`, reading preview frames throughout. The sweep starts
/// only once a fresh frame has arrived (the stream flows; it is the first sample, at rest), and
/// reads every frame from its move's start on, even those that arrived while the request that
/// started it blocked. Each frame's z is interpolated in time along the stage's path: linear
/// within each move between its start and end (the device's own timing where it gives one),
/// constant at each stop between moves.
pub fn sweep_paced(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    from_z: i64,
    to_z: i64,
    purpose: &str,
    pace: Pace,
) -> Result<Sweep, ProcedureError> {
    move_z(hw, rec, from_z, &format!("{purpose}: to sweep start"))?;
    let here = hw.stage.position()?;
    let ready = hw.camera.next_preview_frame()?;
    rec.diag().moves.push(MoveRecord {
        t_s: hw.clock.now_s(),
        from_z_steps: here.z_steps,
        to_z_steps: to_z,
        purpose: format!("{purpose}: sweep"),
    });
    let segments = i64::from(pace.segments.max(1));
    // The path: (t, z) knots, z linear between them.
    let mut path = vec![(ready.t_s, here.z_steps as f64)];
    let mut frames = vec![(ready.t_s, ready.size_bytes() as f64)];
    let mut at = here;
    let (mut moving_s, mut moved_steps) = (0.0, 0u64);
    let t_start = hw.clock.now_s();
    for k in 1..=segments {
        let target_z = here.z_steps + (to_z - here.z_steps) * k / segments;
        let t0 = hw.clock.now_s();
        hw.stage
            .start_move_to(Steps3::new(here.x_steps, here.y_steps, target_z))?;
        while hw.stage.is_moving()? {
            if hw.clock.now_s() - t0 > MOVE_TIMEOUT_S {
                // A move that never ends is a fault, however many frames keep coming.
                hw.stage.stop()?;
                return Err(HardwareError::Timeout {
                    device: "stage",
                    timeout_s: MOVE_TIMEOUT_S,
                }
                .into());
            }
            read_frame(hw, &mut frames, t0)?;
        }
        let end = hw.stage.wait_until_stopped(MOVE_TIMEOUT_S)?;
        // The device's own timing of the move where it gives one: a move noticed only between
        // polls would otherwise look longer than it was and squeeze the time→z mapping.
        let (a, b) = hw
            .stage
            .last_move_span_s()
            .filter(|(a, b)| a.is_finite() && b.is_finite() && b > a)
            .unwrap_or((t0, hw.clock.now_s()));
        let last_t = path.last().map_or(a, |p| p.0);
        moving_s += b - a;
        moved_steps += (end.z_steps - at.z_steps).unsigned_abs();
        path.push((a.max(last_t), at.z_steps as f64));
        path.push((b.max(last_t), end.z_steps as f64));
        at = end;
        if k < segments {
            // A frame taken at rest, after the move ended: the stop's own sample.
            let rest_from = b;
            loop {
                read_frame(hw, &mut frames, t0)?;
                if frames.last().is_some_and(|f| f.0 > rest_from) {
                    break;
                }
                if hw.clock.now_s() - rest_from > MOVE_TIMEOUT_S {
                    return Err(ProcedureError::Measurement(format!(
                        "no preview frame taken at rest within {MOVE_TIMEOUT_S} s of a stop"
                    )));
                }
            }
        }
    }
    let t_end = path.last().map_or(t_start, |p| p.0);
    let samples: Vec<CurveSample> = frames
        .into_iter()
        .filter_map(|(t, v)| {
            Some(CurveSample {
                z_steps: z_on_path(&path, t)?,
                value: v,
                t_s: t,
            })
        })
        .collect();
    let paced = Paced {
        pace,
        duration_s: (t_end - t_start).max(1e-9),
        frames: samples.len(),
        stage_speed_steps_per_s: (moving_s > 0.0 && moved_steps > 0)
            .then(|| moved_steps as f64 / moving_s),
    };
    Ok(Sweep {
        samples,
        from_z_steps: here.z_steps,
        to_z_steps: at.z_steps,
        pace: Some(paced),
    })
}

/// Reads the next preview frame taken since `since_s` into `frames`, within the sweep's bound.
fn read_frame(
    hw: &mut Hardware<'_>,
    frames: &mut Vec<(f64, f64)>,
    since_s: f64,
) -> Result<(), ProcedureError> {
    if frames.len() >= MAX_SWEEP_FRAMES {
        hw.stage.stop()?;
        return Err(ProcedureError::Measurement(format!(
            "the sweep exceeded {MAX_SWEEP_FRAMES} frames"
        )));
    }
    let f = hw.camera.preview_frame_since(since_s)?;
    frames.push((f.t_s, f.size_bytes() as f64));
    Ok(())
}

/// z at time `t_s` along a path of (t, z) knots in time order: linear between knots; `None`
/// outside the path (before the sweep's first frame or after its last move ended).
fn z_on_path(path: &[(f64, f64)], t_s: f64) -> Option<f64> {
    let (first, last) = (path.first()?, path.last()?);
    if t_s < first.0 || t_s > last.0 {
        return None;
    }
    let i = path
        .partition_point(|p| p.0 <= t_s)
        .clamp(1, path.len() - 1);
    let ((ta, za), (tb, zb)) = (path[i - 1], path[i]);
    if tb <= ta {
        return Some(zb);
    }
    Some(za + (zb - za) * (t_s - ta) / (tb - ta))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fast_enough_stream_sweeps_in_one_move_and_a_slow_one_in_stops() {
        // 25 fps at 2,000 steps/s: 6 frames across a 500-step peak on the move alone.
        let fast = Pace::plan(3000, 500.0, 5, Some(25.0), Some(2000.0), false);
        assert_eq!(fast.segments, 1);
        // 2 fps: 0.5 frames on the move; 500 / (5 − 0.5) ≈ 111-step moves, 27 of them.
        let slow = Pace::plan(3000, 500.0, 5, Some(2.0), Some(2000.0), false);
        assert_eq!(slow.segments, 27);
        assert_eq!(slow.planned_rate_hz, Some(2.0));
        // Unknown figures: the continuous sweep; an absurd plan is bounded.
        assert_eq!(
            Pace::plan(3000, 500.0, 5, None, Some(2000.0), false).segments,
            1
        );
        assert_eq!(
            Pace::plan(3000, 500.0, 5, Some(f64::NAN), Some(1.0), false).segments,
            1
        );
        let bounded = Pace::plan(3000, 1.0, 5, Some(0.1), Some(2000.0), true);
        assert_eq!(bounded.segments, MAX_SWEEP_SEGMENTS);
        assert!(bounded.rerun);
    }

    #[test]
    fn frames_take_their_z_from_the_stages_path_moving_and_at_rest() {
        // At rest at 0 until 1 s, to 100 by 2 s, resting there until 3 s, to 300 by 4 s.
        let path = [
            (0.0, 0.0),
            (1.0, 0.0),
            (2.0, 100.0),
            (3.0, 100.0),
            (4.0, 300.0),
        ];
        assert_eq!(z_on_path(&path, 0.5), Some(0.0));
        assert_eq!(z_on_path(&path, 1.5), Some(50.0));
        assert_eq!(z_on_path(&path, 2.5), Some(100.0));
        assert_eq!(z_on_path(&path, 3.25), Some(150.0));
        assert_eq!(z_on_path(&path, 4.0), Some(300.0));
        assert_eq!(z_on_path(&path, -0.1), None, "before the first frame");
        assert_eq!(z_on_path(&path, 4.1), None, "after the last move ended");
        assert_eq!(z_on_path(&[], 1.0), None);
    }
}
