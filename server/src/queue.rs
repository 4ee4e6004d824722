//! The job queue: submission, claim by long-poll, leases renewed by heartbeat with fencing
//! attempt numbers, completion, cancellation, and the reaper that re-queues expired leases and
//! times out jobs past their cap. Every state change is one writing transaction (a member of the
//! writer's group commit, see [`crate::db`]) that also writes its event; the common paths take
//! few statements, since each is a round trip to the one writer connection.
//!
//! In a statement with a LEFT JOIN, bound values are written `+?N`: with a bare `?N` SQLite's
//! planner marks the statement to be re-prepared whenever that value is rebound, and sqlx
//! clears the bindings on every execution, so the statement was parsed and planned again each
//! time (13 % of the server's CPU in the queue benchmark). The unary plus changes no value or
//! affinity.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use bloodscan_protocol::api::{
    AttemptOutcome, Complete, Heartbeat, HeartbeatReply, JobEvent, JobSpec, JobState, JobView,
    Lease, SubmitJob, Target,
};
use sqlx::SqliteConnection;
use tokio::sync::Notify;

use crate::auth::{Agent, User};
use crate::clock::Clock;
use crate::db::Db;
use crate::error::ApiError;
use crate::validate;

/// Lease and retry policy.
#[derive(Debug, Clone, Copy)]
pub struct QueueConfig {
    /// A lease lasts this long unless renewed, ms.
    pub lease_ms: i64,
    /// Attempts before a job whose leases keep expiring (or that agents fail) is failed.
    pub max_attempts: u32,
    /// Hard cap from first claim to completion, ms.
    pub max_run_ms: i64,
}

impl Default for QueueConfig {
    fn default() -> Self {
        Self {
            lease_ms: 60_000,
            max_attempts: 5,
            // Scans take 1–2 hours; four is a hung job.
            max_run_ms: 4 * 3600 * 1000,
        }
    }
}

/// The queue over the database.
#[derive(Debug, Clone)]
pub struct Queue {
    db: Db,
    clock: Arc<dyn Clock>,
    config: QueueConfig,
    /// Long-polling claimers, woken one per job that becomes claimable.
    waiters: Arc<Waiters>,
    /// Set when the server is stopping: long-polls end at once.
    closing: Arc<std::sync::atomic::AtomicBool>,
}

/// Long-polling claimers, grouped by what they can take, so that a job that becomes claimable
/// wakes one claimer able to take it rather than the whole fleet (1,000 claimers racing for the
/// writer would delay the one that wins).
#[derive(Debug, Default)]
struct Waiters {
    /// One per microscope name (`m:` keys) and per objective (`o:` keys).
    by_key: std::sync::Mutex<HashMap<String, Arc<Notify>>>,
    /// Every claimer: shutdown, and changes whose beneficiaries are unknown.
    everyone: Notify,
    /// Claimers waiting now.
    waiting: std::sync::atomic::AtomicUsize,
}

/// Counts a claimer while it waits.
struct Waiting<'a>(&'a std::sync::atomic::AtomicUsize);

impl<'a> Waiting<'a> {
    fn new(count: &'a std::sync::atomic::AtomicUsize) -> Self {
        count.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Self(count)
    }
}

impl Drop for Waiting<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
    }
}

impl Waiters {
    fn get(&self, key: String) -> Arc<Notify> {
        let mut map = self
            .by_key
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        map.entry(key).or_default().clone()
    }

    /// The two queues `agent` waits on: jobs for it by name, and jobs for its objective.
    fn of(&self, agent: &Agent) -> [Arc<Notify>; 2] {
        [
            self.get(format!("m:{}", agent.name)),
            self.get(format!("o:{}", agent.objective)),
        ]
    }

    /// Wakes one claimer that can take a job with this target (or lets the next one in go
    /// straight to it, if none is waiting).
    fn claimable(&self, microscope: Option<&str>, objective: Option<&str>) {
        match (microscope, objective) {
            (Some(name), _) => self.get(format!("m:{name}")).notify_one(),
            (None, Some(objective)) => self.get(format!("o:{objective}")).notify_one(),
            (None, None) => self.everyone.notify_waiters(),
        }
    }
}

/// A running job whose lease ran out: id, attempt, retry limit and target.
type ExpiredLease = (String, i64, i64, Option<String>, Option<String>);

