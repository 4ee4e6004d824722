//! Request and reply bodies of API v1: enrolment, the job queue (claim, heartbeat, completion),
//! stack uploads, coordinator sessions and jobs, and the error body every failure carries.
//!
//! Times on the wire are milliseconds since the Unix epoch (`*_ms`); lengths are in steps.

use serde::{Deserialize, Serialize};

use crate::{Method, RecordIx, SavePolicy, StackDiagnostics};

/// The body of every error reply: a stable machine code and a sentence for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorBody {
    /// Stable code, e.g. `stale_attempt`, `invalid_request`, `unauthorized`.
    pub error: String,
    /// What went wrong, naming the field or object.
    pub message: String,
    /// The request field at fault (a path such as `spec.grid.overlap`), for a 422.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// What a microscope can do, used to match jobs to it.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Capabilities {
    /// The objective fitted, e.g. `100x-oil` or `40x`.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::name))]
    pub objective: String,
}

/// First contact of an agent: trade the one-time enrolment code for a token.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct EnrolRequest {
    /// The one-time code printed by `bloodscan-server microscope add`.
    pub code: String,
    /// The agent's version string.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::text_64))]
    pub agent_version: String,
    /// What the microscope can do.
    pub capabilities: Capabilities,
}

/// The agent's identity after enrolment. The token is shown once and stored hashed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct EnrolResponse {
    /// The microscope's name.
    pub microscope: String,
    /// Bearer token for every later request (prefix `bsm_`).
    pub token: String,
}

/// Which microscope may run a job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Target {
    /// This microscope only, by name.
    Microscope(String),
    /// Any microscope with this objective.
    Objective(String),
}

// By hand: the derived schema lets each variant's object carry other keys, which serde refuses.
#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for Target {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{AdditionalProperties, ObjectBuilder, OneOfBuilder};
        let variant = |key: &str, what: &str| {
            ObjectBuilder::new()
                .property(key, schemas::name())
                .required(key)
                .additional_properties(Some(AdditionalProperties::FreeForm(false)))
                .description(Some(what))
                .build()
        };
        OneOfBuilder::new()
            .item(variant("microscope", "This microscope only, by name."))
            .item(variant("objective", "Any microscope with this objective."))
            .description(Some("Which microscope may run a job."))
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for Target {}

/// The scan grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// Sites across, 1–100.
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 100))]
    pub columns: u32,
    /// Sites down, 1–100.
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 100))]
    pub rows: u32,
    /// Fraction of the field shared by neighbours, in [0, 0.95).
    #[cfg_attr(feature = "openapi", schema(minimum = 0.0, exclusive_maximum = 0.95))]
    pub overlap: f64,
}

impl Grid {
    /// Sites in the grid (saturating; validation bounds it).
    pub fn sites(&self) -> u32 {
        self.columns.saturating_mul(self.rows)
    }
}

/// The z-stack at each site.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StackSpec {
    /// Images per stack: odd, 3–31.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::odd_images))]
    pub images: u32,
    /// Spacing, steps (10 = the paper's 0.5 µm), 1–200.
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 200))]
    pub dz_steps: u32,
}

/// Everything a scan needs, as a coordinator submits it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    /// The clinic's sample identifier: 1–64 characters, none of them a control, bidi-control or
    /// line-separator character, no space at either end; stored in Unicode NFC.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::text_64))]
    pub sample_id: String,
    /// Where it may run.
    pub target: Target,
    /// The grid.
    pub grid: Grid,
    /// The stack at each site.
    pub stack: StackSpec,
    /// Focus method.
    pub method: Method,
    /// Images kept per site: `all`, `focused` or `focused:K` (K ≤ 15); the pattern is
    /// [`SavePolicy`]'s parser, checked against it in this crate's tests.
    #[cfg_attr(feature = "openapi", schema(value_type = String, pattern = "^(all|focused(:([0-9]|1[0-5]))?)$"))]
    pub save_policy: SavePolicy,
    /// Higher runs first; -100..=100.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = -100, maximum = 100, default = 0))]
    pub priority: i32,
    /// The scan stops, failed, after this many failed sites in a row (a dead device); 1–1000.
    #[serde(default = "default_max_failed_sites_in_a_row")]
    #[cfg_attr(feature = "openapi", schema(minimum = 1, maximum = 1000, default = 3))]
    pub max_failed_sites_in_a_row: u32,
    /// Only these sites of the grid (indices in snake order, each inside the grid, none twice):
    /// a rescan of marked fields; absent, the whole grid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::site_list))]
    pub sites: Option<Vec<u32>>,
}

