//! What the agent does with each finished site, one small [`SiteSink`] a step, composed in this
//! order by the scan thread in [`super::run`]: count failures ([`FailureTally`]), keep the stills
//! the save policy names (`Keep`, in the procedures), spool the site ([`SpoolSite`]), save the
//! resume state ([`SaveResume`]), tell the uploader and the heartbeat ([`Announce`]), stream it
//! live ([`LiveSite`], when a viewer is connected), and stop when the lease, the agent or the
//! disk says so ([`StopWhen`]).

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use bloodscan_microscope::procedures::scan::{KeepError, KeptSite, SiteResult};
use bloodscan_microscope::procedures::sink::{Flow, SiteSink};
use bloodscan_protocol::StackOutcome;
use bloodscan_recording::{SiteInput, StackImageInput};
use tokio::sync::Notify;

use super::spool::{ResumeState, Spool};

/// Flags shared by one job's scan thread and its background tasks (heartbeat, uploader).
#[derive(Debug, Default)]
pub struct JobFlags {
    /// A coordinator cancelled the job.
    pub cancelled: AtomicBool,
    /// This attempt lost its lease.
    pub fenced: AtomicBool,
    /// The scan thread has ended.
    pub scan_done: AtomicBool,
    /// Sites finished (server-confirmed before this life, and spooled since).
    pub sites_done: AtomicU32,
    /// Why the server refused a site for good (a 4xx no retry can change): the attempt ends
    /// failed with this reason.
    pub refused: std::sync::OnceLock<String>,
}

impl JobFlags {
    /// True once the job must stop: cancelled or fenced.
    pub fn should_stop(&self) -> bool {
        self.cancelled.load(Ordering::SeqCst) || self.fenced.load(Ordering::SeqCst)
    }

    /// Why the server refused this attempt's work, if it did.
    pub fn refusal(&self) -> Option<&str> {
        self.refused.get().map(String::as_str)
    }
}

/// Why a site could not be taken care of; the scan ends with it.
#[derive(Debug, thiserror::Error)]
pub enum SinkError {
    /// The kept stills could not be made.
    #[error(transparent)]
    Keep(#[from] KeepError),
    /// Writing the spool or the resume state to the local disk.
    #[error("{what}: {source}")]
    Spool {
        /// What was being written.
        what: String,
        /// The disk's error.
        source: std::io::Error,
    },
    /// The procedure or the hardware between sites.
    #[error(transparent)]
    Procedure(#[from] bloodscan_microscope::procedures::ProcedureError),
}

/// Counts the sites of this attempt that failed and keeps the last reason: a scan of nothing but
/// failures (a dead device) is a failed job, not a succeeded one full of failed stacks. Stops
/// the scan after the job's number of failed sites in a row (`gave_up` then says why).
#[derive(Debug)]
pub struct FailureTally {
    /// Sites seen.
    pub sites: usize,
    /// Sites whose procedure failed.
    pub failed: usize,
    /// The last failure's reason.
    pub last_reason: String,
    /// Failed sites in a row after which the scan stops.
    pub max_in_a_row: u32,
    in_a_row: u32,
    /// Why the scan was stopped for failures, if it was.
    pub gave_up: Option<String>,
}

impl FailureTally {
    /// A tally that stops the scan after `max_in_a_row` failed sites in a row (at least 1).
    pub fn new(max_in_a_row: u32) -> Self {
        Self {
            sites: 0,
            failed: 0,
            last_reason: String::new(),
            max_in_a_row: max_in_a_row.max(1),
            in_a_row: 0,
            gave_up: None,
        }
    }

    /// True when every site seen failed (and there was at least one).
    pub fn all_failed(&self) -> bool {
        self.sites > 0 && self.failed == self.sites
    }
}

impl Default for FailureTally {
    fn default() -> Self {
        Self::new(bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW)
    }
}

impl SiteSink<SiteResult> for FailureTally {
    type Error = SinkError;
    fn site(&mut self, site: &SiteResult) -> Result<Flow, SinkError> {
        self.sites += 1;
        if site.diagnostics.outcome != StackOutcome::Failed {
            self.in_a_row = 0;
            return Ok(Flow::Continue);
        }
        self.failed += 1;
        self.in_a_row += 1;
        self.last_reason = site.diagnostics.error.clone().unwrap_or_default();
        if self.in_a_row < self.max_in_a_row {
            return Ok(Flow::Continue);
        }
        let why = format!(
            "{} sites in a row failed; the last: {}",
            self.in_a_row, self.last_reason
        );
        self.gave_up = Some(why.clone());
        Ok(Flow::Stop(why))
    }
}

/// Writes each kept site to the spool, durably, before anything else may count it done.
#[derive(Debug)]
pub struct SpoolSite<'a> {
    /// The spool.
    pub spool: &'a Spool,
    /// The job the sites belong to.
    pub job_id: &'a str,
}

impl SiteSink<KeptSite> for SpoolSite<'_> {
    type Error = SinkError;
    fn site(&mut self, site: &KeptSite) -> Result<Flow, SinkError> {
        let spooling = std::time::Instant::now();
        self.spool
            .put_site(self.job_id, site)
            .map_err(|source| SinkError::Spool {
                what: format!("spooling site {}", site.index),
                source,
            })?;
        tracing::info!(
            site = site.index,
            spool_ms = spooling.elapsed().as_secs_f64() * 1e3,
            modelled_s = site.diagnostics.modelled_s,
            "site spooled"
        );
        Ok(Flow::Continue)
    }
}

