//! The paper's smart stack (Knapper et al.), and bloodscan's improvements behind switches.
//!
//! 1. An initial sweep of 150 µm centred on the previous stack's height, tested for a tall,
//!    narrow peak (a warning if absent or misshapen).
//! 2. Back below focus, a second, shorter curve on the rising flank; the lag between the two
//!    curves measures backlash and any unexpected shift.
//! 3. A deliberately undershooting move to the stack start, then the stack upward.
//! 4. The stack's JPEG sizes are compared with the sweep's peak and fitted with a 4th-order
//!    Chebyshev series: accept (focused = image closest to the fitted peak), restart when the
//!    peak is below the stack, extend upward (drop the lowest, add one above) when it is unclear
//!    or above the centre, and stop at a break height far above the predicted peak.
//!
//! Every loop is bounded: restarts, extensions, retakes and frames all have maxima. The
//! decisions are a pure state machine ([`decide`], judging each stack with [`judge`]); this
//! module holds the settings, what sites teach each other, and the driver that executes the
//! machine's steps on the hardware.

pub mod decide;
pub mod judge;

use bloodscan_focus::{Metric, PeakCriteria};
use bloodscan_protocol::{CurveSample, StackDiagnostics};

use self::decide::{Capture, Note, Observation, SmartStack, Step};
use super::stack::StackSettings;
use super::{Hardware, ProcedureError, Recorder, capture, move_z, sweep};

/// The improvements over the paper, each switchable so the evaluation can measure it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Improvements {
    /// Learn the offset between the sweep's prediction and the stack's fitted peak, site to site.
    pub carry_offset: bool,
    /// Predict the next site's focus from a plane fitted to the sites so far, and shrink the sweep.
    pub surface_prediction: bool,
    /// Let the stack's binned Laplacian (a sharper discriminator) choose the focused image.
    pub second_opinion: bool,
    /// Accept a stack whose fitted peak lies anywhere in the central three images (the paper
    /// extends until the peak is at or below the centre).
    pub accept_central_three: bool,
    /// When the JPEG-size peak is inverted or absent (a sparse sample), search and judge the
    /// stack with the binned Laplacian instead, and say so.
    pub sparse_fallback: bool,
}

impl Improvements {
    /// The paper's procedure: none of them.
    pub const NONE: Improvements = Improvements {
        carry_offset: false,
        surface_prediction: false,
        second_opinion: false,
        accept_central_three: false,
        sparse_fallback: false,
    };
    /// All of them.
    pub const ALL: Improvements = Improvements {
        carry_offset: true,
        surface_prediction: true,
        second_opinion: true,
        accept_central_three: true,
        sparse_fallback: true,
    };
}

/// Settings of the smart stack.
#[derive(Debug, Clone, PartialEq)]
pub struct SmartStackSettings {
    /// The stack.
    pub stack: StackSettings,
    /// Initial sweep range, µm.
    pub sweep_range_um: f64,
    /// Narrowest sweep once the focal surface predicts well, µm (with `surface_prediction`).
    pub min_sweep_range_um: f64,
    /// The second curve starts this far below the sweep's peak, µm.
    pub second_below_um: f64,
    /// …and runs this far upward, µm.
    pub second_range_um: f64,
    /// How far below the predicted stack start the stack begins, µm.
    pub undershoot_um: f64,
    /// Break height above the predicted peak, µm.
    pub break_above_um: f64,
    /// Most upward extensions per attempt.
    pub max_extensions: u32,
    /// Most restarts.
    pub max_restarts: u32,
    /// The tall-narrow-peak test.
    pub criteria: PeakCriteria,
    /// Order of the Chebyshev fit.
    pub fit_order: usize,
    /// The stack's best preview size must rise this fraction of the sweep's peak above background.
    pub min_similarity: f64,
    /// Margin below a target when a reversal is needed before approaching it from below, steps.
    pub approach_margin_steps: i64,
    /// Most retakes of one stack image whose still carries a capture failure; one more failure
    /// is a camera fault.
    pub max_retakes: u32,
    /// A sweep whose preview JPEG sizes vary by less than this fraction of their median over
    /// its whole range found nothing to focus on: the field holds no sample.
    pub no_sample_max_spread: f64,
    /// The improvements switched on.
    pub improvements: Improvements,
}

