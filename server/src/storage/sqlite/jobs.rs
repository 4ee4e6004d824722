//! [`JobStore`] on SQLite: each operation one writing transaction on the group-commit writer
//! (see the parent module), the common paths in as few round trips as the statements allow.
//!
//! In a statement with a join, bound values are written `+?N`: with a bare `?N` SQLite's
//! planner marks the statement to be re-prepared whenever that value is rebound, and sqlx
//! clears the bindings on every execution, so the statement was parsed and planned again each
//! time (13 % of the server's CPU in the queue benchmark). The unary plus changes no value or
//! affinity.

use async_trait::async_trait;
use bloodscan_protocol::StackDiagnostics;
use bloodscan_protocol::api::{
    AttemptOutcome, ImageRef, JobEvent, JobView, StackReceipt, StackSummary,
};
use sqlx::SqliteConnection;

use super::Db;
use crate::jobs::access::Scope;
use crate::jobs::fence::{self, FenceFacts, Fenced};
use crate::jobs::lifecycle::{
    AfterAttempt, AttemptEnd, EventKind, FAILURES, JobState, after_attempt,
    when_every_site_is_stored,
};
use crate::jobs::store::{
    Agent, Beat, BlobRecorded, Claimed, Ended, JobFilter, JobStore, JobTarget, NewBlob, NewJob,
    NewStack, ReapBatch, SiteRecord, StackFacts, Submitted,
};
use crate::jobs::submission;
use crate::jobs::uploads::{StoredSite, Unstored, UnstoredFacts, judge_unstored};
use crate::jobs::{Conflict, JobError};
use crate::storage::rows::{
    JobRow, SiteRow, StackColumns, StackFactsRow, StackRow, diagnostics_of, job_select, json,
    site_records, spec_of, stack_summaries, state_of,
};

/// The jobs domain's state in the SQLite database.
#[derive(Debug, Clone)]
pub struct SqliteJobStore {
    db: Db,
}

impl SqliteJobStore {
    /// The store over an open database.
    pub fn new(db: Db) -> Self {
        Self { db }
    }
}

/// The fencing rule ([`fence::check`]) as a write's guard: attempt `?2` of job `?1` is the
/// current one, held by microscope `?3`, and the job runs. When a guarded write changes
/// nothing, the store reads the facts and the rule says why.
macro_rules! holds_lease {
    () => {
        "EXISTS (SELECT 1 FROM jobs j JOIN attempts a ON a.job_id = j.id AND a.attempt = j.attempt
                  WHERE j.id = +?1 AND j.state = 'running' AND j.attempt = +?2
                    AND a.microscope_id = +?3)"
    };
}

crate::storage::lifecycle_sql::lifecycle_steps!(SqliteConnection, lock: "", skip_locked: "");
crate::storage::read_sql::job_reads!(&sqlx::SqlitePool);
crate::storage::review_sql::review_steps!(SqliteConnection, &sqlx::SqlitePool, lock: "");
crate::storage::clinic_sql::clinic_steps!(SqliteConnection, &sqlx::SqlitePool, lock: "");

/// What fencing reads: job state, current attempt, sites, the attempt's holder and outcome,
/// sites stored and the job's clinic.
type FenceRow = (String, i64, i64, i64, Option<i64>, Option<String>, i64, i64);

/// Reads the facts [`fence::check`] judges, in one statement.
async fn fence_facts(
    conn: &mut SqliteConnection,
    job_id: &str,
    attempt: u32,
) -> Result<Option<FenceFacts>, JobError> {
    let row: Option<FenceRow> = sqlx::query_as(
        "SELECT j.state, j.attempt, j.sites_total, COALESCE(j.grid_sites, j.sites_total),
                a.microscope_id, a.outcome,
                (SELECT COUNT(*) FROM stacks s WHERE s.job_id = j.id), j.clinic_id
           FROM jobs j LEFT JOIN attempts a ON a.job_id = j.id AND a.attempt = +?2
          WHERE j.id = +?1",
    )
    .bind(job_id)
    .bind(attempt)
    .fetch_optional(conn)
    .await?;
    let Some((
        state,
        current_attempt,
        sites_total,
        grid_sites,
        holder,
        ended,
        sites_stored,
        clinic_id,
    )) = row
    else {
        return Ok(None);
    };
    let ended = match ended {
        None => None,
        Some(e) => Some(
            AttemptEnd::parse(&e)
                .ok_or_else(|| JobError::Store(format!("attempt outcome `{e}`")))?,
        ),
    };
    Ok(Some(FenceFacts {
        state: state_of(&state)?,
        current_attempt,
        sites_total,
        grid_sites,
        holder,
        ended,
        sites_stored,
        clinic_id,
    }))
}

