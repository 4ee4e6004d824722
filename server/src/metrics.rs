//! `/metrics` in OpenMetrics text: queue depth by state and the oldest queued job's age, active
//! leases, microscopes online and offline, uploads, bytes stored, stacks by outcome, and request
//! latencies by route. Jobs, microscopes and reviewers' marks carry a `clinic` label, bounded:
//! the first clinics made (a configured number) by name, every later one as `other`.

use std::sync::Arc;

use bloodscan_protocol::api::JobState;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// An engine's writing transactions and the commits that made them durable (transactions ÷
/// commits is the mean group size): counted by the engine, exported here.
#[derive(Debug, Clone, Default)]
pub struct WriteCounters {
    /// Writing transactions committed.
    pub transactions: Counter,
    /// Commits that held at least one transaction (each one fsync under `Full`).
    pub commits: Counter,
}

/// A route and its method.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RouteLabels {
    /// The matched path pattern (not the raw path: bounded cardinality).
    pub route: String,
    /// HTTP method, from a closed set (`other` for the rest).
    pub method: &'static str,
    /// Status class, e.g. `2xx`.
    pub status: String,
}

/// A job state in a clinic.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StateLabels {
    state: String,
    clinic: String,
}

/// A microscope status in a clinic: `online`, `offline` (active but silent) or `revoked`.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StatusLabels {
    status: &'static str,
    clinic: String,
}

/// The `clinic` label a clinic's series carry, bounded: the first `max` clinics made keep
/// their name, every later one is `other`, so the series stay few however many clinics join.
#[derive(Debug, Clone)]
pub struct ClinicLabels {
    named: std::collections::HashSet<String>,
}

/// The label of the clinics past the bound.
pub const OTHER_CLINICS: &str = "other";

impl ClinicLabels {
    /// From every clinic as (id, name): ids give the order they were made in.
    pub fn new(clinics: &[(i64, String)], max: usize) -> Self {
        let mut by_age: Vec<&(i64, String)> = clinics.iter().collect();
        by_age.sort_by_key(|(id, _)| *id);
        Self {
            named: by_age
                .into_iter()
                .take(max)
                .map(|(_, name)| name.clone())
                .collect(),
        }
    }

    /// The label of the clinic `name`.
    pub fn of(&self, name: &str) -> String {
        if self.named.contains(name) {
            name.to_owned()
        } else {
            OTHER_CLINICS.to_owned()
        }
    }
}

/// A stack's outcome, by its stored name (a closed set).
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct OutcomeLabels {
    outcome: &'static str,
}

/// A clinic and how a reviewer's mark stood against the verdict of its microscopes.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct MarkLabels {
    clinic: String,
    verdict: &'static str,
}

/// What `/metrics` reads from the store each time it is scraped.
#[derive(Debug, Clone, Default)]
pub struct Snapshot {
    /// Jobs by clinic label and state.
    pub depth: Vec<(String, JobState, i64)>,
    /// Claimers long-polling now.
    pub waiting: usize,
    /// Age of the oldest queued job, s (0 when none waits).
    pub oldest_queued_s: f64,
    /// Microscopes by clinic label and status.
    pub microscopes: Vec<(String, MicroscopeCounts)>,
    /// The data directory's filesystem, if it could be read.
    pub disk: Option<crate::disk::DiskSpace>,
    /// Reviewers' field marks by clinic label and how each stood against the machine's verdict
    /// (`agreed`, `missed`, `false_alarm`, `unjudged`), every pair present.
    pub review_marks: Vec<(String, &'static str, i64)>,
}

/// Microscopes by what the fleet page would show.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MicroscopeCounts {
    /// Active and heard from within the online window.
    pub online: i64,
    /// Active but silent (or never heard from).
    pub offline: i64,
    /// Revoked.
    pub revoked: i64,
}

/// The server's metrics.
#[derive(Debug, Clone)]
pub struct Metrics {
    registry: Arc<Registry>,
    jobs: Family<StateLabels, Gauge>,
    leases: Gauge,
    waiting: Gauge,
    blobs_stored: Counter,
    bytes_stored: Counter,
    stacks_stored: Family<OutcomeLabels, Counter>,
    stacks_warned: Counter,
    oldest_queued: Gauge<f64, std::sync::atomic::AtomicU64>,
    microscopes: Family<StatusLabels, Gauge>,
    requests: Family<RouteLabels, Histogram>,
    disk_free: Gauge,
    disk_size: Gauge,
    review_marks: Family<MarkLabels, Gauge>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new(&WriteCounters::default())
    }
}

