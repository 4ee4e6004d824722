//! The simulated microscope: a seeded slide, optics, camera and stage behind the hardware
//! traits, on a virtual clock that advances by modelled durations only.
//!
//! [`SimMicroscope`] owns one world; [`SimStage`], [`SimCamera`] and [`SimClock`] are handles
//! onto it that procedures use like real hardware, and [`SimTruth`] is the evaluation's view of
//! the ground truth (true focus, true position), never handed to procedures.

use std::sync::{Arc, Mutex, MutexGuard};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::render::{self, FieldMaps, Sensor};
use crate::sample::Sample;
use crate::scenario::Scenario;
use crate::stage::StageModel;
use bloodscan_microscope::device::Rig;
use bloodscan_microscope::hardware::{
    Camera, Clock, HardwareError, PreviewFrame, Resolution, Stage, Steps3, Still, Travel,
};

/// Virtual cost of one status query (a serial round trip): polling loops always advance time.
const QUERY_S: f64 = 0.002;

/// The focal surface: where the slide is in focus at each place and time.
#[derive(Debug, Clone)]
pub(crate) struct FocalSurface {
    config: crate::scenario::FocalSurfaceConfig,
    /// Plane waves (kx, ky, phase, amplitude) of the slide's unevenness.
    waves: Vec<(f64, f64, f64, f64)>,
}

impl FocalSurface {
    fn new(config: &crate::scenario::FocalSurfaceConfig, rng: &mut ChaCha8Rng) -> Self {
        let n = 4;
        let amp = config.roughness_um * (2.0 / n as f64).sqrt();
        let waves = (0..n)
            .map(|_| {
                let angle = rng.random::<f64>() * std::f64::consts::TAU;
                let k = std::f64::consts::TAU
                    / (config.roughness_scale_um.max(1.0) * (0.7 + 0.6 * rng.random::<f64>()));
                (
                    k * angle.cos(),
                    k * angle.sin(),
                    rng.random::<f64>() * std::f64::consts::TAU,
                    amp,
                )
            })
            .collect();
        Self {
            config: config.clone(),
            waves,
        }
    }

    fn z_um(&self, x_um: f64, y_um: f64, t_s: f64) -> f64 {
        let c = &self.config;
        let (xm, ym) = (x_um / 1000.0, y_um / 1000.0);
        let rough: f64 = self
            .waves
            .iter()
            .map(|(kx, ky, ph, a)| a * (kx * x_um + ky * y_um + ph).sin())
            .sum();
        c.z0_um
            + c.tilt_x_um_per_mm * xm
            + c.tilt_y_um_per_mm * ym
            + c.curvature_um_per_mm2 * (xm * xm + ym * ym)
            + rough
            + c.drift_um_per_min * t_s / 60.0
    }
}

/// A rendered field: centre x and y in nm, grid width and height.
type FieldKey = (i64, i64, usize, usize);

/// Everything the simulation knows.
#[derive(Debug)]
pub(crate) struct World {
    pub(crate) scenario: Scenario,
    pub(crate) now_s: f64,
    pub(crate) stage: StageModel,
    pub(crate) sample: Sample,
    pub(crate) focal: FocalSurface,
    pub(crate) sensor: Sensor,
    pub(crate) rng: ChaCha8Rng,
    /// Unblurred maps of the last fields rendered, newest last.
    pub(crate) cache: Vec<(FieldKey, Arc<FieldMaps>)>,
    /// Index of the last preview frame handed out.
    pub(crate) last_frame: Option<u64>,
    /// A collision to report on the next stage call.
    pub(crate) pending_collision: Option<i64>,
    pub(crate) collisions: u64,
}

impl World {
    pub(crate) fn lock(world: &Mutex<World>) -> MutexGuard<'_, World> {
        // A panic elsewhere cannot leave the world half-updated in a way that matters here.
        world.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(crate) fn field_maps(
        &mut self,
        x_um: f64,
        y_um: f64,
        width: usize,
        height: usize,
    ) -> Arc<FieldMaps> {
        let o = &self.scenario.optics;
        let fov_w = o.fov_width_um;
        let (gw, gh, px) = render::grid_for(width, height, fov_w, o);
        let key = (
            (x_um * 1000.0).round() as i64,
            (y_um * 1000.0).round() as i64,
            gw,
            gh,
        );
        if let Some((_, maps)) = self.cache.iter().find(|(k, _)| *k == key) {
            return maps.clone();
        }
        let (half_w, half_h) = (gw as f64 * px / 2.0, gh as f64 * px / 2.0);
        let features =
            self.sample
                .features_in(x_um - half_w, y_um - half_h, x_um + half_w, y_um + half_h);
        let maps = Arc::new(render::rasterize(
            &features,
            x_um,
            y_um,
            gw,
            gh,
            px,
            &self.scenario.sample,
        ));
        if self.cache.len() >= 4 {
            self.cache.remove(0);
        }
        self.cache.push((key, maps.clone()));
        maps
    }

