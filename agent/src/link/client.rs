//! The agent's side of API v1 over HTTP, with errors sorted by what the agent should do next.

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

/// A connection to one server.
#[derive(Debug, Clone)]
pub struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
}

impl Client {
    /// A client for `base` (e.g. `https://bloodscan.clinic.lan`), with per-request timeouts so
    /// a dead link never hangs the agent; `https://` servers are verified against the system's
    /// roots.
    pub fn new(base: &str, token: Option<String>) -> Result<Client, LinkError> {
        Client::with_trust(base, token, &Trust::SystemRoots)
    }

    /// [`Client::new`], verifying an `https://` server's certificate as `trust` says.
    pub fn with_trust(
        base: &str,
        token: Option<String>,
        trust: &Trust,
    ) -> Result<Client, LinkError> {
        let mut builder = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .timeout(Duration::from_secs(120))
            .https_only(base.starts_with("https://"));
        if let Trust::Pinned(certs) = trust {
            builder = builder.tls_certs_only(certs.iter().cloned());
        }
        let http = builder
            .build()
            .map_err(|e| LinkError::Unreachable(chain(&e)))?;
        Ok(Client {
            http,
            base: base.trim_end_matches('/').to_owned(),
            token,
        })
    }

    fn url(&self, path: &str) -> String {
        format!("{}{}{path}", self.base, bloodscan_protocol::API_PREFIX)
    }

    fn authed(&self, request: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.token {
            Some(token) => request.bearer_auth(token),
            None => request,
        }
    }

    async fn send<T: DeserializeOwned>(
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
        self.send(self.http.post(self.url(path)).json(body)).await
    }

    fn required<T>(reply: Option<T>, what: &str) -> Result<T, LinkError> {
        reply.ok_or_else(|| LinkError::Server {
            status: 204,
            message: format!("empty reply to {what}"),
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
        let url = self.url(&format!("/jobs/{job_id}/blobs/{sha256}?attempt={attempt}"));
        let request = self
            .http
            .put(url)
            .header(reqwest::header::CONTENT_TYPE, "image/jpeg")
            .body(bytes);
        Self::required(self.send(request).await?, "blob upload")
    }

    /// Sends a stack whose blobs are all uploaded.
    pub async fn post_stack(
        &self,
        job_id: &str,
        upload: &StackUpload,
    ) -> Result<StackReceipt, LinkError> {
        Self::required(
            self.post(&format!("/jobs/{job_id}/stacks"), upload).await?,
            "stack upload",
        )
    }

    /// Ends the attempt.
    pub async fn complete(&self, job_id: &str, complete: &Complete) -> Result<(), LinkError> {
        let _: Option<serde_json::Value> = self
            .post(&format!("/jobs/{job_id}/complete"), complete)
            .await?;
        Ok(())
    }
}
