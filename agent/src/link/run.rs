//! `bloodscan-agent run`: enrol once, then claim a job, scan it with the procedures on a
//! blocking thread, heartbeat and upload in the background, and complete it — resuming after
//! crashes, restarts and outages from the spool.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use bloodscan_microscope::hardware::{Resolution, Steps3};
use bloodscan_microscope::procedures::Hardware;
use bloodscan_microscope::procedures::method::MethodFocus;
use bloodscan_microscope::procedures::scan::{Keep, ScanPlan, run_sites};
use bloodscan_microscope::procedures::sink::SiteSink;
use bloodscan_protocol::api::{AttemptOutcome, Complete, Heartbeat, Lease, Progress};
use bloodscan_recording::LiveStream;
use serde::Deserialize;
use tokio::sync::{Notify, watch};

use super::client::{Client, LinkError, Trust};
use super::sinks::{Announce, FailureTally, JobFlags, LiveSite, SaveResume, SpoolSite, StopWhen};
use super::spool::{ResumeState, Spool};
pub use crate::backend::Backend;
use crate::backend::Machine;

/// The agent's configuration file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentConfig {
    /// The server, e.g. `https://bloodscan.clinic.lan` (behind its TLS proxy) or
    /// `http://127.0.0.1:8080` on one machine; or a list of replicas serving one fleet, tried
    /// in turn when one does not answer.
    pub server: Servers,
    /// PEM file of the CA that signed the server's certificate: only it is trusted (pinned).
    /// Without it an `https://` server is verified against the system's roots.
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
    /// Holds the token (`token`, owner-only) and the spool (`spool/`).
    pub state_dir: PathBuf,
    /// The one-time code from `bloodscan-server microscope add`; needed on first start only.
    #[serde(default)]
    pub enrolment_code: Option<String>,
    /// The objective fitted, for job targeting.
    #[serde(default = "default_objective")]
    pub objective: String,
    /// The hardware (the simulator when absent, in a build that has it).
    pub backend: Backend,
    /// Seconds between heartbeats (the server's lease is 60 s by default).
    #[serde(default = "default_heartbeat_s")]
    pub heartbeat_s: f64,
    /// Long-poll length, s.
    #[serde(default = "default_poll_s")]
    pub poll_s: u32,
    /// A scan stops cleanly when the spool's disk has less than this free, MiB.
    #[serde(default = "default_min_free_mb")]
    pub min_free_mb: u64,
    /// Exit instead of polling again when no job comes (demos and tests).
    #[serde(default)]
    pub exit_when_idle: bool,
    /// Stream each finished site to a Rerun viewer here (`rerun+http://HOST:9876/proxy`); off
    /// when absent. A viewer that is slow or gone loses sites, never scan time.
    #[serde(default)]
    pub rerun_connect: Option<String>,
}

/// One server URL or several replicas' (`server = "…"` or `server = ["…", "…"]`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Servers(pub Vec<String>);

impl<'de> Deserialize<'de> for Servers {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Servers, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum OneOrMany {
            One(String),
            Many(Vec<String>),
        }
        let urls = match OneOrMany::deserialize(d)? {
            OneOrMany::One(url) => vec![url],
            OneOrMany::Many(urls) => urls,
        };
        if urls.is_empty() {
            return Err(serde::de::Error::custom("server: name at least one URL"));
        }
        for url in &urls {
            check_server_url(url).map_err(serde::de::Error::custom)?;
        }
        Ok(Servers(urls))
    }
}

fn default_objective() -> String {
    "100x-oil".into()
}
fn default_heartbeat_s() -> f64 {
    10.0
}
fn default_poll_s() -> u32 {
    30
}
fn default_min_free_mb() -> u64 {
    200
}

impl AgentConfig {
    /// Reads a config file.
    pub fn load(path: &Path) -> Result<AgentConfig, AgentError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| AgentError::Config(format!("reading {}: {e}", path.display())))?;
        // A config without a `[backend]` must not quietly scan a simulated slide.
        if let Ok(table) = toml::from_str::<toml::Table>(&text)
            && !table.contains_key("backend")
        {
            return Err(AgentError::Config(format!(
                "{}: no [backend] table: name the microscope (kind = \"openflexure\" or \
                 \"sangaboard\"; kind = \"sim\" for the simulator, in a build with it)",
                path.display()
            )));
        }
        toml::from_str(&text).map_err(|e| {
            // toml's message spans lines (the source excerpt); its last line says what is wrong.
            let text = e.to_string();
            let what = text
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("");
            let at = e
                .span()
                .map(|span| {
                    let line = text_line(
                        &std::fs::read_to_string(path).unwrap_or_default(),
                        span.start,
                    );
                    format!(" (line {line})")
                })
                .unwrap_or_default();
            AgentError::Config(format!("{}{at}: {what}", path.display()))
        })
    }
}

