//! Serving connections: HTTP/1.1 through hyper with a header-read timeout (which also ends a
//! keep-alive connection left idle between requests), request bodies held to a minimum rate and
//! a total deadline, a cap on open connections in all and per client address, drained
//! gracefully on shutdown. `axum::serve` offers none of these, so the accept loop is ours and
//! the limits are hyper's and tokio's own.

use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::ConnectInfo;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::server::graceful::GracefulShutdown;
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tower::ServiceExt;

pub use crate::state::{BodyLimits, ConnectionLimits};

/// Why a request body was cut off.
#[derive(Debug, thiserror::Error)]
pub enum BodyTimeout {
    /// Bytes arrived slower than the minimum rate.
    #[error(
        "the request body arrived slower than {min_bytes_per_s} bytes/s ({received_bytes} bytes in {elapsed_s:.0} s)"
    )]
    TooSlow {
        /// The limit.
        min_bytes_per_s: f64,
        /// What had arrived.
        received_bytes: u64,
        /// Since the headers.
        elapsed_s: f64,
    },
    /// The whole body took longer than the deadline.
    #[error("the request body took longer than {deadline_s} s")]
    TooLong {
        /// The deadline.
        deadline_s: f64,
    },
}

/// A request body held to [`BodyLimits`]: it fails as soon as it falls behind the minimum rate
/// (a timer set to when the bytes so far stop being enough) or passes the deadline.
pub struct TimedBody<B> {
    inner: B,
    limits: BodyLimits,
    started: tokio::time::Instant,
    received_bytes: u64,
    behind: std::pin::Pin<Box<tokio::time::Sleep>>,
    deadline: std::pin::Pin<Box<tokio::time::Sleep>>,
}

impl<B> TimedBody<B> {
    /// `inner`, timed from now.
    pub fn new(inner: B, limits: BodyLimits) -> Self {
        let started = tokio::time::Instant::now();
        Self {
            inner,
            limits,
            started,
            received_bytes: 0,
            behind: Box::pin(tokio::time::sleep_until(started + limits.grace)),
            deadline: Box::pin(tokio::time::sleep_until(started + limits.deadline)),
        }
    }

    /// When the bytes received so far stop meeting the minimum rate.
    fn due(&self) -> tokio::time::Instant {
        let covered_s = self.received_bytes as f64 / self.limits.min_bytes_per_s.max(1.0);
        self.started + self.limits.grace + Duration::from_secs_f64(covered_s.min(1e9))
    }
}

