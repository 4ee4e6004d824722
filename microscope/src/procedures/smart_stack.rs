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
//! Every loop is bounded: restarts, extensions and frames all have maxima.

use bloodscan_focus::{
    ChebyshevFit, LagMethod, LagSearch, Metric, PeakCriteria, PeakVerdict, TurningKind, curve_lag,
};
use bloodscan_protocol::{FitRecord, StackDiagnostics, StackOutcome};

use super::stack::{StackSettings, argmax};
use super::{Hardware, NOMINAL_Z_STEP_UM, ProcedureError, Recorder, capture, move_z, sweep};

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

/// One image of the current stack.
#[derive(Debug, Clone)]
struct Shot {
    z: i64,
    still_size: f64,
    preview_size: f64,
    /// The stack metric: the still's JPEG size, or its binned Laplacian on a sparse sample.
    score: f64,
    jpeg: Vec<u8>,
    record: usize,
}

/// Runs the smart stack around `centre_z`; returns the record and the final stack's stills.
pub fn smart_stack(
    hw: &mut Hardware<'_>,
    method: &str,
    s: &SmartStackSettings,
    centre_z: i64,
    memory: &mut SiteMemory,
) -> (StackDiagnostics, Vec<Vec<u8>>) {
    let mut rec = Recorder::new(method, hw.clock);
    match run(hw, &mut rec, s, centre_z, memory) {
        Ok((outcome, shots)) => (
            rec.finish(hw.clock, outcome),
            shots.into_iter().map(|s| s.jpeg).collect(),
        ),
        Err(e) => {
            // Never leave the stage moving after a fault.
            let _ = hw.stage.stop();
            (rec.fail(hw.clock, &e), Vec::new())
        }
    }
}

fn um_to_steps(um: f64) -> f64 {
    um / NOMINAL_Z_STEP_UM
}