/// The 1-based line of byte `at` in `text`.
fn text_line(text: &str, at: usize) -> usize {
    text.as_bytes()[..at.min(text.len())]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// Why the agent stopped.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The configuration is unusable.
    #[error("config: {0}")]
    Config(String),
    /// The server refuses this microscope (revoked, or a bad token/code).
    #[error("the server refuses this microscope: {0}")]
    Refused(String),
    /// The local disk failed.
    #[error("state directory: {0}")]
    Io(#[from] std::io::Error),
    /// A path the agent needs cannot be used.
    #[error("{path}: {source}")]
    Path {
        /// The path, and what it is for.
        path: String,
        /// Why not.
        source: std::io::Error,
    },
    /// The hardware could not be set up.
    #[error("hardware: {0}")]
    Hardware(String),
}

/// How the run loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// Asked to stop (SIGTERM or the caller).
    Shutdown,
    /// No work came and `exit_when_idle` was set.
    Idle,
}

/// How the server's certificate is checked, from the config.
fn trust(config: &AgentConfig) -> Result<Trust, AgentError> {
    let plain = config
        .server
        .0
        .iter()
        .find(|url| !url.starts_with("https://"));
    match (&config.ca_file, plain) {
        (Some(_), Some(url)) => Err(AgentError::Config(format!(
            "ca_file is set but the server `{url}` is not https://"
        ))),
        (Some(path), None) => {
            Trust::pinned_from(path).map_err(|e| AgentError::Config(e.to_string()))
        }
        (None, _) => {
            for url in config.server.0.iter() {
                if !url.starts_with("https://") && !is_loopback(url) {
                    // Tokens and images would cross a network nobody controls in the clear.
                    tracing::warn!(server = %url, "the server is plain http:// on another machine; put it behind TLS (deploy/nginx/)");
                }
            }
            Ok(Trust::SystemRoots)
        }
    }
}

/// Refuses, in one line, a server URL the agent could never reach bloodscan at: no scheme (the
/// client would retry "relative URL without a base" forever), another scheme, or a path (the
/// API's own `/api/v1` is added to the server's root, so a path doubles it into a 404).
fn check_server_url(url: &str) -> Result<(), String> {
    let parsed = reqwest::Url::parse(url);
    let root = |u: &reqwest::Url| {
        let host = u.host_str().unwrap_or_default();
        match u.port() {
            Some(port) => format!("{}://{host}:{port}", u.scheme()),
            None => format!("{}://{host}", u.scheme()),
        }
    };
    match parsed {
        Ok(u) if !matches!(u.scheme(), "http" | "https") || !u.has_host() => {
            // `127.0.0.1:8080` parses with `127.0.0.1` as its scheme.
            Err(format!(
                "server `{url}`: give the scheme, e.g. `http://{url}` or `https://{url}`"
            ))
        }
        Ok(u) if u.path() != "/" || u.query().is_some() || u.fragment().is_some() => Err(format!(
            "server `{url}`: name the server's root, `{}`, without a path (the agent adds \
             /api/v1 itself)",
            root(&u)
        )),
        Ok(_) => Ok(()),
        Err(e) => Err(format!(
            "server `{url}`: {e}; give the scheme, e.g. `http://{url}`"
        )),
    }
}

/// True when a URL names this machine.
fn is_loopback(url: &str) -> bool {
    use reqwest::Url;
    use url::Host;
    match Url::parse(url).ok().as_ref().and_then(Url::host) {
        Some(Host::Domain(name)) => name == "localhost",
        Some(Host::Ipv4(ip)) => ip.is_loopback(),
        Some(Host::Ipv6(ip)) => ip.is_loopback(),
        None => false,
    }
}

