//! The agent's side of API v1 over HTTP, with errors sorted by what the agent should do next.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use bloodscan_protocol::api::{
    BlobReceipt, Capabilities, Complete, EnrolRequest, EnrolResponse, ErrorBody, Heartbeat,
    HeartbeatReply, Lease, StackReceipt, StackUpload,
};
use reqwest::StatusCode;
use serde::Serialize;
use serde::de::DeserializeOwned;

/// What went wrong talking to the server, by what to do about it.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The network or the server is down: retry later.
    #[error("server unreachable: {0}")]
    Unreachable(String),
    /// This attempt no longer holds the job (409): stop working on it.
    #[error("attempt fenced: {0}")]
    Fenced(String),
    /// The token is wrong or revoked (401/403): stop the agent.
    #[error("not allowed: {0}")]
    Unauthorized(String),
    /// The server refused the request as bad (other 4xx): retrying will not help.
    #[error("refused ({status}): {message}")]
    Refused {
        /// HTTP status.
        status: u16,
        /// The server's message.
        message: String,
    },
    /// 5xx: the server's fault; retry later.
    #[error("server error ({status}): {message}")]
    Server {
        /// HTTP status.
        status: u16,
        /// The server's message.
        message: String,
    },
}

/// An error with its causes, so a log line says why a request failed, not only that it did.
fn chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        text.push_str(": ");
        text.push_str(&cause.to_string());
        source = cause.source();
    }
    text
}

/// True when another replica may answer where this one did not: it could not be reached, or a
/// proxy in front of it says its upstream is gone (502, 504). A 503 is the shared store's
/// answer, which every replica would give.
fn fails_over(e: &LinkError) -> bool {
    matches!(
        e,
        LinkError::Unreachable(_)
            | LinkError::Server {
                status: 502 | 504,
                ..
            }
    )
}

impl LinkError {
    /// True when trying again later may succeed.
    pub fn is_retryable(&self) -> bool {
        matches!(self, LinkError::Unreachable(_) | LinkError::Server { .. })
    }
}

/// Which certificates the agent accepts for an `https://` server.
#[derive(Debug, Clone, Default)]
pub enum Trust {
    /// The system's roots, through the platform verifier.
    #[default]
    SystemRoots,
    /// Only these CAs: a clinic's own CA, pinned (a certificate from any other CA is refused,
    /// whoever signed it).
    Pinned(Vec<reqwest::Certificate>),
}

/// Why a CA file cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TrustError {
    /// It could not be read.
    #[error("reading the CA file {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// It holds no usable PEM certificate.
    #[error("the CA file {path} holds no PEM certificate{detail}")]
    NoCertificate {
        /// The file.
        path: String,
        /// The parser's complaint, if any.
        detail: String,
    },
}

impl Trust {
    /// Pins the PEM certificates in `path` (one CA or a bundle).
    pub fn pinned_from(path: &std::path::Path) -> Result<Trust, TrustError> {
        let shown = path.display().to_string();
        let pem = std::fs::read(path).map_err(|source| TrustError::Read {
            path: shown.clone(),
            source,
        })?;
        let certs =
            reqwest::Certificate::from_pem_bundle(&pem).map_err(|e| TrustError::NoCertificate {
                path: shown.clone(),
                detail: format!(": {}", chain(&e)),
            })?;
        if certs.is_empty() {
            return Err(TrustError::NoCertificate {
                path: shown,
                detail: String::new(),
            });
        }
        Ok(Trust::Pinned(certs))
    }
}

/// A connection to a server, or to the first that answers of several replicas serving one
/// fleet.
#[derive(Debug, Clone)]
pub struct Client {
    http: reqwest::Client,
    bases: Arc<[String]>,
    /// The replica that answered last; requests go there first.
    current: Arc<AtomicUsize>,
    token: Option<String>,
}

impl Client {
    /// A client for `base` (e.g. `https://bloodscan.clinic.lan`), with per-request timeouts so
    /// a dead link never hangs the agent; `https://` servers are verified against the system's
    /// roots.
    pub fn new(base: &str, token: Option<String>) -> Result<Client, LinkError> {
        Client::with_trust(&[base.to_owned()], token, &Trust::SystemRoots)
    }

