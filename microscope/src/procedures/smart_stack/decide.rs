//! The smart stack's decisions as a pure state machine: [`SmartStack::decide`] takes what the
//! hardware just measured ([`Observation`]) and says what to do next ([`Step`]). It moves
//! nothing and reads no clock; the driver in the parent module executes each step and feeds the
//! result back, so every branch can be tested from recorded observations.
//!
//! Heights carry their space in their names: `*_z_steps` are motor steps (what the stage and the
//! stack speak), `*_um` are µm at the nominal step size (what the focus curves speak).

use bloodscan_focus::{
    CurveAnalysis, LagMethod, LagSearch, Misshapen, PeakVerdict, ReadoutLine, curve_lag,
};
use bloodscan_protocol::{CurveRecord, CurveSample, FitRecord, StackOutcome};

use super::judge::{Evidence, Next, Shot, StackMetric, Verdict, fit_record, judge, outlier};
use super::memory::SiteMemory;
use super::settings::{
    FAINT_PEAK_OF_BACKGROUND, LOCAL_WEIGHT, MIN_FRAMES_ACROSS_PEAK, STAIN_MIN_VARIATION,
    SURFACE_AGREES_STEPS, SmartStackSettings,
};
use crate::hardware::{HardwareError, Steps3};
use crate::procedures::stack::argmax;
use crate::procedures::{
    FRAMES_ACROSS_EXPECTED_PEAK, FRAMES_ACROSS_PEAK, NOMINAL_Z_STEP_UM, ProcedureError, Sweep,
};

/// A site skips its sweep when the last this many sites' fitted peaks agreed with the
/// neighbour prediction…
const SKIP_SWEEP_SITES: usize = 3;
/// …within this, µm (about twice the prediction's own scatter on a smooth slide).
const SKIP_SWEEP_AGREE_UM: f64 = 1.0;

/// Margin kept below where the objective met the slide, µm.
const STRIKE_MARGIN_UM: f64 = 10.0;

/// Step of the sparse-sample Laplacian search, µm (the binned Laplacian's peak is ~4 µm wide).
const LAPLACIAN_SEARCH_STEP_UM: f64 = 2.0;

/// (max − min) / median of the sweep's values, if it has enough of them to say.
fn relative_spread(sweep: &Sweep) -> Option<f64> {
    if sweep.samples.len() < 5 {
        return None;
    }
    let mut v: Vec<f64> = sweep.samples.iter().map(|s| s.value).collect();
    v.sort_by(f64::total_cmp);
    let median = v[v.len() / 2];
    (median > 0.0).then(|| (v[v.len() - 1] - v[0]) / median)
}

/// The lag search's bound, µm (twice the paper's 6.9 µm backlash, and a frame's latency).
const MAX_LAG_UM: f64 = 15.0;
/// A lag within this fraction of the bound is at the bound.
const LAG_AT_BOUND: f64 = 0.95;

/// Most stops of a paced second curve.
const SECOND_CURVE_MAX_STOPS: f64 = 8.0;

/// A second curve must rise this many of the first curve's noise σ to measure a lag.
const SECOND_CURVE_MIN_RISE_NOISE: f64 = 6.0;

/// A sweep needs this many frames for its estimate to be trusted over a neighbour's peak.
const STRONG_SWEEP_FRAMES: usize = 12;

/// Why a sweep's estimate of focus is weak, if it is: few frames, a peak not clear, or a lag
/// assumed rather than measured.
fn sweep_weakness(frames: usize, verdict: &PeakVerdict, lag_measured: bool) -> Option<String> {
    let mut why = Vec::new();
    if frames < STRONG_SWEEP_FRAMES {
        why.push(format!("{frames} frames"));
    }
    if *verdict != PeakVerdict::Clear {
        why.push(verdict.to_string());
    }
    if !lag_measured {
        why.push("lag assumed".to_string());
    }
    (!why.is_empty()).then(|| why.join(", "))
}

/// What the hardware just did, as the machine needs to know it.
#[derive(Debug, Clone, PartialEq)]
pub enum Observation {
    /// The site begins here.
    Started {
        /// Where the stage is.
        at: Steps3,
    },
    /// A move ended at this reported height.
    Moved {
        /// Reported z, steps.
        z_steps: i64,
    },
    /// A sweep's frames, tagged with z.
    Swept(Sweep),
    /// One Laplacian search height's preview frame, scored.
    Sampled {
        /// The sample (z requested, Laplacian of the frame, time).
        sample: CurveSample,
        /// Reported z after the move, steps.
        z_steps: i64,
    },
    /// A still and the preview frame after it.
    Captured(Capture),
    /// The last step was stopped: the objective met the slide here.
    Refused {
        /// Reported z where the stage stopped, steps.
        z_steps: i64,
    },
}

/// One still as measured by the driver.
#[derive(Debug, Clone, PartialEq)]
pub struct Capture {
    /// Reported z at capture, steps.
    pub z_steps: i64,
    /// Its record in the site's diagnostics.
    pub record: usize,
    /// The still's JPEG size, bytes.
    pub still_size_bytes: f64,
    /// The preview frame's JPEG size right after it, bytes.
    pub preview_size_bytes: f64,
    /// The still's binned Laplacian, when the step asked for it.
    pub laplacian: Option<f64>,
    /// The still's binned stain sharpness, measured with the Laplacian.
    pub stain: Option<f64>,
    /// The capture failure found in the still, if any.
    pub capture_failure: Option<ReadoutLine>,
}

/// Why the machine moves or sweeps; [`Purpose::as_str`] is what the diagnostics record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Purpose {
    /// Below the initial sweep's range, so the sweep is approached from below.
    BelowInitialSweep,
    /// The initial sweep.
    InitialSweep,
    /// The second curve, over the first one's peak.
    SecondCurve,
    /// Below the Laplacian search's range.
    BelowLaplacianSearch,
    /// Below a restarted stack's start, after a reversal.
    BelowRestartedStack,
    /// Up to the stack start, undershooting it.
    ToStackStart,
    /// Below a downward extension's new bottom, after a reversal.
    BelowNewBottom,
    /// Up to that new bottom.
    ToNewBottom,
}

impl Purpose {
    /// The purpose as the diagnostics write it (their `moves[].purpose`).
    pub fn as_str(self) -> &'static str {
        match self {
            Purpose::BelowInitialSweep => "initial sweep: below the range",
            Purpose::InitialSweep => "initial sweep",
            Purpose::SecondCurve => "second curve",
            Purpose::BelowLaplacianSearch => "laplacian search: below the range",
            Purpose::BelowRestartedStack => "restart: below the stack",
            Purpose::ToStackStart => "undershooting move to the stack start",
            Purpose::BelowNewBottom => "extend downward: below the new bottom",
            Purpose::ToNewBottom => "extend downward: up to the new bottom",
        }
    }
}

/// How the machine wants a sweep paced; the driver turns it into moves from what it has measured
/// of the stream and the stage (the machine reads neither).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PaceRequest {
    /// Enough frames across a peak this wide, steps, for the stream as it is now.
    Plan {
        /// The peak's width, steps.
        peak_width_steps: f64,
        /// Frames wanted across it.
        frames: usize,
        /// Whether this re-runs a sweep that got too few frames (slower, once).
        rerun: bool,
    },
    /// As an earlier sweep ran, so their curves (and their lags) compare: moves of at most
    /// this many steps, or `None` for one continuous move.
    Like {
        /// The earlier sweep's segment length, steps.
        segment_steps: Option<f64>,
    },
}

/// What the driver does next.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Move z to a height (and report it).
    MoveTo {
        /// Target, steps.
        z_steps: i64,
        /// Why, for the record.
        purpose: Purpose,
    },
    /// Sweep z in one move reading preview frames (the sweep approaches its start first).
    Sweep {
        /// Start, steps.
        from_z_steps: i64,
        /// End, steps.
        to_z_steps: i64,
        /// The initial sweep or the second curve.
        purpose: Purpose,
        /// How to pace it for the preview stream.
        pace: PaceRequest,
    },
    /// Move to a height, settle, and score a preview frame by its Laplacian.
    Sample {
        /// Height, steps.
        z_steps: i64,
    },
    /// Move (unless `moving` is false), settle, capture a still and read a preview frame.
    Capture {
        /// Height, steps.
        z_steps: i64,
        /// Whether to move there first (the first image of a stack is already there).
        moving: bool,
        /// Whether to measure the still's binned Laplacian.
        laplacian: bool,
    },
    /// Capture again where the stage is: the last still carried a capture failure.
    Retake {
        /// Whether to measure the still's binned Laplacian.
        laplacian: bool,
    },
    /// The site is decided.
    Done(Ending),
}

/// How a site ended, and what it teaches the next.
#[derive(Debug, Clone, PartialEq)]
pub struct Ending {
    /// The outcome.
    pub outcome: StackOutcome,
    /// The final stack's records, lowest first (empty when there is none).
    pub final_records: Vec<usize>,
    /// What the next sites learn from this one (accepted stacks only).
    pub learned: Option<Learned>,
}

/// What an accepted stack teaches the next sites.
#[derive(Debug, Clone, PartialEq)]
pub struct Learned {
    /// Fitted peak minus the sweep's own prediction, steps (JPEG-judged stacks only).
    pub offset_seen_steps: Option<f64>,
    /// The site and its fitted peak: (x, y, z) steps.
    pub focused: (i64, i64, f64),
    /// The final stack's sharpest still, bytes (JPEG-judged stacks only).
    pub focus_still_bytes: Option<f64>,
    /// The achromatic peak's distance from the stain's, µm, where this site found them
    /// disagreeing and judged by the stain.
    pub stain_disagreement_um: Option<f64>,
    /// How far above this site's focus the objective met the slide, steps, where it did.
    pub strike_above_focus_steps: Option<f64>,
    /// How far the fitted peak lay from the neighbour prediction before the sweep, steps
    /// (none without one, or for a Laplacian-judged stack).
    pub prediction_error_steps: Option<f64>,
    /// The final stack's sharpest stain sharpness (stain-judged stacks only).
    pub focus_stain: Option<f64>,
}

/// A note for the site's record, in the order decided.
#[derive(Debug, Clone, PartialEq)]
pub enum Note {
    /// A decision.
    Decide(String),
    /// A note for reviewers: what the procedure chose, with no doubt about the result.
    Inform(String),
    /// A warning for reviewers: doubt about the chosen image (it flags the stack).
    Warn(String),
}

/// Where the machine is.
#[derive(Debug, Clone, PartialEq)]
enum Phase {
    Begin,
    /// Below the initial sweep, whose range this is, steps; `rerun` for its slower re-run.
    BelowInitialSweep {
        from_z_steps: i64,
        to_z_steps: i64,
        rerun: bool,
    },
    /// The initial sweep (or its re-run) is running.
    InitialSweep {
        rerun: bool,
    },
    /// Below the Laplacian search's range.
    BelowLaplacianSearch(Search),
    LaplacianSearch(Search),
    /// Sweeping the second curve; the first sweep and its analysis wait here for the lag.
    SecondCurve {
        first: Box<Sweep>,
        analysis: CurveAnalysis,
    },
    /// Below a stack start after a reversal; the move up to it is for this purpose.
    BelowStart(Purpose),
    /// Moving up to the stack start (or a downward extension's new bottom).
    ToStart,
    Stacking,
    Done,
}

