//! An HTTP double of the OpenFlexure server, v2 or v3 paths, driven by the simulator in real time,
//! so the agent's `openflexure` backend is tested over real sockets and people can try it
//! without a microscope.
//!
//! It keeps to the public API facts: v2 actions answer 201 with
//! `{id, status, progress, output, log, href, links}` and are polled at `/api/v2/actions/{id}`
//! (`DELETE` cancels); `ram-capture` answers a JPEG only when it ends within 1 s (the video
//! port), else 201 with no image; `capture` writes the still to the card as a capture object
//! (`/api/v2/captures/{id}`, `…/download/{name}`, `DELETE`). The v3 double is held to what LabThings-FastAPI 0.0.10 does, never
//! kinder: invocations are UUIDs answering 201 with `{status, id, action (the full path), href,
//! timeStarted, timeRequested, timeCompleted (naive local time), input, output, log, links}`,
//! absolute links, `pending` first; a failure is `error` with `output: null` and the message in
//! `log[]`; a non-UUID id is 422 and an unknown one 404 `{"detail": …}`; `DELETE` answers 200
//! `null` while running (the stage stops where it is) and 503 once finished; two moves at once
//! both run and end in the wrong place; a move names only the axes it moves; `/stage/position`
//! changes only when a move ends; `capture_jpeg` takes `resolution` (`main | full`: OpenFlexure's
//! simulated camera refuses `lores` and `wait`) only; `grab_jpeg` is an action returning the
//! stream's next frame as a blob; stream parts carry no `Content-Length` and come slower the
//! more blurred the field, as the real simulated camera's frames cost (the scenario's preview
//! rate in focus, half about 15 µm out, ~1 fps by 95 µm). One camera feeds every stream and
//! grab, as on the real server.
//! The autofocus Thing serves `fast_autofocus` (down dz/2, sweep up dz on the stream's JPEG
//! sizes, down again, up to the peak), returning the sizes and times as the server does.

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
use bloodscan_microscope::hardware::mjpeg::encode_part_without_length;
use bloodscan_microscope::hardware::openflexure::ApiVersion;
use bloodscan_microscope::hardware::unix_now_s;
use bloodscan_microscope::hardware::{Resolution, Steps3};
use bloodscan_microscope::metadata::with_user_comment;

/// Blobs (v3 capture outputs) kept for clients to fetch.
const BLOBS_KEPT: usize = 16;

/// The double's shared state.
#[derive(Debug)]
struct Double {
    sim: RealtimeSim,
    api: ApiVersion,
    fault: Fault,
    /// Where it listens, for the absolute links LabThings writes.
    addr: std::net::SocketAddr,
    actions: Mutex<HashMap<String, Action>>,
    blobs: Mutex<Vec<(String, Bytes)>>,
    /// v2 captures on the "card", by id, until deleted.
    captures: Mutex<Vec<(String, Bytes)>>,
    next_id: AtomicU64,
    /// Moves of more than 100 steps started so far.
    moves: AtomicU32,
    /// v3 moves running now (more than one ends in the wrong place).
    running_moves: AtomicU32,
    /// v3: the position the server reports, which changes only when a move ends.
    settled: Mutex<Option<Steps3>>,
    /// Where `set_zero_position` was last called, in the simulator's steps.
    zero: Mutex<Steps3>,
    hung_up: AtomicBool,
    hang_up: tokio::sync::Notify,
    /// The one camera's newest frame, for every stream and grab.
    frames: tokio::sync::watch::Sender<Option<Frame>>,
    camera_started: std::sync::Once,
}

/// One frame from the camera.
#[derive(Debug, Clone)]
struct Frame {
    jpeg: Bytes,
    /// When it was taken, Unix s.
    taken_unix_s: f64,
}

/// One action or invocation.
#[derive(Debug, Clone)]
struct Action {
    /// The action's path (`/stage/move_absolute`).
    path: &'static str,
    status: &'static str,
    output: Value,
    input: Value,
    log: Vec<Value>,
    requested_unix_s: f64,
    started_unix_s: Option<f64>,
    completed_unix_s: Option<f64>,
    cancel: Arc<AtomicBool>,
}

/// The zone the double's naive timestamps are in (both frameworks write local time), s east of
/// UTC: not the agent's, as a Pi's need not be.
const SERVER_ZONE_S: f64 = 3600.0;

impl Double {
    fn id(&self) -> String {
        // Both frameworks name actions by UUID (LabThings 1.x `uuid.uuid4()`).
        self.next_id.fetch_add(1, Ordering::SeqCst);
        uuid_v4()
    }

    fn href(&self, id: &str) -> String {
        match self.api {
            ApiVersion::V2 => format!("/api/v2/actions/{id}"),
            ApiVersion::V3 => format!("http://{}/action_invocations/{id}", self.addr),
        }
    }

    fn describe(&self, id: &str, a: &Action) -> Value {
        match self.api {
            ApiVersion::V2 => {
                // LabThings 1.x links every action to itself, absolutely (the official client
                // polls `links.self.href` as it is).
                let href = format!("http://{}{}", self.addr, self.href(id));
                // LabThings 1.3.2's ActionSchema: no `timeStarted`, naive local times.
                let time =
                    |t: Option<f64>| t.map_or(Value::Null, |u| json!(naive_iso(u + SERVER_ZONE_S)));
                json!({
                    "action": a.path,
                    "id": id,
                    "status": a.status,
                    "progress": Value::Null,
                    "data": {},
                    "timeRequested": time(Some(a.requested_unix_s)),
                    "timeCompleted": time(a.completed_unix_s),
                    "log": [],
                    "input": a.input,
                    "output": a.output,
                    "href": href,
                    "links": {"self": {"href": href, "mimetype": "application/json"}},
                })
            }
            ApiVersion::V3 => {
                let href = self.href(id);
                let time =
                    |t: Option<f64>| t.map_or(Value::Null, |u| json!(naive_iso(u + SERVER_ZONE_S)));
                json!({
                    "status": a.status,
                    "id": id,
                    "action": a.path,
                    "href": href,
                    "timeStarted": time(a.started_unix_s),
                    "timeRequested": time(Some(a.requested_unix_s)),
                    "timeCompleted": time(a.completed_unix_s),
                    "input": a.input,
                    "output": a.output,
                    "log": a.log,
                    "links": [
                        {"rel": "self", "href": href},
                        {"rel": "output", "href": format!("{href}/output")},
                    ],
                })
            }
        }
    }