    /// A client for the replicas `bases` (at least one), verifying an `https://` server's
    /// certificate as `trust` says. A request that cannot reach one replica goes to the next.
    pub fn with_trust(
        bases: &[String],
        token: Option<String>,
        trust: &Trust,
    ) -> Result<Client, LinkError> {
        if bases.is_empty() {
            return Err(LinkError::Unreachable("no server configured".into()));
        }
        let https = bases.iter().all(|b| b.starts_with("https://"));
        let mut builder = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .timeout(Duration::from_secs(120))
            .https_only(https);
        if let Trust::Pinned(certs) = trust {
            builder = builder.tls_certs_only(certs.iter().cloned());
        }
        let http = builder
            .build()
            .map_err(|e| LinkError::Unreachable(chain(&e)))?;
        Ok(Client {
            http,
            bases: bases
                .iter()
                .map(|b| b.trim_end_matches('/').to_owned())
                .collect(),
            current: Arc::new(AtomicUsize::new(0)),
            token,
        })
    }

    fn url(base: &str, path: &str) -> String {
        format!("{base}{}{path}", bloodscan_protocol::API_PREFIX)
    }

    /// The replica requests go to first.
    pub fn server(&self) -> &str {
        &self.bases[self.current.load(Ordering::Relaxed) % self.bases.len()]
    }

    fn authed(&self, request: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.token {
            Some(token) => request.bearer_auth(token),
            None => request,
        }
    }

    /// Sends the request `build` makes for a replica's base URL, to the replica that answered
    /// last and then, while none answers, to each of the others once.
    async fn send<T: DeserializeOwned>(
        &self,
        build: impl Fn(&str) -> reqwest::RequestBuilder,
    ) -> Result<Option<T>, LinkError> {
        let first = self.current.load(Ordering::Relaxed);
        let mut last = None;
        for i in 0..self.bases.len() {
            let index = (first + i) % self.bases.len();
            let base = &self.bases[index];
            match self.send_to(build(base)).await {
                Err(e) if fails_over(&e) && self.bases.len() > 1 => {
                    tracing::warn!(server = %base, error = %e, "server not answering; trying the next");
                    last = Some(e);
                }
                answered => {
                    if index != first {
                        tracing::info!(server = %base, "now talking to this server");
                        self.current.store(index, Ordering::Relaxed);
                    }
                    return answered;
                }
            }
        }
        Err(last.unwrap_or_else(|| LinkError::Unreachable("no server configured".into())))
    }

    async fn send_to<T: DeserializeOwned>(
        &self,
        request: reqwest::RequestBuilder,
    ) -> Result<Option<T>, LinkError> {
        let response = self
            .authed(request)
            .send()
            .await
            .map_err(|e| LinkError::Unreachable(chain(&e)))?;
        let status = response.status();
        if status == StatusCode::NO_CONTENT {
            return Ok(None);
        }
        let bytes = response
            .bytes()
            .await
            .map_err(|e| LinkError::Unreachable(e.to_string()))?;
        if status.is_success() {
            return serde_json::from_slice(&bytes)
                .map(Some)
                .map_err(|e| LinkError::Server {
                    status: status.as_u16(),
                    message: format!("unreadable reply: {e}"),
                });
        }
        let message = serde_json::from_slice::<ErrorBody>(&bytes)
            .map(|b| format!("{}: {}", b.error, b.message))
            .unwrap_or_else(|_| String::from_utf8_lossy(&bytes).into_owned());
        Err(match status.as_u16() {
            401 | 403 => LinkError::Unauthorized(message),
            409 => LinkError::Fenced(message),
            s @ 400..=499 => LinkError::Refused { status: s, message },
            s => LinkError::Server { status: s, message },
        })
    }

    async fn post<B: Serialize, T: DeserializeOwned>(
        &self,
        path: &str,
        body: &B,
    ) -> Result<Option<T>, LinkError> {
        self.send(|base| self.http.post(Self::url(base, path)).json(body))
            .await
    }

    fn required<T>(reply: Option<T>, what: &str) -> Result<T, LinkError> {
        reply.ok_or_else(|| LinkError::Server {
            status: 204,
            message: format!("empty reply to {what}"),
        })
    }

