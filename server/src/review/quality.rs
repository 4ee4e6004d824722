//! Focus quality per microscope and scan: the fraction of stacks centred, restarts per site, the
//! measured lag (backlash plus frame latency) and the focal drift, from the stored stacks.

use std::collections::{BTreeMap, HashMap};

use bloodscan_focus::{DriftSample, FocalDrift};
use bloodscan_protocol::NOMINAL_Z_STEP_UM;

use super::Review;
use crate::jobs::review::{Agreement, agreement};
use crate::jobs::store::MarkedStack;
use crate::jobs::{JobError, Scope, StackFacts};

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
    /// Its clinic.
    pub clinic: String,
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
    /// The z step its agent found suspect, and the configured one, µm (the last stack's).
    pub z_step_suspect_um: Option<(f64, f64)>,
}

/// Focus quality per microscope, newest scan last, from the stacks of the last few hundred scans.
pub async fn quality(
    review: &Review,
    scope: Scope,
) -> Result<BTreeMap<String, Vec<JobQuality>>, JobError> {
    let rows = review
        .queue
        .recent_stacks(scope, RECENT_SCANS, None)
        .await?;
    Ok(by_microscope(&rows))
}

/// One microscope's focus quality over the last [`RECENT_JOBS`] scans it worked on, oldest first.
pub async fn microscope_quality(
    review: &Review,
    scope: Scope,
    name: &str,
) -> Result<Vec<JobQuality>, JobError> {
    let rows = review
        .queue
        .recent_stacks(scope, RECENT_JOBS as u32, Some(name))
        .await?;
    Ok(by_microscope(&rows).remove(name).unwrap_or_default())
}

fn by_microscope(rows: &[StackFacts]) -> BTreeMap<String, Vec<JobQuality>> {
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
    out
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
        clinic: first.clinic.clone(),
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
        z_step_suspect_um: rows.iter().rev().find_map(|r| r.z_step_suspect_um),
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

/// Scans the fleet's headline figures and concerns are taken over.
pub const RECENT_FOR_CONCERN: usize = 5;
/// The paper's reliability: at least this fraction of stacks centred.
pub const CENTRED_MIN: f64 = 0.95;
/// More restarts per site than this: the autofocus keeps losing the peak (oil, slide, stage).
pub const RESTARTS_MAX_PER_SITE: f64 = 0.5;
/// A newest lag this far from the microscope's usual one, µm: the z backlash has changed (a
/// loosening or slipping stage), and the smart stack's overshoot is tuned to the old one.
pub const LAG_CHANGE_MAX_UM: f64 = 1.0;
/// Focal drift faster than this, µm/min, moves focus by a stack step within one site's time.
pub const DRIFT_MAX_UM_PER_MIN: f64 = 0.5;

/// The figures over a microscope's last few scans, weighted by sites.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recent {
    /// Fraction of stacks centred.
    pub centred: f64,
    /// Restarts per site.
    pub restarts_per_site: f64,
    /// The newest scan's measured lag, µm.
    pub lag_um: f64,
    /// The newest scan's focal drift, µm/min.
    pub drift_um_per_min: f64,
}

impl Recent {
    /// The figures over the last [`RECENT_FOR_CONCERN`] of `jobs` (oldest first).
    pub fn of(jobs: &[JobQuality]) -> Recent {
        let recent = &jobs[jobs.len().saturating_sub(RECENT_FOR_CONCERN)..];
        let weighted = |f: fn(&JobQuality) -> f64| {
            let (sum, n) = recent
                .iter()
                .filter(|j| f(j).is_finite())
                .fold((0.0, 0usize), |(s, n), j| {
                    (s + f(j) * j.sites as f64, n + j.sites)
                });
            if n > 0 { sum / n as f64 } else { f64::NAN }
        };
        let newest = |f: fn(&JobQuality) -> f64| {
            recent
                .iter()
                .rev()
                .map(f)
                .find(|v| v.is_finite())
                .unwrap_or(f64::NAN)
        };
        Recent {
            centred: weighted(|j| j.centred),
            restarts_per_site: weighted(|j| j.restarts_per_site),
            lag_um: newest(|j| j.lag_um),
            drift_um_per_min: newest(|j| j.drift_um_per_min),
        }
    }
}

