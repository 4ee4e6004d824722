//! The scan: an nx × ny grid in snake order, a focus procedure at every site, and the stills
//! kept per a save policy with OpenFlexure-compatible metadata.

pub use bloodscan_protocol::SavePolicy;
use bloodscan_protocol::{FinalIx, RecordIx, StackDiagnostics, StackOutcome};

use super::sink::{Flow, SiteSink};
use super::{Hardware, MOVE_TIMEOUT_S, ProcedureError, Recorder};
use crate::hardware::{Steps3, Travel};
use crate::metadata::{MetadataError, file_name, image_metadata, with_user_comment};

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

    /// Focuses at the current x/y starting around `centre_z_steps`.
    fn focus(
        &mut self,
        hw: &mut Hardware<'_>,
        centre_z_steps: i64,
    ) -> (StackDiagnostics, Vec<TakenStill>);
}

/// A still of the final stack with the capture it is recorded as: stills are matched to their
/// records by record, never by position.
#[derive(Debug, Clone, PartialEq)]
pub struct TakenStill {
    /// Its record in the site's diagnostics.
    pub record: RecordIx,
    /// The JPEG as the camera gave it.
    pub jpeg: Vec<u8>,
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
    /// The final stack's stills, each with its record.
    pub stills: Vec<TakenStill>,
}

impl SiteResult {
    /// Where the next site's focus search should centre: the fitted peak, else the focused image.
    pub fn next_z_steps(&self) -> Option<i64> {
        let d = &self.diagnostics;
        if let Some(peak) = d.fitted_peak_z_steps {
            return Some(peak.round() as i64);
        }
        d.focused_z_steps()
    }
}

/// How a scan's loop ended without an error.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanEnd {
    /// Sites done in this run.
    pub sites_done: usize,
    /// Why a sink stopped the scan early, if one did.
    pub stopped: Option<String>,
}

/// Runs `focus` at `sites[start..]` in order, handing each result to `sink`, which may stop the
/// scan with [`Flow::Stop`] (a job's rule on failed sites in a row is a sink: an evaluation
/// runs every site whatever their outcomes).
pub fn run_scan<S>(
    hw: &mut Hardware<'_>,
    sites: &[Steps3],
    start: usize,
    z_steps: i64,
    focus: &mut dyn SiteFocus,
    sink: &mut S,
) -> Result<ScanEnd, S::Error>
where
    S: SiteSink<SiteResult> + ?Sized,
    S::Error: From<ProcedureError>,
{
    let visit: Vec<usize> = (start..sites.len()).collect();
    run_sites(hw, sites, &visit, z_steps, focus, sink)
}

/// Runs `focus` at the sites `visit` names (indices into `sites`, in the order given; a rescan's
/// marked fields, or what a resumed scan has still to do), as [`run_scan`] does; an index past
/// the grid is skipped.
pub fn run_sites<S>(
    hw: &mut Hardware<'_>,
    sites: &[Steps3],
    visit: &[usize],
    mut z_steps: i64,
    focus: &mut dyn SiteFocus,
    sink: &mut S,
) -> Result<ScanEnd, S::Error>
where
    S: SiteSink<SiteResult> + ?Sized,
    S::Error: From<ProcedureError>,
{
    let mut done = 0;
    for (index, &site) in visit
        .iter()
        .filter_map(|&i| sites.get(i).map(|site| (i, site)))
    {
        let position = Steps3::new(site.x_steps, site.y_steps, z_steps);
        let (diagnostics, stills) = match hw.stage.move_to(position, MOVE_TIMEOUT_S) {
            Ok(_) => focus.focus(hw, z_steps),
            // The site is recorded as failed like any other, with the reason.
            Err(e) => {
                let rec = Recorder::new(focus.method(), hw.clock);
                let e = ProcedureError::from(e);
                (rec.fail(hw.clock, &e), Vec::new())
            }
        };
        if diagnostics.outcome == StackOutcome::Failed {
            // Whatever failed, nothing may keep moving: a broken link can leave a move running.
            halt(hw);
        }
        let result = SiteResult {
            index,
            position,
            diagnostics,
            stills,
        };
        // Carry focus forward: the stack's peak, else where a successful procedure left the
        // stage (an autofocus), never the height a failed site, a failsafe or an empty field's
        // search stopped at.
        let usable = !matches!(
            result.diagnostics.outcome,
            StackOutcome::Failed | StackOutcome::FailsafeTripped | StackOutcome::NoSample
        );
        if let Some(next) = result.next_z_steps() {
            z_steps = next;
        } else if usable {
            z_steps = hw.stage.position().map_err(ProcedureError::from)?.z_steps;
        }
        done += 1;
        if let Flow::Stop(reason) = sink.site(&result)? {
            return Ok(ScanEnd {
                sites_done: done,
                stopped: Some(reason),
            });
        }
    }
    Ok(ScanEnd {
        sites_done: done,
        stopped: None,
    })
}

