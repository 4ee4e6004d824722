//! The interface the jobs domain calls to keep its state: every operation one atomic step of
//! the lifecycle, judged by the domain's own rules ([`super::fence::check`],
//! [`super::lifecycle::after_attempt`]). One implementation per engine; one conformance suite
//! (`server/tests/job_store.rs`) holds them all to the same behaviour.

use async_trait::async_trait;
use bloodscan_protocol::StackDiagnostics;
use bloodscan_protocol::api::{
    AttemptOutcome, ImageRef, JobEvent, JobSpec, JobView, StackReceipt, StackSummary, StackUpload,
};

use super::access::Scope;
use super::error::JobError;
use super::fence::Fenced;
use super::lifecycle::JobState;

/// An authenticated, enrolled, unrevoked microscope, as the queue knows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Agent {
    /// Row id.
    pub id: i64,
    /// Its name.
    pub name: String,
    /// Its objective, for targeting.
    pub objective: String,
    /// The clinic it belongs to now, whose queued jobs it may take.
    pub clinic_id: i64,
}

/// Which claimers a job that became claimable can wake.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum JobTarget {
    /// The one microscope of this name.
    Microscope(String),
    /// Any microscope of this clinic with this objective.
    Objective {
        /// The job's clinic.
        clinic_id: i64,
        /// The objective.
        objective: String,
    },
    /// Not known to the caller: wake everyone.
    Unknown,
}

impl JobTarget {
    /// The target as a short text (`m:NAME`, `o:CLINIC:OBJECTIVE`, `*`), for a message to
    /// other servers.
    pub fn key(&self) -> String {
        match self {
            JobTarget::Microscope(name) => format!("m:{name}"),
            JobTarget::Objective {
                clinic_id,
                objective,
            } => format!("o:{clinic_id}:{objective}"),
            JobTarget::Unknown => "*".to_owned(),
        }
    }

    /// The target a [`JobTarget::key`] names (anything else: everyone).
    pub fn from_key(key: &str) -> JobTarget {
        if let Some(name) = key.strip_prefix("m:") {
            JobTarget::Microscope(name.to_owned())
        } else if let Some((clinic, objective)) =
            key.strip_prefix("o:").and_then(|k| k.split_once(':'))
            && let Ok(clinic_id) = clinic.parse()
        {
            JobTarget::Objective {
                clinic_id,
                objective: objective.to_owned(),
            }
        } else {
            JobTarget::Unknown
        }
    }

    /// From a job row's two target columns and its clinic.
    pub fn of(microscope: Option<String>, objective: Option<String>, clinic_id: i64) -> JobTarget {
        match (microscope, objective) {
            (Some(m), _) => JobTarget::Microscope(m),
            (None, Some(objective)) => JobTarget::Objective {
                clinic_id,
                objective,
            },
            (None, None) => JobTarget::Unknown,
        }
    }
}

/// A job to queue, checked.
#[derive(Debug, Clone)]
pub struct NewJob<'a> {
    /// The job's id (a fresh UUID).
    pub id: &'a str,
    /// The submitting user's row id.
    pub submitted_by: i64,
    /// The submitting user's name, for the event log.
    pub username: &'a str,
    /// The clinic it is submitted in (the submitter coordinates it).
    pub clinic_id: i64,
    /// A repeated key of the same user returns the first job (keys are each user's own).
    pub idempotency_key: Option<&'a str>,
    /// The scan.
    pub spec: &'a JobSpec,
    /// Attempts before the job fails.
    pub max_attempts: u32,
    /// The job whose marked fields it scans again, if it is a rescan.
    pub rescan_of: Option<&'a str>,
    /// When.
    pub now_ms: i64,
}

/// What a submission did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Submitted {
    /// A new job with this id.
    New(String),
    /// The idempotency key's earlier job, same scan.
    Existing(String),
}

/// A lease granted by a claim.
#[derive(Debug, Clone, PartialEq)]
pub struct Claimed {
    /// The job.
    pub job_id: String,
    /// The attempt now holding it.
    pub attempt: u32,
    /// What to scan.
    pub spec: JobSpec,
    /// Sites already stored by earlier attempts, ascending.
    pub completed_sites: Vec<u32>,
}

/// What a heartbeat found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Beat {
    /// The lease runs on.
    Renewed,
    /// The job was cancelled or timed out: stop.
    Stop,
}

