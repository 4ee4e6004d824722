//! `/microscopes` and `/enrol`: the fleet, registering and revoking microscopes, and a
//! microscope trading its one-time code for a token.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use bloodscan_protocol::api::{
    EnrolRequest, EnrolResponse, Enrolment, ErrorBody, MicroscopeView, NewMicroscope,
};

use crate::admin;
use crate::auth::User;
use crate::http::{ApiError, ApiJson, ApiPath, detached};
use crate::state::AppState;

/// The microscope routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/enrol", post(enrol))
        .route("/microscopes", get(list_microscopes).post(add_microscope))
        .route("/microscopes/{name}/revoke", post(revoke_microscope))
}

#[utoipa::path(post, path = "/api/v1/enrol", tag = "agent",
    request_body = EnrolRequest,
    responses((status = 200, body = EnrolResponse), (status = 401, body = ErrorBody),
              (status = 422, body = ErrorBody)))]
/// Trades a one-time enrolment code for a microscope token.
pub(super) async fn enrol(
    State(state): State<AppState>,
    ApiJson(request): ApiJson<EnrolRequest>,
) -> Result<Json<EnrolResponse>, ApiError> {
    detached(
        async move { admin::enrol(state.accounts.as_ref(), state.clock.as_ref(), &request).await },
    )
    .await
    .map(Json)
}

#[utoipa::path(get, path = "/api/v1/microscopes", tag = "coordinator",
    responses((status = 200, body = Vec<MicroscopeView>)))]
/// The microscopes of the caller's clinics (every clinic's for a global role).
pub(super) async fn list_microscopes(
    State(state): State<AppState>,
    user: User,
) -> Result<Json<Vec<MicroscopeView>>, ApiError> {
    Ok(Json(
        admin::microscopes_for(state.accounts.as_ref(), &user.access()).await?,
    ))
}

#[utoipa::path(post, path = "/api/v1/microscopes", tag = "admin",
    request_body = NewMicroscope,
    responses((status = 201, body = Enrolment), (status = 403, body = ErrorBody), (status = 409, body = ErrorBody)))]
/// Registers a microscope; the reply holds its one-time enrolment code.
pub(super) async fn add_microscope(
    State(state): State<AppState>,
    user: User,
    ApiJson(request): ApiJson<NewMicroscope>,
) -> Result<Response, ApiError> {
    user.require_admin()?;
    let enrolment = detached(async move {
        admin::add_microscope(
            state.accounts.as_ref(),
            state.clock.as_ref(),
            &request.name,
            request.clinic.as_deref(),
        )
        .await
    })
    .await?;
    Ok((StatusCode::CREATED, Json(enrolment)).into_response())
}

#[utoipa::path(post, path = "/api/v1/microscopes/{name}/revoke", tag = "admin",
    params(("name" = String, Path, description = "Microscope name")),
    responses((status = 204), (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
/// Revokes a microscope; its jobs go back in the queue.
pub(super) async fn revoke_microscope(
    State(state): State<AppState>,
    user: User,
    ApiPath(name): ApiPath<String>,
) -> Result<StatusCode, ApiError> {
    user.require_admin()?;
    detached(async move {
        state.queue.revoke(&name).await?;
        Ok::<_, ApiError>(StatusCode::NO_CONTENT)
    })
    .await
}
