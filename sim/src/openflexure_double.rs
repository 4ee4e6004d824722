//! An HTTP double of the OpenFlexure server, v2 or v3 paths, driven by the simulator in real time,
//! so the agent's `openflexure` backend is tested over real sockets and people can try it
//! without a microscope.
//!
//! It keeps to the public API facts: v2 actions answer 201 with
//! `{id, status, progress, output, log, href}` and are polled at `/api/v2/actions/{id}`
//! (`DELETE` cancels); v3 invocations answer 201 with `{id, status, href, output, log, action}`,
//! are polled at `/action_invocations/{id}`, and binary outputs are `{href: "/blob/{id}"}` links.
//! Streams are `multipart/x-mixed-replace; boundary=frame`.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::{Path, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use serde_json::{Value, json};

use crate::fault::Fault;
use crate::realtime::RealtimeSim;
use bloodscan_microscope::hardware::mjpeg::encode_part;
use bloodscan_microscope::hardware::openflexure::ApiVersion;
use bloodscan_microscope::hardware::{Resolution, Steps3};

/// Blobs (v3 capture outputs) kept for clients to fetch.
const BLOBS_KEPT: usize = 16;

/// The double's shared state.
#[derive(Debug)]
struct Double {
    sim: RealtimeSim,
    api: ApiVersion,
    fault: Fault,
    actions: Mutex<HashMap<String, Action>>,
    blobs: Mutex<Vec<(String, Bytes)>>,
    next_id: AtomicU64,
    /// Moves of more than 100 steps started so far.
    moves: AtomicU32,
    hung_up: AtomicBool,
    hang_up: tokio::sync::Notify,
}

/// One action or invocation.
#[derive(Debug, Clone)]
struct Action {
    name: &'static str,
    status: &'static str,
    output: Value,
    cancel: Arc<AtomicBool>,
}

impl Double {
    fn id(&self) -> String {
        format!("{:08x}", self.next_id.fetch_add(1, Ordering::SeqCst) + 1)
    }

    fn href(&self, id: &str) -> String {
        match self.api {
            ApiVersion::V2 => format!("/api/v2/actions/{id}"),
            ApiVersion::V3 => format!("/action_invocations/{id}"),
        }
    }

    fn describe(&self, id: &str, a: &Action) -> Value {
        let mut v = json!({
            "id": id,
            "status": a.status,
            "output": a.output,
            "log": [],
            "href": self.href(id),
        });
        match self.api {
            ApiVersion::V2 => v["progress"] = Value::Null,
            ApiVersion::V3 => v["action"] = json!(a.name),
        }
        v
    }

    fn set(&self, id: &str, status: &'static str, output: Value) {
        let mut actions = self.actions.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(a) = actions.get_mut(id) {
            a.status = status;
            a.output = output;
        }
    }

    /// Registers a running action; returns its id and cancel flag.
    fn start(&self, name: &'static str) -> (String, Arc<AtomicBool>) {
        let id = self.id();
        let cancel = Arc::new(AtomicBool::new(false));
        let a = Action {
            name,
            status: "running",
            output: Value::Null,
            cancel: cancel.clone(),
        };
        self.actions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(id.clone(), a);
        (id, cancel)
    }

    fn created(&self, id: &str) -> Response {
        let actions = self.actions.lock().unwrap_or_else(|p| p.into_inner());
        match actions.get(id) {
            Some(a) => (StatusCode::CREATED, axum::Json(self.describe(id, a))).into_response(),
            None => not_found(),
        }
    }

    fn reported(&self, p: Steps3) -> Steps3 {
        p.plus(Steps3::z(
            self.fault
                .position_error_steps(self.moves.load(Ordering::SeqCst)),
        ))
    }

    /// Once silent, it takes requests and never answers.
    async fn answering(&self) {
        if self.fault == Fault::Silent && self.moves.load(Ordering::SeqCst) > 0 {
            std::future::pending::<()>().await;
        }
    }
}

fn not_found() -> Response {
    (
        StatusCode::NOT_FOUND,
        axum::Json(json!({"error": "not found"})),
    )
        .into_response()
}

