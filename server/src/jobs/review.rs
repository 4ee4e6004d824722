//! A scan's review as the domain keeps it: the rules a status change and a field mark are
//! judged by (the same on every engine), what the store is handed, and the newest version of
//! each field once rescans have stored theirs.

use bloodscan_protocol::api::JobSpec;
use bloodscan_protocol::review::{FieldMark, RescanOn, ReviewStatus};

use super::error::{Conflict, JobError};
use super::lifecycle::JobState;
use super::store::SiteRecord;

/// A review status to set, checked.
#[derive(Debug, Clone, Copy)]
pub struct StatusChange<'a> {
    /// The job.
    pub job_id: &'a str,
    /// The new status.
    pub status: ReviewStatus,
    /// The reviewer's name.
    pub by: &'a str,
    /// Their comment, cleaned.
    pub comment: Option<&'a str>,
    /// When.
    pub now_ms: i64,
}

/// A field mark to set (or, with no mark, to clear), checked.
#[derive(Debug, Clone, Copy)]
pub struct MarkChange<'a> {
    /// The job.
    pub job_id: &'a str,
    /// The field.
    pub site_index: u32,
    /// The mark; None clears it.
    pub mark: Option<FieldMark>,
    /// The reviewer's note, cleaned.
    pub note: Option<&'a str>,
    /// The reviewer's name.
    pub by: &'a str,
    /// When.
    pub now_ms: i64,
}

/// What a status change is judged by, read in the writing transaction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReviewFacts {
    /// The job's state.
    pub state: JobState,
    /// Its rescans that have not ended, by id.
    pub open_rescans: Vec<String>,
}

/// The rule for a status change: nothing is reviewed before a site can be stored, and a scan is
/// accepted only once it succeeded and no rescan of it is still to run (the newer fields would
/// go unseen).
pub fn judge_status(facts: &ReviewFacts, to: ReviewStatus) -> Result<(), JobError> {
    if facts.state == JobState::Queued && to != ReviewStatus::Unreviewed {
        return Err(JobError::conflict(
            Conflict::ReviewState,
            "nothing to review yet: the job is queued",
        ));
    }
    if to == ReviewStatus::Accepted {
        if facts.state != JobState::Succeeded {
            return Err(JobError::conflict(
                Conflict::ReviewState,
                format!(
                    "only a scan that succeeded can be accepted; this one is {} (request a rescan)",
                    facts.state.as_str()
                ),
            ));
        }
        if let Some(open) = facts.open_rescans.first() {
            return Err(JobError::conflict(
                Conflict::ReviewState,
                format!("its rescan {open} has not finished: review the new fields first"),
            ));
        }
    }
    Ok(())
}

/// The rule for a field mark: only a stored field can be marked.
pub fn judge_mark(job_id: &str, site_index: u32, stored: bool) -> Result<(), JobError> {
    if stored {
        Ok(())
    } else {
        Err(JobError::NotFound(format!(
            "job {job_id} has no stored site {site_index}"
        )))
    }
}

/// The event a status change writes.
pub fn status_event(change: &StatusChange<'_>) -> String {
    match change.comment {
        Some(comment) => format!("{} by {}: {comment}", change.status.label(), change.by),
        None => format!("{} by {}", change.status.label(), change.by),
    }
}

/// The event a field mark writes.
pub fn mark_event(change: &MarkChange<'_>) -> String {
    let what = match (change.mark, change.note) {
        (Some(mark), Some(note)) => format!("marked {} ({note})", mark.label()),
        (Some(mark), None) => format!("marked {}", mark.label()),
        (None, _) => "mark cleared".to_owned(),
    };
    format!("site {} {what} by {}", change.site_index, change.by)
}

/// The machine's verdict as the queue counts it: a usable stack not accepted outright, or
/// accepted with a warning, is flagged for a reviewer.
pub fn machine_flagged(outcome: &str, warned: bool) -> bool {
    !matches!(outcome, "failed" | "no_sample") && (outcome != "accepted" || warned)
}

/// A person's mark against the smart stack's verdict on the same field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Agreement {
    /// Both said the same of its focus.
    Agreed,
    /// The machine accepted a field the reviewer marked out of focus.
    Missed,
    /// The machine flagged a field the reviewer marked in focus.
    FalseAlarm,
    /// The mark says nothing of focus (artefact, no sample, other), or the machine kept no
    /// usable image.
    Unjudged,
}