    /// Checks that the configured server is bloodscan's: its `/healthz` carries the identity
    /// header whatever its health. Refused (one line naming what answered) when something else
    /// answers; unreachable when nothing does (the caller retries those).
    pub async fn identify(&self) -> Result<String, LinkError> {
        let base = self.server().to_owned();
        let url = format!("{base}/healthz");
        let response = self
            .http
            .get(&url)
            .send()
            .await
            .map_err(|e| LinkError::Unreachable(chain(&e)))?;
        if let Some(version) = response
            .headers()
            .get(bloodscan_protocol::SERVER_HEADER)
            .and_then(|v| v.to_str().ok())
        {
            return Ok(version.to_owned());
        }
        let status = response.status();
        Err(LinkError::Refused {
            status: status.as_u16(),
            message: format!(
                "{base} is not a bloodscan server: its /healthz answered {status} without the \
                 `{}` header (is `server` the bloodscan server's address, and its root?)",
                bloodscan_protocol::SERVER_HEADER
            ),
        })
    }

    /// Trades the one-time code for a token.
    pub async fn enrol(&self, code: &str, objective: &str) -> Result<EnrolResponse, LinkError> {
        let request = EnrolRequest {
            code: code.to_owned(),
            agent_version: env!("CARGO_PKG_VERSION").to_owned(),
            capabilities: Capabilities {
                objective: objective.to_owned(),
            },
        };
        Self::required(self.post("/enrol", &request).await?, "enrol")
    }

    /// Long-polls for a job for up to `wait_s`.
    pub async fn claim(&self, wait_s: u32) -> Result<Option<Lease>, LinkError> {
        self.post("/claims", &serde_json::json!({ "wait_s": wait_s }))
            .await
    }

    /// Renews the lease.
    pub async fn heartbeat(
        &self,
        job_id: &str,
        beat: &Heartbeat,
    ) -> Result<HeartbeatReply, LinkError> {
        Self::required(
            self.post(&format!("/jobs/{job_id}/heartbeat"), beat)
                .await?,
            "heartbeat",
        )
    }

    /// Sends one image; the server verifies its SHA-256.
    pub async fn put_blob(
        &self,
        job_id: &str,
        attempt: u32,
        sha256: &str,
        bytes: Vec<u8>,
    ) -> Result<BlobReceipt, LinkError> {
        let path = format!("/jobs/{job_id}/blobs/{sha256}?attempt={attempt}");
        // Shared, so a retry on another replica does not copy the image.
        let bytes = bytes::Bytes::from(bytes);
        let reply = self
            .send(|base| {
                self.http
                    .put(Self::url(base, &path))
                    .header(reqwest::header::CONTENT_TYPE, "image/jpeg")
                    .body(bytes.clone())
            })
            .await?;
        Self::required(reply, "blob upload")
    }

    /// Sends a stack whose blobs are all uploaded.
    pub async fn post_stack(
        &self,
        job_id: &str,
        upload: &StackUpload,
    ) -> Result<StackReceipt, LinkError> {
        let receipt: StackReceipt = Self::required(
            self.post(&format!("/jobs/{job_id}/stacks"), upload).await?,
            "stack upload",
        )?;
        // One line per acknowledgement: a site acknowledged as new twice is a server that
        // stored it twice (the end-to-end tests count these).
        tracing::info!(
            job_id,
            site_index = upload.site_index,
            stack_id = receipt.stack_id,
            duplicate = receipt.duplicate,
            "stack acknowledged"
        );
        Ok(receipt)
    }

