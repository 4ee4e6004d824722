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
    /// The job's clinic.
    pub clinic_id: i64,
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

/// Judges `attempt` of `job_id` for microscope `agent`: not found for no such job (or one of
/// another clinic the microscope never held that attempt of: it learns nothing of it), forbidden
/// for another microscope's attempt, stale for a superseded attempt or a job that no longer
/// runs under it.
pub fn check(
    facts: Option<FenceFacts>,
    job_id: &str,
    agent: &super::Agent,
    attempt: u32,
) -> Result<Fenced, JobError> {
    let agent_id = agent.id;
    let unknown = || JobError::NotFound(format!("no job {job_id}"));
    let Some(f) = facts else {
        return Err(unknown());
    };
    // A microscope moved to another clinic still holds the attempts it was granted.
    if f.holder != Some(agent_id) && f.clinic_id != agent.clinic_id {
        return Err(unknown());
    }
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
            clinic_id: 1,
        }
    }

    /// Microscope `id` of clinic 1.
    fn agent(id: i64) -> super::super::Agent {
        agent_of(id, 1)
    }

    fn agent_of(id: i64, clinic_id: i64) -> super::super::Agent {
        super::super::Agent {
            id,
            name: format!("m{id}"),
            objective: "100x-oil".into(),
            clinic_id,
        }
    }

    fn refusal(facts: Option<FenceFacts>, agent: super::super::Agent, attempt: u32) -> String {
        match check(facts, "j", &agent, attempt) {
            Err(JobError::NotFound(_)) => "not_found".into(),
            Err(JobError::Forbidden(_)) => "forbidden".into(),
            Err(JobError::Conflict { kind, .. }) => kind.code().into(),
            Err(e) => format!("{e}"),
            Ok(_) => "ok".into(),
        }
    }

    #[test]
    fn the_current_attempt_of_its_holder_passes() {
        let fenced = check(Some(running()), "j", &agent(7), 2).unwrap();
        assert_eq!(fenced.sites_total, 4);
        assert_eq!(fenced.sites_stored, 1);
        assert!(fenced.require_running("j").is_ok());
    }

    #[test]
    fn everyone_else_is_refused_with_the_reason() {
        assert_eq!(refusal(None, agent(7), 2), "not_found");
        assert_eq!(refusal(Some(running()), agent(8), 2), "forbidden");
        let never = FenceFacts {
            holder: None,
            ..running()
        };
        assert_eq!(refusal(Some(never), agent(7), 3), "stale_attempt");
        let superseded = FenceFacts {
            current_attempt: 3,
            ..running()
        };
        assert_eq!(refusal(Some(superseded), agent(7), 2), "stale_attempt");
        let requeued = FenceFacts {
            state: JobState::Queued,
            ended: Some(AttemptEnd::LeaseExpired),
            ..running()
        };
        assert_eq!(refusal(Some(requeued), agent(7), 2), "stale_attempt");
    }

    #[test]
    fn another_clinics_microscope_learns_nothing_and_a_moved_holder_keeps_its_attempt() {
        // Of clinic 2: the same 404 as no job at all, whatever the attempt.
        for attempt in [1, 2, 3] {
            assert_eq!(
                refusal(Some(running()), agent_of(8, 2), attempt),
                "not_found"
            );
        }
        // The holder moved to clinic 2 mid-scan still holds its attempt.
        assert!(check(Some(running()), "j", &agent_of(7, 2), 2).is_ok());
        let never = FenceFacts {
            holder: None,
            ..running()
        };
        assert_eq!(refusal(Some(never), agent_of(7, 2), 3), "not_found");
    }

    #[test]
    fn a_cancelled_job_lets_the_attempt_it_ended_through_to_hear_stop() {
        let cancelled = FenceFacts {
            state: JobState::Cancelled,
            ended: Some(AttemptEnd::Cancelled),
            ..running()
        };
        let fenced = check(Some(cancelled.clone()), "j", &agent(7), 2).unwrap();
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
        assert_eq!(refusal(Some(after), agent(7), 2), "stale_attempt");
    }
}
