//! What a job store's rows mean, whatever engine holds them: decoding job, stack and site rows
//! into the domain's views, and encoding a stack's columns. The SQL lives with each engine.

use std::collections::HashMap;

use bloodscan_protocol::api::{ImageRef, JobSpec, JobView, StackSummary};
use bloodscan_protocol::{RecordIx, ReviewStatus, StackDiagnostics};

use crate::jobs::JobError;
use crate::jobs::lifecycle::JobState;
use crate::jobs::store::{NewStack, SiteRecord, StackFacts};
use crate::jobs::uploads::outcome_name;

impl From<sqlx::Error> for JobError {
    fn from(e: sqlx::Error) -> Self {
        if unreachable(&e) {
            JobError::Unavailable(e.to_string())
        } else if storage_full(&e) {
            JobError::StorageFull(e.to_string())
        } else {
            JobError::Store(e.to_string())
        }
    }
}

impl From<sqlx::Error> for crate::accounts::AccountError {
    fn from(e: sqlx::Error) -> Self {
        if unreachable(&e) {
            crate::accounts::AccountError::Unavailable(e.to_string())
        } else {
            crate::accounts::AccountError::Failed(e.to_string())
        }
    }
}

/// True when `e` says the database's disk is full (SQLite's SQLITE_FULL, PostgreSQL's 53100):
/// nothing was written, and nothing will be until space is freed.
pub fn storage_full(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Database(db) => db.code().is_some_and(|c| matches!(&*c, "13" | "53100")),
        sqlx::Error::Io(io) => io.kind() == std::io::ErrorKind::StorageFull,
        _ => false,
    }
}

/// True when `e` says the database could not be reached or dropped the connection (a lost
/// server, a restart, a full pool that could not reconnect), not that a statement was wrong:
/// a retry may succeed once it is back.
pub fn unreachable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::WorkerCrashed => true,
        // SQLSTATE class 08 (connection exception), 57P01-57P03 (shut down, cannot connect now).
        sqlx::Error::Database(db) => db
            .code()
            .is_some_and(|c| c.starts_with("08") || matches!(&*c, "57P01" | "57P02" | "57P03")),
        _ => false,
    }
}

/// A job as the job view's query selects it (the same columns on every engine).
#[derive(Debug, sqlx::FromRow)]
pub struct JobRow {
    id: String,
    state: String,
    spec_json: String,
    attempt: i64,
    microscope: Option<String>,
    sites_done: i64,
    sites_failed: i64,
    sites_flagged: i64,
    sites_total: i64,
    target_microscope: Option<String>,
    target_objective: Option<String>,
    unschedulable: bool,
    reason: Option<String>,
    review_status: String,
    rescan_of: Option<String>,
    submitter: Option<String>,
    clinic: String,
    created_ms: i64,
    started_ms: Option<i64>,
    finished_ms: Option<i64>,
}

/// The job view's query, in SQL both engines speak, completed by a static tail (sqlx accepts
/// only static SQL).
macro_rules! job_select {
    ($($tail:tt)+) => {
        concat!(
            "SELECT j.id, j.state, j.spec_json, j.attempt, m.name AS microscope,
                    (SELECT COUNT(*) FROM stacks s WHERE s.job_id = j.id) AS sites_done,
                    (SELECT COUNT(*) FROM stacks s WHERE s.job_id = j.id AND s.outcome = 'failed')
                        AS sites_failed,
                    (SELECT COUNT(*) FROM stacks s WHERE s.job_id = j.id
                        AND s.outcome NOT IN ('failed', 'no_sample')
                        AND (s.outcome <> 'accepted' OR s.warnings_json <> '[]')) AS sites_flagged,
                    j.sites_total, j.target_microscope, j.target_objective,
                    (j.state = 'queued' AND NOT EXISTS (SELECT 1 FROM microscopes t
                        WHERE t.status = 'active' AND t.clinic_id = j.clinic_id
                          AND (t.name = j.target_microscope
                           OR (j.target_microscope IS NULL AND t.objective = j.target_objective))))
                        AS unschedulable,
                    j.reason, j.review_status, j.rescan_of, u.username AS submitter,
                    c.name AS clinic, j.created_ms, j.started_ms, j.finished_ms
               FROM jobs j JOIN clinics c ON c.id = j.clinic_id
                           LEFT JOIN microscopes m ON m.id = j.microscope_id
                           LEFT JOIN users u ON u.id = j.submitted_by ",
            $($tail)+
        )
    };
}
pub(crate) use job_select;

/// A stored job state.
pub fn state_of(stored: &str) -> Result<JobState, JobError> {
    JobState::parse(stored).ok_or_else(|| JobError::Store(format!("job state `{stored}`")))
}

/// A stored review status.
pub fn review_status_of(stored: &str) -> Result<ReviewStatus, JobError> {
    ReviewStatus::parse(stored).ok_or_else(|| JobError::Store(format!("review status `{stored}`")))
}

