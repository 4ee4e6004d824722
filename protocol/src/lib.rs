//! Wire types shared by the bloodscan server and agent: one versioned JSON API.
//!
//! Every HTTP path of the agent and coordinator API lives under [`API_PREFIX`]; a breaking change
//! to any type here means a new version, never an edit in place.

/// The API generation this crate describes.
pub const API_VERSION: &str = "v1";

/// The path prefix of every API route.
pub const API_PREFIX: &str = "/api/v1";

pub mod diagnostics;

pub use diagnostics::{
    CurveRecord, CurveSample, Decision, FitRecord, MoveRecord, StackDiagnostics, StackImage,
    StackOutcome,
};
