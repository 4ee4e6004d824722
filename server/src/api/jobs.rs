//! `/jobs`: coordinators submit, list, read and cancel scans; the microscope holding one
//! renews its lease and ends its attempt.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use bloodscan_protocol::api::{
    Cancel, Complete, ErrorBody, Heartbeat, HeartbeatReply, JobEvent, JobState, JobView, SubmitJob,
};
use serde::Deserialize;

use crate::auth::{Agent, User};
use crate::http::{ApiError, ApiJson, ApiPath, ApiQuery, detached};
use crate::state::AppState;
use crate::validate::Invalid;

/// The job routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs", post(submit).get(list_jobs))
        .route("/jobs/{job_id}", get(get_job))
        .route("/jobs/{job_id}/events", get(job_events))
        .route("/jobs/{job_id}/heartbeat", post(heartbeat))
        .route("/jobs/{job_id}/complete", post(complete))
        .route("/jobs/{job_id}/cancel", post(cancel))
}

#[utoipa::path(post, path = "/api/v1/jobs", tag = "coordinator",
    request_body = SubmitJob,
    responses((status = 201, body = JobView), (status = 200, description = "The job this idempotency key made", body = JobView),
              (status = 403, body = ErrorBody), (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)))]
/// Queues a scan.
pub(super) async fn submit(
    State(state): State<AppState>,
    user: User,
    ApiJson(request): ApiJson<SubmitJob>,
) -> Result<Response, ApiError> {
    let (job, created) =
        detached(async move { state.queue.submit(&user.access(), request).await }).await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(job)).into_response())
}

/// Filters for the job list.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub(super) struct JobsQuery {
    /// Only jobs in this state.
    #[param(value_type = Option<bloodscan_protocol::api::JobState>)]
    pub(super) state: Option<String>,
    /// Only jobs of the clinic of this name.
    #[param(pattern = "^[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}$")]
    pub(super) clinic: Option<String>,
    /// At most this many (default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub(super) limit: Option<u32>,
}

#[utoipa::path(get, path = "/api/v1/jobs", tag = "coordinator", params(JobsQuery),
    responses((status = 200, body = Vec<JobView>), (status = 401, body = ErrorBody)))]
/// Jobs, newest first.
pub(super) async fn list_jobs(
    State(state): State<AppState>,
    user: User,
    ApiQuery(query): ApiQuery<JobsQuery>,
) -> Result<Json<Vec<JobView>>, ApiError> {
    let state_filter = match query.state.as_deref() {
        None => None,
        Some(s) => Some(
            JobState::parse(s)
                .ok_or_else(|| Invalid::new("state", format!("`{s}` is not a job state")))?,
        ),
    };
    let limit = query.limit.unwrap_or(100);
    if !(1..=1000).contains(&limit) {
        return Err(Invalid::new("limit", format!("must be 1–1000, got {limit}")).into());
    }
    if let Some(clinic) = &query.clinic {
        crate::validate::name("clinic", clinic)?;
    }
    let filter = crate::jobs::JobFilter {
        state: state_filter,
        clinic: query.clinic.as_deref(),
        review: None,
    };
    Ok(Json(state.queue.jobs(&user.access(), filter, limit).await?))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, body = JobView), (status = 404, body = ErrorBody)))]
/// One job.
pub(super) async fn get_job(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(state.queue.job(&user.access(), &job_id).await?))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/events", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, body = Vec<JobEvent>), (status = 404, body = ErrorBody)))]
/// A job's event log.
pub(super) async fn job_events(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Json<Vec<JobEvent>>, ApiError> {
    Ok(Json(state.queue.events(&user.access(), &job_id).await?))
}

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/cancel", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = Cancel,
    responses((status = 200, body = JobView), (status = 403, body = ErrorBody), (status = 409, body = ErrorBody)))]
/// Cancels a queued or running job.
pub(super) async fn cancel(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(request): ApiJson<Cancel>,
) -> Result<Json<JobView>, ApiError> {
    detached(async move {
        state
            .queue
            .cancel(&user.access(), &job_id, request.reason.as_deref())
            .await
    })
    .await
    .map(Json)
}

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/heartbeat", tag = "agent",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = Heartbeat,
    responses((status = 200, body = HeartbeatReply), (status = 403, body = ErrorBody),
              (status = 404, body = ErrorBody), (status = 409, description = "Stale attempt", body = ErrorBody)))]
/// Renews the lease; the reply carries cancellation.
pub(super) async fn heartbeat(
    State(state): State<AppState>,
    agent: Agent,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(beat): ApiJson<Heartbeat>,
) -> Result<Json<HeartbeatReply>, ApiError> {
    detached(async move { state.queue.heartbeat(&agent, &job_id, &beat).await })
        .await
        .map(Json)
}

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/complete", tag = "agent",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = Complete,
    responses((status = 200, body = JobView), (status = 409, body = ErrorBody)))]
/// Ends the caller's attempt.
pub(super) async fn complete(
    State(state): State<AppState>,
    agent: Agent,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(request): ApiJson<Complete>,
) -> Result<Json<JobView>, ApiError> {
    detached(async move { state.queue.complete(&agent, &job_id, &request).await })
        .await
        .map(Json)
}
