//! The HTTP API v1, one module per resource, each with its own routes; their OpenAPI document;
//! and the operational routes `/healthz` and `/metrics`.

pub mod blobs;
pub mod claims;
pub mod jobs;
pub mod microscopes;
pub mod recordings;
pub mod sessions;
pub mod stacks;

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use bloodscan_protocol::API_PREFIX;
use utoipa::OpenApi;

use crate::http::ApiError;
use crate::state::AppState;

pub use claims::MAX_WAIT_S;

/// Largest JSON body (a stack's diagnostics are tens of kB).
pub const JSON_LIMIT_BYTES: usize = 4 * 1024 * 1024;

/// The API under its prefix, with `/healthz` and `/metrics` beside it.
pub fn router() -> Router<AppState> {
    let v1 = Router::new()
        .merge(microscopes::router())
        .merge(claims::router())
        .merge(jobs::router())
        .merge(blobs::router())
        .merge(stacks::router())
        .merge(recordings::router())
        .merge(sessions::router())
        .route("/openapi.json", get(openapi));
    Router::new()
        .nest(API_PREFIX, v1)
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics))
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

/// The OpenAPI document, generated from the handlers and wire types.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "bloodscan API",
        version = "1",
        description = "Agents authenticate with `Authorization: Bearer bsm_…` (from /enrol); people with `Bearer bsu_…` (from /sessions). Errors are `{\"error\": CODE, \"message\": TEXT}`, with `field` naming the value at fault in a 422."
    ),
    paths(
        microscopes::enrol,
        claims::claim,
        jobs::heartbeat,
        jobs::complete,
        blobs::put_blob,
        stacks::post_stack,
        jobs::submit,
        jobs::list_jobs,
        jobs::get_job,
        jobs::job_events,
        jobs::cancel,
        stacks::list_stacks,
        stacks::get_stack,
        blobs::get_blob,
        recordings::job_recording,
        recordings::fleet_recording,
        sessions::login,
        sessions::logout,
        sessions::revoke,
        microscopes::list_microscopes,
        microscopes::add_microscope,
        microscopes::revoke_microscope
    )
)]
pub struct ApiDoc;

async fn openapi() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
}
