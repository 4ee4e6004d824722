//! `GET /thumbs/{sha256}`: a stored image's thumbnail for the mosaic and stack views.

use axum::extract::State;
use axum::response::Response;

use super::{WebError, WebUser};
use crate::http::{ApiError, ApiPath, respond};
use crate::state::AppState;

/// A stored image's thumbnail, made on first request and cached.
pub async fn get(
    State(state): State<AppState>,
    user: WebUser,
    ApiPath(sha256): ApiPath<String>,
) -> Result<Response, WebError> {
    if !state.queue.has_blob(&user.user.access(), &sha256).await? {
        return Err(ApiError::NotFound(format!("no image {sha256}")).into());
    }
    let thumb = state
        .review
        .thumbnail(&sha256)
        .await
        .map_err(ApiError::from)?;
    Ok(respond::jpeg(thumb))
}