    /// Ends the attempt.
    pub async fn complete(&self, job_id: &str, complete: &Complete) -> Result<(), LinkError> {
        let _: Option<serde_json::Value> = self
            .post(&format!("/jobs/{job_id}/complete"), complete)
            .await?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// A loopback port nothing listens on.
    async fn dead_port() -> String {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        drop(listener);
        format!("http://{addr}")
    }

    /// A server answering every request with `reply`, counting the requests.
    async fn answering(reply: &'static str) -> (String, Arc<AtomicUsize>) {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let count = Arc::new(AtomicUsize::new(0));
        let seen = count.clone();
        tokio::spawn(async move {
            while let Ok((mut socket, _)) = listener.accept().await {
                seen.fetch_add(1, Ordering::SeqCst);
                let mut buf = vec![0u8; 4096];
                let _ = socket.read(&mut buf).await;
                let _ = socket.write_all(reply.as_bytes()).await;
                let _ = socket.shutdown().await;
            }
        });
        (format!("http://{addr}"), count)
    }

    const NO_JOB: &str = "HTTP/1.1 204 No Content\r\nconnection: close\r\n\r\n";
    const BAD_GATEWAY: &str =
        "HTTP/1.1 502 Bad Gateway\r\ncontent-length: 0\r\nconnection: close\r\n\r\n";
    const UNAVAILABLE: &str = "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: 44\r\nconnection: close\r\n\r\n{\"error\":\"unavailable\",\"message\":\"try again\"}";

    #[tokio::test]
    async fn something_that_is_not_bloodscan_at_the_server_address_is_named_in_one_line() {
        let (other, _) = answering(
            "HTTP/1.1 404 Not Found\r\ncontent-length: 9\r\nconnection: close\r\n\r\nnot here\n",
        )
        .await;
        let client = Client::new(&other, None).unwrap();
        let err = client.identify().await.unwrap_err();
        let text = err.to_string();
        assert!(
            matches!(err, LinkError::Refused { status: 404, .. }),
            "{text}"
        );
        assert!(text.contains("is not a bloodscan server"), "{text}");
        assert!(text.contains("404"), "{text}");
        assert_eq!(text.lines().count(), 1, "{text}");
        // A bloodscan server, even an unhealthy one, is known by its header.
        let (sick, _) = answering(
            "HTTP/1.1 507 Insufficient Storage\r\nx-bloodscan-server: bloodscan-server/9\r\ncontent-length: 0\r\nconnection: close\r\n\r\n",
        )
        .await;
        assert_eq!(
            Client::new(&sick, None).unwrap().identify().await.unwrap(),
            "bloodscan-server/9"
        );
        // Nothing answering is for the caller to wait out.
        let dead = Client::new(&dead_port().await, None).unwrap();
        assert!(dead.identify().await.unwrap_err().is_retryable());
    }

    #[tokio::test]
    async fn a_replica_that_does_not_answer_is_passed_over_and_the_next_kept() {
        let dead = dead_port().await;
        let (live, hits) = answering(NO_JOB).await;
        let client = Client::with_trust(&[dead, live.clone()], None, &Trust::SystemRoots).unwrap();
        assert!(client.claim(0).await.unwrap().is_none());
        assert_eq!(client.server(), live);
        // The next request goes straight to the replica that answered.
        assert!(client.claim(0).await.unwrap().is_none());
        assert_eq!(hits.load(Ordering::SeqCst), 2);
    }

    #[tokio::test]
    async fn a_proxy_whose_upstream_is_gone_fails_over_but_a_busy_store_does_not() {
        let (gateway, _) = answering(BAD_GATEWAY).await;
        let (live, _) = answering(NO_JOB).await;
        let client =
            Client::with_trust(&[gateway, live.clone()], None, &Trust::SystemRoots).unwrap();
        assert!(client.claim(0).await.unwrap().is_none());
        assert_eq!(client.server(), live);

        // 503 is the shared store's answer: every replica would give it, so it is returned.
        let (busy, _) = answering(UNAVAILABLE).await;
        let (other, other_hits) = answering(NO_JOB).await;
        let client = Client::with_trust(&[busy.clone(), other], None, &Trust::SystemRoots).unwrap();
        let err = client.claim(0).await.unwrap_err();
        assert!(
            matches!(err, LinkError::Server { status: 503, .. }),
            "{err}"
        );
        assert!(err.is_retryable());
        assert_eq!(
            (client.server(), other_hits.load(Ordering::SeqCst)),
            (busy.as_str(), 0)
        );
    }

    #[tokio::test]
    async fn when_no_replica_answers_the_error_is_retryable() {
        let client = Client::with_trust(
            &[dead_port().await, dead_port().await],
            None,
            &Trust::SystemRoots,
        )
        .unwrap();
        let err = client.claim(0).await.unwrap_err();
        assert!(matches!(err, LinkError::Unreachable(_)), "{err}");
        assert!(Client::with_trust(&[], None, &Trust::SystemRoots).is_err());
    }
}
