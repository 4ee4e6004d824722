//! `/jobs/{id}/recording.rrd` and `/fleet/recording.rrd`: Rerun recordings as downloads.

use axum::Router;
use axum::extract::State;
use axum::response::Response;
use axum::routing::get;
use bloodscan_protocol::api::ErrorBody;

use crate::auth::User;
use crate::http::respond::rrd_download;
use crate::http::{ApiError, ApiPath};
use crate::state::AppState;

/// The recording routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs/{job_id}/recording.rrd", get(job_recording))
        .route("/fleet/recording.rrd", get(fleet_recording))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/recording.rrd", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The scan as a Rerun recording (made on demand, cached)", content_type = "application/vnd.rerun.rrd", body = Vec<u8>),
              (status = 404, body = ErrorBody),
              (status = 503, description = "Busy making derived files for others; `Retry-After` says when to come back", body = ErrorBody)))]
/// A scan's Rerun recording: mosaic, stack images, curves against z, moves and decisions.
pub(super) async fn job_recording(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let file = state.review.scan_recording(&user.access(), &job_id).await?;
    rrd_download(file.file, &format!("bloodscan-{job_id}.rrd")).await
}

#[utoipa::path(get, path = "/api/v1/fleet/recording.rrd", tag = "coordinator",
    responses((status = 200, description = "Focus quality per microscope over time as a Rerun recording", content_type = "application/vnd.rerun.rrd", body = Vec<u8>)))]
/// The fleet's focus quality over time as a Rerun recording.
pub(super) async fn fleet_recording(
    State(state): State<AppState>,
    user: User,
) -> Result<Response, ApiError> {
    let file = state
        .review
        .fleet_recording(user.access().figures())
        .await?;
    rrd_download(file.file, "bloodscan-fleet.rrd").await
}
