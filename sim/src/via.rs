//! How a run reaches the simulated microscope: directly on the virtual clock, or through a real
//! backend and its device double (real pty, real sockets, real time), so evaluations and demos
//! exercise the hardware path end to end.

use std::str::FromStr;

use crate::SimMicroscope;
use crate::fault::Fault;
use crate::openflexure_double;
use crate::realtime::RealtimeSim;
use bloodscan_microscope::device::{Device, OpenflexureDevice, SangaboardDevice};
use bloodscan_microscope::hardware::HardwareError;
use bloodscan_microscope::hardware::openflexure::ApiVersion;

/// How the procedures reach the simulated microscope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Via {
    /// Directly, on the virtual clock.
    Direct,
    /// Through the `sangaboard` backend over a pseudo-terminal (camera over OpenFlexure v3
    /// HTTP), in real time × `speed`.
    Sangaboard {
        /// Virtual seconds per real second.
        speed: f64,
    },
    /// Through the `openflexure` backend over loopback HTTP, in real time × `speed`.
    Openflexure {
        /// The API generation served.
        api: ApiVersion,
        /// Virtual seconds per real second.
        speed: f64,
    },
}

impl FromStr for Via {
    type Err = HardwareError;
    fn from_str(s: &str) -> Result<Self, HardwareError> {
        let (name, speed) = match s.split_once('@') {
            Some((n, x)) => (
                n,
                x.parse::<f64>()
                    .map_err(|_| HardwareError::Invalid(format!("--via {s}: speed {x:?}")))?,
            ),
            None => (s, 1.0),
        };
        Ok(match name {
            "direct" => Via::Direct,
            "sangaboard" => Via::Sangaboard { speed },
            "openflexure-v2" => Via::Openflexure {
                api: ApiVersion::V2,
                speed,
            },
            "openflexure-v3" => Via::Openflexure {
                api: ApiVersion::V3,
                speed,
            },
            other => {
                return Err(HardwareError::Invalid(format!(
                    "--via {other:?}: direct, sangaboard, openflexure-v2 or openflexure-v3 (optionally @SPEED)"
                )));
            }
        })
    }
}

/// Doubles serving one simulated microscope, and the backend config that reaches them; they stop
/// when this is dropped.
pub struct Served {
    /// The device that reaches them.
    pub device: Device,
    _handles: Vec<Box<dyn std::any::Any + Send>>,
}

impl std::fmt::Debug for Served {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Served")
            .field("device", &self.device)
            .finish_non_exhaustive()
    }
}

/// Serves `microscope` through the doubles `via` needs, on loopback and a fresh pty.
pub fn serve(microscope: SimMicroscope, via: Via) -> Result<Served, HardwareError> {
    let io = |e: std::io::Error| HardwareError::Invalid(format!("serving the double: {e}"));
    let loopback = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    match via {
        Via::Direct => Err(HardwareError::Invalid(
            "the direct simulator needs no double".into(),
        )),
        Via::Openflexure { api, speed } => {
            let sim = RealtimeSim::new(microscope, speed)?;
            let served = openflexure_double::spawn(sim, api, Fault::None, loopback).map_err(io)?;
            Ok(Served {
                device: Device::Openflexure(OpenflexureDevice {
                    url: served.url(),
                    api: None,
                    optics: Default::default(),
                }),
                _handles: vec![Box::new(served)],
            })
        }
        #[cfg(unix)]
        Via::Sangaboard { speed } => {
            let sim = RealtimeSim::new(microscope, speed)?;
            let camera =
                openflexure_double::spawn(sim.clone(), ApiVersion::V3, Fault::None, loopback)
                    .map_err(io)?;
            let board = crate::sangaboard_double::spawn(sim, Fault::None)?;
            Ok(Served {
                device: Device::Sangaboard(SangaboardDevice {
                    port: board.path().to_owned(),
                    camera_url: camera.url(),
                    camera_api: None,
                    optics: Default::default(),
                }),
                _handles: vec![Box::new(board), Box::new(camera)],
            })
        }
        #[cfg(not(unix))]
        Via::Sangaboard { .. } => Err(HardwareError::Invalid("no pseudo-terminals here".into())),
    }
}