/// Failed sites in a row after which a job's scan stops by default: a glitch costs a site, a
/// dead device the rest of the scan (each failed site is stored with its reason either way).
pub use bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW;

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
    /// Its position in the final stack (0 = lowest).
    pub final_index: FinalIx,
    /// Its record in `diagnostics.stack` (every capture of the site, retakes included).
    pub record_index: RecordIx,
    /// Its height, steps.
    pub z_steps: i64,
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
    let focused = d.focused_index.map(|f| f as usize);
    let matrix = plan.image_to_stage(width);
    let mut kept = Vec::with_capacity(site.stills.len());
    for still in &site.stills {
        // A still whose record is not in the final stack (a procedure's bug) is not kept: its
        // place, height and focus would be guesses.
        let (Some(final_index), Some(image)) = (d.final_of(still.record), d.record(still.record))
        else {
            tracing::warn!(
                site = site.index,
                record = still.record.0,
                "a still outside the final stack is not kept"
            );
            continue;
        };
        let i = final_index.get();
        if !policy.keeps(i, focused) {
            continue;
        }
        let p = Steps3::new(site.position.x_steps, site.position.y_steps, image.z_steps);
        // `final_index`: the place in the final stack; the wire's and the database's
        // `stack_index` is the record.
        let extra = serde_json::json!({
            "site": site.index,
            "final_index": i,
            "focused": focused == Some(i),
            "method": d.method,
            "outcome": d.outcome,
        });
        let meta = image_metadata(p, matrix, (width, height), extra);
        kept.push(KeptImage {
            name: file_name(p),
            jpeg: with_user_comment(&still.jpeg, &meta)?,
            final_index,
            record_index: still.record,
            z_steps: image.z_steps,
            focused: focused == Some(i),
        });
    }
    kept.sort_by_key(|k| k.final_index);
    Ok(kept)
}

/// A finished site with the stills its save policy keeps: what is stored and streamed.
#[derive(Debug, Clone)]
pub struct KeptSite {
    /// Site number in scan order.
    pub index: u32,
    /// Where it is (z: the height the procedure started around).
    pub position: Steps3,
    /// Where the next site's focus search centres, steps.
    pub next_z_steps: i64,
    /// The procedure's record.
    pub diagnostics: StackDiagnostics,
    /// The stills kept, lowest first.
    pub images: Vec<KeptImage>,
}

impl KeptSite {
    /// The kept focused image, if it was kept.
    pub fn focused(&self) -> Option<&KeptImage> {
        self.images.iter().find(|k| k.focused)
    }
}

/// The save policy as a sink: keeps each site's stills per `policy` and hands the [`KeptSite`]
/// to `next`.
#[derive(Debug)]
pub struct Keep<'p, N> {
    policy: SavePolicy,
    plan: &'p ScanPlan,
    /// Still size, pixels (for the metadata's camera-to-stage mapping).
    size_px: (u32, u32),
    next: N,
}

impl<'p, N> Keep<'p, N> {
    /// Keeps stills of `width_px × height_px` per `policy` on `plan`'s grid for `next`.
    pub fn new(policy: SavePolicy, plan: &'p ScanPlan, size_px: (u32, u32), next: N) -> Self {
        Self {
            policy,
            plan,
            size_px,
            next,
        }
    }

    /// The downstream sink back.
    pub fn into_inner(self) -> N {
        self.next
    }
}