impl SmartStackSettings {
    /// The paper's procedure.
    pub fn paper() -> Self {
        Self {
            stack: StackSettings::default(),
            sweep_range_um: 150.0,
            min_sweep_range_um: 150.0,
            second_below_um: 30.0,
            second_range_um: 20.0,
            undershoot_um: 2.0,
            break_above_um: 15.0,
            max_extensions: 20,
            max_restarts: 3,
            criteria: PeakCriteria::default(),
            fit_order: 4,
            min_similarity: 0.6,
            approach_margin_steps: 400,
            max_retakes: 3,
            no_sample_max_spread: NO_SAMPLE_MAX_SPREAD,
            improvements: Improvements::NONE,
        }
    }

    /// bloodscan's procedure: the paper's plus every improvement, with a tighter undershoot.
    pub fn improved() -> Self {
        Self {
            improvements: Improvements::ALL,
            undershoot_um: 0.15,
            min_sweep_range_um: 60.0,
            ..Self::paper()
        }
    }

    fn validate(&self) -> Result<(), ProcedureError> {
        self.stack.validate()?;
        let positive = [
            ("sweep_range_um", self.sweep_range_um),
            ("min_sweep_range_um", self.min_sweep_range_um),
            ("second_range_um", self.second_range_um),
            ("break_above_um", self.break_above_um),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(ProcedureError::Invalid(format!(
                    "{name} must be positive, got {v}"
                )));
            }
        }
        if !(self.undershoot_um.is_finite()
            && self.undershoot_um >= 0.0
            && self.second_below_um > self.second_range_um)
        {
            return Err(ProcedureError::Invalid(
                "undershoot must be ≥ 0 and the second curve must end below the peak".into(),
            ));
        }
        if self.stack.images < self.fit_order + 1 {
            return Err(ProcedureError::Invalid(format!(
                "{} images cannot carry an order-{} fit",
                self.stack.images, self.fit_order
            )));
        }
        Ok(())
    }
}

/// Preview JPEG sizes over a 150 µm sweep of an empty slide vary by under 1 %; sparse beads or a
/// lone edge, the sparsest samples, by 10–15 %.
const NO_SAMPLE_MAX_SPREAD: f64 = 0.03;

/// (max − min) / median of the sweep's values, if it has enough of them to say.
fn relative_spread(sweep: &super::Sweep) -> Option<f64> {
    if sweep.samples.len() < 5 {
        return None;
    }
    let mut v: Vec<f64> = sweep.samples.iter().map(|s| s.value).collect();
    v.sort_by(f64::total_cmp);
    let median = v[v.len() / 2];
    (median > 0.0).then(|| (v[v.len() - 1] - v[0]) / median)
}

/// A sweep peak rising less than this fraction above its background is faint: a sparse sample
/// (a blood smear rises 1–3×, beads and a lone edge 5–15 %).
const FAINT_PEAK_OF_BACKGROUND: f64 = 0.3;

/// What one site leaves for the next (the `smart` improvements' memory); persisted by the agent
/// so a resumed scan keeps what it learned.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SiteMemory {
    /// Learned (stack-fitted peak − sweep prediction), steps.
    pub offset_steps: Option<f64>,
    /// Focused sites so far: (x, y, z) steps.
    pub focused: Vec<(i64, i64, f64)>,
}

impl SiteMemory {
    /// The focal plane z = a + b·x + c·y through the focused sites (least squares), if ≥ 3.
    pub fn predict_z(&self, x_steps: i64, y_steps: i64) -> Option<f64> {
        if self.focused.len() < 3 {
            return None;
        }
        // Normal equations of a 3-parameter plane: well conditioned after centring.
        let n = self.focused.len() as f64;
        let (mx, my) = (
            self.focused.iter().map(|p| p.0 as f64).sum::<f64>() / n,
            self.focused.iter().map(|p| p.1 as f64).sum::<f64>() / n,
        );
        let mut m = nalgebra::Matrix3::<f64>::zeros();
        let mut r = nalgebra::Vector3::<f64>::zeros();
        for &(x, y, z) in &self.focused {
            let b = nalgebra::Vector3::new(1.0, x as f64 - mx, y as f64 - my);
            m += b * b.transpose();
            r += z * b;
        }
        // Collinear sites (one row of the snake) leave the plane undetermined: no prediction,
        // and the sweep stays centred on the previous height.
        let c = m
            .lu()
            .solve(&r)
            .filter(|c| c.iter().all(|v| v.is_finite()))?;
        Some(c[0] + c[1] * (x_steps as f64 - mx) + c[2] * (y_steps as f64 - my))
    }