impl JobSpec {
    /// How many sites the scan visits: its list's, else the whole grid's.
    pub fn site_count(&self) -> u32 {
        match &self.sites {
            Some(list) => u32::try_from(list.len()).unwrap_or(u32::MAX),
            None => self.grid.sites(),
        }
    }

    /// True when the scan visits `site_index`.
    pub fn visits(&self, site_index: u32) -> bool {
        match &self.sites {
            Some(list) => list.contains(&site_index),
            None => site_index < self.grid.sites(),
        }
    }

    /// The sites the scan visits, ascending.
    pub fn visited(&self) -> Vec<u32> {
        match &self.sites {
            Some(list) => {
                let mut list = list.clone();
                list.sort_unstable();
                list.dedup();
                list
            }
            None => (0..self.grid.sites()).collect(),
        }
    }
}

/// Failed sites in a row after which a scan stops when the job does not say.
pub const DEFAULT_MAX_FAILED_SITES_IN_A_ROW: u32 = 3;

fn default_max_failed_sites_in_a_row() -> u32 {
    DEFAULT_MAX_FAILED_SITES_IN_A_ROW
}

/// A coordinator's submission; the key makes a double click one job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct SubmitJob {
    /// The scan.
    pub spec: JobSpec,
    /// Resubmitting with the same key returns the first job (1–128 characters; each user's
    /// keys are their own).
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_text_128))]
    pub idempotency_key: Option<String>,
    /// The clinic it is for: one the submitter coordinates (may be left out when that is one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_name))]
    pub clinic: Option<String>,
}

/// The life of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for a microscope.
    Queued,
    /// Leased to a microscope.
    Running,
    /// Every site done.
    Succeeded,
    /// Given up: the agent failed it, or leases expired past the retry limit.
    Failed,
    /// Stopped by a coordinator.
    Cancelled,
    /// Ran past the hard cap on running time.
    TimedOut,
}

impl JobState {
    /// Every state, in life order.
    pub const ALL: [JobState; 6] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
        JobState::TimedOut,
    ];

    /// The name used on the wire and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
            JobState::TimedOut => "timed_out",
        }
    }

    /// Parses the wire name.
    pub fn parse(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|state| state.as_str() == s)
    }

    /// True once nothing more will happen to the job.
    pub fn is_final(self) -> bool {
        !matches!(self, JobState::Queued | JobState::Running)
    }
}

/// A job as the server reports it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobView {
    /// Job id (UUID).
    pub id: String,
    /// Current state.
    pub state: JobState,
    /// What was submitted.
    pub spec: JobSpec,
    /// Attempts started so far (the current one, while running).
    pub attempt: u32,
    /// The microscope holding or last holding the lease.
    pub microscope: Option<String>,
    /// Sites with a stored stack.
    pub sites_done: u32,
    /// Stored sites whose focus procedure failed (no usable image).
    #[serde(default)]
    pub sites_failed: u32,
    /// Stored sites whose stack a reviewer should check (unverified, failsafe tripped, or
    /// warned about).
    #[serde(default)]
    pub sites_flagged: u32,
    /// Sites in the grid.
    pub sites_total: u32,
    /// Why a queued job waits with no microscope able to take it (none enrolled with its
    /// objective, or its named microscope not active).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unschedulable: Option<String>,
    /// Why it failed, was cancelled or timed out.
    pub reason: Option<String>,
    /// Where its review stands.
    #[serde(default)]
    pub review_status: crate::review::ReviewStatus,
    /// The scan whose marked fields this one scans again, if it is a rescan.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rescan_of: Option<String>,
    /// Who submitted it (gone when the account was removed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub submitted_by: Option<String>,
    /// The clinic it was submitted in, for good.
    #[serde(default)]
    pub clinic: String,
    /// Submitted, ms since the epoch.
    pub created_ms: i64,
    /// First claimed.
    pub started_ms: Option<i64>,
    /// Reached a final state.
    pub finished_ms: Option<i64>,
}

