//! The v3 double is held to what LabThings-FastAPI 0.0.10 does (as the OpenFlexure v3 server
//! runs it), one test per behaviour a kinder double once hid, over real HTTP.

#![cfg(unix)]
// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use bloodscan_microscope::hardware::mjpeg::{MjpegParser, boundary_of};
use bloodscan_microscope::hardware::openflexure::ApiVersion;
use bloodscan_microscope::hardware::{RealClock, Stage, Steps3, Travel};
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::fault::Fault;
use bloodscan_sim::openflexure_double::{self, Running};
use bloodscan_sim::realtime::RealtimeSim;
use bloodscan_sim::scenario::Scenario;
use reqwest::blocking::Client;
use serde_json::{Value, json};

fn double() -> (Running, Client, RealtimeSim) {
    let mut scenario = Scenario::default_blood();
    scenario.seed = 11;
    let sim = RealtimeSim::new(SimMicroscope::new(scenario), 4.0).unwrap();
    let served = openflexure_double::spawn(
        sim.clone(),
        ApiVersion::V3,
        Fault::None,
        ([127, 0, 0, 1], 0).into(),
    )
    .unwrap();
    let http = Client::builder()
        .timeout(Duration::from_secs(10))
        .build()
        .unwrap();
    (served, http, sim)
}

fn post(http: &Client, url: String, body: &Value) -> (u16, Value) {
    let r = http.post(url).json(body).send().unwrap();
    let status = r.status().as_u16();
    (status, r.json().unwrap_or(Value::Null))
}

/// Polls an invocation by its (absolute) href until it has finished.
fn finish(http: &Client, href: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let inv: Value = http.get(href).send().unwrap().json().unwrap();
        if matches!(
            inv["status"].as_str(),
            Some("completed" | "error" | "cancelled")
        ) {
            return inv;
        }
        assert!(Instant::now() < deadline, "{inv}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn capture_takes_resolution_and_wait_only() {
    let (d, http, _) = double();
    let url = format!("{}/camera/capture_jpeg", d.url());
    let (status, body) = post(
        &http,
        url.clone(),
        &json!({"resize": {"width": 832, "height": 624}}),
    );
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["detail"][0]["type"], "extra_forbidden", "{body}");
    let r = http.post(&url).send().unwrap();
    assert_eq!(r.status().as_u16(), 422, "an empty body");
    let (status, body) = post(&http, url.clone(), &json!({"resolution": "medium"}));
    assert_eq!(
        (status, body["detail"][0]["type"].as_str()),
        (422, Some("literal_error"))
    );
    // OpenFlexure's simulated camera refuses `wait` and the lores stream as a still.
    let (status, body) = post(
        &http,
        url.clone(),
        &json!({"resolution": "main", "wait": 0.1}),
    );
    assert_eq!(
        (status, body["detail"][0]["type"].as_str()),
        (422, Some("extra_forbidden"))
    );
    let (status, body) = post(&http, url.clone(), &json!({"resolution": "lores"}));
    assert_eq!(
        (status, body["detail"][0]["msg"].as_str()),
        (422, Some("Input should be 'main' or 'full'"))
    );
    let (status, inv) = post(&http, url, &json!({"resolution": "main"}));
    assert_eq!(status, 201);
    let done = finish(&http, inv["href"].as_str().unwrap());
    let blob = done["output"]["href"].as_str().unwrap();
    assert!(blob.starts_with("http://127.0.0.1:"), "absolute: {blob}");
    let jpeg = http.get(blob).send().unwrap().bytes().unwrap();
    assert!(jpeg.starts_with(&[0xff, 0xd8]));
    // The server writes its own metadata into the still's EXIF, as OpenFlexure does.
    assert!(
        jpeg.windows(6).any(|w| w == b"Exif\0\0"),
        "no EXIF segment in the server's still"
    );
}

