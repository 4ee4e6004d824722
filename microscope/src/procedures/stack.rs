//! Stack settings shared by every method, and the plain stack that produced the paper's
//! historical data: autofocus, then images upward from below at a fixed step, unverified.

use bloodscan_protocol::{StackDiagnostics, StackOutcome};

use super::autofocus::{FastAutofocus, fast_autofocus};
use super::scan::TakenStill;
use super::{Hardware, ProcedureError, Recorder, capture, move_z};
use crate::hardware::Resolution;

/// The z-stack itself.
#[derive(Debug, Clone, PartialEq)]
pub struct StackSettings {
    /// Images in the stack: odd, at least 3.
    pub images: usize,
    /// Spacing, steps (10 steps = the paper's 0.5 µm).
    pub dz_steps: i64,
    /// Resolution of the stills kept.
    pub resolution: Resolution,
    /// Wait after each step before capturing, s.
    pub settle_s: f64,
}

impl Default for StackSettings {
    fn default() -> Self {
        Self {
            images: 9,
            dz_steps: 10,
            resolution: Resolution::DOWNSAMPLED,
            settle_s: 0.1,
        }
    }
}

impl StackSettings {
    /// Rejects impossible stacks before anything moves.
    pub fn validate(&self) -> Result<(), ProcedureError> {
        if self.images < 3 || self.images.is_multiple_of(2) {
            return Err(ProcedureError::Invalid(format!(
                "a stack needs an odd number ≥ 3 of images, got {}",
                self.images
            )));
        }
        if self.dz_steps <= 0 {
            return Err(ProcedureError::Invalid(format!(
                "stack dz must be positive, got {} steps",
                self.dz_steps
            )));
        }
        if !(self.settle_s.is_finite() && self.settle_s >= 0.0) {
            return Err(ProcedureError::Invalid("settle time must be ≥ 0".into()));
        }
        Ok(())
    }
}

/// Index of the largest value (first of ties).
pub fn argmax(values: &[f64]) -> Option<usize> {
    (0..values.len()).max_by(|&a, &b| values[a].total_cmp(&values[b]).then(b.cmp(&a)))
}

/// OpenFlexure's software backlash compensation: a move approaches its target from this far below.
pub const OPENFLEXURE_BACKLASH_STEPS: i64 = 256;

/// The historical procedure: fast autofocus, then `images` upward at dz from half a stack
/// below, every move approached from below as OpenFlexure's software backlash compensation
/// does. Nothing is verified; the centre image is the one used. Returns the record and stills.
pub fn plain_stack(
    hw: &mut Hardware<'_>,
    s: &StackSettings,
    af: &FastAutofocus,
) -> (StackDiagnostics, Vec<TakenStill>) {
    let mut rec = Recorder::new("plain", hw.clock);
    let mut stills = Vec::new();
    let result = (|| -> Result<(), ProcedureError> {
        s.validate()?;
        let focus = fast_autofocus(hw, &mut rec, af)?;
        let half = (s.images as i64 - 1) / 2;
        let start = focus - half * s.dz_steps;
        move_z(
            hw,
            &mut rec,
            start - OPENFLEXURE_BACKLASH_STEPS,
            "plain stack: below the start (backlash compensation)",
        )?;
        move_z(hw, &mut rec, start, "plain stack: up to the stack start")?;
        for i in 0..s.images as i64 {
            if i > 0 {
                move_z(hw, &mut rec, start + i * s.dz_steps, "plain stack: step up")?;
            }
            hw.clock.sleep(s.settle_s);
            let still = capture(hw, &mut rec, s.resolution)?;
            stills.push(TakenStill {
                record: still.record,
                jpeg: still.jpeg,
            });
        }
        Ok(())
    })();
    match result {
        Ok(()) => {
            let sizes: Vec<f64> = rec
                .diag()
                .stack
                .iter()
                .map(|i| i.jpeg_size_bytes as f64)
                .collect();
            rec.diag().sharpest_index = argmax(&sizes).map(|i| i as u32);
            rec.diag().focused_index = Some((s.images / 2) as u32);
            rec.warn("plain stack: not verified (no sharpness check)");
            (rec.finish(hw.clock, StackOutcome::Unverified), stills)
        }
        Err(e) => (rec.fail(hw.clock, &e), stills),
    }
}