/// A stored scan spec.
pub fn spec_of(job_id: &str, spec_json: &str) -> Result<JobSpec, JobError> {
    serde_json::from_str(spec_json)
        .map_err(|e| JobError::Store(format!("stored spec of {job_id}: {e}")))
}

/// A value as the JSON text a column stores.
pub fn json<T: serde::Serialize + ?Sized>(value: &T) -> Result<String, JobError> {
    serde_json::to_string(value).map_err(|e| JobError::Store(e.to_string()))
}

/// A stored count or index that the wire carries as `u32` (0 for the impossible negative).
pub fn count(n: i64) -> u32 {
    u32::try_from(n).unwrap_or(0)
}

impl JobRow {
    /// The job's view, with the reason it cannot be scheduled when none can take it.
    pub fn view(self) -> Result<JobView, JobError> {
        let unschedulable = match (&self.target_microscope, &self.target_objective) {
            _ if !self.unschedulable => None,
            (Some(name), _) => Some(format!(
                "microscope `{name}` is not enrolled and active in clinic {}",
                self.clinic
            )),
            (None, Some(objective)) => Some(format!(
                "no enrolled microscope of clinic {} has the objective `{objective}`",
                self.clinic
            )),
            (None, None) => Some("the job names no target".to_owned()),
        };
        Ok(JobView {
            unschedulable,
            sites_failed: count(self.sites_failed),
            sites_flagged: count(self.sites_flagged),
            state: state_of(&self.state)?,
            spec: spec_of(&self.id, &self.spec_json)?,
            id: self.id,
            attempt: count(self.attempt),
            microscope: self.microscope,
            sites_done: count(self.sites_done),
            sites_total: count(self.sites_total),
            reason: self.reason,
            review_status: review_status_of(&self.review_status)?,
            rescan_of: self.rescan_of,
            submitted_by: self.submitter,
            clinic: self.clinic,
            created_ms: self.created_ms,
            started_ms: self.started_ms,
            finished_ms: self.finished_ms,
        })
    }
}

/// A stack's stored columns beyond its position, encoded once for the insert or the
/// replacement that writes them.
pub struct StackColumns {
    /// The outcome's stored name.
    pub outcome: &'static str,
    /// The sharpest image's record.
    pub sharpest_index: Option<u32>,
    /// The focused image's record.
    pub focused_index: Option<u32>,
    /// The fitted peak, when finite.
    pub fitted_peak_z_steps: Option<f64>,
    /// The warnings as JSON.
    pub warnings_json: String,
    /// Modelled time, 0 when not finite.
    pub modelled_s: f64,
    /// Wall time, 0 when not finite.
    pub wall_s: f64,
    /// The whole diagnostics record as JSON.
    pub diagnostics_json: String,
    /// The kept images as JSON (`[{sha256, stack_index, z_steps}]`).
    pub images_json: String,
}

impl StackColumns {
    /// Encodes a checked stack.
    pub fn of(stack: &NewStack<'_>) -> Result<StackColumns, JobError> {
        let d = &stack.upload.diagnostics;
        let finite_or_zero = |v: f64| if v.is_finite() { v } else { 0.0 };
        Ok(StackColumns {
            outcome: outcome_name(d.outcome),
            sharpest_index: d.sharpest_index,
            focused_index: d.focused_index,
            fitted_peak_z_steps: d.fitted_peak_z_steps.filter(|z| z.is_finite()),
            warnings_json: json(&d.warnings)?,
            modelled_s: finite_or_zero(d.modelled_s),
            wall_s: finite_or_zero(d.wall_s),
            diagnostics_json: json(d)?,
            images_json: json(&stack.upload.images)?,
        })
    }
}

/// A stack row as the stack list selects it.
#[derive(sqlx::FromRow)]
pub struct StackRow {
    id: i64,
    site_index: i64,
    attempt: i64,
    x_steps: i64,
    y_steps: i64,
    outcome: String,
    sharpest_index: Option<i64>,
    fitted_peak_z_steps: Option<f64>,
    warnings_json: String,
    modelled_s: f64,
}

/// Stack summaries from their rows and their images' `(stack_id, sha256)` in stack order.
pub fn stack_summaries(
    rows: Vec<StackRow>,
    images: Vec<(i64, String)>,
) -> Result<Vec<StackSummary>, JobError> {
    let mut images_by_stack: HashMap<i64, Vec<String>> = HashMap::new();
    for (stack_id, sha256) in images {
        images_by_stack.entry(stack_id).or_default().push(sha256);
    }
    rows.into_iter()
        .map(|row| {
            Ok(StackSummary {
                id: row.id,
                site_index: count(row.site_index),
                attempt: count(row.attempt),
                x_steps: row.x_steps,
                y_steps: row.y_steps,
                outcome: row.outcome,
                sharpest_index: row.sharpest_index.and_then(|s| u32::try_from(s).ok()),
                fitted_peak_z_steps: row.fitted_peak_z_steps,
                warnings: serde_json::from_str(&row.warnings_json)
                    .map_err(|e| JobError::Store(e.to_string()))?,
                modelled_s: row.modelled_s,
                images: images_by_stack.remove(&row.id).unwrap_or_default(),
            })
        })
        .collect()
}

