//! The jobs domain: a scan's lifecycle from submission to its final state. Claims by
//! long-poll (a job wakes one waiting claimer that can take it), leases renewed by heartbeat
//! and fenced by attempt number ([`fence`]), completion and the retry rule ([`lifecycle`]),
//! cancellation, revocation, the reaper in bounded batches, and the fenced storage of each
//! site's stack. State lives behind [`JobStore`]; this module speaks neither HTTP nor SQL.

pub mod access;
pub mod blobs;
pub mod error;
pub mod fence;
pub mod grid;
pub mod identity;
pub mod lifecycle;
pub mod review;
pub mod store;
pub mod submission;
pub mod uploads;
mod wakeups;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use bloodscan_protocol::StackDiagnostics;
use bloodscan_protocol::api::{
    Complete, Heartbeat, HeartbeatReply, JobEvent, JobView, Lease, MAX_PROGRESS_MESSAGE_CHARS,
    Progress, StackReceipt, StackSummary, StackUpload, SubmitJob, Target,
};
use bloodscan_protocol::review::{FieldMark, MarkField, RequestRescan, ReviewView, SetReview};
use tokio::sync::Notify;

pub use self::access::{Access, Scope};
pub use self::blobs::{BlobEntry, BlobStore, SharedCache, StagedBlob};
pub use self::error::{Conflict, JobError};
pub use self::fence::Fenced;
pub use self::lifecycle::{AttemptEnd, EventKind, JobState};
pub use self::store::{
    Agent, BlobRecorded, JobFilter, JobStore, JobTarget, SiteRecord, StackFacts,
};
use self::store::{Beat, NewJob, NewStack, Submitted};
use self::wakeups::{Waiters, Waiting};
use crate::clock::WallClock;
use crate::validate;

/// Lease and retry policy.
#[derive(Debug, Clone, Copy)]
pub struct QueueConfig {
    /// A lease lasts this long unless renewed, ms.
    pub lease_ms: i64,
    /// Failed attempts (the agent gave up, the lease expired, the microscope was revoked) before
    /// the job fails; an agent resuming its own job after a restart is no failure.
    pub max_attempts: u32,
    /// Hard cap from first claim to completion, ms.
    pub max_run_ms: i64,
    /// Most jobs of each kind one reaper transaction handles.
    pub reap_batch: u32,
}

impl Default for QueueConfig {
    fn default() -> Self {
        Self {
            lease_ms: 60_000,
            max_attempts: 5,
            // Scans take 1–2 hours; four is a hung job.
            max_run_ms: 4 * 3600 * 1000,
            // Short transactions: the writer is shared with every agent's uploads.
            reap_batch: 100,
        }
    }
}

/// What one run of the reaper did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Reaped {
    /// Jobs put back in the queue after a lease expired.
    pub requeued: u32,
    /// Jobs failed at the retry limit.
    pub failed: u32,
    /// Jobs past the hard cap.
    pub timed_out: u32,
    /// Transactions it took.
    pub batches: u32,
}

impl Reaped {
    /// True when it changed nothing.
    pub fn is_empty(&self) -> bool {
        self.requeued == 0 && self.failed == 0 && self.timed_out == 0
    }
}

/// The queue: the domain's operations over a [`JobStore`].
#[derive(Debug, Clone)]
pub struct Queue {
    store: Arc<dyn JobStore>,
    clock: Arc<dyn WallClock>,
    config: QueueConfig,
    /// Long-polling claimers, woken one per job that becomes claimable.
    waiters: Arc<Waiters>,
    /// Set when the server is stopping: long-polls end at once.
    closing: Arc<AtomicBool>,
}

impl Queue {
    /// A queue over `store` keeping time by `clock`.
    pub fn new(store: Arc<dyn JobStore>, clock: Arc<dyn WallClock>, config: QueueConfig) -> Self {
        Self {
            store,
            clock,
            config,
            waiters: Arc::default(),
            closing: Arc::default(),
        }
    }

