//! `/jobs/{id}/review`, `/jobs/{id}/stacks/{site}/mark` and `/jobs/{id}/rescan`: what reviewers
//! conclude about a scan and its fields, and the follow-up scan of the fields they marked.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use bloodscan_protocol::api::{ErrorBody, JobView};
use bloodscan_protocol::review::{MarkField, RequestRescan, ReviewView, SetReview};

use crate::auth::User;
use crate::http::{ApiError, ApiJson, ApiPath, detached};
use crate::state::AppState;

/// The review routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs/{job_id}/review", get(get_review).put(set_review))
        .route(
            "/jobs/{job_id}/stacks/{site_index}/mark",
            put(mark_field).delete(clear_mark),
        )
        .route("/jobs/{job_id}/rescan", post(request_rescan))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/review", tag = "reviewer",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, body = ReviewView), (status = 404, body = ErrorBody)))]
/// A scan's review: status, reviewer, comment, field marks and rescans.
pub(super) async fn get_review(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Json<ReviewView>, ApiError> {
    Ok(Json(state.queue.review(&user.access(), &job_id).await?))
}

#[utoipa::path(put, path = "/api/v1/jobs/{job_id}/review", tag = "reviewer",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = SetReview,
    responses((status = 200, body = ReviewView), (status = 404, body = ErrorBody),
              (status = 409, description = "Not from where the scan stands", body = ErrorBody),
              (status = 422, body = ErrorBody)))]
/// Sets a scan's review status (accepted only once it succeeded and no rescan is to run).
pub(super) async fn set_review(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(request): ApiJson<SetReview>,
) -> Result<Json<ReviewView>, ApiError> {
    detached(async move {
        state
            .queue
            .set_review(&user.access(), &job_id, &request)
            .await
    })
    .await
    .map(Json)
}

#[utoipa::path(put, path = "/api/v1/jobs/{job_id}/stacks/{site_index}/mark", tag = "reviewer",
    params(("job_id" = String, Path, description = "Job id"), ("site_index" = u32, Path, description = "Site")),
    request_body = MarkField,
    responses((status = 200, body = ReviewView), (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
/// Marks a stored field (the first mark puts the scan in review).
pub(super) async fn mark_field(
    State(state): State<AppState>,
    user: User,
    ApiPath((job_id, site_index)): ApiPath<(String, u32)>,
    ApiJson(request): ApiJson<MarkField>,
) -> Result<Json<ReviewView>, ApiError> {
    detached(async move {
        state
            .queue
            .mark_field(&user.access(), &job_id, site_index, Some(&request))
            .await
    })
    .await
    .map(Json)
}

#[utoipa::path(delete, path = "/api/v1/jobs/{job_id}/stacks/{site_index}/mark", tag = "reviewer",
    params(("job_id" = String, Path, description = "Job id"), ("site_index" = u32, Path, description = "Site")),
    responses((status = 200, body = ReviewView), (status = 404, body = ErrorBody)))]
/// Clears a field's mark.
pub(super) async fn clear_mark(
    State(state): State<AppState>,
    user: User,
    ApiPath((job_id, site_index)): ApiPath<(String, u32)>,
) -> Result<Json<ReviewView>, ApiError> {
    detached(async move {
        state
            .queue
            .mark_field(&user.access(), &job_id, site_index, None)
            .await
    })
    .await
    .map(Json)
}

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/rescan", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = RequestRescan,
    responses((status = 201, description = "The follow-up scan", body = JobView),
              (status = 200, description = "The follow-up these marks already made", body = JobView),
              (status = 403, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 409, description = "No field is marked for a rescan", body = ErrorBody)))]
/// Queues a follow-up scan of exactly the fields marked out of focus, artefact or other.
pub(super) async fn request_rescan(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(request): ApiJson<RequestRescan>,
) -> Result<Response, ApiError> {
    let (job, created) = detached(async move {
        state
            .queue
            .request_rescan(&user.access(), &job_id, &request)
            .await
    })
    .await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(job)).into_response())
}
