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

/// An action (v2) or action invocation (v3), as both servers describe it.
#[derive(Debug, Clone, Deserialize)]
struct Invocation {
    id: Value,
    status: String,
    #[serde(default)]
    href: Option<String>,
    #[serde(default)]
    output: Option<Value>,
    /// v3: `LogRecordModel`s (`{message, levelname, levelno, …}`); v2: whatever it logged.
    #[serde(default)]
    log: Vec<Value>,
    /// v3 timestamps: naive local time of the server, ISO 8601.
    #[serde(default, rename = "timeRequested")]
    time_requested: Option<String>,
    #[serde(default, rename = "timeStarted")]
    time_started: Option<String>,
    #[serde(default, rename = "timeCompleted")]
    time_completed: Option<String>,
    /// v2: `{"self": {"href": …}}`; v3: a list of `{rel, href}`.
    #[serde(default)]
    links: Option<Value>,
}

impl Invocation {
    fn finished(&self) -> bool {
        matches!(self.status.as_str(), "completed" | "cancelled" | "error")
    }

    /// What went wrong, in the server's words: its error log lines, else its last log line, else
    /// the output.
    fn failure(&self) -> String {
        let message = |v: &Value| {
            v.get("message")
                .and_then(Value::as_str)
                .map(str::to_owned)
                .or_else(|| v.as_str().map(str::to_owned))
        };
        let errors: Vec<String> = self
            .log
            .iter()
            .filter(|v| v.get("levelno").and_then(Value::as_i64).unwrap_or(40) >= 40)
            .filter_map(message)
            .collect();
        if !errors.is_empty() {
            return errors.join("; ");
        }
        if let Some(last) = self.log.last().and_then(message) {
            return last;
        }
        match &self.output {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Null) | None => "the server gave no reason".into(),
            Some(other) => other.to_string(),
        }
    }

    /// Where the invocation says it lives: `href`, else `links.self.href` (v2) or the `self`
    /// link (v3).
    fn self_link(&self) -> Option<String> {
        if let Some(h) = &self.href {
            return Some(h.clone());
        }
        match self.links.as_ref()? {
            Value::Object(m) => m.get("self")?.get("href")?.as_str().map(str::to_owned),
            Value::Array(a) => a
                .iter()
                .find(|l| l.get("rel").and_then(Value::as_str) == Some("self"))?
                .get("href")?
                .as_str()
                .map(str::to_owned),
            _ => None,
        }
    }
}

/// The server's clock against ours: samples of (server time − our time) at each request's
/// midpoint, from `timeRequested`; their median is the offset.
#[derive(Debug, Default)]
struct ServerClock {
    samples: Mutex<VecDeque<f64>>,
}

/// Offset samples kept.
const CLOCK_SAMPLES: usize = 32;

impl ServerClock {
    fn add(&self, server_s: f64, local_mid_unix_s: f64) {
        let mut s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        if s.len() >= CLOCK_SAMPLES {
            s.pop_front();
        }
        s.push_back(server_s - local_mid_unix_s);
    }

    /// Server time − Unix time, s, once measured.
    fn offset_s(&self) -> Option<f64> {
        let s = self.samples.lock().unwrap_or_else(|p| p.into_inner());
        let mut v: Vec<f64> = s.iter().copied().collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(v[v.len() / 2])
    }

    /// Our Unix time of the server's timestamp `iso`.
    fn to_unix_s(&self, iso: &str) -> Option<f64> {
        Some(parse_iso_s(iso)? - self.offset_s()?)
    }
}

