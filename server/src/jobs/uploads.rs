//! What a stack upload must be before it is stored, and the content that identifies a site's
//! result whichever attempt sends it.

use bloodscan_protocol::api::{ImageRef, StackUpload};
use bloodscan_protocol::{StackDiagnostics, StackOutcome};
use serde::Serialize;

use super::error::JobError;
use crate::hash::{is_sha256_hex, sha256_hex};
use crate::validate::Invalid;

/// Checks the images against the stack record: hex names, indices inside the stack, none twice.
pub fn check(upload: &StackUpload) -> Result<(), Invalid> {
    let stack_len = upload.diagnostics.stack.len();
    if upload.images.len() > stack_len {
        return Err(Invalid::new(
            "images",
            format!("{} images for a stack of {stack_len}", upload.images.len()),
        ));
    }
    for (i, image) in upload.images.iter().enumerate() {
        let field = format!("images[{i}]");
        if !is_sha256_hex(&image.sha256) {
            return Err(Invalid::new(
                &format!("{field}.sha256"),
                "is not a hex SHA-256",
            ));
        }
        if image.record_index.get() >= stack_len {
            return Err(Invalid::new(
                &format!("{field}.stack_index"),
                format!(
                    "{} is outside the stack of {stack_len}",
                    image.record_index.0
                ),
            ));
        }
        if upload.images[..i]
            .iter()
            .any(|other| other.record_index == image.record_index)
        {
            return Err(Invalid::new(
                &format!("{field}.stack_index"),
                format!("{} appears twice", image.record_index.0),
            ));
        }
    }
    Ok(())
}

/// The part of an upload that identifies its content.
#[derive(Serialize)]
struct StackContent<'a> {
    site_index: u32,
    x_steps: i64,
    y_steps: i64,
    diagnostics: &'a StackDiagnostics,
    images: &'a [ImageRef],
}

/// SHA-256 of the upload's content: a retry of the same site hashes the same.
pub fn content_sha256(upload: &StackUpload) -> Result<String, JobError> {
    let content = serde_json::to_vec(&StackContent {
        site_index: upload.site_index,
        x_steps: upload.x_steps,
        y_steps: upload.y_steps,
        diagnostics: &upload.diagnostics,
        images: &upload.images,
    })
    .map_err(|e| JobError::Store(format!("encoding a stack: {e}")))?;
    Ok(sha256_hex(&content))
}

/// The site as it is already stored, when it is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredSite {
    /// Its row.
    pub stack_id: i64,
    /// The content hash it was stored with.
    pub content_sha256: String,
    /// Its outcome's stored name ([`outcome_name`]).
    pub outcome: String,
    /// The attempt that stored it.
    pub attempt: i64,
}

/// What an engine found when a stack's insert wrote nothing (the fence having passed): the
/// facts the verdict is judged from, fetched under the job's lock.
#[derive(Debug, Clone)]
pub struct UnstoredFacts<'a> {
    /// Job id, for messages.
    pub job_id: &'a str,
    /// The site sent.
    pub site_index: u32,
    /// Sites in the job's grid.
    pub grid_sites: u32,
    /// The upload's attempt.
    pub attempt: u32,
    /// The upload's content hash.
    pub content_sha256: &'a str,
    /// The site's stored stack, if any.
    pub stored: Option<StoredSite>,
    /// The first of the upload's images whose blob the job lacks: its position and hash.
    pub missing_blob: Option<(usize, String)>,
}

/// What to do with a stack the insert did not store.
#[derive(Debug, PartialEq)]
pub enum Unstored {
    /// The same content is stored: acknowledge it as a duplicate.
    Duplicate(i64),
    /// An earlier attempt stored the site as failed: this stack replaces that row.
    Replace(i64),
}