/// What the reaper did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Reaped {
    /// Jobs put back in the queue after a lease expired.
    pub requeued: u32,
    /// Jobs failed at the retry limit.
    pub failed: u32,
    /// Jobs past the hard cap.
    pub timed_out: u32,
}

#[derive(Debug, sqlx::FromRow)]
struct JobRow {
    id: String,
    state: String,
    spec_json: String,
    attempt: i64,
    microscope: Option<String>,
    sites_done: i64,
    sites_total: i64,
    reason: Option<String>,
    created_ms: i64,
    started_ms: Option<i64>,
    finished_ms: Option<i64>,
}

/// The job view's query, completed by a static tail (sqlx accepts only static SQL).
macro_rules! job_select {
    ($tail:literal) => {
        concat!(
            "SELECT j.id, j.state, j.spec_json, j.attempt, m.name AS microscope,
                    (SELECT COUNT(*) FROM stacks s WHERE s.job_id = j.id) AS sites_done,
                    j.sites_total, j.reason, j.created_ms, j.started_ms, j.finished_ms
               FROM jobs j LEFT JOIN microscopes m ON m.id = j.microscope_id ",
            $tail
        )
    };
}

impl JobRow {
    fn view(self) -> Result<JobView, ApiError> {
        let state = JobState::parse(&self.state)
            .ok_or_else(|| ApiError::Internal(format!("job state `{}`", self.state)))?;
        let spec: JobSpec = serde_json::from_str(&self.spec_json)
            .map_err(|e| ApiError::Internal(format!("stored spec of {}: {e}", self.id)))?;
        Ok(JobView {
            id: self.id,
            state,
            spec,
            attempt: u32::try_from(self.attempt).unwrap_or(0),
            microscope: self.microscope,
            sites_done: u32::try_from(self.sites_done).unwrap_or(0),
            sites_total: u32::try_from(self.sites_total).unwrap_or(0),
            reason: self.reason,
            created_ms: self.created_ms,
            started_ms: self.started_ms,
            finished_ms: self.finished_ms,
        })
    }
}

/// Appends to a job's event log inside the caller's transaction.
pub(crate) async fn event(
    conn: &mut SqliteConnection,
    job_id: &str,
    at_ms: i64,
    kind: &str,
    attempt: Option<u32>,
    detail: &str,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT INTO job_events (job_id, at_ms, kind, attempt, detail) VALUES (?, ?, ?, ?, ?)",
    )
    .bind(job_id)
    .bind(at_ms)
    .bind(kind)
    .bind(attempt)
    .bind(detail)
    .execute(conn)
    .await?;
    Ok(())
}

/// The job state an attempt's request finds, once fencing has let it through.
#[derive(Debug, Clone, Copy)]
pub struct Fenced {
    /// The job's state (running, or cancelled/timed out for the attempt that held it).
    pub state: JobState,
    /// Sites in the grid.
    pub sites_total: u32,
    /// Sites stored so far, by any attempt.
    pub sites_stored: u32,
}

impl Fenced {
    /// Refuses (409 `job_finished`) work for a job that was cancelled or timed out under the
    /// attempt.
    pub fn require_running(&self, job_id: &str) -> Result<(), ApiError> {
        if self.state == JobState::Running {
            Ok(())
        } else {
            Err(ApiError::Conflict {
                code: "job_finished",
                message: format!("job {job_id} is {}", self.state.as_str()),
            })
        }
    }
}

/// What fencing reads: job state, current attempt, sites, the attempt's holder and outcome,
/// and sites stored.
type FenceRow = (String, i64, i64, Option<i64>, Option<String>, i64);

