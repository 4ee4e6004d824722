//! The simulator run against the wall clock, for the device doubles (`sim serve-sangaboard`,
//! `sim serve-openflexure`): a client on a real tty or socket sees a stage that takes real time
//! to move and a camera that streams frames as they are exposed.
//!
//! Virtual time is `speed ×` the real time since start; the world is only ever advanced to "now",
//! never beyond, so every connection sees the same instant. `speed` > 1 runs a scan faster in
//! tests: motor, frame rate and capture times all scale together, so positions, lags in steps and
//! curves are unchanged.

use std::sync::MutexGuard;
use std::time::{Duration, Instant};

use crate::microscope::{SimMicroscope, SimTruth, World};
use bloodscan_microscope::hardware::{HardwareError, Resolution, Steps3, Travel};

/// Longest real sleep between checks while waiting, so stops and shutdowns are seen promptly.
const POLL: Duration = Duration::from_millis(5);

/// A simulated microscope whose virtual clock follows the real one.
#[derive(Debug, Clone)]
pub struct RealtimeSim {
    microscope: SimMicroscope,
    epoch: Instant,
    speed: f64,
}

impl RealtimeSim {
    /// Runs `microscope` from now at `speed` virtual seconds per real second.
    pub fn new(microscope: SimMicroscope, speed: f64) -> Result<Self, HardwareError> {
        if !(speed.is_finite() && (0.01..=100.0).contains(&speed)) {
            return Err(HardwareError::Invalid(format!(
                "speed {speed}: must be between 0.01 and 100"
            )));
        }
        Ok(Self {
            microscope,
            epoch: Instant::now(),
            speed,
        })
    }

    /// Virtual seconds since start.
    pub fn now_s(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64() * self.speed
    }

    /// The preview stream's frame rate, frames per virtual second.
    pub fn preview_fps(&self) -> f64 {
        World::lock(&self.microscope.world)
            .scenario
            .timing
            .preview_fps
    }

    /// Virtual seconds per real second.
    pub fn speed(&self) -> f64 {
        self.speed
    }

    /// Ground truth, for tests of the doubles.
    pub fn truth(&self) -> SimTruth {
        self.microscope.truth()
    }

    /// The world, advanced to now. A collision stops the stage in the model; a motor board
    /// cannot know, so it is logged and the client finds out from the position.
    fn world(&self) -> MutexGuard<'_, World> {
        let mut w = World::lock(&self.microscope.world);
        let t = self.now_s();
        w.advance_to(t);
        if let Some(z_steps) = w.pending_collision.take() {
            tracing::warn!(
                z_steps,
                "simulated objective struck the slide; the stage stopped"
            );
        }
        w
    }

    /// Sleeps until virtual time `t_s`.
    fn sleep_until(&self, t_s: f64) {
        loop {
            let left_s = (t_s - self.now_s()) / self.speed;
            if left_s <= 0.0 {
                return;
            }
            std::thread::sleep(Duration::from_secs_f64(left_s).min(POLL * 4));
        }
    }

    /// The motor position now.
    pub fn position(&self) -> Steps3 {
        let w = self.world();
        w.stage.motor_at(w.now_s)
    }

    /// Whether a move is running.
    pub fn is_moving(&self) -> bool {
        let w = self.world();
        w.stage.is_moving(w.now_s)
    }

    /// Real seconds until the current move ends (0 when still).
    pub fn move_left_s(&self) -> f64 {
        let w = self.world();
        let end_s = w.stage.motion.map_or(w.now_s, |m| m.end_t_s);
        ((end_s - w.now_s) / self.speed).max(0.0)
    }

    /// The travel limits of the model.
    pub fn travel(&self) -> Travel {
        World::lock(&self.microscope.world).stage.travel
    }

    /// Starts a move to `target`; refuses while moving or beyond the travel.
    pub fn start_move_to(&self, target: Steps3) -> Result<(), HardwareError> {
        self.world().start_move(target)
    }

    /// Stops any move now; returns the motor position.
    pub fn stop(&self) -> Steps3 {
        let mut w = self.world();
        let t = w.now_s;
        w.stage.stop_at(t);
        w.stage.motor_at(t)
    }

    /// Blocks (really) until the move ends or `stop` turns true; returns the position.
    pub fn wait_until_stopped(&self, stop: &dyn Fn() -> bool) -> Steps3 {
        loop {
            let end_s = {
                let w = self.world();
                if !w.stage.is_moving(w.now_s) {
                    return w.stage.motor_at(w.now_s);
                }
                w.stage.motion.map_or(w.now_s, |m| m.end_t_s)
            };
            if stop() {
                return self.position();
            }
            let left_s = ((end_s - self.now_s()) / self.speed).max(0.0);
            std::thread::sleep(Duration::from_secs_f64(left_s).min(POLL));
        }
    }

    /// Captures a still now and returns when the modelled capture time has passed.
    pub fn capture_still(&self, res: Resolution) -> Result<Vec<u8>, HardwareError> {
        let (jpeg, done_s) = {
            let mut w = self.world();
            let t = w.now_s;
            (w.still_jpeg(t, res)?, t + w.still_duration_s(res))
        };
        self.sleep_until(done_s);
        Ok(jpeg)
    }

    /// The preview stream from now on: each call blocks until the next frame would arrive and
    /// returns its JPEG. A renderer that falls behind skips frames, as a busy camera does.
    pub fn preview(&self) -> PreviewStream {
        PreviewStream {
            sim: self.clone(),
            next_frame: None,
        }
    }

    /// The preview frame size.
    pub fn preview_resolution(&self) -> Resolution {
        World::lock(&self.microscope.world).preview_resolution()
    }
}

/// Frames of the simulated preview stream, in real time.
#[derive(Debug)]
pub struct PreviewStream {
    sim: RealtimeSim,
    next_frame: Option<u64>,
}

impl PreviewStream {
    /// Blocks until the next frame arrives; returns it as JPEG.
    pub fn next_frame(&mut self) -> Result<Vec<u8>, HardwareError> {
        let (fps, latency_s) = {
            let w = World::lock(&self.sim.microscope.world);
            (
                w.scenario.timing.preview_fps,
                w.scenario.timing.preview_latency_s,
            )
        };
        // The newest frame already exposed, unless that one was sent: never a backlog.
        let exposed_now = (self.sim.now_s() * fps).floor().max(0.0) as u64;
        let k = self
            .next_frame
            .map_or(exposed_now, |next| next.max(exposed_now));
        self.next_frame = Some(k + 1);
        let exposure_s = k as f64 / fps;
        self.sim.sleep_until(exposure_s + latency_s);
        self.sim.world().preview_jpeg(exposure_s)
    }
}
