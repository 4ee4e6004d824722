//! The HTTP API v1: routes, handlers and their OpenAPI description, plus `/healthz` and
//! `/metrics`.

use std::future::Future;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, FromRequest, FromRequestParts, MatchedPath, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use bloodscan_protocol::API_PREFIX;
use bloodscan_protocol::StackDiagnostics;
use bloodscan_protocol::api::{
    BlobReceipt, Cancel, ClaimRequest, Complete, EnrolRequest, EnrolResponse, Enrolment, ErrorBody,
    Heartbeat, HeartbeatReply, JobEvent, JobState, JobView, Lease, Login, MicroscopeView,
    NewMicroscope, Session, StackReceipt, StackSummary, StackUpload, SubmitJob,
};
use serde::Deserialize;
use utoipa::OpenApi;

use crate::AppState;
use crate::admin;
use crate::auth::{Agent, ClientAddr, Role, User, log_in};
use crate::error::ApiError;
use crate::metrics::RouteLabels;
use crate::stacks;
use crate::store;

/// Largest JSON body (a stack's diagnostics are tens of kB).
pub const JSON_LIMIT_BYTES: usize = 4 * 1024 * 1024;
/// Longest claim long-poll.
pub const MAX_WAIT_S: u32 = 30;

/// A JSON body whose rejections are JSON errors.
#[derive(Debug, FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct ApiJson<T>(pub T);

/// A path whose rejections are JSON errors.
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct ApiPath<T>(pub T);

/// A query string whose rejections are JSON errors.
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct ApiQuery<T>(pub T);

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        ApiError::BadRequest(r.body_text())
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::BadRequest(r.body_text())
    }
}

/// Runs a writing handler body on its own task: a client that hangs up cannot drop it halfway
/// through a transaction.
pub(crate) async fn detached<T, F>(work: F) -> Result<T, ApiError>
where
    T: Send + 'static,
    F: Future<Output = Result<T, ApiError>> + Send + 'static,
{
    tokio::spawn(work)
        .await
        .map_err(|e| ApiError::Internal(format!("handler task: {e}")))?
}

/// The whole application.
pub fn router(state: AppState) -> Router {
    let api = Router::new()
        .route("/enrol", post(enrol))
        .route("/claims", post(claim))
        .route("/jobs", post(submit).get(list_jobs))
        .route("/jobs/{job_id}", get(get_job))
        .route("/jobs/{job_id}/events", get(job_events))
        .route("/jobs/{job_id}/heartbeat", post(heartbeat))
        .route("/jobs/{job_id}/complete", post(complete))
        .route("/jobs/{job_id}/cancel", post(cancel))
        .route("/jobs/{job_id}/blobs/{sha256}", put(put_blob))
        .route("/jobs/{job_id}/stacks", post(post_stack).get(list_stacks))
        .route("/jobs/{job_id}/stacks/{site_index}", get(get_stack))
        .route("/jobs/{job_id}/recording.rrd", get(job_recording))
        .route("/fleet/recording.rrd", get(fleet_recording))
        .route("/blobs/{sha256}", get(get_blob))
        .route("/sessions", post(login))
        .route("/microscopes", get(list_microscopes).post(add_microscope))
        .route("/microscopes/{name}/revoke", post(revoke_microscope))
        .route("/openapi.json", get(openapi));
    Router::new()
        .nest(API_PREFIX, api)
        .merge(crate::web::routes())
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(JSON_LIMIT_BYTES))
        .layer(middleware::from_fn_with_state(state.clone(), track))
        .with_state(state)
}

/// Times every request by route pattern.
async fn track(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let method = request.method().to_string();
    let started = Instant::now();
    let response = next.run(request).await;
    let status = format!("{}xx", response.status().as_u16() / 100);
    state.metrics.observe(
        RouteLabels {
            route,
            method,
            status,
        },
        started.elapsed().as_secs_f64(),
    );
    response
}

/// JSON for API paths, a page for everything else.
async fn not_found(uri: axum::http::Uri) -> Response {
    // Any /api/ path, whatever its version: a client of the API wants JSON back.
    if uri.path() == "/api" || uri.path().starts_with("/api/") {
        ApiError::NotFound("no such API route".into()).into_response()
    } else {
        crate::web::not_found_page()
    }
}

/// Liveness: the database answers.
async fn healthz(State(state): State<AppState>) -> Result<&'static str, ApiError> {
    sqlx::query("SELECT 1").execute(state.db.reader()).await?;
    Ok("ok\n")
}

async fn metrics(State(state): State<AppState>) -> Result<Response, ApiError> {
    let depth = state.queue.depth().await?;
    let text = state
        .metrics
        .render(&depth, state.queue.waiting())
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response())
}