    /// Renders the view at time `t` as RGB8 at `res`.
    pub(crate) fn render_rgb(
        &mut self,
        t_s: f64,
        res: Resolution,
        capture_failure: bool,
    ) -> Vec<u8> {
        let [x, y, z] = self.stage.physical_at(t_s);
        let dz_um = z - self.focal.z_um(x, y, t_s);
        let (w, h) = (res.width as usize, res.height as usize);
        let maps = self.field_maps(x, y, w, h);
        let exp = render::Exposure {
            dz_um,
            width: w,
            height: h,
            // Sensor pixels averaged into one output pixel (binning and ISP scaling).
            pixels_averaged: (f64::from(Resolution::FULL.width) / w as f64).powi(2),
            capture_failure,
        };
        let (o, c, s) = (
            &self.scenario.optics,
            &self.scenario.camera,
            &self.scenario.sample,
        );
        self.sensor.expose(&maps, o, c, s, exp)
    }

    /// Starts a move to `target` now; refuses while moving or beyond the travel.
    pub(crate) fn start_move(&mut self, target: Steps3) -> Result<(), HardwareError> {
        let t = self.now_s;
        if self.stage.is_moving(t) {
            return Err(HardwareError::Busy);
        }
        if let Some(axis) = self.stage.travel.violation(target) {
            return Err(HardwareError::OutOfTravel { target, axis });
        }
        self.stage.start(t, target, &mut self.rng);
        Ok(())
    }

    /// A still exposed at `t_s` (a capture failure drawn at the scenario's rate), as JPEG;
    /// a size the camera cannot deliver is refused.
    pub(crate) fn still_jpeg(
        &mut self,
        t_s: f64,
        res: Resolution,
    ) -> Result<Vec<u8>, HardwareError> {
        if res.width < 16
            || res.height < 16
            || res.width > Resolution::FULL.width
            || res.height > Resolution::FULL.height
        {
            return Err(HardwareError::Invalid(format!("still resolution {res}")));
        }
        let rate = self.scenario.camera.capture_failure_rate;
        let failure = rate > 0.0 && self.rng.random::<f64>() < rate;
        let rgb = self.render_rgb(t_s, res, failure);
        let quality = self.scenario.camera.still_quality;
        render::encode_jpeg(
            &rgb,
            res.width as usize,
            res.height as usize,
            quality,
            false,
        )
        .map_err(HardwareError::Capture)
    }

    /// How long a still at `res` takes to capture and save.
    pub(crate) fn still_duration_s(&self, res: Resolution) -> f64 {
        let timing = &self.scenario.timing;
        if res.width > 1640 {
            timing.still_full_s
        } else {
            timing.still_small_s
        }
    }

    /// The preview frame exposed at `t_s`, as the stream encodes it.
    pub(crate) fn preview_jpeg(&mut self, t_s: f64) -> Result<Vec<u8>, HardwareError> {
        let (res, quality) = (
            self.preview_resolution(),
            self.scenario.camera.stream_quality,
        );
        let rgb = self.render_rgb(t_s, res, false);
        render::encode_jpeg(&rgb, res.width as usize, res.height as usize, quality, true)
            .map_err(HardwareError::Capture)
    }

    /// The preview stream's frame size.
    pub(crate) fn preview_resolution(&self) -> Resolution {
        let c = &self.scenario.camera;
        Resolution::new(c.preview_width, c.preview_height)
    }

    /// Advances time, stopping a move early if the objective meets the slide.
    pub(crate) fn advance_to(&mut self, t_s: f64) {
        if t_s <= self.now_s {
            return;
        }
        if let Some(m) = self.stage.motion
            && m.to.z_steps > m.from.z_steps
        {
            let strike = self.scenario.stage.strike_above_focus_um;
            let over = |w: &World, t: f64| {
                let [x, y, z] = w.stage.physical_at(t);
                z - w.focal.z_um(x, y, t) >= strike
            };
            let end = t_s.min(m.end_t_s);
            if over(self, end) {
                let (mut lo, mut hi) = (self.now_s.max(m.start_t_s), end);
                for _ in 0..50 {
                    let mid = 0.5 * (lo + hi);
                    if over(self, mid) { hi = mid } else { lo = mid }
                }
                self.stage.stop_at(lo);
                self.collisions += 1;
                self.pending_collision = Some(self.stage.motor_at(lo).z_steps);
            }
        }
        self.now_s = t_s;
        self.stage.settle(t_s);
    }
}

