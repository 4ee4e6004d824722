//! Real microscopes (or their doubles) as a config names them, and opening one as a [`Rig`]: the
//! stage, camera and clock the procedures use, plus the optical facts a scan plan needs.

use std::path::PathBuf;

use serde::Deserialize;

use crate::hardware::openflexure::{ApiVersion, OpenFlexure};
use crate::hardware::{Camera, Clock, HardwareError, RealClock, Stage, Steps3, Travel};

/// Field of view width at the sample of the 100×/1.25 oil objective on the Pi camera v2, µm.
pub const OIL_100X_FOV_WIDTH_UM: f64 = 140.0;
/// x/y movement per half-step of the OpenFlexure Microscope's stage, µm.
pub const OPENFLEXURE_XY_STEP_UM: f64 = 0.088;
/// z movement per half-step of the OpenFlexure Microscope's stage, µm (what configs assume).
pub const OPENFLEXURE_Z_STEP_UM: f64 = bloodscan_protocol::NOMINAL_Z_STEP_UM;
/// How far above focus the objective may be commanded by default, µm: more than the paper's
/// sweep needs (75 µm above the previous stack), less than the working distance of the
/// 100×/1.25 oil objectives fitted to OpenFlexure microscopes.
pub const DEFAULT_Z_CLEARANCE_UM: f64 = 100.0;
/// Half of the OpenFlexure stage's x/y travel (12 mm) either side of where it was zeroed, steps.
pub const OPENFLEXURE_XY_TRAVEL_STEPS: i64 = 68_000;
/// Half of its z travel (4 mm) either side of where it was zeroed, steps.
pub const OPENFLEXURE_Z_TRAVEL_STEPS: i64 = 40_000;

/// Field of view at the sample (width, height), µm, from its width: the Pi camera's sensor is 4:3.
pub fn fov_um(fov_width_um: f64) -> (f64, f64) {
    (fov_width_um, fov_width_um * 0.75)
}

/// A microscope device: stage and camera on real hardware (or a double of it).
#[derive(Debug, Clone, PartialEq)]
pub enum Device {
    /// Stage and camera through the OpenFlexure server on the Pi.
    Openflexure(OpenflexureDevice),
    /// The stage on a Sangaboard's serial port, the camera through the OpenFlexure server.
    Sangaboard(SangaboardDevice),
}

/// Stage and camera through the OpenFlexure server (`kind = "openflexure"`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpenflexureDevice {
    /// The server, e.g. `http://127.0.0.1:5000`.
    pub url: String,
    /// `v2` or `v3`; probed when absent.
    #[serde(default)]
    pub api: Option<ApiVersion>,
    /// The optics and travel (`[backend.optics]`).
    #[serde(default)]
    pub optics: RigOptics,
}

/// The stage on a Sangaboard, the camera through the OpenFlexure server (`kind = "sangaboard"`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SangaboardDevice {
    /// The serial port, e.g. `/dev/ttyUSB0` (or the double's pseudo-terminal).
    pub port: PathBuf,
    /// The OpenFlexure server serving the camera.
    pub camera_url: String,
    /// Its API, probed when absent.
    #[serde(default)]
    pub camera_api: Option<ApiVersion>,
    /// The optics and travel (`[backend.optics]`).
    #[serde(default)]
    pub optics: RigOptics,
}

/// What the agent must be told about real optics and stage: they cannot be asked.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigOptics {
    /// Field of view width at the sample (full sensor), µm; height is ¾ of it.
    pub fov_width_um: f64,
    /// x/y movement per half-step, µm.
    pub xy_step_um: f64,
    /// z movement per half-step, µm: sweeps, stacks and clearances in µm are turned into steps
    /// with it.
    pub z_step_um: f64,
    /// How far above focus the objective may go before it meets the slide or coverslip, µm:
    /// no command goes further above the last known focus.
    pub clearance_um: f64,
    /// Lowest position the agent may command, steps [x, y, z].
    pub travel_min_steps: [i64; 3],
    /// Highest position the agent may command, steps [x, y, z].
    pub travel_max_steps: [i64; 3],
}

impl Default for RigOptics {
    fn default() -> Self {
        // The 100×/1.25 oil objective on the Pi camera v2, and the 12 × 12 × 4 mm travel
        // centred on where the stage was zeroed.
        let (xy, z) = (OPENFLEXURE_XY_TRAVEL_STEPS, OPENFLEXURE_Z_TRAVEL_STEPS);
        Self {
            fov_width_um: OIL_100X_FOV_WIDTH_UM,
            xy_step_um: OPENFLEXURE_XY_STEP_UM,
            z_step_um: OPENFLEXURE_Z_STEP_UM,
            clearance_um: DEFAULT_Z_CLEARANCE_UM,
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
        let positive = [
            self.fov_width_um,
            self.xy_step_um,
            self.z_step_um,
            self.clearance_um,
        ];
        if !positive.iter().all(|v| v.is_finite() && *v > 0.0) {
            return Err(HardwareError::Invalid(
                "fov_width_um, xy_step_um, z_step_um and clearance_um must be positive".into(),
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
    /// z movement per step as configured, µm.
    pub z_step_um: f64,
    /// The objective's clearance above focus as configured, µm.
    pub clearance_um: f64,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig")
            .field("fov_um", &self.fov_um)
            .field("xy_step_um", &self.xy_step_um)
            .finish_non_exhaustive()
    }
}

impl Device {
    /// Opens the stage and camera (blocking I/O: call it from a blocking thread).
    pub fn open(&self) -> Result<Rig, HardwareError> {
        match self {
            Device::Openflexure(OpenflexureDevice { url, api, optics }) => {
                let travel = optics.travel()?;
                let of = OpenFlexure::connect(url, *api)?;
                let clock = RealClock::default();
                Ok(Rig {
                    stage: Box::new(of.stage(travel, clock.clone())),
                    camera: Box::new(of.camera(clock.clone())),
                    clock: Box::new(clock),
                    fov_um: fov_um(optics.fov_width_um),
                    xy_step_um: optics.xy_step_um,
                    z_step_um: optics.z_step_um,
                    clearance_um: optics.clearance_um,
                })
            }
            #[cfg(unix)]
            Device::Sangaboard(SangaboardDevice {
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
                    fov_um: fov_um(optics.fov_width_um),
                    xy_step_um: optics.xy_step_um,
                    z_step_um: optics.z_step_um,
                    clearance_um: optics.clearance_um,
                })
            }
            #[cfg(not(unix))]
            Device::Sangaboard(_) => Err(HardwareError::Invalid(
                "the Sangaboard backend needs a Unix serial port".into(),
            )),
        }
    }
}
