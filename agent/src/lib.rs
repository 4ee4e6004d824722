//! The bloodscan agent on each microscope: hardware backends, autofocus procedures, and the link
//! to the server.
//!
//! Data flows one way: `hardware` (the traits; the OpenFlexure and Sangaboard backends) and
//! `sim` (the simulated microscope and its device doubles) → `procedures` (autofocus, smart
//! stack, scan) → diagnostics → `link` (claim, heartbeat, spool, upload). `backend` opens what
//! the config names; `evaluate` judges methods against the simulator's ground truth.

pub mod backend;
pub mod evaluate;
pub mod hardware;
pub mod image_file;
pub mod link;
pub mod metadata;
pub mod plot;
pub mod procedures;
pub mod sim;
