//! The scan: an nx × ny grid in snake order, a focus procedure at every site, and the stills
//! kept per a save policy with OpenFlexure-compatible metadata.

use std::fmt;
use std::str::FromStr;

use bloodscan_protocol::{StackDiagnostics, StackOutcome};

use super::{Hardware, MOVE_TIMEOUT_S, ProcedureError, Recorder};
use crate::hardware::{Steps3, Travel};
use crate::metadata::{MetadataError, file_name, image_metadata, with_user_comment};

/// Which stills of a site's final stack are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SavePolicy {
    /// Every image of the final stack.
    All,
    /// The focused image and `plus_minus` either side.
    Focused {
        /// Images kept either side of the focused one.
        plus_minus: u32,
    },
}

impl fmt::Display for SavePolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SavePolicy::All => f.write_str("all"),
            SavePolicy::Focused { plus_minus: 0 } => f.write_str("focused"),
            SavePolicy::Focused { plus_minus } => write!(f, "focused:{plus_minus}"),
        }
    }
}

impl FromStr for SavePolicy {
    type Err = ProcedureError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad =
            || ProcedureError::Invalid(format!("save policy `{s}`: use all, focused or focused:K"));
        match s.split_once(':') {
            None if s == "all" => Ok(SavePolicy::All),
            None if s == "focused" => Ok(SavePolicy::Focused { plus_minus: 0 }),
            Some(("focused", k)) => k
                .parse()
                .map(|plus_minus| SavePolicy::Focused { plus_minus })
                .map_err(|_| bad()),
            _ => Err(bad()),
        }
    }
}

/// The grid of a scan.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanPlan {
    /// Sites across.
    pub nx: u32,
    /// Sites down.
    pub ny: u32,
    /// Fraction of the field shared by neighbours (OpenFlexure uses 0.35–0.45).
    pub overlap: f64,
    /// Field of view at the sample, µm (width, height).
    pub fov_um: (f64, f64),
    /// x/y movement per step, µm.
    pub xy_step_um: f64,
    /// Grid centre, steps (z is the first site's starting height).
    pub centre: Steps3,
}

pub use bloodscan_protocol::MAX_SITES;

impl ScanPlan {
    /// The sites in snake order (odd rows reversed), checked against the travel before any motion.
    pub fn sites(&self, travel: &Travel) -> Result<Vec<Steps3>, ProcedureError> {
        if self.nx == 0 || self.ny == 0 || self.nx.saturating_mul(self.ny) > MAX_SITES {
            return Err(ProcedureError::Invalid(format!(
                "a scan needs 1–{MAX_SITES} sites, got {} × {}",
                self.nx, self.ny
            )));
        }
        if !(0.0..0.95).contains(&self.overlap) {
            return Err(ProcedureError::Invalid(format!(
                "overlap must lie in [0, 0.95), got {}",
                self.overlap
            )));
        }
        if !(self.xy_step_um > 0.0 && self.fov_um.0 > 0.0 && self.fov_um.1 > 0.0) {
            return Err(ProcedureError::Invalid(
                "field of view and step size must be positive".into(),
            ));
        }
        let step = |fov: f64| (fov * (1.0 - self.overlap) / self.xy_step_um).round() as i64;
        let (sx, sy) = (step(self.fov_um.0), step(self.fov_um.1));
        let (ox, oy) = (
            self.centre.x_steps - sx * (self.nx as i64 - 1) / 2,
            self.centre.y_steps - sy * (self.ny as i64 - 1) / 2,
        );
        let mut out = Vec::with_capacity((self.nx * self.ny) as usize);
        for row in 0..self.ny as i64 {
            for k in 0..self.nx as i64 {
                let col = if row % 2 == 1 {
                    self.nx as i64 - 1 - k
                } else {
                    k
                };
                let p = Steps3::new(ox + col * sx, oy + row * sy, self.centre.z_steps);
                if let Some(axis) = travel.violation(p) {
                    return Err(ProcedureError::Invalid(format!(
                        "a {} × {} scan at {:.0} % overlap leaves the {axis} travel (site {p})",
                        self.nx,
                        self.ny,
                        self.overlap * 100.0
                    )));
                }
                out.push(p);
            }
        }
        Ok(out)
    }

    /// OpenFlexure's camera-stage mapping for images `width` pixels wide, in matrix
    /// coordinates: `[dy, dx] · M` is the stage displacement in steps.
    pub fn image_to_stage(&self, width: u32) -> [[f64; 2]; 2] {
        let s = self.fov_um.0 / f64::from(width.max(1)) / self.xy_step_um;
        [[0.0, s], [s, 0.0]]
    }
}

/// A focus procedure run at each site: returns its record and the final stack's stills.
pub trait SiteFocus {
    /// The method's name, as diagnostics record it.
    fn method(&self) -> &str;

