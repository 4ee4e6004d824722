//! [`JobStore`] on PostgreSQL. Every replica writes, so each lifecycle step locks what it
//! judges before it judges it: a write for an attempt share-locks the job's row (uploads of one
//! job run side by side; a claim, a heartbeat, a completion, the reaper or a cancellation waits
//! for them), a state change locks it for update, and a claim locks the claiming microscope's
//! row first so that one microscope never holds two jobs. The claim and the reaper skip rows
//! another transaction holds (`SKIP LOCKED`), so replicas never queue behind each other for the
//! same job. A lock is taken in a statement of its own: under READ COMMITTED the next statement
//! then reads everything committed before the lock was granted.
//!
//! The hot paths (a claim, a heartbeat, a new site's stack, a success) are each one
//! autocommitted statement with the fencing rule as the write's guard, the row locked by the
//! statement itself; when such a write changes nothing, the locking path above judges why by
//! the rule. Round trips are what a cycle costs here, so each of them counts.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use async_trait::async_trait;
use bloodscan_protocol::StackDiagnostics;
use bloodscan_protocol::api::{AttemptOutcome, JobEvent, JobView, StackReceipt, StackSummary};
use futures_util::StreamExt;
use sqlx::postgres::PgListener;
use sqlx::{PgConnection, PgPool};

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
    JobRow, SiteRow, StackColumns, StackFactsRow, StackRow, count, diagnostics_of, job_select,
    json, site_records, spec_of, stack_summaries, state_of,
};

/// The jobs domain's state in a PostgreSQL database.
#[derive(Debug, Clone)]
pub struct PostgresJobStore {
    pool: PgPool,
    /// This server among those sharing the database: its own announcements are not news.
    server_id: String,
    /// Requests the one-statement paths could not serve, judged on the locking path instead.
    locking_paths: Arc<AtomicU64>,
}

/// The channel servers announce claimable jobs on (`<server id> <target key>`).
const CLAIMABLE_CHANNEL: &str = "bloodscan_claimable";

impl PostgresJobStore {
    /// The store over a migrated pool ([`super::open`]).
    pub fn new(pool: PgPool) -> Self {
        Self {
            pool,
            server_id: uuid::Uuid::new_v4().simple().to_string(),
            locking_paths: Arc::default(),
        }
    }

    /// How many requests took the locking path since the store opened: a retry, a stale or
    /// foreign attempt, a failure, a resumed job. A healthy scan's claim, heartbeats, stacks
    /// and success take none.
    pub fn locking_paths(&self) -> u64 {
        self.locking_paths.load(Ordering::Relaxed)
    }

    /// Counts one request onto the locking path.
    fn onto_locking_path(&self) {
        self.locking_paths.fetch_add(1, Ordering::Relaxed);
    }
}

/// How a transaction holds a job's row while it judges and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Hold {
    /// Writes beside the job (stacks, blobs): many at once, no state change meanwhile.
    Share,
    /// Changes the job itself.
    Update,
}

/// Locks job `job_id`'s row; false when there is no such job.
async fn hold(conn: &mut PgConnection, job_id: &str, how: Hold) -> Result<bool, sqlx::Error> {
    let sql = match how {
        Hold::Share => "SELECT 1 FROM jobs WHERE id = $1 FOR SHARE",
        Hold::Update => "SELECT 1 FROM jobs WHERE id = $1 FOR UPDATE",
    };
    let row: Option<(i32,)> = sqlx::query_as(sql)
        .bind(job_id)
        .fetch_optional(conn)
        .await?;
    Ok(row.is_some())
}

/// What fencing reads: job state, current attempt, sites, the attempt's holder and outcome,
/// sites stored and the job's clinic.
type FenceRow = (String, i64, i64, i64, Option<i64>, Option<String>, i64, i64);

