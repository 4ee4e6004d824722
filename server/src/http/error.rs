//! The one error type of the API: every failure becomes a status and a JSON
//! `{"error": CODE, "message": TEXT}` body (with `field` when one value is at fault); the
//! domain's refusals map here, one status each.

use axum::Json;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use bloodscan_protocol::api::ErrorBody;

use crate::jobs::JobError;
use crate::validate::Invalid;

/// A failed request, with the status it deserves.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// 400: the body or a parameter cannot be read.
    #[error("{0}")]
    BadRequest(String),
    /// 401: no credentials, or wrong ones.
    #[error("{0}")]
    Unauthorized(String),
    /// 403: authenticated, but not allowed.
    #[error("{0}")]
    Forbidden(String),
    /// 404: no such object (or not visible to the caller).
    #[error("{0}")]
    NotFound(String),
    /// 409: the request conflicts with the state, e.g. a stale attempt.
    #[error("{message}")]
    Conflict {
        /// Stable code, e.g. `stale_attempt`.
        code: &'static str,
        /// What conflicts.
        message: String,
    },
    /// 413: a body over its limit.
    #[error("{0}")]
    TooLarge(String),
    /// 422: well-formed but invalid, naming the field.
    #[error("{0}")]
    Invalid(Invalid),
    /// 429: too many attempts; try again after `retry_after_s`.
    #[error("{message}")]
    TooManyRequests {
        /// What was refused.
        message: String,
        /// Seconds until an attempt may succeed.
        retry_after_s: u64,
    },
    /// 503: the server is shutting down or overloaded, or its image store does not answer.
    #[error("{0}")]
    Unavailable(String),
    /// 507: the disk that would hold it is full.
    #[error("{0}")]
    InsufficientStorage(String),
    /// 500: our fault; details go to the log, not the client.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    /// The status and stable code.
    pub fn status_code(&self) -> (StatusCode, &'static str) {
        match self {
            ApiError::BadRequest(_) => (StatusCode::BAD_REQUEST, "bad_request"),
            ApiError::Unauthorized(_) => (StatusCode::UNAUTHORIZED, "unauthorized"),
            ApiError::Forbidden(_) => (StatusCode::FORBIDDEN, "forbidden"),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "not_found"),
            ApiError::Conflict { code, .. } => (StatusCode::CONFLICT, code),
            ApiError::TooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "too_large"),
            ApiError::Invalid(_) => (StatusCode::UNPROCESSABLE_ENTITY, "invalid"),
            ApiError::TooManyRequests { .. } => (StatusCode::TOO_MANY_REQUESTS, "rate_limited"),
            ApiError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "unavailable"),
            ApiError::InsufficientStorage(_) => {
                (StatusCode::INSUFFICIENT_STORAGE, "insufficient_storage")
            }
            ApiError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, code) = self.status_code();
        let message = match &self {
            ApiError::Internal(detail) => {
                tracing::error!(%detail, "internal error");
                "internal error; the server log has details".to_owned()
            }
            other => other.to_string(),
        };
        let field = match &self {
            ApiError::Invalid(invalid) => Some(invalid.field.clone()),
            _ => None,
        };
        let body = ErrorBody {
            error: code.to_owned(),
            message,
            field,
        };
        let mut response = (status, Json(body)).into_response();
        let retry_after_s = match self {
            ApiError::TooManyRequests { retry_after_s, .. } => Some(retry_after_s),
            // Every 503 is worth another try soon: the store, the budget or a restart.
            ApiError::Unavailable(_) => Some(UNAVAILABLE_RETRY_AFTER_S),
            _ => None,
        };
        if let Some(s) = retry_after_s {
            response.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from(s),
            );
        }
        response
    }
}

/// Seconds a 503 asks a client to wait before trying again.
pub const UNAVAILABLE_RETRY_AFTER_S: u64 = 5;