/// An agent asking for work, waiting up to `wait_s` for one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ClaimRequest {
    /// Long-poll for at most this long, s (0–30).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(minimum = 0, maximum = 30, default = 0))]
    pub wait_s: u32,
}

/// A job leased to the claiming microscope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Lease {
    /// Job id.
    pub job_id: String,
    /// The fencing number: send it with every heartbeat, upload and completion.
    pub attempt: u32,
    /// What to scan.
    pub spec: JobSpec,
    /// Site indices (snake order) already stored by earlier attempts: skip them.
    pub completed_sites: Vec<u32>,
    /// Lease length: heartbeat well within it, s.
    pub lease_s: u32,
    /// When the lease ends unless renewed.
    pub lease_expires_ms: i64,
}

/// Where a running scan is.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Progress {
    /// Sites finished by the agent (stored or spooled).
    pub sites_done: u32,
    /// Free text for people, e.g. "site 14: second curve"; the server keeps the first
    /// [`MAX_PROGRESS_MESSAGE_CHARS`].
    #[serde(default)]
    pub message: String,
}

/// How much of a progress message the server keeps, in characters.
pub const MAX_PROGRESS_MESSAGE_CHARS: usize = 200;

/// A lease renewal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Heartbeat {
    /// The attempt that holds the lease.
    pub attempt: u32,
    /// Progress.
    pub progress: Progress,
}

/// The server's answer to a heartbeat: the renewed lease, and whether to stop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HeartbeatReply {
    /// New lease end.
    pub lease_expires_ms: i64,
    /// A coordinator cancelled the job: stop scanning and complete nothing.
    pub cancel: bool,
}

/// One uploaded image of a stack, already sent as a blob.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ImageRef {
    /// Lower-case hex SHA-256 of the JPEG bytes.
    pub sha256: String,
    /// Its record in the site's diagnostics (`diagnostics.stack[i]`, every capture, retakes
    /// included), not its position in the final stack; `stack_index` on the wire.
    #[serde(rename = "stack_index")]
    #[cfg_attr(feature = "openapi", schema(value_type = u32))]
    pub record_index: RecordIx,
    /// Stage z when taken, steps.
    pub z_steps: i64,
}

/// A finished site: its diagnostics and the images kept.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StackUpload {
    /// The attempt that holds the lease.
    pub attempt: u32,
    /// Site index in snake order.
    pub site_index: u32,
    /// Stage position of the site, steps.
    pub x_steps: i64,
    /// Stage position of the site, steps.
    pub y_steps: i64,
    /// The focus procedure's record.
    pub diagnostics: StackDiagnostics,
    /// The images kept (may be empty when the site failed).
    pub images: Vec<ImageRef>,
}

/// The server's receipt for a stack.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StackReceipt {
    /// Stored stack id.
    pub stack_id: i64,
    /// True when this site was already stored (a retry): nothing was written.
    pub duplicate: bool,
}

/// The receipt for a blob.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct BlobReceipt {
    /// The verified SHA-256.
    pub sha256: String,
    /// Stored size.
    pub size_bytes: u64,
    /// True when the blob was already stored.
    pub duplicate: bool,
}