/// The stepwise Laplacian search in progress: its range and what it has sampled.
#[derive(Debug, Clone, PartialEq)]
struct Search {
    from_z_steps: i64,
    to_z_steps: i64,
    step_z_steps: i64,
    next_z_steps: i64,
    samples: Vec<CurveSample>,
}

/// What the machine has written for the site's diagnostics.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Findings {
    /// The initial sweep.
    pub initial_sweep: Option<CurveRecord>,
    /// The second curve, or the Laplacian search.
    pub second_curve: Option<CurveRecord>,
    /// Lag of the second curve behind the first, steps.
    pub lag_steps: Option<f64>,
    /// The last fit.
    pub fit: Option<FitRecord>,
    /// The accepted fit's peak, steps.
    pub fitted_peak_z_steps: Option<f64>,
    /// Sharpest image of the final stack by its metric.
    pub sharpest_index: Option<u32>,
    /// The image marked focused.
    pub focused_index: Option<u32>,
    /// Restarts.
    pub restarts: u32,
    /// Extensions.
    pub extensions: u32,
    /// Retakes.
    pub retakes: u32,
    /// Stills set aside, by record, with why.
    pub rejected: Vec<(usize, String)>,
}

/// The smart stack of one site.
#[derive(Debug, Clone)]
pub struct SmartStack {
    s: SmartStackSettings,
    memory: SiteMemory,
    phase: Phase,
    notes: Vec<Note>,
    findings: Findings,
    at: Steps3,
    z_steps: i64,
    centre_z_steps: f64,
    range_um: f64,
    metric: StackMetric,
    reference: Option<CurveAnalysis>,
    predicted_z_steps: f64,
    sweep_prediction_z_steps: f64,
    attempt: u32,
    start_z_steps: i64,
    break_z_steps: i64,
    shots: Vec<Shot>,
    extensions: u32,
    retakes_here: u32,
    /// Images still to take below the stack, and those taken so far.
    below_left: usize,
    below: Vec<Shot>,
    /// Why the sweep's estimate is weak (few frames, a misshapen peak, a lag assumed), if it is.
    sweep_weak: Option<String>,
    /// The z ranges of the stacks judged so far, steps: where focus was looked for.
    tried: Vec<(i64, i64)>,
    /// The JPEG-size peak's width sweeps are paced for, steps: the expected one, narrowed to
    /// what a sweep measured.
    peak_width_steps: f64,
    /// The achromatic (JPEG-size) stack peak where this site found the stain disagreeing, steps.
    achromatic_peak_z_steps: Option<f64>,
    /// Where the objective met the slide at this site, steps.
    struck_z_steps: Option<i64>,
    /// Whether this site has swept (false while a skipped sweep's stack is judged).
    swept: bool,
    /// The neighbour prediction of focus here before any sweep, steps.
    plane_prediction: Option<f64>,
}

/// A curve's µm (nominal steps, the focus crate's space) back to steps.
fn um_to_steps(um: f64) -> f64 {
    um / NOMINAL_Z_STEP_UM
}

impl SmartStack {
    /// A site's smart stack around `centre_z_steps`, with what earlier sites taught; refuses
    /// impossible settings before anything moves.
    pub fn new(
        s: SmartStackSettings,
        centre_z_steps: i64,
        memory: SiteMemory,
    ) -> Result<Self, ProcedureError> {
        s.validate()?;
        // The width the last sites' peaks showed, where narrower than the expected one.
        let expected = s.expected_peak_fwhm_um / s.z_step_um;
        let peak_width_steps = memory
            .peak_fwhm_steps
            .filter(|w| w.is_finite() && *w >= 1.0)
            .map_or(expected, |w| w.min(expected));
        Ok(Self {
            s,
            memory,
            phase: Phase::Begin,
            notes: Vec::new(),
            findings: Findings::default(),
            at: Steps3::default(),
            z_steps: centre_z_steps,
            centre_z_steps: centre_z_steps as f64,
            range_um: 0.0,
            metric: StackMetric::JpegSize,
            reference: None,
            predicted_z_steps: 0.0,
            sweep_prediction_z_steps: 0.0,
            attempt: 0,
            start_z_steps: 0,
            break_z_steps: 0,
            shots: Vec::new(),
            extensions: 0,
            retakes_here: 0,
            below_left: 0,
            below: Vec::new(),
            sweep_weak: None,
            tried: Vec::new(),
            peak_width_steps,
            achromatic_peak_z_steps: None,
            struck_z_steps: None,
            swept: false,
            plane_prediction: None,
        })
    }

    /// The notes decided since the last call, in order.
    pub fn take_notes(&mut self) -> Vec<Note> {
        std::mem::take(&mut self.notes)
    }

    /// What the machine has found so far (for the diagnostics, whatever the ending).
    pub fn findings(&self) -> &Findings {
        &self.findings
    }

    /// The records of the stack as it stands (the final stack once done): the central
    /// `stack.images` of the images judged.
    pub fn current_records(&self) -> Vec<usize> {
        self.shots[self.kept()].iter().map(|s| s.record).collect()
    }

    /// Which of the judged images are kept: all of them, or the central `stack.images` of a
    /// stack judged over more (a small stack's).
    fn kept(&self) -> std::ops::Range<usize> {
        let n = self.shots.len();
        let k = self.s.stack.images.min(n);
        let start = (n - k) / 2;
        start..start + k
    }

    fn decide_note(&mut self, text: String) {
        self.notes.push(Note::Decide(text));
    }

    fn warn(&mut self, text: String) {
        self.notes.push(Note::Warn(text));
    }

    fn inform(&mut self, text: String) {
        self.notes.push(Note::Inform(text));
    }

    /// Whether the safe z envelope is on.
    fn envelope(&self) -> bool {
        self.s.improvements.z_envelope
    }

    /// `um` of physical height as steps of the stage as configured.
    fn steps(&self, um: f64) -> f64 {
        um / self.s.z_step_um
    }

    /// The highest z any command may reach, steps: the last known focus (the neighbour's fitted
    /// peak carried here, else this site's start) plus the clearance, or below where the
    /// objective met the slide (here, or above an earlier site's focus), less a margin.
    fn ceiling_z_steps(&self) -> Option<f64> {
        if !self.envelope() {
            return None;
        }
        let known = self
            .memory
            .predict_next(self.at.x_steps, self.at.y_steps)
            .unwrap_or(self.centre_z_steps);
        let margin = self.steps(STRIKE_MARGIN_UM);
        let mut above = self.steps(self.s.clearance_um);
        if let Some(strike) = self.memory.strike_above_focus_steps {
            above = above.min(strike - margin);
        }
        let mut ceiling = known + above;
        if let Some(z) = self.struck_z_steps {
            ceiling = ceiling.min(z as f64 - margin);
        }
        Some(ceiling)
    }

    /// Notes where the objective met the slide.
    fn struck(&mut self, z_steps: i64) {
        self.struck_z_steps = Some(self.struck_z_steps.map_or(z_steps, |z| z.min(z_steps)));
    }

    /// The objective met the slide during the initial sweep: the sweep runs again, as long, with
    /// its top below the strike (once; a second strike fails the site).
    fn struck_while_sweeping(&mut self, z_steps: i64, rerun: bool) -> Step {
        self.struck(z_steps);
        self.z_steps = z_steps;
        let top = self.ceiling_z_steps().unwrap_or(z_steps as f64).round() as i64;
        let lo = top - self.steps(self.range_um).round() as i64;
        self.warn(format!(
            "the objective met the slide at z {z_steps} during the initial sweep: sweeping z \
             {lo}..{top} instead, and no command of this scan goes within {STRIKE_MARGIN_UM} µm \
             of that height above focus"
        ));
        self.phase = Phase::BelowInitialSweep {
            from_z_steps: lo,
            to_z_steps: top,
            rerun,
        };
        Step::MoveTo {
            z_steps: lo - self.s.approach_margin_steps,
            purpose: Purpose::BelowInitialSweep,
        }
    }

    /// What to do after `observation`.
    pub fn decide(&mut self, observation: Observation) -> Result<Step, ProcedureError> {
        // The phase is taken out so its data moves with it; every arm leaves the next one.
        match (std::mem::replace(&mut self.phase, Phase::Done), observation) {
            (Phase::Begin, Observation::Started { at }) => Ok(self.begin(at)),
            (
                Phase::BelowInitialSweep {
                    from_z_steps,
                    to_z_steps,
                    rerun,
                },
                Observation::Moved { z_steps },
            ) => {
                self.z_steps = z_steps;
                self.phase = Phase::InitialSweep { rerun };
                Ok(Step::Sweep {
                    from_z_steps,
                    to_z_steps,
                    purpose: Purpose::InitialSweep,
                    pace: PaceRequest::Plan {
                        peak_width_steps: self.peak_width_steps,
                        // The first sweep only has to find the peak (its width is a guess);
                        // a re-run measures it.
                        frames: if rerun {
                            FRAMES_ACROSS_PEAK
                        } else {
                            FRAMES_ACROSS_EXPECTED_PEAK
                        },
                        rerun,
                    },
                })
            }
            (Phase::InitialSweep { rerun }, Observation::Swept(sweep)) => {
                self.initial_sweep(sweep, rerun)
            }
            (Phase::BelowLaplacianSearch(search), Observation::Moved { z_steps }) => {
                self.z_steps = z_steps;
                let next = search.next_z_steps;
                self.phase = Phase::LaplacianSearch(search);
                Ok(Step::Sample { z_steps: next })
            }
            (Phase::LaplacianSearch(mut search), Observation::Sampled { sample, z_steps }) => {
                self.z_steps = z_steps;
                search.samples.push(sample);
                search.next_z_steps += search.step_z_steps;
                if search.next_z_steps <= search.to_z_steps {
                    let next = search.next_z_steps;
                    self.phase = Phase::LaplacianSearch(search);
                    return Ok(Step::Sample { z_steps: next });
                }
                self.laplacian_searched(search)
            }
            (Phase::SecondCurve { first, analysis }, Observation::Swept(sweep)) => {
                self.second_curve(*first, analysis, sweep)
            }
            (Phase::BelowStart(purpose), Observation::Moved { z_steps }) => {
                self.z_steps = z_steps;
                self.phase = Phase::ToStart;
                Ok(Step::MoveTo {
                    z_steps: self.start_z_steps,
                    purpose,
                })
            }
            (Phase::ToStart, Observation::Moved { z_steps }) => {
                self.z_steps = z_steps;
                self.phase = Phase::Stacking;
                Ok(Step::Capture {
                    z_steps: self.start_z_steps,
                    moving: false,
                    laplacian: self.wants_laplacian(),
                })
            }
            (Phase::Stacking, Observation::Captured(capture)) => {
                self.phase = Phase::Stacking;
                self.captured(capture)
            }
            (Phase::InitialSweep { rerun }, Observation::Refused { z_steps })
                if self.envelope() && self.struck_z_steps.is_none() =>
            {
                Ok(self.struck_while_sweeping(z_steps, rerun))
            }
            (Phase::LaplacianSearch(search), Observation::Refused { z_steps })
                if self.envelope() && search.samples.len() >= 5 =>
            {
                self.struck(z_steps);
                self.z_steps = z_steps;
                self.inform(format!(
                    "laplacian search stopped at z {z_steps}, where the objective met the slide"
                ));
                self.laplacian_searched(search)
            }
            (Phase::Stacking, Observation::Refused { z_steps }) if self.envelope() => {
                self.struck(z_steps);
                self.z_steps = z_steps;
                self.warn(format!(
                    "the objective met the slide at z {z_steps} while stacking: the stack stops there"
                ));
                Ok(self.done(StackOutcome::FailsafeTripped, None))
            }
            (_, Observation::Refused { z_steps }) => {
                Err(ProcedureError::Hardware(HardwareError::Collision {
                    z_steps,
                }))
            }
            (phase, observation) => {
                let text = format!("smart stack: {observation:?} does not follow {phase:?}");
                self.phase = phase;
                Err(ProcedureError::Measurement(text))
            }
        }
    }

