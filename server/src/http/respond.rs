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
pub async fn rrd_download(mut file: tokio::fs::File, name: &str) -> Result<Response, ApiError> {
    use tokio::io::AsyncReadExt;
    let mut bytes = Vec::new();
    file.read_to_end(&mut bytes)
        .await
        .map_err(|e| ApiError::Internal(format!("reading {name}: {e}")))?;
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
