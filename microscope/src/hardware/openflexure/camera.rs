//! The camera through an OpenFlexure server: stills by resolution name, and the MJPEG preview on
//! a reader thread, frames stamped on arrival less the latency measured with `grab_jpeg`.
//!
//! The stream is opened, and its latency measured, when the camera is built: before any move,
//! so no sweep spends its frames on the measurement. The reader keeps every frame's arrival, so
//! the camera can say the rate the stream gives now (it falls with defocus and load).

// The connection's imports and helpers, shared by its parts.
#[allow(clippy::wildcard_imports)]
use super::*;

/// Frames read by the stream thread, newest last.
#[derive(Debug, Default)]
struct FrameBuffer {
    frames: VecDeque<PreviewFrame>,
    /// Arrival times of the last [`RATE_FRAMES`] frames on the camera's clock, read or not.
    arrivals: VecDeque<f64>,
    error: Option<String>,
}

/// Frames the stream's rate is measured over.
const RATE_FRAMES: usize = 8;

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

impl OpenFlexure {
    /// The camera; preview frames are stamped on `clock`. The stream opens now and, on v3, its
    /// latency is measured now (a few frames' time), so the first sweep gets every frame.
    pub fn camera(&self, clock: RealClock) -> OpenFlexureCamera {
        let shared = Arc::new(StreamShared {
            buffer: Mutex::new(FrameBuffer::default()),
            arrived: Condvar::new(),
            stop: AtomicBool::new(false),
            latency_s: AtomicU64::new(0.0f64.to_bits()),
        });
        let (of, reader_clock, s) = (self.clone(), clock.clone(), shared.clone());
        std::thread::Builder::new()
            .name("mjpeg-reader".into())
            .spawn(move || read_stream(&of, &reader_clock, &s))
            .ok();
        let mut camera = OpenFlexureCamera {
            of: self.clone(),
            clock,
            stream: shared,
            last_frame_s: f64::NEG_INFINITY,
            capture_names: None,
        };
        if self.api == ApiVersion::V3 {
            camera.capture_names = camera.of.capture_names();
            match camera.measure_latency_s() {
                Ok(latency_s) => {
                    tracing::info!(latency_ms = latency_s * 1e3, "preview stream latency");
                    camera
                        .stream
                        .latency_s
                        .store(latency_s.to_bits(), Ordering::SeqCst);
                }
                Err(e) => {
                    tracing::warn!(error = %e, "preview stream latency not measured; taken as 0")
                }
            }
        }
        camera
    }
}

/// The camera of an OpenFlexure server.
#[derive(Debug)]
pub struct OpenFlexureCamera {
    of: OpenFlexure,
    clock: RealClock,
    stream: Arc<StreamShared>,
    last_frame_s: f64,
    /// The names v3's `capture_jpeg` takes for `resolution`, from the camera Thing's
    /// description (or a refusal's `detail`); `None` until known.
    capture_names: Option<Vec<String>>,
}

