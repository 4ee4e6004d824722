//! The hardware boundary: a stage, a camera and a clock. Procedures see nothing else, so the
//! same autofocus code drives the simulator, an OpenFlexure server and a bare Sangaboard.
//!
//! The traits are synchronous: procedures run on their own thread and block on the hardware, as
//! the hardware itself does; timing comes from [`Clock`], which is virtual in simulation.

pub mod mjpeg;
pub mod openflexure;
#[cfg(unix)]
pub mod sangaboard;
#[cfg(unix)]
pub mod serial;

use std::fmt;

use thiserror::Error;

/// A stage position or displacement in motor half-steps (the only unit the controller knows).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize,
)]
pub struct Steps3 {
    /// x in half-steps.
    pub x_steps: i64,
    /// y in half-steps.
    pub y_steps: i64,
    /// z in half-steps.
    pub z_steps: i64,
}

impl Steps3 {
    /// A position or displacement from its three components.
    pub const fn new(x_steps: i64, y_steps: i64, z_steps: i64) -> Self {
        Self {
            x_steps,
            y_steps,
            z_steps,
        }
    }

    /// A pure z displacement.
    pub const fn z(z_steps: i64) -> Self {
        Self::new(0, 0, z_steps)
    }

    /// Component-wise sum (saturating: positions never wrap).
    pub fn plus(self, d: Steps3) -> Self {
        Self::new(
            self.x_steps.saturating_add(d.x_steps),
            self.y_steps.saturating_add(d.y_steps),
            self.z_steps.saturating_add(d.z_steps),
        )
    }

    /// Component-wise difference `self − other`.
    pub fn minus(self, other: Steps3) -> Self {
        Self::new(
            self.x_steps.saturating_sub(other.x_steps),
            self.y_steps.saturating_sub(other.y_steps),
            self.z_steps.saturating_sub(other.z_steps),
        )
    }

    /// The component along `axis`.
    pub fn get(self, axis: Axis) -> i64 {
        match axis {
            Axis::X => self.x_steps,
            Axis::Y => self.y_steps,
            Axis::Z => self.z_steps,
        }
    }
}

impl fmt::Display for Steps3 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "({}, {}, {})", self.x_steps, self.y_steps, self.z_steps)
    }
}

/// One stage axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Axis {
    /// Sample x.
    X,
    /// Sample y.
    Y,
    /// Focus.
    Z,
}

impl Axis {
    /// All three, in x, y, z order.
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Axis::X => "x",
            Axis::Y => "y",
            Axis::Z => "z",
        })
    }
}

/// Inclusive travel limits of the stage, in steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Travel {
    /// Lowest reachable position on each axis.
    pub min: Steps3,
    /// Highest reachable position on each axis.
    pub max: Steps3,
}

impl Travel {
    /// The first axis on which `p` lies outside the limits.
    pub fn violation(&self, p: Steps3) -> Option<Axis> {
        Axis::ALL
            .into_iter()
            .find(|&a| p.get(a) < self.min.get(a) || p.get(a) > self.max.get(a))
    }
}

/// What a hardware call can fail with. Every backend maps its faults onto these.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum HardwareError {
    /// A move whose target lies outside the travel; the stage did not move.
    #[error("move to {target} leaves the travel on the {axis} axis")]
    OutOfTravel {
        /// The refused target.
        target: Steps3,
        /// The axis out of range.
        axis: Axis,
    },
    /// The objective reached the slide; the stage stopped there.
    #[error("objective would strike the slide at z = {z_steps} steps")]
    Collision {
        /// Reported z where the move was stopped.
        z_steps: i64,
    },
    /// A move was requested while another is still running.
    #[error("the stage is still moving")]
    Busy,
    /// The camera produced no usable frame.
    #[error("capture failed: {0}")]
    Capture(String),
    /// The device did not answer in time.
    #[error("{device} did not answer within {timeout_s} s")]
    Timeout {
        /// Which device.
        device: &'static str,
        /// How long we waited.
        timeout_s: f64,
    },
    /// The device answered something we cannot interpret.
    #[error("{device} protocol error: {message}")]
    Protocol {
        /// Which device.
        device: &'static str,
        /// What was wrong.
        message: String,
    },
    /// The connection to the device is gone.
    #[error("{device} disconnected: {message}")]
    Disconnected {
        /// Which device.
        device: &'static str,
        /// Details.
        message: String,
    },
    /// A request with impossible arguments (caught before anything moves).
    #[error("invalid request: {0}")]
    Invalid(String),
}

/// A motorised three-axis stage.
pub trait Stage {
    /// The position the controller reports, in steps (motor position: backlash is invisible).
    fn position(&mut self) -> Result<Steps3, HardwareError>;

    /// Starts a move to `target` and returns at once; the move runs in the background.
    fn start_move_to(&mut self, target: Steps3) -> Result<(), HardwareError>;

    /// Starts a move by `delta`.
    fn start_move_by(&mut self, delta: Steps3) -> Result<(), HardwareError> {
        let here = self.position()?;
        self.start_move_to(here.plus(delta))
    }

    /// Whether a move is still running.
    fn is_moving(&mut self) -> Result<bool, HardwareError>;

