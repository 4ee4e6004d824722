//! The simulated microscope and what is built on it: the device doubles, ground truth and the
//! evaluation of focus methods. None of it is in the device build of the agent.
//!
//! [`SimMicroscope`] ([`microscope`]) implements `bloodscan-microscope`'s hardware traits on a
//! virtual clock from a [`scenario`]: the slide ([`sample`]), optics and camera ([`render`]) and
//! stage mechanics ([`stage`]). [`realtime`] puts it on the wall clock for the OpenFlexure HTTP
//! and Sangaboard serial doubles ([`openflexure_double`], [`sangaboard_double`], with the
//! [`fault`]s they can show), which [`via`] serves to the real backends. [`evaluate`] judges
//! methods against its [`SimTruth`], [`suite`] over every scenario of a directory, and [`plot`]
//! draws the result; [`zseries`] and [`cli`] are
//! the developer's commands (`bloodscan-agent sim …`, `bloodscan-agent evaluate`).

pub mod cli;
pub mod evaluate;
pub mod fault;
pub mod microscope;
pub mod openflexure_double;
pub mod plot;
pub mod realtime;
pub mod render;
pub mod sample;
#[cfg(unix)]
pub mod sangaboard_double;
pub mod scenario;
pub mod stage;
pub mod suite;
pub mod via;
pub mod zseries;

pub use microscope::{SimCamera, SimClock, SimMicroscope, SimStage, SimTruth};