    /// Ends every long-poll now and refuses to start new waits (graceful shutdown would otherwise
    /// wait up to a poll's length).
    pub fn close(&self) {
        self.closing.store(true, Ordering::SeqCst);
        self.waiters.everyone.notify_waiters();
    }

    /// Wakes every long-polling claimer: jobs may have become claimable for anyone.
    pub fn wake(&self) {
        self.waiters.everyone.notify_waiters();
    }

    /// Jobs for these targets became claimable here: wake one claimer each on this server and
    /// tell the other servers on the store (a failure to tell only delays them to their next
    /// poll, so it is logged, not returned).
    async fn claimable(&self, targets: &[JobTarget]) {
        if targets.is_empty() {
            return;
        }
        for target in targets {
            self.waiters.claimable(target);
        }
        if let Err(e) = self.store.announce(targets).await {
            tracing::warn!(error = %e, "telling other servers of claimable jobs");
        }
    }

    /// Follows the jobs other servers on the same store make claimable, waking this server's
    /// claimers for them, until `stop` turns true (nothing to follow on a store no other server
    /// shares).
    pub async fn follow_other_servers(&self, mut stop: tokio::sync::watch::Receiver<bool>) {
        let mut backoff = std::time::Duration::from_millis(100);
        loop {
            let mut elsewhere = match self.store.claimable_elsewhere().await {
                Ok(Some(stream)) => stream,
                Ok(None) => return,
                Err(e) => {
                    tracing::warn!(error = %e, "following other servers' jobs; retrying");
                    tokio::select! {
                        () = tokio::time::sleep(backoff) => {}
                        _ = stop.wait_for(|s| *s) => return,
                    }
                    backoff = (backoff * 2).min(std::time::Duration::from_secs(10));
                    continue;
                }
            };
            backoff = std::time::Duration::from_millis(100);
            loop {
                tokio::select! {
                    next = futures_util::StreamExt::next(&mut elsewhere) => match next {
                        Some(target) => self.waiters.claimable(&target),
                        // The connection broke: listen again (a job announced meanwhile is
                        // found by its claimers' next poll).
                        None => break,
                    },
                    _ = stop.wait_for(|s| *s) => return,
                }
            }
        }
    }

    /// Claimers long-polling right now.
    pub fn waiting(&self) -> usize {
        self.waiters.waiting.load(Ordering::Relaxed)
    }

    /// The policy in force.
    pub fn config(&self) -> QueueConfig {
        self.config
    }

    /// Queues a scan in the clinic `who` names or means (one they coordinate); a repeated
    /// idempotency key returns the first job (`false`: not new).
    pub async fn submit(
        &self,
        who: &Access,
        submit: SubmitJob,
    ) -> Result<(JobView, bool), JobError> {
        validate::submission(&submit)?;
        let clinics = self.store.clinics().await?;
        let clinic_id = who.submission_clinic(submit.clinic.as_deref(), &clinics)?;
        self.submit_checked(who, clinic_id, submit, None).await
    }

    /// Queues a checked submission in clinic `clinic_id` (a rescan's, with the job it redoes
    /// fields of).
    async fn submit_checked(
        &self,
        who: &Access,
        clinic_id: i64,
        mut submit: SubmitJob,
        rescan_of: Option<&str>,
    ) -> Result<(JobView, bool), JobError> {
        submit.spec.sample_id = validate::normalised(&submit.spec.sample_id);
        if let Some(sites) = &mut submit.spec.sites {
            sites.sort_unstable();
        }
        let id = uuid::Uuid::new_v4().to_string();
        let submitted = self
            .store
            .submit(NewJob {
                id: &id,
                submitted_by: who.user_id,
                username: &who.username,
                clinic_id,
                idempotency_key: submit.idempotency_key.as_deref(),
                spec: &submit.spec,
                max_attempts: self.config.max_attempts,
                rescan_of,
                now_ms: self.clock.now_ms(),
            })
            .await?;
        match submitted {
            Submitted::New(id) => {
                self.claimable(&[match &submit.spec.target {
                    Target::Microscope(name) => JobTarget::Microscope(name.clone()),
                    Target::Objective(objective) => JobTarget::Objective {
                        clinic_id,
                        objective: objective.clone(),
                    },
                }])
                .await;
                Ok((self.job(who, &id).await?, true))
            }
            Submitted::Existing(id) => Ok((self.job(who, &id).await?, false)),
        }
    }