    /// Step 1, the initial sweep: centred on the previous height (or the focal-plane
    /// prediction), approached from below so the sweep itself never carries a reversal.
    fn begin(&mut self, at: Steps3) -> Step {
        self.at = at;
        self.z_steps = at.z_steps;
        self.range_um = self.s.sweep_range_um;
        self.plane_prediction = self
            .s
            .improvements
            .surface_prediction
            .then(|| self.memory.predict_next(at.x_steps, at.y_steps))
            .flatten();
        if self.s.improvements.surface_prediction
            && let Some(z) = self.memory.predict_z(at.x_steps, at.y_steps)
        {
            self.centre_z_steps = z;
            self.range_um = self.s.min_sweep_range_um;
            let text = format!(
                "focal plane through {} sites predicts z {z:.0}: sweep {} µm",
                self.memory.focused.len(),
                self.range_um
            );
            self.decide_note(text);
        }
        if let Some(step) = self.skip_sweep() {
            return step;
        }
        self.plan_initial_sweep()
    }

    /// The initial sweep over `range_um` around `centre_z_steps`, below the ceiling.
    fn plan_initial_sweep(&mut self) -> Step {
        self.swept = true;
        let half = self.steps(self.range_um / 2.0);
        let mut lo = (self.centre_z_steps - half).round() as i64;
        let mut hi = (self.centre_z_steps + half).round() as i64;
        if let Some(ceiling) = self.ceiling_z_steps()
            && hi as f64 > ceiling
        {
            // Never above the clearance: the sweep keeps its length and climbs from lower.
            let top = ceiling.floor() as i64;
            (lo, hi) = (lo - (hi - top), top);
            self.inform(format!(
                "initial sweep capped at z {top}: at most {} µm above the last known focus",
                self.s.clearance_um
            ));
        }
        self.phase = Phase::BelowInitialSweep {
            from_z_steps: lo,
            to_z_steps: hi,
            rerun: false,
        };
        Step::MoveTo {
            z_steps: lo - self.s.approach_margin_steps,
            purpose: Purpose::BelowInitialSweep,
        }
    }

    /// No sweep where the focal surface is known: when the last [`SKIP_SWEEP_SITES`] sites'
    /// fitted peaks all lay within [`SKIP_SWEEP_AGREE_UM`] of what the neighbour prediction
    /// said before their sweeps, the stack goes straight to the prediction (judged by what the
    /// last sites were judged by). A stack that then misses focus sweeps after all.
    fn skip_sweep(&mut self) -> Option<Step> {
        if !(self.s.improvements.skip_sweep && self.s.improvements.surface_prediction) {
            return None;
        }
        let errors = &self.memory.prediction_errors_steps;
        let agree = self.steps(SKIP_SWEEP_AGREE_UM);
        let recent = errors.get(errors.len().checked_sub(SKIP_SWEEP_SITES)?..)?;
        if !recent.iter().all(|e| e.is_some_and(|e| e <= agree)) {
            return None;
        }
        let predicted = self.plane_prediction?;
        let worst = recent.iter().flatten().copied().fold(0.0, f64::max) * self.s.z_step_um;
        self.decide_note(format!(
            "the last {SKIP_SWEEP_SITES} sites' fitted peaks lay within {worst:.2} µm of the \
             focal-surface prediction: no sweep, the stack goes to its prediction z \
             {predicted:.0}"
        ));
        self.metric = match self.memory.stain_disagreement_um {
            Some(_) if self.s.improvements.stain_aware => StackMetric::Stain,
            _ => StackMetric::JpegSize,
        };
        self.reference = None;
        // No sweep to vouch for the stack: it must also look as sharp as the last sites did.
        self.sweep_weak = Some("no sweep".into());
        self.predicted_z_steps = predicted;
        self.sweep_prediction_z_steps = predicted;
        Some(self.begin_attempt())
    }

    fn initial_sweep(&mut self, sweep: Sweep, rerun: bool) -> Result<Step, ProcedureError> {
        self.z_steps = sweep.to_z_steps;
        let (record, analysis) =
            sweep.record_expecting("initial sweep", &self.s.criteria, self.peak_width_steps);
        let across = record.pace.as_ref().map_or_else(
            || sweep.frames_across_peak(analysis.as_ref(), self.peak_width_steps),
            |p| p.frames_across_peak as usize,
        );
        self.findings.initial_sweep = Some(record);
        if let Some(spread) = relative_spread(&sweep)
            && spread < self.s.no_sample_max_spread
        {
            let text = format!(
                "no sample in this field: preview JPEG sizes vary by {:.1} % over the {} µm sweep",
                100.0 * spread,
                self.range_um
            );
            self.inform(text);
            return Ok(self.done(StackOutcome::NoSample, None));
        }
        // The paper's procedure has neither the re-run nor the Laplacian to hand over to.
        let starved = self.s.improvements.sparse_fallback
            && (analysis.is_none() || across < MIN_FRAMES_ACROSS_PEAK);
        if starved && !rerun {
            let (lo, hi) = self.rerun_range(&sweep, analysis.as_ref(), across);
            self.decide_note(format!(
                "initial sweep: {} frames, {across} across the peak: sweeping z {lo}..{hi} \
                 again, slower, for a peak {:.0} steps wide",
                sweep.samples.len(),
                self.peak_width_steps
            ));
            self.phase = Phase::BelowInitialSweep {
                from_z_steps: lo,
                to_z_steps: hi,
                rerun: true,
            };
            return Ok(Step::MoveTo {
                z_steps: lo - self.s.approach_margin_steps,
                purpose: Purpose::BelowInitialSweep,
            });
        }

        if starved {
            // Slowed once and still starved: the stepwise Laplacian search needs one frame per
            // height, not a stream, so too few frames never fails a site on its own.
            self.decide_note(format!(
                "initial sweep re-run slower: {} frames, {across} across the peak; focusing \
                 with the stepwise Laplacian search",
                sweep.samples.len()
            ));
            return Ok(self.start_laplacian_search());
        }
        let a1 = analysis.ok_or_else(|| {
            ProcedureError::Measurement("the initial sweep gave too few frames to analyse".into())
        })?;
        if a1.verdict != PeakVerdict::Clear {
            self.inform(format!("initial sweep: {}", a1.verdict));
        }
        let sparse = matches!(
            a1.verdict,
            PeakVerdict::Absent | PeakVerdict::Inverted { .. }
        );
        if sparse && !self.s.improvements.sparse_fallback {
            return Err(ProcedureError::Sample(format!(
                "no usable JPEG-size peak: {}",
                a1.verdict
            )));
        }
        if sparse {
            // The sparse-sample search: steps upward through the range, scoring a preview frame
            // at each height with the Laplacian (which, unlike JPEG size, peaks at focus on
            // sparse samples).
            self.inform(format!(
                "JPEG size unusable here ({}): this site is focused with the binned Laplacian",
                a1.verdict
            ));
            return Ok(self.start_laplacian_search());
        }
        // 2. Back below focus, then a second, shorter curve on the rising flank.
        let p1 = um_to_steps(a1.peak.z_um);
        self.decide_note(format!("initial sweep peak at z {p1:.0} ({})", a1.verdict));
        let z2 = (p1 - self.steps(self.s.second_below_um)).round() as i64;
        let z2_end = z2 + self.steps(self.s.second_range_um).round() as i64;
        // A peak narrower than the gap between the second curve's end and the peak leaves the
        // curve on the background, where any lag fits: no second curve then.
        let flank_um = self.s.second_below_um - self.s.second_range_um;
        // The curve's µm are nominal steps; the flank is physical.
        let scale = self.s.z_step_um / NOMINAL_Z_STEP_UM;
        if let Some(w) = a1.fwhm_um.map(|w| w * scale).filter(|&w| w < flank_um) {
            self.decide_note(format!(
                "peak {w:.1} µm wide: narrower than the second curve's flank ({flank_um} µm \
                 below it); lag not measured, none assumed"
            ));
            self.findings.lag_steps = Some(0.0);
            return self.place_stack(&sweep, a1, 0.0, false);
        }
        // Paced as the first (moves and stops, or one move), so the two curves' lags compare;
        // a stop's frame carries no motion lag however long the moves, so a few suffice.
        let second_steps = self.steps(self.s.second_range_um);
        let segment_steps = sweep.pace.filter(|p| p.pace.segments > 1).map(|p| {
            let first =
                (sweep.to_z_steps - sweep.from_z_steps).abs() as f64 / f64::from(p.pace.segments);
            first.max(second_steps / SECOND_CURVE_MAX_STOPS)
        });
        self.phase = Phase::SecondCurve {
            first: Box::new(sweep),
            analysis: a1,
        };
        Ok(Step::Sweep {
            from_z_steps: z2,
            to_z_steps: z2_end,
            purpose: Purpose::SecondCurve,
            pace: PaceRequest::Like { segment_steps },
        })
    }

    /// Where a starved sweep is re-run, and (in `peak_width_steps`) for how wide a peak. The
    /// width is what the sweep showed: its FWHM, or for a spike (fewer than three frames above
    /// half height) the frames' spacing times those frames, halved; else half the width it was
    /// planned for. Around a peak it showed, the re-run covers three such widths either side
    /// (and two of the sweep's spacings), within the sweep's range; with none, all of it.
    fn rerun_range(
        &mut self,
        sweep: &Sweep,
        analysis: Option<&CurveAnalysis>,
        across: usize,
    ) -> (i64, i64) {
        let (lo, hi) = (
            sweep.from_z_steps.min(sweep.to_z_steps),
            sweep.from_z_steps.max(sweep.to_z_steps),
        );
        let spacing = (hi - lo) as f64 / sweep.samples.len().saturating_sub(1).max(1) as f64;
        let shown = analysis.and_then(|a| {
            let spike = matches!(
                a.verdict,
                PeakVerdict::Misshapen(Misshapen::TooNarrow { .. })
            );
            if spike {
                Some(spacing * across.max(1) as f64 / 2.0)
            } else {
                a.fwhm_um.map(um_to_steps)
            }
        });
        self.peak_width_steps = shown
            .unwrap_or(self.peak_width_steps / 2.0)
            .min(self.peak_width_steps)
            .max(1.0);
        match analysis {
            Some(a) => {
                let centre = um_to_steps(a.peak.z_um);
                let half = (3.0 * self.peak_width_steps).max(2.0 * spacing);
                (
                    ((centre - half).round() as i64).clamp(lo, hi),
                    ((centre + half).round() as i64).clamp(lo, hi),
                )
            }
            None => (lo, hi),
        }
    }