fn run(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    centre_z: i64,
    memory: &mut SiteMemory,
) -> Result<(StackOutcome, Vec<Shot>), ProcedureError> {
    s.validate()?;
    let imp = s.improvements;
    let here = hw.stage.position()?;

    // 1. The initial sweep, centred on the previous height (or the focal-plane prediction).
    let (mut centre, mut range_um) = (centre_z as f64, s.sweep_range_um);
    if imp.surface_prediction
        && let Some(z) = memory.predict_z(here.x_steps, here.y_steps)
    {
        centre = z;
        range_um = s.min_sweep_range_um;
        rec.decide(
            hw.clock,
            format!(
                "focal plane through {} sites predicts z {z:.0}: sweep {range_um} µm",
                memory.focused.len()
            ),
        );
    }
    let half = um_to_steps(range_um / 2.0);
    let (lo, hi) = (
        (centre - half).round() as i64,
        (centre + half).round() as i64,
    );
    // Approach the sweep start from below so the sweep itself never carries a reversal.
    move_z(
        hw,
        rec,
        lo - s.approach_margin_steps,
        "initial sweep: below the range",
    )?;
    let sw1 = sweep(hw, rec, lo, hi, "initial sweep")?;
    let (record1, analysis1) = sw1.record("initial sweep", &s.criteria);
    rec.diag().initial_sweep = Some(record1);
    if let Some(spread) = relative_spread(&sw1)
        && spread < s.no_sample_max_spread
    {
        rec.warn(format!(
            "no sample in this field: preview JPEG sizes vary by {:.1} % over the {range_um} µm sweep",
            100.0 * spread
        ));
        return Ok((StackOutcome::NoSample, Vec::new()));
    }
    let a1 = analysis1.ok_or_else(|| {
        ProcedureError::Measurement("the initial sweep gave too few frames to analyse".into())
    })?;
    if a1.verdict != PeakVerdict::Clear {
        rec.warn(format!("initial sweep: {}", a1.verdict));
    }
    let sparse = matches!(
        a1.verdict,
        PeakVerdict::Absent | PeakVerdict::Inverted { .. }
    );
    if sparse && !imp.sparse_fallback {
        return Err(ProcedureError::Sample(format!(
            "no usable JPEG-size peak: {}",
            a1.verdict
        )));
    }
    let (metric, reference, mut predicted, sweep_prediction) = if sparse {
        rec.warn(format!(
            "JPEG size unusable here ({}): this site is focused with the binned Laplacian",
            a1.verdict
        ));
        let p = laplacian_search(hw, rec, s, centre, range_um)?;
        (StackMetric::Laplacian, None, p, p)
    } else {
        let p1 = um_to_steps(a1.peak.z_um);
        rec.decide(
            hw.clock,
            format!("initial sweep peak at z {p1:.0} ({})", a1.verdict),
        );

        // 2. Back below focus, then a second, shorter curve on the rising flank.
        let z2 = (p1 - um_to_steps(s.second_below_um)).round() as i64;
        let z2_end = z2 + um_to_steps(s.second_range_um).round() as i64;
        let sw2 = sweep(hw, rec, z2, z2_end, "second curve")?;
        let (record2, _) = sw2.record("second curve", &s.criteria);
        rec.diag().second_curve = Some(record2);
        let lag_um = match (sw1.curve(), sw2.curve()) {
            (Ok(c1), Ok(c2)) => curve_lag(
                &c1,
                &c2,
                &LagSearch {
                    max_lag_um: 15.0,
                    min_overlap_um: s.second_range_um * 0.5,
                    method: LagMethod::SquaredDifference,
                },
            )
            .map(|l| l.lag_um)
            .unwrap_or_else(|e| {
                rec.warn(format!(
                    "second curve: lag not measurable ({e}); assuming none"
                ));
                0.0
            }),
            _ => {
                rec.warn("second curve: too few frames; assuming no lag");
                0.0
            }
        };
        let lag = um_to_steps(lag_um);
        rec.diag().lag_steps = Some(lag);
        let offset = if imp.carry_offset {
            memory.offset_steps.unwrap_or(0.0)
        } else {
            0.0
        };
        let mut predicted = p1 + lag + offset;
        rec.decide(
            hw.clock,
            format!(
                "lag {lag:.0} steps, learned offset {offset:.0}: focus predicted at z {predicted:.0}"
            ),
        );
        if imp.surface_prediction
            && let Some(local) = memory.predict_recent(here.x_steps, here.y_steps)
        {
            if (local - predicted).abs() <= SURFACE_AGREES_STEPS {
                let combined = LOCAL_WEIGHT * local + (1.0 - LOCAL_WEIGHT) * predicted;
                rec.decide(
                    hw.clock,
                    format!(
                        "the last sites' fitted peaks put focus at z {local:.0}; with the sweep's, \
                         z {combined:.0}"
                    ),
                );
                predicted = combined;
            } else {
                rec.decide(
                    hw.clock,
                    format!(
                        "the last sites' fitted peaks say z {local:.0}, {:.0} steps from the sweep: \
                         trusting the sweep",
                        local - predicted
                    ),
                );
            }
        }
        let sweep_prediction = p1 + lag;
        // A faint peak (a sparse sample) places the stack well enough, but within the stack's
        // few µm still sizes barely change: the binned Laplacian judges it instead.
        let faint = imp.sparse_fallback && a1.prominence < FAINT_PEAK_OF_BACKGROUND * a1.background;
        if faint {
            rec.warn(format!(
                "faint JPEG-size peak ({:.0} % above background): a sparse sample; the stack is \
                 judged by the binned Laplacian",
                100.0 * a1.prominence / a1.background.max(f64::MIN_POSITIVE)
            ));
        }
        (
            if faint {
                StackMetric::Laplacian
            } else {
                StackMetric::JpegSize
            },
            (!faint).then(|| a1.clone()),
            predicted,
            sweep_prediction,
        )
    };

    // 3–4. Stack, judge, and restart or extend, all bounded.
    let n = s.stack.images;
    let dz = s.stack.dz_steps;
    let half_stack = (n as i64 - 1) / 2;
    for attempt in 0..=s.max_restarts {
        let start =
            (predicted - (half_stack * dz) as f64 - um_to_steps(s.undershoot_um)).round() as i64;
        let break_z = (predicted + um_to_steps(s.break_above_um)).round() as i64;
        if hw.stage.position()?.z_steps > start {
            // A restart: go below and come back up, so the stack is approached from below.
            move_z(
                hw,
                rec,
                start - s.approach_margin_steps,
                "restart: below the stack",
            )?;
        }
        move_z(hw, rec, start, "undershooting move to the stack start")?;
        let mut shots: Vec<Shot> = Vec::with_capacity(n + s.max_extensions as usize);
        for i in 0..n as i64 {
            shots.push(shoot(hw, rec, s, metric, start + i * dz, i > 0)?);
        }
        let mut extensions = 0;
        loop {
            let verdict = judge(&shots, s, reference.as_ref())?;
            record_fit(rec, &verdict.fit);
            match &verdict.action {
                Action::Accept => {
                    finish_accepted(hw, rec, s, metric, &shots, &verdict)?;
                    if let Some(peak) = rec.diag().fitted_peak_z_steps {
                        // The offset belongs to the JPEG sweep; a Laplacian site teaches nothing about it.
                        if metric == StackMetric::JpegSize {
                            let seen = peak - sweep_prediction;
                            memory.offset_steps =
                                Some(memory.offset_steps.map_or(seen, |o| 0.5 * o + 0.5 * seen));
                        }
                        let p = hw.stage.position()?;
                        memory.focused.push((p.x_steps, p.y_steps, peak));
                    }
                    return Ok((StackOutcome::Accepted, shots));
                }
                Action::Restart(why, target) => {
                    rec.decide(hw.clock, format!("restart {}: {why}", attempt + 1));
                    rec.diag().restarts += 1;
                    for shot in &shots {
                        rec.diag().stack[shot.record].in_final_stack = false;
                    }
                    // The focus lies lower than this stack: aim at the target, and on the first
                    // restart distrust the learned offset (fall back to the sweep's own estimate).
                    let mut next = predicted.min(*target);
                    if attempt == 0 {
                        next = next.min(sweep_prediction);
                    }
                    predicted = next;
                    break;
                }
                Action::Extend(why) => {
                    if extensions >= s.max_extensions {
                        rec.warn(format!("gave up after {extensions} extensions: {why}"));
                        finish_accepted(hw, rec, s, metric, &shots, &verdict)?;
                        return Ok((StackOutcome::Unverified, shots));
                    }
                    let next = shots[shots.len() - 1].z + dz;
                    if next > break_z {
                        rec.warn(format!(
                            "break height z {break_z} reached while extending: {why}"
                        ));
                        finish_accepted(hw, rec, s, metric, &shots, &verdict)?;
                        return Ok((StackOutcome::FailsafeTripped, shots));
                    }
                    rec.decide(hw.clock, format!("extend upward to z {next}: {why}"));
                    let dropped = shots.remove(0);
                    rec.diag().stack[dropped.record].in_final_stack = false;
                    shots.push(shoot(hw, rec, s, metric, next, true)?);
                    extensions += 1;
                    rec.diag().extensions += 1;
                }
            }
        }
    }
    rec.warn(format!(
        "no centred stack after {} restarts",
        s.max_restarts
    ));
    Ok((StackOutcome::Unverified, Vec::new()))
}