#[utoipa::path(post, path = "/api/v1/enrol", tag = "agent",
    request_body = EnrolRequest,
    responses((status = 200, body = EnrolResponse), (status = 401, body = ErrorBody),
              (status = 422, body = ErrorBody)))]
/// Trades a one-time enrolment code for a microscope token.
async fn enrol(
    State(state): State<AppState>,
    ApiJson(request): ApiJson<EnrolRequest>,
) -> Result<Json<EnrolResponse>, ApiError> {
    detached(async move { admin::enrol(&state.db, state.clock.as_ref(), &request).await })
        .await
        .map(Json)
}

#[utoipa::path(post, path = "/api/v1/claims", tag = "agent",
    request_body = ClaimRequest,
    responses((status = 200, description = "A job leased to the caller", body = Lease),
              (status = 204, description = "No job within the wait"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)))]
/// Long-polls for a job this microscope may run.
async fn claim(
    State(state): State<AppState>,
    agent: Agent,
    ApiJson(request): ApiJson<ClaimRequest>,
) -> Result<Response, ApiError> {
    if request.wait_s > MAX_WAIT_S {
        return Err(ApiError::Invalid(format!("wait_s: at most {MAX_WAIT_S}")));
    }
    let wait = Duration::from_secs(u64::from(request.wait_s));
    Ok(match state.queue.claim(&agent, wait).await? {
        Some(lease) => Json(lease).into_response(),
        None => StatusCode::NO_CONTENT.into_response(),
    })
}

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/heartbeat", tag = "agent",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = Heartbeat,
    responses((status = 200, body = HeartbeatReply), (status = 403, body = ErrorBody),
              (status = 404, body = ErrorBody), (status = 409, description = "Stale attempt", body = ErrorBody)))]
/// Renews the lease; the reply carries cancellation.
async fn heartbeat(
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
async fn complete(
    State(state): State<AppState>,
    agent: Agent,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(request): ApiJson<Complete>,
) -> Result<Json<JobView>, ApiError> {
    detached(async move { state.queue.complete(&agent, &job_id, &request).await })
        .await
        .map(Json)
}

/// The attempt a blob upload belongs to.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
struct AttemptQuery {
    /// The attempt that holds the lease.
    attempt: u32,
}

#[utoipa::path(put, path = "/api/v1/jobs/{job_id}/blobs/{sha256}", tag = "agent",
    params(("job_id" = String, Path, description = "Job id"),
           ("sha256" = String, Path, description = "Hex SHA-256 of the body"),
           AttemptQuery),
    request_body(content = Vec<u8>, content_type = "image/jpeg"),
    responses((status = 201, body = BlobReceipt), (status = 200, description = "Already stored", body = BlobReceipt),
              (status = 409, body = ErrorBody), (status = 413, body = ErrorBody),
              (status = 422, description = "Body does not match its SHA-256", body = ErrorBody)))]
/// Streams one image in, verified against its SHA-256 and durable before it is acknowledged.
async fn put_blob(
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
    let early = match agent {
        Ok(agent) => stacks::before_blob(&state, &agent, &job_id, query.attempt, &sha256).await,
        Err(e) => Err(e),
    };
    match early {
        Ok(None) => {}
        // Replying before the body is read makes a client that is still sending see a broken
        // connection instead of the reply (a duplicate looked like an outage): read it first.
        Ok(Some(receipt)) => {
            drain(body, limit).await;
            return Ok((StatusCode::OK, Json(receipt)).into_response());
        }
        Err(e) => {
            drain(body, limit).await;
            return Err(e);
        }
    }
    let staged = store::stage(&state.staging_dir, body.into_data_stream(), limit, &sha256).await?;
    let receipt = detached(async move { stacks::commit_blob(&state, staged).await }).await?;
    let status = if receipt.duplicate {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((status, Json(receipt)).into_response())
}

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

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/stacks", tag = "agent",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = StackUpload,
    responses((status = 201, body = StackReceipt), (status = 200, description = "Already stored", body = StackReceipt),
              (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)))]
/// Stores a finished site, once.
async fn post_stack(
    State(state): State<AppState>,
    agent: Agent,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(upload): ApiJson<StackUpload>,
) -> Result<Response, ApiError> {
    let receipt =
        detached(async move { stacks::upload_stack(&state, &agent, &job_id, &upload).await })
            .await?;
    let status = if receipt.duplicate {
        StatusCode::OK
    } else {
        StatusCode::CREATED
    };
    Ok((status, Json(receipt)).into_response())
}

