//! The simulated stage's mechanics: motion profiles in time, backlash as a dead band, step-size
//! error, positional noise, missed steps, travel limits.
//!
//! Backlash is a play operator: the stage follows the motor only once the motor has turned
//! through the dead band. Moving up, the stage sits `B` steps behind the motor; after a
//! reversal the motor turns `B` steps before the stage moves at all.

use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::scenario::{StageConfig, TimingConfig};
use bloodscan_microscope::hardware::{Axis, Steps3, Travel};

/// One axis: what the controller counts and where the mechanism really is.
#[derive(Debug, Clone, Copy)]
pub struct AxisState {
    /// The motor position the controller reports, steps.
    pub motor_steps: i64,
    /// Where the mechanism is, in motor-step units (differs from the motor by the play).
    pub stage_steps: f64,
    /// Dead band on reversal, steps.
    pub backlash_steps: f64,
    /// Real displacement of one step, µm.
    pub step_um: f64,
    /// Residual positional error since the last move ended, µm.
    pub noise_um: f64,
}

impl AxisState {
    /// Physical position, µm.
    pub fn physical_um(&self) -> f64 {
        self.stage_steps * self.step_um + self.noise_um
    }

    /// The mechanism's position when the motor has gone from `from` to `m` monotonically.
    fn follow(&self, start_stage: f64, m: f64) -> f64 {
        start_stage.clamp(m - self.backlash_steps, m)
    }
}

/// A move in progress.
#[derive(Debug, Clone, Copy)]
pub struct Motion {
    /// When it started.
    pub start_t_s: f64,
    /// When it ends (or ended, if stopped early).
    pub end_t_s: f64,
    /// Motor position at the start.
    pub from: Steps3,
    /// Motor target.
    pub to: Steps3,
    /// Mechanism positions at the start.
    pub start_stage: [f64; 3],
    /// Length of the dominant axis, steps.
    pub distance: f64,
    /// Top speed along it.
    pub v_max: f64,
    /// Acceleration.
    pub accel: f64,
    /// Steps the motor will lose on each axis (missed steps).
    pub slip: [f64; 3],
}

impl Motion {
    /// Fraction of the move done at time `t` (trapezoidal velocity profile).
    pub fn progress(&self, t_s: f64) -> f64 {
        let total = profile_duration(self.distance, self.v_max, self.accel);
        if total <= 0.0 {
            return 1.0;
        }
        let t = (t_s - self.start_t_s).clamp(0.0, total);
        let (v, a, d) = (self.v_max, self.accel, self.distance);
        let t_acc = (v / a).min((d / a).sqrt());
        let v_peak = a * t_acc;
        let s = if t <= t_acc {
            0.5 * a * t * t
        } else if t <= total - t_acc {
            0.5 * a * t_acc * t_acc + v_peak * (t - t_acc)
        } else {
            let left = total - t;
            d - 0.5 * a * left * left
        };
        (s / d).clamp(0.0, 1.0)
    }
}

/// Time to travel `distance` steps from rest to rest.
pub fn profile_duration(distance: f64, v_max: f64, accel: f64) -> f64 {
    if distance <= 0.0 {
        0.0
    } else if distance >= v_max * v_max / accel {
        distance / v_max + v_max / accel
    } else {
        2.0 * (distance / accel).sqrt()
    }
}

/// The whole stage.
#[derive(Debug, Clone)]
pub struct StageModel {
    /// x, y, z.
    pub axes: [AxisState; 3],
    /// The move in progress or the last one.
    pub motion: Option<Motion>,
    /// Travel limits on the motor positions.
    pub travel: Travel,
    config: StageConfig,
    timing: TimingConfig,
}

impl StageModel {
    /// A stage whose quirks (backlash, step sizes) are drawn from `rng`.
    pub fn new(config: &StageConfig, timing: &TimingConfig, rng: &mut ChaCha8Rng) -> Self {
        let draw = |mean: f64, sd: f64, rng: &mut ChaCha8Rng| {
            Normal::new(mean, sd.max(1e-12)).map_or(mean, |n| n.sample(rng))
        };
        let mut axes = [AxisState {
            motor_steps: 0,
            stage_steps: 0.0,
            backlash_steps: 0.0,
            step_um: 0.0,
            noise_um: 0.0,
        }; 3];
        for (i, axis) in axes.iter_mut().enumerate() {
            axis.backlash_steps = match config.backlash_steps {
                Some(b) => b[i],
                None => draw(config.backlash_mean_steps, config.backlash_sd_steps, rng).max(0.0),
            };
            axis.step_um = if i == 2 {
                draw(config.z_step_um, config.z_step_sd_um, rng)
            } else {
                draw(config.xy_step_um, config.xy_step_sd_um, rng)
            }
            .max(config.z_step_um * 0.1);
        }
        let (xy, z) = (config.xy_travel_steps, config.z_travel_steps);
        Self {
            axes,
            motion: None,
            travel: Travel {
                min: Steps3::new(-xy, -xy, -z),
                max: Steps3::new(xy, xy, z),
            },
            config: config.clone(),
            timing: timing.clone(),
        }
    }

