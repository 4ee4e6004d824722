//! The application: the one router that merges the API's, the pages' and the operational
//! routes under the shared layers.

use std::time::Instant;

use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::HeaderValue;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use tower_http::set_header::SetResponseHeaderLayer;

use crate::http::{ApiError, TrustedProxies};
use crate::metrics::RouteLabels;
use crate::state::AppState;
use crate::{api, web};

/// The whole application: the API and its operational routes, the pages, and one fallback.
pub fn router(state: AppState) -> Router {
    let router = Router::new()
        .merge(api::router())
        .merge(web::router())
        .fallback(not_found)
        .layer(middleware::from_fn_with_state(
            state.clone(),
            web::error_pages_know_the_user,
        ))
        .layer(DefaultBodyLimit::max(api::JSON_LIMIT_BYTES))
        .layer(middleware::from_fn(close_after_refused_body));
    with_security_headers(router)
        .layer(middleware::from_fn_with_state(state.clone(), track))
        .layer(axum::Extension(TrustedProxies(
            state.config.trusted_proxies.clone().into(),
        )))
        .with_state(state)
}

/// What a browser may do with the pages: scripts and styles from this site only (inline style
/// attributes, which the charts use, allowed), no framing, no MIME sniffing, no referrer sent
/// elsewhere. Set unless a handler set its own.
fn with_security_headers<S: Clone + Send + Sync + 'static>(router: Router<S>) -> Router<S> {
    use axum::http::header;
    let set =
        |name, value| SetResponseHeaderLayer::if_not_present(name, HeaderValue::from_static(value));
    router
        .layer(set(
            header::CONTENT_SECURITY_POLICY,
            CONTENT_SECURITY_POLICY,
        ))
        .layer(set(header::X_FRAME_OPTIONS, "DENY"))
        .layer(set(header::X_CONTENT_TYPE_OPTIONS, "nosniff"))
        .layer(set(header::REFERRER_POLICY, "same-origin"))
}

/// The pages' policy: everything from this origin, images also as `data:` (thumbnails inline in
/// charts), nothing framed, forms posted here only.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' data:; \
     style-src 'self' 'unsafe-inline'; script-src 'self'; object-src 'none'; base-uri 'none'; \
     form-action 'self'; frame-ancestors 'none'";

/// A refusal of a request whose body may be unread (401 before an upload, 413, 400) says
/// `Connection: close`: the server will not read the rest, so the client must not reuse the
/// connection and learns why it ends instead of seeing it dropped.
async fn close_after_refused_body(request: Request, next: Next) -> Response {
    use axum::http::header;
    let has_body = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .is_some_and(|v| v.as_bytes() != b"0")
        || request.headers().contains_key(header::TRANSFER_ENCODING);
    let mut response = next.run(request).await;
    if has_body && response.status().is_client_error() {
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
    }
    response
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