/// How an attempt ended, in the agent's words.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum AttemptOutcome {
    /// Every site is uploaded.
    Succeeded,
    /// The agent gives the job up (hardware fault, no space…); `reason` says why.
    Failed,
}

/// The end of an attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Complete {
    /// The attempt that holds the lease.
    pub attempt: u32,
    /// How it ended.
    pub outcome: AttemptOutcome,
    /// Why, when it failed (1–1000 characters).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_text_1000))]
    pub reason: Option<String>,
}

/// A coordinator or reviewer logging in to the API.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Login {
    /// User name.
    pub username: String,
    /// Password.
    pub password: String,
}

/// A session token for the API (prefix `bsu_`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Session {
    /// Bearer token.
    pub token: String,
    /// The user's strongest role: `admin`, `programme`, `coordinator` or `reviewer`.
    pub role: String,
    /// Their role in each clinic.
    #[serde(default)]
    pub clinics: Vec<crate::clinics::Membership>,
    /// When it stops working.
    pub expires_ms: i64,
}

/// A cancellation, with a reason for the event log.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Cancel {
    /// Why (1–1000 characters).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_text_1000))]
    pub reason: Option<String>,
}

/// One entry of a job's event log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct JobEvent {
    /// When.
    pub at_ms: i64,
    /// What kind, e.g. `claimed`, `lease_expired`, `cancelled`.
    pub kind: String,
    /// The attempt it concerns, if any.
    pub attempt: Option<u32>,
    /// Details for people.
    pub detail: String,
}

/// A stored stack, as listed for review.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StackSummary {
    /// Stack id.
    pub id: i64,
    /// Site index in snake order.
    pub site_index: u32,
    /// Attempt that stored it.
    pub attempt: u32,
    /// Site position, steps.
    pub x_steps: i64,
    /// Site position, steps.
    pub y_steps: i64,
    /// How the focus procedure ended.
    pub outcome: String,
    /// Index of the largest JPEG in the final stack.
    pub sharpest_index: Option<u32>,
    /// Fitted peak z, steps.
    pub fitted_peak_z_steps: Option<f64>,
    /// Warnings raised.
    pub warnings: Vec<String>,
    /// Modelled procedure time, s.
    pub modelled_s: f64,
    /// SHA-256 of the stored images, in stack order.
    pub images: Vec<String>,
}

/// A microscope as listed for coordinators.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct MicroscopeView {
    /// Name.
    pub name: String,
    /// `pending` (not yet enrolled), `active` or `revoked`.
    pub status: String,
    /// What it can do (once enrolled).
    pub capabilities: Option<Capabilities>,
    /// Agent version it last reported.
    pub agent_version: Option<String>,
    /// Last request, ms since the epoch.
    pub last_seen_ms: Option<i64>,
    /// The clinic it belongs to.
    #[serde(default)]
    pub clinic: String,
}

/// An admin registering a microscope.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct NewMicroscope {
    /// Its name: 1–64 of `A-Z a-z 0-9 . _ -`, not starting with a dot.
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::name))]
    pub name: String,
    /// Its clinic (may be left out while the server has one clinic).
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(schema_with = schemas::optional_name))]
    pub clinic: Option<String>,
}

/// A registered microscope's one-time enrolment code, shown once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Enrolment {
    /// The microscope's name.
    pub name: String,
    /// Type this into the agent's config; it works once.
    pub enrolment_code: String,
}

/// The API document's string and number constraints that `utoipa`'s attributes cannot spell
/// once: the server's own checks (`bloodscan-server`'s `validate`) say the same, and schemathesis
/// holds the two together in both directions.
#[cfg(feature = "openapi")]
pub(crate) mod schemas {
    use utoipa::openapi::schema::{Object, ObjectBuilder, SchemaType, Type};

    /// A name: what the server's `validate::name` accepts.
    pub const NAME_PATTERN: &str = "^[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}$";