/// Loads the token, enrolling first if there is none; `None` when asked to stop meanwhile.
async fn token(
    config: &AgentConfig,
    trust: &Trust,
    shutdown: &mut watch::Receiver<bool>,
) -> Result<Option<String>, AgentError> {
    let path = config.state_dir.join("token");
    if let Ok(token) = std::fs::read_to_string(&path) {
        return Ok(Some(token.trim().to_owned()));
    }
    let code = config.enrolment_code.as_deref().ok_or_else(|| {
        AgentError::Config(format!(
            "no token in {} and no enrolment_code in the config",
            path.display()
        ))
    })?;
    let client = Client::with_trust(&config.server.0, None, trust)
        .map_err(|e| AgentError::Refused(e.to_string()))?;
    let mut delay = Backoff::new();
    let enrolled = loop {
        let tried = tokio::select! {
            tried = client.enrol(code, &config.objective) => tried,
            _ = shutdown.changed() => return Ok(None),
        };
        match tried {
            Ok(e) => break e,
            Err(e) if e.is_retryable() => {
                tracing::warn!(error = %e, "enrolling; retrying");
                tokio::select! {
                    () = tokio::time::sleep(delay.next()) => {}
                    _ = shutdown.changed() => return Ok(None),
                }
            }
            Err(e) => return Err(AgentError::Refused(e.to_string())),
        }
    };
    write_private(&path, &enrolled.token).map_err(|source| AgentError::Path {
        path: format!("the token file {}", path.display()),
        source,
    })?;
    tracing::info!(microscope = %enrolled.microscope, "enrolled");
    Ok(Some(enrolled.token))
}

/// Refuses, naming it, a state directory the agent cannot create or write (the token and the
/// spool live there): found at start, not after a scan's first site.
fn usable_state_dir(dir: &Path) -> Result<(), AgentError> {
    let named = |source| AgentError::Path {
        path: format!("state_dir {}", dir.display()),
        source,
    };
    std::fs::create_dir_all(dir).map_err(named)?;
    let probe = dir.join(".writable");
    std::fs::write(&probe, b"").map_err(named)?;
    std::fs::remove_file(&probe).map_err(named)?;
    Ok(())
}

/// Writes the token readable by its owner only.
fn write_private(path: &Path, text: &str) -> std::io::Result<()> {
    use std::io::Write;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    let mut file = options.open(path)?;
    file.write_all(text.as_bytes())?;
    file.sync_all()
}

/// Exponential backoff with jitter, 0.5 s doubling to 60 s.
#[derive(Debug)]
struct Backoff {
    next_s: f64,
}

impl Backoff {
    fn new() -> Self {
        Self { next_s: 0.5 }
    }

    fn next(&mut self) -> Duration {
        // Full jitter: agents that lost the server together do not return together.
        let s = rand::random_range(0.0..=self.next_s);
        self.next_s = (self.next_s * 2.0).min(60.0);
        Duration::from_secs_f64(s)
    }

    fn reset(&mut self) {
        self.next_s = 0.5;
    }
}

/// Runs until `shutdown` turns true (or, with `exit_when_idle`, until no job comes).
pub async fn run(
    config: AgentConfig,
    mut shutdown: watch::Receiver<bool>,
) -> Result<RunEnd, AgentError> {
    let machine =
        Arc::new(Machine::new(&config.backend).map_err(|e| AgentError::Hardware(e.to_string()))?);
    // Refuse to claim work for hardware that does not answer (systemd restarts us).
    let probe = machine.clone();
    tokio::task::spawn_blocking(move || probe.open().map(drop))
        .await
        .map_err(|e| AgentError::Hardware(e.to_string()))?
        .map_err(|e| AgentError::Hardware(e.to_string()))?;
    usable_state_dir(&config.state_dir)?;
    let spool_dir = config.state_dir.join("spool");
    let spool = Spool::open(spool_dir.clone()).map_err(|source| AgentError::Path {
        path: format!("the spool {}", spool_dir.display()),
        source,
    })?;
    // Read once: the CA file, and the warning about plain http.
    let trust = trust(&config)?;
    // Something that is not bloodscan at the configured address is refused now, before a
    // one-time code is spent on it; a server not up yet is waited for as ever.
    let probe = Client::with_trust(&config.server.0, None, &trust)
        .map_err(|e| AgentError::Refused(e.to_string()))?;
    match probe.identify().await {
        Ok(version) => tracing::info!(server = %probe.server(), %version, "server identified"),
        Err(LinkError::Refused { message, .. }) => return Err(AgentError::Refused(message)),
        Err(e) => tracing::warn!(error = %e, "server not answering yet; will keep trying"),
    }
    let Some(token) = token(&config, &trust, &mut shutdown).await? else {
        return Ok(RunEnd::Shutdown);
    };
    let client = Client::with_trust(&config.server.0, Some(token), &trust)
        .map_err(|e| AgentError::Refused(e.to_string()))?;
    let mut backoff = Backoff::new();
    loop {
        if *shutdown.borrow() {
            return Ok(RunEnd::Shutdown);
        }
        let claimed = tokio::select! {
            c = client.claim(config.poll_s) => c,
            _ = shutdown.changed() => return Ok(RunEnd::Shutdown),
        };
        match claimed {
            Ok(Some(lease)) => {
                backoff.reset();
                tracing::info!(job = %lease.job_id, attempt = lease.attempt, "claimed");
                run_job(&config, &client, &spool, &machine, lease, &shutdown).await?;
            }
            Ok(None) if config.exit_when_idle => return Ok(RunEnd::Idle),
            Ok(None) => {}
            Err(LinkError::Unauthorized(m)) => return Err(AgentError::Refused(m)),
            Err(e) => {
                tracing::warn!(error = %e, "claiming; retrying");
                tokio::select! {
                    () = tokio::time::sleep(backoff.next()) => {}
                    _ = shutdown.changed() => return Ok(RunEnd::Shutdown),
                }
            }
        }
    }
}

