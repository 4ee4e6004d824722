//! Focus quality per microscope and scan: the fraction of stacks centred, restarts per site, the
//! measured lag (backlash plus frame latency) and the focal drift, from the stored stacks.

use std::collections::BTreeMap;

use bloodscan_focus::{DriftSample, FocalDrift};
use bloodscan_protocol::NOMINAL_Z_STEP_UM;

use crate::jobs::{JobError, StackFacts};
use crate::state::AppState;

/// True when the sharpest image is in the central three of an odd stack of `images`.
pub fn centred(sharpest: Option<u32>, images: u32) -> bool {
    sharpest.is_some_and(|s| s.abs_diff(images / 2) <= 1)
}

/// Scans kept per microscope.
pub const RECENT_JOBS: usize = 30;
/// Scans read across the fleet, newest started first.
const RECENT_SCANS: u32 = 500;
/// Nominal stage step in x and y, µm (88 nm half-steps).
const XY_STEP_UM: f64 = 0.088;

/// One scan's focus quality on one microscope.
#[derive(Debug, Clone)]
pub struct JobQuality {
    /// The job.
    pub job_id: String,
    /// Its sample.
    pub sample_id: String,
    /// When it began.
    pub at_ms: i64,
    /// Sites this microscope stored.
    pub sites: usize,
    /// Fraction with the sharpest image in the central three.
    pub centred: f64,
    /// Restarts per site.
    pub restarts_per_site: f64,
    /// Mean measured lag between sweep and second curve, µm (backlash plus frame latency).
    pub lag_um: f64,
    /// Focal drift from a plane-plus-drift fit, µm/min (NaN when the grid cannot separate them).
    pub drift_um_per_min: f64,
}

/// Focus quality per microscope, newest scan last, from the stacks of the last few hundred scans.
pub async fn quality(state: &AppState) -> Result<BTreeMap<String, Vec<JobQuality>>, JobError> {
    let rows = state.queue.recent_stacks(RECENT_SCANS).await?;
    let mut out: BTreeMap<String, Vec<JobQuality>> = BTreeMap::new();
    let mut k = 0;
    while k < rows.len() {
        let end = rows[k..]
            .iter()
            .position(|r| r.microscope != rows[k].microscope || r.job_id != rows[k].job_id)
            .map_or(rows.len(), |n| k + n);
        let group = &rows[k..end];
        out.entry(rows[k].microscope.clone())
            .or_default()
            .push(job_quality(group));
        k = end;
    }
    for jobs in out.values_mut() {
        let skip = jobs.len().saturating_sub(RECENT_JOBS);
        jobs.drain(..skip);
    }
    Ok(out)
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { sum / n as f64 }
}

fn job_quality(rows: &[StackFacts]) -> JobQuality {
    let first = &rows[0];
    let images = u32::try_from(first.images.unwrap_or(9)).unwrap_or(9);
    let centred_n = rows
        .iter()
        .filter(|r| centred(r.sharpest_index.and_then(|i| u32::try_from(i).ok()), images))
        .count();
    // Time is the scan's own (modelled) clock: site k ends after the first k sites' durations.
    let mut t_min = 0.0;
    let mut samples = Vec::new();
    for r in rows {
        t_min += r.modelled_s / 60.0;
        if let Some(z) = r.fitted_peak_z_steps {
            samples.push(DriftSample {
                x_um: r.x_steps as f64 * XY_STEP_UM,
                y_um: r.y_steps as f64 * XY_STEP_UM,
                t_min,
                z_um: z * NOMINAL_Z_STEP_UM,
            });
        }
    }
    JobQuality {
        job_id: first.job_id.clone(),
        sample_id: first.sample_id.clone(),
        at_ms: first.at_ms,
        sites: rows.len(),
        centred: centred_n as f64 / rows.len() as f64,
        restarts_per_site: mean(rows.iter().map(|r| r.restarts.unwrap_or(0) as f64)),
        lag_um: mean(
            rows.iter()
                .filter_map(|r| r.lag_steps)
                .map(|l| l * NOMINAL_Z_STEP_UM),
        ),
        drift_um_per_min: FocalDrift::fit(&samples).map_or(f64::NAN, |f| f.drift_um_per_min),
    }
}

/// How a site reads at a glance: `bad` (failed or failsafe tripped), `warned` (any warning,
/// unverified, no sample) or `ok`; the page's colours and the slide's outlines both use it.
pub fn site_class(d: &bloodscan_protocol::StackDiagnostics) -> &'static str {
    use bloodscan_protocol::StackOutcome;
    if matches!(
        d.outcome,
        StackOutcome::Failed | StackOutcome::FailsafeTripped
    ) {
        "bad"
    } else if !d.warnings.is_empty()
        || matches!(d.outcome, StackOutcome::Unverified | StackOutcome::NoSample)
    {
        "warned"
    } else {
        "ok"
    }
}