/// Reads the facts [`fence::check`] judges, in one statement.
async fn fence_facts(
    conn: &mut PgConnection,
    job_id: &str,
    attempt: u32,
) -> Result<Option<FenceFacts>, JobError> {
    let row: Option<FenceRow> = sqlx::query_as(
        "SELECT j.state, j.attempt, j.sites_total, COALESCE(j.grid_sites, j.sites_total),
                a.microscope_id, a.outcome,
                (SELECT COUNT(*) FROM stacks s WHERE s.job_id = j.id), j.clinic_id
           FROM jobs j LEFT JOIN attempts a ON a.job_id = j.id AND a.attempt = $2
          WHERE j.id = $1",
    )
    .bind(job_id)
    .bind(i64::from(attempt))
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

/// Locks the job as `how` says, then fences `attempt` by the one rule.
async fn fenced(
    conn: &mut PgConnection,
    agent: &Agent,
    job_id: &str,
    attempt: u32,
    how: Hold,
) -> Result<Fenced, JobError> {
    hold(&mut *conn, job_id, how).await?;
    let facts = fence_facts(conn, job_id, attempt).await?;
    fence::check(facts, job_id, agent, attempt)
}

/// The fencing rule ([`fence::check`]) as a write's guard on `jobs j`: attempt `$attempt` of
/// job `$job` is the current one, held by microscope `$agent`, and the job runs. When a guarded
/// write changes nothing, the store reads the facts and the rule says why.
macro_rules! holds_lease {
    ($job:literal, $attempt:literal, $agent:literal) => {
        concat!(
            "j.id = ",
            $job,
            " AND j.state = 'running' AND j.attempt = ",
            $attempt,
            " AND EXISTS (SELECT 1 FROM attempts a WHERE a.job_id = ",
            $job,
            " AND a.attempt = ",
            $attempt,
            " AND a.microscope_id = ",
            $agent,
            ")"
        )
    };
}

crate::storage::lifecycle_sql::lifecycle_steps!(
    PgConnection,
    lock: " FOR UPDATE",
    skip_locked: " FOR UPDATE SKIP LOCKED"
);
crate::storage::read_sql::job_reads!(&PgPool);
crate::storage::review_sql::review_steps!(PgConnection, &PgPool, lock: " FOR UPDATE");
crate::storage::clinic_sql::clinic_steps!(PgConnection, &PgPool, lock: " FOR UPDATE");

/// The first of `images` (JSON, as [`StackColumns::images_json`]) whose blob job `job_id`
/// does not hold, by position.
async fn first_missing_blob(
    conn: &mut PgConnection,
    job_id: &str,
    images_json: &str,
) -> Result<Option<(i64, String)>, sqlx::Error> {
    sqlx::query_as(
        "SELECT i.n - 1, i.image->>'sha256'
           FROM jsonb_array_elements($2::jsonb) WITH ORDINALITY AS i(image, n)
           LEFT JOIN job_blobs b ON b.job_id = $1 AND b.sha256 = i.image->>'sha256'
          WHERE b.sha256 IS NULL ORDER BY i.n LIMIT 1",
    )
    .bind(job_id)
    .bind(images_json)
    .fetch_optional(conn)
    .await
}

/// Writes a stack's image rows.
async fn insert_images(
    conn: &mut PgConnection,
    stack_id: i64,
    images_json: &str,
) -> Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT INTO stack_images (stack_id, stack_index, z_steps, sha256)
         SELECT $1, i.stack_index, i.z_steps, i.sha256
           FROM jsonb_to_recordset($2::jsonb) AS i(stack_index bigint, z_steps bigint, sha256 text)",
    )
    .bind(stack_id)
    .bind(images_json)
    .execute(conn)
    .await?;
    Ok(())
}

/// Inserts a new site's stack with its image rows in one statement, or nothing: when the
/// attempt does not hold the job (the fencing rule as the write's guard, the job's row
/// share-locked until the statement's transaction ends), the site is outside the grid or
/// stored already (a retry, a conflict, a concurrent upload first), or one of its images'
/// blobs is not the job's. The caller then judges which, by the rule.
async fn insert_stack<'c, E: sqlx::PgExecutor<'c>>(
    conn: E,
    agent: &Agent,
    job_id: &str,
    stack: &NewStack<'_>,
    columns: &StackColumns,
) -> Result<Option<i64>, sqlx::Error> {
    let upload = stack.upload;
    let row: Option<(i64,)> = sqlx::query_as(concat!(
        "WITH lease AS (
            SELECT j.id FROM jobs j WHERE ",
        holds_lease!("$1", "$3", "$17"),
        " AND $2 < COALESCE(j.grid_sites, j.sites_total) FOR SHARE OF j),
         ins AS (
            INSERT INTO stacks (job_id, site_index, attempt, x_steps, y_steps, outcome,
                                sharpest_index, focused_index, fitted_peak_z_steps, warnings_json,
                                modelled_s, wall_s, diagnostics_json, content_sha256, created_ms)
            SELECT $1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12, $13, $14, $15
              FROM lease
             WHERE NOT EXISTS (
                SELECT 1 FROM jsonb_array_elements($16::jsonb) AS i(image)
                  LEFT JOIN job_blobs b ON b.job_id = $1 AND b.sha256 = i.image->>'sha256'
                 WHERE b.sha256 IS NULL)
            ON CONFLICT (job_id, site_index) DO NOTHING RETURNING id),
         images AS (
            INSERT INTO stack_images (stack_id, stack_index, z_steps, sha256)
            SELECT ins.id, i.stack_index, i.z_steps, i.sha256
              FROM ins, jsonb_to_recordset($16::jsonb)
                   AS i(stack_index bigint, z_steps bigint, sha256 text))
         SELECT id FROM ins"
    ))
    .bind(job_id)
    .bind(i64::from(upload.site_index))
    .bind(i64::from(upload.attempt))
    .bind(upload.x_steps)
    .bind(upload.y_steps)
    .bind(columns.outcome)
    .bind(columns.sharpest_index.map(i64::from))
    .bind(columns.focused_index.map(i64::from))
    .bind(columns.fitted_peak_z_steps)
    .bind(&columns.warnings_json)
    .bind(columns.modelled_s)
    .bind(columns.wall_s)
    .bind(&columns.diagnostics_json)
    .bind(stack.content_sha256)
    .bind(stack.now_ms)
    .bind(&columns.images_json)
    .bind(agent.id)
    .fetch_optional(conn)
    .await?;
    Ok(row.map(|(id,)| id))
}