/// Why a site's kept stills could not be made: the site index is out of range or the metadata
/// could not be written.
#[derive(Debug, thiserror::Error)]
pub enum KeepError {
    /// Writing the EXIF metadata into a still.
    #[error("site {site}: {source}")]
    Metadata {
        /// The site.
        site: usize,
        /// What failed.
        source: MetadataError,
    },
    /// A site number beyond `u32`.
    #[error("site {0} is beyond the largest scan")]
    Index(usize),
}

impl<N> SiteSink<SiteResult> for Keep<'_, N>
where
    N: SiteSink<KeptSite>,
    N::Error: From<KeepError>,
{
    type Error = N::Error;
    fn site(&mut self, site: &SiteResult) -> Result<Flow, N::Error> {
        let (w, h) = self.size_px;
        let images = kept_images(site, self.policy, self.plan, w, h).map_err(|source| {
            KeepError::Metadata {
                site: site.index,
                source,
            }
        })?;
        let mut diagnostics = site.diagnostics.clone();
        let fov_um = self.plan.fov_um.0;
        if w > 0 && fov_um.is_finite() && fov_um > 0.0 {
            diagnostics.pixel_size_um = Some(fov_um / f64::from(w));
            diagnostics.field_of_view_um = Some([fov_um, self.plan.fov_um.1]);
        }
        let kept = KeptSite {
            index: u32::try_from(site.index).map_err(|_| KeepError::Index(site.index))?,
            position: site.position,
            next_z_steps: site.next_z_steps().unwrap_or(site.position.z_steps),
            diagnostics,
            images,
        };
        self.next.site(&kept)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use bloodscan_protocol::StackImage;

    /// SOI, a JFIF APP0, then a stand-in for the image data, tagged `tag`.
    fn jpeg(tag: u8) -> Vec<u8> {
        let mut j = vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x07];
        j.extend_from_slice(b"JFIF\0");
        j.extend_from_slice(&[0xFF, 0xDA, 0x00, 0x02, tag, 0xFF, 0xD9]);
        j
    }

    #[test]
    fn stills_go_with_their_records_not_their_positions() {
        // Records: 0 a retake (set aside), 1..=3 the stack, and 3 captured lowest (an extension
        // downward), so final place and record differ for every kept image.
        let mut d = StackDiagnostics::empty("smart", StackOutcome::Accepted);
        for (z_steps, in_final_stack) in [(100, false), (110, true), (120, true), (90, true)] {
            d.stack.push(StackImage {
                z_steps,
                jpeg_size_bytes: 1,
                t_s: 0.0,
                in_final_stack,
                rejected: None,
            });
        }
        d.focused_index = Some(1);
        let site = SiteResult {
            index: 0,
            position: Steps3::new(5, 6, 100),
            diagnostics: d,
            // Handed over out of order, with a still of the set-aside record.
            stills: [2u32, 0, 3, 1]
                .map(|r| TakenStill {
                    record: RecordIx(r),
                    jpeg: jpeg(r as u8),
                })
                .to_vec(),
        };
        let plan = ScanPlan {
            nx: 1,
            ny: 1,
            overlap: 0.4,
            fov_um: (100.0, 75.0),
            xy_step_um: 0.1,
            centre: Steps3::default(),
        };
        let kept = kept_images(&site, SavePolicy::All, &plan, 832, 624).unwrap();
        let got: Vec<(u32, u32, i64, bool)> = kept
            .iter()
            .map(|k| (k.final_index.0, k.record_index.0, k.z_steps, k.focused))
            .collect();
        assert_eq!(
            got,
            vec![(0, 3, 90, false), (1, 1, 110, true), (2, 2, 120, false)],
            "lowest first, each still with its own record's height; the set-aside one is not kept"
        );
        assert_eq!(kept[0].name, "5_6_90.jpeg");
        let focused_only = kept_images(
            &site,
            SavePolicy::Focused { plus_minus: 0 },
            &plan,
            832,
            624,
        )
        .unwrap();
        assert_eq!(focused_only.len(), 1);
        assert_eq!(focused_only[0].record_index, RecordIx(1));
    }
}
