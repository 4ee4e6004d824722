//! `/sessions`: people log in for a bearer session, log out, and an admin revokes a user's.

use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::routing::{delete, post};
use axum::{Json, Router};
use bloodscan_protocol::api::{ErrorBody, Login, Session};

use crate::auth::{User, bearer_token, log_in, log_out, revoke_sessions};
use crate::http::ClientAddr;
use crate::http::{ApiError, ApiJson, ApiPath, detached};
use crate::state::AppState;

/// The session routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/sessions", post(login))
        .route("/sessions/current", delete(logout))
        .route("/users/{username}/sessions", delete(revoke))
}

/// How many sessions a revocation ended.
#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct Revoked {
    /// Sessions ended.
    pub revoked: u64,
}

#[utoipa::path(delete, path = "/api/v1/sessions/current", tag = "coordinator",
    responses((status = 204, description = "Logged out: the token no longer works"),
              (status = 401, body = ErrorBody)))]
/// Logs out: ends the session whose bearer token made the request.
pub(super) async fn logout(
    State(state): State<AppState>,
    _user: User,
    headers: HeaderMap,
) -> Result<StatusCode, ApiError> {
    let token = bearer_token(&headers)?.to_owned();
    detached(async move { log_out(&state, &token).await }).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(delete, path = "/api/v1/users/{username}/sessions", tag = "admin",
    params(("username" = String, Path, description = "The user whose sessions end")),
    responses((status = 200, body = Revoked), (status = 401, body = ErrorBody),
              (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
/// Ends every session of a user (admins): a leaked token stops working at once.
pub(super) async fn revoke(
    State(state): State<AppState>,
    user: User,
    ApiPath(username): ApiPath<String>,
) -> Result<Json<Revoked>, ApiError> {
    user.require_admin()?;
    detached(async move { revoke_sessions(state.accounts.as_ref(), &username).await })
        .await
        .map(|revoked| Json(Revoked { revoked }))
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