    /// Focuses at the current x/y starting around `centre_z`.
    fn focus(&mut self, hw: &mut Hardware<'_>, centre_z: i64) -> (StackDiagnostics, Vec<Vec<u8>>);
}

/// What one site produced.
#[derive(Debug, Clone)]
pub struct SiteResult {
    /// Site number in scan order.
    pub index: usize,
    /// Where it is (z: the height the procedure started around).
    pub position: Steps3,
    /// The procedure's record.
    pub diagnostics: StackDiagnostics,
    /// The final stack's stills, lowest first.
    pub stills: Vec<Vec<u8>>,
}

impl SiteResult {
    /// Where the next site's focus search should centre: the fitted peak, else the focused image.
    pub fn next_z(&self) -> Option<i64> {
        let d = &self.diagnostics;
        if let Some(peak) = d.fitted_peak_z_steps {
            return Some(peak.round() as i64);
        }
        d.focused_z_steps()
    }
}

/// Runs `focus` at `sites[start..]` in order, handing each result to `on_site`, which may stop
/// the scan by returning `Ok(false)`. Returns the number of sites done.
pub fn run_scan<E: From<ProcedureError>>(
    hw: &mut Hardware<'_>,
    sites: &[Steps3],
    start: usize,
    mut z: i64,
    focus: &mut dyn SiteFocus,
    mut on_site: impl FnMut(SiteResult) -> Result<bool, E>,
) -> Result<usize, E> {
    let (mut done, mut failed_in_a_row) = (0, 0);
    for (index, &site) in sites.iter().enumerate().skip(start) {
        let position = Steps3::new(site.x_steps, site.y_steps, z);
        let (diagnostics, stills) = match hw.stage.move_to(position, MOVE_TIMEOUT_S) {
            Ok(_) => focus.focus(hw, z),
            // The site is recorded as failed like any other, with the reason.
            Err(e) => {
                let rec = Recorder::new(focus.method(), hw.clock);
                let e = ProcedureError::from(e);
                (rec.fail(hw.clock, &e), Vec::new())
            }
        };
        let failed = diagnostics.outcome == StackOutcome::Failed;
        let reason = diagnostics.error.clone().unwrap_or_default();
        if failed {
            // Whatever failed, nothing may keep moving: a broken link can leave a move running.
            halt(hw);
            failed_in_a_row += 1;
        } else {
            failed_in_a_row = 0;
        }
        let result = SiteResult {
            index,
            position,
            diagnostics,
            stills,
        };
        // Carry focus forward: the stack's peak, else where a successful procedure left the
        // stage (an autofocus), never the height a failed site or a failsafe stopped at.
        let usable = !matches!(
            result.diagnostics.outcome,
            StackOutcome::Failed | StackOutcome::FailsafeTripped
        );
        if let Some(next) = result.next_z() {
            z = next;
        } else if usable {
            z = hw.stage.position().map_err(ProcedureError::from)?.z_steps;
        }
        done += 1;
        if !on_site(result)? {
            break;
        }
        if failed_in_a_row >= MAX_FAILED_SITES_IN_A_ROW {
            return Err(ProcedureError::GaveUp(format!(
                "{failed_in_a_row} sites in a row failed; the last: {reason}"
            ))
            .into());
        }
    }
    Ok(done)
}

/// Failed sites in a row after which a scan stops: a glitch costs a site, a dead device the
/// rest of the scan (each failed site is stored with its reason either way).
pub const MAX_FAILED_SITES_IN_A_ROW: u32 = 3;

/// Stops the stage, best effort (the failure that led here is the one reported).
fn halt(hw: &mut Hardware<'_>) {
    if let Err(e) = hw.stage.stop() {
        tracing::warn!(error = %e, "could not stop the stage after a failure");
    }
}

/// One image to store: its OpenFlexure file name and JPEG bytes with metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct KeptImage {
    /// `x_y_z.jpeg`.
    pub name: String,
    /// JPEG with the EXIF UserComment.
    pub jpeg: Vec<u8>,
    /// Position in the final stack.
    pub stack_index: u32,
    /// Whether it is the focused image.
    pub focused: bool,
}

/// The stills of `site` that `policy` keeps, each tagged with OpenFlexure metadata.
pub fn kept_images(
    site: &SiteResult,
    policy: SavePolicy,
    plan: &ScanPlan,
    width: u32,
    height: u32,
) -> Result<Vec<KeptImage>, MetadataError> {
    let d = &site.diagnostics;
    let finals: Vec<i64> = d
        .final_indices()
        .into_iter()
        .map(|k| d.stack[k].z_steps)
        .collect();
    let focused = d.focused_index.map(|f| f as usize);
    let keep = |i: usize| match (policy, focused) {
        (SavePolicy::All, _) => true,
        (SavePolicy::Focused { plus_minus }, Some(f)) => i.abs_diff(f) <= plus_minus as usize,
        (SavePolicy::Focused { .. }, None) => false,
    };
    let matrix = plan.image_to_stage(width);
    site.stills
        .iter()
        .enumerate()
        .filter(|(i, _)| keep(*i))
        .map(|(i, jpeg)| {
            let z = finals.get(i).copied().unwrap_or(site.position.z_steps);
            let p = Steps3::new(site.position.x_steps, site.position.y_steps, z);
            let extra = serde_json::json!({
                "site": site.index,
                "stack_index": i,
                "focused": focused == Some(i),
                "method": d.method,
                "outcome": d.outcome,
            });
            let meta = image_metadata(p, matrix, (width, height), extra);
            Ok(KeptImage {
                name: file_name(p),
                jpeg: with_user_comment(jpeg, &meta)?,
                stack_index: i as u32,
                focused: focused == Some(i),
            })
        })
        .collect()
}
