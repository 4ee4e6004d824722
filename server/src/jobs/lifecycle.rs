//! The job lifecycle's vocabulary: how an attempt ends, what the event log records, and the
//! rules that decide a job's next state. Stores write these names; nothing else spells them.

pub use bloodscan_protocol::api::JobState;

/// How one attempt ended (the `attempts.outcome` column).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AttemptEnd {
    /// Every site stored and the agent said so.
    Succeeded,
    /// The agent gave the job up.
    Failed,
    /// The same microscope resumed the job under a new attempt (an agent restart).
    Superseded,
    /// No heartbeat within the lease.
    LeaseExpired,
    /// A coordinator cancelled the job.
    Cancelled,
    /// The job ran past the cap on its running time.
    TimedOut,
    /// The microscope's token was revoked.
    Revoked,
}

impl AttemptEnd {
    /// Every ending.
    pub const ALL: [AttemptEnd; 7] = [
        AttemptEnd::Succeeded,
        AttemptEnd::Failed,
        AttemptEnd::Superseded,
        AttemptEnd::LeaseExpired,
        AttemptEnd::Cancelled,
        AttemptEnd::TimedOut,
        AttemptEnd::Revoked,
    ];

    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            AttemptEnd::Succeeded => "succeeded",
            AttemptEnd::Failed => "failed",
            AttemptEnd::Superseded => "superseded",
            AttemptEnd::LeaseExpired => "lease_expired",
            AttemptEnd::Cancelled => "cancelled",
            AttemptEnd::TimedOut => "timed_out",
            AttemptEnd::Revoked => "revoked",
        }
    }

    /// Parses a stored name.
    pub fn parse(s: &str) -> Option<AttemptEnd> {
        AttemptEnd::ALL.into_iter().find(|e| e.as_str() == s)
    }
}

/// What a job's event log records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EventKind {
    /// Submitted.
    Queued,
    /// Leased to a microscope (a new attempt).
    Claimed,
    /// Every site stored.
    Succeeded,
    /// Given up for good.
    Failed,
    /// An attempt failed; the job went back in the queue.
    AttemptFailed,
    /// A lease expired; the job went back in the queue.
    LeaseExpired,
    /// Put back in the queue for another reason (a revoked microscope).
    Requeued,
    /// Cancelled by a coordinator.
    Cancelled,
    /// Past the cap on running time.
    TimedOut,
    /// Its review status was set.
    Reviewed,
    /// A field was marked (or its mark cleared).
    FieldMarked,
    /// A rescan of marked fields was queued (logged on both scans).
    RescanRequested,
    /// The microscope running it moved to another clinic; the job stays its own clinic's.
    MicroscopeMoved,
}

impl EventKind {
    /// Every kind.
    pub const ALL: [EventKind; 13] = [
        EventKind::Queued,
        EventKind::Claimed,
        EventKind::Succeeded,
        EventKind::Failed,
        EventKind::AttemptFailed,
        EventKind::LeaseExpired,
        EventKind::Requeued,
        EventKind::Cancelled,
        EventKind::TimedOut,
        EventKind::Reviewed,
        EventKind::FieldMarked,
        EventKind::RescanRequested,
        EventKind::MicroscopeMoved,
    ];

    /// The stored and wire name.
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::Queued => "queued",
            EventKind::Claimed => "claimed",
            EventKind::Succeeded => "succeeded",
            EventKind::Failed => "failed",
            EventKind::AttemptFailed => "attempt_failed",
            EventKind::LeaseExpired => "lease_expired",
            EventKind::Requeued => "requeued",
            EventKind::Cancelled => "cancelled",
            EventKind::TimedOut => "timed_out",
            EventKind::Reviewed => "reviewed",
            EventKind::FieldMarked => "field_marked",
            EventKind::RescanRequested => "rescan_requested",
            EventKind::MicroscopeMoved => "microscope_moved",
        }
    }

    /// Parses a stored name.
    pub fn parse(s: &str) -> Option<EventKind> {
        EventKind::ALL.into_iter().find(|e| e.as_str() == s)
    }
}

/// Where a job goes when its attempt `attempt` ends without success for `end`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AfterAttempt {
    /// Back in the queue, keeping its stored sites; the event to log.
    Requeue(EventKind),
    /// Failed for good, with the reason.
    Fail(String),
}