/// What the scan thread reports.
#[derive(Debug)]
enum ScanVerdict {
    /// Every site is spooled.
    Finished,
    /// Stopped early (cancelled, fenced, shutdown, disk full); the reason.
    Stopped(String),
    /// The hardware or the procedure failed; the reason.
    Failed(String),
}

/// How an attempt leaves its job: decided once, carried out once ([`Attempt::leave`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Exit {
    /// A coordinator cancelled the job: nothing spooled will be wanted.
    Cancelled,
    /// Stopping, fenced, or not completed: the spool and the resume state stay for the next
    /// life or lease.
    Keep,
    /// Completed (or its completion refused for good): the spool is done with.
    Ended(AttemptOutcome),
}

/// A background task aborted when its owner drops it, however the owner ends.
#[derive(Debug)]
struct Task(tokio::task::JoinHandle<()>);

impl Drop for Task {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// One attempt at a job: the heartbeat and the uploader it owns (aborted when it is dropped),
/// and the flags the three tasks share.
struct Attempt<'a> {
    client: &'a Client,
    spool: &'a Spool,
    job_id: String,
    number: u32,
    flags: Arc<JobFlags>,
    spooled: Arc<Notify>,
    _heartbeat: Task,
    uploader: Task,
}

impl<'a> Attempt<'a> {
    /// Starts the heartbeat and the uploader for `lease`, `sites_done` of whose sites are done.
    fn start(
        config: &AgentConfig,
        client: &'a Client,
        spool: &'a Spool,
        lease: &Lease,
        sites_done: usize,
    ) -> Self {
        let flags = Arc::new(JobFlags::default());
        flags
            .sites_done
            .store(u32::try_from(sites_done).unwrap_or(0), Ordering::SeqCst);
        let spooled = Arc::new(Notify::new());
        let heartbeat = Task(tokio::spawn(heartbeat_loop(
            client.clone(),
            lease.job_id.clone(),
            lease.attempt,
            flags.clone(),
            Duration::from_secs_f64(config.heartbeat_s.max(0.05)),
        )));
        let uploader = Task(tokio::spawn(upload_loop(
            client.clone(),
            spool.clone(),
            lease.job_id.clone(),
            lease.attempt,
            flags.clone(),
            spooled.clone(),
        )));
        Attempt {
            client,
            spool,
            job_id: lease.job_id.clone(),
            number: lease.attempt,
            flags,
            spooled,
            _heartbeat: heartbeat,
            uploader,
        }
    }