    /// Moves an action on: `running` notes its start, a final status its end.
    fn set(&self, id: &str, status: &'static str, output: Value) {
        let mut actions = self.actions.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(a) = actions.get_mut(id) {
            let now = unix_now_s();
            if status == "running" {
                a.started_unix_s = Some(now);
            } else {
                a.started_unix_s.get_or_insert(now);
                a.completed_unix_s = Some(now);
            }
            a.status = status;
            a.output = output;
        }
    }

    /// Ends an action in error the way each server reports it: v2 in the output, v3 with a null
    /// output and the message in the log.
    fn fail(&self, id: &str, message: String) {
        if self.api == ApiVersion::V2 {
            return self.set(id, "error", json!(message));
        }
        self.set(id, "error", Value::Null);
        let mut actions = self.actions.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(a) = actions.get_mut(id) {
            a.log.push(json!({
                "message": message,
                "levelname": "ERROR",
                "levelno": 40,
                "lineno": 0,
                "filename": "double.py",
                "created": naive_iso(unix_now_s() + SERVER_ZONE_S),
            }));
        }
    }

    /// Registers an action, `pending` as LabThings starts them; returns its id and cancel flag.
    fn start(&self, path: &'static str, input: Value) -> (String, Arc<AtomicBool>) {
        let id = self.id();
        let cancel = Arc::new(AtomicBool::new(false));
        let a = Action {
            path,
            status: match self.api {
                ApiVersion::V2 => "running",
                ApiVersion::V3 => "pending",
            },
            output: Value::Null,
            input,
            log: Vec::new(),
            requested_unix_s: unix_now_s(),
            started_unix_s: None,
            completed_unix_s: None,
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
            None => not_found(self.api, id),
        }
    }