/// What the stack is judged by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StackMetric {
    /// JPEG size of the stills (the paper's).
    JpegSize,
    /// Laplacian of the stills after 2×2 binning (sparse samples).
    Laplacian,
}

/// Binning before the stack's Laplacian: down-sampled frames match the optics (the paper).
const LAPLACIAN_BIN: usize = 2;
/// Step of the sparse-sample Laplacian search, µm (the binned Laplacian's peak is ~4 µm wide).
const LAPLACIAN_SEARCH_STEP_UM: f64 = 2.0;
/// Wait after each search step: longer than the preview latency, so the frame is fresh, s.
const LAPLACIAN_SEARCH_SETTLE_S: f64 = 0.1;

fn binned_laplacian(jpeg: &[u8]) -> Result<f64, ProcedureError> {
    Ok(Metric::Laplacian.score_jpeg(jpeg, LAPLACIAN_BIN)?)
}

/// The sparse-sample search: steps upward through the range, scoring a preview frame at each
/// height with the Laplacian (which, unlike JPEG size, peaks at focus on sparse samples).
fn laplacian_search(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    centre: f64,
    range_um: f64,
) -> Result<f64, ProcedureError> {
    let step = um_to_steps(LAPLACIAN_SEARCH_STEP_UM).round().max(1.0) as i64;
    let half = um_to_steps(range_um / 2.0).round() as i64;
    let (lo, hi) = (centre.round() as i64 - half, centre.round() as i64 + half);
    move_z(
        hw,
        rec,
        lo - s.approach_margin_steps,
        "laplacian search: below the range",
    )?;
    let mut samples = Vec::new();
    let mut z = lo;
    while z <= hi {
        move_z(hw, rec, z, "laplacian search: step")?;
        hw.clock.sleep(LAPLACIAN_SEARCH_SETTLE_S);
        let frame = hw.camera.next_preview_frame()?;
        let value = Metric::Laplacian.score_jpeg(&frame.jpeg, 1)?;
        samples.push(bloodscan_protocol::CurveSample {
            z_steps: z as f64,
            value,
            t_s: frame.t_s,
        });
        z += step;
    }
    let search = super::Sweep {
        samples,
        from_z_steps: lo,
        to_z_steps: hi,
    };
    let (mut record, analysis) = search.record("laplacian search", &s.criteria);
    record.metric = "laplacian".into();
    rec.diag().second_curve = Some(record);
    let a = analysis
        .ok_or_else(|| ProcedureError::Measurement("the Laplacian search was too short".into()))?;
    if a.verdict != PeakVerdict::Clear {
        rec.warn(format!("laplacian search: {}", a.verdict));
        if matches!(
            a.verdict,
            PeakVerdict::Absent | PeakVerdict::Inverted { .. }
        ) {
            return Err(ProcedureError::Sample(format!(
                "no focus found by JPEG size or Laplacian: {}",
                a.verdict
            )));
        }
    }
    let p = um_to_steps(a.peak.z_um);
    rec.decide(
        hw.clock,
        format!("laplacian search peak at z {p:.0} ({})", a.verdict),
    );
    Ok(p)
}