/// The retry rule, the one place it is written: an attempt that ends without success sends
/// the job back to the queue until `max_attempts` attempts have failed. `failures` counts this
/// one; an attempt superseded by its own microscope's restart is no failure.
pub fn after_attempt(
    end: AttemptEnd,
    attempt: i64,
    failures: i64,
    max_attempts: i64,
    why: &str,
) -> AfterAttempt {
    if failures < max_attempts {
        return AfterAttempt::Requeue(match end {
            AttemptEnd::Failed => EventKind::AttemptFailed,
            AttemptEnd::LeaseExpired => EventKind::LeaseExpired,
            _ => EventKind::Requeued,
        });
    }
    let limit = format!("retry limit {max_attempts} reached");
    AfterAttempt::Fail(match end {
        AttemptEnd::Failed => format!("attempt {attempt} failed: {why}; {limit}"),
        AttemptEnd::LeaseExpired => format!("lease expired on attempt {attempt}; {limit}"),
        _ => format!("{why} on attempt {attempt}; {limit}"),
    })
}

/// Attempt endings that count against the retry limit.
pub const FAILURES: [AttemptEnd; 3] = [
    AttemptEnd::Failed,
    AttemptEnd::LeaseExpired,
    AttemptEnd::Revoked,
];

/// How a job whose every site is stored ends, from what its sites found: a job with no
/// usable site (each failed, or found no sample) has failed.
pub fn when_every_site_is_stored(usable: u32, failed: u32, no_sample: u32) -> Option<String> {
    (usable == 0).then(|| match (failed, no_sample) {
        (_, 0) => format!("no usable site: all {failed} failed"),
        (0, _) => format!("no sample found at any of {no_sample} sites"),
        _ => format!("no usable site: {failed} failed, {no_sample} without sample"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_are_distinct() {
        for end in AttemptEnd::ALL {
            assert_eq!(AttemptEnd::parse(end.as_str()), Some(end));
        }
        for kind in EventKind::ALL {
            assert_eq!(EventKind::parse(kind.as_str()), Some(kind));
        }
        let mut names: Vec<_> = EventKind::ALL.iter().map(|k| k.as_str()).collect();
        names.dedup();
        assert_eq!(names.len(), EventKind::ALL.len());
        assert_eq!(AttemptEnd::parse("exploded"), None);
    }

    #[test]
    fn the_retry_rule_requeues_until_the_limit() {
        assert_eq!(
            after_attempt(AttemptEnd::LeaseExpired, 1, 1, 5, ""),
            AfterAttempt::Requeue(EventKind::LeaseExpired)
        );
        assert_eq!(
            after_attempt(AttemptEnd::Failed, 4, 4, 5, "no space"),
            AfterAttempt::Requeue(EventKind::AttemptFailed)
        );
        assert_eq!(
            after_attempt(AttemptEnd::Revoked, 2, 2, 5, "revoked"),
            AfterAttempt::Requeue(EventKind::Requeued)
        );
        // Attempt 9 after four restarts is only the fifth failure.
        assert_eq!(
            after_attempt(AttemptEnd::Failed, 9, 4, 5, "no space"),
            AfterAttempt::Requeue(EventKind::AttemptFailed)
        );
        assert_eq!(
            after_attempt(AttemptEnd::Failed, 5, 5, 5, "no space"),
            AfterAttempt::Fail("attempt 5 failed: no space; retry limit 5 reached".into())
        );
        assert!(matches!(
            after_attempt(AttemptEnd::Revoked, 5, 5, 5, "microscope m1 was revoked"),
            AfterAttempt::Fail(why) if why.contains("m1 was revoked") && why.contains("limit 5")
        ));
    }

    #[test]
    fn a_job_with_no_usable_site_has_failed() {
        assert_eq!(when_every_site_is_stored(3, 6, 0), None);
        assert_eq!(
            when_every_site_is_stored(0, 9, 0).as_deref(),
            Some("no usable site: all 9 failed")
        );
        assert_eq!(
            when_every_site_is_stored(0, 0, 4).as_deref(),
            Some("no sample found at any of 4 sites")
        );
        assert!(when_every_site_is_stored(0, 2, 2).is_some());
    }
}