    /// One job `who` may read: one of another clinic is the same 404 as an unknown id.
    pub async fn job(&self, who: &Access, id: &str) -> Result<JobView, JobError> {
        self.store
            .job(id, who.jobs())
            .await?
            .ok_or_else(|| JobError::NotFound(format!("no job {id}")))
    }

    /// Jobs `who` may read that pass `filter`, newest first.
    pub async fn jobs(
        &self,
        who: &Access,
        filter: JobFilter<'_>,
        limit: u32,
    ) -> Result<Vec<JobView>, JobError> {
        self.store.jobs(who.jobs(), filter, limit).await
    }

    /// Jobs within `scope` that pass `filter`, newest first (the server's own reads, and the
    /// fleet's figures, which carry no sample).
    pub async fn jobs_in(
        &self,
        scope: Scope,
        filter: JobFilter<'_>,
        limit: u32,
    ) -> Result<Vec<JobView>, JobError> {
        self.store.jobs(scope, filter, limit).await
    }

    /// Every clinic, as (id, name), by name.
    pub async fn clinics(&self) -> Result<Vec<(i64, String)>, JobError> {
        self.store.clinics().await
    }

    /// Moves a microscope to the clinic `clinic_id` (an admin's): a job it runs finishes under
    /// its own clinic, logged; from its next claim it takes only its new clinic's jobs.
    pub async fn move_microscope(
        &self,
        name: &str,
        clinic_id: i64,
    ) -> Result<bloodscan_protocol::clinics::Moved, JobError> {
        let moved = self
            .store
            .move_microscope(name, clinic_id, self.clock.now_ms())
            .await?
            .ok_or_else(|| JobError::NotFound(format!("no microscope named {name}")))?;
        tracing::info!(
            microscope = name,
            from = moved.from,
            to = moved.to,
            running_job = moved.running_job,
            "microscope moved"
        );
        // Its new clinic's queued jobs may be its to take now.
        self.wake();
        Ok(moved)
    }

    /// A job's event log, oldest first.
    pub async fn events(&self, who: &Access, id: &str) -> Result<Vec<JobEvent>, JobError> {
        self.job(who, id).await?;
        self.store.events(id).await
    }

    /// Leases the best job for `agent` now, if there is one.
    ///
    /// A job this microscope already holds comes first: an agent that restarted resumes it at
    /// once under a new attempt, fencing out its own previous life.
    pub async fn try_claim(&self, agent: &Agent) -> Result<Option<Lease>, JobError> {
        let now_ms = self.clock.now_ms();
        let lease_expires_ms = now_ms + self.config.lease_ms;
        let Some(claimed) = self.store.claim(agent, now_ms, lease_expires_ms).await? else {
            return Ok(None);
        };
        Ok(Some(Lease {
            job_id: claimed.job_id,
            attempt: claimed.attempt,
            spec: claimed.spec,
            completed_sites: claimed.completed_sites,
            lease_s: u32::try_from(self.config.lease_ms / 1000).unwrap_or(u32::MAX),
            lease_expires_ms,
        }))
    }