/// The one judgement of a stack the insert did not store, on every engine: a site outside the
/// grid, then the stored site (a retry of the same content, a failure an earlier attempt left
/// to redo, or a conflict), then a missing blob, in that order.
pub fn judge_unstored(facts: &UnstoredFacts<'_>) -> Result<Unstored, JobError> {
    if facts.site_index >= facts.grid_sites {
        return Err(Invalid::new(
            "site_index",
            format!(
                "{} is outside the job's {} sites",
                facts.site_index, facts.grid_sites
            ),
        )
        .into());
    }
    let missing = || -> JobError {
        match &facts.missing_blob {
            Some((i, sha256)) => Invalid::new(
                &format!("images[{i}]"),
                format!("blob {sha256} has not been uploaded"),
            )
            .into(),
            None => JobError::Store(
                "the stack was not stored though its fence, site and blobs all check out".into(),
            ),
        }
    };
    let Some(stored) = &facts.stored else {
        return Err(missing());
    };
    if stored.content_sha256 == facts.content_sha256 {
        return Ok(Unstored::Duplicate(stored.stack_id));
    }
    let redoes_a_failure = stored.outcome == outcome_name(StackOutcome::Failed)
        && stored.attempt < i64::from(facts.attempt);
    if redoes_a_failure {
        // Its images must all be there first, as for a new site.
        return match facts.missing_blob {
            None => Ok(Unstored::Replace(stored.stack_id)),
            Some(_) => Err(missing()),
        };
    }
    Err(JobError::conflict(
        super::Conflict::StackConflict,
        format!(
            "site {} of job {} is already stored with different content",
            facts.site_index, facts.job_id
        ),
    ))
}

/// The stored name of a stack's outcome.
pub fn outcome_name(outcome: StackOutcome) -> &'static str {
    outcome.as_str()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(stored: Option<(&str, &str, i64)>, missing: bool) -> UnstoredFacts<'static> {
        UnstoredFacts {
            job_id: "j1",
            site_index: 2,
            grid_sites: 4,
            attempt: 2,
            content_sha256: "new",
            stored: stored.map(|(sha, outcome, attempt)| StoredSite {
                stack_id: 7,
                content_sha256: sha.into(),
                outcome: outcome.into(),
                attempt,
            }),
            missing_blob: missing.then(|| (1, "ab".repeat(32))),
        }
    }

    fn field(e: JobError) -> String {
        match e {
            JobError::Invalid(i) => i.field,
            other => panic!("not invalid: {other:?}"),
        }
    }

    #[test]
    fn a_site_outside_the_grid_is_refused_before_anything_else() {
        let mut f = facts(Some(("new", "accepted", 1)), true);
        f.site_index = 4;
        assert_eq!(field(judge_unstored(&f).unwrap_err()), "site_index");
    }

    #[test]
    fn the_same_content_is_a_duplicate_and_other_content_a_conflict() {
        assert_eq!(
            judge_unstored(&facts(Some(("new", "accepted", 1)), false)).unwrap(),
            Unstored::Duplicate(7)
        );
        let e = judge_unstored(&facts(Some(("old", "accepted", 1)), false)).unwrap_err();
        assert!(
            matches!(
                e,
                JobError::Conflict {
                    kind: crate::jobs::Conflict::StackConflict,
                    ..
                }
            ),
            "{e:?}"
        );
        // A failure stored by this attempt itself is no earlier attempt's to redo.
        let e = judge_unstored(&facts(Some(("old", "failed", 2)), false)).unwrap_err();
        assert!(matches!(e, JobError::Conflict { .. }), "{e:?}");
    }

    #[test]
    fn a_later_attempt_replaces_a_stored_failure_once_its_images_are_there() {
        assert_eq!(
            judge_unstored(&facts(Some(("old", "failed", 1)), false)).unwrap(),
            Unstored::Replace(7)
        );
        assert_eq!(
            field(judge_unstored(&facts(Some(("old", "failed", 1)), true)).unwrap_err()),
            "images[1]"
        );
    }

    #[test]
    fn a_new_site_not_stored_names_its_missing_blob_or_is_a_store_fault() {
        assert_eq!(
            field(judge_unstored(&facts(None, true)).unwrap_err()),
            "images[1]"
        );
        assert!(matches!(
            judge_unstored(&facts(None, false)).unwrap_err(),
            JobError::Store(_)
        ));
    }
}