impl Agreement {
    /// Every kind.
    pub const ALL: [Agreement; 4] = [
        Agreement::Agreed,
        Agreement::Missed,
        Agreement::FalseAlarm,
        Agreement::Unjudged,
    ];

    /// The name in `/metrics`.
    pub fn as_str(self) -> &'static str {
        match self {
            Agreement::Agreed => "agreed",
            Agreement::Missed => "missed",
            Agreement::FalseAlarm => "false_alarm",
            Agreement::Unjudged => "unjudged",
        }
    }

    /// True for a disagreement.
    pub fn disagrees(self) -> bool {
        matches!(self, Agreement::Missed | Agreement::FalseAlarm)
    }
}

/// How a marked field's mark stands against the machine's verdict on it.
pub fn agreement(marked: &super::store::MarkedStack) -> Agreement {
    if !marked.machine_usable {
        return Agreement::Unjudged;
    }
    match (marked.machine_flagged, marked.mark) {
        (false, FieldMark::OutOfFocus) => Agreement::Missed,
        (true, FieldMark::InFocus) => Agreement::FalseAlarm,
        (_, FieldMark::InFocus | FieldMark::OutOfFocus) => Agreement::Agreed,
        _ => Agreement::Unjudged,
    }
}

/// Sites as people read a list of them: `3, 7 and 8`.
pub fn site_list(sites: &[u32]) -> String {
    match sites {
        [] => "no sites".to_owned(),
        [one] => format!("site {one}"),
        [init @ .., last] => {
            let init: Vec<String> = init.iter().map(u32::to_string).collect();
            format!("sites {} and {last}", init.join(", "))
        }
    }
}

/// A follow-up scan of `sites` of the job `original` (their grid, stack and method), run as
/// `on` says: on `microscope` (the one that scanned it), or on any with `objective`. Refused when
/// no field is marked for a rescan or the scan's microscope is unknown.
pub fn rescan_spec(
    original: &JobSpec,
    sites: Vec<u32>,
    on: RescanOn,
    microscope: Option<&str>,
    objective: Option<&str>,
) -> Result<JobSpec, JobError> {
    use bloodscan_protocol::api::Target;
    if sites.is_empty() {
        return Err(JobError::conflict(
            Conflict::NothingToRescan,
            "no field is marked out of focus, artefact or other: mark the fields to rescan first",
        ));
    }
    let target = match (on, microscope, objective, &original.target) {
        (RescanOn::SameMicroscope, Some(name), _, _) => Target::Microscope(name.to_owned()),
        (RescanOn::SameMicroscope, None, _, Target::Microscope(name)) => {
            Target::Microscope(name.clone())
        }
        (RescanOn::AnyWithObjective, _, Some(objective), _) => {
            Target::Objective(objective.to_owned())
        }
        (_, _, _, Target::Objective(objective)) => Target::Objective(objective.clone()),
        _ => {
            return Err(JobError::conflict(
                Conflict::ReviewState,
                "no microscope is known to have scanned this slide, and none of its objective",
            ));
        }
    };
    Ok(JobSpec {
        target,
        sites: Some(sites),
        ..original.clone()
    })
}

