//! The per-stack focus diagnostics record: every measurement and decision of one site's focus
//! procedure, as stored by the server and read by reviewers.

use serde::{Deserialize, Serialize};

/// A capture's place in [`StackDiagnostics::stack`]: every capture of the site, retakes and
/// dropped images included (`stack_index` on the wire and in the database).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct RecordIx(pub u32);

/// An image's place in the final stack, 0 = lowest (what `focused_index` and `sharpest_index`
/// count, and `final_index` in each JPEG's metadata).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct FinalIx(pub u32);

impl RecordIx {
    /// As an index into `stack`.
    pub fn get(self) -> usize {
        self.0 as usize
    }

    /// The record at `k` of `stack`, if `k` fits the wire's u32.
    pub fn from_usize(k: usize) -> Option<Self> {
        u32::try_from(k).ok().map(Self)
    }
}

impl FinalIx {
    /// As an index into the final stack.
    pub fn get(self) -> usize {
        self.0 as usize
    }

    /// The final image at `k`, if `k` fits the wire's u32.
    pub fn from_usize(k: usize) -> Option<Self> {
        u32::try_from(k).ok().map(Self)
    }
}

impl std::fmt::Display for RecordIx {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "record {}", self.0)
    }
}

/// One sample of a focus curve, in the stage's own units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct CurveSample {
    /// Stage z the sample is attributed to, steps (interpolated in time during a sweep).
    pub z_steps: f64,
    /// Metric value (bytes for JPEG size).
    pub value: f64,
    /// When it was taken, s on the procedure clock.
    pub t_s: f64,
}

/// A measured focus curve and what the peak test made of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct CurveRecord {
    /// What it was (e.g. "initial sweep", "second curve").
    pub label: String,
    /// Metric name (kebab-case, as `bloodscan-focus`).
    pub metric: String,
    /// Commanded start and end of the sweep, steps.
    pub from_z_steps: i64,
    /// Commanded end, steps.
    pub to_z_steps: i64,
    /// The samples in the order taken.
    pub samples: Vec<CurveSample>,
    /// Refined peak position, steps, if the curve has one.
    pub peak_z_steps: Option<f64>,
    /// Full width at half height, µm.
    pub fwhm_um: Option<f64>,
    /// The tall-narrow-peak verdict, in words.
    pub verdict: String,
    /// True when the verdict is a clear peak.
    pub clear: bool,
    /// How a sweep was paced and what the preview stream gave it (absent for a stepwise search
    /// and in records from before pacing).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pace: Option<SweepPace>,
}

/// How a sweep was paced for the preview stream it had, and what the stream gave it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SweepPace {
    /// The preview rate the sweep was planned for, Hz (measured before it; absent if unknown).
    pub planned_rate_hz: Option<f64>,
    /// Frames per second the sweep actually received.
    pub frame_rate_hz: f64,
    /// Its speed over the whole range, µm/s (nominal step), stops included.
    pub speed_um_per_s: f64,
    /// Moves it was made of: 1 is one continuous move; more stop for a frame at rest between.
    pub segments: u32,
    /// Frames that fell within the peak's width (or the expected width, without a peak).
    pub frames_across_peak: u32,
    /// Whether this is the slower re-run of a sweep that got too few frames.
    pub rerun: bool,
}

/// The stage's z step as configured, and as the JPEG-size peak's width implies it: the peak's
/// expected width in µm over its measured width in steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ZStepCheck {
    /// The step the agent is configured with, µm.
    pub configured_um: f64,
    /// The step the peak's width implies, µm.
    pub implied_um: f64,
    /// The measured peak width, steps.
    pub peak_fwhm_steps: f64,
    /// Whether the two differ beyond what slides and objectives do (then a warning says so).
    pub suspect: bool,
}

/// Where a site's focus procedure spent its time, s on the procedure clock.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct TimeSpent {
    /// Sweeps and the stepwise Laplacian search, with their approach to the start.
    pub sweeps_s: f64,
    /// Stills: each stack image's step up, settle, capture and the preview frame after it.
    pub stills_s: f64,
    /// Other z moves: below a range, to the stack start, reversals.
    pub z_moves_s: f64,
    /// Deciding: the procedure's own computation (modelled as none on the simulator's clock).
    pub decisions_s: f64,
}

