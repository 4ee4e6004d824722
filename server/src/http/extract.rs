//! Extractors whose rejections are [`ApiError`]s, and detaching a writing handler from its
//! client.

use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{ConnectInfo, FromRequest, FromRequestParts};
use axum::http::request::Parts;

use super::error::ApiError;

/// A JSON body whose rejections are JSON errors.
#[derive(Debug, FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct ApiJson<T>(pub T);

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
