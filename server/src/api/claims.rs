//! `/claims`: a microscope long-polls for a job it may run.

use std::time::Duration;

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use axum::{Json, Router};
use bloodscan_protocol::api::{ClaimRequest, ErrorBody, Lease};

use crate::auth::Agent;
use crate::http::{ApiError, ApiJson};
use crate::state::AppState;
use crate::validate::Invalid;

/// Longest claim long-poll.
pub const MAX_WAIT_S: u32 = 30;

/// The claim route.
pub fn router() -> Router<AppState> {
    Router::new().route("/claims", post(claim))
}

#[utoipa::path(post, path = "/api/v1/claims", tag = "agent",
    request_body = ClaimRequest,
    responses((status = 200, description = "A job leased to the caller", body = Lease),
              (status = 204, description = "No job within the wait"),
              (status = 401, body = ErrorBody), (status = 403, body = ErrorBody)))]
/// Long-polls for a job this microscope may run.
pub(super) async fn claim(
    State(state): State<AppState>,
    agent: Agent,
    ApiJson(request): ApiJson<ClaimRequest>,
) -> Result<Response, ApiError> {
    if request.wait_s > MAX_WAIT_S {
        return Err(Invalid::new("wait_s", format!("at most {MAX_WAIT_S}")).into());
    }
    let wait = Duration::from_secs(u64::from(request.wait_s));
    Ok(match state.queue.claim(&agent, wait).await? {
        Some(lease) => Json(lease).into_response(),
        None => StatusCode::NO_CONTENT.into_response(),
    })
}
