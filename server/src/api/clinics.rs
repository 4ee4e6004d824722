//! `/clinics`, `/users` and `/microscopes/{name}/move`: an admin's management of clinics, of the
//! people and their roles in each, and of which clinic a microscope serves.

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use axum::{Json, Router};
use bloodscan_protocol::api::ErrorBody;
use bloodscan_protocol::clinics::{
    ClinicName, ClinicView, GrantGlobalRole, GrantRole, MoveMicroscope, Moved, NewUser, UserRoles,
};

use crate::admin::{self, NewRoles};
use crate::auth::User;
use crate::http::{ApiError, ApiJson, ApiPath, detached};
use crate::state::AppState;

/// The admin routes for clinics, people and moves.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/clinics", get(list_clinics).post(add_clinic))
        .route("/clinics/{name}", put(rename_clinic))
        .route("/users", post(add_user))
        .route(
            "/users/{username}/roles/{clinic}",
            put(grant_role).delete(revoke_role),
        )
        .route(
            "/users/{username}/global-role",
            put(grant_global_role).delete(revoke_global_role),
        )
        .route("/microscopes/{name}/move", post(move_microscope))
}

#[utoipa::path(get, path = "/api/v1/clinics", tag = "admin",
    responses((status = 200, body = Vec<ClinicView>), (status = 403, body = ErrorBody)))]
/// Every clinic with its microscopes, people and scans counted.
pub(super) async fn list_clinics(
    State(state): State<AppState>,
    user: User,
) -> Result<Json<Vec<ClinicView>>, ApiError> {
    user.require_admin()?;
    Ok(Json(admin::clinics(state.accounts.as_ref()).await?))
}

#[utoipa::path(post, path = "/api/v1/clinics", tag = "admin",
    request_body = ClinicName,
    responses((status = 201, body = ClinicView), (status = 403, body = ErrorBody),
              (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)))]
/// Adds a clinic.
pub(super) async fn add_clinic(
    State(state): State<AppState>,
    user: User,
    ApiJson(request): ApiJson<ClinicName>,
) -> Result<Response, ApiError> {
    user.require_admin()?;
    detached(async move {
        admin::add_clinic(state.accounts.as_ref(), state.clock.as_ref(), &request.name).await?;
        let view = ClinicView {
            name: request.name,
            microscopes: 0,
            people: 0,
            jobs: 0,
        };
        Ok::<_, ApiError>((StatusCode::CREATED, Json(view)).into_response())
    })
    .await
}

#[utoipa::path(put, path = "/api/v1/clinics/{name}", tag = "admin",
    params(("name" = String, Path, description = "The clinic's current name")),
    request_body(content = ClinicName, description = "Its new name"),
    responses((status = 204), (status = 403, body = ErrorBody), (status = 404, body = ErrorBody),
              (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)))]
/// Renames a clinic; its scans, microscopes and people stay with it.
pub(super) async fn rename_clinic(
    State(state): State<AppState>,
    user: User,
    ApiPath(name): ApiPath<String>,
    ApiJson(request): ApiJson<ClinicName>,
) -> Result<StatusCode, ApiError> {
    user.require_admin()?;
    detached(async move {
        admin::rename_clinic(state.accounts.as_ref(), &name, &request.name).await?;
        Ok::<_, ApiError>(StatusCode::NO_CONTENT)
    })
    .await
}

#[utoipa::path(post, path = "/api/v1/users", tag = "admin",
    request_body = NewUser,
    responses((status = 201, body = UserRoles), (status = 403, body = ErrorBody),
              (status = 404, description = "No such clinic", body = ErrorBody),
              (status = 409, body = ErrorBody), (status = 422, body = ErrorBody)))]
/// Adds a person with a role in a clinic, a global role, or both.
pub(super) async fn add_user(
    State(state): State<AppState>,
    user: User,
    ApiJson(request): ApiJson<NewUser>,
) -> Result<Response, ApiError> {
    user.require_admin()?;
    detached(async move {
        let roles = NewRoles {
            clinic: request.clinic.as_deref(),
            role: request.role,
            global: request.global_role,
        };
        admin::add_user(
            state.accounts.as_ref(),
            state.clock.as_ref(),
            &request.username,
            roles,
            &request.password,
        )
        .await?;
        let roles = admin::user_roles(state.accounts.as_ref(), &request.username).await?;
        Ok::<_, ApiError>((StatusCode::CREATED, Json(roles)).into_response())
    })
    .await
}