/// Checks that `attempt` of `job_id` is `agent`'s and still current: 404 for no such job, 403
/// for another microscope's attempt, 409 for a superseded attempt or a job no longer running.
/// A cancelled or timed-out job passes with its state so the heartbeat can say "stop".
pub async fn fence(
    conn: &mut SqliteConnection,
    job_id: &str,
    agent: &Agent,
    attempt: u32,
) -> Result<Fenced, ApiError> {
    // One statement: the job, the attempt's holder and the sites stored so far.
    let row: Option<FenceRow> = sqlx::query_as(
        "SELECT j.state, j.attempt, j.sites_total, a.microscope_id, a.outcome,
                (SELECT COUNT(*) FROM stacks s WHERE s.job_id = j.id)
           FROM jobs j LEFT JOIN attempts a ON a.job_id = j.id AND a.attempt = +?2
          WHERE j.id = +?1",
    )
    .bind(job_id)
    .bind(attempt)
    .fetch_optional(conn)
    .await?;
    let Some((state, current, sites_total, holder, ended, sites_stored)) = row else {
        return Err(ApiError::NotFound(format!("no job {job_id}")));
    };
    let Some(holder) = holder else {
        return Err(ApiError::stale(format!(
            "job {job_id} never granted attempt {attempt}"
        )));
    };
    if holder != agent.id {
        return Err(ApiError::Forbidden(format!(
            "attempt {attempt} of job {job_id} belongs to another microscope"
        )));
    }
    if i64::from(attempt) != current {
        return Err(ApiError::stale(format!(
            "attempt {attempt} of job {job_id} was superseded by attempt {current}"
        )));
    }
    let state = JobState::parse(&state)
        .ok_or_else(|| ApiError::Internal(format!("job state `{state}`")))?;
    let live = state == JobState::Running
        || (matches!(state, JobState::Cancelled | JobState::TimedOut)
            && ended.as_deref() == Some(state.as_str()));
    if !live {
        return Err(ApiError::stale(format!(
            "job {job_id} is {}; attempt {attempt} no longer holds it",
            state.as_str()
        )));
    }
    Ok(Fenced {
        state,
        sites_total: u32::try_from(sites_total).unwrap_or(0),
        sites_stored: u32::try_from(sites_stored).unwrap_or(0),
    })
}

/// Puts a job in a final state with its reason (kept as it was when `reason` is None); the
/// lease ends and the finishing time is recorded.
async fn finish(
    conn: &mut SqliteConnection,
    job_id: &str,
    state: JobState,
    now_ms: i64,
    reason: Option<&str>,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "UPDATE jobs SET state = ?, lease_expires_ms = NULL, finished_ms = ?,
                reason = COALESCE(?, reason) WHERE id = ?",
    )
    .bind(state.as_str())
    .bind(now_ms)
    .bind(reason)
    .bind(job_id)
    .execute(conn)
    .await?;
    Ok(())
}

/// Ends the current attempt's row.
pub(crate) async fn end_attempt(
    conn: &mut SqliteConnection,
    job_id: &str,
    attempt: i64,
    now_ms: i64,
    outcome: &str,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "UPDATE attempts SET ended_ms = ?, outcome = ?
          WHERE job_id = ? AND attempt = ? AND ended_ms IS NULL",
    )
    .bind(now_ms)
    .bind(outcome)
    .bind(job_id)
    .bind(attempt)
    .execute(conn)
    .await?;
    Ok(())
}

impl Queue {
    /// A queue over `db` keeping time by `clock`.
    pub fn new(db: Db, clock: Arc<dyn Clock>, config: QueueConfig) -> Self {
        Self {
            db,
            clock,
            config,
            waiters: Arc::default(),
            closing: Arc::default(),
        }
    }

    /// Ends every long-poll now and refuses to start new waits (graceful shutdown would otherwise
    /// wait up to a poll's length).
    pub fn close(&self) {
        self.closing
            .store(true, std::sync::atomic::Ordering::SeqCst);
        self.waiters.everyone.notify_waiters();
    }

    /// Wakes every long-polling claimer: jobs may have become claimable for anyone.
    pub fn wake(&self) {
        self.waiters.everyone.notify_waiters();
    }