/// One image of a z-stack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StackImage {
    /// Reported stage z when captured, steps.
    pub z_steps: i64,
    /// Its JPEG size (the stack's sharpness), bytes.
    pub jpeg_size_bytes: u64,
    /// Capture time, s on the procedure clock.
    pub t_s: f64,
    /// Still in the final stack (false once dropped by an extension or a restart).
    pub in_final_stack: bool,
    /// Why the still was set aside and taken again (a capture failure), if it was.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rejected: Option<String>,
}

/// The Chebyshev fit over the final stack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct FitRecord {
    /// Series order.
    pub order: u32,
    /// Coefficients of T₀…Tₙ over z mapped to [−1, 1].
    pub coefficients: Vec<f64>,
    /// Fitted z range, steps.
    pub z_min_steps: f64,
    /// Fitted z range, steps.
    pub z_max_steps: f64,
    /// Turning points inside the range, steps, with "max"/"min".
    #[cfg_attr(feature = "openapi", schema(schema_with = crate::api::schemas::turning_points))]
    pub turning_points: Vec<(f64, String)>,
    /// Where the fit is highest, steps.
    pub peak_z_steps: f64,
    /// Whether that maximum is a turning point inside the range.
    pub peak_interior: bool,
    /// Mean slope from the low end up to the maximum, bytes per step.
    pub approach_gradient: Option<f64>,
    /// Mean slope from the maximum to the high end, bytes per step.
    pub regression_gradient: Option<f64>,
    /// RMS residual, bytes.
    pub residual_rms: f64,
}

/// A commanded stage move.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct MoveRecord {
    /// When it was commanded, s.
    pub t_s: f64,
    /// Reported z before, steps.
    pub from_z_steps: i64,
    /// Commanded z, steps.
    pub to_z_steps: i64,
    /// Why.
    pub purpose: String,
}

/// A decision the procedure took, in words, with its time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Decision {
    /// When, s.
    pub t_s: f64,
    /// What and why.
    pub text: String,
}

/// How a site's focus procedure ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum StackOutcome {
    /// The stack passed its criteria; `focused_index` is the image to use.
    Accepted,
    /// Criteria not met within the allowed restarts and extensions; the best stack is kept, flagged.
    Unverified,
    /// The break height was reached; the procedure stopped.
    FailsafeTripped,
    /// A capture or stage error ended the site.
    Failed,
    /// Nothing to focus on in this field (a finding about the slide, not a fault).
    NoSample,
}

impl StackOutcome {
    /// Every outcome, in the order above.
    pub const ALL: [StackOutcome; 5] = [
        StackOutcome::Accepted,
        StackOutcome::Unverified,
        StackOutcome::FailsafeTripped,
        StackOutcome::Failed,
        StackOutcome::NoSample,
    ];

    /// Its stored and wire name (`accepted`, `unverified`, `failsafe_tripped`, `failed`,
    /// `no_sample`).
    pub fn as_str(self) -> &'static str {
        match self {
            StackOutcome::Accepted => "accepted",
            StackOutcome::Unverified => "unverified",
            StackOutcome::FailsafeTripped => "failsafe_tripped",
            StackOutcome::Failed => "failed",
            StackOutcome::NoSample => "no_sample",
        }
    }
}