/// Running jobs whose attempt ended without success, by where the retry rule sent them.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Ended {
    /// Jobs back in the queue, by target.
    pub requeued: Vec<JobTarget>,
    /// Jobs failed at the retry limit.
    pub failed: u32,
}

impl Ended {
    /// Counts one job: re-queued for `Some(target)`, failed for `None`.
    pub fn count(&mut self, requeued: Option<JobTarget>) {
        match requeued {
            Some(target) => self.requeued.push(target),
            None => self.failed += 1,
        }
    }
}

/// One batch of the reaper's work.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReapBatch {
    /// Jobs whose lease expired.
    pub expired: Ended,
    /// Jobs past the hard cap.
    pub timed_out: u32,
    /// The batch was full: more may be waiting.
    pub more: bool,
}

/// A stack to store, checked, with the hash of its content.
#[derive(Debug, Clone, Copy)]
pub struct NewStack<'a> {
    /// What the agent sent.
    pub upload: &'a StackUpload,
    /// SHA-256 of the content that identifies the site's result, whichever attempt sends it.
    pub content_sha256: &'a str,
    /// When.
    pub now_ms: i64,
}

/// One stored site with everything a reviewer sees: position, the whole diagnostics record and
/// its kept images (each tagged with its record index in `diagnostics.stack`).
#[derive(Debug, Clone)]
pub struct SiteRecord {
    /// Site in scan order.
    pub site_index: u32,
    /// The attempt that stored it.
    pub attempt: u32,
    /// Stage x, steps.
    pub x_steps: i64,
    /// Stage y, steps.
    pub y_steps: i64,
    /// The focus procedure's record.
    pub diagnostics: StackDiagnostics,
    /// Kept images in stack order.
    pub images: Vec<ImageRef>,
    /// When the server stored it, ms (its stills were taken shortly before).
    pub stored_ms: i64,
}

impl SiteRecord {
    /// Its stage position, as the grid fit reads it.
    pub fn placed(&self) -> super::grid::Placed {
        super::grid::Placed {
            site_index: self.site_index,
            x_steps: self.x_steps,
            y_steps: self.y_steps,
        }
    }

    /// The focused image, if it was kept.
    pub fn focused_image(&self) -> Option<&ImageRef> {
        let record = self.diagnostics.focused_record()?;
        self.images.iter().find(|i| i.record_index == record)
    }
}

