//! Stage and camera through an OpenFlexure server's HTTP API, either generation:
//!
//! - v2 (Flask, `/api/v2`): `GET /instrument/state/stage/position`, `POST /actions/stage/move`
//!   → an action polled at `/actions/{id}` (`DELETE` cancels), `POST /actions/camera/ram-capture`
//!   → JPEG, `GET /streams/mjpeg`;
//! - v3 (labthings-fastapi Things): `GET /stage/position`, `POST /stage/move_absolute` → an
//!   invocation polled at `/action_invocations/{id}` (`DELETE` cancels),
//!   `POST /camera/capture_jpeg` → an invocation whose output is a `/blob/{id}` link,
//!   `GET /camera/lores_mjpeg_stream`.
//!
//! Which one a server speaks is found by probing. The preview stream is read on its own thread,
//! reconnecting when it drops; each frame is released the moment its JPEG ends and stamped with
//! its arrival time less the stream's latency, measured at start-up against the server's own
//! `grab_jpeg` timing (v3), so the JPEG-size metric works live during moves. A v3 move's span is
//! the invocation's own `timeStarted`/`timeCompleted`, placed on the local clock through an
//! offset estimated from every request's `timeRequested` (the server writes naive local time).
//! Moves never overlap (the server would run both). Every request has a timeout; a move is
//! bounded by the travel and by the wait's deadline, after which it is cancelled. Every refusal
//! names the route and the server's own message (`log[]`, FastAPI's `detail`).
//!
//! This module is the connection (probing, requests, refusals in the server's words); the
//! actions both generations run ([`invocation`]), the server's clock against ours
//! ([`server_clock`]), the stage ([`stage`]) and the camera with its preview stream
//! ([`camera`]) each have their own.

mod camera;
mod invocation;
mod server_clock;
mod stage;

use std::collections::VecDeque;
use std::io::Read;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use reqwest::blocking::{Client, Response};
use serde::Deserialize;
use serde_json::{Value, json};

use super::mjpeg::{MjpegParser, boundary_of};
use super::{
    Camera, Clock, HardwareError, PreviewFrame, RealClock, Resolution, Stage, Steps3, Still, Travel,
};

pub use camera::OpenFlexureCamera;
use invocation::Invocation;
use server_clock::{ServerClock, parse_iso_s};
pub use stage::OpenFlexureStage;

const DEVICE: &str = "OpenFlexure server";
/// Timeout of a status request.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);
/// Timeout of a capture (a full-resolution still takes about 2 s on a Pi).
const CAPTURE_TIMEOUT: Duration = Duration::from_secs(30);
/// Between polls of a running action.
const POLL: Duration = Duration::from_millis(10);
/// Longest wait for a cancelled action to end.
const CANCEL_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest wait for a preview frame before the stream counts as dead.
const FRAME_TIMEOUT: Duration = Duration::from_secs(5);
/// Longest one-way delay to the server assumed when placing its clock, s.
const ONE_WAY_MAX_S: f64 = 0.005;
/// `grab_jpeg`s that time the preview stream at start-up.
const LATENCY_GRABS: usize = 3;
/// Preview frames kept for a slow reader; older ones are dropped.
const FRAME_BUFFER: usize = 64;

/// The API generation of a server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ApiVersion {
    /// The Flask server (`/api/v2/...`).
    V2,
    /// The labthings-fastapi server (Thing paths).
    V3,
}

impl std::str::FromStr for ApiVersion {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "v2" => Ok(ApiVersion::V2),
            "v3" => Ok(ApiVersion::V3),
            other => Err(format!("unknown API {other:?}: v2 or v3")),
        }
    }
}

impl std::fmt::Display for ApiVersion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ApiVersion::V2 => "v2",
            ApiVersion::V3 => "v3",
        })
    }
}

/// A connection to one OpenFlexure server.
#[derive(Debug, Clone)]
pub struct OpenFlexure {
    http: Client,
    base: String,
    api: ApiVersion,
    server_clock: Arc<ServerClock>,
}

impl OpenFlexure {
    /// Connects to the server at `base` (`http://HOST:5000`), probing its API unless given.
    pub fn connect(base: &str, api: Option<ApiVersion>) -> Result<Self, HardwareError> {
        let http = Client::builder()
            .timeout(REQUEST_TIMEOUT)
            .connect_timeout(Duration::from_secs(3))
            .build()
            .map_err(|e| HardwareError::Invalid(format!("HTTP client: {e}")))?;
        let base = base.trim_end_matches('/').to_string();
        if !(base.starts_with("http://") || base.starts_with("https://")) {
            return Err(HardwareError::Invalid(format!(
                "OpenFlexure address {base:?}: not an http:// URL"
            )));
        }
        let mut of = Self {
            http,
            base,
            api: ApiVersion::V3,
            server_clock: Arc::default(),
        };
        of.api = match api {
            Some(api) => api,
            None => of.probe()?,
        };
        // Whichever it is, it must answer a position.
        of.position()?;
        tracing::info!(base = %of.base, api = %of.api, "OpenFlexure server connected");
        Ok(of)
    }