#[test]
fn invocations_are_described_as_labthings_describes_them() {
    let (d, http, _) = double();
    let (status, inv) = post(
        &http,
        format!("{}/stage/move_relative", d.url()),
        &json!({"z": 200}),
    );
    assert_eq!(status, 201);
    assert_eq!(
        inv["status"], "pending",
        "LabThings answers before the action starts"
    );
    assert_eq!(inv["action"], "/stage/move_relative");
    assert_eq!(inv["input"], json!({"z": 200}));
    let id = inv["id"].as_str().unwrap();
    assert_eq!(id.len(), 36, "a UUID: {id}");
    let href = inv["href"].as_str().unwrap();
    assert_eq!(href, format!("{}/action_invocations/{id}", d.url()));
    assert_eq!(inv["links"][0], json!({"rel": "self", "href": href}));
    assert!(inv["timeRequested"].is_string() && inv["timeCompleted"].is_null());
    let done = finish(&http, href);
    assert_eq!(done["status"], "completed");
    for key in ["timeRequested", "timeStarted", "timeCompleted"] {
        let t = done[key].as_str().unwrap_or_default();
        // Naive local time, as Python's datetime.now() writes it.
        assert!(
            t.len() == 26 && t.as_bytes()[10] == b'T' && !t.ends_with('Z'),
            "{key}: {t}"
        );
    }
}

#[test]
fn ids_that_are_no_uuid_or_unknown_are_refused_as_fastapi_does() {
    let (d, http, _) = double();
    let r = http
        .get(format!("{}/action_invocations/00000001", d.url()))
        .send()
        .unwrap();
    assert_eq!(r.status().as_u16(), 422);
    let r = http
        .get(format!(
            "{}/action_invocations/{}",
            d.url(),
            "0f0e0d0c-0b0a-4908-8706-050403020100"
        ))
        .send()
        .unwrap();
    assert_eq!(r.status().as_u16(), 404);
    let body: Value = r.json().unwrap();
    assert!(
        body["detail"]
            .as_str()
            .unwrap()
            .contains("No action invocation")
    );
}

#[test]
fn a_failed_action_has_a_null_output_and_its_message_in_the_log() {
    let (d, http, _) = double();
    // Far beyond the simulated stage's travel: the action runs and fails.
    let (_, inv) = post(
        &http,
        format!("{}/stage/move_absolute", d.url()),
        &json!({"z": 900_000}),
    );
    let done = finish(&http, inv["href"].as_str().unwrap());
    assert_eq!(done["status"], "error");
    assert!(done["output"].is_null());
    let log = &done["log"][0];
    assert_eq!(log["levelname"], "ERROR");
    assert!(
        !log["message"].as_str().unwrap_or_default().is_empty(),
        "{done}"
    );
}

#[test]
fn cancelling_answers_null_while_running_and_503_once_finished() {
    let (d, http, sim) = double();
    let (_, inv) = post(
        &http,
        format!("{}/stage/move_relative", d.url()),
        &json!({"z": -30_000}),
    );
    let href = inv["href"].as_str().unwrap().to_string();
    std::thread::sleep(Duration::from_millis(100));
    let r = http.delete(&href).send().unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(r.json::<Value>().unwrap(), Value::Null);
    let done = finish(&http, &href);
    assert_eq!(done["status"], "cancelled");
    assert!(!sim.is_moving(), "the stage stops where it is");
    let r = http.delete(&href).send().unwrap();
    assert_eq!(r.status().as_u16(), 503);
}

#[test]
fn a_move_names_only_the_axes_it_moves_and_the_position_changes_at_its_end() {
    let (d, http, _) = double();
    let position = || -> Steps3 {
        let p: Value = http
            .get(format!("{}/stage/position", d.url()))
            .send()
            .unwrap()
            .json()
            .unwrap();
        Steps3::new(
            p["x"].as_i64().unwrap(),
            p["y"].as_i64().unwrap(),
            p["z"].as_i64().unwrap(),
        )
    };
    let (_, inv) = post(
        &http,
        format!("{}/stage/move_absolute", d.url()),
        &json!({"x": 300, "y": -200}),
    );
    finish(&http, inv["href"].as_str().unwrap());
    assert_eq!(position(), Steps3::new(300, -200, 0));
    let (_, inv) = post(
        &http,
        format!("{}/stage/move_absolute", d.url()),
        &json!({"z": -4000}),
    );
    std::thread::sleep(Duration::from_millis(60));
    assert_eq!(
        position(),
        Steps3::new(300, -200, 0),
        "unchanged until the move ends"
    );
    finish(&http, inv["href"].as_str().unwrap());
    assert_eq!(
        position(),
        Steps3::new(300, -200, -4000),
        "x and y stay where they were"
    );
}