/// One simulated microscope with its slide.
#[derive(Debug, Clone)]
pub struct SimMicroscope {
    pub(crate) world: Arc<Mutex<World>>,
}

impl SimMicroscope {
    /// Builds the microscope and slide of `scenario` (everything random follows `scenario.seed`).
    pub fn new(scenario: Scenario) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(scenario.seed);
        let stage = StageModel::new(&scenario.stage, &scenario.timing, &mut rng);
        let focal = FocalSurface::new(&scenario.focal_surface, &mut rng);
        let sample = Sample::new(scenario.sample.clone(), rng.random());
        let sensor = Sensor::new(rng.random());
        let world = World {
            scenario,
            now_s: 0.0,
            stage,
            sample,
            focal,
            sensor,
            rng,
            cache: Vec::new(),
            last_frame: None,
            pending_collision: None,
            collisions: 0,
        };
        Self {
            world: Arc::new(Mutex::new(world)),
        }
    }

    /// The stage handle.
    pub fn stage(&self) -> SimStage {
        SimStage {
            world: self.world.clone(),
        }
    }

    /// The camera handle.
    pub fn camera(&self) -> SimCamera {
        SimCamera {
            world: self.world.clone(),
        }
    }

    /// The virtual clock.
    pub fn clock(&self) -> SimClock {
        SimClock {
            world: self.world.clone(),
        }
    }

    /// Ground truth, for evaluation and tests only.
    pub fn truth(&self) -> SimTruth {
        SimTruth {
            world: self.world.clone(),
        }
    }

    /// The scenario it was built from.
    pub fn scenario(&self) -> Scenario {
        World::lock(&self.world).scenario.clone()
    }

    /// Its stage, camera and virtual clock as procedures drive them, with its optics.
    pub fn rig(&self) -> Rig {
        let scenario = self.scenario();
        Rig {
            stage: Box::new(self.stage()),
            camera: Box::new(self.camera()),
            clock: Box::new(self.clock()),
            fov_um: scenario.optics.fov_um(),
            xy_step_um: scenario.stage.xy_step_um,
            // What an agent's config assumes by default, whatever the simulated stage does:
            // a mis-stated step is one of the scenarios.
            z_step_um: bloodscan_microscope::device::OPENFLEXURE_Z_STEP_UM,
            clearance_um: bloodscan_microscope::device::DEFAULT_Z_CLEARANCE_UM,
        }
    }
}

/// The simulated stage.
#[derive(Debug, Clone)]
pub struct SimStage {
    world: Arc<Mutex<World>>,
}

impl SimStage {
    fn take_collision(w: &mut World) -> Result<(), HardwareError> {
        match w.pending_collision.take() {
            Some(z_steps) => Err(HardwareError::Collision { z_steps }),
            None => Ok(()),
        }
    }
}

impl Stage for SimStage {
    fn position(&mut self) -> Result<Steps3, HardwareError> {
        let mut w = World::lock(&self.world);
        let t = w.now_s + QUERY_S;
        w.advance_to(t);
        Self::take_collision(&mut w)?;
        Ok(w.stage.motor_at(t))
    }

    fn start_move_to(&mut self, target: Steps3) -> Result<(), HardwareError> {
        World::lock(&self.world).start_move(target)
    }

    fn is_moving(&mut self) -> Result<bool, HardwareError> {
        let mut w = World::lock(&self.world);
        let t = w.now_s + QUERY_S;
        w.advance_to(t);
        Self::take_collision(&mut w)?;
        Ok(w.stage.is_moving(t))
    }

    fn wait_until_stopped(&mut self, timeout_s: f64) -> Result<Steps3, HardwareError> {
        if !(timeout_s.is_finite() && timeout_s >= 0.0) {
            return Err(HardwareError::Invalid(format!("timeout {timeout_s} s")));
        }
        let mut w = World::lock(&self.world);
        let now = w.now_s;
        let end = w.stage.motion.map_or(now, |m| m.end_t_s.max(now));
        let t = end.min(now + timeout_s) + QUERY_S;
        w.advance_to(t);
        Self::take_collision(&mut w)?;
        if w.stage.is_moving(t) {
            return Err(HardwareError::Timeout {
                device: "simulated stage",
                timeout_s,
            });
        }
        Ok(w.stage.motor_at(t))
    }

    fn stop(&mut self) -> Result<Steps3, HardwareError> {
        let mut w = World::lock(&self.world);
        let t = w.now_s + QUERY_S;
        w.advance_to(t);
        w.stage.stop_at(t);
        Self::take_collision(&mut w)?;
        Ok(w.stage.motor_at(t))
    }