impl OpenFlexureCamera {
    /// The stream's latency: the server's `grab_jpeg` hands back the next frame of the same
    /// stream and times it (`timeCompleted`); the same bytes arriving here, later, give the
    /// delay. The median of a few grabs, never negative.
    fn measure_latency_s(&self) -> Result<f64, HardwareError> {
        let shared = &self.stream;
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
        self.stream.stop.store(true, Ordering::SeqCst);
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
            let arrived_s = clock.now_s();
            let frame = PreviewFrame {
                t_s: arrived_s - shared.latency_s(),
                jpeg,
            };
            let mut b = shared.buffer.lock().unwrap_or_else(|p| p.into_inner());
            if b.arrivals.len() >= RATE_FRAMES {
                b.arrivals.pop_front();
            }
            b.arrivals.push_back(arrived_s);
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

impl OpenFlexureCamera {
    /// A v3 still by the best name the camera takes for `resolution`. The action's only
    /// argument sent is `resolution` (OpenFlexure's simulated camera refuses `wait`, and
    /// `"lores"`); a refusal that lists the names it takes is learnt from and tried once more.
    fn v3_capture(&mut self, resolution: Resolution, t_s: f64) -> Result<Still, HardwareError> {
        let url = self.of.url("/camera/capture_jpeg");
        let mut retried = false;
        loop {
            let name = v3_resolution(resolution, self.capture_names.as_deref());
            let body = json!({"resolution": name});
            let inv = match self.of.invoke(&url, &body) {
                Ok(inv) => inv,
                Err(HardwareError::Protocol { message, .. })
                    if !retried && message.contains("HTTP 422") =>
                {
                    let Some(names) = names_in_refusal(&message) else {
                        return Err(protocol(message));
                    };
                    tracing::info!(?names, refused = name, "the camera's capture resolutions");
                    self.capture_names = Some(names);
                    retried = true;
                    continue;
                }
                Err(e) => return Err(e),
            };
            let done = self.of.wait(inv, CAPTURE_TIMEOUT)?;
            let jpeg = self
                .of
                .output_jpeg(&done, &url, "capture", CAPTURE_TIMEOUT)?;
            return Ok(Still {
                jpeg,
                resolution: v3_size(name).unwrap_or(resolution),
                t_s,
            });
        }
    }
}

impl OpenFlexure {
    /// The names the v3 camera Thing's `capture_jpeg` takes for `resolution`, from its Thing
    /// Description (`actions.capture_jpeg.input.properties.resolution`: an `enum`, or `anyOf`
    /// consts); `None` if it does not say.
    fn capture_names(&self) -> Option<Vec<String>> {
        let td: Value = match self.get_json(&self.url("/camera/")) {
            Ok(td) => td,
            Err(e) => {
                tracing::warn!(error = %e, "no camera Thing Description; capture names assumed");
                return None;
            }
        };
        let schema = td.pointer("/actions/capture_jpeg/input/properties/resolution")?;
        let strings = |v: &Value| -> Vec<String> {
            v.as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(Value::as_str)
                        .map(str::to_owned)
                        .collect()
                })
                .unwrap_or_default()
        };
        let mut names = strings(schema.get("enum").unwrap_or(&Value::Null));
        if let Some(any) = schema.get("anyOf").and_then(Value::as_array) {
            for alt in any {
                names.extend(strings(alt.get("enum").unwrap_or(&Value::Null)));
                names.extend(alt.get("const").and_then(Value::as_str).map(str::to_owned));
            }
        }
        (!names.is_empty()).then_some(names)
    }
}

/// The names a FastAPI refusal of `resolution` lists: `Input should be 'main' or 'full'`.
fn names_in_refusal(message: &str) -> Option<Vec<String>> {
    let (_, expected) = message.split_once("Input should be ")?;
    let names: Vec<String> = expected
        .split('\'')
        .skip(1)
        .step_by(2)
        .map(str::to_owned)
        .collect();
    (!names.is_empty()).then_some(names)
}