    /// Claimers long-polling right now.
    pub fn waiting(&self) -> usize {
        self.waiters
            .waiting
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The policy in force.
    pub fn config(&self) -> QueueConfig {
        self.config
    }

    /// Queues a scan; a repeated idempotency key returns the first job (`false`: not new).
    pub async fn submit(
        &self,
        user: &User,
        submit: SubmitJob,
    ) -> Result<(JobView, bool), ApiError> {
        validate::submission(&submit)?;
        let spec = submit.spec;
        let spec_json =
            serde_json::to_string(&spec).map_err(|e| ApiError::Internal(e.to_string()))?;
        let now_ms = self.clock.now_ms();
        let mut tx = self.db.write().await?;
        if let Some(key) = &submit.idempotency_key {
            let existing: Option<(String, String)> =
                sqlx::query_as("SELECT id, spec_json FROM jobs WHERE idempotency_key = ?")
                    .bind(key)
                    .fetch_optional(&mut *tx)
                    .await?;
            if let Some((id, stored)) = existing {
                tx.rollback().await?;
                if stored != spec_json {
                    return Err(ApiError::Conflict {
                        code: "idempotency_key_reused",
                        message: format!("idempotency key `{key}` was used for a different scan"),
                    });
                }
                return Ok((self.job(&id).await?, false));
            }
        }
        let (target_microscope, target_objective) = match &spec.target {
            Target::Microscope(name) => {
                let known: Option<(i64,)> =
                    sqlx::query_as("SELECT id FROM microscopes WHERE name = ?")
                        .bind(name)
                        .fetch_optional(&mut *tx)
                        .await?;
                if known.is_none() {
                    return Err(ApiError::Invalid(format!(
                        "spec.target.microscope: no microscope named `{name}`"
                    )));
                }
                (Some(name.clone()), None)
            }
            Target::Objective(objective) => (None, Some(objective.clone())),
        };
        let id = uuid::Uuid::new_v4().to_string();
        sqlx::query(
            "INSERT INTO jobs (id, idempotency_key, submitted_by, sample_id, spec_json,
                               target_microscope, target_objective, sites_total, priority,
                               state, max_attempts, created_ms)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 'queued', ?, ?)",
        )
        .bind(&id)
        .bind(&submit.idempotency_key)
        .bind(user.id)
        .bind(&spec.sample_id)
        .bind(&spec_json)
        .bind(target_microscope)
        .bind(target_objective)
        .bind(spec.grid.sites())
        .bind(spec.priority)
        .bind(self.config.max_attempts)
        .bind(now_ms)
        .execute(&mut *tx)
        .await?;
        event(
            &mut tx,
            &id,
            now_ms,
            "queued",
            None,
            &format!("by {}", user.username),
        )
        .await?;
        tx.commit().await?;
        match &spec.target {
            Target::Microscope(name) => self.waiters.claimable(Some(name), None),
            Target::Objective(objective) => self.waiters.claimable(None, Some(objective)),
        }
        Ok((self.job(&id).await?, true))
    }

    /// One job.
    pub async fn job(&self, id: &str) -> Result<JobView, ApiError> {
        let row: Option<JobRow> = sqlx::query_as(job_select!("WHERE j.id = +?"))
            .bind(id)
            .fetch_optional(self.db.reader())
            .await?;
        row.ok_or_else(|| ApiError::NotFound(format!("no job {id}")))?
            .view()
    }

    /// Jobs, newest first, optionally in one state.
    pub async fn jobs(
        &self,
        state: Option<JobState>,
        limit: u32,
    ) -> Result<Vec<JobView>, ApiError> {
        let rows: Vec<JobRow> = sqlx::query_as(job_select!(
            "WHERE (?1 IS NULL OR j.state = ?1) ORDER BY j.created_ms DESC, j.rowid DESC LIMIT ?2"
        ))
        .bind(state.map(JobState::as_str))
        .bind(limit)
        .fetch_all(self.db.reader())
        .await?;
        rows.into_iter().map(JobRow::view).collect()
    }

    /// A job's event log, oldest first.
    pub async fn events(&self, id: &str) -> Result<Vec<JobEvent>, ApiError> {
        self.job(id).await?;
        let rows: Vec<(i64, String, Option<i64>, String)> = sqlx::query_as(
            "SELECT at_ms, kind, attempt, detail FROM job_events WHERE job_id = ? ORDER BY id",
        )
        .bind(id)
        .fetch_all(self.db.reader())
        .await?;
        Ok(rows
            .into_iter()
            .map(|(at_ms, kind, attempt, detail)| JobEvent {
                at_ms,
                kind,
                attempt: attempt.and_then(|a| u32::try_from(a).ok()),
                detail,
            })
            .collect())
    }

    /// Whether any job is claimable by `agent` (a cheap read before taking the write lock).
    async fn anything_for(&self, agent: &Agent) -> Result<bool, ApiError> {
        let (n,): (i64,) = sqlx::query_as(
            "SELECT EXISTS (SELECT 1 FROM jobs WHERE
                 (state = 'queued' AND (target_microscope = ?1
                    OR (target_microscope IS NULL AND target_objective = ?2)))
              OR (state = 'running' AND microscope_id = ?3))",
        )
        .bind(&agent.name)
        .bind(&agent.objective)
        .bind(agent.id)
        .fetch_one(self.db.reader())
        .await?;
        Ok(n != 0)
    }

    /// Leases the best job for `agent` now, if there is one.
    ///
    /// A job this microscope already holds comes first: an agent that restarted resumes it at
    /// once under a new attempt, fencing out its own previous life.
    pub async fn try_claim(&self, agent: &Agent) -> Result<Option<Lease>, ApiError> {
        if !self.anything_for(agent).await? {
            return Ok(None);
        }
        let now_ms = self.clock.now_ms();
        let lease_expires_ms = now_ms + self.config.lease_ms;
        let mut tx = self.db.write_fused().await?;
        // One round trip picks and takes a queued job, unless this microscope holds one (no
        // window for a second claimer), and opens its attempt and event: `changes()` is the row
        // count of the statement before, so the inserts happen exactly when the claim did.
        // (`+?N` keeps SQLite from re-planning the OR for every binding.)
        let fresh: Vec<(String, i64, String)> = tx
            .fused(
                "UPDATE jobs SET state = 'running', attempt = attempt + 1, microscope_id = ?1,
                    lease_expires_ms = ?2, started_ms = COALESCE(started_ms, ?3)
              WHERE id = (SELECT id FROM jobs WHERE state = 'queued'
                            AND (target_microscope = +?4
                                 OR (target_microscope IS NULL AND target_objective = +?5))
                          ORDER BY priority DESC, created_ms, rowid LIMIT 1)
                AND NOT EXISTS (SELECT 1 FROM jobs WHERE state = 'running' AND microscope_id = ?1)
              RETURNING id, attempt, spec_json;
             INSERT INTO attempts (job_id, attempt, microscope_id, started_ms)
                  SELECT id, attempt, ?1, ?3 FROM jobs
                   WHERE changes() = 1 AND state = 'running' AND microscope_id = ?1;
             INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
                  SELECT job_id, ?3, 'claimed', attempt, ?6 FROM attempts
                   WHERE changes() = 1 AND rowid = last_insert_rowid()",
                async |conn, sql| {
                    sqlx::query_as(sql)
                        .bind(agent.id)
                        .bind(lease_expires_ms)
                        .bind(now_ms)
                        .bind(&agent.name)
                        .bind(&agent.objective)
                        .bind(format!("by {}", agent.name))
                        .fetch_all(conn)
                        .await
                },
            )
            .await?;
        let (job_id, attempt, spec_json) = match fresh.into_iter().next() {
            Some(claimed) => claimed,
            None => {
                let Some(resumed) = self
                    .resume(&mut tx, agent, now_ms, lease_expires_ms)
                    .await?
                else {
                    tx.rollback().await?;
                    return Ok(None);
                };
                sqlx::query(
                    "INSERT INTO attempts (job_id, attempt, microscope_id, started_ms)
                          VALUES (?1, ?2, ?3, ?4);
                     INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
                          VALUES (?1, ?4, 'claimed', ?2, ?5)",
                )
                .bind(&resumed.0)
                .bind(resumed.1)
                .bind(agent.id)
                .bind(now_ms)
                .bind(format!("by {}", agent.name))
                .execute(&mut *tx)
                .await?;
                resumed
            }
        };
        let attempt = u32::try_from(attempt).map_err(|e| ApiError::Internal(e.to_string()))?;
        tx.commit().await?;
        // Read after the commit, off the writer: once this attempt holds the job, only it can
        // store sites, so the set cannot have grown. A first attempt has none.
        let completed: Vec<(i64,)> = if attempt > 1 {
            sqlx::query_as("SELECT site_index FROM stacks WHERE job_id = ? ORDER BY site_index")
                .bind(&job_id)
                .fetch_all(self.db.reader())
                .await?
        } else {
            Vec::new()
        };
        let spec: JobSpec =
            serde_json::from_str(&spec_json).map_err(|e| ApiError::Internal(e.to_string()))?;
        Ok(Some(Lease {
            job_id,
            attempt,
            spec,
            completed_sites: completed
                .into_iter()
                .filter_map(|(i,)| u32::try_from(i).ok())
                .collect(),
            lease_s: u32::try_from(self.config.lease_ms / 1000).unwrap_or(u32::MAX),
            lease_expires_ms,
        }))
    }

    /// Takes over the job `agent` already holds under a new attempt, ending the old one.
    async fn resume(
        &self,
        conn: &mut SqliteConnection,
        agent: &Agent,
        now_ms: i64,
        lease_expires_ms: i64,
    ) -> Result<Option<(String, i64, String)>, ApiError> {
        let previous: Option<(String, i64)> = sqlx::query_as(
            "SELECT id, attempt FROM jobs WHERE state = 'running' AND microscope_id = ?
              ORDER BY started_ms LIMIT 1",
        )
        .bind(agent.id)
        .fetch_optional(&mut *conn)
        .await?;
        let Some((id, attempt)) = previous else {
            return Ok(None);
        };
        end_attempt(&mut *conn, &id, attempt, now_ms, "superseded").await?;
        Ok(sqlx::query_as(
            "UPDATE jobs SET attempt = attempt + 1, lease_expires_ms = ?
              WHERE id = ? RETURNING id, attempt, spec_json",
        )
        .bind(lease_expires_ms)
        .bind(&id)
        .fetch_optional(conn)
        .await?)
    }

    /// Claims, waiting up to `wait` for a job to become claimable.
    pub async fn claim(&self, agent: &Agent, wait: Duration) -> Result<Option<Lease>, ApiError> {
        let deadline = tokio::time::Instant::now() + wait;
        let [by_name, by_objective] = self.waiters.of(agent);
        let mut woken_by: Option<&Notify> = None;
        loop {
            // Registered before looking, so a job queued in between still wakes us.
            let named = by_name.notified();
            let kind = by_objective.notified();
            let any = self.waiters.everyone.notified();
            tokio::pin!(named, kind, any);
            named.as_mut().enable();
            kind.as_mut().enable();
            any.as_mut().enable();
            match self.try_claim(agent).await {
                Ok(Some(lease)) => return Ok(Some(lease)),
                Ok(None) => {}
                Err(e) => {
                    // The wake this claimer took stands for a job another claimer may take.
                    if let Some(notify) = woken_by {
                        notify.notify_one();
                    }
                    return Err(e);
                }
            }
            if self.closing.load(std::sync::atomic::Ordering::SeqCst) {
                return Ok(None);
            }
            let _waiting = Waiting::new(&self.waiters.waiting);
            woken_by = tokio::select! {
                () = named => Some(&*by_name),
                () = kind => Some(&*by_objective),
                () = any => None,
                () = tokio::time::sleep_until(deadline) => return Ok(None),
            };
        }
    }

    /// Renews the lease of the current attempt and records progress; the reply says whether a
    /// coordinator cancelled the job (or it timed out).
    pub async fn heartbeat(
        &self,
        agent: &Agent,
        job_id: &str,
        beat: &Heartbeat,
    ) -> Result<HeartbeatReply, ApiError> {
        let now_ms = self.clock.now_ms();
        let mut tx = self.db.write().await?;
        let fenced = fence(&mut tx, job_id, agent, beat.attempt).await?;
        if fenced.state != JobState::Running {
            tx.rollback().await?;
            return Ok(HeartbeatReply {
                lease_expires_ms: now_ms,
                cancel: true,
            });
        }
        let lease_expires_ms = now_ms + self.config.lease_ms;
        let progress =
            serde_json::to_string(&beat.progress).map_err(|e| ApiError::Internal(e.to_string()))?;
        sqlx::query("UPDATE jobs SET lease_expires_ms = ?, progress_json = ? WHERE id = ?")
            .bind(lease_expires_ms)
            .bind(progress)
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(HeartbeatReply {
            lease_expires_ms,
            cancel: false,
        })
    }

    /// Ends the current attempt. Success needs every site stored; a failure re-queues the job
    /// (resuming where it stopped) until the retry limit.
    pub async fn complete(
        &self,
        agent: &Agent,
        job_id: &str,
        complete: &Complete,
    ) -> Result<JobView, ApiError> {
        let now_ms = self.clock.now_ms();
        let mut tx = self.db.write_fused().await?;
        let attempt = i64::from(complete.attempt);
        // Checked once here; a bad reason is reported after the fence, which speaks first.
        let reason_checked = complete
            .reason
            .as_deref()
            .map_or(Ok(()), |r| validate::text("reason", r, 1000));
        if complete.outcome == AttemptOutcome::Succeeded && reason_checked.is_ok() {
            // The common case in one round trip: the fence and the sites check are the first
            // UPDATE's guard, and each later statement runs only if the one before changed its
            // row. Otherwise the path below says why, and its error rolls back anything written.
            let event: Vec<(i64,)> = tx
                .fused(
                    "UPDATE jobs SET state = 'succeeded', lease_expires_ms = NULL, finished_ms = ?1
                  WHERE id = ?2 AND state = 'running' AND attempt = ?3
                    AND EXISTS (SELECT 1 FROM attempts a
                                 WHERE a.job_id = ?2 AND a.attempt = ?3 AND a.microscope_id = ?4)
                    AND (SELECT COUNT(*) FROM stacks s WHERE s.job_id = ?2) >= sites_total;
                 UPDATE attempts SET ended_ms = ?1, outcome = 'succeeded'
                  WHERE changes() = 1 AND job_id = ?2 AND attempt = ?3 AND ended_ms IS NULL;
                 INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
                      SELECT ?2, ?1, 'succeeded', ?3, '' WHERE changes() = 1 RETURNING id",
                    async |conn, sql| {
                        sqlx::query_as(sql)
                            .bind(now_ms)
                            .bind(job_id)
                            .bind(attempt)
                            .bind(agent.id)
                            .fetch_all(conn)
                            .await
                    },
                )
                .await?;
            // The event is written last and only if everything before it was.
            if !event.is_empty() {
                tx.commit().await?;
                return self.job(job_id).await;
            }
        }
        let fenced = fence(&mut tx, job_id, agent, complete.attempt).await?;
        fenced.require_running(job_id)?;
        reason_checked?;
        let reason = complete.reason.as_deref().unwrap_or("no reason given");
        let mut requeued: Option<(Option<String>, Option<String>)> = None;
        match complete.outcome {
            AttemptOutcome::Succeeded => {
                if fenced.sites_stored < fenced.sites_total {
                    return Err(ApiError::Conflict {
                        code: "sites_missing",
                        message: format!(
                            "job {job_id} has {} of {} sites stored; upload the rest first",
                            fenced.sites_stored, fenced.sites_total
                        ),
                    });
                }
                // With the fence passed and every site stored, the guarded write above has
                // completed the job; reaching here means the two disagree.
                return Err(ApiError::Internal(format!(
                    "job {job_id}: fenced in with every site stored, yet not completed"
                )));
            }
            AttemptOutcome::Failed => {
                end_attempt(&mut tx, job_id, attempt, now_ms, "failed").await?;
                let (max_attempts,): (i64,) =
                    sqlx::query_as("SELECT max_attempts FROM jobs WHERE id = ?")
                        .bind(job_id)
                        .fetch_one(&mut *tx)
                        .await?;
                if attempt >= max_attempts {
                    let why = format!("attempt {attempt} of {max_attempts} failed: {reason}");
                    finish(&mut tx, job_id, JobState::Failed, now_ms, Some(&why)).await?;
                    event(
                        &mut tx,
                        job_id,
                        now_ms,
                        "failed",
                        Some(complete.attempt),
                        &why,
                    )
                    .await?;
                } else {
                    requeued = sqlx::query_as(
                        "UPDATE jobs SET state = 'queued', lease_expires_ms = NULL WHERE id = ?
                         RETURNING target_microscope, target_objective",
                    )
                    .bind(job_id)
                    .fetch_optional(&mut *tx)
                    .await?;
                    event(
                        &mut tx,
                        job_id,
                        now_ms,
                        "attempt_failed",
                        Some(complete.attempt),
                        reason,
                    )
                    .await?;
                }
            }
        }
        tx.commit().await?;
        if let Some((microscope, objective)) = requeued {
            self.waiters
                .claimable(microscope.as_deref(), objective.as_deref());
        }
        self.job(job_id).await
    }

    /// Cancels a queued or running job; a running one learns it from its next heartbeat.
    pub async fn cancel(
        &self,
        user: &User,
        job_id: &str,
        reason: Option<&str>,
    ) -> Result<JobView, ApiError> {
        if let Some(r) = reason {
            validate::text("reason", r, 1000)?;
        }
        let now_ms = self.clock.now_ms();
        let mut tx = self.db.write().await?;
        let row: Option<(String, i64)> =
            sqlx::query_as("SELECT state, attempt FROM jobs WHERE id = ?")
                .bind(job_id)
                .fetch_optional(&mut *tx)
                .await?;
        let Some((state, attempt)) = row else {
            return Err(ApiError::NotFound(format!("no job {job_id}")));
        };
        if state != "queued" && state != "running" {
            return Err(ApiError::Conflict {
                code: "job_finished",
                message: format!("job {job_id} is already {state}"),
            });
        }
        let why = format!(
            "cancelled by {}: {}",
            user.username,
            reason.unwrap_or("no reason given")
        );
        finish(&mut tx, job_id, JobState::Cancelled, now_ms, Some(&why)).await?;
        if state == "running" {
            end_attempt(&mut tx, job_id, attempt, now_ms, "cancelled").await?;
        }
        event(&mut tx, job_id, now_ms, "cancelled", None, &why).await?;
        tx.commit().await?;
        self.job(job_id).await
    }

    /// Re-queues jobs whose lease expired (or fails them at the retry limit) and times out jobs
    /// past the hard cap. The server runs it every second; tests call it after moving the clock.
    pub async fn reap(&self) -> Result<Reaped, ApiError> {
        let now_ms = self.clock.now_ms();
        let mut reaped = Reaped::default();
        let mut tx = self.db.write().await?;
        let over: Vec<(String, String, i64)> = sqlx::query_as(
            "SELECT id, state, attempt FROM jobs
              WHERE state IN ('queued', 'running') AND started_ms IS NOT NULL AND started_ms + ? < ?",
        )
        .bind(self.config.max_run_ms)
        .bind(now_ms)
        .fetch_all(&mut *tx)
        .await?;
        for (id, state, attempt) in over {
            let why = format!(
                "ran past the {} min cap on a job's running time",
                self.config.max_run_ms / 60_000
            );
            finish(&mut tx, &id, JobState::TimedOut, now_ms, Some(&why)).await?;
            if state == "running" {
                end_attempt(&mut tx, &id, attempt, now_ms, "timed_out").await?;
            }
            event(&mut tx, &id, now_ms, "timed_out", None, &why).await?;
            reaped.timed_out += 1;
        }
        let expired: Vec<ExpiredLease> = sqlx::query_as(
            "SELECT id, attempt, max_attempts, target_microscope, target_objective FROM jobs
              WHERE state = 'running' AND lease_expires_ms < ?",
        )
        .bind(now_ms)
        .fetch_all(&mut *tx)
        .await?;
        let mut requeued = Vec::new();
        for (id, attempt, max_attempts, microscope, objective) in expired {
            end_attempt(&mut tx, &id, attempt, now_ms, "lease_expired").await?;
            let attempt_u32 = u32::try_from(attempt).ok();
            if attempt >= max_attempts {
                let why = format!(
                    "lease expired on attempt {attempt}; retry limit {max_attempts} reached"
                );
                finish(&mut tx, &id, JobState::Failed, now_ms, Some(&why)).await?;
                event(&mut tx, &id, now_ms, "failed", attempt_u32, &why).await?;
                reaped.failed += 1;
            } else {
                sqlx::query(
                    "UPDATE jobs SET state = 'queued', lease_expires_ms = NULL WHERE id = ?",
                )
                .bind(&id)
                .execute(&mut *tx)
                .await?;
                event(
                    &mut tx,
                    &id,
                    now_ms,
                    "lease_expired",
                    attempt_u32,
                    "re-queued; completed sites kept",
                )
                .await?;
                reaped.requeued += 1;
                requeued.push((microscope, objective));
            }
        }
        tx.commit().await?;
        for (microscope, objective) in requeued {
            self.waiters
                .claimable(microscope.as_deref(), objective.as_deref());
        }
        Ok(reaped)
    }

    /// Jobs by state and the number of live leases, for `/metrics`.
    pub async fn depth(&self) -> Result<Vec<(JobState, i64)>, ApiError> {
        let rows: Vec<(String, i64)> =
            sqlx::query_as("SELECT state, COUNT(*) FROM jobs GROUP BY state")
                .fetch_all(self.db.reader())
                .await?;
        Ok(JobState::ALL
            .into_iter()
            .map(|state| {
                let n = rows
                    .iter()
                    .find(|(s, _)| s == state.as_str())
                    .map_or(0, |(_, n)| *n);
                (state, n)
            })
            .collect())
    }
}