    /// The stepwise Laplacian search through the sweep's range (slow, but it needs no frame
    /// stream and peaks at focus where JPEG size does not).
    fn start_laplacian_search(&mut self) -> Step {
        let step = self.steps(LAPLACIAN_SEARCH_STEP_UM).round().max(1.0) as i64;
        let half = self.steps(self.range_um / 2.0).round() as i64;
        let centre = self.centre_z_steps.round() as i64;
        let top = self
            .ceiling_z_steps()
            .map_or(centre + half, |c| (centre + half).min(c.floor() as i64));
        self.phase = Phase::BelowLaplacianSearch(Search {
            from_z_steps: centre - half,
            to_z_steps: top,
            step_z_steps: step,
            next_z_steps: centre - half,
            samples: Vec::new(),
        });
        Step::MoveTo {
            z_steps: centre - half - self.s.approach_margin_steps,
            purpose: Purpose::BelowLaplacianSearch,
        }
    }

    fn laplacian_searched(&mut self, search: Search) -> Result<Step, ProcedureError> {
        let search = Sweep {
            samples: search.samples,
            from_z_steps: search.from_z_steps,
            to_z_steps: search.to_z_steps,
            pace: None,
        };
        let (mut record, analysis) = search.record("laplacian search", &self.s.criteria);
        record.metric = "laplacian".into();
        self.findings.second_curve = Some(record);
        let a = analysis.ok_or_else(|| {
            ProcedureError::Measurement("the Laplacian search was too short".into())
        })?;
        if a.verdict != PeakVerdict::Clear {
            self.inform(format!("laplacian search: {}", a.verdict));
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
        self.decide_note(format!("laplacian search peak at z {p:.0} ({})", a.verdict));
        self.metric = StackMetric::Laplacian;
        self.reference = None;
        self.predicted_z_steps = p;
        self.sweep_prediction_z_steps = p;
        Ok(self.begin_attempt())
    }

    fn second_curve(
        &mut self,
        first: Sweep,
        a1: CurveAnalysis,
        second: Sweep,
    ) -> Result<Step, ProcedureError> {
        self.z_steps = second.to_z_steps;
        let (record, _) = second.record("second curve", &self.s.criteria);
        self.findings.second_curve = Some(record);
        let mut lag_measured = true;
        // A second curve that does not rise above the first's noise lies on the background
        // (a peak narrower than the 30 µm the paper's flank assumes): any lag would fit it.
        let rise = second
            .samples
            .iter()
            .map(|p| p.value)
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(v), b.max(v))
            });
        let flat = rise.1 - rise.0 < SECOND_CURVE_MIN_RISE_NOISE * a1.noise;
        let lag_um = match (first.curve(), second.curve()) {
            _ if flat && second.samples.len() >= 2 => {
                self.inform("second curve: flat, below the peak's flank; assuming no lag".into());
                lag_measured = false;
                0.0
            }
            (Ok(c1), Ok(c2)) => match curve_lag(
                &c1,
                &c2,
                &LagSearch {
                    max_lag_um: MAX_LAG_UM,
                    min_overlap_um: self.s.second_range_um * 0.5,
                    method: LagMethod::SquaredDifference,
                },
            ) {
                Ok(l) if l.lag_um.abs() >= LAG_AT_BOUND * MAX_LAG_UM => {
                    // At the search's bound the best fit may lie beyond it (a worn stage) or
                    // nowhere (a flank the phase term reshaped): kept, but not trusted over a
                    // neighbour's fitted peak.
                    self.inform(format!(
                        "second curve: lag {:.1} µm at the search's bound ({MAX_LAG_UM} µm): \
                         kept, but the sweep's estimate is weak",
                        l.lag_um
                    ));
                    lag_measured = false;
                    l.lag_um
                }
                Ok(l) => l.lag_um,
                Err(e) => {
                    self.inform(format!(
                        "second curve: lag not measurable ({e}); assuming none"
                    ));
                    lag_measured = false;
                    0.0
                }
            },
            _ => {
                self.inform("second curve: too few frames; assuming no lag".into());
                lag_measured = false;
                0.0
            }
        };
        self.place_stack(&first, a1, lag_um, lag_measured)
    }

    /// After the sweeps: the stack placed at the sweep's peak, shifted by the lag the second
    /// curve measured (or none) and what the last sites taught.
    fn place_stack(
        &mut self,
        first: &Sweep,
        a1: CurveAnalysis,
        lag_um: f64,
        lag_measured: bool,
    ) -> Result<Step, ProcedureError> {
        self.sweep_weak = sweep_weakness(first.samples.len(), &a1.verdict, lag_measured);
        let lag = um_to_steps(lag_um);
        self.findings.lag_steps = Some(lag);
        let p1 = um_to_steps(a1.peak.z_um);
        let offset = if self.s.improvements.carry_offset {
            self.memory.offset_steps.unwrap_or(0.0)
        } else {
            0.0
        };
        let mut predicted = p1 + lag + offset;
        self.decide_note(format!(
            "lag {lag:.0} steps, learned offset {offset:.0}: focus predicted at z {predicted:.0}"
        ));
        if self.s.improvements.surface_prediction
            && let Some(local) = self.memory.predict_next(self.at.x_steps, self.at.y_steps)
        {
            if let Some(weak) = self.sweep_weak.clone()
                && (local - predicted).abs() > SURFACE_AGREES_STEPS
            {
                // Weak evidence does not overrule a neighbour's fitted peak: a stack's peak is
                // good to a step or two, a misshapen sweep of a few frames to tens of µm.
                self.decide_note(format!(
                    "the last site's fitted peak says z {local:.0}, {:.0} steps from the sweep, \
                     whose estimate is weak ({weak}): trusting the last site",
                    local - predicted
                ));
                predicted = local;
            } else if (local - predicted).abs() <= SURFACE_AGREES_STEPS {
                let combined = LOCAL_WEIGHT * local + (1.0 - LOCAL_WEIGHT) * predicted;
                self.decide_note(format!(
                    "the last site's fitted peak, carried along the focal plane, puts focus at z \
                     {local:.0}; with the sweep's, \
                     z {combined:.0}"
                ));
                predicted = combined;
            } else {
                self.decide_note(format!(
                    "the last site's fitted peak says z {local:.0}, {:.0} steps from the sweep: \
                     trusting the sweep",
                    local - predicted
                ));
            }
        }
        // A faint peak (a sparse sample) places the stack well enough, but within the stack's
        // few µm still sizes barely change: the binned Laplacian judges it instead.
        let faint = self.s.improvements.sparse_fallback
            && a1.prominence < FAINT_PEAK_OF_BACKGROUND * a1.background;
        if faint {
            self.inform(format!(
                "faint JPEG-size peak ({:.0} % above background): a sparse sample; the stack is \
                 judged by the binned Laplacian",
                100.0 * a1.prominence / a1.background.max(f64::MIN_POSITIVE)
            ));
        }
        let stain_leads = self.s.improvements.stain_aware && !faint;
        self.metric = match self.memory.stain_disagreement_um {
            _ if faint => StackMetric::Laplacian,
            Some(apart) if stain_leads => {
                self.inform(format!(
                    "judged by the stain: an earlier site found the achromatic measures {apart:+.1} \
                     µm from the stained structures' focus"
                ));
                StackMetric::Stain
            }
            _ => StackMetric::JpegSize,
        };
        // The sweep's JPEG peak is the reference only for a stack judged by JPEG size.
        self.reference = (self.metric == StackMetric::JpegSize).then_some(a1);
        self.predicted_z_steps = predicted;
        self.sweep_prediction_z_steps = p1 + lag;
        Ok(self.begin_attempt())
    }

    /// Step 3: a (possibly undershooting) move to the stack start, approached from below.
    fn begin_attempt(&mut self) -> Step {
        let n = self.s.judged_images() as i64;
        let dz = self.s.stack.dz_steps;
        let half_stack = (n - 1) / 2;
        self.start_z_steps =
            (self.predicted_z_steps - (half_stack * dz) as f64 - self.steps(self.s.undershoot_um))
                .round() as i64;
        let break_z = self.predicted_z_steps + self.steps(self.s.break_above_um);
        self.break_z_steps = self
            .ceiling_z_steps()
            .map_or(break_z, |c| break_z.min(c))
            .round() as i64;
        self.shots.clear();
        self.extensions = 0;
        if self.z_steps > self.start_z_steps {
            // A restart: go below and come back up, so the stack is approached from below.
            self.phase = Phase::BelowStart(Purpose::ToStackStart);
            return Step::MoveTo {
                z_steps: self.start_z_steps - self.s.approach_margin_steps,
                purpose: Purpose::BelowRestartedStack,
            };
        }
        self.phase = Phase::ToStart;
        Step::MoveTo {
            z_steps: self.start_z_steps,
            purpose: Purpose::ToStackStart,
        }
    }

    fn wants_laplacian(&self) -> bool {
        self.metric != StackMetric::JpegSize
            || self.s.improvements.second_opinion
            || self.s.improvements.stain_aware
    }

    fn captured(&mut self, c: Capture) -> Result<Step, ProcedureError> {
        self.z_steps = c.z_steps;
        if let Some(line) = c.capture_failure {
            // Taken again where it is (no move); more than the bound in a row is a fault.
            self.findings
                .rejected
                .push((c.record, format!("capture failure: {line}")));
            if self.retakes_here >= self.s.max_retakes {
                return Err(ProcedureError::Hardware(HardwareError::Capture(format!(
                    "{} stills in a row at z {} carry capture failures; the last: {line}",
                    self.retakes_here + 1,
                    c.z_steps
                ))));
            }
            self.retakes_here += 1;
            self.findings.retakes += 1;
            self.decide_note(format!("retake at z {}: {line}", c.z_steps));
            return Ok(Step::Retake {
                laplacian: self.wants_laplacian(),
            });
        }
        self.retakes_here = 0;
        let score = match self.metric {
            StackMetric::JpegSize => c.still_size_bytes,
            StackMetric::Laplacian => c.laplacian.ok_or_else(|| {
                ProcedureError::Measurement("a Laplacian-judged still came without one".into())
            })?,
            StackMetric::Stain => c.stain.ok_or_else(|| {
                ProcedureError::Measurement("a stain-judged still came without its stain".into())
            })?,
        };
        let shot = Shot {
            z_steps: c.z_steps,
            still_size_bytes: c.still_size_bytes,
            preview_size_bytes: c.preview_size_bytes,
            laplacian: c.laplacian,
            stain: c.stain,
            score,
            record: c.record,
        };
        if self.below_left > 0 {
            // Extending downward: the new images go under the stack, the top ones leave it.
            self.below.push(shot);
            self.below_left -= 1;
            if self.below_left > 0 {
                return Ok(Step::Capture {
                    z_steps: self.start_z_steps + self.below.len() as i64 * self.s.stack.dz_steps,
                    moving: true,
                    laplacian: self.wants_laplacian(),
                });
            }
            let k = self.below.len();
            self.shots.truncate(self.shots.len() - k);
            let mut stack = std::mem::take(&mut self.below);
            stack.append(&mut self.shots);
            self.shots = stack;
            return self.judged();
        }
        self.shots.push(shot);
        let n = self.s.judged_images();
        if self.shots.len() < n {
            return Ok(Step::Capture {
                z_steps: self.start_z_steps + self.shots.len() as i64 * self.s.stack.dz_steps,
                moving: true,
                laplacian: self.wants_laplacian(),
            });
        }
        self.judged()
    }

    /// Step 4: judge the full stack; accept, restart lower, or extend upward, all bounded.
    fn judged(&mut self) -> Result<Step, ProcedureError> {
        let evidence = Evidence {
            sweep: self.reference.as_ref(),
            focus_still_bytes: (self.sweep_weak.is_some() && self.metric == StackMetric::JpegSize)
                .then(|| self.memory.focus_still_reference())
                .flatten(),
            focus_stain: (self.metric == StackMetric::Stain)
                .then(|| self.memory.focus_stain_reference())
                .flatten(),
            without_laplacian: self.metric == StackMetric::Stain,
        };
        let mut verdict = judge(&self.shots, &self.s, &evidence)?;
        if let Some((stain, apart_um)) = self.stain_disagrees(&verdict)? {
            // Corrected, not flagged: the stain is blind to the phase term that shifts the
            // achromatic measures, and from here the stack is judged (and placed) by it.
            self.inform(format!(
                "the stain's sharpness peaks at z {:.0}, the JPEG size's at z {:.0}: {apart_um:+.1} \
                 µm apart, beyond the {} µm depth of field (a phase term of weakly stained cells \
                 shifts the achromatic measures); judging by the stain",
                stain.peak_z_steps, verdict.peak_z_steps, self.s.depth_of_field_um
            ));
            self.metric = StackMetric::Stain;
            self.reference = None;
            self.achromatic_peak_z_steps = Some(verdict.peak_z_steps);
            for shot in &mut self.shots {
                shot.score = shot.stain.unwrap_or(shot.score);
            }
            verdict = stain;
        }
        self.findings.fit = Some(fit_record(&verdict.fit));
        if let (Some(first), Some(last)) = (self.shots.first(), self.shots.last()) {
            self.tried.push((first.z_steps, last.z_steps));
        }
        if let Next::Extend(why) | Next::ExtendDown(why, _) = &verdict.next
            && self.extensions >= self.s.max_extensions
        {
            self.warn(format!(
                "gave up after {} extensions: {why}",
                self.extensions
            ));
            self.accept(&verdict)?;
            return Ok(self.done(StackOutcome::Unverified, None));
        }
        if !self.swept
            && verdict.next == Next::Accept
            && self.s.improvements.accept_central_three
            && self.extensions == 0
        {
            // Placed by prediction alone, the stack is re-centred on a peak an image low (one
            // image below, from below) rather than accepted off-centre: the time the skipped
            // sweep saved pays for it.
            let centre = self.shots[self.shots.len() / 2].z_steps as f64;
            let dz = self.s.stack.dz_steps as f64;
            if verdict.peak_z_steps < centre - 0.5 * dz {
                verdict.next = Next::ExtendDown(
                    format!(
                        "fitted peak z {:.0} below the centre image z {centre:.0} of a predicted \
                         stack: re-centre",
                        verdict.peak_z_steps
                    ),
                    1,
                );
            }
        }
        if !self.swept
            && let Next::Restart(why, _) | Next::Elsewhere(why) = &verdict.next
        {
            // The prediction missed: the site's ordinary procedure, sweep first.
            self.inform(format!(
                "the stack at the predicted height missed focus ({why}): sweeping after all"
            ));
            self.shots.clear();
            self.centre_z_steps = self.predicted_z_steps;
            self.range_um = self.s.min_sweep_range_um;
            self.sweep_weak = None;
            self.metric = StackMetric::JpegSize;
            return Ok(self.plan_initial_sweep());
        }
        match verdict.next.clone() {
            Next::Accept => {
                self.accept(&verdict)?;
                let peak = verdict.peak_z_steps;
                // The offset belongs to the JPEG sweep (a stain-judged stack measures its bias);
                // a Laplacian site teaches nothing of it, and a weak sweep's error is its own,
                // not an offset the next sweep shares.
                let jpeg = self.metric == StackMetric::JpegSize;
                let learned = Learned {
                    offset_seen_steps: (self.metric != StackMetric::Laplacian
                        && self.sweep_weak.is_none())
                    .then_some(peak - self.sweep_prediction_z_steps),
                    // Measured between the achromatic peak and the stain's accepted one.
                    stain_disagreement_um: self
                        .achromatic_peak_z_steps
                        .map(|a| (a - peak) * self.s.z_step_um),
                    strike_above_focus_steps: self.struck_z_steps.map(|z| z as f64 - peak),
                    focus_stain: (self.metric == StackMetric::Stain).then(|| {
                        self.shots[self.kept()]
                            .iter()
                            .filter_map(|s| s.stain)
                            .fold(f64::MIN, f64::max)
                    }),
                    // A Laplacian site's stack is judged by what a skipped sweep cannot use.
                    prediction_error_steps: self
                        .plane_prediction
                        .filter(|_| self.metric != StackMetric::Laplacian)
                        .map(|p| (peak - p).abs()),
                    focused: (self.at.x_steps, self.at.y_steps, peak),
                    focus_still_bytes: jpeg.then(|| {
                        self.shots[self.kept()]
                            .iter()
                            .map(|s| s.still_size_bytes)
                            .fold(f64::MIN, f64::max)
                    }),
                };
                Ok(self.done(StackOutcome::Accepted, Some(learned)))
            }
            Next::Restart(why, target) => {
                self.decide_note(format!("restart {}: {why}", self.attempt + 1));
                // The focus lies lower than this stack: aim at the target, and on the first
                // restart distrust the learned offset (fall back to the sweep's own estimate).
                let mut next = self.predicted_z_steps.min(target);
                if self.attempt == 0 {
                    next = next.min(self.sweep_prediction_z_steps);
                }
                self.predicted_z_steps = next;
                if let Some(end) = self.restart(|n| format!("no centred stack after {n} restarts"))
                {
                    return Ok(end);
                }
                Ok(self.begin_attempt())
            }
            Next::Elsewhere(why) => self.look_elsewhere(why),
            Next::ExtendDown(why, k) => {
                let bottom = self.shots.first().map_or(self.z_steps, |s| s.z_steps);
                self.start_z_steps = bottom - k as i64 * self.s.stack.dz_steps;
                self.decide_note(format!(
                    "extend downward by {k} to z {}: {why}",
                    self.start_z_steps
                ));
                self.below_left = k;
                self.below.clear();
                self.extensions += 1;
                self.findings.extensions += 1;
                // A reversal: below the new bottom first, so every image is approached from
                // below.
                self.phase = Phase::BelowStart(Purpose::ToNewBottom);
                Ok(Step::MoveTo {
                    z_steps: self.start_z_steps - self.s.approach_margin_steps,
                    purpose: Purpose::BelowNewBottom,
                })
            }
            Next::Extend(why) => {
                let top = self.shots.last().map_or(self.z_steps, |s| s.z_steps);
                let next = top + self.s.stack.dz_steps;
                if next > self.break_z_steps {
                    self.warn(format!(
                        "break height z {} reached while extending: {why}",
                        self.break_z_steps
                    ));
                    self.accept(&verdict)?;
                    return Ok(self.done(StackOutcome::FailsafeTripped, None));
                }
                self.decide_note(format!("extend upward to z {next}: {why}"));
                self.shots.remove(0);
                self.extensions += 1;
                self.findings.extensions += 1;
                Ok(Step::Capture {
                    z_steps: next,
                    moving: true,
                    laplacian: self.wants_laplacian(),
                })
            }
        }
    }

    /// The stain's verdict on a JPEG-judged stack and how far apart (achromatic − stain, µm) the
    /// two peaks lie, when the stain speaks (its sharpness varies over the stack, and not only
    /// by noise) and disagrees by more than the depth of field.
    fn stain_disagrees(&self, verdict: &Verdict) -> Result<Option<(Verdict, f64)>, ProcedureError> {
        if !self.s.improvements.stain_aware || self.metric != StackMetric::JpegSize {
            return Ok(None);
        }
        let Some(stain) = self
            .shots
            .iter()
            .map(|s| s.stain)
            .collect::<Option<Vec<f64>>>()
        else {
            return Ok(None);
        };
        let (lowest, highest) = stain
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        if !(lowest > 0.0 && highest - lowest >= STAIN_MIN_VARIATION * lowest) {
            return Ok(None);
        }
        let shots: Vec<Shot> = self
            .shots
            .iter()
            .zip(&stain)
            .map(|(s, &v)| Shot {
                score: v,
                ..s.clone()
            })
            .collect();
        let evidence = Evidence {
            without_laplacian: true,
            ..Evidence::default()
        };
        let stained = judge(&shots, &self.s, &evidence)?;
        if matches!(stained.next, Next::Elsewhere(_)) {
            // Featureless: the stain cannot be told from its noise here.
            return Ok(None);
        }
        let apart_um = (verdict.peak_z_steps - stained.peak_z_steps) * self.s.z_step_um;
        Ok((apart_um.abs() > self.s.depth_of_field_um).then_some((stained, apart_um)))
    }

    /// Counts a restart and drops the current stack; once `max_restarts` are spent, ends the
    /// site unverified instead, warning `gave_up(max_restarts)`.
    fn restart(&mut self, gave_up: impl FnOnce(u32) -> String) -> Option<Step> {
        self.findings.restarts += 1;
        self.shots.clear();
        if self.attempt >= self.s.max_restarts {
            let text = gave_up(self.s.max_restarts);
            self.warn(text);
            return Some(self.done(StackOutcome::Unverified, None));
        }
        self.attempt += 1;
        None
    }

    /// A stack that shows no focus: restart where other evidence puts focus and no stack has
    /// looked yet (the last site's peak carried here, the sweep's own estimate), else search
    /// the range with the Laplacian, else give up with the reason. Never an acceptance.
    fn look_elsewhere(&mut self, why: String) -> Result<Step, ProcedureError> {
        let looked = |z: f64, tried: &[(i64, i64)]| {
            tried
                .iter()
                .any(|&(lo, hi)| z >= lo as f64 && z <= hi as f64)
        };
        let local = self
            .s
            .improvements
            .surface_prediction
            .then(|| self.memory.predict_next(self.at.x_steps, self.at.y_steps))
            .flatten();
        let candidates = [
            (local, "the last site's fitted peak"),
            (Some(self.sweep_prediction_z_steps), "the sweep's estimate"),
        ];
        let target = candidates
            .into_iter()
            .find_map(|(z, what)| z.filter(|&z| !looked(z, &self.tried)).map(|z| (z, what)));
        if let Some(end) = self.restart(|n| format!("no focus found after {n} restarts: {why}")) {
            return Ok(end);
        }
        if let Some((z, what)) = target {
            self.decide_note(format!(
                "restart {}: {why}; {what} puts focus at z {z:.0}, where no stack has looked",
                self.attempt
            ));
            self.predicted_z_steps = z;
            return Ok(self.begin_attempt());
        }
        if self.s.improvements.sparse_fallback && self.metric == StackMetric::JpegSize {
            self.decide_note(format!(
                "restart {}: {why}; no other estimate of focus is left: searching the range with \
                 the Laplacian",
                self.attempt
            ));
            return Ok(self.start_laplacian_search());
        }
        self.warn(format!("no focus found: {why}"));
        Ok(self.done(StackOutcome::Unverified, None))
    }

    /// Marks the focused image: closest to the fitted peak, or the Laplacian's choice.
    fn accept(&mut self, verdict: &Verdict) -> Result<(), ProcedureError> {
        let peak = verdict.peak_z_steps;
        // Indices below are into the kept images: the final stack.
        let kept = self.kept();
        let closest = kept
            .clone()
            .min_by(|&a, &b| {
                (self.shots[a].z_steps as f64 - peak)
                    .abs()
                    .total_cmp(&(self.shots[b].z_steps as f64 - peak).abs())
            })
            .map_or(0, |k| k - kept.start);
        let mut focused = closest;
        // The Laplacian shares the achromatic bias a stain-judged stack corrects.
        if self.s.improvements.second_opinion && self.metric != StackMetric::Stain {
            let lap: Vec<f64> = self.shots[kept.clone()]
                .iter()
                .map(|s| {
                    s.laplacian.ok_or_else(|| {
                        ProcedureError::Measurement("a still came without its Laplacian".into())
                    })
                })
                .collect::<Result<_, _>>()?;
            if let Some(best) = argmax(&lap)
                && best != closest
            {
                self.decide_note(format!(
                    "second opinion: binned Laplacian prefers image {best} over {closest}"
                ));
                focused = best;
            }
        }
        if let Some(why) = outlier(&self.shots, &verdict.fit) {
            self.warn(why);
        }
        // Sharpest by the stack's own metric: on a sparse sample JPEG size inverts, so its
        // largest still is the least sharp one.
        let finals = &self.shots[kept];
        let scores: Vec<f64> = match self.metric {
            StackMetric::JpegSize => finals.iter().map(|s| s.still_size_bytes).collect(),
            StackMetric::Laplacian | StackMetric::Stain => finals.iter().map(|s| s.score).collect(),
        };
        self.findings.fitted_peak_z_steps = Some(peak);
        self.findings.sharpest_index = argmax(&scores).map(|i| i as u32);
        self.findings.focused_index = Some(focused as u32);
        Ok(())
    }

    fn done(&mut self, outcome: StackOutcome, learned: Option<Learned>) -> Step {
        self.phase = Phase::Done;
        Step::Done(Ending {
            outcome,
            final_records: self.current_records(),
            learned,
        })
    }
}

