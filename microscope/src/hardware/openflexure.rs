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
//! reconnecting when it drops, and every frame is stamped with its arrival time, so the JPEG-size
//! metric works live during moves. Every request has a timeout; a move is bounded by the travel
//! and by the wait's deadline, after which it is cancelled.

use std::collections::VecDeque;
use std::io::Read;
use std::sync::atomic::{AtomicBool, Ordering};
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
/// Longest wait for a preview frame before the stream counts as dead.
const FRAME_TIMEOUT: Duration = Duration::from_secs(5);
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
}

impl Invocation {
    fn finished(&self) -> bool {
        matches!(self.status.as_str(), "completed" | "cancelled" | "error")
    }
}

/// A connection to one OpenFlexure server.
#[derive(Debug, Clone)]
pub struct OpenFlexure {
    http: Client,
    base: String,
    api: ApiVersion,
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

    /// Starts an action with keyword arguments `body`.
    fn invoke(&self, url: &str, body: &Value) -> Result<Invocation, HardwareError> {
        let r = self
            .http
            .post(url)
            .json(body)
            .send()
            .map_err(|e| transport(&e))?;
        json_body(r, url)
    }

    /// Where to poll `inv`.
    fn invocation_url(&self, inv: &Invocation) -> String {
        if let Some(href) = &inv.href {
            return if href.starts_with("http") {
                href.clone()
            } else {
                self.url(href)
            };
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
                "action failed: {}",
                inv.output.map(|o| o.to_string()).unwrap_or_default()
            )));
        }
        Ok(inv)
    }

    fn cancel(&self, inv: &Invocation) {
        if let Err(e) = self.http.delete(self.invocation_url(inv)).send() {
            tracing::warn!(error = %e, "could not cancel an OpenFlexure action");
        }
    }

    /// The stage position the server reports.
    fn position(&self) -> Result<Steps3, HardwareError> {
        let url = self.path("/instrument/state/stage/position", "/stage/position");
        let p: Position = self.get_json(&url)?;
        Ok(Steps3::new(p.x, p.y, p.z))
    }

    /// The stage, with `travel` enforced here (the server enforces none).
    pub fn stage(&self, travel: Travel) -> OpenFlexureStage {
        OpenFlexureStage {
            of: self.clone(),
            travel,
            moving: None,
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
        return Err(protocol(format!(
            "{url}: HTTP {status}: {}",
            String::from_utf8_lossy(&bytes[..bytes.len().min(200)])
        )));
    }
    serde_json::from_slice(&bytes).map_err(|e| protocol(format!("{url}: {e}")))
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
    /// The move in flight and its target.
    moving: Option<(Invocation, Steps3)>,
}

impl OpenFlexureStage {
    /// Checks a finished move's end against its target.
    fn check_arrival(&mut self, target: Steps3, inv: &Invocation) -> Result<Steps3, HardwareError> {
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
                "the move to {target} failed: {}",
                now.output.map(|o| o.to_string()).unwrap_or_default()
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
        });
        let (of, clock, s) = (self.of.clone(), self.clock.clone(), shared.clone());
        std::thread::Builder::new()
            .name("mjpeg-reader".into())
            .spawn(move || read_stream(&of, &clock, &s))
            .ok();
        self.stream = Some(shared.clone());
        shared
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
                t_s: clock.now_s(),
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

impl Camera for OpenFlexureCamera {
    fn capture_still(&mut self, resolution: Resolution) -> Result<Still, HardwareError> {
        let t_s = self.clock.now_s();
        let resize = (resolution != Resolution::FULL)
            .then(|| json!({"width": resolution.width, "height": resolution.height}));
        let jpeg = match self.of.api {
            ApiVersion::V2 => {
                let url = self.of.url("/api/v2/actions/camera/ram-capture");
                let mut body = json!({"use_video_port": false, "bayer": false});
                if let Some(r) = resize {
                    body["resize"] = r;
                }
                let r = self
                    .of
                    .http
                    .post(&url)
                    .timeout(CAPTURE_TIMEOUT)
                    .json(&body)
                    .send()
                    .map_err(|e| transport_within(&e, CAPTURE_TIMEOUT))?;
                jpeg_body(r, &url, CAPTURE_TIMEOUT)?
            }
            ApiVersion::V3 => {
                let url = self.of.url("/camera/capture_jpeg");
                let mut body = json!({});
                if let Some(r) = resize {
                    body["resize"] = r;
                }
                let inv = self.of.invoke(&url, &body)?;
                let done = self.of.wait(inv, CAPTURE_TIMEOUT)?;
                let href = done
                    .output
                    .as_ref()
                    .and_then(|o| o.get("href"))
                    .and_then(Value::as_str)
                    .ok_or_else(|| protocol("capture_jpeg gave no blob link".into()))?;
                let blob = self.of.url(href);
                let r = self
                    .of
                    .http
                    .get(&blob)
                    .timeout(CAPTURE_TIMEOUT)
                    .send()
                    .map_err(|e| transport_within(&e, CAPTURE_TIMEOUT))?;
                jpeg_body(r, &blob, CAPTURE_TIMEOUT)?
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
        // Only frames that arrive from now on (with a little slack for the reader thread):
        // frames buffered while nobody asked are stale, as the simulator's are.
        let since_s = self.last_frame_s.max(self.clock.now_s() - 0.02);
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

fn jpeg_body(r: Response, url: &str, timeout: Duration) -> Result<Vec<u8>, HardwareError> {
    let status = r.status();
    let bytes = r.bytes().map_err(|e| transport_within(&e, timeout))?;
    if !status.is_success() {
        return Err(protocol(format!("{url}: HTTP {status}")));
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