    /// Text people type: no control (C0, DEL, C1), bidi-control or line/paragraph-separator
    /// character anywhere, and no white space at either end.
    pub const TEXT_PATTERN: &str = concat!(
        "^[^\\s\\x00-\\x1f\\x7f-\\x9f\\u061c\\u200e\\u200f\\u2028\\u2029\\u202a-\\u202e\\u2066-\\u2069]",
        "(?:[^\\x00-\\x1f\\x7f-\\x9f\\u061c\\u200e\\u200f\\u2028\\u2029\\u202a-\\u202e\\u2066-\\u2069]*",
        "[^\\s\\x00-\\x1f\\x7f-\\x9f\\u061c\\u200e\\u200f\\u2028\\u2029\\u202a-\\u202e\\u2066-\\u2069])?$"
    );

    fn text(max_chars: usize, nullable: bool) -> Object {
        let kind = if nullable {
            SchemaType::from_iter([Type::String, Type::Null])
        } else {
            SchemaType::Type(Type::String)
        };
        ObjectBuilder::new()
            .schema_type(kind)
            .min_length(Some(1))
            .max_length(Some(max_chars))
            .pattern(Some(TEXT_PATTERN))
            .build()
    }

    /// A name.
    pub fn name() -> Object {
        ObjectBuilder::new()
            .schema_type(Type::String)
            .pattern(Some(NAME_PATTERN))
            .build()
    }

    /// A name, or null.
    pub fn optional_name() -> Object {
        ObjectBuilder::new()
            .schema_type(SchemaType::from_iter([Type::String, Type::Null]))
            .pattern(Some(NAME_PATTERN))
            .build()
    }

    /// Text of 1–64 characters.
    pub fn text_64() -> Object {
        text(64, false)
    }

    /// Optional text of 1–128 characters.
    pub fn optional_text_128() -> Object {
        text(128, true)
    }

    /// Optional text of 1–1000 characters.
    pub fn optional_text_1000() -> Object {
        text(1000, true)
    }

    /// A list of `[z, "max" | "min"]` pairs (serde's tuples, which the derive leaves unbounded).
    pub fn turning_points() -> utoipa::openapi::schema::Array {
        use utoipa::openapi::schema::{ArrayBuilder, ArrayItems};
        let pair = ArrayBuilder::new()
            .prefix_items([
                ObjectBuilder::new().schema_type(Type::Number).build(),
                ObjectBuilder::new().schema_type(Type::String).build(),
            ])
            .items(ArrayItems::False)
            .min_items(Some(2))
            .max_items(Some(2))
            .build();
        let pair = utoipa::openapi::RefOr::T(utoipa::openapi::schema::Schema::Array(pair));
        ArrayBuilder::new()
            .items(ArrayItems::RefOrSchema(Box::new(pair)))
            .build()
    }

    /// A site list: unique indices inside the largest grid.
    pub fn site_list() -> utoipa::openapi::schema::Array {
        use utoipa::openapi::schema::{ArrayBuilder, ArrayItems};
        let index = ObjectBuilder::new()
            .schema_type(Type::Integer)
            .minimum(Some(0))
            .maximum(Some(crate::MAX_SITES - 1))
            .build();
        let index = utoipa::openapi::RefOr::T(utoipa::openapi::schema::Schema::Object(index));
        ArrayBuilder::new()
            .schema_type(SchemaType::from_iter([Type::Array, Type::Null]))
            .items(ArrayItems::RefOrSchema(Box::new(index)))
            .min_items(Some(1))
            .max_items(Some(crate::MAX_SITES as usize))
            .unique_items(true)
            .build()
    }

    /// An odd image count, 3–31.
    pub fn odd_images() -> Object {
        ObjectBuilder::new()
            .schema_type(Type::Integer)
            .enum_values(Some((3..=31u32).step_by(2)))
            .build()
    }
}