#[cfg(test)]
mod tests {
    //! Every branch of the machine from observations alone: no simulator, no hardware.

    use super::*;

    /// Focus, steps, in every test.
    const FOCUS_Z_STEPS: f64 = 1_000.0;

    /// A JPEG-size curve: background plus a Gaussian peak of `height` × background, σ in µm.
    fn curve(z_steps: f64, peak_z_steps: f64, height: f64, sigma_um: f64) -> f64 {
        let d_um = (z_steps - peak_z_steps) * NOMINAL_Z_STEP_UM;
        5_000.0 * (1.0 + height * (-(d_um * d_um) / (2.0 * sigma_um * sigma_um)).exp())
    }

    fn sweep(from: i64, to: i64, value: impl Fn(f64) -> f64) -> Sweep {
        let samples = (0..=((to - from) / 20))
            .map(|i| {
                let z = (from + 20 * i) as f64;
                CurveSample {
                    z_steps: z,
                    value: value(z),
                    t_s: i as f64 * 0.04,
                }
            })
            .collect();
        Sweep {
            samples,
            from_z_steps: from,
            to_z_steps: to,
            pace: None,
        }
    }

    fn machine() -> SmartStack {
        machine_with(SmartStackSettings::improved())
    }

    fn machine_with(s: SmartStackSettings) -> SmartStack {
        SmartStack::new(s, 900, SiteMemory::default()).unwrap_or_else(|e| panic!("{e}"))
    }