fn bad_request(message: String) -> Response {
    (
        StatusCode::UNPROCESSABLE_ENTITY,
        axum::Json(json!({"error": message})),
    )
        .into_response()
}

/// Runs a blocking simulator call off the async threads.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> Option<T> {
    tokio::task::spawn_blocking(f).await.ok()
}

/// The routes of API generation `api`.
fn router(state: Arc<Double>) -> Router {
    let common = Router::new().route("/blob/{id}", get(blob));
    let api = match state.api {
        ApiVersion::V2 => Router::new()
            .route("/api/v2/instrument/state/stage/position", get(position))
            .route("/api/v2/actions/stage/move", post(move_v2))
            .route("/api/v2/actions/{id}", get(action).delete(cancel))
            .route("/api/v2/actions/camera/ram-capture", post(ram_capture))
            .route("/api/v2/streams/mjpeg", get(stream))
            .route("/api/v2/streams/snapshot", get(snapshot)),
        ApiVersion::V3 => Router::new()
            .route("/stage/position", get(position))
            .route("/stage/moving", get(moving))
            .route("/stage/move_absolute", post(move_absolute))
            .route("/stage/move_relative", post(move_relative))
            .route("/action_invocations/{id}", get(action).delete(cancel))
            .route("/camera/capture_jpeg", post(capture_jpeg))
            .route("/camera/grab_jpeg", get(snapshot))
            .route("/camera/lores_mjpeg_stream", get(stream))
            .route("/camera/mjpeg_stream", get(stream)),
    };
    common.merge(api).with_state(state)
}

/// Serves the double on `listener` until `shutdown` resolves (or a hang-up fault fires).
pub async fn serve(
    listener: tokio::net::TcpListener,
    sim: RealtimeSim,
    api: ApiVersion,
    fault: Fault,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let state = Arc::new(Double {
        sim,
        api,
        fault,
        actions: Mutex::new(HashMap::new()),
        blobs: Mutex::new(Vec::new()),
        next_id: AtomicU64::new(0),
        moves: AtomicU32::new(0),
        hung_up: AtomicBool::new(false),
        hang_up: tokio::sync::Notify::new(),
    });
    let s = state.clone();
    let stop = async move {
        tokio::select! {
            () = shutdown => {}
            () = s.hang_up.notified() => tracing::warn!("fault: hanging up mid-move"),
        }
    };
    axum::serve(listener, router(state))
        .with_graceful_shutdown(stop)
        .await
}

async fn position(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    if d.fault == Fault::Garbage {
        return (StatusCode::OK, "{\"x\": 1, \"y\": \u{1}").into_response();
    }
    let sim = d.sim.clone();
    match blocking(move || sim.position()).await {
        Some(p) => {
            let p = d.reported(p);
            axum::Json(json!({"x": p.x_steps, "y": p.y_steps, "z": p.z_steps})).into_response()
        }
        None => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    }
}

async fn moving(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    let sim = d.sim.clone();
    match blocking(move || sim.is_moving()).await {
        Some(m) => axum::Json(json!(m)).into_response(),
        None => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    }
}

/// v2 move arguments: v3's and whether they are absolute.
#[derive(Debug, Deserialize)]
struct MoveV2 {
    #[serde(flatten)]
    to: MoveV3,
    #[serde(default)]
    absolute: bool,
}

/// v3 move arguments.
#[derive(Debug, Deserialize)]
struct MoveV3 {
    #[serde(default)]
    x: i64,
    #[serde(default)]
    y: i64,
    #[serde(default)]
    z: i64,
}

async fn move_v2(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let m: MoveV2 = match serde_json::from_slice(&body) {
        Ok(m) => m,
        Err(e) => return bad_request(e.to_string()),
    };
    let to = Steps3::new(m.to.x, m.to.y, m.to.z);
    start_move(d, to, !m.absolute, "move").await
}

async fn move_absolute(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    move_v3(d, body, false, "move_absolute").await
}

async fn move_relative(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    move_v3(d, body, true, "move_relative").await
}

