//! Uploads: blobs streamed in and committed durably before their row exists, and stacks stored
//! idempotently per (job, site) with their diagnostics and image references.

use std::collections::HashMap;

use bloodscan_protocol::api::{BlobReceipt, StackReceipt, StackSummary, StackUpload};
use bloodscan_protocol::{StackDiagnostics, StackOutcome};
use serde::Serialize;

use crate::AppState;
use crate::auth::{Agent, sha256_hex};
use crate::error::ApiError;
use crate::queue::fence;
use crate::store::{StageError, StagedBlob, is_sha256_hex};

/// The fencing and state checks a blob upload passes first.
async fn check_lease(
    state: &AppState,
    agent: &Agent,
    job_id: &str,
    attempt: u32,
) -> Result<(), ApiError> {
    // A read (one statement, so no transaction): the blob itself is streamed outside any.
    let mut conn = state.db.reader().acquire().await?;
    let fenced = fence(&mut conn, job_id, agent, attempt).await?;
    fenced.require_running(job_id)
}

impl From<StageError> for ApiError {
    fn from(e: StageError) -> Self {
        match e {
            StageError::TooLarge { .. } => ApiError::TooLarge(e.to_string()),
            StageError::HashMismatch { .. } => ApiError::Invalid(e.to_string()),
            StageError::Body(_) => ApiError::BadRequest(e.to_string()),
            StageError::Io(_) => ApiError::Internal(e.to_string()),
        }
    }
}

/// True when the blob row exists (the file is then durable).
pub async fn blob_known(state: &AppState, sha256: &str) -> Result<Option<u64>, ApiError> {
    let row: Option<(i64,)> = sqlx::query_as("SELECT size_bytes FROM blobs WHERE sha256 = ?")
        .bind(sha256)
        .fetch_optional(state.db.reader())
        .await?;
    Ok(row.map(|(n,)| u64::try_from(n).unwrap_or(0)))
}

/// Checks a blob upload may proceed: a valid name and a live lease.
pub async fn before_blob(
    state: &AppState,
    agent: &Agent,
    job_id: &str,
    attempt: u32,
    sha256: &str,
) -> Result<Option<BlobReceipt>, ApiError> {
    if !is_sha256_hex(sha256) {
        return Err(ApiError::BadRequest(format!(
            "`{sha256}` is not a lower-case hex SHA-256"
        )));
    }
    check_lease(state, agent, job_id, attempt).await?;
    Ok(blob_known(state, sha256)
        .await?
        .map(|size_bytes| BlobReceipt {
            sha256: sha256.to_owned(),
            size_bytes,
            duplicate: true,
        }))
}

/// Commits a staged blob to the store, then records it.
pub async fn commit_blob(
    state: &AppState,
    mut staged: StagedBlob,
) -> Result<BlobReceipt, ApiError> {
    state
        .store
        .commit(&mut staged)
        .await
        .map_err(|e| ApiError::Internal(format!("storing blob: {e}")))?;
    let mut tx = state.db.write().await?;
    let inserted = sqlx::query(
        "INSERT INTO blobs (sha256, size_bytes, created_ms) VALUES (?, ?, ?)
         ON CONFLICT (sha256) DO NOTHING",
    )
    .bind(staged.sha256())
    .bind(i64::try_from(staged.size_bytes()).unwrap_or(i64::MAX))
    .bind(state.clock.now_ms())
    .execute(&mut *tx)
    .await?
    .rows_affected();
    tx.commit().await?;
    if inserted > 0 {
        state.metrics.blob_stored(staged.size_bytes());
    }
    Ok(BlobReceipt {
        sha256: staged.sha256().to_owned(),
        size_bytes: staged.size_bytes(),
        duplicate: inserted == 0,
    })
}

/// The part of an upload that identifies its content, whichever attempt sends it.
#[derive(Serialize)]
struct StackContent<'a> {
    site_index: u32,
    x_steps: i64,
    y_steps: i64,
    diagnostics: &'a StackDiagnostics,
    images: &'a [bloodscan_protocol::api::ImageRef],
}