    fn step(m: &mut SmartStack, o: Observation) -> Step {
        m.decide(o).unwrap_or_else(|e| panic!("{e}"))
    }

    /// Drives a machine from the start to its initial sweep; returns its range and pace.
    fn to_initial_sweep(m: &mut SmartStack) -> (i64, i64, PaceRequest) {
        let Step::MoveTo { z_steps, .. } = step(m, Observation::Started { at: Steps3::z(900) })
        else {
            panic!("below");
        };
        let Step::Sweep {
            from_z_steps,
            to_z_steps,
            pace,
            ..
        } = step(m, Observation::Moved { z_steps })
        else {
            panic!("sweep");
        };
        (from_z_steps, to_z_steps, pace)
    }

    /// Drives a machine from the start to its first stack capture over a blood-smear-like
    /// sweep peaked at focus; returns that step.
    fn to_first_capture(m: &mut SmartStack) -> Step {
        let Step::MoveTo { z_steps, purpose } =
            step(m, Observation::Started { at: Steps3::z(900) })
        else {
            panic!("the site starts by going below the sweep");
        };
        assert_eq!(purpose, Purpose::BelowInitialSweep);
        let Step::Sweep {
            from_z_steps,
            to_z_steps,
            ..
        } = step(m, Observation::Moved { z_steps })
        else {
            panic!("then sweeps");
        };
        // 150 µm centred on 900.
        assert_eq!((from_z_steps, to_z_steps), (-600, 2400));
        let first = sweep(from_z_steps, to_z_steps, |z| {
            curve(z, FOCUS_Z_STEPS, 1.5, 10.0)
        });
        let Step::Sweep {
            from_z_steps,
            to_z_steps,
            purpose,
            ..
        } = step(m, Observation::Swept(first))
        else {
            panic!("then a second curve");
        };
        assert_eq!(purpose, Purpose::SecondCurve);
        let second = sweep(from_z_steps, to_z_steps, |z| {
            curve(z, FOCUS_Z_STEPS, 1.5, 10.0)
        });
        let Step::MoveTo { z_steps, purpose } = step(m, Observation::Swept(second)) else {
            panic!("then to the stack start");
        };
        assert_eq!(purpose, Purpose::ToStackStart);
        // Nine images 10 steps apart centred on focus, 3 steps of undershoot.
        assert!((z_steps - 957).abs() <= 2, "stack start {z_steps}");
        step(m, Observation::Moved { z_steps })
    }

    fn captured(m: &mut SmartStack, z_steps: i64, still: f64) -> Step {
        let record = m.shots.len() + m.findings.retakes as usize + 100;
        step(
            m,
            Observation::Captured(Capture {
                z_steps,
                record,
                still_size_bytes: still,
                preview_size_bytes: curve(z_steps as f64, FOCUS_Z_STEPS, 1.5, 10.0),
                laplacian: Some(still / 1000.0),
                stain: None,
                capture_failure: None,
            }),
        )
    }

    /// Feeds stills whose sizes peak at `peak_z_steps` until the machine asks for something
    /// other than a capture; returns that step.
    fn stack_until_decided(m: &mut SmartStack, first: Step, peak_z_steps: f64) -> Step {
        stack_with(m, first, |z| curve(z, peak_z_steps, 0.8, 1.5))
    }

    #[test]
    fn a_centred_stack_is_accepted_and_teaches_the_next_site() {
        let mut m = machine();
        let first = to_first_capture(&mut m);
        assert!(matches!(
            first,
            Step::Capture {
                moving: false,
                laplacian: true,
                ..
            }
        ));
        let Step::Done(end) = stack_until_decided(&mut m, first, FOCUS_Z_STEPS) else {
            panic!("accepted");
        };
        assert_eq!(end.outcome, StackOutcome::Accepted);
        assert_eq!(end.final_records.len(), 9);
        assert_eq!(m.findings().focused_index, Some(4));
        let learned = end
            .learned
            .unwrap_or_else(|| panic!("an accepted stack teaches"));
        assert!(
            (learned.focused.2 - FOCUS_Z_STEPS).abs() < 3.0,
            "{learned:?}"
        );
        assert!(learned.offset_seen_steps.is_some());
    }

    /// Drives `m` from `first` to its ending, answering moves where asked and captures with
    /// still sizes `jpeg(z)` and stain sharpness `stain(z)`; returns the ending and every note.
    fn run_with_stain(
        m: &mut SmartStack,
        first: Step,
        jpeg: impl Fn(f64) -> f64,
        stain: impl Fn(f64) -> Option<f64>,
    ) -> (Ending, Vec<Note>) {
        let (mut next, mut notes, mut record) = (first, Vec::new(), 100);
        for _ in 0..200 {
            notes.extend(m.take_notes());
            next = match next {
                Step::Capture { z_steps, .. } => {
                    record += 1;
                    let z = z_steps as f64;
                    step(
                        m,
                        Observation::Captured(Capture {
                            z_steps,
                            record,
                            still_size_bytes: jpeg(z),
                            preview_size_bytes: curve(z, FOCUS_Z_STEPS, 1.5, 10.0),
                            laplacian: Some(jpeg(z) / 1000.0),
                            stain: stain(z),
                            capture_failure: None,
                        }),
                    )
                }
                Step::MoveTo { z_steps, .. } => step(m, Observation::Moved { z_steps }),
                Step::Done(end) => {
                    notes.extend(m.take_notes());
                    return (end, notes);
                }
                other => panic!("unexpected {other:?}"),
            };
        }
        panic!("no ending after 200 steps");
    }

    /// A stain-sharpness curve: low background and a narrow peak at `peak_z_steps`.
    fn stain_curve(z_steps: f64, peak_z_steps: f64) -> f64 {
        let d_um = (z_steps - peak_z_steps) * NOMINAL_Z_STEP_UM;
        2.0 + 10.0 * (-(d_um * d_um) / (2.0 * 0.8 * 0.8)).exp()
    }

    #[test]
    fn a_stain_peak_away_from_the_jpeg_peak_re_centres_the_stack_on_the_stain() {
        // Weakly stained cells: JPEG size peaks at FOCUS, the stained structures 3 µm lower.
        let stained_z = FOCUS_Z_STEPS - 60.0;
        let mut m = machine();
        let first = to_first_capture(&mut m);
        let (end, notes) = run_with_stain(
            &mut m,
            first,
            |z| curve(z, FOCUS_Z_STEPS, 0.8, 1.5),
            |z| Some(stain_curve(z, stained_z)),
        );
        assert_eq!(end.outcome, StackOutcome::Accepted, "{notes:?}");
        let peak = m.findings().fitted_peak_z_steps.unwrap_or(f64::NAN);
        assert!((peak - stained_z).abs() < 6.0, "fitted {peak}: {notes:?}");
        assert!(
            notes
                .iter()
                .any(|n| matches!(n, Note::Inform(t) if t.contains("judging by the stain"))),
            "{notes:?}"
        );
        assert!(
            !notes.iter().any(|n| matches!(n, Note::Warn(_))),
            "{notes:?}"
        );
        let learned = end
            .learned
            .unwrap_or_else(|| panic!("accepted stacks teach"));
        let apart = learned.stain_disagreement_um.unwrap_or(f64::NAN);
        assert!((apart - 3.0).abs() < 0.5, "disagreement {apart} µm");
        // The next site is judged by the stain from its first stack.
        let memory = SiteMemory {
            stain_disagreement_um: Some(apart),
            ..SiteMemory::default()
        };
        let mut next = SmartStack::new(SmartStackSettings::improved(), 900, memory)
            .unwrap_or_else(|e| panic!("{e}"));
        let first = to_first_capture(&mut next);
        let (end, notes) = run_with_stain(
            &mut next,
            first,
            |z| curve(z, FOCUS_Z_STEPS, 0.8, 1.5),
            |z| Some(stain_curve(z, stained_z)),
        );
        assert_eq!(end.outcome, StackOutcome::Accepted, "{notes:?}");
        assert!(
            notes
                .iter()
                .any(|n| matches!(n, Note::Inform(t) if t.starts_with("judged by the stain"))),
            "{notes:?}"
        );
    }

