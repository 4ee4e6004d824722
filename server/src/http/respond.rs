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
pub async fn rrd_download(file: tokio::fs::File, name: &str) -> Result<Response, ApiError> {
    // Streamed from the open file, a chunk at a time: a download costs no more memory than
    // its buffer, however large the recording (the file stays readable even if a newer
    // version replaces its name meanwhile).
    let length = file
        .metadata()
        .await
        .map_err(|e| ApiError::Internal(format!("reading {name}: {e}")))?
        .len();
    let body = axum::body::Body::from_stream(tokio_util::io::ReaderStream::with_capacity(
        file,
        256 * 1024,
    ));
    Ok((
        [
            (header::CONTENT_TYPE, "application/vnd.rerun.rrd".to_owned()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
            (header::CONTENT_LENGTH, length.to_string()),
        ],
        body,
    )
        .into_response())
}