    /// After the scan: waits for every spooled site to reach the server, then completes the
    /// attempt with what the scan and the server's refusals say; how the attempt leaves.
    async fn conclude(&mut self, verdict: &ScanVerdict, shutdown: &watch::Receiver<bool>) -> Exit {
        self.flags.scan_done.store(true, Ordering::SeqCst);
        self.spooled.notify_one();
        let mut shutdown = shutdown.clone();
        if self.flags.cancelled.load(Ordering::SeqCst) {
            return Exit::Cancelled;
        }
        if *shutdown.borrow() || self.flags.fenced.load(Ordering::SeqCst) {
            return Exit::Keep;
        }
        // Everything spooled must reach the server before the job can end; a stop request ends
        // the wait (the spool keeps what is left for the next life).
        tokio::select! {
            _ = &mut self.uploader.0 => {}
            Ok(_) = shutdown.wait_for(|stop| *stop) => {
                tracing::info!(job = %self.job_id, "stopping with uploads pending; the spool keeps them");
                return Exit::Keep;
            }
        }
        if self.flags.cancelled.load(Ordering::SeqCst) {
            return Exit::Cancelled;
        }
        if self.flags.fenced.load(Ordering::SeqCst) {
            return Exit::Keep;
        }
        let complete = self.completion(verdict);
        let mut backoff = Backoff::new();
        loop {
            let tried = tokio::select! {
                tried = self.client.complete(&self.job_id, &complete) => tried,
                // Not completed: the lease lapses and the job is resumed or retried.
                Ok(_) = shutdown.wait_for(|stop| *stop) => return Exit::Keep,
            };
            match tried {
                Ok(()) => return Exit::Ended(complete.outcome),
                Err(e) if e.is_retryable() => {
                    tokio::select! {
                        () = tokio::time::sleep(backoff.next()) => {}
                        Ok(_) = shutdown.wait_for(|stop| *stop) => return Exit::Keep,
                    }
                }
                Err(e) => {
                    tracing::warn!(job = %self.job_id, error = %e, "completion refused");
                    return Exit::Ended(complete.outcome);
                }
            }
        }
    }

    /// The completion this attempt sends: failed with the server's refusal or the scan's
    /// reason, else succeeded.
    fn completion(&self, verdict: &ScanVerdict) -> Complete {
        let failed = |reason: &str| Complete {
            attempt: self.number,
            outcome: AttemptOutcome::Failed,
            reason: Some(reason.chars().take(900).collect()),
        };
        match (verdict, self.flags.refusal()) {
            (_, Some(refusal)) => failed(refusal),
            (ScanVerdict::Finished, None) => Complete {
                attempt: self.number,
                outcome: AttemptOutcome::Succeeded,
                reason: None,
            },
            (ScanVerdict::Stopped(reason) | ScanVerdict::Failed(reason), None) => failed(reason),
        }
    }

    /// Carries out `exit` on the spool; the tasks stop as the attempt drops.
    fn leave(self, exit: Exit, state: &ResumeState) -> Result<(), AgentError> {
        match exit {
            Exit::Cancelled => {
                self.spool.forget(&self.job_id)?;
                tracing::info!(job = %self.job_id, "cancelled by a coordinator; spool cleared");
            }
            Exit::Keep => self.spool.save_state(state)?,
            Exit::Ended(outcome) => {
                self.spool.forget(&self.job_id)?;
                tracing::info!(job = %self.job_id, ?outcome, "job ended");
            }
        }
        Ok(())
    }
}

/// The resume state for `lease` (the spool's, when this job was under way), and the sites done.
fn resume(spool: &Spool, lease: &Lease) -> Result<(ResumeState, BTreeSet<u32>), AgentError> {
    let state = match spool.load_state(&lease.job_id)? {
        Some(mut s) => {
            tracing::info!(job = %lease.job_id, spooled = s.spooled_sites.len(), "resuming from the spool");
            s.lease = lease.clone();
            s
        }
        None => ResumeState {
            lease: lease.clone(),
            spooled_sites: Vec::new(),
            next_z_steps: 0,
            memory: Default::default(),
        },
    };
    spool.save_state(&state)?;
    let done = lease
        .completed_sites
        .iter()
        .chain(&state.spooled_sites)
        .copied()
        .collect();
    Ok((state, done))
}

async fn run_job(
    config: &AgentConfig,
    client: &Client,
    spool: &Spool,
    machine: &Arc<Machine>,
    lease: Lease,
    shutdown: &watch::Receiver<bool>,
) -> Result<(), AgentError> {
    let (state, done) = resume(spool, &lease)?;
    let mut attempt = Attempt::start(config, client, spool, &lease, done.len());
    let scan = {
        let (flags, spooled, spool) = (
            attempt.flags.clone(),
            attempt.spooled.clone(),
            spool.clone(),
        );
        let (machine, shutdown) = (machine.clone(), shutdown.clone());
        let min_free_bytes = config.min_free_mb * 1024 * 1024;
        let state = state.clone();
        let rerun_connect = config.rerun_connect.clone();
        tokio::task::spawn_blocking(move || {
            let live = rerun_connect.as_deref().and_then(|url| {
                LiveStream::connect(url, &state.lease.job_id)
                    .inspect_err(|e| tracing::warn!(url, error = %e, "no live Rerun stream"))
                    .ok()
            });
            let job = ScanJob {
                machine: &machine,
                done: &done,
                spool: &spool,
                flags: &flags,
                spooled: &spooled,
                shutdown: &shutdown,
                min_free_bytes,
                live: live.as_ref(),
            };
            scan_job(job, state)
        })
    };
    let (verdict, state) = scan.await.unwrap_or_else(|e| {
        (
            ScanVerdict::Failed(format!("scan thread: {e}")),
            state.clone(),
        )
    });
    tracing::info!(job = %lease.job_id, ?verdict, "scan ended");
    let exit = attempt.conclude(&verdict, shutdown).await;
    attempt.leave(exit, &state)
}

