//! Wire types shared by the bloodscan server and agent: one versioned JSON API.
//!
//! Every HTTP path of the agent and coordinator API lives under [`API_PREFIX`]; a breaking change
//! to any type here means a new version, never an edit in place.

/// The API generation this crate describes.
pub const API_VERSION: &str = "v1";

/// The path prefix of every API route.
pub const API_PREFIX: &str = "/api/v1";

/// The header a bloodscan server's `/healthz` always carries (its value `bloodscan-server/VERSION`),
/// by which an agent tells it from anything else listening at a configured address.
pub const SERVER_HEADER: &str = "x-bloodscan-server";

/// Most sites one scan may have (a 100 × 100 grid already exceeds the 12 mm travel at 40×).
pub const MAX_SITES: u32 = 10_000;

/// Most columns (or rows) one scan's grid may have.
pub const MAX_GRID_SIDE: u32 = 100;

/// Nominal z movement of one motor half-step, µm (the paper's 50 nm): turns `*_z_steps` into µm.
pub const NOMINAL_Z_STEP_UM: f64 = 0.05;

pub mod api;
pub mod clinics;
pub mod diagnostics;
pub mod method;
pub mod mosaic;
pub mod review;

pub use api::DEFAULT_MAX_FAILED_SITES_IN_A_ROW;
pub use diagnostics::{
    CurveRecord, CurveSample, Decision, FinalIx, FitRecord, MoveRecord, RecordIx, StackDiagnostics,
    StackImage, StackOutcome, SweepPace, TimeSpent, ZStepCheck,
};
pub use method::{Method, SavePolicy};
pub use review::{FieldMark, ReviewStatus};