async fn fenced(
    conn: &mut SqliteConnection,
    agent: &Agent,
    job_id: &str,
    attempt: u32,
) -> Result<Fenced, JobError> {
    let facts = fence_facts(conn, job_id, attempt).await?;
    fence::check(facts, job_id, agent, attempt)
}

/// Completes a job whose current attempt holds it with every site stored and one usable, in
/// one round trip:
/// the fence and the sites check guard the first UPDATE, and each later statement runs only if
/// the one before changed its row (`changes()`).
const COMPLETE_SUCCEEDED: &str = concat!(
    "UPDATE jobs SET state = 'succeeded', lease_expires_ms = NULL, finished_ms = ?4
      WHERE id = ?1 AND ",
    holds_lease!(),
    " AND (SELECT COUNT(*) FROM stacks s WHERE s.job_id = ?1) >= sites_total
       AND EXISTS (SELECT 1 FROM stacks s WHERE s.job_id = ?1
                    AND s.outcome NOT IN ('failed', 'no_sample'));
     UPDATE attempts SET ended_ms = ?4, outcome = 'succeeded'
      WHERE changes() = 1 AND job_id = ?1 AND attempt = ?2 AND ended_ms IS NULL;
     INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
          SELECT ?1, ?4, 'succeeded', ?2, '' WHERE changes() = 1 RETURNING id"
);

/// A stack and its image rows, written only if the fence passes, the site is in the job and
/// the job holds every image's blob; the image rows follow only if the stack went in.
const STORE_STACK: &str = concat!(
    "INSERT INTO stacks (job_id, site_index, attempt, x_steps, y_steps, outcome, sharpest_index,
                        focused_index, fitted_peak_z_steps, warnings_json, modelled_s, wall_s,
                        diagnostics_json, content_sha256, created_ms)
    SELECT ?1, ?4, ?2, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16
     WHERE ",
    holds_lease!(),
    " AND +?4 < (SELECT COALESCE(grid_sites, sites_total) FROM jobs WHERE id = +?1)
       AND NOT EXISTS (SELECT 1 FROM json_each(?17) i
                         LEFT JOIN job_blobs b
                                ON b.job_id = ?1 AND b.sha256 = json_extract(i.value, '$.sha256')
                        WHERE b.sha256 IS NULL)
    ON CONFLICT (job_id, site_index) DO NOTHING RETURNING id;
    INSERT INTO stack_images (stack_id, stack_index, z_steps, sha256)
    SELECT (SELECT id FROM stacks WHERE job_id = ?1 AND site_index = ?4),
           json_extract(i.value, '$.stack_index'), json_extract(i.value, '$.z_steps'),
           json_extract(i.value, '$.sha256')
      FROM json_each(?17) i WHERE changes() = 1"
);

/// One microscope's claim in one round trip: pick and take a queued job, unless this
/// microscope holds one (no window for a second claimer), and open its attempt and event.
const CLAIM_QUEUED: &str = "
    UPDATE jobs SET state = 'running', attempt = attempt + 1, microscope_id = ?1,
        lease_expires_ms = ?2, started_ms = COALESCE(started_ms, ?3)
     WHERE id = (SELECT id FROM jobs WHERE state = 'queued'
                   AND (target_microscope = +?4
                        OR (target_microscope IS NULL AND target_objective = +?5))
                   AND clinic_id = (SELECT clinic_id FROM microscopes WHERE id = ?1)
                 ORDER BY priority DESC, created_ms, rowid LIMIT 1)
       AND NOT EXISTS (SELECT 1 FROM jobs WHERE state = 'running' AND microscope_id = ?1)
     RETURNING id, attempt, spec_json;
    INSERT INTO attempts (job_id, attempt, microscope_id, started_ms)
         SELECT id, attempt, ?1, ?3 FROM jobs
          WHERE changes() = 1 AND state = 'running' AND microscope_id = ?1;
    INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
         SELECT job_id, ?3, 'claimed', attempt, ?6 FROM attempts
          WHERE changes() = 1 AND rowid = last_insert_rowid()";

