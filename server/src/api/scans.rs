//! `/jobs/{id}/scan.zip`: a scan's kept stills as the folder OpenFlexure writes, zipped.

use axum::Router;
use axum::body::Body;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use bloodscan_protocol::api::ErrorBody;

use crate::auth::User;
use crate::http::{ApiError, ApiPath};
use crate::state::AppState;

/// The scan download route.
pub fn router() -> Router<AppState> {
    Router::new().route("/jobs/{job_id}/scan.zip", get(scan_zip))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/scan.zip", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, description = "Every kept still as `x_y_z.jpeg` with OpenFlexure's metadata, and `scan.json`, in one folder: what `openflexure-stitch` reads once unzipped", content_type = "application/zip", body = Vec<u8>),
              (status = 404, body = ErrorBody)))]
/// A scan's stored stills and diagnostics as a zip, streamed as it is written.
pub(super) async fn scan_zip(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let (name, zip) = state.review.archive(&user.access(), &job_id).await?;
    let body = Body::from_stream(zip);
    Ok((
        [
            (header::CONTENT_TYPE, "application/zip".to_owned()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
        ],
        body,
    )
        .into_response())
}