/// Renews the lease until aborted; notes cancellation and fencing.
async fn heartbeat_loop(
    client: Client,
    job_id: String,
    attempt: u32,
    flags: Arc<JobFlags>,
    every: Duration,
) {
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let beat = Heartbeat {
            attempt,
            progress: Progress {
                sites_done: flags.sites_done.load(Ordering::SeqCst),
                message: String::new(),
            },
        };
        match client.heartbeat(&job_id, &beat).await {
            Ok(reply) if reply.cancel => {
                flags.cancelled.store(true, Ordering::SeqCst);
                return;
            }
            Ok(_) => {}
            Err(LinkError::Fenced(m) | LinkError::Unauthorized(m)) => {
                tracing::warn!(job = %job_id, attempt, reason = %m, "lease lost");
                flags.fenced.store(true, Ordering::SeqCst);
                return;
            }
            // The network is down: keep scanning, the spool holds the work.
            Err(e) => tracing::debug!(error = %e, "heartbeat failed"),
        }
    }
}

/// Uploads spooled sites until the scan is done and the spool is empty.
async fn upload_loop(
    client: Client,
    spool: Spool,
    job_id: String,
    attempt: u32,
    flags: Arc<JobFlags>,
    spooled: Arc<Notify>,
) {
    let mut backoff = Backoff::new();
    loop {
        if flags.should_stop() {
            return;
        }
        let pending = match spool.pending(&job_id) {
            Ok(p) => p,
            Err(e) => {
                tracing::error!(error = %e, "reading the spool");
                return;
            }
        };
        if pending.is_empty() {
            if flags.scan_done.load(Ordering::SeqCst) {
                return;
            }
            tokio::select! {
                () = spooled.notified() => {}
                () = tokio::time::sleep(Duration::from_secs(1)) => {}
            }
            continue;
        }
        for entry in pending {
            if flags.should_stop() {
                return;
            }
            loop {
                match upload_entry(&client, &spool, &job_id, attempt, &entry).await {
                    Ok(()) => {
                        backoff.reset();
                        break;
                    }
                    Err(UploadError::Link(
                        e @ (LinkError::Fenced(_) | LinkError::Unauthorized(_)),
                    )) => {
                        tracing::warn!(error = %e, site = entry.site_index, "upload fenced; stopping uploads");
                        flags.fenced.store(true, Ordering::SeqCst);
                        return;
                    }
                    Err(UploadError::Link(e)) if e.is_retryable() => {
                        tracing::warn!(error = %e, site = entry.site_index, "upload failed; retrying");
                        tokio::time::sleep(backoff.next()).await;
                        if flags.should_stop() {
                            return;
                        }
                    }
                    Err(e) => {
                        // The server will never take it (a 4xx no retry changes), or it is
                        // unreadable here (a corrupt file, a failing disk): set aside for a
                        // person, and the attempt ends failed with the reason (a retry redoes
                        // the site) instead of sending it again and again.
                        let why = match &e {
                            UploadError::Link(_) => {
                                format!("the server refused site {}: {e}", entry.site_index)
                            }
                            UploadError::Spool(_) => {
                                format!("site {} unreadable in the spool: {e}", entry.site_index)
                            }
                        };
                        match spool.set_aside(&job_id, &entry, &why) {
                            Ok(kept) => tracing::error!(
                                site = entry.site_index,
                                kept = %kept.display(),
                                reason = %why,
                                "site set aside; the attempt ends failed"
                            ),
                            Err(io) => tracing::error!(
                                site = entry.site_index,
                                reason = %why,
                                error = %io,
                                "site could not be set aside; the attempt ends failed"
                            ),
                        }
                        let _ = flags.refused.set(why);
                        return;
                    }
                }
            }
        }
    }
}

