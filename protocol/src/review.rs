//! What a person concludes about a scan, on the wire: its review status, the marks set on its
//! fields, and the follow-up scan of the marked fields.

use serde::{Deserialize, Serialize};

#[cfg(feature = "openapi")]
use crate::api::schemas;

/// Where a scan's review stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ReviewStatus {
    /// Nobody has looked yet.
    #[default]
    Unreviewed,
    /// A reviewer is on it.
    InReview,
    /// Signed off: fit for diagnosis.
    Accepted,
    /// Some fields must be scanned again.
    RescanRequested,
}

impl ReviewStatus {
    /// Every status, in the order a review goes.
    pub const ALL: [ReviewStatus; 4] = [
        ReviewStatus::Unreviewed,
        ReviewStatus::InReview,
        ReviewStatus::Accepted,
        ReviewStatus::RescanRequested,
    ];

    /// The name on the wire and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            ReviewStatus::Unreviewed => "unreviewed",
            ReviewStatus::InReview => "in_review",
            ReviewStatus::Accepted => "accepted",
            ReviewStatus::RescanRequested => "rescan_requested",
        }
    }

    /// Parses the wire name.
    pub fn parse(s: &str) -> Option<ReviewStatus> {
        ReviewStatus::ALL.into_iter().find(|v| v.as_str() == s)
    }

    /// A label for people.
    pub fn label(self) -> &'static str {
        match self {
            ReviewStatus::Unreviewed => "unreviewed",
            ReviewStatus::InReview => "in review",
            ReviewStatus::Accepted => "accepted",
            ReviewStatus::RescanRequested => "rescan requested",
        }
    }
}

/// What a reviewer says of one field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum FieldMark {
    /// Sharp enough to read.
    InFocus,
    /// Blurred: the focus missed.
    OutOfFocus,
    /// Something spoils it (a bubble, dust, a capture failure, smeared oil).
    Artefact,
    /// Nothing to read in this field.
    NoSample,
    /// Anything else, said in the note.
    Other,
}

impl FieldMark {
    /// Every mark.
    pub const ALL: [FieldMark; 5] = [
        FieldMark::InFocus,
        FieldMark::OutOfFocus,
        FieldMark::Artefact,
        FieldMark::NoSample,
        FieldMark::Other,
    ];

    /// The name on the wire and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            FieldMark::InFocus => "in_focus",
            FieldMark::OutOfFocus => "out_of_focus",
            FieldMark::Artefact => "artefact",
            FieldMark::NoSample => "no_sample",
            FieldMark::Other => "other",
        }
    }

    /// Parses the wire name.
    pub fn parse(s: &str) -> Option<FieldMark> {
        FieldMark::ALL.into_iter().find(|v| v.as_str() == s)
    }

    /// A label for people.
    pub fn label(self) -> &'static str {
        match self {
            FieldMark::InFocus => "in focus",
            FieldMark::OutOfFocus => "out of focus",
            FieldMark::Artefact => "artefact",
            FieldMark::NoSample => "no sample",
            FieldMark::Other => "other",
        }
    }

    /// True for the marks a rescan redoes: scanning an empty or a good field again helps nobody.
    pub fn wants_rescan(self) -> bool {
        matches!(
            self,
            FieldMark::OutOfFocus | FieldMark::Artefact | FieldMark::Other
        )
    }
}

/// A change of a scan's review status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SetReview {
    /// The new status.
    pub status: ReviewStatus,
    /// What the reviewer concluded (1–1000 characters).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_text_1000))]
    pub comment: Option<String>,
}

/// A mark on one field.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct MarkField {
    /// The mark.
    pub mark: FieldMark,
    /// What the reviewer saw (1–1000 characters); `other` needs one.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_text_1000))]
    pub note: Option<String>,
}

/// One field's mark, as stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FieldMarkView {
    /// The site, in scan order.
    pub site_index: u32,
    /// The mark.
    pub mark: FieldMark,
    /// The reviewer's note.
    pub note: Option<String>,
    /// Who set it.
    pub by: String,
    /// When, ms since the epoch.
    pub at_ms: i64,
}

/// A scan's review: its status, who set it and why, its field marks and its rescans.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ReviewView {
    /// The job.
    pub job_id: String,
    /// Where the review stands.
    pub status: ReviewStatus,
    /// Who set the status last.
    pub reviewer: Option<String>,
    /// When, ms since the epoch.
    pub at_ms: Option<i64>,
    /// The reviewer's comment.
    pub comment: Option<String>,
    /// Marked fields, in site order.
    pub marks: Vec<FieldMarkView>,
    /// The scan this one rescans fields of, if it is a rescan.
    pub rescan_of: Option<String>,
    /// Follow-up scans of this one's fields, oldest first.
    pub rescans: Vec<String>,
}

impl ReviewView {
    /// The sites a rescan would redo: those whose mark asks for it, ascending.
    pub fn sites_to_rescan(&self) -> Vec<u32> {
        self.marks
            .iter()
            .filter(|m| m.mark.wants_rescan())
            .map(|m| m.site_index)
            .collect()
    }
}

/// Which microscopes may run a rescan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RescanOn {
    /// The microscope that scanned the slide (it still holds it).
    #[default]
    SameMicroscope,
    /// Any microscope with the same objective.
    AnyWithObjective,
}

/// A request to scan a job's marked fields again.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct RequestRescan {
    /// Where it may run (default: the same microscope).
    #[serde(default)]
    pub on: RescanOn,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_serde_and_parse() {
        for s in ReviewStatus::ALL {
            let wire = serde_json::to_string(&s).unwrap();
            assert_eq!(wire, format!("\"{}\"", s.as_str()));
            assert_eq!(ReviewStatus::parse(s.as_str()), Some(s));
        }
        for m in FieldMark::ALL {
            let wire = serde_json::to_string(&m).unwrap();
            assert_eq!(wire, format!("\"{}\"", m.as_str()));
            assert_eq!(FieldMark::parse(m.as_str()), Some(m));
        }
        assert_eq!(ReviewStatus::parse("done"), None);
        assert_eq!(FieldMark::parse("blurry"), None);
    }

    #[test]
    fn only_marks_that_a_new_scan_can_mend_are_rescanned() {
        let mark = |site_index, mark| FieldMarkView {
            site_index,
            mark,
            note: None,
            by: "rita".into(),
            at_ms: 0,
        };
        let view = ReviewView {
            job_id: "j".into(),
            status: ReviewStatus::InReview,
            reviewer: None,
            at_ms: None,
            comment: None,
            marks: vec![
                mark(0, FieldMark::InFocus),
                mark(2, FieldMark::OutOfFocus),
                mark(3, FieldMark::NoSample),
                mark(5, FieldMark::Artefact),
                mark(8, FieldMark::Other),
            ],
            rescan_of: None,
            rescans: vec![],
        };
        assert_eq!(view.sites_to_rescan(), vec![2, 5, 8]);
    }
}