/// Why a microscope needs someone's attention, most urgent first.
#[derive(Debug, Clone, PartialEq)]
pub enum Concern {
    /// Silent while it holds a running scan: the lease will run out and the scan move on.
    OfflineMidScan {
        /// Since when it has been silent, ms since the epoch.
        since_ms: i64,
    },
    /// Enrolled, not heard from for longer than the online window.
    Offline {
        /// Last heard from, ms since the epoch.
        since_ms: i64,
    },
    /// Too few stacks centred over its last scans.
    CentredLow {
        /// The fraction.
        centred: f64,
    },
    /// The autofocus restarts too often.
    RestartsHigh {
        /// Restarts per site.
        per_site: f64,
    },
    /// The measured lag moved away from its usual value.
    LagChanged {
        /// The newest scan's, µm.
        lag_um: f64,
        /// The median over its earlier scans, µm.
        usual_um: f64,
    },
    /// Focus drifts fast.
    DriftFast {
        /// µm per minute.
        um_per_min: f64,
    },
    /// Registered, but the agent has never enrolled.
    NotEnrolled,
    /// Reviewers often disagree with the smart stack's verdicts on its fields.
    ReviewersDisagree {
        /// Its counts.
        marks: ReviewerAgreement,
    },
    /// The stage's z step is not the configured one (from the JPEG-size peak's width).
    ZStepMisstated {
        /// The step the peak's width implies, µm.
        implied_um: f64,
        /// The configured step, µm.
        configured_um: f64,
    },
}

impl Concern {
    /// Its place in the order of urgency (0 first).
    pub fn rank(&self) -> u8 {
        match self {
            Concern::OfflineMidScan { .. } => 0,
            Concern::Offline { .. } => 1,
            Concern::CentredLow { .. } => 2,
            Concern::ZStepMisstated { .. } => 2,
            Concern::RestartsHigh { .. } => 3,
            Concern::ReviewersDisagree { .. } => 3,
            Concern::LagChanged { .. } => 4,
            Concern::DriftFast { .. } => 5,
            Concern::NotEnrolled => 6,
        }
    }

    /// A short sentence for the fleet table.
    pub fn reason(&self, now_ms: i64) -> String {
        let silent = |since_ms: i64| {
            crate::clock::ago(now_ms, since_ms)
                .trim_end_matches(" ago")
                .to_owned()
        };
        match self {
            Concern::OfflineMidScan { since_ms } => {
                format!("silent for {} during a scan", silent(*since_ms))
            }
            Concern::Offline { since_ms } => format!("offline for {}", silent(*since_ms)),
            Concern::CentredLow { centred } => format!(
                "{:.0} % of stacks centred (want ≥ {:.0} %)",
                centred * 100.0,
                CENTRED_MIN * 100.0
            ),
            Concern::RestartsHigh { per_site } => format!(
                "{per_site:.2} autofocus restarts per site (want ≤ {RESTARTS_MAX_PER_SITE})"
            ),
            Concern::LagChanged { lag_um, usual_um } => {
                format!("lag {lag_um:.1} µm, usually {usual_um:.1} µm: backlash changed")
            }
            Concern::DriftFast { um_per_min } => format!(
                "focus drifts {um_per_min:+.2} µm/min (want within ±{DRIFT_MAX_UM_PER_MIN})"
            ),
            Concern::NotEnrolled => "registered, agent never enrolled".into(),
            Concern::ReviewersDisagree { marks } => format!(
                "reviewers disagreed on {} of {} fields ({} accepted but blurred, {} flagged but \
                 fine; want ≤ {:.0} %)",
                marks.missed + marks.false_alarms,
                marks.judged,
                marks.missed,
                marks.false_alarms,
                DISAGREE_MAX * 100.0
            ),
            Concern::ZStepMisstated {
                implied_um,
                configured_um,
            } => format!(
                "z step looks like {implied_um:.3} µm, configured {configured_um} µm: check \
                 z_step_um (clearances are off by as much)"
            ),
        }
    }
}