/// Each field's newest version: the original's sites, each replaced by the last rescan (in the
/// order given, oldest first) that stored it; with the job each came from.
pub fn newest_versions(
    original_job: &str,
    original: Vec<SiteRecord>,
    rescans: Vec<(String, Vec<SiteRecord>)>,
) -> Vec<(String, SiteRecord)> {
    let mut by_site: std::collections::BTreeMap<u32, (String, SiteRecord)> = original
        .into_iter()
        .map(|s| (s.site_index, (original_job.to_owned(), s)))
        .collect();
    for (job, sites) in rescans {
        for site in sites {
            by_site.insert(site.site_index, (job.clone(), site));
        }
    }
    by_site.into_values().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(state: JobState, open: &[&str]) -> ReviewFacts {
        ReviewFacts {
            state,
            open_rescans: open.iter().map(|s| (*s).to_owned()).collect(),
        }
    }

    #[test]
    fn a_scan_is_accepted_only_once_it_succeeded_with_no_rescan_to_run() {
        use ReviewStatus::*;
        let ok = |f: &ReviewFacts, to| judge_status(f, to).is_ok();
        assert!(ok(&facts(JobState::Succeeded, &[]), Accepted));
        assert!(!ok(&facts(JobState::Succeeded, &["r1"]), Accepted));
        assert!(!ok(&facts(JobState::Failed, &[]), Accepted));
        assert!(!ok(&facts(JobState::Running, &[]), Accepted));
        // A running scan's stored fields can be looked at and marked for a rescan.
        assert!(ok(&facts(JobState::Running, &[]), InReview));
        assert!(ok(&facts(JobState::Failed, &[]), RescanRequested));
        assert!(!ok(&facts(JobState::Queued, &[]), InReview));
        assert!(ok(&facts(JobState::Queued, &[]), Unreviewed));
        let e = judge_status(&facts(JobState::Succeeded, &["r1"]), Accepted).unwrap_err();
        assert!(e.to_string().contains("r1"), "{e}");
    }

    #[test]
    fn only_stored_fields_are_marked() {
        assert!(judge_mark("j", 3, true).is_ok());
        let e = judge_mark("j", 3, false).unwrap_err();
        assert!(
            matches!(e, JobError::NotFound(ref m) if m.contains("site 3")),
            "{e}"
        );
    }

    #[test]
    fn a_person_disagrees_when_an_accepted_field_is_blurred_or_a_flagged_one_is_fine() {
        let marked = |flagged, usable, mark| super::super::store::MarkedStack {
            microscope: "m1".into(),
            clinic: "default".into(),
            job_id: "j".into(),
            site_index: 0,
            machine_flagged: flagged,
            machine_usable: usable,
            mark,
            marked_ms: 0,
        };
        use FieldMark::*;
        assert_eq!(
            agreement(&marked(false, true, OutOfFocus)),
            Agreement::Missed
        );
        assert_eq!(
            agreement(&marked(true, true, InFocus)),
            Agreement::FalseAlarm
        );
        assert_eq!(agreement(&marked(false, true, InFocus)), Agreement::Agreed);
        assert_eq!(
            agreement(&marked(true, true, OutOfFocus)),
            Agreement::Agreed
        );
        assert_eq!(
            agreement(&marked(false, true, Artefact)),
            Agreement::Unjudged
        );
        assert_eq!(
            agreement(&marked(false, false, OutOfFocus)),
            Agreement::Unjudged
        );
        assert!(machine_flagged("unverified", false));
        assert!(machine_flagged("accepted", true));
        assert!(!machine_flagged("accepted", false));
        assert!(!machine_flagged("no_sample", true));
    }

    #[test]
    fn site_lists_read_as_people_write_them() {
        assert_eq!(site_list(&[4]), "site 4");
        assert_eq!(site_list(&[2, 4]), "sites 2 and 4");
        assert_eq!(site_list(&[1, 2, 9]), "sites 1, 2 and 9");
    }

    #[test]
    fn a_rescan_keeps_the_scan_and_targets_the_microscope_or_its_objective() {
        use bloodscan_protocol::api::Target;
        let original: JobSpec = serde_json::from_value(serde_json::json!({
            "sample_id": "S-1", "target": {"objective": "100x-oil"},
            "grid": {"columns": 3, "rows": 3, "overlap": 0.3},
            "stack": {"images": 9, "dz_steps": 10}, "method": "smart", "save_policy": "all"
        }))
        .unwrap();
        let same = rescan_spec(
            &original,
            vec![2, 5],
            RescanOn::SameMicroscope,
            Some("m1"),
            Some("100x-oil"),
        )
        .unwrap();
        assert_eq!(same.target, Target::Microscope("m1".into()));
        assert_eq!(same.sites, Some(vec![2, 5]));
        assert_eq!((same.grid, same.stack), (original.grid, original.stack));
        let any = rescan_spec(
            &original,
            vec![2],
            RescanOn::AnyWithObjective,
            Some("m1"),
            Some("40x"),
        )
        .unwrap();
        assert_eq!(any.target, Target::Objective("40x".into()));
        let none = rescan_spec(
            &original,
            vec![],
            RescanOn::SameMicroscope,
            Some("m1"),
            None,
        );
        assert!(matches!(
            none,
            Err(JobError::Conflict {
                kind: Conflict::NothingToRescan,
                ..
            })
        ));
    }
}