impl<B> http_body::Body for TimedBody<B>
where
    B: http_body::Body<Data = bytes::Bytes> + Unpin,
    B::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    type Data = bytes::Bytes;
    type Error = Box<dyn std::error::Error + Send + Sync>;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        use std::task::Poll;
        let this = &mut *self;
        match std::pin::Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    this.received_bytes += data.len() as u64;
                    let due = this.due();
                    this.behind.as_mut().reset(due);
                }
                return Poll::Ready(Some(Ok(frame)));
            }
            Poll::Ready(Some(Err(e))) => return Poll::Ready(Some(Err(e.into()))),
            Poll::Ready(None) => return Poll::Ready(None),
            Poll::Pending => {}
        }
        if this.deadline.as_mut().poll(cx).is_ready() {
            let deadline_s = this.limits.deadline.as_secs_f64();
            return Poll::Ready(Some(Err(Box::new(BodyTimeout::TooLong { deadline_s }))));
        }
        if this.behind.as_mut().poll(cx).is_ready() {
            return Poll::Ready(Some(Err(Box::new(BodyTimeout::TooSlow {
                min_bytes_per_s: this.limits.min_bytes_per_s,
                received_bytes: this.received_bytes,
                elapsed_s: this.started.elapsed().as_secs_f64(),
            }))));
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Open connections per client address, counted as they open and close.
#[derive(Debug, Default, Clone)]
struct PerAddress(Arc<std::sync::Mutex<std::collections::HashMap<IpAddr, usize>>>);

/// One counted connection; uncounted when dropped.
struct Counted {
    table: PerAddress,
    ip: IpAddr,
}

impl PerAddress {
    /// Counts a connection from `ip` unless it already holds `cap`.
    fn admit(&self, ip: IpAddr, cap: usize) -> Option<Counted> {
        let mut table = self
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let open = table.entry(ip).or_insert(0);
        if *open >= cap {
            return None;
        }
        *open += 1;
        Some(Counted {
            table: self.clone(),
            ip,
        })
    }
}

impl Drop for Counted {
    fn drop(&mut self) {
        let mut table = self
            .table
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(open) = table.get_mut(&self.ip) {
            *open -= 1;
            if *open == 0 {
                table.remove(&self.ip);
            }
        }
    }
}

/// Descriptors kept back from the connection cap for the database, blobs and recordings.
const RESERVED_DESCRIPTORS: u64 = 256;

/// Raises the soft limit on open descriptors to the hard one and returns the connection cap
/// that fits under it: a cap above the descriptors would let idle sockets starve the database.
pub fn fit_to_descriptors(max_connections: usize) -> usize {
    #[cfg(unix)]
    {
        use rustix::process::{Resource, Rlimit, getrlimit, setrlimit};
        let limit = getrlimit(Resource::Nofile);
        let mut soft = limit.current;
        if let (Some(current), Some(maximum)) = (limit.current, limit.maximum)
            && maximum > current
        {
            let raised = Rlimit {
                current: Some(maximum),
                maximum: Some(maximum),
            };
            if setrlimit(Resource::Nofile, raised).is_ok() {
                soft = Some(maximum);
            }
        }
        if let Some(soft) = soft {
            let room = usize::try_from(soft.saturating_sub(RESERVED_DESCRIPTORS).max(16))
                .unwrap_or(usize::MAX);
            return max_connections.min(room);
        }
    }
    max_connections
}

/// Serves `app` on `listener` until `shutdown` resolves, then drains (bounded).
pub async fn serve(
    listener: TcpListener,
    app: Router,
    limits: ConnectionLimits,
    shutdown: impl Future<Output = ()> + Send,
) {
    let permits = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let per_address = PerAddress::default();
    let graceful = GracefulShutdown::new();
    let mut http = hyper::server::conn::http1::Builder::new();
    http.timer(TokioTimer::new())
        .header_read_timeout(limits.header_read_timeout);
    tokio::pin!(shutdown);
    loop {
        let permit = tokio::select! {
            permit = permits.clone().acquire_owned() => match permit {
                Ok(permit) => permit,
                Err(_) => break,
            },
            () = &mut shutdown => break,
        };
        let (stream, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(e) => {
                    // Out of descriptors or a reset before accept: wait, never spin.
                    tracing::warn!(error = %e, "accepting a connection");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let counted = if limits.unlimited_addresses.contains(&peer.ip()) {
            None
        } else {
            match per_address.admit(peer.ip(), limits.max_per_address.max(1)) {
                Some(counted) => Some(counted),
                None => {
                    // Closed at once: one address cannot hold the server's connections.
                    tracing::debug!(%peer, "refused a connection past the per-address cap");
                    drop(stream);
                    continue;
                }
            }
        };
        let _ = stream.set_nodelay(true);
        let router = app.clone();
        let body_limits = limits.body;
        let service = hyper::service::service_fn(move |request: hyper::Request<Incoming>| {
            let mut request =
                request.map(|body| axum::body::Body::new(TimedBody::new(body, body_limits)));
            // Handlers read the peer (the login limit counts by address).
            request
                .extensions_mut()
                .insert(ConnectInfo::<SocketAddr>(peer));
            router.clone().oneshot(request)
        });
        let connection = graceful.watch(http.serve_connection(TokioIo::new(stream), service));
        tokio::spawn(async move {
            if let Err(e) = connection.await {
                tracing::debug!(error = %e, %peer, "connection ended");
            }
            drop(permit);
            drop(counted);
        });
    }
    drop(listener);
    if tokio::time::timeout(limits.drain_timeout, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::warn!("requests still in flight at the drain timeout were cut off");
    }
}