impl Metrics {
    /// All metrics registered, at zero, with the database's write counters.
    pub fn new(db: &WriteCounters) -> Self {
        let mut registry = Registry::with_prefix("bloodscan");
        registry.register(
            "db_transactions",
            "Writing transactions committed",
            db.transactions.clone(),
        );
        registry.register(
            "db_commits",
            "SQLite commits (one fsync each); transactions per commit is the group-commit size",
            db.commits.clone(),
        );
        let jobs = Family::<StateLabels, Gauge>::default();
        registry.register("jobs", "Jobs by state", jobs.clone());
        let leases = Gauge::default();
        registry.register(
            "active_leases",
            "Jobs leased to a microscope",
            leases.clone(),
        );
        let waiting = Gauge::default();
        registry.register(
            "claims_waiting",
            "Microscopes long-polling for a job",
            waiting.clone(),
        );
        let blobs_stored = Counter::default();
        registry.register(
            "blobs_stored",
            "Image blobs newly stored",
            blobs_stored.clone(),
        );
        let bytes_stored = Counter::default();
        registry.register(
            "stored_bytes",
            "Bytes of image blobs newly stored",
            bytes_stored.clone(),
        );
        let stacks_stored = Family::<OutcomeLabels, Counter>::default();
        registry.register(
            "stacks_stored",
            "Stacks newly stored, by outcome (accepted, unverified, failsafe_tripped, failed, no_sample)",
            stacks_stored.clone(),
        );
        // Every outcome from the start, at zero: a first failure is then an increase, which
        // `increase()` sees (a series born at 1 it does not).
        for outcome in bloodscan_protocol::StackOutcome::ALL {
            let _ = stacks_stored.get_or_create(&OutcomeLabels {
                outcome: outcome.as_str(),
            });
        }
        let stacks_warned = Counter::default();
        registry.register(
            "stacks_warned",
            "Stacks newly stored with a warning for reviewers: a doubt about the chosen image \
             (notes on what the procedure chose never count)",
            stacks_warned.clone(),
        );
        let oldest_queued = Gauge::<f64, std::sync::atomic::AtomicU64>::default();
        registry.register(
            "oldest_queued_job_age_seconds",
            "How long the oldest queued job has waited (0 when none waits)",
            oldest_queued.clone(),
        );
        let microscopes = Family::<StatusLabels, Gauge>::default();
        registry.register(
            "microscopes",
            "Microscopes by status: online (heard from in the last 90 s), offline, revoked",
            microscopes.clone(),
        );
        let disk_free = Gauge::default();
        registry.register(
            "disk_free_bytes",
            "Bytes free to the server on the data directory's filesystem (staging, SQLite, caches)",
            disk_free.clone(),
        );
        let disk_size = Gauge::default();
        registry.register(
            "disk_size_bytes",
            "Size of the data directory's filesystem",
            disk_size.clone(),
        );
        let review_marks = Family::<MarkLabels, Gauge>::default();
        registry.register(
            "review_marks",
            "Fields reviewers marked, by microscope and how the mark stood against the smart \
             stack's verdict: agreed; missed (accepted, marked out of focus); false_alarm \
             (flagged, marked in focus); unjudged (the mark says nothing of focus)",
            review_marks.clone(),
        );
        let requests = Family::<RouteLabels, Histogram>::new_with_constructor(|| {
            // 0.5 ms to ~30 s: a long-poll claim lands in the top buckets.
            Histogram::new(exponential_buckets(0.0005, 2.5, 13))
        });
        registry.register(
            "http_request_duration_seconds",
            "Request latency",
            requests.clone(),
        );
        Self {
            registry: Arc::new(registry),
            jobs,
            leases,
            waiting,
            blobs_stored,
            bytes_stored,
            stacks_stored,
            stacks_warned,
            oldest_queued,
            microscopes,
            requests,
            disk_free,
            disk_size,
            review_marks,
        }
    }

    /// Counts a newly stored blob.
    pub fn blob_stored(&self, size_bytes: u64) {
        self.blobs_stored.inc();
        self.bytes_stored.inc_by(size_bytes);
    }

    /// Counts a newly stored stack by its outcome's stored name, and whether it carries a
    /// warning.
    pub fn stack_stored(&self, outcome: &'static str, warned: bool) {
        self.stacks_stored
            .get_or_create(&OutcomeLabels { outcome })
            .inc();
        if warned {
            self.stacks_warned.inc();
        }
    }

    /// Records one request's latency.
    pub fn observe(&self, labels: RouteLabels, seconds: f64) {
        self.requests.get_or_create(&labels).observe(seconds);
    }

    /// The text exposition, with the gauges set from `now`.
    pub fn render(&self, now: &Snapshot) -> Result<String, std::fmt::Error> {
        self.waiting
            .set(i64::try_from(now.waiting).unwrap_or(i64::MAX));
        self.oldest_queued.set(now.oldest_queued_s);
        // Recounted each scrape: a renamed or emptied clinic's series go, not linger.
        self.microscopes.clear();
        for (clinic, counts) in &now.microscopes {
            let MicroscopeCounts {
                online,
                offline,
                revoked,
            } = *counts;
            for (status, n) in [
                ("online", online),
                ("offline", offline),
                ("revoked", revoked),
            ] {
                self.microscopes
                    .get_or_create(&StatusLabels {
                        status,
                        clinic: clinic.clone(),
                    })
                    .inc_by(n);
            }
        }
        self.jobs.clear();
        let mut leases = 0;
        for (clinic, state, n) in &now.depth {
            self.jobs
                .get_or_create(&StateLabels {
                    state: state.as_str().to_owned(),
                    clinic: clinic.clone(),
                })
                .inc_by(*n);
            if *state == JobState::Running {
                leases += *n;
            }
        }
        self.leases.set(leases);
        if let Some(disk) = now.disk {
            self.disk_free
                .set(i64::try_from(disk.free_bytes).unwrap_or(i64::MAX));
            self.disk_size
                .set(i64::try_from(disk.size_bytes).unwrap_or(i64::MAX));
        }
        // Recounted from the store each scrape: a mark changed or cleared changes its count.
        self.review_marks.clear();
        for (clinic, verdict, n) in &now.review_marks {
            self.review_marks
                .get_or_create(&MarkLabels {
                    clinic: clinic.clone(),
                    verdict,
                })
                .inc_by(*n);
        }
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry)?;
        Ok(out)
    }
}