/// What is wrong with a microscope, most urgent first: from its status (`pending`, `active`,
/// `revoked`), when it was last heard from, whether it holds a running scan, and its scans'
/// focus quality (oldest first). A revoked microscope raises nothing: it is retired.
pub fn concerns(
    status: &str,
    last_seen_ms: Option<i64>,
    online: bool,
    scanning: bool,
    jobs: &[JobQuality],
    reviewers: &ReviewerAgreement,
) -> Vec<Concern> {
    let mut out = Vec::new();
    match status {
        "revoked" => return out,
        "pending" => out.push(Concern::NotEnrolled),
        _ => {}
    }
    if status == "active" && !online {
        let since_ms = last_seen_ms.unwrap_or(0);
        out.push(if scanning {
            Concern::OfflineMidScan { since_ms }
        } else {
            Concern::Offline { since_ms }
        });
    }
    let recent = Recent::of(jobs);
    if recent.centred < CENTRED_MIN {
        out.push(Concern::CentredLow {
            centred: recent.centred,
        });
    }
    if recent.restarts_per_site > RESTARTS_MAX_PER_SITE {
        out.push(Concern::RestartsHigh {
            per_site: recent.restarts_per_site,
        });
    }
    let mut earlier: Vec<f64> = jobs
        .iter()
        .rev()
        .skip(1)
        .map(|j| j.lag_um)
        .filter(|v| v.is_finite())
        .collect();
    if earlier.len() >= 3 && recent.lag_um.is_finite() {
        earlier.sort_by(f64::total_cmp);
        let usual_um = earlier[earlier.len() / 2];
        if (recent.lag_um - usual_um).abs() > LAG_CHANGE_MAX_UM {
            out.push(Concern::LagChanged {
                lag_um: recent.lag_um,
                usual_um,
            });
        }
    }
    if let Some((implied_um, configured_um)) = jobs.last().and_then(|j| j.z_step_suspect_um) {
        out.push(Concern::ZStepMisstated {
            implied_um,
            configured_um,
        });
    }
    if recent.drift_um_per_min.abs() > DRIFT_MAX_UM_PER_MIN {
        out.push(Concern::DriftFast {
            um_per_min: recent.drift_um_per_min,
        });
    }
    if reviewers.judged >= DISAGREE_MIN_MARKS && reviewers.rate() > DISAGREE_MAX {
        out.push(Concern::ReviewersDisagree { marks: *reviewers });
    }
    out.sort_by_key(Concern::rank);
    out
}

/// Fields judged by reviewers before their disagreement rate can raise a concern.
pub const DISAGREE_MIN_MARKS: u32 = 5;

/// Largest share of a microscope's judged fields reviewers may disagree on without a concern.
pub const DISAGREE_MAX: f64 = 0.2;

/// Reviewers' marks against the smart stack's verdicts on a microscope's fields: the fields
/// whose mark says something of focus, and the two ways the two can disagree.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReviewerAgreement {
    /// Fields marked in or out of focus where the machine kept a usable image.
    pub judged: u32,
    /// Accepted by the machine, marked out of focus.
    pub missed: u32,
    /// Flagged by the machine, marked in focus.
    pub false_alarms: u32,
}

impl ReviewerAgreement {
    /// The two counts together (a clinic's over its microscopes').
    pub fn plus(&self, other: &ReviewerAgreement) -> ReviewerAgreement {
        ReviewerAgreement {
            judged: self.judged + other.judged,
            missed: self.missed + other.missed,
            false_alarms: self.false_alarms + other.false_alarms,
        }
    }