    /// The API generation in use.
    pub fn api(&self) -> ApiVersion {
        self.api
    }

    fn probe(&self) -> Result<ApiVersion, HardwareError> {
        let mut last = None;
        for (api, path) in [
            (ApiVersion::V3, "/stage/position"),
            (ApiVersion::V2, "/api/v2/instrument/state/stage/position"),
        ] {
            match self.http.get(self.url(path)).send() {
                Ok(r) if r.status().is_success() => return Ok(api),
                Ok(r) => last = Some(format!("{path}: HTTP {}", r.status())),
                Err(e) => return Err(transport(&e)),
            }
        }
        Err(protocol(format!(
            "neither API answered a stage position ({})",
            last.unwrap_or_default()
        )))
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// A link the server gave: absolute as it is (LabThings writes `http://host:port/…`),
    /// relative against the base.
    fn resolve(&self, href: &str) -> String {
        if href.starts_with("http://") || href.starts_with("https://") {
            href.to_owned()
        } else {
            self.url(href)
        }
    }

    fn path(&self, v2: &str, v3: &str) -> String {
        match self.api {
            ApiVersion::V2 => self.url(&format!("/api/v2{v2}")),
            ApiVersion::V3 => self.url(v3),
        }
    }

    fn get_json<T: serde::de::DeserializeOwned>(&self, url: &str) -> Result<T, HardwareError> {
        let r = self.http.get(url).send().map_err(|e| transport(&e))?;
        json_body(r, url)
    }

    /// Starts an action with keyword arguments `body`; notes the server's clock from its reply.
    fn invoke(&self, url: &str, body: &Value) -> Result<Invocation, HardwareError> {
        let sent_unix_s = super::unix_now_s();
        let r = self
            .http
            .post(url)
            .json(body)
            .send()
            .map_err(|e| transport(&e))?;
        let inv: Invocation = json_body(r, url)?;
        if let Some(requested) = inv.time_requested.as_deref().and_then(parse_iso_s) {
            // The server stamps a request when it arrives: half the round trip after it was
            // sent on a quick answer, but LabThings 1.x holds an action's answer up to 1 s,
            // so no more than a LAN's one-way delay is assumed.
            let one_way_s = ((super::unix_now_s() - sent_unix_s) / 2.0).min(ONE_WAY_MAX_S);
            self.server_clock.add(requested, sent_unix_s + one_way_s);
        }
        Ok(inv)
    }

    /// Where to poll `inv`.
    fn invocation_url(&self, inv: &Invocation) -> String {
        if let Some(href) = inv.self_link() {
            return self.resolve(&href);
        }
        let id = match &inv.id {
            Value::String(s) => s.clone(),
            other => other.to_string(),
        };
        self.path(
            &format!("/actions/{id}"),
            &format!("/action_invocations/{id}"),
        )
    }

    fn poll(&self, inv: &Invocation) -> Result<Invocation, HardwareError> {
        self.get_json(&self.invocation_url(inv))
    }

    /// Polls `inv` until it finishes or `timeout` passes (then cancels it).
    fn wait(&self, inv: Invocation, timeout: Duration) -> Result<Invocation, HardwareError> {
        let deadline = std::time::Instant::now() + timeout;
        let mut inv = inv;
        while !inv.finished() {
            if std::time::Instant::now() >= deadline {
                self.cancel(&inv);
                return Err(HardwareError::Timeout {
                    device: DEVICE,
                    timeout_s: timeout.as_secs_f64(),
                });
            }
            std::thread::sleep(POLL);
            inv = self.poll(&inv)?;
        }
        if inv.status == "error" {
            return Err(protocol(format!(
                "{}: the action failed: {}",
                self.invocation_url(&inv),
                inv.failure()
            )));
        }
        Ok(inv)
    }

    /// Asks the server to cancel `inv` and waits (bounded) until it has ended, so nothing runs
    /// on after it: a cancelled move stops where it is, and only then is its position true.
    fn cancel(&self, inv: &Invocation) {
        let url = self.invocation_url(inv);
        if let Err(e) = self.http.delete(&url).send() {
            tracing::warn!(error = %e, url, "could not cancel an OpenFlexure action");
            return;
        }
        let deadline = std::time::Instant::now() + CANCEL_TIMEOUT;
        while std::time::Instant::now() < deadline {
            match self.poll(inv) {
                Ok(now) if now.finished() => return,
                Ok(_) => std::thread::sleep(POLL),
                Err(e) => {
                    tracing::warn!(error = %e, url, "a cancelled action could not be polled");
                    return;
                }
            }
        }
        tracing::warn!(url, "a cancelled action is still running");
    }

    /// The span of a finished invocation on `clock`, from the server's own timestamps: from
    /// `timeStarted` (v3), or `timeRequested` where the server sends no start (LabThings 1.x
    /// starts the action's thread as the request arrives), to `timeCompleted`.
    fn span_s(&self, inv: &Invocation, clock: &RealClock) -> Option<(f64, f64)> {
        let at = |t: &Option<String>| {
            self.server_clock
                .to_unix_s(t.as_deref()?)
                .map(|u| clock.at_unix_s(u))
        };
        let start = at(&inv.time_started).or_else(|| at(&inv.time_requested))?;
        Some((start, at(&inv.time_completed)?))
    }

    /// A JPEG from `url` within `timeout`.
    fn get_jpeg(&self, url: &str, timeout: Duration) -> Result<Vec<u8>, HardwareError> {
        let r = self
            .http
            .get(url)
            .timeout(timeout)
            .send()
            .map_err(|e| transport_within(&e, timeout))?;
        jpeg_body(r, url, timeout)
    }

    /// The JPEG blob a finished v3 action `done` (started at `url`, a `what`) links to.
    fn output_jpeg(
        &self,
        done: &Invocation,
        url: &str,
        what: &str,
        timeout: Duration,
    ) -> Result<Vec<u8>, HardwareError> {
        let href = done
            .output
            .as_ref()
            .and_then(|o| o.get("href"))
            .and_then(Value::as_str)
            .ok_or_else(|| protocol(format!("{url}: the {what} gave no blob link")))?;
        self.get_jpeg(&self.resolve(href), timeout)
    }

    /// The preview stream's URL.
    fn stream_url(&self) -> String {
        self.path("/streams/mjpeg", "/camera/lores_mjpeg_stream")
    }
}

/// A request that failed in transport; `timeout` is the limit the request ran under.
fn transport_within(e: &reqwest::Error, timeout: Duration) -> HardwareError {
    if e.is_timeout() {
        HardwareError::Timeout {
            device: DEVICE,
            timeout_s: timeout.as_secs_f64(),
        }
    } else {
        HardwareError::Disconnected {
            device: DEVICE,
            message: e.to_string(),
        }
    }
}

/// A request under the default timeout that failed in transport.
fn transport(e: &reqwest::Error) -> HardwareError {
    transport_within(e, REQUEST_TIMEOUT)
}

fn protocol(message: String) -> HardwareError {
    HardwareError::Protocol {
        device: DEVICE,
        message,
    }
}

/// A reply that must be a JPEG: its bytes, or the refusal in the server's words.
fn jpeg_body(r: Response, url: &str, timeout: Duration) -> Result<Vec<u8>, HardwareError> {
    let status = r.status();
    let bytes = r.bytes().map_err(|e| transport_within(&e, timeout))?;
    if !status.is_success() {
        return Err(refusal(url, status, &bytes));
    }
    if !bytes.starts_with(&[0xff, 0xd8]) {
        return Err(HardwareError::Capture(format!("{url}: not a JPEG")));
    }
    Ok(bytes.to_vec())
}

fn json_body<T: serde::de::DeserializeOwned>(r: Response, url: &str) -> Result<T, HardwareError> {
    let status = r.status();
    let bytes = r.bytes().map_err(|e| transport(&e))?;
    if !status.is_success() {
        return Err(refusal(url, status, &bytes));
    }
    serde_json::from_slice(&bytes).map_err(|e| protocol(format!("{url}: {e}")))
}

/// A 4xx/5xx as the server explained it: FastAPI's `detail` (a string, or validation errors
/// with their `loc` and `msg`), v2's `message`/`error`, else the start of the body.
fn refusal(url: &str, status: reqwest::StatusCode, body: &[u8]) -> HardwareError {
    let said = serde_json::from_slice::<Value>(body).ok().and_then(|v| {
        match v
            .get("detail")
            .or_else(|| v.get("message"))
            .or_else(|| v.get("error"))?
        {
            Value::String(s) => Some(s.clone()),
            Value::Array(items) => Some(
                items
                    .iter()
                    .map(|i| {
                        let loc = i.get("loc").map(|l| l.to_string()).unwrap_or_default();
                        let msg = i.get("msg").and_then(Value::as_str).unwrap_or("invalid");
                        format!("{loc} {msg}")
                    })
                    .collect::<Vec<_>>()
                    .join("; "),
            ),
            other => Some(other.to_string()),
        }
    });
    let text =
        said.unwrap_or_else(|| String::from_utf8_lossy(&body[..body.len().min(200)]).into_owned());
    protocol(format!("{url}: HTTP {status}: {text}"))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn a_timed_out_request_reports_the_limit_it_ran_under() {
        // A server that accepts and never answers.
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let url = format!("http://{}/", listener.local_addr().unwrap());
        let limit = Duration::from_millis(100);
        let err = reqwest::blocking::Client::new()
            .get(url)
            .timeout(limit)
            .send()
            .expect_err("nothing answers");
        match transport_within(&err, limit) {
            HardwareError::Timeout { timeout_s, .. } => assert!((timeout_s - 0.1).abs() < 1e-9),
            other => panic!("{other}"),
        }
        match transport(&err) {
            HardwareError::Timeout { timeout_s, .. } => {
                assert_eq!(timeout_s, REQUEST_TIMEOUT.as_secs_f64());
            }
            other => panic!("{other}"),
        }
        drop(listener);
    }
}