    /// Claims, waiting up to `wait` for a job to become claimable.
    pub async fn claim(&self, agent: &Agent, wait: Duration) -> Result<Option<Lease>, JobError> {
        let deadline = tokio::time::Instant::now() + wait;
        let [by_name, by_objective] =
            self.waiters
                .of(&agent.name, agent.clinic_id, &agent.objective);
        let mut woken_by: Option<&Notify> = None;
        loop {
            // Registered before looking, so a job queued in between still wakes us.
            let named = by_name.notified();
            let kind = by_objective.notified();
            let any = self.waiters.everyone.notified();
            tokio::pin!(named, kind, any);
            named.as_mut().enable();
            kind.as_mut().enable();
            any.as_mut().enable();
            match self.try_claim(agent).await {
                Ok(Some(lease)) => return Ok(Some(lease)),
                Ok(None) => {}
                Err(e) => {
                    // The wake this claimer took stands for a job another claimer may take.
                    if let Some(notify) = woken_by {
                        notify.notify_one();
                    }
                    return Err(e);
                }
            }
            if self.closing.load(Ordering::SeqCst) {
                return Ok(None);
            }
            let _waiting = Waiting::new(&self.waiters.waiting);
            woken_by = tokio::select! {
                () = named => Some(&*by_name),
                () = kind => Some(&*by_objective),
                () = any => None,
                () = tokio::time::sleep_until(deadline) => return Ok(None),
            };
        }
    }

    /// Renews the lease of the current attempt and records progress; the reply says whether a
    /// coordinator cancelled the job (or it timed out).
    pub async fn heartbeat(
        &self,
        agent: &Agent,
        job_id: &str,
        beat: &Heartbeat,
    ) -> Result<HeartbeatReply, JobError> {
        let now_ms = self.clock.now_ms();
        let lease_expires_ms = now_ms + self.config.lease_ms;
        let progress = Progress {
            sites_done: beat.progress.sites_done,
            message: validate::cleaned(&beat.progress.message, MAX_PROGRESS_MESSAGE_CHARS),
        };
        let progress = serde_json::to_string(&progress)
            .map_err(|e| JobError::Store(format!("progress: {e}")))?;
        let renewed = self
            .store
            .heartbeat(agent, job_id, beat.attempt, &progress, lease_expires_ms)
            .await?;
        Ok(match renewed {
            Beat::Renewed => HeartbeatReply {
                lease_expires_ms,
                cancel: false,
            },
            Beat::Stop => HeartbeatReply {
                lease_expires_ms: now_ms,
                cancel: true,
            },
        })
    }

    /// Ends the current attempt. Success needs every site stored; a failure re-queues the job
    /// (resuming where it stopped) until the retry limit.
    pub async fn complete(
        &self,
        agent: &Agent,
        job_id: &str,
        complete: &Complete,
    ) -> Result<JobView, JobError> {
        if let Some(reason) = &complete.reason {
            // The fence speaks first: a stale attempt with a bad reason is stale.
            if let Err(e) = validate::text("reason", reason, 1000) {
                self.require_lease(agent, job_id, complete.attempt).await?;
                return Err(e.into());
            }
        }
        let reason = complete.reason.as_deref().unwrap_or("no reason given");
        let requeued = self
            .store
            .complete(
                agent,
                job_id,
                complete.attempt,
                complete.outcome,
                reason,
                self.clock.now_ms(),
            )
            .await?;
        if let Some(target) = requeued {
            self.claimable(&[target]).await;
        }
        // The fence let it through: the job is this microscope's, whatever clinic it has
        // moved to since.
        self.store
            .job(job_id, Scope::ALL)
            .await?
            .ok_or_else(|| JobError::NotFound(format!("no job {job_id}")))
    }

    /// Cancels a queued or running job of a clinic `who` coordinates; a running one learns it
    /// from its next heartbeat.
    pub async fn cancel(
        &self,
        who: &Access,
        job_id: &str,
        reason: Option<&str>,
    ) -> Result<JobView, JobError> {
        let job = self.job(who, job_id).await?;
        who.require(
            &job.clinic,
            bloodscan_protocol::clinics::ClinicRole::Coordinator,
        )?;
        if let Some(r) = reason {
            validate::text("reason", r, 1000)?;
        }
        let why = format!(
            "cancelled by {}: {}",
            who.username,
            reason.unwrap_or("no reason given")
        );
        self.store.cancel(job_id, &why, self.clock.now_ms()).await?;
        self.job(who, job_id).await
    }