    #[test]
    fn the_objective_meeting_the_slide_narrows_the_sweep_and_the_next_sites_stay_below() {
        let mut m = machine();
        let (from, to, _) = to_initial_sweep(&mut m);
        assert_eq!((from, to), (-600, 2400));
        // Struck at 1500 on the way up: the sweep runs again, as long, 10 µm below it.
        let Step::MoveTo { z_steps, purpose } =
            step(&mut m, Observation::Refused { z_steps: 1500 })
        else {
            panic!("below the narrowed sweep");
        };
        assert_eq!(purpose, Purpose::BelowInitialSweep);
        assert!(
            m.take_notes()
                .iter()
                .any(|n| matches!(n, Note::Warn(t) if t.contains("met the slide at z 1500"))),
        );
        let Step::Sweep {
            from_z_steps,
            to_z_steps,
            ..
        } = step(&mut m, Observation::Moved { z_steps })
        else {
            panic!("the narrowed sweep");
        };
        assert_eq!((from_z_steps, to_z_steps), (1300 - 3000, 1300));
        // A second strike at this site fails it.
        assert!(m.decide(Observation::Refused { z_steps: 1290 }).is_err());

        // A site that learned the strike (500 steps above its focus) plans below it.
        let memory = SiteMemory {
            strike_above_focus_steps: Some(500.0),
            ..SiteMemory::default()
        };
        let mut next = SmartStack::new(SmartStackSettings::improved(), 900, memory)
            .unwrap_or_else(|e| panic!("{e}"));
        let (_, top, _) = to_initial_sweep(&mut next);
        assert_eq!(top, 900 + 500 - 200, "within 10 µm of the strike height");
        // The clearance alone caps a sweep too: 20 µm above the start.
        let mut s = SmartStackSettings::improved();
        s.clearance_um = 20.0;
        let mut tight = machine_with(s);
        let (from, top, _) = to_initial_sweep(&mut tight);
        assert_eq!((from, top), (1300 - 3000, 1300));
        // The paper's procedure fails the site instead.
        let mut paper = machine_with(SmartStackSettings::paper());
        to_initial_sweep(&mut paper);
        assert!(
            paper
                .decide(Observation::Refused { z_steps: 1500 })
                .is_err()
        );
    }

    /// A memory of five focused sites on a flat slide at FOCUS whose last `agreeing` sites'
    /// fitted peaks lay within a step of the prediction.
    fn agreeing_memory(agreeing: usize) -> SiteMemory {
        let mut errors = vec![None; 3];
        errors.extend(std::iter::repeat_n(Some(1.0), agreeing));
        SiteMemory {
            focused: vec![
                (0, 0, FOCUS_Z_STEPS),
                (1000, 0, FOCUS_Z_STEPS),
                (0, 1000, FOCUS_Z_STEPS),
                (1000, 1000, FOCUS_Z_STEPS),
                (2000, 1000, FOCUS_Z_STEPS),
            ],
            prediction_errors_steps: errors,
            ..SiteMemory::default()
        }
    }

    /// A machine with [`agreeing_memory`]`(agreeing)`.
    fn agreeing_machine(agreeing: usize) -> SmartStack {
        SmartStack::new(
            SmartStackSettings::improved(),
            900,
            agreeing_memory(agreeing),
        )
        .unwrap_or_else(|e| panic!("{e}"))
    }

    /// Starts a site with the stage at z 1040 (the top of the last site's stack).
    fn start_at_1040(m: &mut SmartStack) -> Step {
        step(
            m,
            Observation::Started {
                at: Steps3::z(1040),
            },
        )
    }

    /// Straight below the predicted stack, then up to its start, with no sweep: returns the
    /// stack start and the first capture.
    fn to_predicted_stack(m: &mut SmartStack) -> (i64, Step) {
        let Step::MoveTo { z_steps, purpose } = start_at_1040(m) else {
            panic!("a move");
        };
        assert_eq!(purpose, Purpose::BelowRestartedStack);
        let Step::MoveTo { z_steps, purpose } = step(m, Observation::Moved { z_steps }) else {
            panic!("to the stack start");
        };
        assert_eq!(purpose, Purpose::ToStackStart);
        (z_steps, step(m, Observation::Moved { z_steps }))
    }

    #[test]
    fn a_site_whose_neighbours_agreed_with_the_prediction_skips_its_sweep() {
        let mut m = agreeing_machine(3);
        let (start, first) = to_predicted_stack(&mut m);
        assert!((start - 957).abs() <= 2, "stack start {start}");
        let (end, notes) = run_with_stain(
            &mut m,
            first,
            |z| curve(z, FOCUS_Z_STEPS, 0.8, 1.5),
            |_| None,
        );
        assert_eq!(end.outcome, StackOutcome::Accepted, "{notes:?}");
        assert!(m.findings().initial_sweep.is_none(), "no sweep was run");
        assert!(
            notes
                .iter()
                .any(|n| matches!(n, Note::Decide(t) if t.contains("no sweep"))),
            "{notes:?}"
        );
        assert_eq!(
            end.learned
                .and_then(|l| l.prediction_error_steps)
                .map(f64::round),
            Some(0.0)
        );
    }

    #[test]
    fn a_predicted_stack_that_misses_sweeps_after_all_and_two_agreeing_sites_are_not_enough() {
        // Focus 200 steps (10 µm) above where the neighbours say: the stack is featureless.
        let mut m = agreeing_machine(3);
        let (_, first) = to_predicted_stack(&mut m);
        let mut next = first;
        while let Step::Capture { z_steps, .. } = next {
            next = captured(&mut m, z_steps, 5_000.0 + (z_steps % 3) as f64);
        }
        assert!(
            m.take_notes()
                .iter()
                .any(|n| matches!(n, Note::Inform(t) if t.contains("sweeping after all"))),
        );
        let Step::MoveTo { purpose, .. } = next else {
            panic!("{next:?}");
        };
        assert_eq!(purpose, Purpose::BelowInitialSweep);
        assert_eq!(m.findings().restarts, 0, "falling back is not a restart");

        let mut two = agreeing_machine(2);
        let Step::MoveTo { purpose, .. } = start_at_1040(&mut two) else {
            panic!("a move");
        };
        assert_eq!(purpose, Purpose::BelowInitialSweep);
    }

    #[test]
    fn a_stain_that_agrees_or_shows_nothing_leaves_the_jpeg_judgement_alone() {
        for stain in [
            (|z| Some(stain_curve(z, FOCUS_Z_STEPS + 4.0))) as fn(f64) -> Option<f64>,
            |_| Some(2.0),
            |_| None,
        ] {
            let mut m = machine();
            let first = to_first_capture(&mut m);
            let (end, notes) =
                run_with_stain(&mut m, first, |z| curve(z, FOCUS_Z_STEPS, 0.8, 1.5), stain);
            assert_eq!(end.outcome, StackOutcome::Accepted);
            assert_eq!(m.metric, StackMetric::JpegSize, "{notes:?}");
            assert_eq!(end.learned.and_then(|l| l.stain_disagreement_um), None);
        }
    }

    #[test]
    fn a_peak_above_the_centre_extends_the_stack_upward_one_image_at_a_time() {
        let mut m = machine();
        let first = to_first_capture(&mut m);
        let mut next = first;
        for _ in 0..9 {
            let Step::Capture { z_steps, .. } = next else {
                panic!("{next:?}");
            };
            next = captured(
                &mut m,
                z_steps,
                curve(z_steps as f64, FOCUS_Z_STEPS + 25.0, 0.8, 1.5),
            );
        }
        let Step::Capture {
            z_steps, moving, ..
        } = next
        else {
            panic!("an extension: {next:?}");
        };
        assert!(moving);
        assert_eq!(z_steps, m.shots[m.shots.len() - 1].z_steps + 10);
        assert!(
            m.take_notes()
                .iter()
                .any(|n| matches!(n, Note::Decide(t) if t.starts_with("extend upward")))
        );
        let Step::Done(end) = stack_until_decided(&mut m, next, FOCUS_Z_STEPS + 25.0) else {
            panic!("then accepted");
        };
        assert_eq!(end.outcome, StackOutcome::Accepted);
        assert!(m.findings().extensions >= 2);
    }

    #[test]
    fn a_peak_just_low_extends_the_stack_downward_from_below_instead_of_restarting() {
        let mut m = machine();
        let first = to_first_capture(&mut m);
        // Two images below the centre: outside the central three.
        let low = FOCUS_Z_STEPS - 20.0;
        let next = stack_until_decided(&mut m, first, low);
        let Step::MoveTo { z_steps, purpose } = next else {
            panic!("{next:?}");
        };
        assert_eq!(purpose, Purpose::BelowNewBottom);
        let bottom = m.shots[0].z_steps;
        let Step::MoveTo { z_steps, purpose } = step(&mut m, Observation::Moved { z_steps }) else {
            panic!("then up to the new bottom");
        };
        assert_eq!(purpose, Purpose::ToNewBottom);
        assert_eq!(z_steps, bottom - 20, "two images below");
        let first_below = step(&mut m, Observation::Moved { z_steps });
        assert!(matches!(first_below, Step::Capture { moving: false, .. }));
        let Step::Done(end) = stack_until_decided(&mut m, first_below, low) else {
            panic!("accepted after the downward extension");
        };
        assert_eq!(end.outcome, StackOutcome::Accepted);
        assert_eq!(m.findings().restarts, 0);
        assert_eq!(m.findings().focused_index, Some(4));
        let z: Vec<i64> = m.shots.iter().map(|s| s.z_steps).collect();
        assert_eq!(z[0], bottom - 20);
        assert!(z.windows(2).all(|w| w[1] - w[0] == 10), "{z:?}");
    }

    /// Feeds stills from `size(z)` until the machine asks for something other than a capture.
    fn stack_with(m: &mut SmartStack, first: Step, size: impl Fn(f64) -> f64) -> Step {
        let mut next = first;
        for _ in 0..60 {
            let Step::Capture { z_steps, .. } = next else {
                return next;
            };
            next = captured(m, z_steps, size(z_steps as f64));
        }
        panic!("the stack never ended");
    }

    #[test]
    fn a_peak_below_the_stack_restarts_it_lower_from_below() {
        let mut m = machine();
        let first = to_first_capture(&mut m);
        // 10 µm below, on the curve's broad flank: sizes fall through the stack.
        let next = stack_with(&mut m, first, |z| curve(z, FOCUS_Z_STEPS - 200.0, 0.8, 6.0));
        let Step::MoveTo { z_steps, purpose } = next else {
            panic!("{next:?}");
        };
        assert_eq!(purpose, Purpose::BelowRestartedStack);
        assert!(z_steps < 900, "{z_steps}");
        assert_eq!(m.findings().restarts, 1);
        assert!(
            m.current_records().is_empty(),
            "the old stack is not the final one"
        );
    }