/// The first image whose blob is not stored, for the error message.
async fn first_missing_blob(
    state: &AppState,
    images: &[bloodscan_protocol::api::ImageRef],
) -> Result<(usize, String), ApiError> {
    // Blob rows are committed before their upload is acknowledged, so the read pool sees them.
    for (i, image) in images.iter().enumerate() {
        if blob_known(state, &image.sha256).await?.is_none() {
            return Ok((i, image.sha256.clone()));
        }
    }
    Err(ApiError::Internal(
        "the stack was not stored though its fence, site and blobs all check out".into(),
    ))
}

fn outcome_name(outcome: StackOutcome) -> &'static str {
    match outcome {
        StackOutcome::Accepted => "accepted",
        StackOutcome::Unverified => "unverified",
        StackOutcome::FailsafeTripped => "failsafe_tripped",
        StackOutcome::Failed => "failed",
        StackOutcome::NoSample => "no_sample",
    }
}

/// A stack and its image rows, written only if the fence passes, the site is in the job and
/// every image's blob exists; the image rows follow only if the stack went in (`changes()` counts
/// the statement before). (`+?N`: a bound value compared in a join marks the statement "re-prepare
/// on rebind", and sqlx rebinds on every call.)
const STORE_STACK: &str = "
    INSERT INTO stacks (job_id, site_index, attempt, x_steps, y_steps, outcome, sharpest_index,
                        focused_index, fitted_peak_z_steps, warnings_json, modelled_s, wall_s,
                        diagnostics_json, content_sha256, created_ms)
    SELECT ?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15
     WHERE EXISTS (SELECT 1 FROM jobs j JOIN attempts a ON a.job_id = j.id AND a.attempt = j.attempt
                    WHERE j.id = +?1 AND j.state = 'running' AND j.attempt = +?3
                      AND a.microscope_id = +?16 AND +?2 < j.sites_total)
       AND NOT EXISTS (SELECT 1 FROM json_each(?17) i
                         LEFT JOIN blobs b ON b.sha256 = json_extract(i.value, '$.sha256')
                        WHERE b.sha256 IS NULL)
    ON CONFLICT (job_id, site_index) DO NOTHING RETURNING id;
    INSERT INTO stack_images (stack_id, stack_index, z_steps, sha256)
    SELECT (SELECT id FROM stacks WHERE job_id = ?1 AND site_index = ?2),
           json_extract(i.value, '$.stack_index'), json_extract(i.value, '$.z_steps'),
           json_extract(i.value, '$.sha256')
      FROM json_each(?17) i WHERE changes() = 1";