/// Moves to `z` (upward), settles, captures a still and a preview frame.
fn shoot(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    metric: StackMetric,
    z: i64,
    moving: bool,
) -> Result<Shot, ProcedureError> {
    if moving {
        move_z(hw, rec, z, "stack: step up")?;
    }
    hw.clock.sleep(s.stack.settle_s);
    let (still_size, jpeg, z_reported) = capture_clean(hw, rec, s)?;
    let preview_size = hw.camera.next_preview_frame()?.size_bytes() as f64;
    let score = match metric {
        StackMetric::JpegSize => still_size as f64,
        StackMetric::Laplacian => binned_laplacian(&jpeg)?,
    };
    Ok(Shot {
        z: z_reported,
        still_size: still_size as f64,
        preview_size,
        score,
        jpeg,
        record: rec.diag().stack.len() - 1,
    })
}

/// Captures a still, taking it again (no move: the stage is where it was) while it carries a
/// capture failure, each one recorded; more than `max_retakes` in a row is a camera fault.
fn capture_clean(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
) -> Result<(u64, Vec<u8>, i64), ProcedureError> {
    let mut retakes = 0;
    loop {
        let (size, jpeg, z) = capture(hw, rec, s.stack.resolution)?;
        let Some(line) = capture_failure(&jpeg)? else {
            return Ok((size, jpeg, z));
        };
        let d = rec.diag();
        if let Some(image) = d.stack.last_mut() {
            image.in_final_stack = false;
            image.rejected = Some(format!("capture failure: {line}"));
        }
        if retakes >= s.max_retakes {
            return Err(ProcedureError::Hardware(
                crate::hardware::HardwareError::Capture(format!(
                    "{} stills in a row at z {z} carry capture failures; the last: {line}",
                    retakes + 1
                )),
            ));
        }
        retakes += 1;
        d.retakes += 1;
        rec.decide(hw.clock, format!("retake at z {z}: {line}"));
    }
}

/// The still's capture failure, if it has one (a readout line a twentieth of the width long).
fn capture_failure(jpeg: &[u8]) -> Result<Option<bloodscan_focus::ReadoutLine>, ProcedureError> {
    let grey = bloodscan_focus::GreyImage::from_jpeg(jpeg)?;
    Ok(bloodscan_focus::readout_line(&grey, grey.width() / 20))
}

