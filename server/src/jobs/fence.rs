//! Fencing, the one rule: only the current attempt of a job, held by the microscope it was
//! granted to, may write for the job, and only while the job runs (a cancelled or timed-out job
//! lets its last attempt through, so that the heartbeat can tell it to stop). Stores read the
//! facts; this module judges them.

use super::error::{Conflict, JobError};
use super::lifecycle::{AttemptEnd, JobState};

/// What a store reads to fence a request for one attempt of one job.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FenceFacts {
    /// The job's state.
    pub state: JobState,
    /// The job's current attempt.
    pub current_attempt: i64,
    /// Sites the job scans (its list's, else its grid's).
    pub sites_total: i64,
    /// Sites in its grid.
    pub grid_sites: i64,
    /// The microscope the asked-for attempt was granted to, if it ever was.
    pub holder: Option<i64>,
    /// How the asked-for attempt ended, if it has.
    pub ended: Option<AttemptEnd>,
    /// Sites stored so far, by any attempt.
    pub sites_stored: i64,
}

/// The job state an attempt's request finds, once fencing has let it through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fenced {
    /// The job's state (running, or cancelled/timed out for the attempt that held it).
    pub state: JobState,
    /// Sites the job scans (its list's, else its grid's).
    pub sites_total: u32,
    /// Sites in its grid.
    pub grid_sites: u32,
    /// Sites stored so far, by any attempt.
    pub sites_stored: u32,
}

impl Fenced {
    /// Refuses (`job_finished`) work for a job that was cancelled or timed out under the
    /// attempt.
    pub fn require_running(&self, job_id: &str) -> Result<(), JobError> {
        if self.state == JobState::Running {
            Ok(())
        } else {
            Err(JobError::conflict(
                Conflict::JobFinished,
                format!("job {job_id} is {}", self.state.as_str()),
            ))
        }
    }
}

/// Judges `attempt` of `job_id` for microscope `agent_id`: not found for no such job,
/// forbidden for another microscope's attempt, stale for a superseded attempt or a job that no
/// longer runs under it.
pub fn check(
    facts: Option<FenceFacts>,
    job_id: &str,
    agent_id: i64,
    attempt: u32,
) -> Result<Fenced, JobError> {
    let Some(f) = facts else {
        return Err(JobError::NotFound(format!("no job {job_id}")));
    };
    let Some(holder) = f.holder else {
        return Err(JobError::stale(format!(
            "job {job_id} never granted attempt {attempt}"
        )));
    };
    if holder != agent_id {
        return Err(JobError::Forbidden(format!(
            "attempt {attempt} of job {job_id} belongs to another microscope"
        )));
    }
    if i64::from(attempt) != f.current_attempt {
        return Err(JobError::stale(format!(
            "attempt {attempt} of job {job_id} was superseded by attempt {}",
            f.current_attempt
        )));
    }
    let ended_with_the_job = match f.state {
        JobState::Cancelled => f.ended == Some(AttemptEnd::Cancelled),
        JobState::TimedOut => f.ended == Some(AttemptEnd::TimedOut),
        _ => false,
    };
    if f.state != JobState::Running && !ended_with_the_job {
        return Err(JobError::stale(format!(
            "job {job_id} is {}; attempt {attempt} no longer holds it",
            f.state.as_str()
        )));
    }
    Ok(Fenced {
        state: f.state,
        sites_total: u32::try_from(f.sites_total).unwrap_or(0),
        grid_sites: u32::try_from(f.grid_sites).unwrap_or(0),
        sites_stored: u32::try_from(f.sites_stored).unwrap_or(0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn running() -> FenceFacts {
        FenceFacts {
            state: JobState::Running,
            current_attempt: 2,
            sites_total: 4,
            grid_sites: 4,
            holder: Some(7),
            ended: None,
            sites_stored: 1,
        }
    }

    fn refusal(facts: Option<FenceFacts>, agent: i64, attempt: u32) -> String {
        match check(facts, "j", agent, attempt) {
            Err(JobError::NotFound(_)) => "not_found".into(),
            Err(JobError::Forbidden(_)) => "forbidden".into(),
            Err(JobError::Conflict { kind, .. }) => kind.code().into(),
            Err(e) => format!("{e}"),
            Ok(_) => "ok".into(),
        }
    }

    #[test]
    fn the_current_attempt_of_its_holder_passes() {
        let fenced = check(Some(running()), "j", 7, 2).unwrap();
        assert_eq!(fenced.sites_total, 4);
        assert_eq!(fenced.sites_stored, 1);
        assert!(fenced.require_running("j").is_ok());
    }

    #[test]
    fn everyone_else_is_refused_with_the_reason() {
        assert_eq!(refusal(None, 7, 2), "not_found");
        assert_eq!(refusal(Some(running()), 8, 2), "forbidden");
        let never = FenceFacts {
            holder: None,
            ..running()
        };
        assert_eq!(refusal(Some(never), 7, 3), "stale_attempt");
        let superseded = FenceFacts {
            current_attempt: 3,
            ..running()
        };
        assert_eq!(refusal(Some(superseded), 7, 2), "stale_attempt");
        let requeued = FenceFacts {
            state: JobState::Queued,
            ended: Some(AttemptEnd::LeaseExpired),
            ..running()
        };
        assert_eq!(refusal(Some(requeued), 7, 2), "stale_attempt");
    }

    #[test]
    fn a_cancelled_job_lets_the_attempt_it_ended_through_to_hear_stop() {
        let cancelled = FenceFacts {
            state: JobState::Cancelled,
            ended: Some(AttemptEnd::Cancelled),
            ..running()
        };
        let fenced = check(Some(cancelled.clone()), "j", 7, 2).unwrap();
        assert!(matches!(
            fenced.require_running("j"),
            Err(JobError::Conflict {
                kind: Conflict::JobFinished,
                ..
            })
        ));
        // Cancelled after the attempt had already ended another way: stale.
        let after = FenceFacts {
            ended: Some(AttemptEnd::LeaseExpired),
            ..cancelled
        };
        assert_eq!(refusal(Some(after), 7, 2), "stale_attempt");
    }
}