/// Why one spooled site did not reach the server.
#[derive(Debug, thiserror::Error)]
enum UploadError {
    /// The server or the network.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// Reading the site from, or removing it from, the local spool.
    #[error("spool: {0}")]
    Spool(#[from] std::io::Error),
}

async fn upload_entry(
    client: &Client,
    spool: &Spool,
    job_id: &str,
    attempt: u32,
    entry: &super::spool::Entry,
) -> Result<(), UploadError> {
    let uploading = std::time::Instant::now();
    let (manifest, images) = spool.load(entry)?;
    for (image, bytes) in manifest.images.iter().zip(images) {
        client
            .put_blob(job_id, attempt, &image.sha256, bytes)
            .await?;
    }
    client.post_stack(job_id, &manifest.upload(attempt)).await?;
    tracing::info!(
        site = manifest.site_index,
        upload_ms = uploading.elapsed().as_secs_f64() * 1e3,
        "site uploaded"
    );
    // Only now, confirmed, may it go.
    spool.remove(entry)?;
    Ok(())
}

/// What one job's scan thread works with.
struct ScanJob<'a> {
    machine: &'a Machine,
    done: &'a BTreeSet<u32>,
    spool: &'a Spool,
    flags: &'a JobFlags,
    spooled: &'a Notify,
    shutdown: &'a watch::Receiver<bool>,
    min_free_bytes: u64,
    live: Option<&'a LiveStream>,
}