impl Camera for OpenFlexureCamera {
    fn capture_still(&mut self, resolution: Resolution) -> Result<Still, HardwareError> {
        let t_s = self.clock.now_s();
        let jpeg = match self.of.api {
            ApiVersion::V2 if resolution == Resolution::DOWNSAMPLED => {
                // The video port gives the down-sampled still at once, inline as a JPEG.
                let url = self.of.url("/api/v2/actions/camera/ram-capture");
                let body = json!({"use_video_port": true, "bayer": false});
                // LabThings 1.x hands an action's own response back only to a client that
                // asks for its type: under `*/*` it picks JSON and fails (HTTP 500, "Object of
                // type Response is not JSON serializable"), as the official client knows.
                let r = self
                    .of
                    .http
                    .post(&url)
                    .header(reqwest::header::ACCEPT, "image/jpeg")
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
            ApiVersion::V3 => return self.v3_capture(resolution, t_s),
        };
        Ok(Still {
            jpeg,
            resolution,
            t_s,
        })
    }

    fn next_preview_frame(&mut self) -> Result<PreviewFrame, HardwareError> {
        // Only frames that arrive from now on (with a little slack for the reader thread; their
        // stamps are earlier by the stream's latency): frames buffered while nobody asked are
        // stale, as the simulator's are.
        let since_s = self.clock.now_s() - self.stream.latency_s() - 0.02;
        self.preview_frame_since(since_s)
    }

    fn preview_frame_since(&mut self, since_s: f64) -> Result<PreviewFrame, HardwareError> {
        let since_s = self.last_frame_s.max(since_s);
        let deadline = std::time::Instant::now() + FRAME_TIMEOUT;
        let shared = self.stream.clone();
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

    fn preview_rate_hz(&self) -> Option<f64> {
        let b = self.stream.buffer.lock().unwrap_or_else(|p| p.into_inner());
        // Counted up to now, not to the last arrival: a stream that has gone quiet is slow.
        let first = *b.arrivals.front()?;
        rate_hz(b.arrivals.len(), first, self.clock.now_s())
    }

    fn preview_resolution(&self) -> Resolution {
        match self.of.api {
            ApiVersion::V2 => Resolution::DOWNSAMPLED,
            ApiVersion::V3 => Resolution::LORES,
        }
    }
}

/// The rate of `frames` frames that arrived from `first_s` until `now_s`: `frames − 1`
/// intervals, and the time since the last counts against the stream. `None` below 3 frames.
fn rate_hz(frames: usize, first_s: f64, now_s: f64) -> Option<f64> {
    let span_s = now_s - first_s;
    (frames >= 3 && span_s > 0.0).then(|| (frames - 1) as f64 / span_s)
}

/// The v3 camera's name for the stream nearest `resolution` among those it takes (`None`: all
/// three): `full` (the sensor), `main` (the down-sampled capture) or `lores` (the 320 × 240
/// preview); the next larger one where the nearest is not taken, else the largest there is.
fn v3_resolution(resolution: Resolution, taken: Option<&[String]>) -> &'static str {
    const ALL: [&str; 3] = ["lores", "main", "full"];
    let wanted = if resolution == Resolution::FULL {
        2
    } else if resolution.width <= Resolution::LORES.width {
        0
    } else {
        1
    };
    let takes = |n: &str| taken.is_none_or(|t| t.iter().any(|x| x == n));
    ALL[wanted..]
        .iter()
        .chain(ALL[..wanted].iter().rev())
        .copied()
        .find(|n| takes(n))
        .unwrap_or(ALL[wanted])
}

/// The size of a v3 capture name.
fn v3_size(name: &str) -> Option<Resolution> {
    match name {
        "full" => Some(Resolution::FULL),
        "main" => Some(Resolution::DOWNSAMPLED),
        "lores" => Some(Resolution::LORES),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn stills_ask_for_the_v3_cameras_stream_names_it_takes() {
        assert_eq!(v3_resolution(Resolution::FULL, None), "full");
        assert_eq!(v3_resolution(Resolution::DOWNSAMPLED, None), "main");
        assert_eq!(v3_resolution(Resolution::LORES, None), "lores");
        // OpenFlexure's simulated camera takes only these two.
        let real = ["main".to_string(), "full".to_string()];
        assert_eq!(v3_resolution(Resolution::LORES, Some(&real)), "main");
        assert_eq!(v3_resolution(Resolution::FULL, Some(&real)), "full");
        let full_only = ["full".to_string()];
        assert_eq!(
            v3_resolution(Resolution::DOWNSAMPLED, Some(&full_only)),
            "full"
        );
        let small = ["lores".to_string()];
        assert_eq!(v3_resolution(Resolution::FULL, Some(&small)), "lores");
    }

    #[test]
    fn a_refusal_of_the_resolution_names_what_the_camera_takes() {
        let said = "http://pi/camera/capture_jpeg: HTTP 422 Unprocessable Entity: \
                    [\"body\",\"resolution\"] Input should be 'main' or 'full'";
        assert_eq!(
            names_in_refusal(said),
            Some(vec!["main".to_string(), "full".to_string()])
        );
        assert_eq!(names_in_refusal("HTTP 422: Field required"), None);
    }

    #[test]
    fn the_stream_rate_counts_the_quiet_since_the_last_frame() {
        assert_eq!(rate_hz(2, 0.0, 1.0), None);
        assert_eq!(rate_hz(8, 0.0, 0.7), Some(10.0));
        assert_eq!(rate_hz(8, 0.0, 7.0), Some(1.0));
    }
}