/// Overwrites stack `stack_id` (a failed site of an earlier attempt) with a new attempt's.
async fn replace_stack(
    conn: &mut PgConnection,
    stack_id: i64,
    stack: &NewStack<'_>,
    columns: &StackColumns,
) -> Result<(), sqlx::Error> {
    let upload = stack.upload;
    sqlx::query("DELETE FROM stack_images WHERE stack_id = $1")
        .bind(stack_id)
        .execute(&mut *conn)
        .await?;
    sqlx::query(
        "UPDATE stacks SET attempt = $2, x_steps = $3, y_steps = $4, outcome = $5,
                sharpest_index = $6, focused_index = $7, fitted_peak_z_steps = $8,
                warnings_json = $9, modelled_s = $10, wall_s = $11, diagnostics_json = $12,
                content_sha256 = $13, created_ms = $14
          WHERE id = $1",
    )
    .bind(stack_id)
    .bind(i64::from(upload.attempt))
    .bind(upload.x_steps)
    .bind(upload.y_steps)
    .bind(columns.outcome)
    .bind(columns.sharpest_index.map(i64::from))
    .bind(columns.focused_index.map(i64::from))
    .bind(columns.fitted_peak_z_steps)
    .bind(&columns.warnings_json)
    .bind(columns.modelled_s)
    .bind(columns.wall_s)
    .bind(&columns.diagnostics_json)
    .bind(stack.content_sha256)
    .bind(stack.now_ms)
    .execute(&mut *conn)
    .await?;
    insert_images(conn, stack_id, &columns.images_json).await
}

/// Completes a job whose current attempt holds it with every site stored and one usable, in
/// one autocommitted statement; false when it changed nothing (the caller then judges why).
///
/// The fencing rule guards the job's `UPDATE`, which locks the row and rechecks the guard on
/// its newest version. The sites are counted in the statement's snapshot, which may predate
/// an upload the lock waited for: sites only ever get stored or redone, so a guard that holds
/// on the older sites holds on the newer.
async fn complete_succeeded(
    pool: &PgPool,
    agent: &Agent,
    job_id: &str,
    attempt: u32,
    now_ms: i64,
) -> Result<bool, sqlx::Error> {
    let row: Option<(i64,)> = sqlx::query_as(concat!(
        "WITH done AS (
            UPDATE jobs j SET state = $5, lease_expires_ms = NULL, finished_ms = $4 WHERE ",
        holds_lease!("$1", "$2", "$3"),
        " AND (SELECT COUNT(*) FROM stacks s WHERE s.job_id = $1) >= j.sites_total
               AND EXISTS (SELECT 1 FROM stacks s WHERE s.job_id = $1
                            AND s.outcome NOT IN ('failed', 'no_sample'))
            RETURNING j.id),
         ended AS (
            UPDATE attempts SET ended_ms = $4, outcome = $6
             WHERE job_id = $1 AND attempt = $2 AND ended_ms IS NULL
               AND EXISTS (SELECT 1 FROM done))
         INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
         SELECT id, $4, $7, $2, '' FROM done RETURNING id"
    ))
    .bind(job_id)
    .bind(i64::from(attempt))
    .bind(agent.id)
    .bind(now_ms)
    .bind(JobState::Succeeded.as_str())
    .bind(AttemptEnd::Succeeded.as_str())
    .bind(EventKind::Succeeded.as_str())
    .fetch_optional(pool)
    .await?;
    Ok(row.is_some())
}

/// What the one-statement claim came to.
enum FastClaim {
    /// A queued job, claimed.
    Claimed(Claimed),
    /// Nothing for this microscope (or it is not active).
    Nothing,
    /// It holds a running job already, or a concurrent claim of its own won: take the
    /// locking path.
    Held,
}

