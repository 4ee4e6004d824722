//! Responses for stored bytes: content-addressed JPEGs and `.rrd` downloads.

use axum::http::header;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;

/// A content-addressed JPEG: the bytes behind a name never change, so browsers keep it.
pub fn jpeg(bytes: Vec<u8>) -> Response {
    (
        [
            (header::CONTENT_TYPE, "image/jpeg"),
            (
                header::CACHE_CONTROL,
                "private, max-age=31536000, immutable",
            ),
        ],
        bytes,
    )
        .into_response()
}

/// A Rerun recording file as a download named `name`.
pub async fn rrd_download(path: std::path::PathBuf, name: &str) -> Result<Response, ApiError> {
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|e| ApiError::Internal(format!("reading {}: {e}", path.display())))?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/vnd.rerun.rrd".to_owned()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
        ],
        bytes,
    )
        .into_response())
}
