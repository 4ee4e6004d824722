//! The web interface for clinic coordinators and reviewers: server-rendered HTML (maud escapes
//! every value) over the same queue and storage as the API, cookie sessions, a CSRF token in
//! every form, and a little JavaScript for live progress.
//!
//! Pages: `/login`, `/jobs` (the queue), `/jobs/new` (submit), `/jobs/{id}` (review: mosaic,
//! histogram, per-site table), `/jobs/{id}/sites/{k}` (one stack's curves and images),
//! `/jobs/{id}/slide` (the stitched slide), `/fleet` (every microscope, attention first) and
//! `/fleet/{name}` (one microscope's focus quality).

mod assets;
mod fleet;
mod jobs;
mod layout;
mod login;
pub mod plot;
mod review;
mod reviewing;
mod thumbs;

use axum::Router;
use axum::extract::FromRequestParts;
use axum::http::StatusCode;
use axum::http::request::Parts;
use axum::response::{IntoResponse, Redirect, Response};
use axum::routing::{get, post};

use crate::auth::{ClinicRole, User, session_cookie, user_for_token};
use crate::hash::sha256_hex;
use crate::http::ApiError;
use crate::state::AppState;

/// The page routes, merged beside the API.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/", get(|| async { Redirect::to("/jobs") }))
        .route("/login", get(login::form).post(login::submit))
        .route("/logout", post(login::logout))
        .route("/jobs", get(jobs::list))
        .route("/jobs/new", get(jobs::new_form).post(jobs::submit))
        .route("/jobs/{job_id}", get(review::job))
        .route("/jobs/{job_id}/cancel", post(jobs::cancel))
        .route("/jobs/{job_id}/review", post(reviewing::set_review))
        .route("/jobs/{job_id}/rescan", post(reviewing::rescan))
        .route(
            "/jobs/{job_id}/sites/{site_index}/mark",
            post(reviewing::mark),
        )
        .route("/jobs/{job_id}/sites/{site_index}", get(review::site))
        .route("/jobs/{job_id}/slide", get(review::slide))
        .route(
            "/jobs/{job_id}/slide-preview.jpg",
            get(review::slide_preview),
        )
        .route("/fleet", get(fleet::show))
        .route("/fleet/{name}", get(fleet::microscope))
        .route("/thumbs/{sha256}", get(thumbs::get))
        .route("/static/{file}", get(assets::get))
        // Browsers ask for /favicon.ico whatever the page says; send them to the icon.
        .route(
            "/favicon.ico",
            get(|| async { Redirect::permanent("/static/favicon.svg") }),
        )
}

/// A logged-in person on a page, with the session token their forms' CSRF token derives from.
#[derive(Debug, Clone)]
pub struct WebUser {
    /// Who.
    pub user: User,
    token: String,
}

impl WebUser {
    /// The CSRF token for this session's forms: derived from the session token, so it needs no
    /// storage and dies with the session; a cross-site page can read neither.
    pub fn csrf(&self) -> String {
        csrf_for(&self.token)
    }

    /// Refuses a form whose CSRF token is not this session's.
    pub fn check_csrf(&self, given: &str) -> Result<(), WebError> {
        if given.is_empty() || given != self.csrf() {
            return Err(WebError(ApiError::Forbidden(
                "this form is out of date or came from another site; reload the page and try again"
                    .into(),
            )));
        }
        Ok(())
    }

    /// True when this person may submit scans (they coordinate a clinic, or are an admin).
    pub fn can_submit(&self) -> bool {
        self.user.require(ClinicRole::Coordinator).is_ok()
    }

    /// True when this person coordinates `clinic` (may cancel and rescan its scans).
    pub fn coordinates(&self, clinic: &str) -> bool {
        crate::jobs::access::role_in(self.user.global, &self.user.clinics, clinic)
            == Some(ClinicRole::Coordinator)
    }

    /// Refuses (403) unless the person holds at least `role` in some clinic.
    pub fn require(&self, role: ClinicRole) -> Result<(), WebError> {
        self.user.require(role).map_err(WebError)
    }

    /// The clinics whose scans this person reads, by name (an admin's: every clinic).
    pub async fn clinic_names(&self, state: &AppState) -> Result<Vec<String>, WebError> {
        if self.user.is_admin() {
            return Ok(state
                .queue
                .clinics()
                .await
                .map_err(ApiError::from)?
                .into_iter()
                .map(|(_, name)| name)
                .collect());
        }
        Ok(self.user.clinics.iter().map(|m| m.clinic.clone()).collect())
    }

    /// The clinics this person may submit scans in, by name (an admin's: every clinic).
    pub async fn coordinated_clinics(&self, state: &AppState) -> Result<Vec<String>, WebError> {
        if self.user.is_admin() {
            return self.clinic_names(state).await;
        }
        Ok(self
            .user
            .clinics
            .iter()
            .filter(|m| m.role == ClinicRole::Coordinator)
            .map(|m| m.clinic.clone())
            .collect())
    }
}

fn csrf_for(token: &str) -> String {
    sha256_hex(format!("bloodscan-csrf:{token}").as_bytes())
}