    /// Revokes a microscope: its token stops working, and the jobs it held end their attempt
    /// under the retry rule (back in the queue, or failed at the limit).
    pub async fn revoke(&self, name: &str) -> Result<store::Ended, JobError> {
        let revoked = self.store.revoke(name, self.clock.now_ms()).await?;
        self.claimable(&revoked.requeued).await;
        Ok(revoked)
    }

    /// Times out jobs past the hard cap and re-queues jobs whose lease expired (or fails them
    /// at the retry limit), in batches of at most `reap_batch` jobs of each kind, one short
    /// transaction each, until nothing is left. The server runs it every second; tests call it
    /// after moving the clock.
    pub async fn reap(&self) -> Result<Reaped, JobError> {
        let now_ms = self.clock.now_ms();
        let mut reaped = Reaped::default();
        loop {
            let batch = self
                .store
                .reap(
                    now_ms,
                    self.config.max_run_ms,
                    self.config.reap_batch.max(1),
                )
                .await?;
            reaped.batches += 1;
            reaped.failed += batch.expired.failed;
            reaped.timed_out += batch.timed_out;
            reaped.requeued += u32::try_from(batch.expired.requeued.len()).unwrap_or(u32::MAX);
            self.claimable(&batch.expired.requeued).await;
            if !batch.more {
                return Ok(reaped);
            }
        }
    }

    /// Jobs by clinic and state, for `/metrics`.
    pub async fn depth(&self) -> Result<Vec<(String, JobState, i64)>, JobError> {
        self.store.depth().await
    }

    /// How long the oldest queued job has waited, s (0 when none waits), for `/metrics`.
    pub async fn oldest_queued_age_s(&self) -> Result<f64, JobError> {
        Ok(self
            .store
            .oldest_queued_ms()
            .await?
            .map_or(0.0, |created_ms| {
                (self.clock.now_ms() - created_ms).max(0) as f64 / 1000.0
            }))
    }

    /// Checks `attempt` may write for the job now (blob uploads, before their body is read).
    pub async fn require_lease(
        &self,
        agent: &Agent,
        job_id: &str,
        attempt: u32,
    ) -> Result<(), JobError> {
        self.store
            .fence(agent, job_id, attempt)
            .await?
            .require_running(job_id)
    }

    /// Stores a finished site once: a retry of the same content is a duplicate, different
    /// content for a stored site is a conflict.
    pub async fn store_stack(
        &self,
        agent: &Agent,
        job_id: &str,
        upload: &StackUpload,
    ) -> Result<StackReceipt, JobError> {
        let placed = match self.store.site_positions(job_id, upload.site_index).await? {
            Some(near)
                if near
                    .sites
                    .as_ref()
                    .is_some_and(|list| !list.contains(&upload.site_index)) =>
            {
                Err(validate::Invalid::new(
                    "site_index",
                    format!(
                        "site {} is not one of the sites this scan was asked for",
                        upload.site_index
                    ),
                ))
            }
            Some(near) => grid::check(
                &near.grid,
                &near.placed,
                upload.site_index,
                upload.x_steps,
                upload.y_steps,
            ),
            None => Ok(()),
        };
        if let Err(e) = uploads::check(upload).and(placed) {
            // The fence speaks first: a stale attempt, or another's job, with a bad stack is that.
            self.require_lease(agent, job_id, upload.attempt).await?;
            return Err(e.into());
        }
        let content_sha256 = uploads::content_sha256(upload)?;
        self.store
            .store_stack(
                agent,
                job_id,
                NewStack {
                    upload,
                    content_sha256: &content_sha256,
                    now_ms: self.clock.now_ms(),
                },
            )
            .await
    }