impl PostgresJobStore {
    /// The queue's hot path in one autocommitted statement: a microscope that holds no job
    /// takes the best queued one, its attempt opened and the claim logged. The best job named
    /// for it and the best for its objective are each one ordered index walk; the better is
    /// taken, and the other's lock ends with the statement.
    ///
    /// The microscope row is share-locked, so a revocation either waits for this claim (and
    /// then ends it) or has already committed (and then this finds the microscope revoked).
    /// Whether it holds a job is read from the statement's snapshot, which a concurrent claim
    /// of the same microscope may have outdated: the unique index of running jobs per
    /// microscope then refuses the second one, and the locking path resumes the first.
    async fn claim_queued(
        &self,
        agent: &Agent,
        now_ms: i64,
        lease_expires_ms: i64,
    ) -> Result<FastClaim, JobError> {
        type Row = (bool, bool, Option<String>, Option<i64>, Option<String>);
        let row: Result<Row, sqlx::Error> = sqlx::query_as(
            "WITH m AS (
                SELECT id, clinic_id FROM microscopes WHERE id = $1 AND status = 'active' FOR SHARE),
             held AS (
                SELECT 1 FROM jobs WHERE state = 'running' AND microscope_id = $1 LIMIT 1),
             named AS (
                SELECT j.id, j.priority, j.created_ms, j.seq FROM jobs j
                 WHERE j.state = 'queued' AND j.target_microscope = $4
                   AND j.clinic_id = (SELECT clinic_id FROM m) AND NOT EXISTS (SELECT 1 FROM held)
                 ORDER BY j.priority DESC, j.created_ms, j.seq LIMIT 1
                   FOR UPDATE OF j SKIP LOCKED),
             by_objective AS (
                SELECT j.id, j.priority, j.created_ms, j.seq FROM jobs j
                 WHERE j.state = 'queued' AND j.target_microscope IS NULL
                   AND j.target_objective = $5
                   AND j.clinic_id = (SELECT clinic_id FROM m) AND NOT EXISTS (SELECT 1 FROM held)
                 ORDER BY j.priority DESC, j.created_ms, j.seq LIMIT 1
                   FOR UPDATE OF j SKIP LOCKED),
             pick AS (
                SELECT c.id FROM (SELECT * FROM named UNION ALL SELECT * FROM by_objective) AS c
                 ORDER BY c.priority DESC, c.created_ms, c.seq LIMIT 1),
             taken AS (
                UPDATE jobs j SET state = 'running', attempt = j.attempt + 1,
                       microscope_id = $1, lease_expires_ms = $2,
                       started_ms = COALESCE(j.started_ms, $3)
                  FROM pick WHERE j.id = pick.id
                RETURNING j.id, j.attempt, j.spec_json),
             opened AS (
                INSERT INTO attempts (job_id, attempt, microscope_id, started_ms)
                SELECT id, attempt, $1, $3 FROM taken),
             logged AS (
                INSERT INTO job_events (job_id, at_ms, kind, attempt, detail)
                SELECT id, $3, $6, attempt, $7 FROM taken)
             SELECT EXISTS (SELECT 1 FROM m), EXISTS (SELECT 1 FROM held),
                    t.id, t.attempt, t.spec_json
               FROM (SELECT 1) AS one LEFT JOIN taken t ON TRUE",
        )
        .bind(agent.id)
        .bind(lease_expires_ms)
        .bind(now_ms)
        .bind(&agent.name)
        .bind(&agent.objective)
        .bind(EventKind::Claimed.as_str())
        .bind(format!("by {}", agent.name))
        .fetch_one(&self.pool)
        .await;
        let (active, held, job_id, attempt, spec_json) = match row {
            Ok(row) => row,
            // The unique index: this microscope's other claim took a job meanwhile.
            Err(sqlx::Error::Database(e)) if e.code().as_deref() == Some("23505") => {
                return Ok(FastClaim::Held);
            }
            Err(e) => return Err(e.into()),
        };
        Ok(match (job_id, attempt, spec_json) {
            (Some(job_id), Some(attempt), Some(spec_json)) => {
                FastClaim::Claimed(self.claimed(job_id, attempt, &spec_json).await?)
            }
            _ if active && held => FastClaim::Held,
            _ => FastClaim::Nothing,
        })
    }

    /// A claim's answer: the job's spec and, for a job claimed before, the sites already done.
    /// Read after the commit: once this attempt holds the job, only it can store sites. A failed
    /// site is not done: this attempt redoes it.
    async fn claimed(
        &self,
        job_id: String,
        attempt: i64,
        spec_json: &str,
    ) -> Result<Claimed, JobError> {
        let attempt = u32::try_from(attempt).map_err(|e| JobError::Store(e.to_string()))?;
        let completed: Vec<(i64,)> = if attempt > 1 {
            sqlx::query_as(
                "SELECT site_index FROM stacks WHERE job_id = $1 AND outcome <> 'failed'
                  ORDER BY site_index",
            )
            .bind(&job_id)
            .fetch_all(&self.pool)
            .await?
        } else {
            Vec::new()
        };
        Ok(Claimed {
            spec: spec_of(&job_id, spec_json)?,
            job_id,
            attempt,
            completed_sites: completed.into_iter().map(|(i,)| count(i)).collect(),
        })
    }
}