/// Records each spooled site in the job's resume state and saves it, so a restarted agent goes
/// on after it, centred where it would have gone next.
#[derive(Debug)]
pub struct SaveResume<'a> {
    /// The spool that holds the state.
    pub spool: &'a Spool,
    /// The state, updated in place.
    pub state: &'a mut ResumeState,
}

impl SiteSink<KeptSite> for SaveResume<'_> {
    type Error = SinkError;
    fn site(&mut self, site: &KeptSite) -> Result<Flow, SinkError> {
        self.state.spooled_sites.push(site.index);
        self.state.next_z_steps = site.next_z_steps;
        self.spool
            .save_state(self.state)
            .map_err(|source| SinkError::Spool {
                what: "saving the resume state".into(),
                source,
            })?;
        Ok(Flow::Continue)
    }
}

/// Tells the heartbeat (progress) and the uploader (a site to send) about each spooled site.
#[derive(Debug)]
pub struct Announce<'a> {
    /// The job's shared flags.
    pub flags: &'a JobFlags,
    /// Wakes the uploader.
    pub spooled: &'a Notify,
}

impl SiteSink<KeptSite> for Announce<'_> {
    type Error = SinkError;
    fn site(&mut self, _site: &KeptSite) -> Result<Flow, SinkError> {
        self.flags.sites_done.fetch_add(1, Ordering::SeqCst);
        self.spooled.notify_one();
        Ok(Flow::Continue)
    }
}

/// Streams each site to a live viewer on the scan's own timeline (from this attempt's first
/// site); `send` must not block (a slow viewer loses sites, never scan time).
#[derive(Debug)]
pub struct LiveSite<F> {
    send: F,
    t_s: f64,
}

impl<F: FnMut(SiteInput, f64)> LiveSite<F> {
    /// Streams through `send(site, scan_time_s)`.
    pub fn new(send: F) -> Self {
        Self { send, t_s: 0.0 }
    }
}

/// A kept site as the live viewer takes it.
pub fn live_input(site: &KeptSite) -> SiteInput {
    let listed = || site.images.iter().map(|k| (k.record_index, k));
    SiteInput {
        site_index: site.index,
        x_steps: site.position.x_steps,
        y_steps: site.position.y_steps,
        diagnostics: site.diagnostics.clone(),
        focused_jpeg: listed()
            .find(|(_, k)| k.focused)
            .map(|(_, k)| k.jpeg.clone()),
        stack: listed()
            .map(|(record_index, k)| StackImageInput {
                record_index,
                z_steps: k.z_steps,
                jpeg: k.jpeg.clone(),
            })
            .collect(),
    }
}

impl<F: FnMut(SiteInput, f64)> SiteSink<KeptSite> for LiveSite<F> {
    type Error = SinkError;
    fn site(&mut self, site: &KeptSite) -> Result<Flow, SinkError> {
        (self.send)(live_input(site), self.t_s);
        self.t_s += site.diagnostics.modelled_s;
        Ok(Flow::Continue)
    }
}

/// Stops the scan after a site when the lease ended, the agent is shutting down, or the spool's
/// disk is nearly full.
#[derive(Debug)]
pub struct StopWhen<'a, S: Fn() -> bool> {
    /// The job's shared flags (cancelled, fenced).
    pub flags: &'a JobFlags,
    /// Whether the agent is shutting down.
    pub shutting_down: S,
    /// The spool, whose disk is checked.
    pub spool: &'a Spool,
    /// Stop when less than this is free, bytes.
    pub min_free_bytes: u64,
}