#[utoipa::path(post, path = "/api/v1/jobs", tag = "coordinator",
    request_body = SubmitJob,
    responses((status = 201, body = JobView), (status = 200, description = "The job this idempotency key made", body = JobView),
              (status = 403, body = ErrorBody), (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)))]
/// Queues a scan.
async fn submit(
    State(state): State<AppState>,
    user: User,
    ApiJson(request): ApiJson<SubmitJob>,
) -> Result<Response, ApiError> {
    user.require(Role::Coordinator)?;
    let (job, created) = detached(async move { state.queue.submit(&user, request).await }).await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(job)).into_response())
}

/// Filters for the job list.
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
struct JobsQuery {
    /// Only jobs in this state.
    state: Option<String>,
    /// At most this many (default 100, at most 1000).
    limit: Option<u32>,
}

#[utoipa::path(get, path = "/api/v1/jobs", tag = "coordinator", params(JobsQuery),
    responses((status = 200, body = Vec<JobView>), (status = 401, body = ErrorBody)))]
/// Jobs, newest first.
async fn list_jobs(
    State(state): State<AppState>,
    _user: User,
    ApiQuery(query): ApiQuery<JobsQuery>,
) -> Result<Json<Vec<JobView>>, ApiError> {
    let filter = match query.state.as_deref() {
        None => None,
        Some(s) => Some(
            JobState::parse(s)
                .ok_or_else(|| ApiError::Invalid(format!("state: `{s}` is not a job state")))?,
        ),
    };
    let limit = query.limit.unwrap_or(100).min(1000);
    Ok(Json(state.queue.jobs(filter, limit).await?))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, body = JobView), (status = 404, body = ErrorBody)))]
/// One job.
async fn get_job(
    State(state): State<AppState>,
    _user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Json<JobView>, ApiError> {
    Ok(Json(state.queue.job(&job_id).await?))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/events", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, body = Vec<JobEvent>), (status = 404, body = ErrorBody)))]
/// A job's event log.
async fn job_events(
    State(state): State<AppState>,
    _user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Json<Vec<JobEvent>>, ApiError> {
    Ok(Json(state.queue.events(&job_id).await?))
}

#[utoipa::path(post, path = "/api/v1/jobs/{job_id}/cancel", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    request_body = Cancel,
    responses((status = 200, body = JobView), (status = 403, body = ErrorBody), (status = 409, body = ErrorBody)))]
/// Cancels a queued or running job.
async fn cancel(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
    ApiJson(request): ApiJson<Cancel>,
) -> Result<Json<JobView>, ApiError> {
    user.require(Role::Coordinator)?;
    detached(async move {
        state
            .queue
            .cancel(&user, &job_id, request.reason.as_deref())
            .await
    })
    .await
    .map(Json)
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/stacks", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, body = Vec<StackSummary>), (status = 404, body = ErrorBody)))]
/// A job's stored stacks.
async fn list_stacks(
    State(state): State<AppState>,
    _user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Json<Vec<StackSummary>>, ApiError> {
    Ok(Json(stacks::stacks(&state, &job_id).await?))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/stacks/{site_index}", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id"), ("site_index" = u32, Path, description = "Site")),
    responses((status = 200, body = StackDiagnostics), (status = 404, body = ErrorBody)))]
/// One stack's full diagnostics.
async fn get_stack(
    State(state): State<AppState>,
    _user: User,
    ApiPath((job_id, site_index)): ApiPath<(String, u32)>,
) -> Result<Json<StackDiagnostics>, ApiError> {
    Ok(Json(
        stacks::diagnostics(&state, &job_id, site_index).await?,
    ))
}

#[utoipa::path(get, path = "/api/v1/blobs/{sha256}", tag = "coordinator",
    params(("sha256" = String, Path, description = "Hex SHA-256")),
    responses((status = 200, content_type = "image/jpeg", body = Vec<u8>), (status = 404, body = ErrorBody)))]
/// An image.
async fn get_blob(
    State(state): State<AppState>,
    _user: User,
    ApiPath(sha256): ApiPath<String>,
) -> Result<Response, ApiError> {
    if !store::is_sha256_hex(&sha256) || stacks::blob_known(&state, &sha256).await?.is_none() {
        return Err(ApiError::NotFound(format!("no blob {sha256}")));
    }
    let bytes = state
        .store
        .read(&sha256)
        .await
        .map_err(|e| ApiError::Internal(format!("reading blob {sha256}: {e}")))?;
    Ok(jpeg_response(bytes))
}

/// A content-addressed JPEG: the bytes behind a name never change, so browsers keep it.
pub(crate) fn jpeg_response(bytes: Vec<u8>) -> Response {
    (
        [
            (header::CONTENT_TYPE, "image/jpeg"),
            (
                header::CACHE_CONTROL,
                "private, max-age=31536000, immutable",
            ),
        ],
        bytes,
    )
        .into_response()
}

