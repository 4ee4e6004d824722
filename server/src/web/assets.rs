//! The stylesheet, script, icon and viewer, compiled into the binary so a deployment is one file.

use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::http::ApiPath;

const CSS: &str = include_str!("../../assets/app.css");
const JS: &str = include_str!("../../assets/app.js");
/// The tab icon: a red cell on the header's navy.
const FAVICON: &str = include_str!("../../assets/favicon.svg");
/// OpenSeadragon as npm ships it (`assets/vendor/README.md`): the whole-slide viewer.
const OPENSEADRAGON: &str = include_str!("../../assets/vendor/openseadragon-6.1.1.min.js");

/// `GET /static/{file}`.
pub async fn get(ApiPath(file): ApiPath<String>) -> Response {
    let (body, kind) = match file.as_str() {
        "app.css" => (CSS, "text/css; charset=utf-8"),
        "app.js" => (JS, "text/javascript; charset=utf-8"),
        "favicon.svg" => (FAVICON, "image/svg+xml"),
        "openseadragon.min.js" => (OPENSEADRAGON, "text/javascript; charset=utf-8"),
        _ => return (StatusCode::NOT_FOUND, "no such file\n").into_response(),
    };
    (
        [
            (header::CONTENT_TYPE, kind),
            // Short: a new server version's assets arrive within minutes without a cache key.
            (header::CACHE_CONTROL, "public, max-age=300"),
        ],
        body,
    )
        .into_response()
}
