//! `/jobs/{id}/stacks`: a finished site stored once, and a job's stacks and their diagnostics
//! read back.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use bloodscan_protocol::StackDiagnostics;
use bloodscan_protocol::api::{ErrorBody, StackReceipt, StackSummary, StackUpload};

use crate::auth::{Agent, User};
use crate::http::{ApiError, ApiJson, ApiPath, detached};
use crate::state::AppState;

/// The stack routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs/{job_id}/stacks", get(list_stacks).post(post_stack))
        .route("/jobs/{job_id}/stacks/{site_index}", get(get_stack))
}

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/stacks", tag = "agent",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = StackUpload,
    responses((status = 201, body = StackReceipt), (status = 200, description = "Already stored", body = StackReceipt),
              (status = 409, body = ErrorBody),
              (status = 422, description = "Invalid, naming the field: images that are not the stack's, or a stage position beyond any travel or far from where the job's grid puts the site", body = ErrorBody),
              (status = 507, description = "The server's disk is full: nothing was stored; try again later", body = ErrorBody)))]
/// Stores a finished site, once.
pub(super) async fn post_stack(
    State(state): State<AppState>,
    agent: Agent,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(upload): ApiJson<StackUpload>,
) -> Result<Response, ApiError> {
    let outcome = crate::jobs::uploads::outcome_name(upload.diagnostics.outcome);
    let warned = !upload.diagnostics.warnings.is_empty();
    let metrics = state.metrics.clone();
    let receipt =
        detached(async move { state.queue.store_stack(&agent, &job_id, &upload).await }).await?;
    if !receipt.duplicate {
        metrics.stack_stored(outcome, warned);
    }
    let status = if receipt.duplicate {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((status, Json(receipt)).into_response())
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/stacks", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, body = Vec<StackSummary>), (status = 404, body = ErrorBody)))]
/// A job's stored stacks.
pub(super) async fn list_stacks(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Json<Vec<StackSummary>>, ApiError> {
    Ok(Json(state.queue.stacks(&user.access(), &job_id).await?))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/stacks/{site_index}", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id"), ("site_index" = u32, Path, description = "Site")),
    responses((status = 200, body = StackDiagnostics), (status = 404, body = ErrorBody)))]
/// One stack's full diagnostics.
pub(super) async fn get_stack(
    State(state): State<AppState>,
    user: User,
    ApiPath((job_id, site_index)): ApiPath<(String, u32)>,
) -> Result<Json<StackDiagnostics>, ApiError> {
    Ok(Json(
        state
            .queue
            .diagnostics(&user.access(), &job_id, site_index)
            .await?,
    ))
}