impl<S: Fn() -> bool> SiteSink<KeptSite> for StopWhen<'_, S> {
    type Error = SinkError;
    fn site(&mut self, _site: &KeptSite) -> Result<Flow, SinkError> {
        if self.flags.should_stop() {
            return Ok(Flow::Stop(
                "the lease ended (cancelled or taken over)".into(),
            ));
        }
        if let Some(why) = self.flags.refusal() {
            return Ok(Flow::Stop(why.to_owned()));
        }
        if (self.shutting_down)() {
            return Ok(Flow::Stop("the agent is shutting down".into()));
        }
        match self.spool.available_bytes() {
            Ok(free) if free < self.min_free_bytes => Ok(Flow::Stop(format!(
                "disk nearly full: {} MiB free",
                free / (1024 * 1024)
            ))),
            _ => Ok(Flow::Continue),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;
    use bloodscan_microscope::hardware::Steps3;
    use bloodscan_microscope::procedures::scan::KeptImage;
    use bloodscan_protocol::api::Lease;
    use bloodscan_protocol::{FinalIx, RecordIx, StackDiagnostics};

    fn temp_spool(label: &str) -> Spool {
        let dir = std::env::temp_dir().join(format!(
            "bloodscan-sinks-{label}-{}-{}",
            std::process::id(),
            rand::random::<u64>()
        ));
        Spool::open(dir).unwrap()
    }

    fn diagnostics(outcome: StackOutcome, modelled_s: f64) -> StackDiagnostics {
        StackDiagnostics {
            focused_index: Some(1),
            sharpest_index: Some(1),
            modelled_s,
            ..StackDiagnostics::empty("smart", outcome)
        }
    }

    fn kept(index: u32, records: &[u32]) -> KeptSite {
        KeptSite {
            index,
            position: Steps3::new(10, 20, 30),
            next_z_steps: 42,
            diagnostics: diagnostics(StackOutcome::Accepted, 12.5),
            images: records
                .iter()
                .enumerate()
                .map(|(i, &record_index)| KeptImage {
                    name: format!("{i}.jpeg"),
                    jpeg: vec![0xff, 0xd8, i as u8, 0xff, 0xd9],
                    final_index: FinalIx(i as u32),
                    record_index: RecordIx(record_index),
                    z_steps: 30 + i as i64,
                    focused: i == 1,
                })
                .collect(),
        }
    }

    fn resume_state(job_id: &str) -> ResumeState {
        let lease: Lease = serde_json::from_value(serde_json::json!({
            "job_id": job_id, "attempt": 1, "lease_s": 60, "lease_expires_ms": 0,
            "spec": {
                "sample_id": "s", "target": {"objective": "100x-oil"},
                "grid": {"columns": 1, "rows": 1, "overlap": 0.4},
                "stack": {"images": 9, "dz_steps": 10},
                "method": "smart", "save_policy": "focused"
            },
            "completed_sites": []
        }))
        .unwrap();
        ResumeState {
            lease,
            spooled_sites: Vec::new(),
            next_z_steps: 0,
            memory: Default::default(),
        }
    }

    #[test]
    fn the_tally_counts_failed_sites_and_keeps_the_last_reason() {
        let mut tally = FailureTally::default();
        let site = |outcome, error: Option<&str>| {
            let mut d = diagnostics(outcome, 1.0);
            d.error = error.map(String::from);
            SiteResult {
                index: 0,
                position: Steps3::default(),
                diagnostics: d,
                stills: Vec::new(),
            }
        };
        tally
            .site(&site(StackOutcome::Failed, Some("first")))
            .unwrap();
        assert!(tally.all_failed());
        tally.site(&site(StackOutcome::Accepted, None)).unwrap();
        tally
            .site(&site(StackOutcome::Failed, Some("second")))
            .unwrap();
        assert_eq!((tally.sites, tally.failed), (3, 2));
        assert_eq!(tally.last_reason, "second");
        assert!(!tally.all_failed());
        assert!(!FailureTally::default().all_failed());
        assert_eq!(tally.gave_up, None);
    }

    #[test]
    fn the_tally_stops_the_scan_after_the_jobs_failures_in_a_row() {
        let mut tally = FailureTally::new(2);
        let failed = || {
            let mut d = diagnostics(StackOutcome::Failed, 1.0);
            d.error = Some("hardware: gone".into());
            SiteResult {
                index: 0,
                position: Steps3::default(),
                diagnostics: d,
                stills: Vec::new(),
            }
        };
        let fine = SiteResult {
            index: 1,
            position: Steps3::default(),
            diagnostics: diagnostics(StackOutcome::NoSample, 1.0),
            stills: Vec::new(),
        };
        assert_eq!(tally.site(&failed()).unwrap(), Flow::Continue);
        // A field with no sample is not a failure: the count starts again.
        assert_eq!(tally.site(&fine).unwrap(), Flow::Continue);
        assert_eq!(tally.site(&failed()).unwrap(), Flow::Continue);
        let Flow::Stop(why) = tally.site(&failed()).unwrap() else {
            panic!("two failures in a row must stop the scan");
        };
        assert_eq!(why, "2 sites in a row failed; the last: hardware: gone");
        assert_eq!(tally.gave_up.as_deref(), Some(why.as_str()));
    }

    #[test]
    fn spooling_writes_the_listed_images_and_the_manifest() {
        let spool = temp_spool("spool");
        let mut sink = SpoolSite {
            spool: &spool,
            job_id: "job-1",
        };
        let site = kept(3, &[4, 7]);
        assert_eq!(sink.site(&site).unwrap(), Flow::Continue);
        let pending = spool.pending("job-1").unwrap();
        assert_eq!(pending.len(), 1);
        let (manifest, images) = spool.load(&pending[0]).unwrap();
        assert_eq!(manifest.site_index, 3);
        assert_eq!((manifest.x_steps, manifest.y_steps), (10, 20));
        let records: Vec<u32> = manifest.images.iter().map(|i| i.record_index.0).collect();
        assert_eq!(records, vec![4, 7], "each image goes with its record");
        assert_eq!(
            images,
            vec![site.images[0].jpeg.clone(), site.images[1].jpeg.clone()]
        );
        std::fs::remove_dir_all(spool.root()).unwrap();
    }

    #[test]
    fn the_resume_state_is_saved_after_each_site() {
        let spool = temp_spool("resume");
        let mut state = resume_state("job-2");
        {
            let mut sink = SaveResume {
                spool: &spool,
                state: &mut state,
            };
            sink.site(&kept(0, &[])).unwrap();
            sink.site(&kept(1, &[])).unwrap();
        }
        let saved = spool.load_state("job-2").unwrap().unwrap();
        assert_eq!(saved.spooled_sites, vec![0, 1]);
        assert_eq!(saved.next_z_steps, 42);
        assert_eq!(saved, state);
        std::fs::remove_dir_all(spool.root()).unwrap();
    }

    #[test]
    fn announcing_counts_the_site_and_wakes_the_uploader() {
        let (flags, spooled) = (JobFlags::default(), Notify::new());
        let mut sink = Announce {
            flags: &flags,
            spooled: &spooled,
        };
        sink.site(&kept(0, &[])).unwrap();
        sink.site(&kept(1, &[])).unwrap();
        assert_eq!(flags.sites_done.load(Ordering::SeqCst), 2);
        // The stored permit makes a later wait return at once.
        let woke = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap()
            .block_on(async {
                tokio::time::timeout(std::time::Duration::from_secs(5), spooled.notified())
                    .await
                    .is_ok()
            });
        assert!(woke);
    }

    #[test]
    fn the_live_stream_gets_listed_images_on_the_scan_timeline() {
        let mut sent = Vec::new();
        {
            let mut sink = LiveSite::new(|site: SiteInput, t_s: f64| sent.push((site, t_s)));
            sink.site(&kept(0, &[2, 3])).unwrap();
            sink.site(&kept(1, &[])).unwrap();
        }
        assert_eq!(sent.len(), 2);
        let (first, t0) = &sent[0];
        assert_eq!(*t0, 0.0);
        let records: Vec<u32> = first.stack.iter().map(|i| i.record_index.0).collect();
        assert_eq!(records, vec![2, 3]);
        assert_eq!(
            first.focused_jpeg.as_deref(),
            Some(&[0xff, 0xd8, 1, 0xff, 0xd9][..])
        );
        let (second, t1) = &sent[1];
        assert_eq!(
            *t1, 12.5,
            "the second site starts when the first one's modelled time ends"
        );
        assert!(
            second.focused_jpeg.is_none(),
            "a site without images streams no focused image"
        );
    }

    #[test]
    fn the_scan_stops_for_the_lease_the_shutdown_and_the_disk() {
        let spool = temp_spool("stop");
        let flags = JobFlags::default();
        let site = kept(0, &[]);
        let check = |shutting: bool, min_free_bytes: u64| {
            StopWhen {
                flags: &flags,
                shutting_down: || shutting,
                spool: &spool,
                min_free_bytes,
            }
            .site(&site)
            .unwrap()
        };
        assert_eq!(check(false, 0), Flow::Continue);
        assert_eq!(
            check(true, 0),
            Flow::Stop("the agent is shutting down".into())
        );
        assert!(
            matches!(check(false, u64::MAX), Flow::Stop(r) if r.starts_with("disk nearly full"))
        );
        let _ = flags
            .refused
            .set("the server refused site 0: too large".into());
        assert_eq!(
            check(false, 0),
            Flow::Stop("the server refused site 0: too large".into())
        );
        flags.fenced.store(true, Ordering::SeqCst);
        assert!(matches!(check(false, 0), Flow::Stop(r) if r.contains("lease ended")));
        std::fs::remove_dir_all(spool.root()).unwrap();
    }
}
