//! `/jobs/{id}/blobs/{sha256}` and `/blobs/{sha256}`: images streamed in under a lease,
//! verified and durable before they are acknowledged, and read back by reviewers.

use axum::body::Body;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, put};
use axum::{Json, Router};
use bloodscan_protocol::api::{BlobReceipt, ErrorBody};
use serde::Deserialize;

use crate::auth::{Agent, User};
use crate::hash::is_sha256_hex;
use crate::http::{ApiError, ApiPath, ApiQuery, detached, respond};
use crate::jobs::StagedBlob;
use crate::jobs::blobs;
use crate::state::AppState;

/// The blob routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs/{job_id}/blobs/{sha256}", put(put_blob))
        .route("/blobs/{sha256}", get(get_blob))
}

/// The attempt a blob upload belongs to.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub(super) struct AttemptQuery {
    /// The attempt that holds the lease.
    #[param(minimum = 1)]
    pub(super) attempt: u32,
}

#[utoipa::path(put, path = "/api/v1/jobs/{job_id}/blobs/{sha256}", tag = "agent",
    params(("job_id" = String, Path, description = "Job id"),
           ("sha256" = String, Path, description = "Hex SHA-256 of the body", pattern = "^[0-9a-f]{64}$"),
           AttemptQuery),
    request_body(content = Vec<u8>, content_type = "image/jpeg"),
    responses((status = 201, body = BlobReceipt), (status = 200, description = "Already stored", body = BlobReceipt),
              (status = 409, body = ErrorBody), (status = 413, body = ErrorBody),
              (status = 422, description = "Body does not match its SHA-256, or is not a JPEG within the camera's frame", body = ErrorBody),
              (status = 507, description = "The server's disk is full: nothing was stored; try again later", body = ErrorBody)))]
/// Streams one image in, verified against its SHA-256 and durable before it is acknowledged.
pub(super) async fn put_blob(
    State(state): State<AppState>,
    agent: Result<Agent, ApiError>,
    ApiPath((job_id, sha256)): ApiPath<(String, String)>,
    ApiQuery(query): ApiQuery<AttemptQuery>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let limit = state.config.blob_limit_bytes;
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit) {
        return Err(ApiError::TooLarge(format!(
            "blob exceeds the limit of {limit} bytes"
        )));
    }
    // Nobody unauthenticated gets more of the server than a short read of their body.
    let agent = match agent {
        Ok(agent) => agent,
        Err(e) => {
            drain(body, UNAUTHENTICATED_DRAIN_BYTES).await;
            return Err(e);
        }
    };
    let agent = match before_blob(&state, &agent, &job_id, query.attempt, &sha256).await {
        Ok(None) => agent,
        // Replying before the body is read makes a client that is still sending see a broken
        // connection instead of the reply (a duplicate looked like an outage, a fenced attempt
        // missed its 409): read it first, at the pace the connection's limits allow.
        Ok(Some(receipt)) => {
            drain(body, limit).await;
            return Ok((StatusCode::OK, Json(receipt)).into_response());
        }
        Err(e) => {
            drain(body, limit).await;
            return Err(e);
        }
    };
    let staged = blobs::stage(
        &state.staging_dir,
        body.into_data_stream(),
        limit,
        &sha256,
        crate::jpeg::HEADER_BYTES,
        state.blobs.keeps_staged_file(),
    )
    .await?;
    // Only a JPEG that fits the camera is stored: what is not one would break every page and
    // recording that shows it, and a claimed giant would cost its decoder gigabytes.
    crate::jpeg::check(staged.head(), state.config.image_limits)
        .map_err(|e| ApiError::Invalid(crate::validate::Invalid::new("body", e)))?;
    let upload = Upload {
        agent,
        job_id,
        attempt: query.attempt,
    };
    let receipt = detached(async move { commit_blob(&state, &upload, staged).await }).await?;
    let status = if receipt.duplicate {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((status, Json(receipt)).into_response())
}