/// The jobs domain's storage: queue state, attempts, events, stacks and blob records.
#[async_trait]
pub trait JobStore: Send + Sync + std::fmt::Debug + 'static {
    /// Queues a job, or finds the idempotency key's earlier one; a target microscope that is
    /// not the job's clinic's (or unknown: the two read alike) is invalid, and a reused key with
    /// another scan a conflict.
    async fn submit(&self, job: NewJob<'_>) -> Result<Submitted, JobError>;

    /// One job, if it exists within `scope` (one outside it is as absent as an unknown id).
    async fn job(&self, id: &str, scope: Scope) -> Result<Option<JobView>, JobError>;

    /// Jobs within `scope` that pass `filter`, newest first.
    async fn jobs(
        &self,
        scope: Scope,
        filter: JobFilter<'_>,
        limit: u32,
    ) -> Result<Vec<JobView>, JobError>;

    /// Every clinic, as (id, name), by name.
    async fn clinics(&self) -> Result<Vec<(i64, String)>, JobError>;

    /// Moves the microscope `name` to the clinic `clinic_id`: the queued jobs of its old clinic
    /// are no longer its to take, and a job it is running finishes under the clinic it was
    /// submitted in, as that job's event log says. None when there is no such microscope.
    async fn move_microscope(
        &self,
        name: &str,
        clinic_id: i64,
        now_ms: i64,
    ) -> Result<Option<bloodscan_protocol::clinics::Moved>, JobError>;

    /// True when a job within `scope` holds the blob.
    async fn blob_visible(&self, sha256: &str, scope: Scope) -> Result<bool, JobError>;

    /// A job's event log, oldest first.
    async fn events(&self, id: &str) -> Result<Vec<JobEvent>, JobError>;

    /// Leases the best job for `agent` now: the job it already holds (resumed under a new
    /// attempt), else the queued job it may take of highest priority, then oldest.
    async fn claim(
        &self,
        agent: &Agent,
        now_ms: i64,
        lease_expires_ms: i64,
    ) -> Result<Option<Claimed>, JobError>;

    /// Fences a request of `attempt` (a read; writes fence themselves).
    async fn fence(&self, agent: &Agent, job_id: &str, attempt: u32) -> Result<Fenced, JobError>;

    /// Renews the current attempt's lease and records its progress.
    async fn heartbeat(
        &self,
        agent: &Agent,
        job_id: &str,
        attempt: u32,
        progress_json: &str,
        lease_expires_ms: i64,
    ) -> Result<Beat, JobError>;

    /// Ends the current attempt: success needs every site stored; a failure re-queues the job
    /// under the retry rule. Returns the target to wake when the job went back in the queue.
    async fn complete(
        &self,
        agent: &Agent,
        job_id: &str,
        attempt: u32,
        outcome: AttemptOutcome,
        reason: &str,
        now_ms: i64,
    ) -> Result<Option<JobTarget>, JobError>;

    /// Cancels a queued or running job with the reason given.
    async fn cancel(&self, job_id: &str, why: &str, now_ms: i64) -> Result<(), JobError>;

    /// At most `limit` jobs of each kind: past the cap on running time (timed out), and with an
    /// expired lease (re-queued, or failed at the retry limit).
    async fn reap(&self, now_ms: i64, max_run_ms: i64, limit: u32) -> Result<ReapBatch, JobError>;

    /// Revokes the microscope `name`: its token stops working and the jobs it holds end their
    /// attempt under the retry rule.
    async fn revoke(&self, name: &str, now_ms: i64) -> Result<Ended, JobError>;

    /// Jobs by clinic and state, every clinic's every state listed.
    async fn depth(&self) -> Result<Vec<(String, JobState, i64)>, JobError>;

    /// When the oldest queued job was submitted, if one waits.
    async fn oldest_queued_ms(&self) -> Result<Option<i64>, JobError>;

    /// Stores a finished site once, fenced; the same content again is a duplicate.
    async fn store_stack(
        &self,
        agent: &Agent,
        job_id: &str,
        stack: NewStack<'_>,
    ) -> Result<StackReceipt, JobError>;

    /// A job's stored stacks in site order.
    async fn stacks(&self, job_id: &str) -> Result<Vec<StackSummary>, JobError>;

    /// One stack's diagnostics record, if stored.
    async fn diagnostics(
        &self,
        job_id: &str,
        site_index: u32,
    ) -> Result<Option<StackDiagnostics>, JobError>;

    /// A job's stored sites in site order, or only `site` when given.
    async fn site_records(
        &self,
        job_id: &str,
        site: Option<u32>,
    ) -> Result<Vec<SiteRecord>, JobError>;

    /// The size of a recorded blob (its bytes are then durable in the blob store).
    async fn blob_size(&self, sha256: &str) -> Result<Option<u64>, JobError>;

    /// The store identity written at the first start, if any.
    async fn store_identity(&self) -> Result<Option<String>, JobError>;

    /// Writes `store_id` as the store identity unless one is written already; the identity the
    /// database then carries (of two servers starting at once, the first one's).
    async fn claim_store_identity(&self, store_id: &str, now_ms: i64) -> Result<String, JobError>;

    /// How many blobs the database records.
    async fn recorded_blobs(&self) -> Result<u64, JobError>;

    /// A job's grid and the stage positions of its stored sites near `around` (within
    /// [`super::grid::neighbourhood`]); None for an unknown job.
    async fn site_positions(
        &self,
        job_id: &str,
        around: u32,
    ) -> Result<Option<super::grid::Neighbourhood>, JobError>;

    /// Those of `candidates` no blob row names (files the blob store holds for nobody).
    async fn unrecorded_blobs(&self, candidates: &[String]) -> Result<Vec<String>, JobError>;

    /// The size of a blob one of the job's attempts uploaded, if one did.
    async fn held_blob_size(&self, job_id: &str, sha256: &str) -> Result<Option<u64>, JobError>;

    /// Records a blob committed to the blob store as the job's, in one step with the fence: a
    /// lease lost while the body streamed in refuses it.
    async fn record_blob(&self, agent: &Agent, blob: NewBlob<'_>)
    -> Result<BlobRecorded, JobError>;

    /// Tells the other servers on this store that jobs for `targets` became claimable (a store
    /// only one server uses has no one to tell).
    async fn announce(&self, _targets: &[JobTarget]) -> Result<(), JobError> {
        Ok(())
    }

    /// The targets other servers announce, as they do; None for a store no other server
    /// shares. The stream ends when the connection behind it breaks.
    async fn claimable_elsewhere(
        &self,
    ) -> Result<Option<futures_util::stream::BoxStream<'static, JobTarget>>, JobError> {
        Ok(None)
    }

    /// The stacks of the `jobs` most recently started scans, each with the microscope whose
    /// attempt stored it, by microscope, scan start, job and site (the fleet's focus quality);
    /// with `microscope`, that microscope's stacks of the `jobs` scans it most recently worked on.
    async fn recent_stacks(
        &self,
        scope: Scope,
        jobs: u32,
        microscope: Option<&str>,
    ) -> Result<Vec<StackFacts>, JobError>;

    /// A job's review: status, marks and rescans; None for an unknown job.
    async fn review(
        &self,
        job_id: &str,
    ) -> Result<Option<bloodscan_protocol::review::ReviewView>, JobError>;

    /// Sets a job's review status as [`super::review::judge_status`] allows, logged.
    async fn set_review(&self, change: super::review::StatusChange<'_>) -> Result<(), JobError>;

    /// Sets or clears a stored field's mark, logged; the first mark puts the scan in review.
    async fn mark_field(&self, change: super::review::MarkChange<'_>) -> Result<(), JobError>;

    /// The objective the microscope `name` enrolled with, if known.
    async fn objective_of(&self, name: &str) -> Result<Option<String>, JobError>;

    /// Every marked field of a job within `scope` with the machine's verdict (only
    /// `microscope`'s, when given), newest mark first.
    async fn marked_stacks(
        &self,
        scope: Scope,
        microscope: Option<&str>,
    ) -> Result<Vec<MarkedStack>, JobError>;
}

/// Which jobs a list keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct JobFilter<'a> {
    /// Only jobs in this state.
    pub state: Option<JobState>,
    /// Only jobs of the clinic of this name.
    pub clinic: Option<&'a str>,
    /// Only jobs whose review stands so.
    pub review: Option<bloodscan_protocol::ReviewStatus>,
}

/// A field a reviewer marked, with the machine's verdict on it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MarkedStack {
    /// The microscope whose attempt stored it.
    pub microscope: String,
    /// The job's clinic.
    pub clinic: String,
    /// Its job.
    pub job_id: String,
    /// Its site.
    pub site_index: u32,
    /// The machine flagged it for a reviewer ([`super::review::machine_flagged`]).
    pub machine_flagged: bool,
    /// The machine kept a usable image (not failed, sample found).
    pub machine_usable: bool,
    /// The reviewer's mark.
    pub mark: bloodscan_protocol::FieldMark,
    /// When it was set, ms.
    pub marked_ms: i64,
}