async fn move_v3(d: Arc<Double>, body: Bytes, relative: bool, name: &'static str) -> Response {
    d.answering().await;
    let m: MoveV3 = match serde_json::from_slice(&body) {
        Ok(m) => m,
        Err(e) => return bad_request(e.to_string()),
    };
    start_move(d, Steps3::new(m.x, m.y, m.z), relative, name).await
}

/// Starts a move as an action and watches it on a thread until it ends or is cancelled.
async fn start_move(d: Arc<Double>, to: Steps3, relative: bool, name: &'static str) -> Response {
    let (id, cancel) = d.start(name);
    let (sim, dd, action) = (d.sim.clone(), d.clone(), id.clone());
    let started = blocking(move || {
        // Positions the client sent are in its (possibly faulty) frame: undo the fault's offset.
        let here = sim.position();
        let target = if relative {
            here.plus(to)
        } else {
            to.minus(dd.reported(here).minus(here))
        };
        let long = target.minus(here);
        if long.x_steps.abs() + long.y_steps.abs() + long.z_steps.abs() > 100 {
            dd.moves.fetch_add(1, Ordering::SeqCst);
        }
        sim.start_move_to(target)
    })
    .await;
    match started {
        Some(Ok(())) => {
            let (sim, dd) = (d.sim.clone(), d.clone());
            std::thread::spawn(move || {
                sim.wait_until_stopped(&|| {
                    cancel.load(Ordering::SeqCst) || dd.hung_up.load(Ordering::SeqCst)
                });
                if cancel.load(Ordering::SeqCst) {
                    sim.stop();
                    dd.set(&action, "cancelled", Value::Null);
                } else {
                    dd.set(&action, "completed", Value::Null);
                }
            });
            if d.fault == Fault::HangUpMidMove && d.moves.load(Ordering::SeqCst) > 0 {
                let dd = d.clone();
                tokio::spawn(async move {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    dd.sim.stop();
                    dd.hung_up.store(true, Ordering::SeqCst);
                    dd.hang_up.notify_one();
                });
            }
        }
        Some(Err(e)) => d.set(&id, "error", json!(e.to_string())),
        None => d.set(&id, "error", json!("the simulator failed")),
    }
    d.created(&id)
}

async fn action(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    let actions = d.actions.lock().unwrap_or_else(|p| p.into_inner());
    match actions.get(&id) {
        Some(a) => axum::Json(d.describe(&id, a)).into_response(),
        None => not_found(),
    }
}