/// The scan itself, on a blocking thread: every unfinished site, each through the sinks (spooled
/// before the next).
fn scan_job(job: ScanJob<'_>, mut state: ResumeState) -> (ScanVerdict, ResumeState) {
    let spec = state.lease.spec.clone();
    let job_id = state.lease.job_id.clone();
    let mut rig = match job.machine.open() {
        Ok(rig) => rig,
        Err(e) => {
            return (
                ScanVerdict::Failed(format!("opening the microscope: {e}")),
                state,
            );
        }
    };
    let plan = ScanPlan {
        nx: spec.grid.columns,
        ny: spec.grid.rows,
        overlap: spec.grid.overlap,
        fov_um: rig.fov_um,
        xy_step_um: rig.xy_step_um,
        centre: Steps3::default(),
    };
    let sites = match plan.sites(&rig.stage.travel()) {
        Ok(s) => s,
        Err(e) => return (ScanVerdict::Failed(e.to_string()), state),
    };
    // The job's sites (all of the grid, or a rescan's list) not yet stored or spooled, in scan
    // order.
    let visit: Vec<usize> = spec
        .visited()
        .into_iter()
        .filter(|i| !job.done.contains(i))
        .filter_map(|i| usize::try_from(i).ok())
        .collect();
    if visit.is_empty() {
        return (ScanVerdict::Finished, state);
    }
    let resolution = Resolution::DOWNSAMPLED;
    let mut focus = MethodFocus::configured(
        spec.method,
        resolution,
        spec.stack.images as usize,
        i64::from(spec.stack.dz_steps),
    )
    .with_z_stage(rig.z_step_um, rig.clearance_um);
    focus.set_memory(state.memory.clone());
    let mut hw = Hardware {
        stage: rig.stage.as_mut(),
        camera: rig.camera.as_mut(),
        clock: rig.clock.as_ref(),
    };
    let z_steps = state.next_z_steps;
    let mut tally = FailureTally::new(spec.max_failed_sites_in_a_row);
    let result = {
        let kept = SpoolSite {
            spool: job.spool,
            job_id: &job_id,
        }
        .then(SaveResume {
            spool: job.spool,
            state: &mut state,
        })
        .then(Announce {
            flags: job.flags,
            spooled: job.spooled,
        })
        .then(
            job.live
                .map(|live| LiveSite::new(move |site, t_s| live.send(site, t_s))),
        )
        .then(StopWhen {
            flags: job.flags,
            shutting_down: || *job.shutdown.borrow(),
            spool: job.spool,
            min_free_bytes: job.min_free_bytes,
        });
        let size_px = (resolution.width, resolution.height);
        // The tally comes last: a failed site is spooled before its count may stop the scan.
        let mut sink = Keep::new(spec.save_policy, &plan, size_px, kept).then(&mut tally);
        run_sites(&mut hw, &sites, &visit, z_steps, &mut focus, &mut sink)
    };
    state.memory = focus.memory().clone();
    let end = match result {
        Err(e) => ScanVerdict::Failed(e.to_string()),
        Ok(end) => match end.stopped {
            Some(reason) if tally.gave_up.is_some() => ScanVerdict::Failed(reason),
            Some(reason) => ScanVerdict::Stopped(reason),
            None if tally.all_failed() => ScanVerdict::Failed(format!(
                "every site failed; the last: {}",
                tally.last_reason
            )),
            None => ScanVerdict::Finished,
        },
    };
    (end, state)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_config_without_a_backend_is_refused_in_one_line_not_simulated() {
        let dir = scratch("backend");
        let path = dir.join("agent.toml");
        std::fs::write(
            &path,
            "server = \"http://127.0.0.1:8080\"\nstate_dir = \"/tmp/s\"\n",
        )
        .unwrap();
        let err = super::AgentConfig::load(&path).unwrap_err().to_string();
        assert!(err.contains("no [backend] table"), "{err}");
        assert!(err.contains(&path.display().to_string()), "{err}");
        assert_eq!(err.lines().count(), 1, "{err}");
        // Any other mistake: one line, with where it is.
        std::fs::write(
            &path,
            "server = \"http://127.0.0.1:8080\"\nstate_dir = \"/tmp/s\"\npoll_s = \"often\"\n[backend]\nkind = \"openflexure\"\nurl = \"http://pi:5000\"\n",
        )
        .unwrap();
        let err = super::AgentConfig::load(&path).unwrap_err().to_string();
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.contains("line 3"), "{err}");
    }

    #[test]
    fn a_state_dir_that_cannot_be_used_is_named() {
        let dir = scratch("state-dir");
        let file = dir.join("a-file");
        std::fs::write(&file, "").unwrap();
        let state_dir = file.join("state");
        let err = super::usable_state_dir(&state_dir).unwrap_err().to_string();
        assert!(
            err.starts_with(&format!("state_dir {}:", state_dir.display())),
            "{err}"
        );
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(super::usable_state_dir(&dir.join("fine")).is_ok());
    }

    /// A fresh directory of this test process.
    fn scratch(name: &str) -> std::path::PathBuf {
        let dir =
            std::env::temp_dir().join(format!("bloodscan-agent-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_server_url_without_a_scheme_or_with_a_path_is_refused_in_one_line() {
        for (url, says) in [
            (
                "127.0.0.1:18181",
                "give the scheme, e.g. `http://127.0.0.1:18181`",
            ),
            ("localhost:8080", "give the scheme"),
            ("bloodscan.clinic.lan", "give the scheme"),
            ("ftp://bloodscan.lan", "give the scheme"),
            (
                "http://127.0.0.1:8080/api/v1",
                "root, `http://127.0.0.1:8080`, without a path",
            ),
            ("https://bloodscan.lan/bloodscan/", "without a path"),
            ("http://127.0.0.1:8080/?x=1", "without a path"),
        ] {
            let text = format!("server = \"{url}\"\nstate_dir = \"/tmp/s\"\n");
            let err = toml::from_str::<super::AgentConfig>(&text)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(err.contains(says), "{url}: {err}");
        }
        for url in [
            "http://127.0.0.1:8080",
            "https://bloodscan.lan/",
            "http://[::1]:8080",
        ] {
            assert_eq!(super::check_server_url(url), Ok(()), "{url}");
        }
    }

    use super::{Servers, is_loopback};

    #[test]
    fn the_server_is_one_url_or_a_list_of_replicas() {
        #[derive(serde::Deserialize)]
        struct Only {
            server: Servers,
        }
        let one: Only = toml::from_str("server = \"http://a:8080\"").unwrap();
        assert_eq!(one.server.0, ["http://a:8080"]);
        let many: Only = toml::from_str("server = [\"http://a\", \"http://b\"]").unwrap();
        assert_eq!(many.server.0, ["http://a", "http://b"]);
        let none = toml::from_str::<Only>("server = []").err().unwrap();
        assert!(none.to_string().contains("at least one URL"), "{none}");
    }

    #[test]
    fn loopback_servers_are_told_from_remote_ones() {
        for local in [
            "http://127.0.0.1:8080",
            "http://localhost:8080/",
            "http://[::1]:8080",
            "http://127.0.0.2",
        ] {
            assert!(is_loopback(local), "{local}");
        }
        for remote in [
            "http://bloodscan.clinic.lan:8080",
            "http://192.168.1.20",
            "http://[2001:db8::1]:80",
            "http://localhost.evil.example",
        ] {
            assert!(!is_loopback(remote), "{remote}");
        }
    }
}
