//! `/metrics` in Prometheus text format: queue depth by state, active leases, uploads, bytes
//! stored and request latencies by route.

use std::sync::Arc;

use bloodscan_protocol::api::JobState;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::storage::sqlite::WriteCounters;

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

/// A job state.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StateLabels {
    state: String,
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
    stacks_stored: Counter,
    requests: Family<RouteLabels, Histogram>,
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
        let stacks_stored = Counter::default();
        registry.register(
            "stacks_stored",
            "Stacks newly stored",
            stacks_stored.clone(),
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
            requests,
        }
    }

    /// Counts a newly stored blob.
    pub fn blob_stored(&self, size_bytes: u64) {
        self.blobs_stored.inc();
        self.bytes_stored.inc_by(size_bytes);
    }

    /// Counts a newly stored stack.
    pub fn stack_stored(&self) {
        self.stacks_stored.inc();
    }

    /// Records one request's latency.
    pub fn observe(&self, labels: RouteLabels, seconds: f64) {
        self.requests.get_or_create(&labels).observe(seconds);
    }

    /// The text exposition, with the queue gauges set from `depth` and the claimers `waiting`.
    pub fn render(
        &self,
        depth: &[(JobState, i64)],
        waiting: usize,
    ) -> Result<String, std::fmt::Error> {
        self.waiting.set(i64::try_from(waiting).unwrap_or(i64::MAX));
        for (state, n) in depth {
            self.jobs
                .get_or_create(&StateLabels {
                    state: state.as_str().to_owned(),
                })
                .set(*n);
            if *state == JobState::Running {
                self.leases.set(*n);
            }
        }
        let mut out = String::new();
        prometheus_client::encoding::text::encode(&mut out, &self.registry)?;
        Ok(out)
    }
}
