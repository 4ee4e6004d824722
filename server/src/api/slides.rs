//! `/jobs/{id}/slide.dzi`, `slide.json` and `slide_files/…`: a scan's whole-slide image as a
//! Deep Zoom pyramid (what OpenSeadragon and other Deep Zoom readers open), built on first
//! request.

use axum::Router;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use bloodscan_protocol::api::ErrorBody;

use crate::auth::User;
use crate::http::{ApiError, ApiPath};
use crate::state::AppState;

/// The slide routes.
pub fn router() -> Router<AppState> {
    Router::new()
        .route("/jobs/{job_id}/slide.dzi", get(slide_dzi))
        .route("/jobs/{job_id}/slide.json", get(slide_json))
        .route("/jobs/{job_id}/slide_files/{level}/{tile}", get(slide_tile))
        .route("/jobs/{job_id}/slide.ome.tiff", get(slide_ome_tiff))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/slide.ome.tiff", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The stitched slide as a tiled, pyramidal OME-TIFF (BigTIFF, Deflate, the physical pixel size in its OME-XML) for QuPath, OMERO, Bio-Formats or OpenSlide", content_type = "image/tiff", body = Vec<u8>),
              (status = 404, body = ErrorBody),
              (status = 409, description = "The scan has no focused still to stitch yet", body = ErrorBody),
              (status = 503, description = "Busy making derived files for others; `Retry-After` says when to come back", body = ErrorBody)))]
/// The whole-slide image as an OME-TIFF, made once from the stitched slide.
pub(super) async fn slide_ome_tiff(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let path = state.review.slide_ome_tiff(&user.access(), &job_id).await?;
    let file = tokio::fs::File::open(&path)
        .await
        .map_err(|e| ApiError::Internal(format!("opening {}: {e}", path.display())))?;
    let length = file
        .metadata()
        .await
        .map_err(|e| ApiError::Internal(format!("reading {}: {e}", path.display())))?
        .len();
    let body = axum::body::Body::from_stream(tokio_util::io::ReaderStream::new(file));
    Ok((
        [
            (header::CONTENT_TYPE, "image/tiff".to_owned()),
            (header::CONTENT_LENGTH, length.to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{job_id}.ome.tiff\""),
            ),
        ],
        body,
    )
        .into_response())
}

async fn read(path: std::path::PathBuf) -> Result<Vec<u8>, ApiError> {
    tokio::fs::read(&path)
        .await
        .map_err(|e| ApiError::Internal(format!("reading {}: {e}", path.display())))
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/slide.dzi", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The Deep Zoom descriptor of the scan's stitched image (tiles under slide_files/)", content_type = "application/xml", body = String),
              (status = 404, body = ErrorBody),
              (status = 409, description = "The scan has no focused still to stitch yet", body = ErrorBody),
              (status = 503, description = "Busy making derived files for others; `Retry-After` says when to come back", body = ErrorBody)))]
/// The whole-slide image's Deep Zoom descriptor; stitches the scan first if needed.
pub(super) async fn slide_dzi(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let built = state.review.slide(&user.access(), &job_id).await?;
    let xml = read(built.dir.join("slide.dzi")).await?;
    Ok(([(header::CONTENT_TYPE, "application/xml")], xml).into_response())
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/slide.json", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id")),
    responses((status = 200, description = "Where each field went in the stitched image and how its focus went", content_type = "application/json", body = Object),
              (status = 404, body = ErrorBody),
              (status = 409, description = "The scan has no focused still to stitch yet", body = ErrorBody),
              (status = 503, description = "Busy making derived files for others; `Retry-After` says when to come back", body = ErrorBody)))]
/// Every field's place in the whole-slide image and its focus outcome.
pub(super) async fn slide_json(
    State(state): State<AppState>,
    user: User,
    ApiPath(job_id): ApiPath<String>,
) -> Result<Response, ApiError> {
    let built = state.review.slide(&user.access(), &job_id).await?;
    let json = read(built.dir.join("slide.json")).await?;
    Ok(([(header::CONTENT_TYPE, "application/json")], json).into_response())
}

#[utoipa::path(get, path = "/api/v1/jobs/{job_id}/slide_files/{level}/{tile}", tag = "coordinator",
    params(("job_id" = String, Path, description = "Job id"),
           ("level" = u32, Path, description = "Deep Zoom level"),
           ("tile" = String, Path, description = "`{col}_{row}.jpg`")),
    responses((status = 200, description = "One tile", content_type = "image/jpeg", body = Vec<u8>),
              (status = 404, body = ErrorBody)))]
/// One tile of a whole-slide image already built (by a request for its `slide.dzi`).
pub(super) async fn slide_tile(
    State(state): State<AppState>,
    user: User,
    ApiPath((job_id, level, tile)): ApiPath<(String, String, String)>,
) -> Result<Response, ApiError> {
    let not_found =
        || ApiError::NotFound(format!("no tile {level}/{tile} of job {job_id}'s slide"));
    // Digits only, so a name can never leave the slide's directory.
    let valid = |s: &str| !s.is_empty() && s.len() <= 9 && s.bytes().all(|b| b.is_ascii_digit());
    let (col, row) = tile
        .strip_suffix(".jpg")
        .and_then(|t| t.split_once('_'))
        .ok_or_else(not_found)?;
    if !(valid(&level) && valid(col) && valid(row)) {
        return Err(not_found());
    }
    let Some(dir) = state.review.slide_dir(&user.access(), &job_id).await? else {
        return Err(not_found());
    };
    let path = dir
        .join("slide_files")
        .join(&level)
        .join(format!("{col}_{row}.jpg"));
    match tokio::fs::read(&path).await {
        Ok(bytes) => Ok(crate::http::respond::jpeg(bytes)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(not_found()),
        Err(e) => Err(ApiError::Internal(format!(
            "reading {}: {e}",
            path.display()
        ))),
    }
}
