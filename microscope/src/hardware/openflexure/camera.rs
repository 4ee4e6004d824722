//! The camera through an OpenFlexure server: stills by resolution name, and the MJPEG preview on
//! a reader thread, frames stamped on arrival less the latency measured with `grab_jpeg`.

// The connection's imports and helpers, shared by its parts.
#[allow(clippy::wildcard_imports)]
use super::*;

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

impl OpenFlexure {
    /// The camera; preview frames are stamped on `clock`.
    pub fn camera(&self, clock: RealClock) -> OpenFlexureCamera {
        OpenFlexureCamera {
            of: self.clone(),
            clock,
            stream: None,
            last_frame_s: f64::NEG_INFINITY,
        }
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn stills_ask_for_the_v3_cameras_stream_names() {
        assert_eq!(v3_resolution(Resolution::FULL), "full");
        assert_eq!(v3_resolution(Resolution::DOWNSAMPLED), "main");
        assert_eq!(v3_resolution(Resolution::LORES), "lores");
    }
}