#[utoipa::path(put, path = "/api/v1/users/{username}/roles/{clinic}", tag = "admin",
    params(("username" = String, Path, description = "Login name"),
           ("clinic" = String, Path, description = "Clinic name")),
    request_body = GrantRole,
    responses((status = 200, body = UserRoles), (status = 403, body = ErrorBody),
              (status = 404, body = ErrorBody)))]
/// Grants a person a role in a clinic (replacing the one they held there).
pub(super) async fn grant_role(
    State(state): State<AppState>,
    user: User,
    ApiPath((username, clinic)): ApiPath<(String, String)>,
    ApiJson(request): ApiJson<GrantRole>,
) -> Result<Json<UserRoles>, ApiError> {
    user.require_admin()?;
    detached(async move {
        admin::set_clinic_role(
            state.accounts.as_ref(),
            &username,
            &clinic,
            Some(request.role),
        )
        .await
        .map_err(ApiError::from)
    })
    .await
    .map(Json)
}

#[utoipa::path(delete, path = "/api/v1/users/{username}/roles/{clinic}", tag = "admin",
    params(("username" = String, Path, description = "Login name"),
           ("clinic" = String, Path, description = "Clinic name")),
    responses((status = 200, description = "Their roles now; with none left, every session ended", body = UserRoles),
              (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
/// Revokes a person's role in a clinic; one left with no role is logged out everywhere.
pub(super) async fn revoke_role(
    State(state): State<AppState>,
    user: User,
    ApiPath((username, clinic)): ApiPath<(String, String)>,
) -> Result<Json<UserRoles>, ApiError> {
    user.require_admin()?;
    detached(async move {
        admin::set_clinic_role(state.accounts.as_ref(), &username, &clinic, None)
            .await
            .map_err(ApiError::from)
    })
    .await
    .map(Json)
}

#[utoipa::path(put, path = "/api/v1/users/{username}/global-role", tag = "admin",
    params(("username" = String, Path, description = "Login name")),
    request_body = GrantGlobalRole,
    responses((status = 200, body = UserRoles), (status = 403, body = ErrorBody),
              (status = 404, body = ErrorBody)))]
/// Grants a person a global role: admin, or the programme's read-only view.
pub(super) async fn grant_global_role(
    State(state): State<AppState>,
    user: User,
    ApiPath(username): ApiPath<String>,
    ApiJson(request): ApiJson<GrantGlobalRole>,
) -> Result<Json<UserRoles>, ApiError> {
    user.require_admin()?;
    detached(async move {
        admin::set_global_role(state.accounts.as_ref(), &username, Some(request.role))
            .await
            .map_err(ApiError::from)
    })
    .await
    .map(Json)
}

#[utoipa::path(delete, path = "/api/v1/users/{username}/global-role", tag = "admin",
    params(("username" = String, Path, description = "Login name")),
    responses((status = 200, description = "Their roles now; with none left, every session ended", body = UserRoles),
              (status = 403, body = ErrorBody), (status = 404, body = ErrorBody)))]
/// Revokes a person's global role; one left with no role is logged out everywhere.
pub(super) async fn revoke_global_role(
    State(state): State<AppState>,
    user: User,
    ApiPath(username): ApiPath<String>,
) -> Result<Json<UserRoles>, ApiError> {
    user.require_admin()?;
    detached(async move {
        admin::set_global_role(state.accounts.as_ref(), &username, None)
            .await
            .map_err(ApiError::from)
    })
    .await
    .map(Json)
}

#[utoipa::path(post, path = "/api/v1/microscopes/{name}/move", tag = "admin",
    params(("name" = String, Path, description = "Microscope name")),
    request_body = MoveMicroscope,
    responses((status = 200, body = Moved), (status = 403, body = ErrorBody),
              (status = 404, body = ErrorBody)))]
/// Moves a microscope to another clinic; a scan it is running finishes under its own clinic.
pub(super) async fn move_microscope(
    State(state): State<AppState>,
    user: User,
    ApiPath(name): ApiPath<String>,
    ApiJson(request): ApiJson<MoveMicroscope>,
) -> Result<Json<Moved>, ApiError> {
    user.require_admin()?;
    detached(async move {
        let (clinic_id, _) = admin::clinic(state.accounts.as_ref(), Some(&request.clinic)).await?;
        Ok::<_, ApiError>(state.queue.move_microscope(&name, clinic_id).await?)
    })
    .await
    .map(Json)
}
