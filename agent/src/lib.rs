//! The bloodscan agent on each microscope: hardware backends, autofocus procedures, and the link
//! to the server.
//!
//! Today it holds the image-file input used by `bloodscan-agent sharpness`; the hardware traits,
//! the simulator, the procedures and the server link arrive with their issues.

pub mod backend;
pub mod evaluate;
pub mod hardware;
pub mod image_file;
pub mod link;
pub mod metadata;
pub mod plot;
pub mod procedures;
pub mod sim;