    /// Blocks until the current move (if any) ends or `timeout_s` passes; returns the position.
    fn wait_until_stopped(&mut self, timeout_s: f64) -> Result<Steps3, HardwareError>;

    /// Stops any move at once; returns where the stage stopped.
    fn stop(&mut self) -> Result<Steps3, HardwareError>;

    /// The travel limits.
    fn travel(&self) -> Travel;

    /// When the last finished move started and ended, on the procedures' clock, as the device
    /// itself timed it; `None` when it does not say (the caller's own observation then stands).
    /// A sweep maps frame times to z by this span, so a server that is polled between preview
    /// frames does not stretch it.
    fn last_move_span_s(&self) -> Option<(f64, f64)> {
        None
    }

    /// Moves to `target` and waits (bounded by `timeout_s`).
    fn move_to(&mut self, target: Steps3, timeout_s: f64) -> Result<Steps3, HardwareError> {
        self.start_move_to(target)?;
        self.wait_until_stopped(timeout_s)
    }

    /// Moves by `delta` and waits (bounded by `timeout_s`).
    fn move_by(&mut self, delta: Steps3, timeout_s: f64) -> Result<Steps3, HardwareError> {
        self.start_move_by(delta)?;
        self.wait_until_stopped(timeout_s)
    }
}

/// Image sizes a camera delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Resolution {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl Resolution {
    /// The Pi camera v2's full resolution.
    pub const FULL: Resolution = Resolution::new(3280, 2464);
    /// OpenFlexure's down-sampled capture.
    pub const DOWNSAMPLED: Resolution = Resolution::new(832, 624);
    /// The v3 server's "lores" MJPEG stream.
    pub const LORES: Resolution = Resolution::new(320, 240);

    /// A resolution from width and height.
    pub const fn new(width: u32, height: u32) -> Self {
        Self { width, height }
    }
}

impl fmt::Display for Resolution {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// A still capture.
#[derive(Debug, Clone, PartialEq)]
pub struct Still {
    /// The JPEG bytes as the camera produced them.
    pub jpeg: Vec<u8>,
    /// Its size.
    pub resolution: Resolution,
    /// When the exposure happened, on the procedure's clock.
    pub t_s: f64,
}

/// One frame of the live MJPEG preview stream.
#[derive(Debug, Clone, PartialEq)]
pub struct PreviewFrame {
    /// When the frame arrived, on the procedure's clock.
    pub t_s: f64,
    /// The frame's JPEG bytes; their length is the JPEG-size sharpness.
    pub jpeg: Vec<u8>,
}

impl PreviewFrame {
    /// The JPEG-size metric of this frame.
    pub fn size_bytes(&self) -> usize {
        self.jpeg.len()
    }
}

/// A camera with stills and a live MJPEG preview stream.
pub trait Camera {
    /// Captures a still at `resolution` (blocks for the capture time).
    fn capture_still(&mut self, resolution: Resolution) -> Result<Still, HardwareError>;

    /// The next fresh preview frame: taken no earlier than now and after the previous one
    /// returned (blocks until it arrives).
    fn next_preview_frame(&mut self) -> Result<PreviewFrame, HardwareError>;

    /// The next preview frame after the previous one returned and taken no earlier than
    /// `since_s`, even if it arrived while nobody asked: a sweep reads from its move's start,
    /// though the request that started the move may block for a second (LabThings 1.x). A
    /// camera that keeps no frames gives fresh ones.
    fn preview_frame_since(&mut self, since_s: f64) -> Result<PreviewFrame, HardwareError> {
        let _ = since_s;
        self.next_preview_frame()
    }

    /// The rate at which preview frames arrive now, Hz, measured over the last few frames;
    /// `None` before there are enough. It falls with defocus and load on a real camera.
    fn preview_rate_hz(&self) -> Option<f64> {
        None
    }

    /// The preview stream's resolution.
    fn preview_resolution(&self) -> Resolution;
}

/// Time as procedures see it: real on hardware, virtual in simulation.
pub trait Clock {
    /// Seconds since an arbitrary epoch, monotonic.
    fn now_s(&self) -> f64;

    /// Waits `dt_s` seconds (virtual time just advances).
    fn sleep(&self, dt_s: f64);
}

/// The wall clock, for real hardware.
#[derive(Debug, Clone)]
pub struct RealClock {
    start: std::time::Instant,
    /// Unix time at `start`, s: to place a device's own timestamps on this clock.
    start_unix_s: f64,
}

impl Default for RealClock {
    fn default() -> Self {
        Self {
            start: std::time::Instant::now(),
            start_unix_s: unix_now_s(),
        }
    }
}

impl RealClock {
    /// This clock's reading at Unix time `unix_s`.
    pub fn at_unix_s(&self, unix_s: f64) -> f64 {
        unix_s - self.start_unix_s
    }
}

/// Unix time now, s.
pub fn unix_now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl Clock for RealClock {
    fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    fn sleep(&self, dt_s: f64) {
        if dt_s.is_finite() && dt_s > 0.0 {
            std::thread::sleep(std::time::Duration::from_secs_f64(dt_s));
        }
    }
}
