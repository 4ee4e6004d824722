//! Which microscope the agent drives, as its config's `[backend]` names it, and the [`Machine`]
//! that opens it as a [`Rig`] for each job.

#[cfg(feature = "sim")]
use std::path::PathBuf;

use bloodscan_microscope::device::{Device, OpenflexureDevice, Rig, SangaboardDevice};
use bloodscan_microscope::hardware::HardwareError;
use serde::Deserialize;

/// Which hardware the agent drives (`[backend]` in the agent config).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Backend {
    /// The simulated microscope (only in a build with the `sim` feature).
    #[cfg(feature = "sim")]
    Sim,
    /// The simulated microscope from a scenario file (only with the `sim` feature).
    #[cfg(feature = "sim")]
    SimScenario {
        /// The scenario (TOML).
        scenario: PathBuf,
    },
    /// Stage and camera through the OpenFlexure server on the Pi.
    Openflexure(OpenflexureDevice),
    /// The stage on a Sangaboard's serial port, the camera through the OpenFlexure server.
    Sangaboard(SangaboardDevice),
}

impl From<Device> for Backend {
    fn from(device: Device) -> Self {
        match device {
            Device::Openflexure(d) => Backend::Openflexure(d),
            Device::Sangaboard(d) => Backend::Sangaboard(d),
        }
    }
}

/// The agent's microscope between jobs: a simulator keeps its world (stage position, time)
/// from job to job; real hardware is reopened for each job, which also recovers a lost link.
#[derive(Debug, Clone)]
pub enum Machine {
    /// A simulated microscope.
    #[cfg(feature = "sim")]
    Sim(bloodscan_sim::SimMicroscope),
    /// Real hardware (or a double of it), opened on demand.
    Device(Device),
}

impl Machine {
    /// Builds the machine a config names (reads a scenario; touches no hardware yet).
    pub fn new(backend: &Backend) -> Result<Self, HardwareError> {
        match backend {
            #[cfg(feature = "sim")]
            Backend::Sim => Ok(Machine::Sim(bloodscan_sim::SimMicroscope::new(
                bloodscan_sim::scenario::Scenario::default_blood(),
            ))),
            #[cfg(feature = "sim")]
            Backend::SimScenario { scenario } => {
                let scenario = bloodscan_sim::scenario::Scenario::load(scenario)
                    .map_err(|e| HardwareError::Invalid(e.to_string()))?;
                Ok(Machine::Sim(bloodscan_sim::SimMicroscope::new(scenario)))
            }
            Backend::Openflexure(d) => Ok(Machine::Device(Device::Openflexure(d.clone()))),
            Backend::Sangaboard(d) => Ok(Machine::Device(Device::Sangaboard(d.clone()))),
        }
    }

    /// Opens the stage and camera (blocking I/O: call it from a blocking thread).
    pub fn open(&self) -> Result<Rig, HardwareError> {
        match self {
            #[cfg(feature = "sim")]
            Machine::Sim(m) => Ok(m.rig()),
            Machine::Device(d) => d.open(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize)]
    struct Config {
        backend: Backend,
    }

    fn parse(toml_text: &str) -> Result<Backend, String> {
        toml::from_str::<Config>(toml_text)
            .map(|c| c.backend)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn device_backends_read_their_tables_and_refuse_unknown_keys() {
        let of =
            parse("[backend]\nkind = \"openflexure\"\nurl = \"http://pi:5000\"\napi = \"v3\"\n");
        match of {
            Ok(Backend::Openflexure(d)) => {
                assert_eq!(d.url, "http://pi:5000");
                assert_eq!(d.optics, Default::default());
            }
            other => panic!("{other:?}"),
        }
        let board = "[backend]\nkind = \"sangaboard\"\nport = \"/dev/ttyUSB0\"\ncamera_url = \"http://pi:5000\"\n[backend.optics]\nfov_width_um = 320.0\n";
        match parse(board) {
            Ok(Backend::Sangaboard(d)) => assert_eq!(d.optics.fov_width_um, 320.0),
            other => panic!("{other:?}"),
        }
        let typo = parse(
            "[backend]\nkind = \"openflexure\"\nurl = \"http://pi:5000\"\napi_version = \"v3\"\n",
        );
        assert!(typo.is_err_and(|e| e.contains("api_version")));
    }

    #[cfg(feature = "sim")]
    #[test]
    fn the_simulator_is_a_backend_in_a_sim_build() {
        assert_eq!(parse("[backend]\nkind = \"sim\"\n"), Ok(Backend::Sim));
    }

    #[cfg(not(feature = "sim"))]
    #[test]
    fn a_device_build_refuses_the_simulator() {
        assert!(parse("[backend]\nkind = \"sim\"\n").is_err_and(|e| e.contains("sim")));
    }
}