enum Action {
    Accept,
    /// Restart with the next stack centred on this z.
    Restart(String, f64),
    Extend(String),
}

struct Verdict {
    fit: ChebyshevFit,
    action: Action,
}

/// The paper's criteria over the current stack, made quantitative: a peak counts only if the
/// fit rises above both ends of the stack by more than its own residual noise (the paper's
/// "gradient of the approach to and regression from the peak").
fn judge(
    shots: &[Shot],
    s: &SmartStackSettings,
    sweep: Option<&bloodscan_focus::CurveAnalysis>,
) -> Result<Verdict, ProcedureError> {
    let z: Vec<f64> = shots.iter().map(|s| s.z as f64).collect();
    let v: Vec<f64> = shots.iter().map(|s| s.score).collect();
    let fit = ChebyshevFit::fit(&z, &v, s.fit_order)?;
    let max = fit.maximum();
    let dz = s.stack.dz_steps as f64;
    let (bottom, top) = (z[0], z[z.len() - 1]);
    let centre = z[z.len() / 2];
    let half_span = (top - bottom) / 2.0;
    let maxima = fit
        .turning_points()
        .iter()
        .filter(|t| t.kind == TurningKind::Maximum)
        .count();
    let threshold =
        (PEAK_RISE_RESIDUALS * fit.residual_rms()).max(PEAK_RISE_FRACTION * max.value.abs());
    let clear = maxima == 1
        && max.interior
        && max.value - fit.eval(bottom) > threshold
        && max.value - fit.eval(top) > threshold;
    // Is the stack as sharp as the sweep said focus is? (Preview sizes: the sweep's metric.)
    // Without a JPEG reference (a Laplacian site) only the fit's shape is judged.
    let best_preview = shots
        .iter()
        .map(|s| s.preview_size)
        .fold(f64::MIN, f64::max);
    let similar =
        sweep.is_none_or(|sw| best_preview - sw.background >= s.min_similarity * sw.prominence);
    // Below the stack: aim the next stack at a clear peak, or a full stack lower.
    let below = bottom - half_span - dz;
    // Above the centre the stack extends (one image) until the peak is central, as the paper
    // does; below it, the central three are accepted (a lower image would need a reversal).
    let accept_above = 0.5 * dz;
    let action = if !max.interior && max.z_um <= bottom {
        Action::Restart(
            format!(
                "fitted peak at or below the stack bottom (z {:.0})",
                max.z_um
            ),
            below,
        )
    } else if !max.interior {
        Action::Extend("sharpness still rising at the top of the stack".into())
    } else if !similar && fit.approach_gradient().is_none_or(|g| g <= 0.0) {
        Action::Restart(
            "stack far less sharp than the sweep's peak and not rising".into(),
            below,
        )
    } else if !similar {
        Action::Extend("stack less sharp than the sweep's peak".into())
    } else if !clear && max.z_um < centre {
        Action::Restart(
            format!("no clear peak ({maxima} maxima, rise under the noise) and the fit leans low"),
            below,
        )
    } else if !clear {
        Action::Extend(format!(
            "no clear peak ({maxima} maxima, rise under the noise) and the fit leans high"
        ))
    } else if max.z_um > centre + accept_above {
        Action::Extend(format!(
            "fitted peak z {:.0} above the centre image z {centre:.0}",
            max.z_um
        ))
    } else if s.improvements.accept_central_three && max.z_um < centre - 2.5 * dz {
        Action::Restart(
            format!("fitted peak z {:.0} low in the stack: re-centre", max.z_um),
            max.z_um,
        )
    } else {
        Action::Accept
    };
    Ok(Verdict { fit, action })
}

/// A peak must rise above both stack ends by this many residual RMS of the fit…
const PEAK_RISE_RESIDUALS: f64 = 3.0;
/// …and by this fraction of its value.
const PEAK_RISE_FRACTION: f64 = 0.002;