#[async_trait]
impl JobStore for PostgresJobStore {
    async fn submit(&self, job: NewJob<'_>) -> Result<Submitted, JobError> {
        let spec_json = json(job.spec)?;
        let scoped_key = job
            .idempotency_key
            .map(|key| submission::scoped_key(job.submitted_by, key));
        let (target_microscope, target_objective) = submission::target_columns(job.spec);
        let mut tx = self.pool.begin().await?;
        // Two submissions of one key race to the unique index; the loser finds the winner's job.
        let inserted: Option<(String,)> = sqlx::query_as(
            "INSERT INTO jobs (id, idempotency_key, submitted_by, sample_id, spec_json,
                               target_microscope, target_objective, sites_total, priority,
                               state, max_attempts, created_ms, grid_sites, rescan_of, clinic_id)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, 'queued', $10, $11, $12, $13, $14)
             ON CONFLICT (idempotency_key) DO NOTHING RETURNING id",
        )
        .bind(job.id)
        .bind(&scoped_key)
        .bind(job.submitted_by)
        .bind(&job.spec.sample_id)
        .bind(&spec_json)
        .bind(target_microscope)
        .bind(target_objective)
        .bind(i64::from(job.spec.site_count()))
        .bind(i64::from(job.spec.priority))
        .bind(i64::from(job.max_attempts))
        .bind(job.now_ms)
        .bind(i64::from(job.spec.grid.sites()))
        .bind(job.rescan_of)
        .bind(job.clinic_id)
        .fetch_optional(&mut *tx)
        .await?;
        if inserted.is_some()
            && let Err(e) = target_in_clinic(&mut tx, target_microscope, job.clinic_id).await
        {
            tx.rollback().await?;
            return Err(e);
        }
        if inserted.is_none() {
            tx.rollback().await?;
            let existing: Option<(String, String)> =
                sqlx::query_as("SELECT id, spec_json FROM jobs WHERE idempotency_key = $1")
                    .bind(&scoped_key)
                    .fetch_optional(&self.pool)
                    .await?;
            let (Some(key), Some((id, stored))) = (job.idempotency_key, existing) else {
                return Err(JobError::Store(
                    "a job without a conflicting key was not inserted".into(),
                ));
            };
            return submission::resubmission(key, id, &stored, &spec_json);
        }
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
            "WHERE j.id = $1 AND ",
            crate::storage::clinic_sql::in_scope!("$2", "$3")
        ))
        .bind(id)
        .bind(scope.all)
        .bind(scope.user_id)
        .fetch_optional(&self.pool)
        .await?;
        row.map(JobRow::view).transpose()
    }

    async fn clinics(&self) -> Result<Vec<(i64, String)>, JobError> {
        read_clinics(&self.pool).await
    }

    async fn move_microscope(
        &self,
        name: &str,
        clinic_id: i64,
        now_ms: i64,
    ) -> Result<Option<bloodscan_protocol::clinics::Moved>, JobError> {
        let mut tx = self.pool.begin().await?;
        let moved = move_in(&mut tx, name, clinic_id, now_ms).await?;
        tx.commit().await?;
        Ok(moved)
    }

    async fn blob_visible(&self, sha256: &str, scope: Scope) -> Result<bool, JobError> {
        read_blob_visible(&self.pool, sha256, scope).await
    }

    async fn jobs(
        &self,
        scope: Scope,
        filter: JobFilter<'_>,
        limit: u32,
    ) -> Result<Vec<JobView>, JobError> {
        let rows: Vec<JobRow> = sqlx::query_as(job_select!(
            "WHERE ($1::text IS NULL OR j.state = $1) AND ($2::text IS NULL OR c.name = $2)
               AND ($3::text IS NULL OR j.review_status = $3) AND ",
            crate::storage::clinic_sql::in_scope!("$4", "$5"),
            " ORDER BY j.created_ms DESC, j.seq DESC LIMIT $6"
        ))
        .bind(filter.state.map(JobState::as_str))
        .bind(filter.clinic)
        .bind(filter.review.map(bloodscan_protocol::ReviewStatus::as_str))
        .bind(scope.all)
        .bind(scope.user_id)
        .bind(i64::from(limit))
        .fetch_all(&self.pool)
        .await?;
        rows.into_iter().map(JobRow::view).collect()
    }

    async fn events(&self, id: &str) -> Result<Vec<JobEvent>, JobError> {
        read_events(&self.pool, id).await
    }

    async fn claim(
        &self,
        agent: &Agent,
        now_ms: i64,
        lease_expires_ms: i64,
    ) -> Result<Option<Claimed>, JobError> {
        match self.claim_queued(agent, now_ms, lease_expires_ms).await? {
            FastClaim::Claimed(claimed) => return Ok(Some(claimed)),
            FastClaim::Nothing => return Ok(None),
            // Holding a job (resumed under a new attempt), or racing its own other claim: the
            // locking path below decides.
            FastClaim::Held => {}
        }
        self.onto_locking_path();
        let mut tx = self.pool.begin().await?;
        // One claim at a time per microscope, on whichever replica: it never holds two jobs.
        let active: Option<(i32,)> = sqlx::query_as(
            "SELECT 1 FROM microscopes WHERE id = $1 AND status = 'active' FOR UPDATE",
        )
        .bind(agent.id)
        .fetch_optional(&mut *tx)
        .await?;
        if active.is_none() {
            tx.rollback().await?;
            return Ok(None);
        }
        let held: Option<(String, i64)> = sqlx::query_as(
            "SELECT id, attempt FROM jobs WHERE state = 'running' AND microscope_id = $1
              ORDER BY started_ms LIMIT 1 FOR UPDATE",
        )
        .bind(agent.id)
        .fetch_optional(&mut *tx)
        .await?;
        let taken: Option<(String, i64, String)> = match held {
            // The job it already holds, resumed under a new attempt.
            Some((id, attempt)) => {
                end_attempt(&mut tx, &id, attempt, now_ms, AttemptEnd::Superseded).await?;
                let taken: Option<(String, i64, String)> = sqlx::query_as(
                    "UPDATE jobs SET attempt = attempt + 1, lease_expires_ms = $1
                      WHERE id = $2 RETURNING id, attempt, spec_json",
                )
                .bind(lease_expires_ms)
                .bind(&id)
                .fetch_optional(&mut *tx)
                .await?;
                if let Some((job_id, attempt, _)) = &taken {
                    open_attempt(&mut tx, job_id, *attempt, agent, now_ms).await?;
                }
                taken
            }
            // What it held has ended meanwhile: a queued job, as the hot path takes one.
            None => {
                tx.rollback().await?;
                return Ok(
                    match self.claim_queued(agent, now_ms, lease_expires_ms).await? {
                        FastClaim::Claimed(claimed) => Some(claimed),
                        FastClaim::Nothing | FastClaim::Held => None,
                    },
                );
            }
        };
        let Some((job_id, attempt, spec_json)) = taken else {
            tx.rollback().await?;
            return Ok(None);
        };
        tx.commit().await?;
        Ok(Some(self.claimed(job_id, attempt, &spec_json).await?))
    }

    async fn fence(&self, agent: &Agent, job_id: &str, attempt: u32) -> Result<Fenced, JobError> {
        // A read: one statement, no lock.
        let mut conn = self.pool.acquire().await?;
        let facts = fence_facts(&mut conn, job_id, attempt).await?;
        fence::check(facts, job_id, agent, attempt)
    }

    async fn heartbeat(
        &self,
        agent: &Agent,
        job_id: &str,
        attempt: u32,
        progress_json: &str,
        lease_expires_ms: i64,
    ) -> Result<Beat, JobError> {
        // The common case in one statement, the fencing rule as its guard.
        let renewed = sqlx::query(concat!(
            "UPDATE jobs j SET lease_expires_ms = $4, progress_json = $5 WHERE ",
            holds_lease!("$1", "$2", "$3")
        ))
        .bind(job_id)
        .bind(i64::from(attempt))
        .bind(agent.id)
        .bind(lease_expires_ms)
        .bind(progress_json)
        .execute(&self.pool)
        .await?;
        if renewed.rows_affected() == 1 {
            return Ok(Beat::Renewed);
        }
        self.onto_locking_path();
        let mut tx = self.pool.begin().await?;
        let fence = fenced(&mut tx, agent, job_id, attempt, Hold::Update).await?;
        if fence.state != JobState::Running {
            tx.rollback().await?;
            return Ok(Beat::Stop);
        }
        sqlx::query("UPDATE jobs SET lease_expires_ms = $1, progress_json = $2 WHERE id = $3")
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
        if outcome == AttemptOutcome::Succeeded
            && complete_succeeded(&self.pool, agent, job_id, attempt, now_ms).await?
        {
            return Ok(None);
        }
        // Not the common case: the rule says why, and the retry rule decides a failure.
        self.onto_locking_path();
        let mut tx = self.pool.begin().await?;
        let fence = fenced(&mut tx, agent, job_id, attempt, Hold::Update).await?;
        fence.require_running(job_id)?;
        let requeued =
            end_reported(&mut tx, job_id, attempt, outcome, reason, &fence, now_ms).await?;
        tx.commit().await?;
        Ok(requeued)
    }

    async fn cancel(&self, job_id: &str, why: &str, now_ms: i64) -> Result<(), JobError> {
        let mut tx = self.pool.begin().await?;
        let done = cancel_in(&mut tx, job_id, why, now_ms).await?;
        tx.commit().await?;
        Ok(done)
    }

    async fn reap(&self, now_ms: i64, max_run_ms: i64, limit: u32) -> Result<ReapBatch, JobError> {
        let mut tx = self.pool.begin().await?;
        let done = reap_in(&mut tx, now_ms, max_run_ms, limit).await?;
        tx.commit().await?;
        Ok(done)
    }

    async fn revoke(&self, name: &str, now_ms: i64) -> Result<Ended, JobError> {
        let mut tx = self.pool.begin().await?;
        let done = revoke_in(&mut tx, name, now_ms).await?;
        tx.commit().await?;
        Ok(done)
    }

    async fn depth(&self) -> Result<Vec<(String, JobState, i64)>, JobError> {
        read_depth(&self.pool).await
    }

    async fn oldest_queued_ms(&self) -> Result<Option<i64>, JobError> {
        read_oldest_queued_ms(&self.pool).await
    }

    async fn store_stack(
        &self,
        agent: &Agent,
        job_id: &str,
        stack: NewStack<'_>,
    ) -> Result<StackReceipt, JobError> {
        let upload = stack.upload;
        let columns = StackColumns::of(&stack)?;
        // The common case in one autocommitted statement: the attempt holds the job, the site
        // is new and in the grid, every blob is the job's.
        if let Some(stack_id) = insert_stack(&self.pool, agent, job_id, &stack, &columns).await? {
            return Ok(StackReceipt {
                stack_id,
                duplicate: false,
            });
        }
        self.onto_locking_path();
        let mut tx = self.pool.begin().await?;
        // The fence first, then (the insert tried once more under the lock, a blob recorded
        // since counting) the domain's judgement of the facts.
        let fence = fenced(&mut tx, agent, job_id, upload.attempt, Hold::Share).await?;
        fence.require_running(job_id)?;
        if upload.site_index < fence.grid_sites
            && let Some(stack_id) = insert_stack(&mut *tx, agent, job_id, &stack, &columns).await?
        {
            tx.commit().await?;
            return Ok(StackReceipt {
                stack_id,
                duplicate: false,
            });
        }
        let facts = UnstoredFacts {
            job_id,
            site_index: upload.site_index,
            grid_sites: fence.grid_sites,
            attempt: upload.attempt,
            content_sha256: stack.content_sha256,
            stored: stored_stack(&mut tx, job_id, upload.site_index).await?,
            missing_blob: first_missing_blob(&mut tx, job_id, &columns.images_json)
                .await?
                .map(|(i, sha256)| (usize::try_from(i).unwrap_or(0), sha256)),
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
        read_stacks(&self.pool, job_id).await
    }

    async fn diagnostics(
        &self,
        job_id: &str,
        site_index: u32,
    ) -> Result<Option<StackDiagnostics>, JobError> {
        read_diagnostics(&self.pool, job_id, site_index).await
    }

    async fn site_records(
        &self,
        job_id: &str,
        site: Option<u32>,
    ) -> Result<Vec<SiteRecord>, JobError> {
        read_site_records(&self.pool, job_id, site).await
    }

    async fn blob_size(&self, sha256: &str) -> Result<Option<u64>, JobError> {
        read_blob_size(&self.pool, sha256).await
    }

    async fn store_identity(&self) -> Result<Option<String>, JobError> {
        read_store_identity(&self.pool).await
    }

    async fn claim_store_identity(&self, store_id: &str, now_ms: i64) -> Result<String, JobError> {
        let mut tx = self.pool.begin().await?;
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
        read_recorded_blobs(&self.pool).await
    }

    async fn site_positions(
        &self,
        job_id: &str,
        around: u32,
    ) -> Result<Option<crate::jobs::grid::Neighbourhood>, JobError> {
        read_site_positions(&self.pool, job_id, around).await
    }

    async fn unrecorded_blobs(&self, candidates: &[String]) -> Result<Vec<String>, JobError> {
        let rows: Vec<(String,)> = sqlx::query_as(
            "SELECT c FROM unnest($1::text[]) AS c
              WHERE NOT EXISTS (SELECT 1 FROM blobs b WHERE b.sha256 = c)",
        )
        .bind(candidates)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.into_iter().map(|(sha256,)| sha256).collect())
    }

    async fn held_blob_size(&self, job_id: &str, sha256: &str) -> Result<Option<u64>, JobError> {
        read_held_blob_size(&self.pool, job_id, sha256).await
    }

    async fn record_blob(
        &self,
        agent: &Agent,
        blob: NewBlob<'_>,
    ) -> Result<BlobRecorded, JobError> {
        let mut tx = self.pool.begin().await?;
        // The fence again, now that the body is in: the lease may have moved on meanwhile.
        fenced(&mut tx, agent, blob.job_id, blob.attempt, Hold::Share)
            .await?
            .require_running(blob.job_id)?;
        let new_blob = sqlx::query(
            "INSERT INTO blobs (sha256, size_bytes, created_ms) VALUES ($1, $2, $3)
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
            "INSERT INTO job_blobs (job_id, sha256) VALUES ($1, $2)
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

    async fn announce(&self, targets: &[JobTarget]) -> Result<(), JobError> {
        let payloads: Vec<String> = targets
            .iter()
            .map(|t| format!("{} {}", self.server_id, t.key()))
            .collect();
        sqlx::query("SELECT pg_notify($1, p) FROM unnest($2::text[]) AS p")
            .bind(CLAIMABLE_CHANNEL)
            .bind(payloads)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    async fn claimable_elsewhere(
        &self,
    ) -> Result<Option<futures_util::stream::BoxStream<'static, JobTarget>>, JobError> {
        let mut listener = PgListener::connect_with(&self.pool).await?;
        listener.listen(CLAIMABLE_CHANNEL).await?;
        let own = format!("{} ", self.server_id);
        let stream = futures_util::stream::unfold(listener, |mut listener| async move {
            // `try_recv` gives None when the connection drops: the stream ends, and the queue
            // listens again.
            match listener.try_recv().await {
                Ok(Some(n)) => Some((n.payload().to_owned(), listener)),
                Ok(None) | Err(_) => None,
            }
        })
        .filter_map(move |payload| {
            let target = payload
                .strip_prefix(&own)
                .is_none()
                .then(|| {
                    payload
                        .split_once(' ')
                        .map(|(_, key)| JobTarget::from_key(key))
                })
                .flatten();
            std::future::ready(target)
        });
        Ok(Some(Box::pin(stream)))
    }

    async fn review(
        &self,
        job_id: &str,
    ) -> Result<Option<bloodscan_protocol::review::ReviewView>, JobError> {
        read_review(&self.pool, job_id).await
    }

    async fn set_review(
        &self,
        change: crate::jobs::review::StatusChange<'_>,
    ) -> Result<(), JobError> {
        let mut tx = self.pool.begin().await?;
        set_review_in(&mut tx, &change).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn mark_field(
        &self,
        change: crate::jobs::review::MarkChange<'_>,
    ) -> Result<(), JobError> {
        let mut tx = self.pool.begin().await?;
        mark_field_in(&mut tx, &change).await?;
        tx.commit().await?;
        Ok(())
    }

    async fn objective_of(&self, name: &str) -> Result<Option<String>, JobError> {
        read_objective(&self.pool, name).await
    }

    async fn marked_stacks(
        &self,
        scope: Scope,
        microscope: Option<&str>,
    ) -> Result<Vec<crate::jobs::store::MarkedStack>, JobError> {
        read_marked_stacks(&self.pool, scope, microscope).await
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
                    (s.diagnostics_json::jsonb ->> 'restarts')::bigint AS restarts,
                    (s.diagnostics_json::jsonb ->> 'lag_steps')::float8 AS lag_steps,
                    (j.spec_json::jsonb -> 'stack' ->> 'images')::bigint AS images,
                    (s.diagnostics_json::jsonb -> 'z_step' ->> 'suspect')::boolean
                        AS z_step_suspect,
                    (s.diagnostics_json::jsonb -> 'z_step' ->> 'implied_um')::float8
                        AS z_step_implied_um,
                    (s.diagnostics_json::jsonb -> 'z_step' ->> 'configured_um')::float8
                        AS z_step_configured_um
               FROM stacks s
               JOIN attempts a ON a.job_id = s.job_id AND a.attempt = s.attempt
               JOIN microscopes m ON m.id = a.microscope_id
               JOIN jobs j ON j.id = s.job_id
               JOIN clinics c ON c.id = j.clinic_id
              WHERE s.job_id IN (SELECT j.id FROM jobs j
                                  WHERE j.started_ms IS NOT NULL
                                    AND ($2::text IS NULL OR EXISTS (
                                        SELECT 1 FROM attempts a2
                                          JOIN microscopes m2 ON m2.id = a2.microscope_id
                                         WHERE a2.job_id = j.id AND m2.name = $2))
                                    AND ",
            crate::storage::clinic_sql::in_scope!("$3", "$4"),
            "
                                  ORDER BY j.started_ms DESC LIMIT $1)
                AND ($2::text IS NULL OR m.name = $2)
              ORDER BY m.name, at_ms, j.id, s.site_index"
        ))
        .bind(i64::from(jobs))
        .bind(microscope)
        .bind(scope.all)
        .bind(scope.user_id)
        .fetch_all(&self.pool)
        .await?;
        Ok(rows.into_iter().map(StackFacts::from).collect())
    }
}

/// Keeps [`ImageRef`]'s wire names and the image JSON the statements above read in step.
#[cfg(test)]
mod tests {
    use super::*;
    use bloodscan_protocol::api::ImageRef;

    #[test]
    fn image_json_carries_the_names_the_statements_read() {
        let image = ImageRef {
            sha256: "ab".into(),
            record_index: bloodscan_protocol::RecordIx(3),
            z_steps: -7,
        };
        let text = json(&[image]).unwrap_or_default();
        for name in ["\"sha256\"", "\"stack_index\"", "\"z_steps\""] {
            assert!(text.contains(name), "{text} lacks {name}");
        }
    }
}
