//! What the jobs domain refuses, and why: each kind maps to one HTTP status at the edge, and an
//! invalid value names its field.

use crate::validate::Invalid;

/// Why a conflict was refused (the stable code clients see).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Conflict {
    /// The attempt was superseded, never granted, or no longer holds the job.
    StaleAttempt,
    /// The job already ended (cancelled, timed out, or finished).
    JobFinished,
    /// Success was claimed with sites still missing.
    SitesMissing,
    /// A stored site was sent again with different content.
    StackConflict,
    /// An idempotency key came back with a different scan.
    IdempotencyKeyReused,
    /// The review cannot move so from where the job stands (queued, a rescan still to run).
    ReviewState,
    /// A rescan was asked for with no field marked for one.
    NothingToRescan,
}

impl Conflict {
    /// The stable code.
    pub fn code(self) -> &'static str {
        match self {
            Conflict::StaleAttempt => "stale_attempt",
            Conflict::JobFinished => "job_finished",
            Conflict::SitesMissing => "sites_missing",
            Conflict::StackConflict => "stack_conflict",
            Conflict::IdempotencyKeyReused => "idempotency_key_reused",
            Conflict::ReviewState => "review_state",
            Conflict::NothingToRescan => "nothing_to_rescan",
        }
    }
}

/// A refusal or failure of a jobs operation.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// No such job, stack or microscope (or not visible to the caller).
    #[error("{0}")]
    NotFound(String),
    /// A value failed its check.
    #[error(transparent)]
    Invalid(#[from] Invalid),
    /// Another microscope's attempt.
    #[error("{0}")]
    Forbidden(String),
    /// The request conflicts with the job's state.
    #[error("{message}")]
    Conflict {
        /// Which rule refused it.
        kind: Conflict,
        /// What conflicts, for people.
        message: String,
    },
    /// The store cannot be reached now (a lost database); trying again later may succeed.
    #[error("job store unavailable: {0}")]
    Unavailable(String),
    /// The store's disk is full; nothing was written.
    #[error("job store: no disk space left: {0}")]
    StorageFull(String),
    /// The store failed; details for the log.
    #[error("job store: {0}")]
    Store(String),
}

impl JobError {
    /// A conflict of `kind`.
    pub fn conflict(kind: Conflict, message: impl Into<String>) -> JobError {
        JobError::Conflict {
            kind,
            message: message.into(),
        }
    }

    /// A 409 for an attempt that no longer holds the lease.
    pub fn stale(message: impl Into<String>) -> JobError {
        JobError::conflict(Conflict::StaleAttempt, message)
    }
}