fn record_fit(rec: &mut Recorder, fit: &ChebyshevFit) {
    let max = fit.maximum();
    let (z_min, z_max) = fit.domain_um();
    rec.diag().fit = Some(FitRecord {
        order: fit.order() as u32,
        coefficients: fit.coefficients().to_vec(),
        z_min_steps: z_min,
        z_max_steps: z_max,
        turning_points: fit
            .turning_points()
            .iter()
            .map(|t| {
                (
                    t.z_um,
                    if t.kind == TurningKind::Maximum {
                        "max"
                    } else {
                        "min"
                    }
                    .to_string(),
                )
            })
            .collect(),
        peak_z_steps: max.z_um,
        peak_interior: max.interior,
        approach_gradient: fit.approach_gradient(),
        regression_gradient: fit.regression_gradient(),
        residual_rms: fit.residual_rms(),
    });
}

/// A stack image far off the fit where the rest lie close to it: a still whose score is not
/// the sample's (a capture failure the image check missed), said as a warning.
fn outlier(shots: &[Shot], fit: &ChebyshevFit) -> Option<String> {
    let residuals: Vec<f64> = shots
        .iter()
        .map(|s| s.score - fit.eval(s.z as f64))
        .collect();
    let mut abs: Vec<f64> = residuals.iter().map(|r| r.abs()).collect();
    abs.sort_by(f64::total_cmp);
    // Robust spread: the median absolute residual, as a standard deviation.
    let sigma = 1.4826 * abs[abs.len() / 2];
    let (lo, hi) = shots.iter().fold((f64::MAX, f64::MIN), |(lo, hi), s| {
        (lo.min(s.score), hi.max(s.score))
    });
    let (k, worst) = residuals
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))?;
    (worst.abs() > OUTLIER_SIGMAS * sigma && worst.abs() > OUTLIER_OF_RANGE * (hi - lo)).then(
        || {
            format!(
                "image {k} lies {:.1}σ off the stack's fit ({worst:+.0}): its still may not show \
             the sample as the others do",
                worst.abs() / sigma.max(f64::MIN_POSITIVE)
            )
        },
    )
}

/// An image is an outlier beyond this many robust σ of the fit's residuals…
const OUTLIER_SIGMAS: f64 = 8.0;
/// …and beyond this fraction of the stack's range of scores.
const OUTLIER_OF_RANGE: f64 = 0.15;

/// Marks the focused image (closest to the fitted peak, or the Laplacian's choice).
fn finish_accepted(
    hw: &mut Hardware<'_>,
    rec: &mut Recorder,
    s: &SmartStackSettings,
    metric: StackMetric,
    shots: &[Shot],
    verdict: &Verdict,
) -> Result<(), ProcedureError> {
    let peak = verdict.fit.maximum().z_um;
    let sizes: Vec<f64> = shots.iter().map(|s| s.still_size).collect();
    let closest = (0..shots.len())
        .min_by(|&a, &b| {
            (shots[a].z as f64 - peak)
                .abs()
                .total_cmp(&(shots[b].z as f64 - peak).abs())
        })
        .unwrap_or(0);
    let mut focused = closest;
    if s.improvements.second_opinion {
        // A Laplacian-judged stack already holds these scores; only a JPEG-judged one decodes.
        let lap: Vec<f64> = match metric {
            StackMetric::Laplacian => shots.iter().map(|s| s.score).collect(),
            StackMetric::JpegSize => shots
                .iter()
                .map(|s| binned_laplacian(&s.jpeg))
                .collect::<Result<_, _>>()?,
        };
        if let Some(best) = argmax(&lap)
            && best != closest
        {
            rec.decide(
                hw.clock,
                format!("second opinion: binned Laplacian prefers image {best} over {closest}"),
            );
            focused = best;
        }
    }
    if let Some(why) = outlier(shots, &verdict.fit) {
        rec.warn(why);
    }
    let d = rec.diag();
    d.fitted_peak_z_steps = Some(peak);
    // Sharpest by the stack's own metric: on a sparse sample JPEG size inverts, so its largest
    // still is the least sharp one.
    let scores: Vec<f64> = match metric {
        StackMetric::JpegSize => sizes,
        StackMetric::Laplacian => shots.iter().map(|s| s.score).collect(),
    };
    d.sharpest_index = argmax(&scores).map(|i| i as u32);
    d.focused_index = Some(focused as u32);
    Ok(())
}
