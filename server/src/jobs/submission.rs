//! A submission's shared decisions, pure: how an idempotency key is scoped to its user, what a
//! key already used means, and the target columns a job is stored with. Each engine only runs
//! its SQL around them.

use bloodscan_protocol::api::{JobSpec, Target};

use super::error::{Conflict, JobError};
use super::store::Submitted;

/// The stored form of `key` for user `user_id`: keys are each user's own, so one person's key
/// can never return another's job.
pub fn scoped_key(user_id: i64, key: &str) -> String {
    format!("{user_id}:{key}")
}

/// A key already in use: its earlier job when the scan is the same (compared as stored JSON),
/// else a conflict naming the key as the user sent it.
pub fn resubmission(
    key: &str,
    earlier_id: String,
    earlier_spec_json: &str,
    spec_json: &str,
) -> Result<Submitted, JobError> {
    if earlier_spec_json != spec_json {
        return Err(JobError::conflict(
            Conflict::IdempotencyKeyReused,
            format!("idempotency key `{key}` was used for a different scan"),
        ));
    }
    Ok(Submitted::Existing(earlier_id))
}

/// The job's target as its two columns, `(microscope, objective)`: exactly one is set. A named
/// microscope must be registered in the job's clinic (the store checks, under its write); a job
/// for one not yet enrolled waits, marked unschedulable with the reason, like one for an
/// objective none of the clinic's microscopes has.
pub fn target_columns(spec: &JobSpec) -> (Option<&str>, Option<&str>) {
    match &spec.target {
        Target::Microscope(name) => (Some(name.as_str()), None),
        Target::Objective(objective) => (None, Some(objective.as_str())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_scoped_to_their_user() {
        assert_eq!(scoped_key(3, "k"), "3:k");
        assert_ne!(scoped_key(3, "k"), scoped_key(4, "k"));
        // A key that looks scoped is still the user's own.
        assert_eq!(scoped_key(3, "4:k"), "3:4:k");
    }

    #[test]
    fn a_reused_key_returns_the_same_scan_and_refuses_another() {
        assert_eq!(
            resubmission("k", "j1".into(), "{\"a\":1}", "{\"a\":1}").unwrap(),
            Submitted::Existing("j1".into())
        );
        let e = resubmission("k", "j1".into(), "{\"a\":1}", "{\"a\":2}").unwrap_err();
        assert!(
            matches!(&e, JobError::Conflict { kind: Conflict::IdempotencyKeyReused, message } if message.contains("`k`")),
            "{e:?}"
        );
    }
}