/// Seconds since 1970 of an ISO 8601 date-time (`YYYY-MM-DDTHH:MM:SS[.frac][Z|±HH:MM]`); a naive
/// one is read as UTC (the server's zone is part of the measured offset).
fn parse_iso_s(s: &str) -> Option<f64> {
    let utc = match chrono::DateTime::parse_from_rfc3339(s) {
        Ok(t) => t.naive_utc(),
        Err(_) => ["%Y-%m-%dT%H:%M:%S%.f", "%Y-%m-%d %H:%M:%S%.f"]
            .iter()
            .find_map(|f| chrono::NaiveDateTime::parse_from_str(s, f).ok())?,
    };
    let t = utc.and_utc();
    Some(t.timestamp() as f64 + f64::from(t.timestamp_subsec_nanos()) * 1e-9)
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
            let mid = (sent_unix_s + super::unix_now_s()) / 2.0;
            self.server_clock.add(requested, mid);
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

    /// The span of a finished invocation on `clock`, from the server's own timestamps.
    fn span_s(&self, inv: &Invocation, clock: &RealClock) -> Option<(f64, f64)> {
        let at = |t: &Option<String>| {
            self.server_clock
                .to_unix_s(t.as_deref()?)
                .map(|u| clock.at_unix_s(u))
        };
        Some((at(&inv.time_started)?, at(&inv.time_completed)?))
    }

    /// The stage position the server reports.
    fn position(&self) -> Result<Steps3, HardwareError> {
        let url = self.path("/instrument/state/stage/position", "/stage/position");
        let p: Position = self.get_json(&url)?;
        Ok(Steps3::new(p.x, p.y, p.z))
    }

    /// The stage, with `travel` enforced here (the server enforces none); move spans are read on
    /// `clock`.
    pub fn stage(&self, travel: Travel, clock: RealClock) -> OpenFlexureStage {
        OpenFlexureStage {
            of: self.clone(),
            travel,
            clock,
            moving: None,
            last_span_s: None,
        }
    }

    /// The camera; preview frames are stamped on `clock`.
    pub fn camera(&self, clock: RealClock) -> OpenFlexureCamera {
        OpenFlexureCamera {
            of: self.clone(),
            clock,
            stream: None,
            last_frame_s: f64::NEG_INFINITY,
        }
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

/// A position as both APIs write it.
#[derive(Debug, Deserialize)]
struct Position {
    x: i64,
    y: i64,
    z: i64,
}

/// The stage of an OpenFlexure server.
#[derive(Debug)]
pub struct OpenFlexureStage {
    of: OpenFlexure,
    travel: Travel,
    clock: RealClock,
    /// The move in flight and its target.
    moving: Option<(Invocation, Steps3)>,
    /// The last finished move's span by the server's timestamps, on `clock`.
    last_span_s: Option<(f64, f64)>,
}

impl OpenFlexureStage {
    /// Checks a finished move's end against its target, and notes its span.
    fn check_arrival(&mut self, target: Steps3, inv: &Invocation) -> Result<Steps3, HardwareError> {
        self.last_span_s = self.of.span_s(inv, &self.clock);
        let at = self.position()?;
        if inv.status == "completed" && at != target {
            return Err(protocol(format!(
                "the move to {target} ended at {at}: position contradicts the move"
            )));
        }
        Ok(at)
    }
}

impl Stage for OpenFlexureStage {
    fn position(&mut self) -> Result<Steps3, HardwareError> {
        self.of.position()
    }

    fn start_move_to(&mut self, target: Steps3) -> Result<(), HardwareError> {
        if let Some(axis) = self.travel.violation(target) {
            return Err(HardwareError::OutOfTravel { target, axis });
        }
        if self.is_moving()? {
            return Err(HardwareError::Busy);
        }
        let (x, y, z) = (target.x_steps, target.y_steps, target.z_steps);
        self.last_span_s = None;
        let (url, body) = match self.of.api {
            ApiVersion::V2 => (
                self.of.url("/api/v2/actions/stage/move"),
                json!({"x": x, "y": y, "z": z, "absolute": true}),
            ),
            ApiVersion::V3 => (
                self.of.url("/stage/move_absolute"),
                json!({"x": x, "y": y, "z": z}),
            ),
        };
        let inv = self.of.invoke(&url, &body)?;
        self.moving = Some((inv, target));
        Ok(())
    }

    fn is_moving(&mut self) -> Result<bool, HardwareError> {
        let Some((inv, target)) = self.moving.take() else {
            return Ok(false);
        };
        let now = self.of.poll(&inv)?;
        if now.status == "error" {
            return Err(protocol(format!(
                "{}: the move to {target} failed: {}",
                self.of.invocation_url(&now),
                now.failure()
            )));
        }
        if now.finished() {
            self.check_arrival(target, &now)?;
            return Ok(false);
        }
        self.moving = Some((now, target));
        Ok(true)
    }

    fn wait_until_stopped(&mut self, timeout_s: f64) -> Result<Steps3, HardwareError> {
        if !(timeout_s.is_finite() && timeout_s >= 0.0) {
            return Err(HardwareError::Invalid(format!("timeout {timeout_s} s")));
        }
        let Some((inv, target)) = self.moving.take() else {
            return self.position();
        };
        let done = self.of.wait(inv, Duration::from_secs_f64(timeout_s))?;
        self.check_arrival(target, &done)
    }

    fn stop(&mut self) -> Result<Steps3, HardwareError> {
        if let Some((inv, _)) = self.moving.take() {
            self.of.cancel(&inv);
        }
        self.position()
    }

    fn travel(&self) -> Travel {
        self.travel
    }

    fn last_move_span_s(&self) -> Option<(f64, f64)> {
        self.last_span_s
    }
}

/// Frames read by the stream thread, newest last.
#[derive(Debug, Default)]
struct FrameBuffer {
    frames: VecDeque<PreviewFrame>,
    error: Option<String>,
}

/// The reader thread's shared state.
#[derive(Debug)]
struct StreamShared {
    buffer: Mutex<FrameBuffer>,
    arrived: Condvar,
    stop: AtomicBool,
    /// How long after the server takes a frame it arrives here, s (as f64 bits); frames are
    /// stamped with their arrival less this.
    latency_s: AtomicU64,
}

impl StreamShared {
    fn latency_s(&self) -> f64 {
        f64::from_bits(self.latency_s.load(Ordering::SeqCst))
    }
}

/// The camera of an OpenFlexure server.
#[derive(Debug)]
pub struct OpenFlexureCamera {
    of: OpenFlexure,
    clock: RealClock,
    stream: Option<Arc<StreamShared>>,
    last_frame_s: f64,
}

impl OpenFlexureCamera {
    fn stream(&mut self) -> Arc<StreamShared> {
        if let Some(s) = &self.stream {
            return s.clone();
        }
        let shared = Arc::new(StreamShared {
            buffer: Mutex::new(FrameBuffer::default()),
            arrived: Condvar::new(),
            stop: AtomicBool::new(false),
            latency_s: AtomicU64::new(0.0f64.to_bits()),
        });
        let (of, clock, s) = (self.of.clone(), self.clock.clone(), shared.clone());
        std::thread::Builder::new()
            .name("mjpeg-reader".into())
            .spawn(move || read_stream(&of, &clock, &s))
            .ok();
        self.stream = Some(shared.clone());
        if self.of.api == ApiVersion::V3 {
            match self.measure_latency_s(&shared) {
                Ok(latency_s) => {
                    tracing::info!(latency_ms = latency_s * 1e3, "preview stream latency");
                    shared
                        .latency_s
                        .store(latency_s.to_bits(), Ordering::SeqCst);
                }
                Err(e) => {
                    tracing::warn!(error = %e, "preview stream latency not measured; taken as 0")
                }
            }
        }
        shared
    }

    /// The stream's latency: the server's `grab_jpeg` hands back the next frame of the same
    /// stream and times it (`timeCompleted`); the same bytes arriving here, later, give the
    /// delay. The median of a few grabs, never negative.
    fn measure_latency_s(&self, shared: &StreamShared) -> Result<f64, HardwareError> {
        let url = self.of.url("/camera/grab_jpeg");
        let mut delays = Vec::new();
        for _ in 0..LATENCY_GRABS {
            let inv = self.of.invoke(&url, &json!({"stream_name": "lores"}))?;
            let done = self.of.wait(inv, REQUEST_TIMEOUT)?;
            let Some((_, taken_s)) = self.of.span_s(&done, &self.clock) else {
                return Err(protocol(format!(
                    "{url}: no timestamps to time the stream by"
                )));
            };
            let jpeg = self.of.output_jpeg(&done, &url, "grab", REQUEST_TIMEOUT)?;
            // The same frame, as the stream delivered it (it may still be on its way).
            let deadline = std::time::Instant::now() + Duration::from_secs(1);
            let mut b = shared.buffer.lock().unwrap_or_else(|p| p.into_inner());
            loop {
                if let Some(f) = b.frames.iter().find(|f| f.jpeg == jpeg) {
                    delays.push((f.t_s - taken_s).max(0.0));
                    break;
                }
                let left = deadline.saturating_duration_since(std::time::Instant::now());
                if left.is_zero() {
                    break;
                }
                b = shared
                    .arrived
                    .wait_timeout(b, left)
                    .map(|(g, _)| g)
                    .unwrap_or_else(|p| p.into_inner().0);
            }
        }
        if delays.is_empty() {
            return Err(protocol(format!(
                "{url}: no grabbed frame was seen on the stream"
            )));
        }
        delays.sort_by(f64::total_cmp);
        Ok(delays[delays.len() / 2])
    }
}

impl Drop for OpenFlexureCamera {
    fn drop(&mut self) {
        if let Some(s) = &self.stream {
            s.stop.store(true, Ordering::SeqCst);
        }
    }
}

/// Reads the MJPEG stream into the buffer until told to stop, reconnecting after failures.
fn read_stream(of: &OpenFlexure, clock: &RealClock, shared: &StreamShared) {
    // The stream never ends by itself: no overall timeout, only on connecting.
    let http = match Client::builder()
        .connect_timeout(Duration::from_secs(3))
        .timeout(None)
        .build()
    {
        Ok(c) => c,
        Err(e) => {
            set_error(shared, format!("HTTP client: {e}"));
            return;
        }
    };
    let mut backoff = Duration::from_millis(100);
    while !shared.stop.load(Ordering::SeqCst) {
        match read_one_connection(of, &http, clock, shared) {
            Ok(()) => return,
            Err(e) => {
                tracing::warn!(error = %e, "preview stream lost; reconnecting");
                set_error(shared, e);
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(Duration::from_secs(2));
            }
        }
    }
}

fn set_error(shared: &StreamShared, e: String) {
    let mut b = shared.buffer.lock().unwrap_or_else(|p| p.into_inner());
    b.error = Some(e);
    shared.arrived.notify_all();
}

/// One connection's worth of frames; `Ok` only when asked to stop.
fn read_one_connection(
    of: &OpenFlexure,
    http: &Client,
    clock: &RealClock,
    shared: &StreamShared,
) -> Result<(), String> {
    let url = of.stream_url();
    let mut r = http.get(&url).send().map_err(|e| e.to_string())?;
    if !r.status().is_success() {
        return Err(format!("{url}: HTTP {}", r.status()));
    }
    let content_type = r
        .headers()
        .get(reqwest::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    let mut parser = MjpegParser::new(&boundary_of(&content_type).map_err(|e| e.to_string())?);
    let mut chunk = vec![0u8; 64 * 1024];
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        let n = r.read(&mut chunk).map_err(|e| e.to_string())?;
        if n == 0 {
            return Err("the stream ended".into());
        }
        parser.push(&chunk[..n]);
        while let Some(jpeg) = parser.next_frame().map_err(|e| e.to_string())? {
            let frame = PreviewFrame {
                t_s: clock.now_s() - shared.latency_s(),
                jpeg,
            };
            let mut b = shared.buffer.lock().unwrap_or_else(|p| p.into_inner());
            if b.frames.len() >= FRAME_BUFFER {
                b.frames.pop_front();
            }
            b.frames.push_back(frame);
            b.error = None;
            shared.arrived.notify_all();
        }
    }
}

impl OpenFlexureCamera {
    /// A v2 still from the still port: a temporary capture on the server, downloaded, then
    /// deleted so the Pi's card does not fill up.
    fn v2_still_port(&self, resolution: Resolution) -> Result<Vec<u8>, HardwareError> {
        let url = self.of.url("/api/v2/actions/camera/capture");
        let mut body = json!({"use_video_port": false, "bayer": false, "temporary": true});
        if resolution != Resolution::FULL {
            body["resize"] = json!({"width": resolution.width, "height": resolution.height});
        }
        let inv = self.of.invoke(&url, &body)?;
        let done = self.of.wait(inv, CAPTURE_TIMEOUT)?;
        let capture = done
            .output
            .as_ref()
            .ok_or_else(|| protocol(format!("{url}: the capture gave no capture object")))?;
        let id = match capture.get("id") {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Number(n)) => n.to_string(),
            _ => return Err(protocol(format!("{url}: the capture has no id: {capture}"))),
        };
        let download = capture
            .pointer("/links/download/href")
            .and_then(Value::as_str)
            .map(|h| self.of.resolve(h))
            .unwrap_or_else(|| {
                self.of
                    .url(&format!("/api/v2/captures/{id}/download/{id}.jpeg"))
            });
        // Deleted below whether or not the download worked.
        let jpeg = self.of.get_jpeg(&download, CAPTURE_TIMEOUT);
        let record = self.of.url(&format!("/api/v2/captures/{id}"));
        match self.of.http.delete(&record).send() {
            Ok(r) if r.status().is_success() => {}
            Ok(r) => {
                tracing::warn!(url = %record, status = %r.status(), "could not delete the temporary capture")
            }
            Err(e) => {
                tracing::warn!(url = %record, error = %e, "could not delete the temporary capture")
            }
        }
        jpeg
    }
}

impl Camera for OpenFlexureCamera {
    fn capture_still(&mut self, resolution: Resolution) -> Result<Still, HardwareError> {
        let t_s = self.clock.now_s();
        let jpeg = match self.of.api {
            ApiVersion::V2 if resolution == Resolution::DOWNSAMPLED => {
                // The video port gives the down-sampled still at once, inline as a JPEG.
                let url = self.of.url("/api/v2/actions/camera/ram-capture");
                let body = json!({"use_video_port": true, "bayer": false});
                let r = self
                    .of
                    .http
                    .post(&url)
                    .timeout(CAPTURE_TIMEOUT)
                    .json(&body)
                    .send()
                    .map_err(|e| transport_within(&e, CAPTURE_TIMEOUT))?;
                if r.status() == reqwest::StatusCode::CREATED {
                    return Err(HardwareError::Capture(format!(
                        "{url}: the server ran the {resolution} capture as a background action \
                         (it took over 1 s) and returned no image"
                    )));
                }
                jpeg_body(r, &url, CAPTURE_TIMEOUT)?
            }
            // The still port takes about 2 s, and LabThings 1.x answers anything that outlasts
            // 1 s as a background action, so `ram-capture` cannot hand the image back: capture
            // a temporary file instead, download it and delete it, as the official client does.
            ApiVersion::V2 => self.v2_still_port(resolution)?,
            ApiVersion::V3 => {
                // The action takes `resolution` and `wait` only (unknown keys are 422); the
                // server's own stream sizes stand in for ours.
                let url = self.of.url("/camera/capture_jpeg");
                let body = json!({"resolution": v3_resolution(resolution)});
                let inv = self.of.invoke(&url, &body)?;
                let done = self.of.wait(inv, CAPTURE_TIMEOUT)?;
                self.of
                    .output_jpeg(&done, &url, "capture", CAPTURE_TIMEOUT)?
            }
        };
        Ok(Still {
            jpeg,
            resolution,
            t_s,
        })
    }

    fn next_preview_frame(&mut self) -> Result<PreviewFrame, HardwareError> {
        let shared = self.stream();
        // Only frames that arrive from now on (with a little slack for the reader thread; their
        // stamps are earlier by the stream's latency): frames buffered while nobody asked are
        // stale, as the simulator's are.
        let since_s = self
            .last_frame_s
            .max(self.clock.now_s() - shared.latency_s() - 0.02);
        let deadline = std::time::Instant::now() + FRAME_TIMEOUT;
        let mut b = shared.buffer.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            while let Some(f) = b.frames.pop_front() {
                if f.t_s > since_s {
                    self.last_frame_s = f.t_s;
                    return Ok(f);
                }
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Err(match &b.error {
                    Some(e) => HardwareError::Disconnected {
                        device: DEVICE,
                        message: format!("preview stream: {e}"),
                    },
                    None => HardwareError::Timeout {
                        device: DEVICE,
                        timeout_s: FRAME_TIMEOUT.as_secs_f64(),
                    },
                });
            }
            b = shared
                .arrived
                .wait_timeout(b, left)
                .map(|(g, _)| g)
                .unwrap_or_else(|p| p.into_inner().0);
        }
    }

    fn preview_resolution(&self) -> Resolution {
        match self.of.api {
            ApiVersion::V2 => Resolution::DOWNSAMPLED,
            ApiVersion::V3 => Resolution::LORES,
        }
    }
}