/// The most of a refused body read before an unauthenticated request is answered (the
/// connection then closes instead of reading on).
const UNAUTHENTICATED_DRAIN_BYTES: u64 = 64 * 1024;

/// Reads and discards a body, at most `limit` bytes.
async fn drain(body: Body, limit: u64) {
    use futures_util::StreamExt;
    let mut stream = body.into_data_stream();
    let mut seen = 0u64;
    while let Some(Ok(chunk)) = stream.next().await {
        seen += chunk.len() as u64;
        if seen > limit {
            break;
        }
    }
}

#[utoipa::path(get, path = "/api/v1/blobs/{sha256}", tag = "coordinator",
    params(("sha256" = String, Path, description = "Hex SHA-256", pattern = "^[0-9a-f]{64}$")),
    responses((status = 200, content_type = "image/jpeg", body = Vec<u8>), (status = 404, body = ErrorBody)))]
/// An image.
pub(super) async fn get_blob(
    State(state): State<AppState>,
    user: User,
    ApiPath(sha256): ApiPath<String>,
) -> Result<Response, ApiError> {
    if !state.queue.has_blob(&user.access(), &sha256).await? {
        return Err(ApiError::NotFound(format!("no blob {sha256}")));
    }
    let bytes = state
        .blobs
        .read(&sha256)
        .await
        .map_err(|e| ApiError::Unavailable(format!("reading blob {sha256}: {e}")))?;
    Ok(respond::jpeg(bytes))
}

impl From<blobs::StageError> for ApiError {
    fn from(e: blobs::StageError) -> Self {
        use blobs::StageError;
        match e {
            StageError::TooLarge { .. } => ApiError::TooLarge(e.to_string()),
            StageError::HashMismatch { .. } => {
                ApiError::Invalid(crate::validate::Invalid::new("body", e))
            }
            StageError::Body(_) => ApiError::BadRequest(e.to_string()),
            StageError::Io(io) if io.kind() == std::io::ErrorKind::StorageFull => {
                crate::http::error::disk_full(&io.to_string())
            }
            StageError::Io(_) => ApiError::Internal(e.to_string()),
        }
    }
}

/// Checks a blob upload may proceed: a valid name and a live lease; a blob this job already
/// holds is acknowledged at once (one only another job holds must be sent in full: its
/// existence is not this microscope's to learn).
async fn before_blob(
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
    state.queue.require_lease(agent, job_id, attempt).await?;
    Ok(state
        .queue
        .held_blob_size(job_id, sha256)
        .await?
        .map(|size_bytes| BlobReceipt {
            sha256: sha256.to_owned(),
            size_bytes,
            duplicate: true,
        }))
}

/// Who uploads a blob, and for which job and attempt.
struct Upload {
    agent: Agent,
    job_id: String,
    attempt: u32,
}

/// Commits a staged blob to the blob store, then records it as the job's, fenced again.
async fn commit_blob(
    state: &AppState,
    upload: &Upload,
    mut staged: StagedBlob,
) -> Result<BlobReceipt, ApiError> {
    // Until its row exists, a committed blob is what the orphan sweep looks for.
    let _committing = state.sweep_gate.commit().await;
    state
        .blobs
        .commit(&mut staged)
        .await
        .map_err(|e| match e.kind() {
            std::io::ErrorKind::StorageFull => crate::http::error::disk_full(&e.to_string()),
            _ => ApiError::Unavailable(format!("storing blob: {e}; try again")),
        })?;
    let recorded = state
        .queue
        .record_blob(
            &upload.agent,
            &upload.job_id,
            upload.attempt,
            staged.sha256(),
            staged.size_bytes(),
        )
        .await?;
    if recorded.new_blob {
        state.metrics.blob_stored(staged.size_bytes());
    }
    Ok(BlobReceipt {
        sha256: staged.sha256().to_owned(),
        size_bytes: staged.size_bytes(),
        duplicate: !recorded.new_for_job,
    })
}