    /// The counts over `marked`.
    pub fn of<'a>(marked: impl IntoIterator<Item = &'a MarkedStack>) -> Self {
        let mut out = ReviewerAgreement::default();
        for m in marked {
            match agreement(m) {
                Agreement::Unjudged => continue,
                Agreement::Missed => out.missed += 1,
                Agreement::FalseAlarm => out.false_alarms += 1,
                Agreement::Agreed => {}
            }
            out.judged += 1;
        }
        out
    }

    /// The counts of each microscope in `marked`.
    pub fn by_microscope(marked: &[MarkedStack]) -> HashMap<String, ReviewerAgreement> {
        let mut by: HashMap<String, Vec<&MarkedStack>> = HashMap::new();
        for m in marked {
            by.entry(m.microscope.clone()).or_default().push(m);
        }
        by.into_iter()
            .map(|(name, marks)| (name, ReviewerAgreement::of(marks)))
            .collect()
    }

    /// The share of judged fields disagreed on (NaN with none judged).
    pub fn rate(&self) -> f64 {
        if self.judged == 0 {
            f64::NAN
        } else {
            f64::from(self.missed + self.false_alarms) / f64::from(self.judged)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(centred: f64, restarts: f64, lag_um: f64, drift: f64) -> JobQuality {
        JobQuality {
            job_id: "j".into(),
            sample_id: "s".into(),
            clinic: "default".into(),
            at_ms: 0,
            sites: 20,
            centred,
            restarts_per_site: restarts,
            lag_um,
            drift_um_per_min: drift,
            z_step_suspect_um: None,
        }
    }

    #[test]
    fn a_misstated_z_step_is_a_concern_until_a_scan_without_it() {
        let mut jobs = vec![scan(1.0, 0.1, 6.9, 0.05); 3];
        jobs[2].z_step_suspect_um = Some((0.08, 0.05));
        let c = concerns(
            "active",
            Some(0),
            true,
            false,
            &jobs,
            &ReviewerAgreement::default(),
        );
        assert_eq!(
            c,
            vec![Concern::ZStepMisstated {
                implied_um: 0.08,
                configured_um: 0.05
            }]
        );
        assert!(
            c[0].reason(0).contains("0.080 µm, configured 0.05 µm"),
            "{}",
            c[0].reason(0)
        );
        // Fixed in the config: the next scan's stacks carry no suspect step.
        jobs.push(scan(1.0, 0.1, 6.9, 0.05));
        assert_eq!(
            concerns(
                "active",
                Some(0),
                true,
                false,
                &jobs,
                &ReviewerAgreement::default()
            ),
            vec![]
        );
    }

    #[test]
    fn a_healthy_microscope_raises_nothing() {
        let jobs = vec![scan(1.0, 0.1, 6.9, 0.05); 6];
        assert_eq!(
            concerns(
                "active",
                Some(0),
                true,
                false,
                &jobs,
                &ReviewerAgreement::default()
            ),
            vec![]
        );
        // With no scans yet there is nothing to judge either.
        assert_eq!(
            concerns(
                "active",
                Some(0),
                true,
                false,
                &[],
                &ReviewerAgreement::default()
            ),
            vec![]
        );
    }

    #[test]
    fn concerns_come_most_urgent_first() {
        let mut jobs = vec![scan(1.0, 0.1, 6.9, 0.05); 5];
        jobs.push(scan(0.6, 2.9, 8.4, 0.8));
        let c = concerns(
            "active",
            Some(1_000),
            false,
            true,
            &jobs,
            &ReviewerAgreement::default(),
        );
        let ranks: Vec<u8> = c.iter().map(Concern::rank).collect();
        assert_eq!(ranks, vec![0, 2, 3, 4, 5], "{c:?}");
        // The last five scans, weighted by sites: four at 100 % and one at 60 %.
        assert_eq!(c[1], Concern::CentredLow { centred: 0.92 });
        assert!(
            c[3].reason(0).contains("usually 6.9 µm"),
            "{}",
            c[3].reason(0)
        );
        assert!(
            c[0].reason(3_601_000).starts_with("silent for 1 h"),
            "{}",
            c[0].reason(3_601_000)
        );
    }

    #[test]
    fn a_retired_microscope_is_left_alone_and_a_new_one_waits_for_its_agent() {
        let bad = vec![scan(0.1, 3.0, 1.0, 4.0); 5];
        assert!(
            concerns(
                "revoked",
                None,
                false,
                false,
                &bad,
                &ReviewerAgreement::default()
            )
            .is_empty()
        );
        assert_eq!(
            concerns(
                "pending",
                None,
                false,
                false,
                &[],
                &ReviewerAgreement::default()
            ),
            vec![Concern::NotEnrolled]
        );
    }

    #[test]
    fn a_lag_change_needs_a_history_to_compare_with() {
        let jobs = vec![scan(1.0, 0.1, 6.9, 0.0), scan(1.0, 0.1, 9.0, 0.0)];
        assert!(
            concerns(
                "active",
                Some(0),
                true,
                false,
                &jobs,
                &ReviewerAgreement::default()
            )
            .is_empty()
        );
    }

    #[test]
    fn reviewers_disagreeing_on_a_fifth_of_enough_fields_raise_a_concern() {
        use bloodscan_protocol::FieldMark;
        let marked = |flagged: bool, mark| MarkedStack {
            microscope: "m1".into(),
            clinic: "default".into(),
            job_id: "j".into(),
            site_index: 0,
            machine_flagged: flagged,
            machine_usable: true,
            mark,
            marked_ms: 0,
        };
        // 2 of 6 judged (an artefact mark says nothing of focus).
        let marks = vec![
            marked(false, FieldMark::OutOfFocus),
            marked(true, FieldMark::InFocus),
            marked(false, FieldMark::InFocus),
            marked(false, FieldMark::InFocus),
            marked(true, FieldMark::OutOfFocus),
            marked(false, FieldMark::InFocus),
            marked(false, FieldMark::Artefact),
        ];
        let counts = ReviewerAgreement::of(&marks);
        assert_eq!(
            counts,
            ReviewerAgreement {
                judged: 6,
                missed: 1,
                false_alarms: 1
            }
        );
        let raised = concerns("active", Some(0), true, false, &[], &counts);
        assert!(
            matches!(raised.as_slice(), [Concern::ReviewersDisagree { .. }]),
            "{raised:?}"
        );
        assert!(
            raised[0].reason(0).contains("2 of 6"),
            "{}",
            raised[0].reason(0)
        );
        // Too few judged fields to tell: nothing.
        let few = ReviewerAgreement::of(&marks[..2]);
        assert!(concerns("active", Some(0), true, false, &[], &few).is_empty());
        // Agreeing reviewers: nothing.
        let fine = ReviewerAgreement::of(&marks[2..4]);
        assert_eq!(fine.rate(), 0.0);
        assert_eq!(ReviewerAgreement::by_microscope(&marks)["m1"], counts);
    }
}