/// The v3 camera's name for the stream nearest `resolution`: `full` (the sensor), `lores` (the
/// 320 × 240 preview) or `main` (the down-sampled capture).
fn v3_resolution(resolution: Resolution) -> &'static str {
    if resolution == Resolution::FULL {
        "full"
    } else if resolution.width <= Resolution::LORES.width {
        "lores"
    } else {
        "main"
    }
}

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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn iso_times_read_as_seconds_since_1970() {
        assert_eq!(parse_iso_s("1970-01-01T00:00:00"), Some(0.0));
        assert_eq!(parse_iso_s("2000-03-01T00:00:00Z"), Some(951_868_800.0));
        let naive = parse_iso_s("2026-12-15T19:22:23.250000").unwrap();
        assert!((naive - 1_797_362_543.25).abs() < 1e-6, "{naive}");
        assert_eq!(
            parse_iso_s("2026-12-15T20:22:23.25+01:00"),
            parse_iso_s("2026-12-15T19:22:23.25Z")
        );
        for bad in ["", "2026-13-01T00:00:00", "yesterday", "2026-12-15"] {
            assert_eq!(parse_iso_s(bad), None, "{bad}");
        }
    }

    #[test]
    fn the_server_clock_offset_is_the_median_of_its_samples() {
        let c = ServerClock::default();
        assert_eq!(c.offset_s(), None);
        for (server, local) in [(3600.5, 0.0), (3700.4, 100.0), (9999.0, 200.0)] {
            c.add(server, local);
        }
        assert_eq!(c.offset_s(), Some(3600.5), "the outlier does not move it");
        let unix = c.to_unix_s("1970-01-01T01:00:10.5").unwrap();
        assert!((unix - 10.0).abs() < 1e-9, "{unix}");
    }

    #[test]
    fn failures_and_refusals_carry_the_servers_own_words() {
        let inv: Invocation = serde_json::from_value(json!({
            "id": "x", "status": "error", "output": null,
            "log": [
                {"message": "starting", "levelname": "INFO", "levelno": 20},
                {"message": "motor stalled", "levelname": "ERROR", "levelno": 40},
            ],
            "links": [{"rel": "self", "href": "http://pi:5000/action_invocations/x"}],
        }))
        .unwrap();
        assert_eq!(inv.failure(), "motor stalled");
        assert_eq!(
            inv.self_link().as_deref(),
            Some("http://pi:5000/action_invocations/x")
        );
        let v2: Invocation = serde_json::from_value(json!({
            "id": 3, "status": "error", "output": "no camera",
            "links": {"self": {"href": "/api/v2/actions/3"}},
        }))
        .unwrap();
        assert_eq!(v2.failure(), "no camera");
        assert_eq!(v2.self_link().as_deref(), Some("/api/v2/actions/3"));
        let detail = br#"{"detail":[{"type":"extra_forbidden","loc":["body","resize"],"msg":"Extra inputs are not permitted"}]}"#;
        let e = refusal(
            "/camera/capture_jpeg",
            reqwest::StatusCode::UNPROCESSABLE_ENTITY,
            detail,
        );
        let text = e.to_string();
        assert!(
            text.contains("/camera/capture_jpeg")
                && text.contains("422")
                && text.contains("resize")
                && text.contains("Extra inputs are not permitted"),
            "{text}"
        );
        let e = refusal(
            "/x",
            reqwest::StatusCode::NOT_FOUND,
            br#"{"detail":"No action invocation found"}"#,
        );
        assert!(e.to_string().ends_with("No action invocation found"), "{e}");
    }

    #[test]
    fn stills_ask_for_the_v3_cameras_stream_names() {
        assert_eq!(v3_resolution(Resolution::FULL), "full");
        assert_eq!(v3_resolution(Resolution::DOWNSAMPLED), "main");
        assert_eq!(v3_resolution(Resolution::LORES), "lores");
    }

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