    /// A job's stored stacks in site order.
    pub async fn stacks(&self, who: &Access, job_id: &str) -> Result<Vec<StackSummary>, JobError> {
        self.job(who, job_id).await?;
        self.store.stacks(job_id).await
    }

    /// One stack's full diagnostics record.
    pub async fn diagnostics(
        &self,
        who: &Access,
        job_id: &str,
        site_index: u32,
    ) -> Result<StackDiagnostics, JobError> {
        self.job(who, job_id).await?;
        self.store
            .diagnostics(job_id, site_index)
            .await?
            .ok_or_else(|| {
                JobError::NotFound(format!("no stack for site {site_index} of job {job_id}"))
            })
    }

    /// A job's stored sites in site order, or only `site` when given.
    pub async fn site_records(
        &self,
        who: &Access,
        job_id: &str,
        site: Option<u32>,
    ) -> Result<Vec<SiteRecord>, JobError> {
        self.job(who, job_id).await?;
        self.store.site_records(job_id, site).await
    }

    /// The stacks of the `jobs` most recently started scans within `scope`, or of one
    /// microscope's (the fleet's focus quality).
    pub async fn recent_stacks(
        &self,
        scope: Scope,
        jobs: u32,
        microscope: Option<&str>,
    ) -> Result<Vec<StackFacts>, JobError> {
        self.store.recent_stacks(scope, jobs, microscope).await
    }

    /// A job's review: status, marks and rescans.
    pub async fn review(&self, who: &Access, job_id: &str) -> Result<ReviewView, JobError> {
        self.job(who, job_id).await?;
        self.store
            .review(job_id)
            .await?
            .ok_or_else(|| JobError::NotFound(format!("no job {job_id}")))
    }

    /// Sets a job's review status for `who` (any role in its clinic).
    pub async fn set_review(
        &self,
        who: &Access,
        job_id: &str,
        request: &SetReview,
    ) -> Result<ReviewView, JobError> {
        self.job(who, job_id).await?;
        let by = who.username.as_str();
        let comment = validate::optional_text("comment", request.comment.as_deref(), 1000)?;
        self.store
            .set_review(review::StatusChange {
                job_id,
                status: request.status,
                by,
                comment: comment.as_deref(),
                now_ms: self.clock.now_ms(),
            })
            .await?;
        self.review(who, job_id).await
    }

    /// Sets (or, with no mark, clears) a stored field's mark for `who` (any role in its clinic).
    pub async fn mark_field(
        &self,
        who: &Access,
        job_id: &str,
        site_index: u32,
        request: Option<&MarkField>,
    ) -> Result<ReviewView, JobError> {
        self.job(who, job_id).await?;
        let by = who.username.as_str();
        let note = validate::optional_text("note", request.and_then(|r| r.note.as_deref()), 1000)?;
        let mark = request.map(|r| r.mark);
        if mark == Some(FieldMark::Other) && note.is_none() {
            return Err(validate::Invalid::new(
                "note",
                "a mark of `other` needs a note saying what",
            )
            .into());
        }
        self.store
            .mark_field(review::MarkChange {
                job_id,
                site_index,
                mark,
                note: note.as_deref(),
                by,
                now_ms: self.clock.now_ms(),
            })
            .await?;
        self.review(who, job_id).await
    }

