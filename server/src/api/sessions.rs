//! `/sessions`: people log in for a bearer session.

use axum::extract::State;
use axum::routing::post;
use axum::{Json, Router};
use bloodscan_protocol::api::{ErrorBody, Login, Session};

use crate::auth::log_in;
use crate::http::ClientAddr;
use crate::http::{ApiError, ApiJson, detached};
use crate::state::AppState;

/// The session routes.
pub fn router() -> Router<AppState> {
    Router::new().route("/sessions", post(login))
}

#[utoipa::path(post, path = "/api/v1/sessions", tag = "coordinator",
    request_body = Login,
    responses((status = 200, body = Session), (status = 401, body = ErrorBody),
              (status = 429, description = "Too many failed logins", body = ErrorBody)))]
/// Logs in: a bearer session for the API.
pub(super) async fn login(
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