    fn travel(&self) -> Travel {
        World::lock(&self.world).stage.travel
    }
}

/// The simulated camera.
#[derive(Debug, Clone)]
pub struct SimCamera {
    world: Arc<Mutex<World>>,
}

impl Camera for SimCamera {
    fn capture_still(&mut self, resolution: Resolution) -> Result<Still, HardwareError> {
        let mut w = World::lock(&self.world);
        let t = w.now_s;
        let jpeg = w.still_jpeg(t, resolution)?;
        let dt = w.still_duration_s(resolution);
        w.advance_to(t + dt);
        Ok(Still {
            jpeg,
            resolution,
            t_s: t,
        })
    }

    fn next_preview_frame(&mut self) -> Result<PreviewFrame, HardwareError> {
        let now_s = World::lock(&self.world).now_s;
        self.preview_frame_since(now_s)
    }

    fn preview_frame_since(&mut self, since_s: f64) -> Result<PreviewFrame, HardwareError> {
        let mut w = World::lock(&self.world);
        let (fps, latency) = (
            w.scenario.timing.preview_fps,
            w.scenario.timing.preview_latency_s,
        );
        // The next frame that has not been handed out and arrives no earlier than `since_s`
        // (an earlier one is handed out without waiting: it is already here).
        let first = ((since_s - latency) * fps).ceil().max(0.0) as u64;
        let k = w.last_frame.map_or(first, |last| (last + 1).max(first));
        w.last_frame = Some(k);
        let exposure_t = k as f64 / fps;
        let jpeg = w.preview_jpeg(exposure_t)?;
        let arrival = exposure_t + latency;
        w.advance_to(arrival);
        Ok(PreviewFrame { t_s: arrival, jpeg })
    }

    fn preview_rate_hz(&self) -> Option<f64> {
        Some(World::lock(&self.world).scenario.timing.preview_fps)
    }

    fn preview_resolution(&self) -> Resolution {
        let w = World::lock(&self.world);
        w.preview_resolution()
    }
}

/// The virtual clock: `sleep` advances simulated time instantly.
#[derive(Debug, Clone)]
pub struct SimClock {
    world: Arc<Mutex<World>>,
}

impl Clock for SimClock {
    fn now_s(&self) -> f64 {
        World::lock(&self.world).now_s
    }

    fn sleep(&self, dt_s: f64) {
        if dt_s.is_finite() && dt_s > 0.0 {
            let mut w = World::lock(&self.world);
            let t = w.now_s + dt_s;
            w.advance_to(t);
        }
    }
}

/// Ground truth of the simulation: for evaluation and tests, never for procedures.
#[derive(Debug, Clone)]
pub struct SimTruth {
    world: Arc<Mutex<World>>,
}

impl SimTruth {
    /// The true focal z (µm, physical) under the given physical x, y at time `t`.
    pub fn focus_z_um(&self, x_um: f64, y_um: f64, t_s: f64) -> f64 {
        World::lock(&self.world).focal.z_um(x_um, y_um, t_s)
    }

    /// True physical stage position now, µm.
    pub fn physical_um(&self) -> [f64; 3] {
        let w = World::lock(&self.world);
        w.stage.physical_at(w.now_s)
    }

    /// Defocus now: physical z minus the focal z under the stage, µm.
    pub fn defocus_um(&self) -> f64 {
        let w = World::lock(&self.world);
        let [x, y, z] = w.stage.physical_at(w.now_s);
        z - w.focal.z_um(x, y, w.now_s)
    }

    /// The backlash drawn for each axis, steps.
    pub fn backlash_steps(&self) -> [f64; 3] {
        let w = World::lock(&self.world);
        [
            w.stage.axes[0].backlash_steps,
            w.stage.axes[1].backlash_steps,
            w.stage.axes[2].backlash_steps,
        ]
    }

    /// The real size of one step on each axis, µm.
    pub fn step_um(&self) -> [f64; 3] {
        let w = World::lock(&self.world);
        [
            w.stage.axes[0].step_um,
            w.stage.axes[1].step_um,
            w.stage.axes[2].step_um,
        ]
    }

    /// How often the objective met the slide.
    pub fn collisions(&self) -> u64 {
        World::lock(&self.world).collisions
    }

    /// The motor z (steps) at which the stage's physical z equals the focal z here, assuming
    /// the mechanism keeps its current offset from the motor.
    pub fn focus_motor_z_steps(&self) -> f64 {
        let w = World::lock(&self.world);
        let t = w.now_s;
        let [x, y, z] = w.stage.physical_at(t);
        let motor_z = w.stage.motor_at(t).z_steps as f64;
        motor_z + (w.focal.z_um(x, y, t) - z) / w.stage.axes[2].step_um
    }
}
