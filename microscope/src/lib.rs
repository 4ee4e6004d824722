//! The microscope as bloodscan drives it: the hardware boundary and its device backends, and the
//! focus procedures that run on any of them.
//!
//! Data flows one way: [`hardware`] (the `Stage`, `Camera` and `Clock` traits; the OpenFlexure
//! HTTP and Sangaboard serial backends) and [`device`] (opening what a config names) →
//! [`procedures`] (autofocus, smart stack, scan) → diagnostics and kept images ([`metadata`]).
//! Nothing here knows the simulator or the server: the agent links this crate into the device
//! build, and `bloodscan-sim` drives the same procedures on its simulated microscope.

pub mod device;
pub mod hardware;
pub mod metadata;
pub mod procedures;
