//! The bloodscan agent on each microscope: claims scans from the server, runs them with
//! `bloodscan-microscope`'s procedures, spools and uploads every site.
//!
//! Data flows one way: [`backend`] opens the microscope the config names → the procedures scan →
//! each finished site goes through the [`link::sinks`] (save policy, spool, resume state, live
//! stream) → [`link::run`] uploads from the spool and reports to the server through
//! [`link::client`]. With the `sim` feature (on by default, off in the device build) the
//! simulated microscope is a backend too.

pub mod backend;
pub mod image_file;
pub mod link;
