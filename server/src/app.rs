//! The application: the one router that merges the API's, the pages' and the operational
//! routes under the shared layers.

use std::time::Instant;

use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};

use crate::http::{ApiError, TrustedProxies};
use crate::metrics::RouteLabels;
use crate::state::AppState;
use crate::{api, web};

/// The whole application: the API and its operational routes, the pages, and one fallback.
pub fn router(state: AppState) -> Router {
    Router::new()
        .merge(api::router())
        .merge(web::router())
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(api::JSON_LIMIT_BYTES))
        .layer(middleware::from_fn_with_state(state.clone(), track))
        .layer(axum::Extension(TrustedProxies(
            state.config.trusted_proxies.clone().into(),
        )))
        .with_state(state)
}

/// Times every request by route pattern.
async fn track(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let method = method_label(request.method());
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

/// A method as a metrics label, from a closed set: an invented method is `other`, so a client
/// cannot grow `/metrics` by sending new ones.
fn method_label(method: &axum::http::Method) -> &'static str {
    use axum::http::Method;
    match *method {
        Method::GET => "GET",
        Method::HEAD => "HEAD",
        Method::POST => "POST",
        Method::PUT => "PUT",
        Method::PATCH => "PATCH",
        Method::DELETE => "DELETE",
        Method::OPTIONS => "OPTIONS",
        _ => "other",
    }
}

/// JSON for API paths, a page for everything else.
async fn not_found(uri: axum::http::Uri) -> Response {
    // Any /api/ path, whatever its version: a client of the API wants JSON back.
    if uri.path() == "/api" || uri.path().starts_with("/api/") {
        ApiError::NotFound("no such API route".into()).into_response()
    } else {
        web::not_found_page()
    }
}