#[test]
fn two_moves_at_once_end_in_the_wrong_place() {
    let (d, http, _) = double();
    let url = format!("{}/stage/move_relative", d.url());
    let (_, first) = post(&http, url.clone(), &json!({"z": -4000}));
    std::thread::sleep(Duration::from_millis(50));
    let (_, second) = post(&http, url, &json!({"z": -1000}));
    finish(&http, first["href"].as_str().unwrap());
    finish(&http, second["href"].as_str().unwrap());
    let p: Value = http
        .get(format!("{}/stage/position", d.url()))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_ne!(p["z"], -5000, "overlapping moves do not add up: {p}");
}

#[test]
fn stream_parts_carry_no_length_and_grab_jpeg_hands_back_a_frame_of_the_stream() {
    let (d, http, _) = double();
    let mut r = Client::new()
        .get(format!("{}/camera/lores_mjpeg_stream", d.url()))
        .send()
        .unwrap();
    let boundary = boundary_of(r.headers()["content-type"].to_str().unwrap()).unwrap();
    let (grab_http, url) = (http.clone(), format!("{}/camera/grab_jpeg", d.url()));
    let grab = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(200));
        let (status, inv) = post(&grab_http, url, &json!({"stream_name": "lores"}));
        assert_eq!(status, 201);
        let done = finish(&grab_http, inv["href"].as_str().unwrap());
        let blob = done["output"]["href"].as_str().unwrap().to_string();
        grab_http
            .get(blob)
            .send()
            .unwrap()
            .bytes()
            .unwrap()
            .to_vec()
    });
    let (mut raw, mut frames) = (Vec::new(), Vec::new());
    let mut parser = MjpegParser::new(&boundary);
    let mut chunk = [0u8; 16 * 1024];
    let deadline = Instant::now() + Duration::from_secs(5);
    // Read for a second: the grab lands in the middle of it.
    let deadline = deadline.min(Instant::now() + Duration::from_secs(1));
    while Instant::now() < deadline {
        let n = std::io::Read::read(&mut r, &mut chunk).unwrap();
        raw.extend_from_slice(&chunk[..n]);
        parser.push(&chunk[..n]);
        while let Some(f) = parser.next_frame().unwrap() {
            frames.push(f);
        }
    }
    let head = String::from_utf8_lossy(&raw[..raw.len().min(200)]).to_ascii_lowercase();
    assert!(!head.contains("content-length"), "{head}");
    let grabbed = grab.join().unwrap();
    assert!(
        frames.contains(&grabbed),
        "the grabbed frame is one the stream sent"
    );
}

#[test]
fn the_backend_times_moves_by_the_servers_own_timestamps() {
    let (d, _, _) = double();
    let of =
        bloodscan_microscope::hardware::openflexure::OpenFlexure::connect(&d.url(), None).unwrap();
    let clock = RealClock::default();
    let travel = Travel {
        min: Steps3::new(-60_000, -60_000, -30_000),
        max: Steps3::new(60_000, 60_000, 30_000),
    };
    let mut stage = of.stage(travel, clock.clone());
    let before_s = bloodscan_microscope::hardware::Clock::now_s(&clock);
    stage.start_move_to(Steps3::z(-3000)).unwrap();
    // Polled slowly, as a sweep polls between preview frames.
    while stage.is_moving().unwrap() {
        std::thread::sleep(Duration::from_millis(150));
    }
    let after_s = bloodscan_microscope::hardware::Clock::now_s(&clock);
    let (started_s, ended_s) = stage.last_move_span_s().expect("the server timed the move");
    // The server's clock is an hour off ours and naive; the span still lands inside our own
    // observation, and ends before the slow poll noticed it.
    assert!(
        before_s <= started_s + 0.05 && ended_s <= after_s + 0.05,
        "{before_s} {started_s} {ended_s} {after_s}"
    );
    assert!(ended_s > started_s);
    assert!(
        after_s - ended_s > 0.0,
        "a slow poll sees the end late; the server's stamp does not"
    );
}