/// Stores a finished site once: a retry of the same content is a duplicate, different content
/// for a stored site is a conflict.
pub async fn upload_stack(
    state: &AppState,
    agent: &Agent,
    job_id: &str,
    upload: &StackUpload,
) -> Result<StackReceipt, ApiError> {
    let d = &upload.diagnostics;
    if upload.images.len() > d.stack.len() {
        return Err(ApiError::Invalid(format!(
            "images: {} images for a stack of {}",
            upload.images.len(),
            d.stack.len()
        )));
    }
    for (i, image) in upload.images.iter().enumerate() {
        if !is_sha256_hex(&image.sha256) {
            return Err(ApiError::Invalid(format!(
                "images[{i}].sha256 is not a hex SHA-256"
            )));
        }
        if image.record_index as usize >= d.stack.len() {
            return Err(ApiError::Invalid(format!(
                "images[{i}].stack_index {} is outside the stack of {}",
                image.record_index,
                d.stack.len()
            )));
        }
        if upload.images[..i]
            .iter()
            .any(|other| other.record_index == image.record_index)
        {
            return Err(ApiError::Invalid(format!(
                "images[{i}].stack_index {} appears twice",
                image.record_index
            )));
        }
    }
    let content = serde_json::to_vec(&StackContent {
        site_index: upload.site_index,
        x_steps: upload.x_steps,
        y_steps: upload.y_steps,
        diagnostics: d,
        images: &upload.images,
    })
    .map_err(|e| ApiError::Internal(e.to_string()))?;
    let content_sha256 = sha256_hex(&content);
    let diagnostics_json =
        serde_json::to_string(d).map_err(|e| ApiError::Internal(e.to_string()))?;
    let warnings_json =
        serde_json::to_string(&d.warnings).map_err(|e| ApiError::Internal(e.to_string()))?;
    let now_ms = state.clock.now_ms();

    let images =
        serde_json::to_string(&upload.images).map_err(|e| ApiError::Internal(e.to_string()))?;

    let mut tx = state.db.write_fused().await?;
    // The common case in one round trip; when it writes nothing, the checks below say why.
    let inserted: Vec<(i64,)> = tx
        .fused(STORE_STACK, async |conn, sql| {
            sqlx::query_as(sql)
                .bind(job_id)
                .bind(upload.site_index)
                .bind(upload.attempt)
                .bind(upload.x_steps)
                .bind(upload.y_steps)
                .bind(outcome_name(d.outcome))
                .bind(d.sharpest_index)
                .bind(d.focused_index)
                .bind(d.fitted_peak_z_steps.filter(|z| z.is_finite()))
                .bind(warnings_json)
                .bind(if d.modelled_s.is_finite() {
                    d.modelled_s
                } else {
                    0.0
                })
                .bind(if d.wall_s.is_finite() { d.wall_s } else { 0.0 })
                .bind(diagnostics_json)
                .bind(&content_sha256)
                .bind(now_ms)
                .bind(agent.id)
                .bind(images)
                .fetch_all(conn)
                .await
        })
        .await?;
    let Some(&(stack_id,)) = inserted.first() else {
        // Nothing written: the fence, the site, a stored site (a retry or a conflict) or a
        // missing blob, in that order.
        let fenced = fence(&mut tx, job_id, agent, upload.attempt).await?;
        fenced.require_running(job_id)?;
        if upload.site_index >= fenced.sites_total {
            return Err(ApiError::Invalid(format!(
                "site_index: {} is outside the job's {} sites",
                upload.site_index, fenced.sites_total
            )));
        }
        let stored: Option<(i64, String)> = sqlx::query_as(
            "SELECT id, content_sha256 FROM stacks WHERE job_id = ? AND site_index = ?",
        )
        .bind(job_id)
        .bind(upload.site_index)
        .fetch_optional(&mut *tx)
        .await?;
        tx.rollback().await?;
        return match stored {
            Some((stack_id, stored)) if stored == content_sha256 => Ok(StackReceipt {
                stack_id,
                duplicate: true,
            }),
            Some(_) => Err(ApiError::Conflict {
                code: "stack_conflict",
                message: format!(
                    "site {} of job {job_id} is already stored with different content",
                    upload.site_index
                ),
            }),
            None => {
                let missing = first_missing_blob(state, &upload.images).await?;
                Err(ApiError::Invalid(format!(
                    "images[{}]: blob {} has not been uploaded",
                    missing.0, missing.1
                )))
            }
        };
    };
    tx.commit().await?;
    state.metrics.stack_stored();
    Ok(StackReceipt {
        stack_id,
        duplicate: false,
    })
}

/// A job's stored stacks in site order.
pub async fn stacks(state: &AppState, job_id: &str) -> Result<Vec<StackSummary>, ApiError> {
    state.queue.job(job_id).await?;
    let rows: Vec<StackRow> = sqlx::query_as(
        "SELECT id, site_index, attempt, x_steps, y_steps, outcome, sharpest_index,
                fitted_peak_z_steps, warnings_json, modelled_s
           FROM stacks WHERE job_id = ? ORDER BY site_index",
    )
    .bind(job_id)
    .fetch_all(state.db.reader())
    .await?;
    let images: Vec<(i64, String)> = sqlx::query_as(
        "SELECT i.stack_id, i.sha256 FROM stack_images i JOIN stacks s ON s.id = i.stack_id
          WHERE s.job_id = ? ORDER BY i.stack_id, i.stack_index",
    )
    .bind(job_id)
    .fetch_all(state.db.reader())
    .await?;
    let mut images_by_stack: HashMap<i64, Vec<String>> = HashMap::new();
    for (stack_id, sha256) in images {
        images_by_stack.entry(stack_id).or_default().push(sha256);
    }
    rows.into_iter()
        .map(|row| {
            Ok(StackSummary {
                id: row.id,
                site_index: u32::try_from(row.site_index).unwrap_or(0),
                attempt: u32::try_from(row.attempt).unwrap_or(0),
                x_steps: row.x_steps,
                y_steps: row.y_steps,
                outcome: row.outcome,
                sharpest_index: row.sharpest_index.and_then(|s| u32::try_from(s).ok()),
                fitted_peak_z_steps: row.fitted_peak_z_steps,
                warnings: serde_json::from_str(&row.warnings_json)
                    .map_err(|e| ApiError::Internal(e.to_string()))?,
                modelled_s: row.modelled_s,
                images: images_by_stack.remove(&row.id).unwrap_or_default(),
            })
        })
        .collect()
}

