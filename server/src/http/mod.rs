//! What the API and the pages share about HTTP: extractors whose rejections are JSON errors,
//! the error type and its statuses, and the responses for images and downloads.

pub mod error;
pub mod extract;
pub mod respond;

pub use error::ApiError;
pub use extract::{ApiJson, ApiPath, ApiQuery, ClientAddr, TrustedProxies, detached, run_detached};