/// `(id, site_index, attempt, x_steps, y_steps, diagnostics_json)` of a stored site.
pub type SiteRow = (i64, i64, i64, i64, i64, String, i64);

/// Site records from their rows and their images' `(stack_id, stack_index, z_steps, sha256)`.
pub fn site_records(
    rows: Vec<SiteRow>,
    images: Vec<(i64, i64, i64, String)>,
) -> Result<Vec<SiteRecord>, JobError> {
    let mut by_stack: HashMap<i64, Vec<ImageRef>> = HashMap::new();
    for (stack_id, stack_index, z_steps, sha256) in images {
        by_stack.entry(stack_id).or_default().push(ImageRef {
            sha256,
            record_index: RecordIx(count(stack_index)),
            z_steps,
        });
    }
    rows.into_iter()
        .map(
            |(id, site_index, attempt, x_steps, y_steps, json, stored_ms)| {
                let diagnostics: StackDiagnostics = serde_json::from_str(&json)
                    .map_err(|e| JobError::Store(format!("stack {id}: {e}")))?;
                Ok(SiteRecord {
                    site_index: count(site_index),
                    attempt: count(attempt),
                    x_steps,
                    y_steps,
                    diagnostics,
                    images: by_stack.remove(&id).unwrap_or_default(),
                    stored_ms,
                })
            },
        )
        .collect()
}

/// A stored diagnostics record.
pub fn diagnostics_of(json: &str) -> Result<StackDiagnostics, JobError> {
    serde_json::from_str(json).map_err(|e| JobError::Store(e.to_string()))
}

/// Counts by clinic and state from `(clinic, state, count)` rows, every clinic's every state
/// listed (0 where no row has it).
pub fn depth_by_clinic(
    clinics: &[(i64, String)],
    rows: &[(String, String, i64)],
) -> Vec<(String, JobState, i64)> {
    clinics
        .iter()
        .flat_map(|(_, clinic)| {
            JobState::ALL.into_iter().map(move |state| {
                let n = rows
                    .iter()
                    .find(|(c, s, _)| c == clinic && s == state.as_str())
                    .map_or(0, |(.., n)| *n);
                (clinic.clone(), state, n)
            })
        })
        .collect()
}

/// A microscope as the fleet list selects it.
#[derive(sqlx::FromRow)]
pub struct MicroscopeRow {
    name: String,
    status: String,
    objective: Option<String>,
    agent_version: Option<String>,
    last_seen_ms: Option<i64>,
    clinic: String,
}

/// The fleet's views from their rows.
pub fn microscope_views(rows: Vec<MicroscopeRow>) -> Vec<bloodscan_protocol::api::MicroscopeView> {
    rows.into_iter()
        .map(|m| bloodscan_protocol::api::MicroscopeView {
            name: m.name,
            status: m.status,
            capabilities: m
                .objective
                .map(|objective| bloodscan_protocol::api::Capabilities { objective }),
            agent_version: m.agent_version,
            last_seen_ms: m.last_seen_ms,
            clinic: m.clinic,
        })
        .collect()
}

/// A stack as the focus-quality query selects it (the columns of [`StackFacts`]).
#[derive(sqlx::FromRow)]
pub struct StackFactsRow {
    microscope: String,
    clinic: String,
    job_id: String,
    sample_id: String,
    at_ms: i64,
    x_steps: i64,
    y_steps: i64,
    sharpest_index: Option<i64>,
    fitted_peak_z_steps: Option<f64>,
    modelled_s: f64,
    restarts: Option<i64>,
    lag_steps: Option<f64>,
    images: Option<i64>,
    z_step_suspect: Option<bool>,
    z_step_implied_um: Option<f64>,
    z_step_configured_um: Option<f64>,
}

impl From<StackFactsRow> for StackFacts {
    fn from(r: StackFactsRow) -> Self {
        StackFacts {
            microscope: r.microscope,
            clinic: r.clinic,
            job_id: r.job_id,
            sample_id: r.sample_id,
            at_ms: r.at_ms,
            x_steps: r.x_steps,
            y_steps: r.y_steps,
            sharpest_index: r.sharpest_index,
            fitted_peak_z_steps: r.fitted_peak_z_steps,
            modelled_s: r.modelled_s,
            restarts: r.restarts,
            lag_steps: r.lag_steps,
            images: r.images,
            z_step_suspect_um: r
                .z_step_implied_um
                .zip(r.z_step_configured_um)
                .filter(|_| r.z_step_suspect == Some(true)),
        }
    }
}