#[derive(sqlx::FromRow)]
struct StackRow {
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

/// One stack's full diagnostics record.
pub async fn diagnostics(
    state: &AppState,
    job_id: &str,
    site_index: u32,
) -> Result<StackDiagnostics, ApiError> {
    let row: Option<(String,)> =
        sqlx::query_as("SELECT diagnostics_json FROM stacks WHERE job_id = ? AND site_index = ?")
            .bind(job_id)
            .bind(site_index)
            .fetch_optional(state.db.reader())
            .await?;
    let (json,) = row.ok_or_else(|| {
        ApiError::NotFound(format!("no stack for site {site_index} of job {job_id}"))
    })?;
    serde_json::from_str(&json).map_err(|e| ApiError::Internal(e.to_string()))
}

/// One stored site with everything a reviewer sees: position, the whole diagnostics record and
/// its kept images (each tagged with its record index in `diagnostics.stack`).
#[derive(Debug, Clone)]
pub struct SiteRecord {
    /// Site in scan order.
    pub site_index: u32,
    /// The attempt that stored it.
    pub attempt: u32,
    /// Stage x, steps.
    pub x_steps: i64,
    /// Stage y, steps.
    pub y_steps: i64,
    /// The focus procedure's record.
    pub diagnostics: StackDiagnostics,
    /// Kept images in stack order.
    pub images: Vec<bloodscan_protocol::api::ImageRef>,
}

impl SiteRecord {
    /// The focused image, if it was kept.
    pub fn focused_image(&self) -> Option<&bloodscan_protocol::api::ImageRef> {
        let record = u32::try_from(self.diagnostics.focused_record()?).ok()?;
        self.images.iter().find(|i| i.record_index == record)
    }
}

/// A job's stored sites in site order, or only `site` when given.
pub async fn site_records(
    state: &AppState,
    job_id: &str,
    site: Option<u32>,
) -> Result<Vec<SiteRecord>, ApiError> {
    let rows: Vec<(i64, i64, i64, i64, i64, String)> = sqlx::query_as(
        "SELECT id, site_index, attempt, x_steps, y_steps, diagnostics_json FROM stacks
          WHERE job_id = ? AND (? IS NULL OR site_index = ?) ORDER BY site_index",
    )
    .bind(job_id)
    .bind(site)
    .bind(site)
    .fetch_all(state.db.reader())
    .await?;
    let images: Vec<(i64, i64, i64, String)> = sqlx::query_as(
        "SELECT i.stack_id, i.stack_index, i.z_steps, i.sha256 FROM stack_images i
           JOIN stacks s ON s.id = i.stack_id
          WHERE s.job_id = ? AND (? IS NULL OR s.site_index = ?)
          ORDER BY i.stack_id, i.stack_index",
    )
    .bind(job_id)
    .bind(site)
    .bind(site)
    .fetch_all(state.db.reader())
    .await?;
    let mut by_stack: HashMap<i64, Vec<bloodscan_protocol::api::ImageRef>> = HashMap::new();
    for (stack_id, stack_index, z_steps, sha256) in images {
        by_stack
            .entry(stack_id)
            .or_default()
            .push(bloodscan_protocol::api::ImageRef {
                sha256,
                record_index: u32::try_from(stack_index).unwrap_or(0),
                z_steps,
            });
    }
    rows.into_iter()
        .map(|(id, site_index, attempt, x_steps, y_steps, json)| {
            Ok(SiteRecord {
                site_index: u32::try_from(site_index).unwrap_or(0),
                attempt: u32::try_from(attempt).unwrap_or(0),
                x_steps,
                y_steps,
                diagnostics: serde_json::from_str(&json)
                    .map_err(|e| ApiError::Internal(format!("stack {id}: {e}")))?,
                images: by_stack.remove(&id).unwrap_or_default(),
            })
        })
        .collect()
}