    /// Focus at (x, y) from the most recent focused sites alone (the nearest in a snake, and
    /// the nearest in time, so drift is in the trend): a least-squares plane through the last
    /// [`RECENT_SITES`], reduced to a line when they lie in a row and to the last height when
    /// there is one. A stack's fitted peak is good to a step or two, a sweep's prediction to
    /// ten, so this is the better guess whenever the surface is smooth between neighbours.
    pub fn predict_recent(&self, x_steps: i64, y_steps: i64) -> Option<f64> {
        let recent = &self.focused[self.focused.len().saturating_sub(RECENT_SITES)..];
        let n = recent.len();
        if n == 0 {
            return None;
        }
        let (mx, my, mz) = recent.iter().fold((0.0, 0.0, 0.0), |(a, b, c), p| {
            (
                a + p.0 as f64 / n as f64,
                b + p.1 as f64 / n as f64,
                c + p.2 / n as f64,
            )
        });
        let design = nalgebra::DMatrix::from_fn(n, 2, |i, j| {
            if j == 0 {
                recent[i].0 as f64 - mx
            } else {
                recent[i].1 as f64 - my
            }
        });
        let z = nalgebra::DVector::from_fn(n, |i, _| recent[i].2 - mz);
        // The minimum-norm solution: a direction the sites do not span gets no slope.
        let slope = design.svd(true, true).solve(&z, 1e-9).ok()?;
        let guess = mz + slope[0] * (x_steps as f64 - mx) + slope[1] * (y_steps as f64 - my);
        guess.is_finite().then_some(guess)
    }
}

/// Weight of the local prediction against the sweep's when they agree: the inverse variances of
/// their errors against the stacks' fitted peaks (σ ≈ 6 and ≈ 11 steps on the default slide).
const LOCAL_WEIGHT: f64 = 0.75;

/// Focused sites the local prediction draws on.
pub const RECENT_SITES: usize = 4;

/// The local prediction is trusted over the sweep's when the two agree within this, steps
/// (2 µm): a larger difference means the slide is not where its neighbours say.
const SURFACE_AGREES_STEPS: f64 = 40.0;

/// Binning before the stack's Laplacian: down-sampled frames match the optics (the paper).
const LAPLACIAN_BIN: usize = 2;
/// Wait after each Laplacian search step: longer than the preview latency, so the frame is
/// fresh, s.
const LAPLACIAN_SEARCH_SETTLE_S: f64 = 0.1;

/// Runs the smart stack around `centre_z`; returns the record and the final stack's stills.
pub fn smart_stack(
    hw: &mut Hardware<'_>,
    method: &str,
    s: &SmartStackSettings,
    centre_z: i64,
    memory: &mut SiteMemory,
) -> (StackDiagnostics, Vec<Vec<u8>>) {
    let mut rec = Recorder::new(method, hw.clock);
    let mut machine = match SmartStack::new(s.clone(), centre_z, memory.clone()) {
        Ok(m) => m,
        Err(e) => return (rec.fail(hw.clock, &e), Vec::new()),
    };
    let mut stills: Vec<(usize, Vec<u8>)> = Vec::new();
    let result = drive(hw, &mut rec, s, &mut machine, &mut stills);
    write_findings(&machine, rec.diag());
    match result {
        Ok(ending) => {
            if let Some(learned) = &ending.learned {
                if let Some(seen) = learned.offset_seen_steps {
                    memory.offset_steps =
                        Some(memory.offset_steps.map_or(seen, |o| 0.5 * o + 0.5 * seen));
                }
                memory.focused.push(learned.focused);
            }
            let finals = ending
                .final_records
                .iter()
                .filter_map(|k| {
                    stills
                        .iter()
                        .position(|(r, _)| r == k)
                        .map(|i| std::mem::take(&mut stills[i].1))
                })
                .collect();
            (rec.finish(hw.clock, ending.outcome), finals)
        }
        Err(e) => {
            // Never leave the stage moving after a fault.
            let _ = hw.stage.stop();
            (rec.fail(hw.clock, &e), Vec::new())
        }
    }
}