/// One stored stack, as the fleet's focus-quality review reads it.
#[derive(Debug, Clone)]
pub struct StackFacts {
    /// The microscope whose attempt stored it.
    pub microscope: String,
    /// The job's clinic.
    pub clinic: String,
    /// Its job.
    pub job_id: String,
    /// The job's sample.
    pub sample_id: String,
    /// When the scan started (or was submitted).
    pub at_ms: i64,
    /// Stage x, steps.
    pub x_steps: i64,
    /// Stage y, steps.
    pub y_steps: i64,
    /// The sharpest image's record.
    pub sharpest_index: Option<i64>,
    /// The fitted peak, steps.
    pub fitted_peak_z_steps: Option<f64>,
    /// Modelled time of the site, s.
    pub modelled_s: f64,
    /// Restarts of the focus procedure.
    pub restarts: Option<i64>,
    /// Measured lag between sweep and second curve, steps.
    pub lag_steps: Option<f64>,
    /// Images per stack in the job's spec.
    pub images: Option<i64>,
    /// The z step the agent flagged as suspect (implied by a full sweep's peak width) and the
    /// one it was configured with, µm; none when it flagged none.
    pub z_step_suspect_um: Option<(f64, f64)>,
}

/// A blob an attempt uploaded, committed to the blob store.
#[derive(Debug, Clone, Copy)]
pub struct NewBlob<'a> {
    /// The job it was uploaded for.
    pub job_id: &'a str,
    /// The attempt that uploaded it.
    pub attempt: u32,
    /// Its hex SHA-256.
    pub sha256: &'a str,
    /// Its length.
    pub size_bytes: u64,
    /// Now.
    pub now_ms: i64,
}

/// What recording a blob changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlobRecorded {
    /// No job held these bytes before.
    pub new_blob: bool,
    /// This job did not hold them before (false: a retried upload).
    pub new_for_job: bool,
}