/// A `.rrd` file as a download.
async fn rrd_download(path: std::path::PathBuf, name: &str) -> Result<Response, ApiError> {
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| ApiError::Internal(format!("reading {}: {e}", path.display())))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/vnd.rerun.rrd".to_owned()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
        ],
        bytes,
    )
        .into_response())
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/recording.rrd", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The scan as a Rerun recording (made on demand, cached)", content_type = "application/vnd.rerun.rrd", body = Vec<u8>),
              (status = 404, body = ErrorBody)))]
/// A scan's Rerun recording: mosaic, stack images, curves against z, moves and decisions.
async fn job_recording(
    State(state): State<AppState>,
    _user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let path = crate::recordings::scan(&state, &job_id).await?;
    rrd_download(path, &format!("bloodscan-{job_id}.rrd")).await
}

#[utoipa::path(get, path = "/api/v1/fleet/recording.rrd", tag = "coordinator",
    responses((status = 200, description = "Focus quality per microscope over time as a Rerun recording", content_type = "application/vnd.rerun.rrd", body = Vec<u8>)))]
/// The fleet's focus quality over time as a Rerun recording.
async fn fleet_recording(State(state): State<AppState>, _user: User) -> Result<Response, ApiError> {
    let path = crate::recordings::fleet(&state).await?;
    rrd_download(path, "bloodscan-fleet.rrd").await
}

#[utoipa::path(post, path = "/api/v1/sessions", tag = "coordinator",
    request_body = Login,
    responses((status = 200, body = Session), (status = 401, body = ErrorBody),
              (status = 429, description = "Too many failed logins", body = ErrorBody)))]
/// Logs in: a bearer session for the API.
async fn login(
    State(state): State<AppState>,
    ClientAddr(address): ClientAddr,
    ApiJson(login): ApiJson<Login>,
) -> Result<Json<Session>, ApiError> {
    detached(async move {
        log_in(&state, &login.username, &login.password, address.as_deref())
            .await
            .map(Json)
    })
    .await
}

#[utoipa::path(get, path = "/api/v1/microscopes", tag = "coordinator",
    responses((status = 200, body = Vec<MicroscopeView>)))]
/// The fleet.
async fn list_microscopes(
    State(state): State<AppState>,
    _user: User,
) -> Result<Json<Vec<MicroscopeView>>, ApiError> {
    Ok(Json(admin::microscopes(&state.db).await?))
}

#[utoipa::path(post, path = "/api/v1/microscopes", tag = "admin",
    request_body = NewMicroscope,
    responses((status = 201, body = Enrolment), (status = 403, body = ErrorBody), (status = 409, body = ErrorBody)))]
/// Registers a microscope; the reply holds its one-time enrolment code.
async fn add_microscope(
    State(state): State<AppState>,
    user: User,
    ApiJson(request): ApiJson<NewMicroscope>,
) -> Result<Response, ApiError> {
    user.require(Role::Admin)?;
    let enrolment = detached(async move {
        admin::add_microscope(&state.db, state.clock.as_ref(), &request.name).await
    })
    .await?;
    Ok((StatusCode::CREATED, Json(enrolment)).into_response())
}

#[utoipa::path(post, path = "/api/v1/microscopes/{name}/revoke", tag = "admin",
    params(("name" = String, Path, description = "Microscope name")),
    responses((status = 204), (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
/// Revokes a microscope; its jobs go back in the queue.
async fn revoke_microscope(
    State(state): State<AppState>,
    user: User,
    ApiPath(name): ApiPath<String>,
) -> Result<StatusCode, ApiError> {
    user.require(Role::Admin)?;
    detached(async move {
        admin::revoke_microscope(&state.db, state.clock.as_ref(), &name).await?;
        state.queue.wake();
        Ok(StatusCode::NO_CONTENT)
    })
    .await
}

/// The OpenAPI document, generated from the handlers and wire types above.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "bloodscan API",
        version = "1",
        description = "Agents authenticate with `Authorization: Bearer bsm_…` (from /enrol); people with `Bearer bsu_…` (from /sessions). Errors are `{\"error\": CODE, \"message\": TEXT}`."
    ),
    paths(
        enrol,
        claim,
        heartbeat,
        complete,
        put_blob,
        post_stack,
        submit,
        list_jobs,
        get_job,
        job_events,
        cancel,
        list_stacks,
        get_stack,
        get_blob,
        job_recording,
        fleet_recording,
        login,
        list_microscopes,
        add_microscope,
        revoke_microscope
    )
)]
pub struct ApiDoc;

async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}