    #[test]
    fn restarts_are_bounded_and_end_unverified_with_no_stack() {
        let mut m = machine();
        let mut next = to_first_capture(&mut m);
        for _ in 0..20 {
            // Sizes falling through every stack: focus always lower still.
            next = stack_with(&mut m, next, |z| 200_000.0 - 40.0 * z);
            match next {
                Step::MoveTo { z_steps, .. } => {
                    next = step(&mut m, Observation::Moved { z_steps });
                    if let Step::MoveTo { z_steps, .. } = next {
                        next = step(&mut m, Observation::Moved { z_steps });
                    }
                }
                Step::Done(ref end) => {
                    assert_eq!(end.outcome, StackOutcome::Unverified);
                    assert!(end.final_records.is_empty());
                    assert_eq!(m.findings().restarts, m.s.max_restarts + 1);
                    return;
                }
                _ => panic!("{next:?}"),
            }
        }
        panic!("restarts never ended");
    }

    #[test]
    fn sharpness_rising_past_the_break_height_trips_the_failsafe() {
        for (break_above_um, outcome, warning) in [
            (2.0, StackOutcome::FailsafeTripped, "break height"),
            // 15 µm is 30 images above: the 20 extensions run out first.
            (
                15.0,
                StackOutcome::Unverified,
                "gave up after 20 extensions",
            ),
        ] {
            let mut s = SmartStackSettings::improved();
            s.break_above_um = break_above_um;
            let mut m = machine_with(s);
            let mut next = to_first_capture(&mut m);
            let mut notes = Vec::new();
            // Sizes that only ever rise: the peak is always above the top image.
            while let Step::Capture { z_steps, .. } = next {
                next = captured(&mut m, z_steps, 50_000.0 + 40.0 * z_steps as f64);
                notes.extend(m.take_notes());
            }
            let Step::Done(end) = next else {
                panic!("done: {next:?}");
            };
            assert_eq!(end.outcome, outcome);
            assert_eq!(
                end.final_records.len(),
                9,
                "the last stack is kept, flagged"
            );
            assert!(
                notes
                    .iter()
                    .any(|n| matches!(n, Note::Warn(t) if t.starts_with(warning))),
                "{notes:?}"
            );
        }
    }

    #[test]
    fn a_capture_failure_is_retaken_in_place_and_too_many_are_a_camera_fault() {
        let mut m = machine();
        let Step::Capture { z_steps, .. } = to_first_capture(&mut m) else {
            panic!("a capture");
        };
        let line = ReadoutLine {
            row: 3,
            start: 10,
            len: 40,
        };
        let failed = |record| {
            Observation::Captured(Capture {
                z_steps,
                record,
                still_size_bytes: 99_999.0,
                preview_size_bytes: 0.0,
                laplacian: None,
                stain: None,
                capture_failure: Some(line),
            })
        };
        for k in 0..m.s.max_retakes as usize {
            assert!(matches!(step(&mut m, failed(k)), Step::Retake { .. }));
        }
        assert_eq!(m.findings().retakes, m.s.max_retakes);
        assert_eq!(m.findings().rejected.len(), m.s.max_retakes as usize);
        let err = m
            .decide(failed(9))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            err.starts_with("hardware:") && err.contains("capture failures"),
            "{err}"
        );
    }

    #[test]
    fn a_retaken_still_never_enters_the_stack() {
        let mut m = machine();
        let Step::Capture { z_steps, .. } = to_first_capture(&mut m) else {
            panic!("a capture");
        };
        let retake = step(
            &mut m,
            Observation::Captured(Capture {
                z_steps,
                record: 7,
                still_size_bytes: 1e9,
                preview_size_bytes: 0.0,
                laplacian: None,
                stain: None,
                capture_failure: Some(ReadoutLine {
                    row: 1,
                    start: 0,
                    len: 50,
                }),
            }),
        );
        assert!(matches!(retake, Step::Retake { .. }));
        assert!(m.current_records().is_empty());
        let next = captured(
            &mut m,
            z_steps,
            curve(z_steps as f64, FOCUS_Z_STEPS, 0.8, 1.5),
        );
        assert!(matches!(next, Step::Capture { moving: true, .. }));
        assert_eq!(m.shots.len(), 1);
        assert!(!m.current_records().contains(&7));
    }

    #[test]
    fn a_flat_sweep_is_a_field_with_no_sample_decided_at_once() {
        let mut m = machine();
        let (from_z_steps, to_z_steps, _) = to_initial_sweep(&mut m);
        let flat = sweep(from_z_steps, to_z_steps, |z| 1845.0 + (z as i64 % 3) as f64);
        let Step::Done(end) = step(&mut m, Observation::Swept(flat)) else {
            panic!("done after one sweep");
        };
        assert_eq!(end.outcome, StackOutcome::NoSample);
        assert!(end.final_records.is_empty());
        assert!(
            m.take_notes()
                .iter()
                .any(|n| matches!(n, Note::Inform(t) if t.starts_with("no sample in this field")))
        );
    }

    #[test]
    fn an_inverted_sweep_turns_to_the_laplacian_search_and_a_flat_search_is_a_sample_finding() {
        let mut m = machine();
        let (from_z_steps, to_z_steps, _) = to_initial_sweep(&mut m);
        // Sparse beads: a dip at focus.
        let inverted = sweep(from_z_steps, to_z_steps, |z| {
            10_000.0 - 4_000.0 * (-((z - FOCUS_Z_STEPS) * 0.05).powi(2) / 200.0).exp()
        });
        let Step::MoveTo { z_steps, purpose } = step(&mut m, Observation::Swept(inverted)) else {
            panic!("to the search");
        };
        assert_eq!(purpose, Purpose::BelowLaplacianSearch);
        let mut next = step(&mut m, Observation::Moved { z_steps });
        let mut samples = 0;
        while let Step::Sample { z_steps } = next {
            samples += 1;
            next = match m.decide(Observation::Sampled {
                sample: CurveSample {
                    z_steps: z_steps as f64,
                    value: 7.0,
                    t_s: samples as f64,
                },
                z_steps,
            }) {
                Ok(s) => s,
                Err(e) => {
                    let text = e.to_string();
                    assert!(text.starts_with("sample: no focus found"), "{text}");
                    // 150 µm in 2 µm steps.
                    assert_eq!(samples, 76);
                    return;
                }
            };
        }
        panic!("a flat search must end in a sample finding, not {next:?}");
    }

    /// A sweep of `n` samples evenly over `from..to`, peaked at focus.
    fn sparse_sweep(from: i64, to: i64, n: i64) -> Sweep {
        let samples = (0..n)
            .map(|i| {
                let z = (from + (to - from) * i / (n - 1).max(1)) as f64;
                CurveSample {
                    z_steps: z,
                    value: curve(z, FOCUS_Z_STEPS, 1.5, 10.0),
                    t_s: i as f64,
                }
            })
            .collect();
        Sweep {
            samples,
            from_z_steps: from,
            to_z_steps: to,
            pace: None,
        }
    }

    #[test]
    fn a_starved_sweep_is_run_again_slower_once_then_the_laplacian_search_takes_over() {
        let mut m = machine();
        let (from_z_steps, to_z_steps, pace) = to_initial_sweep(&mut m);
        let PaceRequest::Plan {
            rerun: false,
            frames: first_frames,
            peak_width_steps: first_width,
        } = pace
        else {
            panic!("a first sweep is planned: {pace:?}");
        };
        // Four frames over 150 µm: too few to analyse.
        let starved = sparse_sweep(from_z_steps, to_z_steps, 4);
        let Step::MoveTo { z_steps, purpose } = step(&mut m, Observation::Swept(starved)) else {
            panic!("below the re-run");
        };
        assert_eq!(purpose, Purpose::BelowInitialSweep);
        let Step::Sweep {
            from_z_steps: lo,
            to_z_steps: hi,
            pace,
            ..
        } = step(&mut m, Observation::Moved { z_steps })
        else {
            panic!("the re-run");
        };
        // Nothing to centre on: the whole range again, for a narrower peak and more frames.
        assert_eq!((lo, hi), (from_z_steps, to_z_steps));
        let PaceRequest::Plan {
            rerun: true,
            frames,
            peak_width_steps,
        } = pace
        else {
            panic!("a re-run is planned slower: {pace:?}");
        };
        assert!(
            frames > first_frames && peak_width_steps < first_width,
            "{pace:?}"
        );
        assert!(
            m.take_notes()
                .iter()
                .any(|n| matches!(n, Note::Decide(t) if t.contains("again, slower"))),
        );
        // Starved again: the stepwise search, never a failure for lack of frames.
        let Step::MoveTo { purpose, .. } =
            step(&mut m, Observation::Swept(sparse_sweep(lo, hi, 4)))
        else {
            panic!("to the search");
        };
        assert_eq!(purpose, Purpose::BelowLaplacianSearch);
        assert!(
            m.take_notes()
                .iter()
                .any(|n| matches!(n, Note::Decide(t) if t.contains("stepwise Laplacian search"))),
        );
    }

    #[test]
    fn a_sweep_with_a_peak_but_too_few_frames_on_it_is_re_run_around_the_peak() {
        let mut m = machine();
        let (from_z_steps, to_z_steps, _) = to_initial_sweep(&mut m);
        // A narrow peak (σ 2 µm) seen by frames 150 steps apart: one or two above half height.
        let coarse = Sweep {
            samples: (0..=20)
                .map(|i| {
                    let z = (from_z_steps + 150 * i) as f64;
                    CurveSample {
                        z_steps: z,
                        value: curve(z, FOCUS_Z_STEPS, 2.0, 2.0),
                        t_s: i as f64,
                    }
                })
                .collect(),
            from_z_steps,
            to_z_steps,
            pace: None,
        };
        let Step::MoveTo { z_steps, .. } = step(&mut m, Observation::Swept(coarse)) else {
            panic!("below the re-run");
        };
        let Step::Sweep {
            from_z_steps: lo,
            to_z_steps: hi,
            ..
        } = step(&mut m, Observation::Moved { z_steps })
        else {
            panic!("the re-run");
        };
        assert!(
            lo > from_z_steps && hi < to_z_steps && (lo..=hi).contains(&(FOCUS_Z_STEPS as i64)),
            "the re-run narrows to the peak: {lo}..{hi} of {from_z_steps}..{to_z_steps}"
        );
    }

    #[test]
    fn a_faint_peak_is_judged_by_the_laplacian_and_flagged_as_sparse() {
        let mut m = machine();
        let (from_z_steps, to_z_steps, _) = to_initial_sweep(&mut m);
        let faint = |z| curve(z, FOCUS_Z_STEPS, 0.12, 10.0);
        let Step::Sweep {
            from_z_steps: a,
            to_z_steps: b,
            ..
        } = step(
            &mut m,
            Observation::Swept(sweep(from_z_steps, to_z_steps, faint)),
        )
        else {
            panic!("second curve");
        };
        let Step::MoveTo { .. } = step(&mut m, Observation::Swept(sweep(a, b, faint))) else {
            panic!("to the stack");
        };
        assert_eq!(m.metric, StackMetric::Laplacian);
        assert!(m.reference.is_none());
        assert!(
            m.take_notes()
                .iter()
                .any(|n| matches!(n, Note::Inform(t) if t.starts_with("faint JPEG-size peak")))
        );
    }

    #[test]
    fn an_observation_out_of_turn_is_refused() {
        let mut m = machine();
        let err = m
            .decide(Observation::Moved { z_steps: 0 })
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("does not follow"), "{err}");
    }

    #[test]
    fn impossible_settings_are_refused_before_any_step() {
        let mut s = SmartStackSettings::improved();
        s.stack.images = 4;
        let err = SmartStack::new(s, 0, SiteMemory::default())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.starts_with("invalid settings:"), "{err}");
    }
}