async fn cancel(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    let flag = {
        let actions = d.actions.lock().unwrap_or_else(|p| p.into_inner());
        match actions.get(&id) {
            Some(a) => a.cancel.clone(),
            None => return not_found(),
        }
    };
    flag.store(true, Ordering::SeqCst);
    // The watcher thread stops the stage and marks it cancelled within a few ms.
    for _ in 0..100 {
        {
            let actions = d.actions.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(a) = actions.get(&id)
                && a.status != "running"
            {
                return axum::Json(d.describe(&id, a)).into_response();
            }
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    StatusCode::ACCEPTED.into_response()
}

/// Capture arguments both generations take here: an optional `resize`.
#[derive(Debug, Default, Deserialize)]
struct CaptureArgs {
    #[serde(default)]
    resize: Option<Size>,
}

#[derive(Debug, Deserialize)]
struct Size {
    width: u32,
    height: u32,
}

fn capture_resolution(body: &Bytes) -> Result<Resolution, Response> {
    let args: CaptureArgs = if body.is_empty() {
        CaptureArgs::default()
    } else {
        serde_json::from_slice(body).map_err(|e| bad_request(e.to_string()))?
    };
    Ok(args
        .resize
        .map_or(Resolution::FULL, |s| Resolution::new(s.width, s.height)))
}

fn jpeg(bytes: impl Into<Body>) -> Response {
    ([(header::CONTENT_TYPE, "image/jpeg")], bytes.into()).into_response()
}

async fn ram_capture(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let res = match capture_resolution(&body) {
        Ok(r) => r,
        Err(e) => return e,
    };
    let sim = d.sim.clone();
    match blocking(move || sim.capture_still(res)).await {
        Some(Ok(bytes)) => jpeg(bytes),
        Some(Err(e)) => bad_request(e.to_string()),
        None => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    }
}

async fn capture_jpeg(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let res = match capture_resolution(&body) {
        Ok(r) => r,
        Err(e) => return e,
    };
    let (id, _) = d.start("capture_jpeg");
    let (dd, action) = (d.clone(), id.clone());
    std::thread::spawn(move || match dd.sim.capture_still(res) {
        Ok(bytes) => {
            let blob = dd.id();
            let mut blobs = dd.blobs.lock().unwrap_or_else(|p| p.into_inner());
            if blobs.len() >= BLOBS_KEPT {
                blobs.remove(0);
            }
            blobs.push((blob.clone(), Bytes::from(bytes)));
            drop(blobs);
            dd.set(
                &action,
                "completed",
                json!({"href": format!("/blob/{blob}"), "media_type": "image/jpeg"}),
            );
        }
        Err(e) => dd.set(&action, "error", json!(e.to_string())),
    });
    d.created(&id)
}

async fn blob(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    let blobs = d.blobs.lock().unwrap_or_else(|p| p.into_inner());
    match blobs.iter().find(|(b, _)| *b == id) {
        Some((_, bytes)) => jpeg(bytes.clone()),
        None => not_found(),
    }
}

async fn snapshot(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    let sim = d.sim.clone();
    match blocking(move || sim.preview().next_frame()).await {
        Some(Ok(bytes)) => jpeg(bytes),
        Some(Err(e)) => bad_request(e.to_string()),
        None => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    }
}

/// The MJPEG stream: a thread renders frames on the preview schedule and hands them over until
/// the client goes away.
async fn stream(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    let (tx, rx) = tokio::sync::mpsc::channel::<Bytes>(2);
    let dd = d.clone();
    std::thread::spawn(move || {
        let mut frames = dd.sim.preview();
        while !dd.hung_up.load(Ordering::SeqCst) {
            let part = match frames.next_frame() {
                Ok(jpeg) => encode_part("frame", &jpeg),
                Err(e) => {
                    tracing::warn!(error = %e, "preview frame failed");
                    continue;
                }
            };
            if tx.blocking_send(Bytes::from(part)).is_err() {
                return;
            }
        }
    });
    let body = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv()
            .await
            .map(|b| (Ok::<_, std::convert::Infallible>(b), rx))
    });
    (
        [(
            header::CONTENT_TYPE,
            "multipart/x-mixed-replace; boundary=frame",
        )],
        Body::from_stream(body),
    )
        .into_response()
}

/// A double served on its own thread and runtime; stopped when dropped.
#[derive(Debug)]
pub struct Running {
    addr: std::net::SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Running {
    /// Where it listens.
    pub fn addr(&self) -> std::net::SocketAddr {
        self.addr
    }

    /// Its base URL, `http://ADDR`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Serves a double of API `api` on `listen` (port 0 picks one) from a thread of its own.
pub fn spawn(
    sim: RealtimeSim,
    api: ApiVersion,
    fault: Fault,
    listen: std::net::SocketAddr,
) -> std::io::Result<Running> {
    // Bound here, so the caller knows the address (and may itself be async).
    let listener = std::net::TcpListener::bind(listen)?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new()
        .name(format!("openflexure-{api}-double"))
        .spawn(move || {
            let shutdown = async move {
                let _ = stopped.await;
            };
            let served = runtime.block_on(async move {
                let listener = tokio::net::TcpListener::from_std(listener)?;
                serve(listener, sim, api, fault, shutdown).await
            });
            if let Err(e) = served {
                tracing::error!(error = %e, "OpenFlexure double stopped");
            }
            // Streams still rendering must not hold the process up.
            runtime.shutdown_timeout(Duration::from_millis(200));
        })?;
    Ok(Running {
        addr,
        stop: Some(stop),
        thread: Some(thread),
    })
}