impl From<crate::admin::AdminError> for ApiError {
    fn from(e: crate::admin::AdminError) -> Self {
        use crate::admin::AdminError;
        match e {
            AdminError::Invalid(invalid) => ApiError::Invalid(invalid),
            AdminError::Exists(message) => ApiError::Conflict {
                code: "exists",
                message,
            },
            AdminError::NotFound(m) => ApiError::NotFound(m),
            AdminError::BadCode(m) => ApiError::Unauthorized(m),
            AdminError::Accounts(e) => e.into(),
            AdminError::Internal(m) => ApiError::Internal(m),
        }
    }
}

impl From<crate::ratelimit::LoginRefused> for ApiError {
    fn from(e: crate::ratelimit::LoginRefused) -> Self {
        use crate::ratelimit::LoginRefused;
        match e {
            LoginRefused::TooMany {
                message,
                retry_after_s,
            } => ApiError::TooManyRequests {
                message,
                retry_after_s,
            },
            LoginRefused::Busy(m) => ApiError::Unavailable(m),
            LoginRefused::Accounts(e) => e.into(),
        }
    }
}

impl From<crate::accounts::AccountError> for ApiError {
    fn from(e: crate::accounts::AccountError) -> Self {
        match e {
            crate::accounts::AccountError::Unavailable(detail) => store_unavailable(&detail),
            crate::accounts::AccountError::Failed(detail) => ApiError::Internal(detail),
        }
    }
}

/// 507 for a full disk, which the operator must free: its details in the log.
pub fn disk_full(detail: &str) -> ApiError {
    tracing::error!(%detail, "out of disk space");
    ApiError::InsufficientStorage(
        "the server is out of disk space; nothing was stored (free space, then try again)".into(),
    )
}

/// 503 for a database that does not answer: retryable, its details in the log only.
fn store_unavailable(detail: &str) -> ApiError {
    tracing::warn!(%detail, "the database is not answering");
    ApiError::Unavailable("the database is not answering; try again".into())
}

impl From<crate::review::derived::Busy> for ApiError {
    fn from(e: crate::review::derived::Busy) -> Self {
        ApiError::Unavailable(e.to_string())
    }
}

impl From<crate::review::ReviewError> for ApiError {
    fn from(e: crate::review::ReviewError) -> Self {
        use crate::review::ReviewError;
        match e {
            ReviewError::Jobs(e) => e.into(),
            ReviewError::Busy(busy) => busy.into(),
            ReviewError::NotReady(message) => ApiError::Conflict {
                code: "not_ready",
                message,
            },
            ReviewError::Internal(m) => ApiError::Internal(m),
        }
    }
}

impl From<Invalid> for ApiError {
    fn from(e: Invalid) -> Self {
        ApiError::Invalid(e)
    }
}

impl From<JobError> for ApiError {
    fn from(e: JobError) -> Self {
        match e {
            JobError::NotFound(m) => ApiError::NotFound(m),
            JobError::Invalid(invalid) => ApiError::Invalid(invalid),
            JobError::Forbidden(m) => ApiError::Forbidden(m),
            JobError::Conflict { kind, message } => ApiError::Conflict {
                code: kind.code(),
                message,
            },
            JobError::Unavailable(detail) => store_unavailable(&detail),
            JobError::StorageFull(detail) => disk_full(&detail),
            JobError::Store(m) => ApiError::Internal(m),
        }
    }
}

impl From<JsonRejection> for ApiError {
    fn from(rejection: JsonRejection) -> Self {
        match rejection {
            // Valid JSON of the wrong shape never arrives here: `ApiJson` reads any JSON value
            // and names the field at fault itself.
            JsonRejection::JsonSyntaxError(e) => ApiError::BadRequest(e.body_text()),
            JsonRejection::MissingJsonContentType(e) => ApiError::BadRequest(e.body_text()),
            JsonRejection::BytesRejection(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                ApiError::TooLarge(e.body_text())
            }
            other => ApiError::BadRequest(other.body_text()),
        }
    }
}