    /// Whether a move is running at `t`.
    pub fn is_moving(&self, t_s: f64) -> bool {
        self.motion.is_some_and(|m| t_s < m.end_t_s)
    }

    /// Motor position at `t` (what the controller reports); a move not yet folded in by
    /// [`StageModel::settle`] counts as finished from its end time on.
    pub fn motor_at(&self, t_s: f64) -> Steps3 {
        match self.motion {
            Some(m) => {
                let u = m.progress(t_s);
                let lerp = |a: i64, b: i64| a + ((b - a) as f64 * u).round() as i64;
                Steps3::new(
                    lerp(m.from.x_steps, m.to.x_steps),
                    lerp(m.from.y_steps, m.to.y_steps),
                    lerp(m.from.z_steps, m.to.z_steps),
                )
            }
            _ => Steps3::new(
                self.axes[0].motor_steps,
                self.axes[1].motor_steps,
                self.axes[2].motor_steps,
            ),
        }
    }

    /// Physical position (µm) of each axis at `t`.
    pub fn physical_at(&self, t_s: f64) -> [f64; 3] {
        match self.motion {
            Some(m) => {
                let u = m.progress(t_s);
                let mut out = [0.0; 3];
                for (i, axis) in self.axes.iter().enumerate() {
                    let (a, b) = (
                        m.from.get(Axis::ALL[i]) as f64,
                        m.to.get(Axis::ALL[i]) as f64,
                    );
                    let motor = a + (b - a) * u - m.slip[i] * u;
                    out[i] = axis.follow(m.start_stage[i], motor) * axis.step_um + axis.noise_um;
                }
                out
            }
            _ => [
                self.axes[0].physical_um(),
                self.axes[1].physical_um(),
                self.axes[2].physical_um(),
            ],
        }
    }

    /// Begins a move at `t`; the caller has checked the travel.
    pub fn start(&mut self, t_s: f64, target: Steps3, rng: &mut ChaCha8Rng) {
        self.settle(t_s);
        let from = self.motor_at(t_s);
        let d = target.minus(from);
        let dist = [d.x_steps.abs(), d.y_steps.abs(), d.z_steps.abs()];
        let dominant = (0..3).max_by_key(|&i| dist[i]).unwrap_or(2);
        let v_max = if dominant == 2 {
            self.timing.z_speed_steps_per_s
        } else {
            self.timing.xy_speed_steps_per_s
        };
        let mut slip = [0.0; 3];
        for (i, s) in slip.iter_mut().enumerate() {
            if dist[i] > 0 && rng.random::<f64>() < self.config.missed_step_probability {
                *s = self.config.missed_steps.min(dist[i]) as f64
                    * d.get(Axis::ALL[i]).signum() as f64;
            }
        }
        let motion = Motion {
            start_t_s: t_s + self.timing.move_overhead_s,
            end_t_s: 0.0,
            from,
            to: target,
            start_stage: [
                self.axes[0].stage_steps,
                self.axes[1].stage_steps,
                self.axes[2].stage_steps,
            ],
            distance: dist[dominant] as f64,
            v_max,
            accel: self.timing.accel_steps_per_s2,
            slip,
        };
        let end = motion.start_t_s + profile_duration(motion.distance, v_max, motion.accel);
        self.motion = Some(Motion {
            end_t_s: end,
            ..motion
        });
        // Per-move positional error: drawn as the move starts, it offsets the mechanism until the next.
        let noise = Normal::new(0.0, self.config.position_noise_um.max(1e-12)).ok();
        for axis in &mut self.axes {
            axis.noise_um = noise.map_or(0.0, |n| n.sample(rng));
        }
    }

    /// Cuts the current move short at `t`: motor and mechanism stay where they are.
    pub fn stop_at(&mut self, t_s: f64) {
        if let Some(m) = self.motion
            && t_s < m.end_t_s
        {
            let (motor, u) = (self.motor_at(t_s), m.progress(t_s));
            for (i, axis) in self.axes.iter_mut().enumerate() {
                let m_now = motor.get(Axis::ALL[i]);
                axis.stage_steps = axis.follow(m.start_stage[i], m_now as f64 - m.slip[i] * u);
                axis.motor_steps = m_now;
            }
            self.motion = None;
        }
        self.settle(t_s);
    }

    /// Folds a finished move into the axis states.
    pub fn settle(&mut self, t_s: f64) {
        if let Some(m) = self.motion
            && t_s >= m.end_t_s
        {
            for (i, axis) in self.axes.iter_mut().enumerate() {
                let target = m.to.get(Axis::ALL[i]);
                let motor = target as f64 - m.slip[i];
                axis.stage_steps = axis.follow(m.start_stage[i], motor);
                axis.motor_steps = target;
            }
            self.motion = None;
        }
    }
}