impl FromRequestParts<AppState> for WebUser {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Response> {
        let Some(token) = session_cookie(parts) else {
            return Err(to_login(parts));
        };
        match user_for_token(state, &token).await {
            Ok(user) => Ok(WebUser { user, token }),
            Err(ApiError::Unauthorized(_)) => Err(to_login(parts)),
            Err(e) => Err(WebError(e).into_response()),
        }
    }
}

/// Sends someone without a session to the login page, coming back here afterwards.
fn to_login(parts: &Parts) -> Response {
    let next = if parts.method == axum::http::Method::GET {
        parts
            .uri
            .path_and_query()
            .map_or("/jobs", |p| p.as_str())
            .to_owned()
    } else {
        "/jobs".to_owned()
    };
    let query = serde_urlencoded::to_string([("next", next.as_str())]).unwrap_or_default();
    Redirect::to(&format!("/login?{query}")).into_response()
}

/// Only local paths of printable ASCII may be a login's destination (no `//host`,
/// `https://…`, spaces or other characters a `Location` header cannot carry); anything else
/// goes to `/`.
fn safe_next(next: &str) -> &str {
    let ok = next.starts_with('/')
        && !next.starts_with("//")
        && !next.starts_with("/\\")
        && next.bytes().all(|b| b.is_ascii_graphic());
    if ok { next } else { "/" }
}

/// A failure shown as a page with the API error's status.
#[derive(Debug)]
pub struct WebError(pub ApiError);

impl From<ApiError> for WebError {
    fn from(e: ApiError) -> Self {
        WebError(e)
    }
}

impl From<crate::admin::AdminError> for WebError {
    fn from(e: crate::admin::AdminError) -> Self {
        WebError(e.into())
    }
}

impl From<crate::review::ReviewError> for WebError {
    fn from(e: crate::review::ReviewError) -> Self {
        WebError(e.into())
    }
}

impl From<crate::jobs::JobError> for WebError {
    fn from(e: crate::jobs::JobError) -> Self {
        WebError(e.into())
    }
}

impl IntoResponse for WebError {
    fn into_response(self) -> Response {
        let (status, _) = self.0.status_code();
        let message = match &self.0 {
            ApiError::Internal(detail) => {
                tracing::error!(%detail, "internal error on a page");
                "Something went wrong on the server; its log has the details.".to_owned()
            }
            other => other.to_string(),
        };
        let title = status.canonical_reason().unwrap_or("Error");
        ErrorPage {
            status,
            title: title.to_owned(),
            message,
        }
        .into_response()
    }
}

/// An error page as rendered for nobody, and what [`error_pages_know_the_user`] needs to render
/// it again for the person who asked.
#[derive(Debug, Clone)]
struct ErrorPage {
    status: StatusCode,
    title: String,
    message: String,
}

impl IntoResponse for ErrorPage {
    fn into_response(self) -> Response {
        let page = layout::error_page(self.status, &self.title, &self.message, None);
        let mut response = (self.status, page).into_response();
        response.extensions_mut().insert(self);
        response
    }
}

/// The page for a path no route knows.
pub fn not_found_page() -> Response {
    ErrorPage {
        status: StatusCode::NOT_FOUND,
        title: "Not found".into(),
        message: "There is no page at this address.".into(),
    }
    .into_response()
}

/// Error pages keep the navigation of the person who asked: a page's error is rendered again
/// for the session its request carried (a request with none keeps the page with "Log in").
pub async fn error_pages_know_the_user(
    axum::extract::State(state): axum::extract::State<AppState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let (parts, body) = request.into_parts();
    let token = session_cookie(&parts);
    let request = axum::extract::Request::from_parts(parts, body);
    let response = next.run(request).await;
    let (Some(page), Some(token)) = (response.extensions().get::<ErrorPage>(), token) else {
        return response;
    };
    let Ok(user) = user_for_token(&state, &token).await else {
        return response;
    };
    let user = WebUser { user, token };
    let mut again = (
        page.status,
        layout::error_page(page.status, &page.title, &page.message, Some(&user)),
    )
        .into_response();
    // The headers the handler set (`Retry-After`, say) stay.
    for (name, value) in response.headers() {
        if name != axum::http::header::CONTENT_LENGTH {
            again.headers_mut().insert(name.clone(), value.clone());
        }
    }
    again
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_same_site_paths_are_destinations() {
        assert_eq!(safe_next("/jobs/abc?x=1"), "/jobs/abc?x=1");
        for bad in [
            "//evil.example/",
            "https://evil.example/",
            "/\\evil",
            "jobs",
            "",
            "/\u{3000}",
            "/jobs x",
            "/caf\u{e9}",
        ] {
            assert_eq!(safe_next(bad), "/", "{bad}");
        }
    }

    #[test]
    fn csrf_tokens_differ_per_session() {
        assert_ne!(csrf_for("bsu_a"), csrf_for("bsu_b"));
        assert_eq!(csrf_for("bsu_a"), csrf_for("bsu_a"));
    }
}