    /// Queues a follow-up scan of a job's fields marked for a rescan, linked both ways; the
    /// same marks asked for twice make one job (true when this call made it).
    pub async fn request_rescan(
        &self,
        who: &Access,
        job_id: &str,
        request: &RequestRescan,
    ) -> Result<(JobView, bool), JobError> {
        let job = self.job(who, job_id).await?;
        who.require(
            &job.clinic,
            bloodscan_protocol::clinics::ClinicRole::Coordinator,
        )?;
        let sites = self.review(who, job_id).await?.sites_to_rescan();
        let objective = match (&job.spec.target, &job.microscope) {
            (Target::Objective(objective), _) => Some(objective.clone()),
            (Target::Microscope(_), Some(name)) => self.store.objective_of(name).await?,
            (Target::Microscope(name), None) => self.store.objective_of(name).await?,
        };
        let key =
            crate::hash::sha256_hex(format!("{job_id} {sites:?} {:?}", request.on).as_bytes());
        let spec = review::rescan_spec(
            &job.spec,
            sites,
            request.on,
            job.microscope.as_deref(),
            objective.as_deref(),
        )?;
        let submit = SubmitJob {
            clinic: None,
            spec,
            idempotency_key: Some(format!("rescan:{}", &key[..32])),
        };
        // The rescan is the original's clinic's, whichever clinics its requester coordinates.
        let clinic_id = self
            .store
            .clinics()
            .await?
            .into_iter()
            .find(|(_, name)| *name == job.clinic)
            .map(|(id, _)| id)
            .ok_or_else(|| JobError::Store(format!("job {job_id}'s clinic {}", job.clinic)))?;
        self.submit_checked(who, clinic_id, submit, Some(job_id))
            .await
    }

    /// Each field of a job in its newest version: the job's own sites, each replaced by the
    /// last of its rescans that stored it; with the job each came from.
    pub async fn newest_sites(
        &self,
        who: &Access,
        job_id: &str,
    ) -> Result<Vec<(String, SiteRecord)>, JobError> {
        let review = self.review(who, job_id).await?;
        let own = self.store.site_records(job_id, None).await?;
        let mut rescans = Vec::with_capacity(review.rescans.len());
        for rescan in review.rescans {
            let sites = self.store.site_records(&rescan, None).await?;
            rescans.push((rescan, sites));
        }
        Ok(review::newest_versions(job_id, own, rescans))
    }

    /// Every marked field within `scope` with the machine's verdict on it (one microscope's,
    /// when given).
    pub async fn marked_stacks(
        &self,
        scope: Scope,
        microscope: Option<&str>,
    ) -> Result<Vec<store::MarkedStack>, JobError> {
        self.store.marked_stacks(scope, microscope).await
    }

    /// The size of a blob the job holds (one of its attempts uploaded it), if it does.
    pub async fn held_blob_size(
        &self,
        job_id: &str,
        sha256: &str,
    ) -> Result<Option<u64>, JobError> {
        self.store.held_blob_size(job_id, sha256).await
    }

    /// The store identity the database carries.
    pub async fn store_identity(&self) -> Result<Option<String>, JobError> {
        self.store.store_identity().await
    }

    /// Those of `candidates` no blob row names.
    pub async fn unrecorded_blobs(&self, candidates: &[String]) -> Result<Vec<String>, JobError> {
        self.store.unrecorded_blobs(candidates).await
    }

    /// True when `sha256` names a stored blob of a job `who` may read (a malformed name never
    /// does): an image of another clinic's is as absent as one never stored.
    pub async fn has_blob(&self, who: &Access, sha256: &str) -> Result<bool, JobError> {
        Ok(crate::hash::is_sha256_hex(sha256)
            && self.store.blob_visible(sha256, who.jobs()).await?)
    }

    /// True when `sha256` names a stored blob (the server's own checks).
    pub async fn blob_stored(&self, sha256: &str) -> Result<bool, JobError> {
        Ok(crate::hash::is_sha256_hex(sha256) && self.store.blob_size(sha256).await?.is_some())
    }

    /// Records a blob committed to the blob store as the job's, if `attempt` still holds the
    /// lease now that the body is in.
    pub async fn record_blob(
        &self,
        agent: &Agent,
        job_id: &str,
        attempt: u32,
        sha256: &str,
        size_bytes: u64,
    ) -> Result<BlobRecorded, JobError> {
        self.store
            .record_blob(
                agent,
                store::NewBlob {
                    job_id,
                    attempt,
                    sha256,
                    size_bytes,
                    now_ms: self.clock.now_ms(),
                },
            )
            .await
    }
}