#[test]
fn the_framework_routes_a_client_looks_for_are_served() {
    let (d, http, _) = double();
    for path in [
        "/openapi.json",
        "/things/",
        "/thing_descriptions/",
        "/stage/",
        "/camera/",
        "/autofocus/",
        "/action_invocations",
    ] {
        let r = http.get(format!("{}{path}", d.url())).send().unwrap();
        assert_eq!(r.status().as_u16(), 200, "{path}");
        assert!(r.json::<Value>().is_ok(), "{path}");
    }
    let doc: Value = http
        .get(format!("{}/openapi.json", d.url()))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert!(doc["paths"]["/camera/capture_jpeg"]["post"].is_object());
}

#[test]
fn the_v2_stubs_for_openflexure_connect_are_served_and_the_backend_still_speaks_v3() {
    use bloodscan_microscope::hardware::openflexure::OpenFlexure;
    let (d, http, _) = double();
    let routes: Value = http
        .get(format!("{}/routes", d.url()))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(
        routes["/api/v2/streams/snapshot"]["methods"],
        json!(["GET"])
    );
    let snapshot = http
        .get(format!("{}/api/v2/streams/snapshot", d.url()))
        .send()
        .unwrap();
    assert_eq!(snapshot.status().as_u16(), 200);
    assert!(snapshot.bytes().unwrap().starts_with(&[0xff, 0xd8]));
    let name: Value = http
        .get(format!("{}/api/v2/instrument/settings/name", d.url()))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert!(name.is_string(), "{name}");
    // Only the stubs: the v2 stage is not there, and the backend is not fooled.
    let v2 = http
        .get(format!(
            "{}/api/v2/instrument/state/stage/position",
            d.url()
        ))
        .send()
        .unwrap();
    assert_eq!(v2.status().as_u16(), 404);
    let of = OpenFlexure::connect(&d.url(), None).unwrap();
    assert_eq!(of.api(), ApiVersion::V3);
}

#[test]
fn fast_autofocus_sweeps_the_stream_and_ends_near_focus_approached_from_below() {
    let (d, http, sim) = double();
    // Start 300 steps above focus, inside the 2,000-step sweep.
    let here = sim.position();
    sim.start_move_to(Steps3::new(here.x_steps, here.y_steps, here.z_steps + 300))
        .unwrap();
    sim.wait_until_stopped(&|| false);
    let (status, inv) = post(
        &http,
        format!("{}/autofocus/fast_autofocus", d.url()),
        &json!({"dz": 2000}),
    );
    assert_eq!(status, 201, "{inv}");
    let done = finish(&http, inv["href"].as_str().unwrap());
    assert_eq!(done["status"], "completed", "{done}");
    let sizes = done["output"]["jpeg_sizes"].as_array().unwrap();
    assert!(sizes.len() >= 5, "frames recorded during the sweep: {done}");
    assert_eq!(
        done["output"]["stage_positions"][1].as_i64().unwrap()
            - done["output"]["stage_positions"][0].as_i64().unwrap(),
        2000
    );
    // It ends at the z its own record puts the biggest frame at (time-interpolated over the
    // sweep, as the server does), reached from below.
    let out = &done["output"];
    let times: Vec<f64> = out["jpeg_times"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_f64().unwrap())
        .collect();
    let best = (0..sizes.len())
        .max_by_key(|&i| sizes[i].as_u64().unwrap())
        .unwrap();
    let (t0, t1) = (
        out["stage_times"][0].as_f64().unwrap(),
        out["stage_times"][1].as_f64().unwrap(),
    );
    let bottom = out["stage_positions"][0].as_i64().unwrap();
    let peak = bottom + ((times[best] - t0) / (t1 - t0) * 2000.0).round() as i64;
    let position: Value = http
        .get(format!("{}/stage/position", d.url()))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert!(
        (position["z"].as_i64().unwrap() - peak).abs() <= 1,
        "{position} vs {peak}"
    );
    // Coarse (one frame is ~6 µm of z, and the stream's lag goes uncorrected, as the paper
    // found), but nearer focus than it started.
    let started_um = 300.0 * sim.truth().step_um()[2];
    let off_um = sim.truth().defocus_um().abs();
    eprintln!(
        "fast_autofocus: {} frames, ended {off_um:.2} µm from focus (started {started_um:.1} µm)",
        sizes.len()
    );
    assert!(off_um < started_um, "{off_um} µm from focus");
    let (status, refused) = post(
        &http,
        format!("{}/autofocus/fast_autofocus", d.url()),
        &json!({"dz": 2000, "backlash": 1}),
    );
    assert_eq!(status, 422, "{refused}");
}
