//! The smart stack's settings: the paper's procedure and bloodscan's, with each improvement
//! behind a switch so the evaluation can measure it, and the thresholds its decisions use.

use bloodscan_focus::PeakCriteria;

use crate::procedures::ProcedureError;
use crate::procedures::stack::StackSettings;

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
    /// Check every JPEG-judged stack against the stain's own sharpness (colour only, blind to
    /// the phase term of weakly stained cells); where they disagree by more than the depth of
    /// field, judge by the stain, here and at the next sites.
    pub stain_aware: bool,
    /// Keep every command below the last known focus plus the clearance, and let the
    /// objective meeting the slide narrow the sweep instead of failing the site.
    pub z_envelope: bool,
    /// Skip the sweeps where the last sites' fitted peaks agreed with the focal-surface
    /// prediction (with `surface_prediction`), sweeping only when that stack misses.
    pub skip_sweep: bool,
}

impl Improvements {
    /// The paper's procedure: none of them.
    pub const NONE: Improvements = Improvements {
        carry_offset: false,
        surface_prediction: false,
        second_opinion: false,
        accept_central_three: false,
        sparse_fallback: false,
        stain_aware: false,
        z_envelope: false,
        skip_sweep: false,
    };
    /// All of them.
    pub const ALL: Improvements = Improvements {
        carry_offset: true,
        surface_prediction: true,
        second_opinion: true,
        accept_central_three: true,
        sparse_fallback: true,
        stain_aware: true,
        z_envelope: true,
        skip_sweep: true,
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
    /// The JPEG-size peak's expected width (FWHM), µm: sweeps are paced to put enough preview
    /// frames across it (the paper's ~25 µm on blood at 100×), narrowed to what a sweep shows.
    pub expected_peak_fwhm_um: f64,
    /// The stage's z step as configured, µm: every height in µm here becomes steps with it.
    pub z_step_um: f64,
    /// How far above the last known focus a command may go, µm (with `z_envelope`).
    pub clearance_um: f64,
    /// The objective's depth of field, µm (100×/1.25 oil: 0.55): measures whose peaks differ by
    /// more disagree about focus.
    pub depth_of_field_um: f64,
    /// Highest order of the Chebyshev fit; a stack of few images gets a lower one, so that
    /// every fit keeps [`MIN_RESIDUAL_DOF`] residual degrees of freedom to measure its noise.
    pub fit_order: usize,
    /// The stack's best preview size must rise this fraction of the sweep's peak above background.
    pub min_similarity: f64,
    /// Margin below a target when a reversal is needed before approaching it from below, steps.
    pub approach_margin_steps: i64,
    /// The fewest images a stack is judged over (odd, ≥ 5): a smaller job's stack is its
    /// central images.
    pub min_judged_images: usize,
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
            expected_peak_fwhm_um: 25.0,
            depth_of_field_um: 0.55,
            z_step_um: crate::device::OPENFLEXURE_Z_STEP_UM,
            clearance_um: crate::device::DEFAULT_Z_CLEARANCE_UM,
            fit_order: 4,
            min_similarity: 0.6,
            approach_margin_steps: 400,
            max_retakes: 3,
            min_judged_images: MIN_JUDGED_IMAGES,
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

    /// Refuses impossible settings before anything moves.
    pub fn validate(&self) -> Result<(), ProcedureError> {
        self.stack.validate()?;
        let positive = [
            ("sweep_range_um", self.sweep_range_um),
            ("min_sweep_range_um", self.min_sweep_range_um),
            ("second_range_um", self.second_range_um),
            ("break_above_um", self.break_above_um),
            ("expected_peak_fwhm_um", self.expected_peak_fwhm_um),
            ("depth_of_field_um", self.depth_of_field_um),
            ("z_step_um", self.z_step_um),
            ("clearance_um", self.clearance_um),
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
        if self.min_judged_images < 3 + MIN_RESIDUAL_DOF || self.min_judged_images.is_multiple_of(2)
        {
            return Err(ProcedureError::Invalid(format!(
                "min_judged_images must be odd and at least {}, got {}",
                3 + MIN_RESIDUAL_DOF,
                self.min_judged_images
            )));
        }
        if self.fit_order < 2 {
            return Err(ProcedureError::Invalid(format!(
                "a fit of order {} cannot show a peak (order 2 at least)",
                self.fit_order
            )));
        }
        Ok(())
    }

    /// Images taken and judged per stack: the job's, or `min_judged_images` for a smaller
    /// stack, of which the central `stack.images` are kept.
    pub fn judged_images(&self) -> usize {
        self.stack.images.max(self.min_judged_images)
    }

    /// The fit's order over `images` images: [`Self::fit_order`] at most, and low enough to
    /// leave [`MIN_RESIDUAL_DOF`] degrees of freedom, never below a parabola.
    pub fn fit_order_for(&self, images: usize) -> usize {
        self.fit_order
            .min(images.saturating_sub(1 + MIN_RESIDUAL_DOF))
            .max(2)
    }
}

/// Residual degrees of freedom every stack fit keeps: a fit through as many coefficients as
/// points interpolates noise and always shows a peak (5 images under an order-4 fit did).
pub const MIN_RESIDUAL_DOF: usize = 2;

/// The fewest images a stack is judged over by default: an order-4 fit and two degrees of freedom. A
/// parabola through 5 images cannot tell the in-focus peak from noise: on the default slide the
/// peak is narrower than 5 images of 0.5 µm, its residuals (σ 3.3 kB) hide a 9 kB rise, and 5
/// images of noise on the real server fit it as well. A 3- or 5-image job takes 7 and keeps
/// the central 3 or 5.
pub const MIN_JUDGED_IMAGES: usize = 5 + MIN_RESIDUAL_DOF;

/// Preview JPEG sizes over a 150 µm sweep of an empty slide vary by under 1 %; sparse beads or a
/// lone edge, the sparsest samples, by 10–15 %.
pub(super) const NO_SAMPLE_MAX_SPREAD: f64 = 0.03;

/// A sweep with fewer frames than this across its peak is re-run slower once, then handed to
/// the Laplacian search: the peak test needs three samples at or above half height.
pub(super) const MIN_FRAMES_ACROSS_PEAK: usize = 3;

/// A stack's stain sharpness must vary by this fraction of its lowest value for the stain to
/// speak: stained smears vary by 70 % or more over a 4 µm stack, a clear slide, beads or a
/// neutral edge (no stain) by 10–20 % of noise.
pub(super) const STAIN_MIN_VARIATION: f64 = 0.4;

/// A sweep peak rising less than this fraction above its background is faint: a sparse sample
/// (a blood smear rises 1–3×, beads and a lone edge 5–15 %).
pub(super) const FAINT_PEAK_OF_BACKGROUND: f64 = 0.3;

/// Weight of the local prediction against the sweep's when they agree: the inverse variances of
/// their errors against the true focus (σ ≈ 6 and ≈ 10 steps on the default slide, seeds 1–3).
pub(super) const LOCAL_WEIGHT: f64 = 0.75;

/// The local prediction is trusted over the sweep's when the two agree within this, steps
/// (2 µm): a larger difference means the slide is not where its neighbours say.
pub(super) const SURFACE_AGREES_STEPS: f64 = 40.0;