impl SqliteJobStore {
    /// Whether any job is claimable by `agent` (a cheap read before taking the write lock).
    async fn anything_for(&self, agent: &Agent) -> Result<bool, JobError> {
        let (n,): (i64,) = sqlx::query_as(
            "SELECT EXISTS (SELECT 1 FROM jobs WHERE
                 (state = 'queued' AND (target_microscope = ?1
                    OR (target_microscope IS NULL AND target_objective = ?2))
                  AND clinic_id = (SELECT clinic_id FROM microscopes WHERE id = ?3))
              OR (state = 'running' AND microscope_id = ?3))",
        )
        .bind(&agent.name)
        .bind(&agent.objective)
        .bind(agent.id)
        .fetch_one(self.db.reader())
        .await?;
        Ok(n != 0)
    }

    /// Takes over the job `agent` already holds under a new attempt, ending the old one.
    async fn resume(
        conn: &mut SqliteConnection,
        agent: &Agent,
        now_ms: i64,
        lease_expires_ms: i64,
    ) -> Result<Option<(String, i64, String)>, JobError> {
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
        end_attempt(&mut *conn, &id, attempt, now_ms, AttemptEnd::Superseded).await?;
        let resumed: Option<(String, i64, String)> = sqlx::query_as(
            "UPDATE jobs SET attempt = attempt + 1, lease_expires_ms = ?
              WHERE id = ? RETURNING id, attempt, spec_json",
        )
        .bind(lease_expires_ms)
        .bind(&id)
        .fetch_optional(&mut *conn)
        .await?;
        let Some(resumed) = resumed else {
            return Ok(None);
        };
        open_attempt(conn, &resumed.0, resumed.1, agent, now_ms).await?;
        Ok(Some(resumed))
    }

    /// The first image whose blob the job does not hold.
    async fn first_missing_blob(
        &self,
        job_id: &str,
        images: &[ImageRef],
    ) -> Result<Option<(usize, String)>, JobError> {
        // Blob rows are committed before their upload is acknowledged, so the read pool sees them.
        for (i, image) in images.iter().enumerate() {
            if self.held_blob_size(job_id, &image.sha256).await?.is_none() {
                return Ok(Some((i, image.sha256.clone())));
            }
        }
        Ok(None)
    }
}