/// Everything one site's focus procedure measured and decided.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StackDiagnostics {
    /// Procedure name (e.g. "smart", "smart-paper", "plain").
    pub method: String,
    /// How it ended.
    pub outcome: StackOutcome,
    /// Index in the final stack of the image marked as focused.
    pub focused_index: Option<u32>,
    /// Index in the final stack of the sharpest image by the stack's metric (JPEG size, or the
    /// binned Laplacian where a sparse sample inverts JPEG size).
    pub sharpest_index: Option<u32>,
    /// Peak of the fit, steps.
    pub fitted_peak_z_steps: Option<f64>,
    /// The initial sweep.
    pub initial_sweep: Option<CurveRecord>,
    /// The second, shorter curve.
    pub second_curve: Option<CurveRecord>,
    /// Lag of the second curve behind the first, steps (backlash and unexpected shift).
    pub lag_steps: Option<f64>,
    /// Every image captured, in order.
    pub stack: Vec<StackImage>,
    /// The fit over the final stack.
    pub fit: Option<FitRecord>,
    /// Every move.
    pub moves: Vec<MoveRecord>,
    /// Every decision.
    pub decisions: Vec<Decision>,
    /// Restarts of the stack.
    pub restarts: u32,
    /// Upward extensions of the stack.
    pub extensions: u32,
    /// Stills taken again because the first carried a capture failure.
    #[serde(default)]
    pub retakes: u32,
    /// Warnings for reviewers: doubt about the chosen image (an unverified or failsafe stack,
    /// measures that disagree and were not reconciled, an outlier, a suspected hardware fault).
    /// Only these flag a stack.
    pub warnings: Vec<String>,
    /// Notes for reviewers: what the procedure chose and why it is still sure (a stack judged by
    /// the Laplacian or the stain, a lag assumed, a slower re-run); they never flag a stack.
    #[serde(default)]
    pub notes: Vec<String>,
    /// The stage's z step as configured against the one a full sweep's peak width implies
    /// (absent until a sweep has measured it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_step: Option<ZStepCheck>,
    /// Where the procedure's modelled time went (absent for procedures that do not say).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_spent: Option<TimeSpent>,
    /// The stills' pixel size at the sample, µm (the field of view over the still's width, from
    /// the microscope's optics): a slide's scale bar and its OME-TIFF's physical size.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_size_um: Option<f64>,
    /// The stills' field of view at the sample, width and height, µm (a scan's area).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field_of_view_um: Option<[f64; 2]>,
    /// Modelled (procedure-clock) duration, s.
    pub modelled_s: f64,
    /// Wall-clock duration of the computation, s.
    pub wall_s: f64,
    /// Error text when the outcome is `failed`.
    pub error: Option<String>,
}

impl StackDiagnostics {
    /// A record of `method` with `outcome` and nothing measured yet (a procedure fills it in).
    pub fn empty(method: &str, outcome: StackOutcome) -> Self {
        StackDiagnostics {
            method: method.to_string(),
            outcome,
            focused_index: None,
            sharpest_index: None,
            fitted_peak_z_steps: None,
            initial_sweep: None,
            second_curve: None,
            lag_steps: None,
            stack: Vec::new(),
            fit: None,
            moves: Vec::new(),
            decisions: Vec::new(),
            restarts: 0,
            extensions: 0,
            retakes: 0,
            warnings: Vec::new(),
            notes: Vec::new(),
            z_step: None,
            time_spent: None,
            pixel_size_um: None,
            field_of_view_um: None,
            modelled_s: 0.0,
            wall_s: 0.0,
            error: None,
        }
    }

    /// The records of the final stack, lowest first (by reported z; capture order breaks ties):
    /// position `FinalIx(i)` holds record `final_indices()[i]`. A stack extended downward holds
    /// images captured last at its bottom.
    pub fn final_indices(&self) -> Vec<RecordIx> {
        let mut finals: Vec<usize> = (0..self.stack.len())
            .filter(|&k| self.stack[k].in_final_stack)
            .collect();
        finals.sort_by_key(|&k| self.stack[k].z_steps);
        finals
            .into_iter()
            .filter_map(RecordIx::from_usize)
            .collect()
    }

    /// The final-stack position of `record`, if it is in the final stack.
    pub fn final_of(&self, record: RecordIx) -> Option<FinalIx> {
        let i = self.final_indices().iter().position(|&r| r == record)?;
        FinalIx::from_usize(i)
    }

    /// The record of the focused image (`focused_index` counts the final stack only).
    pub fn focused_record(&self) -> Option<RecordIx> {
        let f = self.focused_index? as usize;
        self.final_indices().get(f).copied()
    }

    /// The capture a record names, if the record is in range.
    pub fn record(&self, record: RecordIx) -> Option<&StackImage> {
        self.stack.get(record.get())
    }

    /// Reported z of the focused image, steps.
    pub fn focused_z_steps(&self) -> Option<i64> {
        self.focused_record()
            .and_then(|k| self.record(k))
            .map(|image| image.z_steps)
    }
}
