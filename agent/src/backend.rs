//! Which microscope the agent drives, as its config names it, and opening it as a [`Rig`]: the
//! stage, camera and clock the procedures use, plus the optical facts a scan plan needs.

use std::path::PathBuf;

use serde::Deserialize;

use crate::hardware::openflexure::{ApiVersion, OpenFlexure};
use crate::hardware::{Camera, Clock, HardwareError, RealClock, Stage, Steps3, Travel};
use crate::sim::SimMicroscope;
use crate::sim::scenario::{OpticsConfig, Scenario, StageConfig};

/// Which hardware the agent drives (`[backend]` in the agent config).
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Backend {
    /// The simulated microscope.
    #[default]
    Sim,
    /// The simulated microscope from a scenario file.
    SimScenario {
        /// The scenario (TOML).
        scenario: PathBuf,
    },
    /// Stage and camera through the OpenFlexure server on the Pi.
    Openflexure {
        /// The server, e.g. `http://127.0.0.1:5000`.
        url: String,
        /// `v2` or `v3`; probed when absent.
        #[serde(default)]
        api: Option<ApiVersion>,
        /// The optics and travel (`[backend.optics]`).
        #[serde(default)]
        optics: RigOptics,
    },
    /// The stage on a Sangaboard's serial port, the camera through the OpenFlexure server.
    Sangaboard {
        /// The serial port, e.g. `/dev/ttyUSB0` (or the double's pseudo-terminal).
        port: PathBuf,
        /// The OpenFlexure server serving the camera.
        camera_url: String,
        /// Its API, probed when absent.
        #[serde(default)]
        camera_api: Option<ApiVersion>,
        /// The optics and travel (`[backend.optics]`).
        #[serde(default)]
        optics: RigOptics,
    },
}

/// What the agent must be told about real optics and stage: they cannot be asked.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigOptics {
    /// Field of view width at the sample (full sensor), µm; height is ¾ of it.
    pub fov_width_um: f64,
    /// x/y movement per half-step, µm.
    pub xy_step_um: f64,
    /// Lowest position the agent may command, steps [x, y, z].
    pub travel_min_steps: [i64; 3],
    /// Highest position the agent may command, steps [x, y, z].
    pub travel_max_steps: [i64; 3],
}

impl Default for RigOptics {
    fn default() -> Self {
        // The 100×/1.25 oil objective on the Pi camera v2, and the 12 × 12 × 4 mm travel
        // centred on where the stage was zeroed.
        let (optics, stage) = (OpticsConfig::oil_100x(), StageConfig::default());
        let (xy, z) = (stage.xy_travel_steps, stage.z_travel_steps);
        Self {
            fov_width_um: optics.fov_width_um,
            xy_step_um: stage.xy_step_um,
            travel_min_steps: [-xy, -xy, -z],
            travel_max_steps: [xy, xy, z],
        }
    }
}

impl RigOptics {
    fn travel(&self) -> Result<Travel, HardwareError> {
        let [a, b, c] = self.travel_min_steps;
        let [d, e, f] = self.travel_max_steps;
        if a >= d || b >= e || c >= f {
            return Err(HardwareError::Invalid(
                "travel_min_steps must lie below travel_max_steps on every axis".into(),
            ));
        }
        if !(self.fov_width_um > 0.0 && self.xy_step_um > 0.0) {
            return Err(HardwareError::Invalid(
                "fov_width_um and xy_step_um must be positive".into(),
            ));
        }
        Ok(Travel {
            min: Steps3::new(a, b, c),
            max: Steps3::new(d, e, f),
        })
    }
}

/// An opened microscope: what procedures drive and what a scan plan needs to know.
pub struct Rig {
    /// The stage.
    pub stage: Box<dyn Stage + Send>,
    /// The camera.
    pub camera: Box<dyn Camera + Send>,
    /// The clock (virtual in simulation).
    pub clock: Box<dyn Clock + Send>,
    /// Field of view at the sample, µm (width, height).
    pub fov_um: (f64, f64),
    /// x/y movement per step, µm.
    pub xy_step_um: f64,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig")
            .field("fov_um", &self.fov_um)
            .field("xy_step_um", &self.xy_step_um)
            .finish_non_exhaustive()
    }
}

/// The agent's microscope between jobs: a simulator keeps its world (stage position, time)
/// from job to job; real hardware is reopened for each job, which also recovers a lost link.
#[derive(Debug, Clone)]
pub enum Machine {
    /// A simulated microscope and its scenario.
    Sim(SimMicroscope, Box<Scenario>),
    /// Real hardware (or a double of it), opened on demand.
    Device(Backend),
}

impl Machine {
    /// Builds the machine a config names (reads a scenario; touches no hardware yet).
    pub fn new(backend: &Backend) -> Result<Self, HardwareError> {
        let scenario = match backend {
            Backend::Sim => Scenario::default_blood(),
            Backend::SimScenario { scenario } => {
                Scenario::load(scenario).map_err(|e| HardwareError::Invalid(e.to_string()))?
            }
            other => return Ok(Machine::Device(other.clone())),
        };
        Ok(Machine::Sim(
            SimMicroscope::new(scenario.clone()),
            Box::new(scenario),
        ))
    }

    /// Opens the stage and camera (blocking I/O: call it from a blocking thread).
    pub fn open(&self) -> Result<Rig, HardwareError> {
        match self {
            Machine::Sim(m, scenario) => Ok(Rig {
                stage: Box::new(m.stage()),
                camera: Box::new(m.camera()),
                clock: Box::new(m.clock()),
                fov_um: scenario.optics.fov_um(),
                xy_step_um: scenario.stage.xy_step_um,
            }),
            Machine::Device(Backend::Openflexure { url, api, optics }) => {
                let travel = optics.travel()?;
                let of = OpenFlexure::connect(url, *api)?;
                let clock = RealClock::default();
                Ok(Rig {
                    stage: Box::new(of.stage(travel)),
                    camera: Box::new(of.camera(clock.clone())),
                    clock: Box::new(clock),
                    fov_um: fov(optics),
                    xy_step_um: optics.xy_step_um,
                })
            }
            #[cfg(unix)]
            Machine::Device(Backend::Sangaboard {
                port,
                camera_url,
                camera_api,
                optics,
            }) => {
                let travel = optics.travel()?;
                let stage = crate::hardware::sangaboard::SangaboardStage::open(port, travel)?;
                let of = OpenFlexure::connect(camera_url, *camera_api)?;
                let clock = RealClock::default();
                Ok(Rig {
                    stage: Box::new(stage),
                    camera: Box::new(of.camera(clock.clone())),
                    clock: Box::new(clock),
                    fov_um: fov(optics),
                    xy_step_um: optics.xy_step_um,
                })
            }
            Machine::Device(other) => Err(HardwareError::Invalid(format!(
                "backend {other:?} is not available on this platform"
            ))),
        }
    }
}

fn fov(optics: &RigOptics) -> (f64, f64) {
    (optics.fov_width_um, optics.fov_width_um * 0.75)
}