#[async_trait]
impl JobStore for SqliteJobStore {
    async fn submit(&self, job: NewJob<'_>) -> Result<Submitted, JobError> {
        let spec_json = json(job.spec)?;
        let scoped_key = job
            .idempotency_key
            .map(|key| submission::scoped_key(job.submitted_by, key));
        let mut tx = self.db.write().await?;
        if let (Some(key), Some(scoped)) = (job.idempotency_key, &scoped_key) {
            let existing: Option<(String, String)> =
                sqlx::query_as("SELECT id, spec_json FROM jobs WHERE idempotency_key = ?")
                    .bind(scoped)
                    .fetch_optional(&mut *tx)
                    .await?;
            if let Some((id, stored)) = existing {
                tx.rollback().await?;
                return submission::resubmission(key, id, &stored, &spec_json);
            }
        }
        let (target_microscope, target_objective) = submission::target_columns(job.spec);
        if let Err(e) = target_in_clinic(&mut tx, target_microscope, job.clinic_id).await {
            tx.rollback().await?;
            return Err(e);
        }
        sqlx::query(
            "INSERT INTO jobs (id, idempotency_key, submitted_by, sample_id, spec_json,
                               target_microscope, target_objective, sites_total, priority,
                               state, max_attempts, created_ms, grid_sites, rescan_of, clinic_id)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 'queued', ?, ?, ?, ?, ?)",
        )
        .bind(job.id)
        .bind(&scoped_key)
        .bind(job.submitted_by)
        .bind(&job.spec.sample_id)
        .bind(&spec_json)
        .bind(target_microscope)
        .bind(target_objective)
        .bind(job.spec.site_count())
        .bind(job.spec.priority)
        .bind(job.max_attempts)
        .bind(job.now_ms)
        .bind(job.spec.grid.sites())
        .bind(job.rescan_of)
        .bind(job.clinic_id)
        .execute(&mut *tx)
        .await?;
        let detail = format!("by {}", job.username);
        event(
            &mut tx,
            job.id,
            job.now_ms,
            EventKind::Queued,
            None,
            &detail,
        )
        .await?;
        if let Some(original) = job.rescan_of {
            link_rescan_in(&mut tx, &job, original).await?;
        }
        tx.commit().await?;
        Ok(Submitted::New(job.id.to_owned()))
    }

    async fn job(&self, id: &str, scope: Scope) -> Result<Option<JobView>, JobError> {
        let row: Option<JobRow> = sqlx::query_as(job_select!(
            "WHERE j.id = +?1 AND ",
            crate::storage::clinic_sql::in_scope!("?2", "?3")
        ))
        .bind(id)
        .bind(scope.all)
        .bind(scope.user_id)
        .fetch_optional(self.db.reader())
        .await?;
        row.map(JobRow::view).transpose()
    }

    async fn jobs(
        &self,
        scope: Scope,
        filter: JobFilter<'_>,
        limit: u32,
    ) -> Result<Vec<JobView>, JobError> {
        let rows: Vec<JobRow> = sqlx::query_as(job_select!(
            "WHERE (?1 IS NULL OR j.state = ?1) AND (?2 IS NULL OR c.name = ?2)
               AND (?3 IS NULL OR j.review_status = ?3) AND ",
            crate::storage::clinic_sql::in_scope!("?4", "?5"),
            " ORDER BY j.created_ms DESC, j.rowid DESC LIMIT ?6"
        ))
        .bind(filter.state.map(JobState::as_str))
        .bind(filter.clinic)
        .bind(filter.review.map(bloodscan_protocol::ReviewStatus::as_str))
        .bind(scope.all)
        .bind(scope.user_id)
        .bind(limit)
        .fetch_all(self.db.reader())
        .await?;
        rows.into_iter().map(JobRow::view).collect()
    }

    async fn clinics(&self) -> Result<Vec<(i64, String)>, JobError> {
        read_clinics(self.db.reader()).await
    }

    async fn move_microscope(
        &self,
        name: &str,
        clinic_id: i64,
        now_ms: i64,
    ) -> Result<Option<bloodscan_protocol::clinics::Moved>, JobError> {
        let mut tx = self.db.write().await?;
        let moved = move_in(&mut tx, name, clinic_id, now_ms).await?;
        tx.commit().await?;
        Ok(moved)
    }

    async fn blob_visible(&self, sha256: &str, scope: Scope) -> Result<bool, JobError> {
        read_blob_visible(self.db.reader(), sha256, scope).await
    }

    async fn events(&self, id: &str) -> Result<Vec<JobEvent>, JobError> {
        read_events(self.db.reader(), id).await
    }

    async fn claim(
        &self,
        agent: &Agent,
        now_ms: i64,
        lease_expires_ms: i64,
    ) -> Result<Option<Claimed>, JobError> {
        if !self.anything_for(agent).await? {
            return Ok(None);
        }
        let mut tx = self.db.write_fused().await?;
        let fresh: Vec<(String, i64, String)> = tx
            .fused(CLAIM_QUEUED, async |conn, sql| {
                sqlx::query_as(sql)
                    .bind(agent.id)
                    .bind(lease_expires_ms)
                    .bind(now_ms)
                    .bind(&agent.name)
                    .bind(&agent.objective)
                    .bind(format!("by {}", agent.name))
                    .fetch_all(conn)
                    .await
            })
            .await?;
        let (job_id, attempt, spec_json) = match fresh.into_iter().next() {
            Some(claimed) => claimed,
            None => match Self::resume(&mut tx, agent, now_ms, lease_expires_ms).await? {
                Some(resumed) => resumed,
                None => {
                    tx.rollback().await?;
                    return Ok(None);
                }
            },
        };
        let attempt = u32::try_from(attempt).map_err(|e| JobError::Store(e.to_string()))?;
        tx.commit().await?;
        // Read after the commit, off the writer: once this attempt holds the job, only it can
        // store sites, so the set cannot have grown. A first attempt has none.
        let completed: Vec<(i64,)> = if attempt > 1 {
            // A failed site is not done: this attempt redoes it.
            sqlx::query_as(
                "SELECT site_index FROM stacks WHERE job_id = ? AND outcome <> 'failed'
                  ORDER BY site_index",
            )
            .bind(&job_id)
            .fetch_all(self.db.reader())
            .await?
        } else {
            Vec::new()
        };
        Ok(Some(Claimed {
            spec: spec_of(&job_id, &spec_json)?,
            job_id,
            attempt,
            completed_sites: completed
                .into_iter()
                .filter_map(|(i,)| u32::try_from(i).ok())
                .collect(),
        }))
    }

    async fn fence(&self, agent: &Agent, job_id: &str, attempt: u32) -> Result<Fenced, JobError> {
        // A read (one statement, so no transaction).
        let mut conn = self.db.reader().acquire().await?;
        fenced(&mut conn, agent, job_id, attempt).await
    }

    async fn heartbeat(
        &self,
        agent: &Agent,
        job_id: &str,
        attempt: u32,
        progress_json: &str,
        lease_expires_ms: i64,
    ) -> Result<Beat, JobError> {
        let mut tx = self.db.write().await?;
        let fence = fenced(&mut tx, agent, job_id, attempt).await?;
        if fence.state != JobState::Running {
            tx.rollback().await?;
            return Ok(Beat::Stop);
        }
        sqlx::query("UPDATE jobs SET lease_expires_ms = ?, progress_json = ? WHERE id = ?")
            .bind(lease_expires_ms)
            .bind(progress_json)
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(Beat::Renewed)
    }

    async fn complete(
        &self,
        agent: &Agent,
        job_id: &str,
        attempt: u32,
        outcome: AttemptOutcome,
        reason: &str,
        now_ms: i64,
    ) -> Result<Option<JobTarget>, JobError> {
        // A failure opens its savepoint at once; success tries the guarded write first, and
        // its round trip opens the savepoint for whatever follows.
        let mut tx = match outcome {
            AttemptOutcome::Succeeded => self.db.write_fused().await?,
            AttemptOutcome::Failed => self.db.write().await?,
        };
        if outcome == AttemptOutcome::Succeeded {
            let event: Vec<(i64,)> = tx
                .fused(COMPLETE_SUCCEEDED, async |conn, sql| {
                    sqlx::query_as(sql)
                        .bind(job_id)
                        .bind(attempt)
                        .bind(agent.id)
                        .bind(now_ms)
                        .fetch_all(conn)
                        .await
                })
                .await?;
            // The event is written last and only if everything before it was.
            if !event.is_empty() {
                tx.commit().await?;
                return Ok(None);
            }
        }
        // The guarded write changed nothing, or this is a failure: the rule says why.
        let fence = fenced(&mut tx, agent, job_id, attempt).await?;
        fence.require_running(job_id)?;
        let requeued =
            end_reported(&mut tx, job_id, attempt, outcome, reason, &fence, now_ms).await?;
        tx.commit().await?;
        Ok(requeued)
    }

    async fn cancel(&self, job_id: &str, why: &str, now_ms: i64) -> Result<(), JobError> {
        let mut tx = self.db.write().await?;
        let done = cancel_in(&mut tx, job_id, why, now_ms).await?;
        tx.commit().await?;
        Ok(done)
    }

    async fn reap(&self, now_ms: i64, max_run_ms: i64, limit: u32) -> Result<ReapBatch, JobError> {
        let mut tx = self.db.write().await?;
        let done = reap_in(&mut tx, now_ms, max_run_ms, limit).await?;
        tx.commit().await?;
        Ok(done)
    }

    async fn revoke(&self, name: &str, now_ms: i64) -> Result<Ended, JobError> {
        let mut tx = self.db.write().await?;
        let done = revoke_in(&mut tx, name, now_ms).await?;
        tx.commit().await?;
        Ok(done)
    }

    async fn oldest_queued_ms(&self) -> Result<Option<i64>, JobError> {
        read_oldest_queued_ms(self.db.reader()).await
    }

    async fn depth(&self) -> Result<Vec<(String, JobState, i64)>, JobError> {
        read_depth(self.db.reader()).await
    }

    async fn store_stack(
        &self,
        agent: &Agent,
        job_id: &str,
        stack: NewStack<'_>,
    ) -> Result<StackReceipt, JobError> {
        let upload = stack.upload;
        let columns = StackColumns::of(&stack)?;
        let mut tx = self.db.write_fused().await?;
        let inserted: Vec<(i64,)> = tx
            .fused(STORE_STACK, async |conn, sql| {
                sqlx::query_as(sql)
                    .bind(job_id)
                    .bind(upload.attempt)
                    .bind(agent.id)
                    .bind(upload.site_index)
                    .bind(upload.x_steps)
                    .bind(upload.y_steps)
                    .bind(columns.outcome)
                    .bind(columns.sharpest_index)
                    .bind(columns.focused_index)
                    .bind(columns.fitted_peak_z_steps)
                    .bind(&columns.warnings_json)
                    .bind(columns.modelled_s)
                    .bind(columns.wall_s)
                    .bind(&columns.diagnostics_json)
                    .bind(stack.content_sha256)
                    .bind(stack.now_ms)
                    .bind(&columns.images_json)
                    .fetch_all(conn)
                    .await
            })
            .await?;
        if let Some(&(stack_id,)) = inserted.first() {
            tx.commit().await?;
            return Ok(StackReceipt {
                stack_id,
                duplicate: false,
            });
        }
        // Nothing written: the fence first, then the domain's judgement of the facts.
        let fence = fenced(&mut tx, agent, job_id, upload.attempt).await?;
        fence.require_running(job_id)?;
        let facts = UnstoredFacts {
            job_id,
            site_index: upload.site_index,
            grid_sites: fence.grid_sites,
            attempt: upload.attempt,
            content_sha256: stack.content_sha256,
            stored: stored_stack(&mut tx, job_id, upload.site_index).await?,
            missing_blob: self.first_missing_blob(job_id, &upload.images).await?,
        };
        match judge_unstored(&facts) {
            Ok(Unstored::Replace(stack_id)) => {
                replace_stack(&mut tx, stack_id, &stack, &columns).await?;
                tx.commit().await?;
                Ok(StackReceipt {
                    stack_id,
                    duplicate: false,
                })
            }
            Ok(Unstored::Duplicate(stack_id)) => {
                tx.rollback().await?;
                Ok(StackReceipt {
                    stack_id,
                    duplicate: true,
                })
            }
            Err(e) => {
                tx.rollback().await?;
                Err(e)
            }
        }
    }

    async fn stacks(&self, job_id: &str) -> Result<Vec<StackSummary>, JobError> {
        read_stacks(self.db.reader(), job_id).await
    }

    async fn diagnostics(
        &self,
        job_id: &str,
        site_index: u32,
    ) -> Result<Option<StackDiagnostics>, JobError> {
        read_diagnostics(self.db.reader(), job_id, site_index).await
    }

    async fn site_records(
        &self,
        job_id: &str,
        site: Option<u32>,
    ) -> Result<Vec<SiteRecord>, JobError> {
        read_site_records(self.db.reader(), job_id, site).await
    }

    async fn blob_size(&self, sha256: &str) -> Result<Option<u64>, JobError> {
        read_blob_size(self.db.reader(), sha256).await
    }

    async fn store_identity(&self) -> Result<Option<String>, JobError> {
        read_store_identity(self.db.reader()).await
    }

    async fn claim_store_identity(&self, store_id: &str, now_ms: i64) -> Result<String, JobError> {
        let mut tx = self.db.write().await?;
        sqlx::query(
            "INSERT INTO store_identity (only_row, store_id, created_ms) VALUES (1, $1, $2)
              ON CONFLICT (only_row) DO NOTHING",
        )
        .bind(store_id)
        .bind(now_ms)
        .execute(&mut *tx)
        .await?;
        let (id,): (String,) =
            sqlx::query_as("SELECT store_id FROM store_identity WHERE only_row = 1")
                .fetch_one(&mut *tx)
                .await?;
        tx.commit().await?;
        Ok(id)
    }

    async fn recorded_blobs(&self) -> Result<u64, JobError> {
        read_recorded_blobs(self.db.reader()).await
    }

    async fn site_positions(
        &self,
        job_id: &str,
        around: u32,
    ) -> Result<Option<crate::jobs::grid::Neighbourhood>, JobError> {
        read_site_positions(self.db.reader(), job_id, around).await
    }

    async fn unrecorded_blobs(&self, candidates: &[String]) -> Result<Vec<String>, JobError> {
        let names = json(&candidates)?;
        let rows: Vec<(String,)> = sqlx::query_as(
            "SELECT c.value FROM json_each(?) c
              WHERE NOT EXISTS (SELECT 1 FROM blobs b WHERE b.sha256 = c.value)",
        )
        .bind(names)
        .fetch_all(self.db.reader())
        .await?;
        Ok(rows.into_iter().map(|(sha256,)| sha256).collect())
    }

    async fn held_blob_size(&self, job_id: &str, sha256: &str) -> Result<Option<u64>, JobError> {
        read_held_blob_size(self.db.reader(), job_id, sha256).await
    }

    async fn record_blob(
        &self,
        agent: &Agent,
        blob: NewBlob<'_>,
    ) -> Result<BlobRecorded, JobError> {
        let mut tx = self.db.write().await?;
        // The fence again, now that the body is in: the lease may have moved on meanwhile.
        fenced(&mut tx, agent, blob.job_id, blob.attempt)
            .await?
            .require_running(blob.job_id)?;
        let new_blob = sqlx::query(
            "INSERT INTO blobs (sha256, size_bytes, created_ms) VALUES (?, ?, ?)
             ON CONFLICT (sha256) DO NOTHING",
        )
        .bind(blob.sha256)
        .bind(i64::try_from(blob.size_bytes).unwrap_or(i64::MAX))
        .bind(blob.now_ms)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            > 0;
        let new_for_job = sqlx::query(
            "INSERT INTO job_blobs (job_id, sha256) VALUES (?, ?)
             ON CONFLICT (job_id, sha256) DO NOTHING",
        )
        .bind(blob.job_id)
        .bind(blob.sha256)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            > 0;
        tx.commit().await?;
        Ok(BlobRecorded {
            new_blob,
            new_for_job,
        })
    }

    async fn review(
        &self,
        job_id: &str,
    ) -> Result<Option<bloodscan_protocol::review::ReviewView>, JobError> {
        read_review(self.db.reader(), job_id).await
    }

    async fn set_review(
        &self,
        change: crate::jobs::review::StatusChange<'_>,
    ) -> Result<(), JobError> {
        let mut tx = self.db.write().await?;
        set_review_in(&mut tx, &change).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn mark_field(
        &self,
        change: crate::jobs::review::MarkChange<'_>,
    ) -> Result<(), JobError> {
        let mut tx = self.db.write().await?;
        mark_field_in(&mut tx, &change).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn objective_of(&self, name: &str) -> Result<Option<String>, JobError> {
        read_objective(self.db.reader(), name).await
    }

    async fn marked_stacks(
        &self,
        scope: Scope,
        microscope: Option<&str>,
    ) -> Result<Vec<crate::jobs::store::MarkedStack>, JobError> {
        read_marked_stacks(self.db.reader(), scope, microscope).await
    }

    async fn recent_stacks(
        &self,
        scope: Scope,
        jobs: u32,
        microscope: Option<&str>,
    ) -> Result<Vec<StackFacts>, JobError> {
        // Each stack counts for the microscope whose attempt stored it.
        let rows: Vec<StackFactsRow> = sqlx::query_as(concat!(
            "SELECT m.name AS microscope, c.name AS clinic, j.id AS job_id, j.sample_id,
                    COALESCE(j.started_ms, j.created_ms) AS at_ms,
                    s.x_steps, s.y_steps, s.sharpest_index, s.fitted_peak_z_steps, s.modelled_s,
                    json_extract(s.diagnostics_json, '$.restarts') AS restarts,
                    json_extract(s.diagnostics_json, '$.lag_steps') AS lag_steps,
                    json_extract(j.spec_json, '$.stack.images') AS images,
                    json_extract(s.diagnostics_json, '$.z_step.suspect') = 1 AS z_step_suspect,
                    json_extract(s.diagnostics_json, '$.z_step.implied_um') AS z_step_implied_um,
                    json_extract(s.diagnostics_json, '$.z_step.configured_um')
                        AS z_step_configured_um
               FROM stacks s
               JOIN attempts a ON a.job_id = s.job_id AND a.attempt = s.attempt
               JOIN microscopes m ON m.id = a.microscope_id
               JOIN jobs j ON j.id = s.job_id
               JOIN clinics c ON c.id = j.clinic_id
              WHERE s.job_id IN (SELECT j.id FROM jobs j
                                  WHERE j.started_ms IS NOT NULL
                                    AND (?1 IS NULL OR EXISTS (
                                        SELECT 1 FROM attempts a2
                                          JOIN microscopes m2 ON m2.id = a2.microscope_id
                                         WHERE a2.job_id = j.id AND m2.name = ?1))
                                    AND ",
            crate::storage::clinic_sql::in_scope!("?3", "?4"),
            "
                                  ORDER BY j.started_ms DESC LIMIT ?2)
                AND (?1 IS NULL OR m.name = ?1)
              ORDER BY m.name, at_ms, j.id, s.site_index"
        ))
        .bind(microscope)
        .bind(jobs)
        .bind(scope.all)
        .bind(scope.user_id)
        .fetch_all(self.db.reader())
        .await?;
        Ok(rows.into_iter().map(StackFacts::from).collect())
    }
}

/// Overwrites stack `stack_id` (a failed site of an earlier attempt) with a new attempt's.
async fn replace_stack(
    conn: &mut SqliteConnection,
    stack_id: i64,
    stack: &NewStack<'_>,
    columns: &StackColumns,
) -> Result<(), JobError> {
    let upload = stack.upload;
    sqlx::query(
        "DELETE FROM stack_images WHERE stack_id = ?1;
         UPDATE stacks SET attempt = ?2, x_steps = ?3, y_steps = ?4, outcome = ?5,
                sharpest_index = ?6, focused_index = ?7, fitted_peak_z_steps = ?8,
                warnings_json = ?9, modelled_s = ?10, wall_s = ?11, diagnostics_json = ?12,
                content_sha256 = ?13, created_ms = ?14
          WHERE id = ?1;
         INSERT INTO stack_images (stack_id, stack_index, z_steps, sha256)
         SELECT ?1, json_extract(i.value, '$.stack_index'), json_extract(i.value, '$.z_steps'),
                json_extract(i.value, '$.sha256')
           FROM json_each(?15) i",
    )
    .bind(stack_id)
    .bind(upload.attempt)
    .bind(upload.x_steps)
    .bind(upload.y_steps)
    .bind(columns.outcome)
    .bind(columns.sharpest_index)
    .bind(columns.focused_index)
    .bind(columns.fitted_peak_z_steps)
    .bind(&columns.warnings_json)
    .bind(columns.modelled_s)
    .bind(columns.wall_s)
    .bind(&columns.diagnostics_json)
    .bind(stack.content_sha256)
    .bind(stack.now_ms)
    .bind(&columns.images_json)
    .execute(conn)
    .await?;
    Ok(())
}
