//! Extractors whose rejections are [`ApiError`]s, and detaching a writing handler from its
//! client.

use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{ConnectInfo, FromRequest, FromRequestParts};
use axum::http::request::Parts;

use super::error::ApiError;

/// A JSON body whose rejections are JSON errors. A number with no fractional part is an
/// integer, as JSON Schema (and so the API document) counts it: `3.0` fills a `u32`.
#[derive(Debug)]
pub struct ApiJson<T>(pub T);

impl<T, S> FromRequest<S> for ApiJson<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(request: axum::extract::Request, state: &S) -> Result<Self, ApiError> {
        let axum::Json(mut value) =
            axum::Json::<serde_json::Value>::from_request(request, state).await?;
        integral_floats_as_integers(&mut value);
        serde_path_to_error::deserialize(value)
            .map(ApiJson)
            .map_err(|e| {
                let path = e.path().to_string();
                let why = e.into_inner().to_string();
                // serde's path is the field, when the fault lies below the top level.
                ApiError::Invalid(if path == "." {
                    crate::validate::Invalid::new("body", why)
                } else {
                    crate::validate::Invalid::new(&path, why)
                })
            })
    }
}

/// Rewrites every float with no fractional part that fits an `i64` or `u64` as that integer.
fn integral_floats_as_integers(value: &mut serde_json::Value) {
    match value {
        serde_json::Value::Number(n) if n.is_f64() => {
            if let Some(f) = n.as_f64()
                && f.fract() == 0.0
            {
                // The casts saturate, so a float beyond either range is left as it is.
                if f >= 0.0 && f <= u64::MAX as f64 && (f as u64) as f64 == f {
                    *value = serde_json::Value::from(f as u64);
                } else if f < 0.0 && f >= i64::MIN as f64 && (f as i64) as f64 == f {
                    *value = serde_json::Value::from(f as i64);
                }
            }
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(integral_floats_as_integers),
        serde_json::Value::Object(fields) => {
            fields.values_mut().for_each(integral_floats_as_integers);
        }
        _ => {}
    }
}

#[cfg(test)]
mod integral_tests {
    use super::integral_floats_as_integers;

    #[test]
    fn whole_floats_become_integers_and_others_stay() {
        let mut v = serde_json::json!({"a": 4955.0, "b": [1.5, -3.0, 0.0], "c": 1e300, "d": "7.0"});
        integral_floats_as_integers(&mut v);
        assert_eq!(
            v,
            serde_json::json!({"a": 4955, "b": [1.5, -3, 0], "c": 1e300, "d": "7.0"})
        );
    }
}

/// A path whose rejections are JSON errors.
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct ApiPath<T>(pub T);

/// A query string whose rejections are JSON errors.
#[derive(Debug, FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct ApiQuery<T>(pub T);

/// The proxies whose `X-Forwarded-For` is believed (a request extension the app adds).
#[derive(Debug, Clone, Default)]
pub struct TrustedProxies(pub Arc<[IpAddr]>);

/// The client's address: the peer's, or, when the peer is a trusted proxy, the nearest address
/// in `X-Forwarded-For` that is not one; `None` without connection info.
#[derive(Debug, Clone)]
pub struct ClientAddr(pub Option<String>);

impl<S: Send + Sync> FromRequestParts<S> for ClientAddr {
    type Rejection = std::convert::Infallible;

    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        let Some(ConnectInfo(peer)) = parts.extensions.get::<ConnectInfo<SocketAddr>>() else {
            return Ok(ClientAddr(None));
        };
        let trusted = parts
            .extensions
            .get::<TrustedProxies>()
            .map(|t| t.0.clone())
            .unwrap_or_default();
        let forwarded: Vec<&str> = parts
            .headers
            .get_all("x-forwarded-for")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .collect();
        Ok(ClientAddr(Some(
            client_ip(peer.ip(), &forwarded, &trusted).to_string(),
        )))
    }
}

/// The client behind `peer`: `peer` itself unless it is trusted; then the rightmost address of
/// `forwarded` (each proxy appends the one it saw) that is not a trusted proxy. An entry that is
/// no address stops the walk there, at the last address a trusted proxy vouched for.
pub fn client_ip(peer: IpAddr, forwarded: &[&str], trusted: &[IpAddr]) -> IpAddr {
    let mut client = peer;
    if !trusted.contains(&peer) {
        return client;
    }
    for entry in forwarded.iter().rev().flat_map(|h| h.rsplit(',')) {
        match entry.trim().parse::<IpAddr>() {
            Ok(ip) => {
                client = ip;
                if !trusted.contains(&ip) {
                    break;
                }
            }
            Err(_) => break,
        }
    }
    client
}

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        ApiError::BadRequest(r.body_text())
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::BadRequest(r.body_text())
    }
}

/// Runs a writing handler body on its own task: a client that hangs up cannot drop it halfway
/// through a transaction.
pub async fn detached<T, E, F>(work: F) -> Result<T, ApiError>
where
    T: Send + 'static,
    E: Into<ApiError> + Send + 'static,
    F: Future<Output = Result<T, E>> + Send + 'static,
{
    run_detached(work).await?.map_err(Into::into)
}

/// [`detached`] that hands back the body's own result, for callers that look into its error.
pub async fn run_detached<T, F>(work: F) -> Result<T, ApiError>
where
    T: Send + 'static,
    F: Future<Output = T> + Send + 'static,
{
    tokio::spawn(work)
        .await
        .map_err(|e| ApiError::Internal(format!("handler task: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ip(s: &str) -> IpAddr {
        s.parse().unwrap()
    }

    #[test]
    fn forwarded_for_is_believed_from_trusted_proxies_only() {
        let proxy = [ip("10.0.0.1")];
        // A client that sends the header itself is not believed.
        assert_eq!(
            client_ip(ip("203.0.113.7"), &["1.2.3.4"], &proxy),
            ip("203.0.113.7")
        );
        // Through the proxy: what the proxy appended, not what the client forged before it.
        assert_eq!(
            client_ip(ip("10.0.0.1"), &["1.2.3.4, 198.51.100.9"], &proxy),
            ip("198.51.100.9")
        );
        // Two trusted hops, headers split over lines.
        let two = [ip("10.0.0.1"), ip("10.0.0.2")];
        assert_eq!(
            client_ip(ip("10.0.0.1"), &["198.51.100.9", "10.0.0.2"], &two),
            ip("198.51.100.9")
        );
        // Garbage stops at the last vouched-for hop; no header leaves the proxy's own address.
        assert_eq!(
            client_ip(ip("10.0.0.1"), &["nonsense"], &proxy),
            ip("10.0.0.1")
        );
        assert_eq!(client_ip(ip("10.0.0.1"), &[], &proxy), ip("10.0.0.1"));
    }
}