/// Executes the machine's steps until it decides the site, recording every note as it is made.
fn drive(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    machine: &mut SmartStack,
    stills: &mut Vec<(usize, Vec<u8>)>,
) -> Result<decide::Ending, ProcedureError> {
    let mut observation = Observation::Started {
        at: hw.stage.position()?,
    };
    loop {
        let step = machine.decide(observation);
        for note in machine.take_notes() {
            match note {
                Note::Decide(text) => rec.decide(hw.clock, text),
                Note::Warn(text) => rec.warn(text),
            }
        }
        observation = match step? {
            Step::MoveTo { z_steps, purpose } => Observation::Moved {
                z_steps: move_z(hw, rec, z_steps, purpose)?.z_steps,
            },
            Step::Sweep {
                from_z_steps,
                to_z_steps,
                purpose,
            } => Observation::Swept(sweep(hw, rec, from_z_steps, to_z_steps, purpose)?),
            Step::Sample { z_steps } => {
                let at = move_z(hw, rec, z_steps, "laplacian search: step")?;
                hw.clock.sleep(LAPLACIAN_SEARCH_SETTLE_S);
                let frame = hw.camera.next_preview_frame()?;
                let value = Metric::Laplacian.score_jpeg(&frame.jpeg, 1)?;
                Observation::Sampled {
                    sample: CurveSample {
                        z_steps: z_steps as f64,
                        value,
                        t_s: frame.t_s,
                    },
                    z_steps: at.z_steps,
                }
            }
            Step::Capture {
                z_steps,
                moving,
                laplacian,
            } => {
                if moving {
                    move_z(hw, rec, z_steps, "stack: step up")?;
                }
                hw.clock.sleep(s.stack.settle_s);
                Observation::Captured(shoot(hw, rec, s, laplacian, stills)?)
            }
            Step::Retake { laplacian } => {
                Observation::Captured(shoot(hw, rec, s, laplacian, stills)?)
            }
            Step::Done(ending) => return Ok(ending),
        };
    }
}

/// Captures a still and the preview frame after it, and measures the still: its capture
/// failure (a readout line a twentieth of the width long) and, if asked, its binned Laplacian.
fn shoot(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    laplacian: bool,
    stills: &mut Vec<(usize, Vec<u8>)>,
) -> Result<Capture, ProcedureError> {
    let (still_size, jpeg, z_steps) = capture(hw, rec, s.stack.resolution)?;
    let record = rec.diag().stack.len() - 1;
    let grey = bloodscan_focus::GreyImage::from_jpeg(&jpeg)?;
    let capture_failure = bloodscan_focus::readout_line(&grey, grey.width() / 20);
    if capture_failure.is_some() {
        // Taken again at once: neither the preview frame nor the Laplacian of a failed still.
        return Ok(Capture {
            z_steps,
            record,
            still_size_bytes: still_size as f64,
            preview_size_bytes: 0.0,
            laplacian: None,
            capture_failure,
        });
    }
    let preview_size_bytes = hw.camera.next_preview_frame()?.size_bytes() as f64;
    let laplacian = if laplacian {
        Some(Metric::Laplacian.score_jpeg(&jpeg, LAPLACIAN_BIN)?)
    } else {
        None
    };
    stills.push((record, jpeg));
    Ok(Capture {
        z_steps,
        record,
        still_size_bytes: still_size as f64,
        preview_size_bytes,
        laplacian,
        capture_failure,
    })
}

/// Copies what the machine found into the site's record, whatever the ending: only the
/// machine's current stack stays in the final stack.
fn write_findings(machine: &SmartStack, d: &mut StackDiagnostics) {
    let f = machine.findings();
    d.initial_sweep = f.initial_sweep.clone();
    d.second_curve = f.second_curve.clone();
    d.lag_steps = f.lag_steps;
    d.fit = f.fit.clone();
    d.fitted_peak_z_steps = f.fitted_peak_z_steps;
    d.sharpest_index = f.sharpest_index;
    d.focused_index = f.focused_index;
    d.restarts = f.restarts;
    d.extensions = f.extensions;
    d.retakes = f.retakes;
    let current = machine.current_records();
    for (k, image) in d.stack.iter_mut().enumerate() {
        image.in_final_stack = current.contains(&k);
    }
    for (k, why) in &f.rejected {
        if let Some(image) = d.stack.get_mut(*k) {
            image.rejected = Some(why.clone());
        }
    }
}