    /// A position as the server reports it: less where it was zeroed, plus the fault's error.
    fn reported(&self, p: Steps3) -> Steps3 {
        let zero = *self.zero.lock().unwrap_or_else(|p| p.into_inner());
        p.minus(zero).plus(Steps3::z(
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

    /// Starts the one camera on first use: a thread exposing frames on the preview schedule
    /// (v3: slower the more blurred, as the framework's stream runs) until the double hangs up
    /// or nobody holds the frame channel.
    fn camera(self: &Arc<Self>) -> tokio::sync::watch::Receiver<Option<Frame>> {
        let rx = self.frames.subscribe();
        let weak = Arc::downgrade(self);
        self.camera_started.call_once(move || {
            std::thread::spawn(move || {
                let Some(mut frames) = weak.upgrade().map(|d| d.sim.preview()) else {
                    return;
                };
                loop {
                    let jpeg = frames.next_frame();
                    let Some(d) = weak.upgrade() else { return };
                    if d.hung_up.load(Ordering::SeqCst) {
                        return;
                    }
                    let jpeg = match jpeg {
                        Ok(j) => j,
                        Err(e) => {
                            tracing::warn!(error = %e, "preview frame failed");
                            continue;
                        }
                    };
                    let taken_unix_s = unix_now_s();
                    d.frames.send_replace(Some(Frame {
                        jpeg: Bytes::from(jpeg),
                        taken_unix_s,
                    }));
                    if d.api == ApiVersion::V3 {
                        let pause_s =
                            v3_blur_pause_s(d.sim.truth().defocus_um(), d.sim.preview_fps());
                        let speed = d.sim.speed();
                        drop(d);
                        std::thread::sleep(Duration::from_secs_f64(pause_s / speed));
                    }
                }
            });
        });
        rx
    }
}

/// The camera's next frame, once it comes (none if the camera has stopped).
async fn next_frame(frames: &mut tokio::sync::watch::Receiver<Option<Frame>>) -> Option<Frame> {
    frames.changed().await.ok()?;
    frames.borrow_and_update().clone()
}

/// The v3 stream's pause after a frame, virtual s, by defocus: what a frame costs OpenFlexure's
/// simulated camera, whose blur σ = |z|/25 px (z in 50 nm steps) costs 3 ms in focus and about
/// 10 ms per pixel of σ (98 ms at 15 µm, 0.8 s at 95 µm), less the frame interval it already
/// waits: so the rate halves about 15 µm out and falls to ~1 fps by 95 µm, as the real one's.
fn v3_blur_pause_s(defocus_um: f64, fps: f64) -> f64 {
    let sigma_px = defocus_um.abs() / 0.05 / 25.0;
    let cost_s = 0.003 + 0.0103 * sigma_px;
    (cost_s - 1.0 / fps.max(1.0)).max(0.0)
}

/// A random version-4 UUID, as LabThings names invocations.
fn uuid_v4() -> String {
    uuid::Uuid::new_v4().to_string()
}

/// Whether `s` is a UUID in its hyphenated form (the only 36-character one).
fn is_uuid(s: &str) -> bool {
    s.len() == 36 && uuid::Uuid::try_parse(s).is_ok()
}

/// `YYYY-MM-DDTHH:MM:SS.ffffff` of Unix time `s` (no zone, as Python's naive `datetime.now()`).
fn naive_iso(s: f64) -> String {
    let micros = (s * 1e6).round() as i64;
    chrono::DateTime::from_timestamp_micros(micros)
        .map(|t| t.naive_utc().format("%Y-%m-%dT%H:%M:%S%.6f").to_string())
        .unwrap_or_default()
}

fn not_found(api: ApiVersion, id: &str) -> Response {
    let body = match api {
        ApiVersion::V2 => json!({"error": "not found"}),
        ApiVersion::V3 => json!({"detail": format!("No action invocation found with ID {id}")}),
    };
    (StatusCode::NOT_FOUND, axum::Json(body)).into_response()
}

/// FastAPI's answer to a path id that is no UUID.
fn not_a_uuid(id: &str) -> Response {
    (
        StatusCode::UNPROCESSABLE_ENTITY,
        axum::Json(json!({"detail": [{
            "type": "uuid_parsing",
            "loc": ["path", "id"],
            "msg": "Input should be a valid UUID",
            "input": id,
        }]})),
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

/// FastAPI's validation failure: `detail` lists each problem with where it is.
fn unprocessable(kind: &str, loc: &[&str], msg: &str) -> Response {
    (
        StatusCode::UNPROCESSABLE_ENTITY,
        axum::Json(json!({"detail": [{"type": kind, "loc": loc, "msg": msg}]})),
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
            .route("/api/v2", get(root_v2))
            .route("/api/v2/", get(root_v2))
            .route("/api/v2/extensions/", get(extensions_v2))
            .route("/api/v2/instrument/state/stage/position", get(position))
            .route("/api/v2/actions/stage/move", post(move_v2))
            .route("/api/v2/actions/{id}", get(action).delete(cancel))
            .route("/api/v2/actions/camera/ram-capture", post(ram_capture))
            .route("/api/v2/actions/camera/capture", post(capture_v2))
            .route("/api/v2/captures", get(list_captures))
            .route(
                "/api/v2/captures/{id}",
                get(capture_record).delete(delete_capture),
            )
            .route(
                "/api/v2/captures/{id}/download/{name}",
                get(download_capture),
            )
            .route("/api/v2/streams/mjpeg", get(stream))
            .route("/api/v2/streams/snapshot", get(snapshot)),
        ApiVersion::V3 => Router::new()
            .route("/stage/position", get(position))
            .route("/stage/moving", get(moving))
            .route("/stage/move_absolute", post(move_absolute))
            .route("/stage/move_relative", post(move_relative))
            .route("/action_invocations/{id}", get(action).delete(cancel))
            .route("/camera/capture_jpeg", post(capture_jpeg))
            .route("/camera/grab_jpeg", post(grab_jpeg))
            .route("/camera/grab_jpeg_size", post(grab_jpeg_size))
            .route("/camera/lores_mjpeg_stream", get(stream))
            .route("/camera/mjpeg_stream", get(stream))
            .route("/stage/set_zero_position", post(set_zero_position))
            .route("/stage/axis_names", get(axis_names))
            .route("/autofocus/fast_autofocus", post(fast_autofocus))
            .route("/autofocus/", get(autofocus_td))
            .route("/stage/", get(stage_td))
            .route("/camera/", get(camera_td))
            .route("/thing_descriptions/", get(thing_descriptions))
            .route("/things/", get(things))
            .route("/action_invocations", get(invocations))
            .route("/openapi.json", get(openapi_v3))
            .route("/action_invocations/{id}/output", get(invocation_output))
            // The v3 server's stubs that let OpenFlexure Connect take it for a v2 microscope:
            // a prober that asks /api/v2 first is fooled by them.
            .route("/routes", get(legacy_routes))
            .route("/api/v2/streams/snapshot", get(snapshot))
            .route("/api/v2/instrument/settings/name", get(legacy_name)),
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
        addr: listener.local_addr()?,
        actions: Mutex::new(HashMap::new()),
        blobs: Mutex::new(Vec::new()),
        captures: Mutex::new(Vec::new()),
        next_id: AtomicU64::new(0),
        moves: AtomicU32::new(0),
        running_moves: AtomicU32::new(0),
        settled: Mutex::new(None),
        zero: Mutex::new(Steps3::default()),
        hung_up: AtomicBool::new(false),
        hang_up: tokio::sync::Notify::new(),
        frames: tokio::sync::watch::Sender::new(None),
        camera_started: std::sync::Once::new(),
    });
    let s = state.clone();
    let stop = async move {
        tokio::select! {
            () = shutdown => {}
            () = s.hang_up.notified() => tracing::warn!("fault: hanging up mid-move"),
        }
    };
    let done = state.clone();
    let served = axum::serve(listener, router(state))
        .with_graceful_shutdown(stop)
        .await;
    // The camera thread stops with the last frame it cannot deliver.
    done.hung_up.store(true, Ordering::SeqCst);
    served
}

async fn position(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    if d.fault == Fault::Garbage {
        return (StatusCode::OK, "{\"x\": 1, \"y\": \u{1}").into_response();
    }
    let sim = d.sim.clone();
    let live = match blocking(move || sim.position()).await {
        Some(p) => p,
        None => return StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    };
    // v3 reports the position a move ended at, never one on the way.
    let p = match d.api {
        ApiVersion::V2 => live,
        ApiVersion::V3 => *d
            .settled
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(live),
    };
    let p = d.reported(p);
    axum::Json(json!({"x": p.x_steps, "y": p.y_steps, "z": p.z_steps})).into_response()
}

async fn moving(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    let sim = d.sim.clone();
    match blocking(move || sim.is_moving()).await {
        Some(m) => axum::Json(json!(m)).into_response(),
        None => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    }
}

/// v2 move arguments: every axis (absent ones 0) and whether they are absolute.
#[derive(Debug, Deserialize)]
struct MoveV2 {
    #[serde(default)]
    x: i64,
    #[serde(default)]
    y: i64,
    #[serde(default)]
    z: i64,
    #[serde(default)]
    absolute: bool,
}

/// v3 move arguments: the axes named (keyword arguments; others untouched).
#[derive(Debug, Deserialize)]
struct MoveV3 {
    x: Option<i64>,
    y: Option<i64>,
    z: Option<i64>,
    #[serde(default)]
    #[allow(dead_code)] // Accepted as the server accepts it; the double never blocks a cancel.
    block_cancellation: bool,
}

async fn move_v2(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let m: MoveV2 = match serde_json::from_slice(&body) {
        Ok(m) => m,
        Err(e) => return bad_request(e.to_string()),
    };
    let axes = [Some(m.x), Some(m.y), Some(m.z)];
    start_move(d, axes, !m.absolute, "move", Value::Null).await
}

async fn move_absolute(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    move_v3(d, body, false, "/stage/move_absolute").await
}

async fn move_relative(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    move_v3(d, body, true, "/stage/move_relative").await
}

async fn move_v3(d: Arc<Double>, body: Bytes, relative: bool, path: &'static str) -> Response {
    d.answering().await;
    if body.is_empty() {
        return unprocessable("missing", &["body"], "Field required");
    }
    let m: MoveV3 = match serde_json::from_slice(&body) {
        Ok(m) => m,
        Err(e) => return unprocessable("json_invalid", &["body"], &e.to_string()),
    };
    let input = serde_json::from_slice(&body).unwrap_or(Value::Null);
    start_move(d, [m.x, m.y, m.z], relative, path, input).await
}

/// Starts a move as an action and watches it on a thread until it ends or is cancelled. Axes
/// left out keep their place (absolute) or do not move (relative).
async fn start_move(
    d: Arc<Double>,
    axes: [Option<i64>; 3],
    relative: bool,
    path: &'static str,
    input: Value,
) -> Response {
    let (id, cancel) = d.start(path, input);
    let (sim, dd, action) = (d.sim.clone(), d.clone(), id.clone());
    let started = blocking(move || {
        let here = sim.position();
        // Positions the client sent are in its (possibly faulty) frame: undo the fault's offset.
        let shown = dd.reported(here);
        let pick = |axis: Option<i64>, here: i64, shown: i64| match (axis, relative) {
            (Some(v), true) => here + v,
            (Some(v), false) => here + (v - shown),
            (None, _) => here,
        };
        let target = Steps3::new(
            pick(axes[0], here.x_steps, shown.x_steps),
            pick(axes[1], here.y_steps, shown.y_steps),
            pick(axes[2], here.z_steps, shown.z_steps),
        );
        let long = target.minus(here);
        if long.x_steps.abs() + long.y_steps.abs() + long.z_steps.abs() > 100 {
            dd.moves.fetch_add(1, Ordering::SeqCst);
        }
        let overlapping = dd.running_moves.fetch_add(1, Ordering::SeqCst) > 0;
        // The framework runs a second move beside the first: both drive the motors, and each
        // ends by writing its own start plus its own displacement. Here the stage goes on to the
        // second target from wherever the first had got to, and the first's unfinished part is
        // lost from the reported position.
        dd.settled
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(here);
        if overlapping {
            sim.stop();
        }
        let lost = overlapping.then(|| target.minus(sim.position()));
        (sim.start_move_to(target), lost)
    })
    .await;
    match started {
        Some((Ok(()), overlap)) => {
            // The reply is written before the action's thread can mark it running.
            let reply = d.created(&id);
            let (sim, dd) = (d.sim.clone(), d.clone());
            let (done, finished) = tokio::sync::oneshot::channel::<()>();
            std::thread::spawn(move || {
                dd.set(&action, "running", Value::Null);
                let end = sim.wait_until_stopped(&|| {
                    cancel.load(Ordering::SeqCst) || dd.hung_up.load(Ordering::SeqCst)
                });
                let end = if cancel.load(Ordering::SeqCst) {
                    sim.stop()
                } else {
                    end
                };
                let shown = match overlap {
                    Some(lost) => end.minus(lost),
                    None => end,
                };
                *dd.settled.lock().unwrap_or_else(|p| p.into_inner()) = Some(shown);
                dd.running_moves.fetch_sub(1, Ordering::SeqCst);
                if cancel.load(Ordering::SeqCst) {
                    dd.set(&action, "cancelled", Value::Null);
                } else {
                    // v2's move returns the position it reached (LabThings keeps it as the
                    // action's output); v3's returns nothing.
                    let output = match dd.api {
                        ApiVersion::V2 => {
                            let p = dd.reported(shown);
                            json!({"x": p.x_steps, "y": p.y_steps, "z": p.z_steps})
                        }
                        ApiVersion::V3 => Value::Null,
                    };
                    dd.set(&action, "completed", output);
                }
                let _ = done.send(());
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
            if d.api == ApiVersion::V2 {
                // LabThings 1.x holds the POST until the action ends or 1 s passes, then
                // answers with the action as it stands.
                let inline = Duration::from_secs_f64(V2_INLINE_WAIT_S / d.sim.speed());
                let _ = tokio::time::timeout(inline, finished).await;
                return d.created(&id);
            }
            reply
        }
        Some((Err(e), _)) => {
            d.running_moves.fetch_sub(1, Ordering::SeqCst);
            d.fail(&id, e.to_string());
            d.created(&id)
        }
        None => {
            d.fail(&id, "the simulator failed".into());
            d.created(&id)
        }
    }
}

async fn action(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    if d.api == ApiVersion::V3 && !is_uuid(&id) {
        return not_a_uuid(&id);
    }
    let actions = d.actions.lock().unwrap_or_else(|p| p.into_inner());
    match actions.get(&id) {
        Some(a) => axum::Json(d.describe(&id, a)).into_response(),
        None => not_found(d.api, &id),
    }
}

async fn cancel(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    if d.api == ApiVersion::V3 && !is_uuid(&id) {
        return not_a_uuid(&id);
    }
    let (flag, running) = {
        let actions = d.actions.lock().unwrap_or_else(|p| p.into_inner());
        match actions.get(&id) {
            Some(a) => (a.cancel.clone(), matches!(a.status, "running" | "pending")),
            None => return not_found(d.api, &id),
        }
    };
    if d.api == ApiVersion::V3 {
        // LabThings asks the action to stop and answers at once; a finished one cannot be.
        if !running {
            return (
                StatusCode::SERVICE_UNAVAILABLE,
                axum::Json(json!({"detail": format!("Invocation {id} is not running.")})),
            )
                .into_response();
        }
        flag.store(true, Ordering::SeqCst);
        return axum::Json(Value::Null).into_response();
    }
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

/// v2 capture arguments: an optional `resize`, and whether to take the frame from the video
/// port (the preview stream's size, at once) rather than the still port (full sensor, slow).
#[derive(Debug, Default, Deserialize)]
struct CaptureArgs {
    #[serde(default)]
    resize: Option<Size>,
    #[serde(default)]
    use_video_port: bool,
}

#[derive(Debug, Deserialize)]
struct Size {
    width: u32,
    height: u32,
}

/// v3 `capture_jpeg` arguments: nothing else is allowed (OpenFlexure's simulated camera takes
/// no `wait`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CaptureV3 {
    #[serde(default = "main_stream")]
    resolution: String,
}

fn main_stream() -> String {
    "main".into()
}

fn capture_resolution(body: &Bytes) -> Result<Resolution, Response> {
    let args: CaptureArgs = if body.is_empty() {
        CaptureArgs::default()
    } else {
        serde_json::from_slice(body).map_err(|e| bad_request(e.to_string()))?
    };
    let port = if args.use_video_port {
        Resolution::DOWNSAMPLED
    } else {
        Resolution::FULL
    };
    Ok(args
        .resize
        .map_or(port, |s| Resolution::new(s.width, s.height)))
}

/// The v3 capture's resolution by name, refused as pydantic refuses it.
fn capture_resolution_v3(body: &Bytes) -> Result<Resolution, Response> {
    if body.is_empty() {
        return Err(unprocessable("missing", &["body"], "Field required"));
    }
    let value: Value = serde_json::from_slice(body)
        .map_err(|e| unprocessable("json_invalid", &["body"], &e.to_string()))?;
    if let Some(extra) = value
        .as_object()
        .and_then(|o| o.keys().find(|k| k.as_str() != "resolution"))
    {
        return Err(unprocessable(
            "extra_forbidden",
            &["body", extra.as_str()],
            "Extra inputs are not permitted",
        ));
    }
    let args: CaptureV3 = serde_json::from_value(value)
        .map_err(|e| unprocessable("model_attributes_type", &["body"], &e.to_string()))?;
    // The lores stream is no still on the real simulated camera: "main" or "full" only.
    match args.resolution.as_str() {
        "main" => Ok(Resolution::DOWNSAMPLED),
        "full" => Ok(Resolution::FULL),
        _ => Err(unprocessable(
            "literal_error",
            &["body", "resolution"],
            "Input should be 'main' or 'full'",
        )),
    }
}

fn jpeg(bytes: impl Into<Body>) -> Response {
    ([(header::CONTENT_TYPE, "image/jpeg")], bytes.into()).into_response()
}

/// How long LabThings 1.x waits for an action before answering it as a background one, s.
const V2_INLINE_WAIT_S: f64 = 1.0;

async fn ram_capture(
    State(d): State<Arc<Double>>,
    headers: axum::http::HeaderMap,
    body: Bytes,
) -> Response {
    d.answering().await;
    let res = match capture_resolution(&body) {
        Ok(r) => r,
        Err(e) => return e,
    };
    // LabThings 1.x returns the action's own JPEG response only to a client asking for
    // `image/jpeg`; otherwise it picks its JSON representation and fails on the response.
    let asks_jpeg = headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| v.contains("image/jpeg"));
    let sim = d.sim.clone();
    let capture = tokio::task::spawn_blocking(move || sim.capture_still(res));
    let inline = Duration::from_secs_f64(V2_INLINE_WAIT_S / d.sim.speed());
    match tokio::time::timeout(inline, capture).await {
        Ok(Ok(Ok(_))) if !asks_jpeg => (
            StatusCode::INTERNAL_SERVER_ERROR,
            axum::Json(json!({
                "code": 500,
                "message": "Object of type Response is not JSON serializable",
                "name": "TypeError",
            })),
        )
            .into_response(),
        Ok(Ok(Ok(bytes))) => jpeg(bytes),
        Ok(Ok(Err(e))) => bad_request(e.to_string()),
        Ok(Err(_)) => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
        // Too slow to answer inline: a background action, its image out of reach of JSON.
        Err(_) => {
            let (id, _) = d.start("ram-capture", json!({}));
            d.set(&id, "completed", Value::Null);
            d.created(&id)
        }
    }
}

/// Captures kept on the v2 double's "card" (the oldest forgotten beyond it).
const CAPTURES_KEPT: usize = 64;

/// v2 `capture` arguments beyond `CaptureArgs`'s.
#[derive(Debug, Default, Deserialize)]
struct CaptureToCardArgs {
    #[serde(default)]
    temporary: bool,
}

/// The v2 capture object: its id, name and links, as the official client reads them.
fn capture_object(d: &Double, id: &str) -> Value {
    let base = format!("http://{}/api/v2/captures/{id}", d.addr);
    let name = format!("{id}.jpeg");
    json!({
        "id": id,
        "name": name,
        "format": "jpeg",
        "tags": [],
        "annotations": {},
        "metadata": {"image": {"id": id, "name": name, "format": "jpeg"}},
        "links": {
            "self": {"href": base},
            "download": {"href": format!("{base}/download/{name}")},
        },
    })
}

/// `capture` writes a still to the card; LabThings 1.x answers 201 with the action (completed
/// if it ended within 1 s), its output the capture object.
async fn capture_v2(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let res = match capture_resolution(&body) {
        Ok(r) => r,
        Err(e) => return e,
    };
    let to_card: CaptureToCardArgs = serde_json::from_slice(&body).unwrap_or_default();
    let input = serde_json::from_slice(&body).unwrap_or(Value::Null);
    let (id, _) = d.start("camera/capture", input);
    let (dd, action) = (d.clone(), id.clone());
    let (done, finished) = tokio::sync::oneshot::channel();
    std::thread::spawn(move || {
        match dd.sim.capture_still(res).map(|b| server_exif(&b, res)) {
            Ok(bytes) => {
                let capture = uuid_v4();
                {
                    let mut cards = dd.captures.lock().unwrap_or_else(|p| p.into_inner());
                    if cards.len() >= CAPTURES_KEPT {
                        cards.remove(0);
                    }
                    cards.push((capture.clone(), Bytes::from(bytes)));
                }
                let mut object = capture_object(&dd, &capture);
                object["temporary"] = json!(to_card.temporary);
                dd.set(&action, "completed", object);
            }
            Err(e) => dd.fail(&action, e.to_string()),
        }
        let _ = done.send(());
    });
    let inline = Duration::from_secs_f64(V2_INLINE_WAIT_S / d.sim.speed());
    let _ = tokio::time::timeout(inline, finished).await;
    d.created(&id)
}

async fn list_captures(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    let ids: Vec<String> = {
        let cards = d.captures.lock().unwrap_or_else(|p| p.into_inner());
        cards.iter().map(|(c, _)| c.clone()).collect()
    };
    let list: Vec<Value> = ids.iter().map(|id| capture_object(&d, id)).collect();
    axum::Json(list).into_response()
}

fn card(d: &Double, id: &str) -> Option<Bytes> {
    let cards = d.captures.lock().unwrap_or_else(|p| p.into_inner());
    cards.iter().find(|(c, _)| c == id).map(|(_, b)| b.clone())
}

async fn capture_record(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    match card(&d, &id) {
        Some(_) => axum::Json(capture_object(&d, &id)).into_response(),
        None => not_found(d.api, &id),
    }
}

async fn download_capture(
    State(d): State<Arc<Double>>,
    Path((id, _name)): Path<(String, String)>,
) -> Response {
    d.answering().await;
    match card(&d, &id) {
        Some(bytes) => jpeg(bytes),
        None => not_found(d.api, &id),
    }
}

async fn delete_capture(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    let mut cards = d.captures.lock().unwrap_or_else(|p| p.into_inner());
    match cards.iter().position(|(c, _)| *c == id) {
        Some(i) => {
            cards.remove(i);
            axum::Json(json!({"id": id})).into_response()
        }
        None => not_found(d.api, &id),
    }
}

/// A still as the server stores it: with its own metadata in an EXIF UserComment, which the
/// agent must replace, not add to.
fn server_exif(jpeg: &[u8], res: Resolution) -> Vec<u8> {
    let metadata = json!({
        "instrument": {"name": "OpenFlexure Microscope (bloodscan double)"},
        "image": {"format": "JPEG", "width": res.width, "height": res.height},
    });
    with_user_comment(jpeg, &metadata).unwrap_or_else(|_| jpeg.to_vec())
}

/// Keeps `bytes` as a blob; its absolute link.
fn keep_blob(d: &Double, bytes: Bytes) -> Value {
    let blob = uuid_v4();
    let mut blobs = d.blobs.lock().unwrap_or_else(|p| p.into_inner());
    if blobs.len() >= BLOBS_KEPT {
        blobs.remove(0);
    }
    blobs.push((blob.clone(), bytes));
    json!({"href": format!("http://{}/blob/{blob}", d.addr), "media_type": "image/jpeg"})
}

async fn capture_jpeg(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let res = match capture_resolution_v3(&body) {
        Ok(r) => r,
        Err(e) => return e,
    };
    let input = serde_json::from_slice(&body).unwrap_or(Value::Null);
    let (id, _) = d.start("/camera/capture_jpeg", input);
    let reply = d.created(&id);
    let (dd, action) = (d.clone(), id.clone());
    std::thread::spawn(move || {
        dd.set(&action, "running", Value::Null);
        match dd.sim.capture_still(res).map(|b| server_exif(&b, res)) {
            Ok(bytes) => {
                let link = keep_blob(&dd, Bytes::from(bytes));
                dd.set(&action, "completed", link);
            }
            Err(e) => dd.fail(&action, e.to_string()),
        }
    });
    reply
}

/// `grab_jpeg`: the camera's next frame of the stream, as a blob, timed when it was taken.
async fn grab_jpeg(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let input: Value = if body.is_empty() {
        return unprocessable("missing", &["body"], "Field required");
    } else {
        match serde_json::from_slice(&body) {
            Ok(v) => v,
            Err(e) => return unprocessable("json_invalid", &["body"], &e.to_string()),
        }
    };
    let (id, _) = d.start("/camera/grab_jpeg", input);
    d.set(&id, "running", Value::Null);
    let mut frames = d.camera();
    let (dd, action) = (d.clone(), id.clone());
    tokio::spawn(async move {
        match next_frame(&mut frames).await {
            Some(f) => {
                let link = keep_blob(&dd, f.jpeg);
                dd.set(&action, "completed", link);
                // The framework stamps the end when the grab returns: the frame's own time.
                let mut actions = dd.actions.lock().unwrap_or_else(|p| p.into_inner());
                if let Some(a) = actions.get_mut(&action) {
                    a.completed_unix_s = Some(f.taken_unix_s.max(a.requested_unix_s));
                }
            }
            None => dd.fail(&action, "the stream stopped".into()),
        }
    });
    d.created(&id)
}

async fn blob(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    d.answering().await;
    let blobs = d.blobs.lock().unwrap_or_else(|p| p.into_inner());
    match blobs.iter().find(|(b, _)| *b == id) {
        Some((_, bytes)) => jpeg(bytes.clone()),
        None => not_found(d.api, &id),
    }
}

async fn snapshot(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    match next_frame(&mut d.camera()).await {
        Some(f) => jpeg(f.jpeg),
        None => StatusCode::INTERNAL_SERVER_ERROR.into_response(),
    }
}

/// The MJPEG stream: every new frame of the one camera, until the client goes away (a slow
/// client skips frames, as from the server's ring buffer).
async fn stream(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    let frames = d.camera();
    let api = d.api;
    let body = futures_util::stream::unfold(frames, move |mut rx| async move {
        let frame = next_frame(&mut rx).await?;
        let part = match api {
            // OpenFlexure's v2 stream writes no Content-Length either.
            ApiVersion::V2 => encode_part_without_length("frame", &frame.jpeg),
            ApiVersion::V3 => encode_part_without_length("frame", &frame.jpeg),
        };
        Some((Ok::<_, std::convert::Infallible>(Bytes::from(part)), rx))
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

/// The v2 API's root: what the official client reads to know it is connected.
async fn root_v2(State(d): State<Arc<Double>>) -> Response {
    let base = format!("http://{}/api/v2", d.addr);
    axum::Json(json!({
        "title": "OpenFlexure Microscope (bloodscan double)",
        "links": {
            "actions": {"href": format!("{base}/actions/")},
            "extensions": {"href": format!("{base}/extensions/")},
            "instrument": {"href": format!("{base}/instrument/")},
        }
    }))
    .into_response()
}

/// The v2 extensions: none (the double serves the stage, camera and streams only).
async fn extensions_v2() -> Response {
    axum::Json(json!([])).into_response()
}

/// `set_zero_position`: the current position becomes zero; the stage does not move.
async fn set_zero_position(State(d): State<Arc<Double>>) -> Response {
    d.answering().await;
    let (id, _) = d.start("/stage/set_zero_position", json!({}));
    let sim = d.sim.clone();
    let here = blocking(move || sim.position()).await.unwrap_or_default();
    *d.zero.lock().unwrap_or_else(|p| p.into_inner()) = here;
    *d.settled.lock().unwrap_or_else(|p| p.into_inner()) = Some(here);
    d.set(&id, "running", Value::Null);
    d.set(&id, "completed", Value::Null);
    d.created(&id)
}

async fn axis_names() -> Response {
    axum::Json(json!(["x", "y", "z"])).into_response()
}

/// `grab_jpeg_size`: the size of the stream's next frame, bytes.
async fn grab_jpeg_size(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let input: Value = serde_json::from_slice(&body).unwrap_or(json!({}));
    let (id, _) = d.start("/camera/grab_jpeg_size", input);
    d.set(&id, "running", Value::Null);
    let mut frames = d.camera();
    let (dd, action) = (d.clone(), id.clone());
    tokio::spawn(async move {
        match next_frame(&mut frames).await {
            Some(f) => dd.set(&action, "completed", json!(f.jpeg.len())),
            None => dd.fail(&action, "the stream stopped".into()),
        }
    });
    d.created(&id)
}

async fn invocations(State(d): State<Arc<Double>>) -> Response {
    let actions = d.actions.lock().unwrap_or_else(|p| p.into_inner());
    let mut all: Vec<(&String, &Action)> = actions.iter().collect();
    all.sort_by(|a, b| a.1.requested_unix_s.total_cmp(&b.1.requested_unix_s));
    let list: Vec<Value> = all.into_iter().map(|(id, a)| d.describe(id, a)).collect();
    axum::Json(list).into_response()
}

/// An invocation's output: a blob's bytes, anything else as JSON; 503 before it has one.
async fn invocation_output(State(d): State<Arc<Double>>, Path(id): Path<String>) -> Response {
    if !is_uuid(&id) {
        return not_a_uuid(&id);
    }
    let output = {
        let actions = d.actions.lock().unwrap_or_else(|p| p.into_inner());
        match actions.get(&id) {
            Some(a) if a.status == "completed" => a.output.clone(),
            Some(_) => {
                return (
                    StatusCode::SERVICE_UNAVAILABLE,
                    axum::Json(json!({"detail": "Invocation has not yet completed."})),
                )
                    .into_response();
            }
            None => return not_found(d.api, &id),
        }
    };
    let blob_id = output
        .get("href")
        .and_then(Value::as_str)
        .and_then(|h| h.rsplit('/').next())
        .map(str::to_owned);
    match blob_id {
        Some(b) => blob(State(d), Path(b)).await,
        None => axum::Json(output).into_response(),
    }
}

/// A Thing Description's affordance forms for `path`.
fn forms(path: &str, op: &str) -> Value {
    json!([{"href": path, "op": [op]}])
}

/// The stage Thing's description, in the shape LabThings-FastAPI writes it.
fn stage_description() -> Value {
    let axis_move = |name: &str, description: &str| {
        json!({
            "description": description,
            "title": description,
            "forms": forms(&format!("/stage/{name}"), "invokeaction"),
            "input": {
                "title": format!("{name}_input"),
                "type": "object",
                "properties": {
                    "block_cancellation": {"title": "Block Cancellation", "default": false, "type": "boolean"}
                }
            },
            "output": {"title": format!("{name}_output")}
        })
    };
    json!({
        "title": "Stage",
        "properties": {
            "axis_names": {
                "description": "The names of the stage's axes, in order.",
                "title": "The names of the stage's axes, in order.",
                "type": "array",
                "items": {"type": "string"},
                "forms": forms("/stage/axis_names", "readproperty"),
            },
            "moving": {
                "description": "Whether the stage is in motion",
                "title": "moving",
                "type": "boolean",
                "forms": forms("/stage/moving", "readproperty"),
            },
            "position": {
                "description": "Current position of the stage",
                "title": "position",
                "type": "object",
                "forms": forms("/stage/position", "readproperty"),
            },
        },
        "actions": {
            "move_absolute": axis_move("move_absolute", "Make an absolute move. Keyword arguments should be axis names."),
            "move_relative": axis_move("move_relative", "Make a relative move. Keyword arguments should be axis names."),
            "set_zero_position": {
                "description": "Make the current position zero in all axes",
                "title": "Make the current position zero in all axes",
                "forms": forms("/stage/set_zero_position", "invokeaction"),
                "input": {"title": "set_zero_position_input", "type": "object", "properties": {}},
                "output": {"title": "set_zero_position_output"}
            }
        }
    })
}

/// The camera Thing's description, in the shape LabThings-FastAPI writes it.
fn camera_description() -> Value {
    let blob_output = |name: &str| {
        json!({
            "title": format!("{name}_output"),
            "type": "object",
            "properties": {
                "href": {"title": "Href", "type": "string"},
                "media_type": {"title": "Media Type", "default": "image/jpeg", "type": "string"}
            },
            "required": ["href"]
        })
    };
    let stream_input = |name: &str| {
        json!({
            "title": format!("{name}_input"),
            "type": "object",
            "properties": {
                "stream_name": {"title": "Stream Name", "enum": ["main", "lores"], "default": "main", "type": "string"}
            }
        })
    };
    json!({
        "title": "Camera",
        "properties": {},
        "actions": {
            "capture_jpeg": {
                "description": "Acquire one image from the camera and return as a JPEG blob",
                "title": "Acquire one image from the camera and return as a JPEG blob",
                "forms": forms("/camera/capture_jpeg", "invokeaction"),
                "input": {
                    "title": "capture_jpeg_input",
                    "type": "object",
                    "properties": {
                        "resolution": {"title": "Resolution", "enum": ["main", "full"], "default": "main", "type": "string"}
                    }
                },
                "output": blob_output("capture_jpeg"),
            },
            "grab_jpeg": {
                "description": "The next frame of the preview stream, as a blob.",
                "title": "The next frame of the preview stream, as a blob.",
                "forms": forms("/camera/grab_jpeg", "invokeaction"),
                "input": stream_input("grab_jpeg"),
                "output": blob_output("grab_jpeg"),
            },
            "grab_jpeg_size": {
                "description": "The size of the next frame of the preview stream.",
                "title": "The size of the next frame of the preview stream.",
                "forms": forms("/camera/grab_jpeg_size", "invokeaction"),
                "input": stream_input("grab_jpeg_size"),
                "output": {"title": "grab_jpeg_size_output", "type": "integer"},
            }
        }
    })
}

/// The v3 server's stub route list for OpenFlexure Connect: three v2 routes, GET only.
async fn legacy_routes() -> Response {
    let mut routes = serde_json::Map::new();
    for url in [
        "/api/v2/",
        "/api/v2/streams/snapshot",
        "/api/v2/instrument/settings/name",
    ] {
        routes.insert(url.into(), json!({"url": url, "methods": ["GET"]}));
    }
    axum::Json(Value::Object(routes)).into_response()
}

/// The v3 server's stub microscope name (its host name there).
async fn legacy_name() -> Response {
    axum::Json(json!("bloodscan-double")).into_response()
}

/// A minimal OpenAPI document of the routes served (FastAPI serves one at `/openapi.json`).
async fn openapi_v3() -> Response {
    let post = json!({"post": {"responses": {"201": {"description": "Invocation started"}}}});
    let get = json!({"get": {"responses": {"200": {"description": "OK"}}}});
    let mut paths = serde_json::Map::new();
    for p in [
        "/stage/position",
        "/stage/moving",
        "/stage/axis_names",
        "/stage/",
        "/camera/",
        "/autofocus/",
    ] {
        paths.insert(p.into(), get.clone());
    }
    for p in [
        "/stage/move_absolute",
        "/stage/move_relative",
        "/stage/set_zero_position",
        "/camera/capture_jpeg",
        "/camera/grab_jpeg",
        "/camera/grab_jpeg_size",
        "/autofocus/fast_autofocus",
    ] {
        paths.insert(p.into(), post.clone());
    }
    for p in [
        "/camera/lores_mjpeg_stream",
        "/camera/mjpeg_stream",
        "/action_invocations",
        "/action_invocations/{id}",
        "/action_invocations/{id}/output",
        "/blob/{id}",
        "/things/",
        "/thing_descriptions/",
        "/routes",
        "/api/v2/streams/snapshot",
        "/api/v2/instrument/settings/name",
    ] {
        paths.insert(p.into(), get.clone());
    }
    axum::Json(json!({
        "openapi": "3.1.0",
        "info": {"title": "OpenFlexure Microscope (bloodscan double)", "version": "0.0.10"},
        "paths": paths,
    }))
    .into_response()
}

async fn stage_td() -> Response {
    axum::Json(stage_description()).into_response()
}

async fn camera_td() -> Response {
    axum::Json(camera_description()).into_response()
}

async fn thing_descriptions() -> Response {
    axum::Json(json!({
        "/stage/": stage_description(),
        "/camera/": camera_description(),
        "/autofocus/": autofocus_description(),
    }))
    .into_response()
}

async fn things(State(d): State<Arc<Double>>) -> Response {
    axum::Json(json!({
        "/stage/": format!("http://{}/stage/", d.addr),
        "/camera/": format!("http://{}/camera/", d.addr),
        "/autofocus/": format!("http://{}/autofocus/", d.addr),
    }))
    .into_response()
}

/// `fast_autofocus` arguments (the autofocus Thing's only required knob).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FastAutofocusArgs {
    #[serde(default = "default_autofocus_dz")]
    dz: i64,
}

fn default_autofocus_dz() -> i64 {
    2000
}

/// Drives z to `z_steps` and waits, noting the settled position (the server's only position
/// update); the end, or none if cancelled.
fn drive_z(d: &Double, z_steps: i64, cancel: &AtomicBool) -> Option<Steps3> {
    let here = d.sim.position();
    d.sim
        .start_move_to(Steps3::new(here.x_steps, here.y_steps, z_steps))
        .ok()?;
    let end = d
        .sim
        .wait_until_stopped(&|| cancel.load(Ordering::SeqCst) || d.hung_up.load(Ordering::SeqCst));
    let end = if cancel.load(Ordering::SeqCst) {
        d.sim.stop()
    } else {
        end
    };
    *d.settled.lock().unwrap_or_else(|p| p.into_inner()) = Some(end);
    (!cancel.load(Ordering::SeqCst)).then_some(end)
}

/// OpenFlexure's `fast_autofocus`: down dz/2, sweep up dz recording every stream frame's size
/// and time, down dz again, then up to the biggest frame's z (interpolated in time over the
/// sweep), so the last approach is from below. Returns what the server returns.
async fn fast_autofocus(State(d): State<Arc<Double>>, body: Bytes) -> Response {
    d.answering().await;
    let args: FastAutofocusArgs = if body.is_empty() {
        FastAutofocusArgs {
            dz: default_autofocus_dz(),
        }
    } else {
        match serde_json::from_slice(&body) {
            Ok(a) => a,
            Err(e) => return unprocessable("extra_forbidden", &["body"], &e.to_string()),
        }
    };
    let input = serde_json::from_slice(&body).unwrap_or(json!({}));
    let (id, cancel) = d.start("/autofocus/fast_autofocus", input);
    let reply = d.created(&id);
    let mut frames = d.camera();
    let (dd, action) = (d.clone(), id.clone());
    std::thread::spawn(move || {
        dd.set(&action, "running", Value::Null);
        let start = dd.sim.position().z_steps;
        let bottom = start - args.dz / 2;
        let Some(_) = drive_z(&dd, bottom, &cancel) else {
            return dd.set(&action, "cancelled", Value::Null);
        };
        let (mut jpeg_times, mut jpeg_sizes) = (Vec::new(), Vec::new());
        let t0 = unix_now_s();
        let sweep = Steps3::new(0, 0, bottom + args.dz);
        let here = dd.sim.position();
        if dd
            .sim
            .start_move_to(Steps3::new(here.x_steps, here.y_steps, sweep.z_steps))
            .is_err()
        {
            return dd.fail(&action, "the sweep could not start".into());
        }
        frames.mark_unchanged();
        while dd.sim.is_moving() && !cancel.load(Ordering::SeqCst) {
            if frames.has_changed().unwrap_or(false)
                && let Some(f) = frames.borrow_and_update().clone()
            {
                jpeg_times.push(f.taken_unix_s);
                jpeg_sizes.push(f.jpeg.len());
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let t1 = unix_now_s();
        let top = dd.sim.position();
        *dd.settled.lock().unwrap_or_else(|p| p.into_inner()) = Some(top);
        if cancel.load(Ordering::SeqCst) {
            dd.sim.stop();
            return dd.set(&action, "cancelled", Value::Null);
        }
        let Some(best) = jpeg_sizes
            .iter()
            .enumerate()
            .max_by_key(|&(_, size)| *size)
            .map(|(i, _)| i)
        else {
            return dd.fail(&action, "no frames arrived during the sweep".into());
        };
        let fraction = ((jpeg_times[best] - t0) / (t1 - t0).max(1e-9)).clamp(0.0, 1.0);
        let peak = bottom + (fraction * args.dz as f64).round() as i64;
        if drive_z(&dd, top.z_steps - args.dz, &cancel).is_none()
            || drive_z(&dd, peak, &cancel).is_none()
        {
            return dd.set(&action, "cancelled", Value::Null);
        }
        dd.set(
            &action,
            "completed",
            json!({
                "jpeg_times": jpeg_times,
                "jpeg_sizes": jpeg_sizes,
                "stage_times": [t0, t1],
                "stage_positions": [bottom, top.z_steps],
            }),
        );
    });
    reply
}

/// The autofocus Thing's description, in the shape LabThings-FastAPI writes it.
fn autofocus_description() -> Value {
    json!({
        "title": "Autofocus",
        "properties": {},
        "actions": {
            "fast_autofocus": {
                "description": "Sweep z through dz while recording the stream's JPEG sizes, then move to the sharpest.",
                "title": "Sweep z through dz while recording the stream's JPEG sizes, then move to the sharpest.",
                "forms": forms("/autofocus/fast_autofocus", "invokeaction"),
                "input": {
                    "title": "fast_autofocus_input",
                    "type": "object",
                    "properties": {"dz": {"title": "Dz", "default": 2000, "type": "integer"}}
                },
                "output": {"title": "fast_autofocus_output", "type": "object"}
            }
        }
    })
}

async fn autofocus_td() -> Response {
    axum::Json(autofocus_description()).into_response()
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
