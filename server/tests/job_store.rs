//! The `JobStore` conformance suite, written once and run against every implementation (River's
//! `riverdrivertest` is the model): each case is a function over a [`Fixture`], and
//! `conformance!` instantiates every case for one store. A new engine adds a fixture and one
//! `conformance!` line.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::sync::Arc;
use std::time::Duration;

use bloodscan_protocol::StackOutcome;
use bloodscan_protocol::api::{
    AttemptOutcome, Capabilities, Complete, EnrolRequest, Heartbeat, JobSpec, JobState, Lease,
    Progress, SubmitJob, Target,
};
use bloodscan_server::admin;
use bloodscan_server::admin::NewRoles;
use bloodscan_server::auth::ClinicRole;
use bloodscan_server::clock::{ManualClock, WallClock};
use bloodscan_server::hash::sha256_hex;
use bloodscan_server::jobs::access::Member;
use bloodscan_server::jobs::{Access, JobFilter, Scope};
use bloodscan_server::jobs::{Agent, Conflict, JobError, JobStore, Queue, QueueConfig};
use bloodscan_server::storage::postgres::{PgConfig, PostgresJobStore, open as open_postgres};
use bloodscan_server::storage::sqlite::{Db, SqliteAccountStore, SqliteJobStore};
use common::{PASSWORD, fresh_dir, site_images, stack_upload};

/// A store under test, with the people and microscopes its cases need.
trait Fixture: Sized {
    /// A fresh, empty store and the clock its queue keeps.
    async fn open(name: &str) -> Self;
    /// The store.
    fn store(&self) -> Arc<dyn JobStore>;
    /// The clock.
    fn clock(&self) -> Arc<ManualClock>;
    /// Registers and enrols a microscope in the default clinic.
    async fn microscope(&self, name: &str, objective: &str) -> Agent {
        self.microscope_in(name, objective, "default").await
    }
    /// Registers and enrols a microscope in the clinic of this name.
    async fn microscope_in(&self, name: &str, objective: &str, clinic: &str) -> Agent;
    /// Adds a clinic: its id.
    async fn clinic(&self, name: &str) -> i64;
    /// Adds a person with a role in one clinic: their user id.
    async fn member(&self, name: &str, clinic: &str, role: ClinicRole) -> i64;
    /// A coordinator's user id.
    async fn coordinator(&self) -> i64;
    /// Whether the engine is there to test (a skip is said on stderr; CI never skips).
    fn available() -> bool {
        true
    }
}

/// SQLite in a fresh directory.
struct Sqlite {
    db: Db,
    clock: Arc<ManualClock>,
}

impl Fixture for Sqlite {
    async fn open(name: &str) -> Self {
        let db = Db::open(&fresh_dir(&format!("jobstore-{name}")))
            .await
            .unwrap();
        Sqlite {
            db,
            clock: Arc::new(ManualClock::new(1_000_000)),
        }
    }

    fn store(&self) -> Arc<dyn JobStore> {
        Arc::new(SqliteJobStore::new(self.db.clone()))
    }

    fn clock(&self) -> Arc<ManualClock> {
        self.clock.clone()
    }

    async fn clinic(&self, name: &str) -> i64 {
        admin::add_clinic(&self.accounts(), self.clock.as_ref(), name)
            .await
            .unwrap();
        admin::clinic(&self.accounts(), Some(name)).await.unwrap().0
    }

    async fn member(&self, name: &str, clinic: &str, role: ClinicRole) -> i64 {
        let roles = NewRoles {
            clinic: Some(clinic),
            role: Some(role),
            global: None,
        };
        admin::add_user(&self.accounts(), self.clock.as_ref(), name, roles, PASSWORD)
            .await
            .unwrap();
        let (id,): (i64,) = sqlx::query_as("SELECT id FROM users WHERE username = ?")
            .bind(name)
            .fetch_one(self.db.reader())
            .await
            .unwrap();
        id
    }

    async fn microscope_in(&self, name: &str, objective: &str, clinic: &str) -> Agent {
        let clock = self.clock.as_ref();
        let enrolment = admin::add_microscope(&self.accounts(), clock, name, Some(clinic))
            .await
            .unwrap();
        admin::enrol(
            &self.accounts(),
            clock,
            &EnrolRequest {
                code: enrolment.enrolment_code,
                agent_version: "test".into(),
                capabilities: Capabilities {
                    objective: objective.into(),
                },
            },
        )
        .await
        .unwrap();
        let (id, clinic_id): (i64, i64) =
            sqlx::query_as("SELECT id, clinic_id FROM microscopes WHERE name = ?")
                .bind(name)
                .fetch_one(self.db.reader())
                .await
                .unwrap();
        Agent {
            id,
            name: name.into(),
            objective: objective.into(),
            clinic_id,
        }
    }

    async fn coordinator(&self) -> i64 {
        let clock = self.clock.as_ref();
        admin::add_user(
            &self.accounts(),
            clock,
            "coord",
            NewRoles::clinic(ClinicRole::Coordinator),
            PASSWORD,
        )
        .await
        .unwrap();
        let (id,): (i64,) = sqlx::query_as("SELECT id FROM users WHERE username = 'coord'")
            .fetch_one(self.db.reader())
            .await
            .unwrap();
        id
    }
}

/// The URL of the PostgreSQL server the suite runs on (`scripts/postgres` starts a throw-away
/// one; `scripts/test` does so when `initdb` is installed).
const POSTGRES_URL: &str = "BLOODSCAN_TEST_POSTGRES_URL";

/// PostgreSQL, a fresh schema per case on the server [`POSTGRES_URL`] names.
struct Postgres {
    pool: sqlx::PgPool,
    clock: Arc<ManualClock>,
}

impl Fixture for Postgres {
    async fn open(name: &str) -> Self {
        let url = std::env::var(POSTGRES_URL).unwrap();
        let mut config = PgConfig::new(&url);
        config.schema = Some(format!("t_{name}_{}", uuid::Uuid::new_v4().simple()));
        let pool = open_postgres(&config).await.unwrap();
        Postgres {
            pool,
            clock: Arc::new(ManualClock::new(1_000_000)),
        }
    }

    fn store(&self) -> Arc<dyn JobStore> {
        Arc::new(PostgresJobStore::new(self.pool.clone()))
    }

    fn clock(&self) -> Arc<ManualClock> {
        self.clock.clone()
    }

    async fn clinic(&self, name: &str) -> i64 {
        let (id,): (i64,) =
            sqlx::query_as("INSERT INTO clinics (name, created_ms) VALUES ($1, $2) RETURNING id")
                .bind(name)
                .bind(self.clock.now_ms())
                .fetch_one(&self.pool)
                .await
                .unwrap();
        id
    }

    async fn member(&self, name: &str, clinic: &str, role: ClinicRole) -> i64 {
        let (id,): (i64,) = sqlx::query_as(
            "INSERT INTO users (username, password_hash, created_ms) VALUES ($1, 'not a hash', $2)
             RETURNING id",
        )
        .bind(name)
        .bind(self.clock.now_ms())
        .fetch_one(&self.pool)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO user_roles (user_id, clinic_id, role)
             VALUES ($1, (SELECT id FROM clinics WHERE name = $2), $3)",
        )
        .bind(id)
        .bind(clinic)
        .bind(role.as_str())
        .execute(&self.pool)
        .await
        .unwrap();
        id
    }

    async fn microscope_in(&self, name: &str, objective: &str, clinic: &str) -> Agent {
        // Registration and enrolment are not the job store's; their rows are.
        let (id, clinic_id): (i64, i64) = sqlx::query_as(
            "INSERT INTO microscopes (name, status, objective, agent_version, created_ms, clinic_id)
             VALUES ($1, 'active', $2, 'test', $3, (SELECT id FROM clinics WHERE name = $4))
             RETURNING id, clinic_id",
        )
        .bind(name)
        .bind(objective)
        .bind(self.clock.now_ms())
        .bind(clinic)
        .fetch_one(&self.pool)
        .await
        .unwrap();
        Agent {
            id,
            name: name.into(),
            objective: objective.into(),
            clinic_id,
        }
    }

    async fn coordinator(&self) -> i64 {
        let (id,): (i64,) = sqlx::query_as(
            "INSERT INTO users (username, password_hash, created_ms)
             VALUES ('coord', 'not a hash', $1) RETURNING id",
        )
        .bind(self.clock.now_ms())
        .fetch_one(&self.pool)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO user_roles (user_id, clinic_id, role) VALUES ($1, 1, 'coordinator')",
        )
        .bind(id)
        .execute(&self.pool)
        .await
        .unwrap();
        id
    }

    fn available() -> bool {
        if std::env::var_os(POSTGRES_URL).is_some() {
            return true;
        }
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs the PostgreSQL cases: set {POSTGRES_URL} (scripts/postgres starts a server)"
        );
        eprintln!("skipped: {POSTGRES_URL} is not set");
        false
    }
}

impl Sqlite {
    fn accounts(&self) -> SqliteAccountStore {
        SqliteAccountStore::new(self.db.clone())
    }
}

/// A coordinator of the clinic every existing server's data moved into.
fn coordinator_of_default(user_id: i64, username: &str) -> Access {
    Access {
        user_id,
        username: username.to_owned(),
        global: None,
        clinics: vec![Member {
            clinic_id: 1,
            clinic: "default".into(),
            role: ClinicRole::Coordinator,
        }],
    }
}

/// A queue over the fixture's store, with a small lease and reaper batch.
struct Case<F> {
    fixture: F,
    queue: Queue,
    /// The coordinator of the default clinic the cases submit as.
    who: Access,
}

const LEASE_MS: i64 = 10_000;

impl<F: Fixture> Case<F> {
    async fn new(name: &str) -> Self {
        Self::with(name, 3, 2).await
    }

    async fn with(name: &str, max_attempts: u32, reap_batch: u32) -> Self {
        let fixture = F::open(name).await;
        let store = fixture.store();
        Self::over(fixture, store, max_attempts, reap_batch).await
    }

    /// A case whose queue runs on `store`, one the fixture opened (a test that reads the
    /// store's own counters keeps it).
    async fn over(
        fixture: F,
        store: Arc<dyn JobStore>,
        max_attempts: u32,
        reap_batch: u32,
    ) -> Self {
        let clock: Arc<dyn WallClock> = fixture.clock();
        let queue = Queue::new(
            store,
            clock,
            QueueConfig {
                lease_ms: LEASE_MS,
                max_attempts,
                max_run_ms: 3_600_000,
                reap_batch,
            },
        );
        let user_id = fixture.coordinator().await;
        let who = coordinator_of_default(user_id, "coord");
        Case {
            fixture,
            queue,
            who,
        }
    }

    /// The coordinator acting under another name (the event log says who).
    fn person(&self, username: &str) -> Access {
        coordinator_of_default(self.who.user_id, username)
    }

    async fn submit(&self, spec: JobSpec) -> String {
        let (job, created) = self
            .queue
            .submit(
                &self.who,
                SubmitJob {
                    spec,
                    idempotency_key: None,
                    clinic: None,
                },
            )
            .await
            .unwrap();
        assert!(created);
        job.id
    }

    async fn claim(&self, agent: &Agent) -> Option<Lease> {
        self.queue.try_claim(agent).await.unwrap()
    }

    async fn store_site(&self, agent: &Agent, lease: &Lease, site: u32) -> Result<bool, JobError> {
        self.store_outcome(agent, lease, site, StackOutcome::Accepted)
            .await
    }

    async fn store_outcome(
        &self,
        agent: &Agent,
        lease: &Lease,
        site: u32,
        outcome: StackOutcome,
    ) -> Result<bool, JobError> {
        let images = self.record_images(agent, lease, site).await?;
        let mut stack = stack_upload(lease.attempt, site, &images);
        stack.diagnostics.outcome = outcome;
        if outcome == StackOutcome::Failed {
            stack.images.clear();
        }
        self.queue
            .store_stack(agent, &lease.job_id, &stack)
            .await
            .map(|r| r.duplicate)
    }

    /// Uploads site `site`'s images for the lease's attempt; their bytes.
    async fn record_images(
        &self,
        agent: &Agent,
        lease: &Lease,
        site: u32,
    ) -> Result<Vec<Vec<u8>>, JobError> {
        let images = site_images(&lease.job_id, site);
        for bytes in &images {
            let size_bytes = bytes.len() as u64;
            self.queue
                .record_blob(
                    agent,
                    &lease.job_id,
                    lease.attempt,
                    &sha256_hex(bytes),
                    size_bytes,
                )
                .await?;
        }
        Ok(images)
    }

    async fn complete(&self, agent: &Agent, lease: &Lease, outcome: AttemptOutcome) -> JobState {
        let done = Complete {
            attempt: lease.attempt,
            outcome,
            reason: Some("test".into()),
        };
        self.queue
            .complete(agent, &lease.job_id, &done)
            .await
            .unwrap()
            .state
    }

    async fn state(&self, job: &str) -> JobState {
        self.queue.job(&self.who, job).await.unwrap().state
    }

    fn advance(&self, ms: i64) {
        self.fixture.clock().advance_ms(ms);
    }
}

/// `sites` sites in a row, three images a stack, for any 100× oil microscope.
fn spec(sites: u32) -> JobSpec {
    common::spec(sites, 1)
}

/// The message a refused read gets: the same 404 an unknown id gets.
fn not_found(e: JobError) -> String {
    match e {
        JobError::NotFound(m) => m,
        other => panic!("expected a 404, got {other:?}"),
    }
}

/// Clinics: each person reads only their clinics' scans (another's is the same 404 as an unknown
/// id, its images absent), targets only their clinic's microscopes, a microscope takes only its
/// clinic's queued scans, and one moved mid-scan finishes the scan under the scan's own clinic.
async fn clinics_scope_reads_claims_and_a_microscope_moved_mid_scan<F: Fixture>() {
    let case = Case::<F>::new("clinics").await;
    let north_id = case.fixture.clinic("north").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let n = case.fixture.microscope_in("n", "100x-oil", "north").await;
    assert_eq!(n.clinic_id, north_id);
    let north_user = case
        .fixture
        .member("nora", "north", ClinicRole::Coordinator)
        .await;
    let north = Access {
        user_id: north_user,
        username: "nora".into(),
        global: None,
        clinics: vec![Member {
            clinic_id: north_id,
            clinic: "north".into(),
            role: ClinicRole::Coordinator,
        }],
    };
    let admin = Access::admin(0, "ada");
    let submit = |who: &Access, spec: JobSpec, clinic: Option<&str>| {
        let request = SubmitJob {
            spec,
            idempotency_key: None,
            clinic: clinic.map(str::to_owned),
        };
        let (queue, who) = (case.queue.clone(), who.clone());
        async move { queue.submit(&who, request).await }
    };
    let ours = case.submit(spec(1)).await;
    let (theirs, _) = submit(&north, spec(1), None).await.unwrap();
    assert_eq!(theirs.clinic, "north");
    // Another clinic's microscope reads as no microscope; another clinic is not one's to choose.
    let named = JobSpec {
        target: Target::Microscope("a".into()),
        ..spec(1)
    };
    match submit(&north, named, None).await.unwrap_err() {
        JobError::Invalid(i) => assert_eq!(i.field, "spec.target.microscope"),
        other => panic!("{other:?}"),
    }
    match submit(&north, spec(1), Some("default")).await.unwrap_err() {
        JobError::Invalid(i) => assert_eq!(i.field, "clinic"),
        other => panic!("{other:?}"),
    }
    // Reads: one's own clinic's, all for an admin; another's is the 404 of an unknown id.
    let ids = |jobs: Vec<bloodscan_protocol::api::JobView>| {
        jobs.into_iter().map(|j| j.id).collect::<Vec<_>>()
    };
    let all = JobFilter::default();
    assert_eq!(
        ids(case.queue.jobs(&north, all, 10).await.unwrap()),
        std::slice::from_ref(&theirs.id)
    );
    assert_eq!(
        ids(case.queue.jobs(&case.who, all, 10).await.unwrap()),
        std::slice::from_ref(&ours)
    );
    assert_eq!(case.queue.jobs(&admin, all, 10).await.unwrap().len(), 2);
    let only_north = JobFilter {
        clinic: Some("north"),
        ..JobFilter::default()
    };
    assert_eq!(
        case.queue.jobs(&admin, only_north, 10).await.unwrap().len(),
        1
    );
    assert!(
        case.queue
            .jobs(&case.who, only_north, 10)
            .await
            .unwrap()
            .is_empty()
    );
    let unknown = "00000000-0000-0000-0000-000000000000";
    let same = |m: String| m.replace(&ours, unknown);
    let refused = not_found(case.queue.job(&north, &ours).await.unwrap_err());
    assert_eq!(
        same(refused),
        not_found(case.queue.job(&north, unknown).await.unwrap_err())
    );
    not_found(case.queue.events(&north, &ours).await.unwrap_err());
    not_found(case.queue.stacks(&north, &ours).await.unwrap_err());
    not_found(case.queue.review(&north, &ours).await.unwrap_err());
    not_found(
        case.queue
            .site_records(&north, &ours, None)
            .await
            .unwrap_err(),
    );
    not_found(case.queue.cancel(&north, &ours, None).await.unwrap_err());
    // Claims: each microscope its own clinic's queued scan.
    let lease_n = case.claim(&n).await.unwrap();
    assert_eq!(lease_n.job_id, theirs.id);
    let lease_a = case.claim(&a).await.unwrap();
    assert_eq!(lease_a.job_id, ours);
    case.store_site(&a, &lease_a, 0).await.unwrap();
    let image = case.queue.stacks(&case.who, &ours).await.unwrap()[0].images[0].clone();
    assert!(case.queue.has_blob(&case.who, &image).await.unwrap());
    assert!(!case.queue.has_blob(&north, &image).await.unwrap());
    assert!(case.queue.has_blob(&admin, &image).await.unwrap());
    // Figures follow the scans' clinics: north's include none of ours.
    let north_stacks = case
        .queue
        .recent_stacks(north.jobs(), 10, None)
        .await
        .unwrap();
    assert!(
        north_stacks.iter().all(|s| s.clinic == "north"),
        "{north_stacks:?}"
    );
    assert_eq!(
        case.queue
            .recent_stacks(case.who.jobs(), 10, None)
            .await
            .unwrap()
            .len(),
        1
    );
    // Moved mid-scan: the scan stays the default clinic's, says so, and finishes.
    let moved = case.queue.move_microscope("a", north_id).await.unwrap();
    assert_eq!(
        (moved.from.as_str(), moved.to.as_str()),
        ("default", "north")
    );
    assert_eq!(moved.running_job.as_deref(), Some(ours.as_str()));
    let events = case.queue.events(&case.who, &ours).await.unwrap();
    let logged = events
        .iter()
        .find(|e| e.kind == "microscope_moved")
        .expect("the move is in the scan's log");
    assert!(
        logged.detail.contains("finishes under default"),
        "{}",
        logged.detail
    );
    not_found(case.queue.job(&north, &ours).await.unwrap_err());
    assert_eq!(
        case.complete(&a, &lease_a, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    assert_eq!(
        case.queue.job(&case.who, &ours).await.unwrap().clinic,
        "default"
    );
    // From now on it takes north's scans, not the default clinic's.
    let left_behind = case.submit(spec(1)).await;
    let (for_north, _) = submit(&north, spec(1), None).await.unwrap();
    assert_eq!(case.claim(&a).await.unwrap().job_id, for_north.id);
    let waiting = case.queue.job(&case.who, &left_behind).await.unwrap();
    assert_eq!(waiting.state, JobState::Queued);
    assert!(
        waiting.unschedulable.is_some(),
        "no microscope of default is left"
    );
    let depth = case.queue.depth().await.unwrap();
    assert!(
        depth.contains(&("north".to_owned(), JobState::Running, 2)),
        "{depth:?}"
    );
    assert!(
        depth.contains(&("default".to_owned(), JobState::Queued, 1)),
        "{depth:?}"
    );
}

fn conflict(e: &JobError) -> Option<Conflict> {
    match e {
        JobError::Conflict { kind, .. } => Some(*kind),
        _ => None,
    }
}

async fn concurrent_claimers_each_get_a_different_job<F: Fixture + Send + Sync + 'static>() {
    let case = Arc::new(Case::<F>::new("claimers").await);
    for _ in 0..8 {
        case.submit(spec(1)).await;
    }
    let mut agents = Vec::new();
    for i in 0..12 {
        agents.push(case.fixture.microscope(&format!("m{i}"), "100x-oil").await);
    }
    let mut tasks = Vec::new();
    for agent in agents {
        let case = case.clone();
        tasks.push(tokio::spawn(async move { case.claim(&agent).await }));
    }
    let mut jobs = Vec::new();
    for task in tasks {
        if let Some(lease) = task.await.unwrap() {
            jobs.push(lease.job_id);
        }
    }
    assert_eq!(jobs.len(), 8, "every job claimed, by one microscope each");
    jobs.sort();
    jobs.dedup();
    assert_eq!(jobs.len(), 8, "no job claimed twice");
}

async fn one_microscope_claiming_at_once_holds_one_job<F: Fixture + Send + Sync + 'static>() {
    // An agent's claim retried while the first is in flight (a timeout, two replicas): every
    // answer is the one job it holds, never a second.
    let case = Arc::new(Case::<F>::new("same-claimer").await);
    for _ in 0..6 {
        case.submit(spec(1)).await;
    }
    let a = Arc::new(case.fixture.microscope("a", "100x-oil").await);
    let mut tasks = Vec::new();
    for _ in 0..8 {
        let (case, a) = (case.clone(), a.clone());
        tasks.push(tokio::spawn(async move { case.claim(&a).await }));
    }
    let mut jobs = Vec::new();
    for task in tasks {
        if let Some(lease) = task.await.unwrap() {
            jobs.push(lease.job_id);
        }
    }
    assert!(!jobs.is_empty(), "no claim succeeded");
    jobs.sort();
    jobs.dedup();
    assert_eq!(jobs.len(), 1, "one microscope got several jobs: {jobs:?}");
    let running = case
        .queue
        .jobs(
            &case.who,
            JobFilter {
                state: Some(JobState::Running),
                ..Default::default()
            },
            100,
        )
        .await
        .unwrap();
    assert_eq!(running.len(), 1, "{} jobs running", running.len());
}

async fn claims_take_priority_then_age_and_respect_targets<F: Fixture>() {
    let case = Case::<F>::new("order").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let b = case.fixture.microscope("b", "40x").await;
    let old = case.submit(spec(1)).await;
    case.advance(10);
    let urgent = case
        .submit(JobSpec {
            priority: 5,
            ..spec(1)
        })
        .await;
    case.advance(10);
    let for_b = case
        .submit(JobSpec {
            target: Target::Microscope("b".into()),
            ..spec(1)
        })
        .await;
    assert_eq!(case.claim(&a).await.unwrap().job_id, urgent);
    // A microscope holds one job at a time: the same claim resumes it.
    let again = case.claim(&a).await.unwrap();
    assert_eq!((again.job_id.as_str(), again.attempt), (urgent.as_str(), 2));
    assert_eq!(case.claim(&b).await.unwrap().job_id, for_b);
    case.store_site(&a, &again, 0).await.unwrap();
    assert_eq!(
        case.complete(&a, &again, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    assert_eq!(case.claim(&a).await.unwrap().job_id, old);
    // A submission naming a microscope the clinic does not have is refused, naming the field.
    let unknown = case
        .queue
        .submit(
            &case.who,
            SubmitJob {
                spec: JobSpec {
                    target: Target::Microscope("nobody".into()),
                    ..spec(1)
                },
                idempotency_key: None,
                clinic: None,
            },
        )
        .await
        .unwrap_err();
    match unknown {
        JobError::Invalid(i) => assert_eq!(i.field, "spec.target.microscope", "{}", i.message),
        other => panic!("{other:?}"),
    }
    // One registered but not active waits, saying why.
    case.fixture.microscope("c", "100x-oil").await;
    case.queue.revoke("c").await.unwrap();
    let waiting = case
        .submit(JobSpec {
            target: Target::Microscope("c".into()),
            ..spec(1)
        })
        .await;
    assert_eq!(
        case.queue
            .job(&case.who, &waiting)
            .await
            .unwrap()
            .unschedulable
            .as_deref(),
        Some("microscope `c` is not enrolled and active in clinic default")
    );
}

async fn every_write_is_fenced_to_the_current_attempt<F: Fixture>() {
    let case = Case::<F>::new("fencing").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let other = case.fixture.microscope("other", "100x-oil").await;
    let job = case.submit(spec(2)).await;
    let first = case.claim(&a).await.unwrap();
    let second = case.claim(&a).await.unwrap();
    assert_eq!(second.attempt, first.attempt + 1);
    let beat = |attempt| Heartbeat {
        attempt,
        progress: Progress::default(),
    };
    // The superseded attempt can neither renew, store nor complete.
    let stale = case.queue.heartbeat(&a, &job, &beat(first.attempt)).await;
    assert_eq!(conflict(&stale.unwrap_err()), Some(Conflict::StaleAttempt));
    let stored = case.store_site(&a, &first, 0).await.unwrap_err();
    assert_eq!(conflict(&stored), Some(Conflict::StaleAttempt));
    let done = Complete {
        attempt: first.attempt,
        outcome: AttemptOutcome::Failed,
        reason: None,
    };
    let completed = case.queue.complete(&a, &job, &done).await.unwrap_err();
    assert_eq!(conflict(&completed), Some(Conflict::StaleAttempt));
    // Another microscope's writes are forbidden; an unknown job is not found.
    let theirs = case
        .queue
        .heartbeat(&other, &job, &beat(second.attempt))
        .await;
    assert!(matches!(theirs, Err(JobError::Forbidden(_))), "{theirs:?}");
    let none = case.queue.heartbeat(&a, "no-such-job", &beat(1)).await;
    assert!(matches!(none, Err(JobError::NotFound(_))), "{none:?}");
    // The current attempt may; success needs every site.
    let reply = case
        .queue
        .heartbeat(&a, &job, &beat(second.attempt))
        .await
        .unwrap();
    assert!(!reply.cancel);
    assert!(!case.store_site(&a, &second, 0).await.unwrap());
    let early = Complete {
        attempt: second.attempt,
        outcome: AttemptOutcome::Succeeded,
        reason: None,
    };
    let early = case.queue.complete(&a, &job, &early).await.unwrap_err();
    assert_eq!(conflict(&early), Some(Conflict::SitesMissing));
    assert!(!case.store_site(&a, &second, 1).await.unwrap());
    assert_eq!(
        case.complete(&a, &second, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    // After the job ended, nothing more is accepted.
    let late = case.store_site(&a, &second, 1).await.unwrap_err();
    assert_eq!(conflict(&late), Some(Conflict::StaleAttempt));
}

async fn stacks_are_stored_once<F: Fixture>() {
    let case = Case::<F>::new("stacks").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(spec(2)).await;
    let lease = case.claim(&a).await.unwrap();
    assert!(!case.store_site(&a, &lease, 0).await.unwrap(), "new");
    assert!(
        case.store_site(&a, &lease, 0).await.unwrap(),
        "a retry is a duplicate"
    );
    // Other content for a stored site is a conflict.
    let images = site_images(&job, 0);
    let mut changed = stack_upload(lease.attempt, 0, &images);
    changed.x_steps += 1;
    let e = case
        .queue
        .store_stack(&a, &job, &changed)
        .await
        .unwrap_err();
    assert_eq!(conflict(&e), Some(Conflict::StackConflict));
    // A site outside the grid, or an image whose blob was never stored, names its field.
    let outside = case
        .queue
        .store_stack(&a, &job, &stack_upload(lease.attempt, 7, &images))
        .await
        .unwrap_err();
    assert!(
        matches!(&outside, JobError::Invalid(i) if i.field == "site_index"),
        "{outside:?}"
    );
    let never_stored = [b"never stored".to_vec()];
    let e = case
        .queue
        .store_stack(&a, &job, &stack_upload(lease.attempt, 1, &never_stored))
        .await
        .unwrap_err();
    assert!(
        matches!(&e, JobError::Invalid(i) if i.field == "images[0]"),
        "{e:?}"
    );
    let stacks = case.queue.stacks(&case.who, &job).await.unwrap();
    assert_eq!(stacks.len(), 1);
    let names: Vec<String> = images.iter().map(|b| sha256_hex(b)).collect();
    assert_eq!(stacks[0].images, names);
    let records = case
        .queue
        .site_records(&case.who, &job, Some(0))
        .await
        .unwrap();
    assert_eq!(records[0].focused_image().map(|i| i.z_steps), Some(110));
    assert!(case.queue.diagnostics(&case.who, &job, 1).await.is_err());
}

async fn concurrent_uploads_store_each_site_once<F: Fixture + Send + Sync + 'static>() {
    let case = Arc::new(Case::<F>::new("racing-uploads").await);
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(spec(4)).await;
    let lease = Arc::new(case.claim(&a).await.unwrap());
    // Every site three times at once: the retries of a flaky link, on any replica.
    let mut tasks = Vec::new();
    for site in [0, 1, 2, 3].repeat(3) {
        let (case, a, lease) = (case.clone(), a.clone(), lease.clone());
        tasks.push(tokio::spawn(async move {
            (site, case.store_site(&a, &lease, site).await.unwrap())
        }));
    }
    let mut new_per_site = [0; 4];
    for task in tasks {
        let (site, duplicate) = task.await.unwrap();
        if !duplicate {
            new_per_site[site as usize] += 1;
        }
    }
    assert_eq!(
        new_per_site, [1; 4],
        "each site stored once, the rest duplicates"
    );
    assert_eq!(case.queue.stacks(&case.who, &job).await.unwrap().len(), 4);
    assert_eq!(
        case.complete(&a, &lease, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
}

async fn blobs_belong_to_the_job_that_uploaded_them<F: Fixture>() {
    let case = Case::<F>::new("blob-owners").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let b = case.fixture.microscope("b", "100x-oil").await;
    let job_a = case.submit(spec(1)).await;
    let job_b = case.submit(spec(1)).await;
    let lease_a = case.claim(&a).await.unwrap();
    let lease_b = case.claim(&b).await.unwrap();
    assert_eq!(
        (lease_a.job_id.as_str(), lease_b.job_id.as_str()),
        (job_a.as_str(), job_b.as_str())
    );
    let image = b"a's image".to_vec();
    let sha256 = sha256_hex(&image);
    let size_bytes = image.len() as u64;
    let first = case
        .queue
        .record_blob(&a, &job_a, lease_a.attempt, &sha256, size_bytes)
        .await
        .unwrap();
    assert!(first.new_blob && first.new_for_job, "{first:?}");
    let again = case
        .queue
        .record_blob(&a, &job_a, lease_a.attempt, &sha256, size_bytes)
        .await
        .unwrap();
    assert!(!again.new_blob && !again.new_for_job, "a retry: {again:?}");
    // B's job does not hold A's image: it may not name it in a stack, nor learn it exists.
    assert_eq!(
        case.queue.held_blob_size(&job_a, &sha256).await.unwrap(),
        Some(size_bytes)
    );
    assert_eq!(
        case.queue.held_blob_size(&job_b, &sha256).await.unwrap(),
        None
    );
    let borrowed = stack_upload(lease_b.attempt, 0, std::slice::from_ref(&image));
    let e = case
        .queue
        .store_stack(&b, &job_b, &borrowed)
        .await
        .unwrap_err();
    assert!(
        matches!(&e, JobError::Invalid(i) if i.field == "images[0]"),
        "{e:?}"
    );
    // Once B has sent the bytes itself, they are its job's too (stored once).
    let own = case
        .queue
        .record_blob(&b, &job_b, lease_b.attempt, &sha256, size_bytes)
        .await
        .unwrap();
    assert!(!own.new_blob && own.new_for_job, "{own:?}");
    assert!(
        !case
            .queue
            .store_stack(&b, &job_b, &borrowed)
            .await
            .unwrap()
            .duplicate
    );
    // The fence holds at the commit: a blob for another microscope's job, or from an attempt
    // superseded while its body streamed in, is refused.
    let theirs = case
        .queue
        .record_blob(&b, &job_a, lease_a.attempt, &sha256, size_bytes)
        .await;
    assert!(matches!(theirs, Err(JobError::Forbidden(_))), "{theirs:?}");
    let newer = case.claim(&a).await.unwrap();
    assert_eq!(newer.attempt, lease_a.attempt + 1);
    let stale = case
        .queue
        .record_blob(&a, &job_a, lease_a.attempt, &sha256_hex(b"late"), 4)
        .await
        .unwrap_err();
    assert_eq!(conflict(&stale), Some(Conflict::StaleAttempt));
    assert_eq!(
        case.queue
            .held_blob_size(&job_a, &sha256_hex(b"late"))
            .await
            .unwrap(),
        None
    );
}

async fn an_expired_lease_requeues_until_the_retry_limit<F: Fixture>() {
    let case = Case::<F>::with("expiry", 2, 10).await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let b = case.fixture.microscope("b", "100x-oil").await;
    let job = case.submit(spec(2)).await;
    let first = case.claim(&a).await.unwrap();
    case.store_site(&a, &first, 0).await.unwrap();
    case.advance(LEASE_MS + 1);
    let reaped = case.queue.reap().await.unwrap();
    assert_eq!((reaped.requeued, reaped.failed), (1, 0));
    assert_eq!(case.state(&job).await, JobState::Queued);
    // Another microscope resumes it, the stored site kept.
    let second = case.claim(&b).await.unwrap();
    assert_eq!(second.completed_sites, vec![0]);
    case.advance(LEASE_MS + 1);
    let reaped = case.queue.reap().await.unwrap();
    assert_eq!((reaped.requeued, reaped.failed), (0, 1));
    let view = case.queue.job(&case.who, &job).await.unwrap();
    assert_eq!(view.state, JobState::Failed);
    assert!(view.reason.unwrap_or_default().contains("retry limit 2"));
    let kinds: Vec<String> = case
        .queue
        .events(&case.who, &job)
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.kind)
        .collect();
    assert_eq!(
        kinds,
        ["queued", "claimed", "lease_expired", "claimed", "failed"]
    );
}

async fn a_failed_attempt_requeues_and_the_last_fails_the_job<F: Fixture>() {
    let case = Case::<F>::with("failure", 2, 10).await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(spec(1)).await;
    let first = case.claim(&a).await.unwrap();
    assert_eq!(
        case.complete(&a, &first, AttemptOutcome::Failed).await,
        JobState::Queued
    );
    let second = case.claim(&a).await.unwrap();
    assert_eq!(second.attempt, 2);
    assert_eq!(
        case.complete(&a, &second, AttemptOutcome::Failed).await,
        JobState::Failed
    );
    let reason = case
        .queue
        .job(&case.who, &job)
        .await
        .unwrap()
        .reason
        .unwrap_or_default();
    assert_eq!(reason, "attempt 2 failed: test; retry limit 2 reached");
}

async fn a_failed_site_is_redone_by_the_next_attempt<F: Fixture>() {
    let case = Case::<F>::new("redo").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(spec(2)).await;
    let first = case.claim(&a).await.unwrap();
    case.store_outcome(&a, &first, 0, StackOutcome::Failed)
        .await
        .unwrap();
    case.store_site(&a, &first, 1).await.unwrap();
    assert_eq!(
        case.queue.job(&case.who, &job).await.unwrap().sites_failed,
        1
    );
    assert_eq!(
        case.complete(&a, &first, AttemptOutcome::Failed).await,
        JobState::Queued
    );
    // The failed site is not done: the next attempt is given only the good one, and its stack
    // replaces the failure.
    let second = case.claim(&a).await.unwrap();
    assert_eq!(second.completed_sites, vec![1]);
    assert!(!case.store_site(&a, &second, 0).await.unwrap());
    let records = case
        .queue
        .site_records(&case.who, &job, Some(0))
        .await
        .unwrap();
    assert_eq!(records[0].attempt, second.attempt);
    assert_eq!(records[0].images.len(), 3);
    assert_eq!(
        case.complete(&a, &second, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    let view = case.queue.job(&case.who, &job).await.unwrap();
    assert_eq!((view.sites_done, view.sites_failed), (2, 0));
    // Within one attempt a stored failure stays as it is: the same attempt cannot rewrite it.
    let other = case.submit(spec(1)).await;
    let lease = case.claim(&a).await.unwrap();
    assert_eq!(lease.job_id, other);
    case.store_outcome(&a, &lease, 0, StackOutcome::Failed)
        .await
        .unwrap();
    let e = case.store_site(&a, &lease, 0).await.unwrap_err();
    assert_eq!(conflict(&e), Some(Conflict::StackConflict));
}

async fn a_completion_racing_the_last_upload_agrees_with_it<F: Fixture + Send + Sync + 'static>() {
    // The agent's redo of a failed site and its completion at once (a retry on another
    // replica): whichever goes first, the job ends by what is stored. Stored, the redo makes
    // the job succeed; refused, the job fails for want of a usable site.
    let case = Arc::new(Case::<F>::new("racing-completion").await);
    let a = Arc::new(case.fixture.microscope("a", "100x-oil").await);
    let mut orders = [0; 2];
    for _ in 0..12 {
        let job = case.submit(spec(1)).await;
        let first = case.claim(&a).await.unwrap();
        case.store_outcome(&a, &first, 0, StackOutcome::Failed)
            .await
            .unwrap();
        assert_eq!(
            case.complete(&a, &first, AttemptOutcome::Failed).await,
            JobState::Queued
        );
        let second = Arc::new(case.claim(&a).await.unwrap());
        // The images are in; the stack and the completion race.
        let images = case.record_images(&a, &second, 0).await.unwrap();
        let stack = stack_upload(second.attempt, 0, &images);
        let upload = {
            let (case, a, job) = (case.clone(), a.clone(), job.clone());
            tokio::spawn(async move {
                let receipt = case.queue.store_stack(&a, &job, &stack).await;
                receipt.map(|r| r.duplicate)
            })
        };
        let completion = {
            let (case, a, second) = (case.clone(), a.clone(), second.clone());
            tokio::spawn(async move { case.complete(&a, &second, AttemptOutcome::Succeeded).await })
        };
        let stored = upload.await.unwrap();
        let state = completion.await.unwrap();
        assert_eq!(case.state(&job).await, state);
        let records = case
            .queue
            .site_records(&case.who, &job, Some(0))
            .await
            .unwrap();
        match stored {
            Ok(duplicate) => {
                assert!(!duplicate);
                assert_eq!(state, JobState::Succeeded, "a stored redo was not counted");
                assert_eq!(records[0].attempt, second.attempt);
                orders[0] += 1;
            }
            Err(e) => {
                assert_eq!(state, JobState::Failed, "a refused redo: {e}");
                assert_eq!(conflict(&e), Some(Conflict::StaleAttempt), "{e}");
                assert_eq!(records[0].attempt, first.attempt);
                orders[1] += 1;
            }
        }
    }
    eprintln!("redo first: {}, completion first: {}", orders[0], orders[1]);
}

async fn a_job_ends_by_what_its_sites_found<F: Fixture>() {
    let case = Case::<F>::new("outcomes").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    // Every site failed: the job has failed, though the attempt did its work.
    let job = case.submit(spec(2)).await;
    let lease = case.claim(&a).await.unwrap();
    for site in 0..2 {
        case.store_outcome(&a, &lease, site, StackOutcome::Failed)
            .await
            .unwrap();
    }
    assert_eq!(
        case.complete(&a, &lease, AttemptOutcome::Succeeded).await,
        JobState::Failed
    );
    let view = case.queue.job(&case.who, &job).await.unwrap();
    assert_eq!(view.reason.as_deref(), Some("no usable site: all 2 failed"));
    // Some sites failed or flagged: succeeded, with the counts shown.
    let job = case.submit(spec(3)).await;
    let lease = case.claim(&a).await.unwrap();
    case.store_outcome(&a, &lease, 0, StackOutcome::Failed)
        .await
        .unwrap();
    case.store_outcome(&a, &lease, 1, StackOutcome::Unverified)
        .await
        .unwrap();
    case.store_site(&a, &lease, 2).await.unwrap();
    assert_eq!(
        case.complete(&a, &lease, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    let view = case.queue.job(&case.who, &job).await.unwrap();
    assert_eq!(
        (view.sites_done, view.sites_failed, view.sites_flagged),
        (3, 1, 1)
    );
}

async fn restarts_of_the_holder_are_no_failed_attempts<F: Fixture>() {
    let case = Case::<F>::with("restarts", 2, 10).await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(spec(1)).await;
    let mut lease = case.claim(&a).await.unwrap();
    for _ in 0..5 {
        lease = case.claim(&a).await.unwrap();
    }
    assert_eq!(lease.attempt, 6);
    case.advance(LEASE_MS + 1);
    case.queue.reap().await.unwrap();
    assert_eq!(
        case.state(&job).await,
        JobState::Queued,
        "one failure of two"
    );
    case.claim(&a).await.unwrap();
    case.advance(LEASE_MS + 1);
    case.queue.reap().await.unwrap();
    assert_eq!(
        case.state(&job).await,
        JobState::Failed,
        "the second failure"
    );
}

async fn a_job_no_microscope_can_take_says_so<F: Fixture>() {
    let case = Case::<F>::new("unschedulable").await;
    case.fixture.microscope("a", "100x-oil").await;
    let job = case
        .submit(JobSpec {
            target: Target::Objective("40x".into()),
            ..spec(1)
        })
        .await;
    let view = case.queue.job(&case.who, &job).await.unwrap();
    assert_eq!(
        view.unschedulable.as_deref(),
        Some("no enrolled microscope of clinic default has the objective `40x`")
    );
    let fine = case.submit(spec(1)).await;
    assert_eq!(
        case.queue
            .job(&case.who, &fine)
            .await
            .unwrap()
            .unschedulable,
        None
    );
    case.fixture.microscope("b", "40x").await;
    assert_eq!(
        case.queue.job(&case.who, &job).await.unwrap().unschedulable,
        None
    );
}

async fn cancellation_stops_the_holder_and_is_final<F: Fixture>() {
    let case = Case::<F>::new("cancel").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(spec(2)).await;
    let lease = case.claim(&a).await.unwrap();
    let view = case
        .queue
        .cancel(&case.who, &job, Some("wrong slide"))
        .await
        .unwrap();
    assert_eq!(view.state, JobState::Cancelled);
    assert!(view.reason.unwrap_or_default().contains("wrong slide"));
    // The holder hears "stop" from its heartbeat, and may store nothing more.
    let beat = Heartbeat {
        attempt: lease.attempt,
        progress: Progress::default(),
    };
    assert!(case.queue.heartbeat(&a, &job, &beat).await.unwrap().cancel);
    let e = case.store_site(&a, &lease, 0).await.unwrap_err();
    assert_eq!(conflict(&e), Some(Conflict::JobFinished));
    let again = case.queue.cancel(&case.who, &job, None).await.unwrap_err();
    assert_eq!(conflict(&again), Some(Conflict::JobFinished));
    assert!(case.claim(&a).await.is_none());
}

async fn revocation_requeues_under_the_retry_rule<F: Fixture>() {
    let case = Case::<F>::with("revoke", 2, 10).await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let b = case.fixture.microscope("b", "100x-oil").await;
    let job = case.submit(spec(1)).await;
    case.claim(&a).await.unwrap();
    let revoked = case.queue.revoke("a").await.unwrap();
    assert_eq!((revoked.requeued.len(), revoked.failed), (1, 0));
    assert_eq!(case.state(&job).await, JobState::Queued);
    case.claim(&b).await.unwrap();
    // b's attempt is the second of two: revoking b fails the job rather than retry forever.
    let revoked = case.queue.revoke("b").await.unwrap();
    assert_eq!((revoked.requeued.len(), revoked.failed), (0, 1));
    assert_eq!(case.state(&job).await, JobState::Failed);
    assert!(matches!(
        case.queue.revoke("nobody").await,
        Err(JobError::NotFound(_))
    ));
}

async fn the_reaper_works_in_bounded_batches_and_reports_them<F: Fixture>() {
    let case = Case::<F>::with("reaper", 5, 2).await;
    let mut jobs = Vec::new();
    for i in 0..5 {
        let agent = case.fixture.microscope(&format!("m{i}"), "100x-oil").await;
        jobs.push(case.submit(spec(1)).await);
        case.claim(&agent).await.unwrap();
    }
    case.advance(LEASE_MS + 1);
    let reaped = case.queue.reap().await.unwrap();
    assert_eq!(reaped.requeued, 5);
    // Five expired leases at two a batch: three transactions (the last not full).
    assert_eq!(reaped.batches, 3);
    for job in &jobs {
        assert_eq!(case.state(job).await, JobState::Queued);
    }
    let idle = case.queue.reap().await.unwrap();
    assert!(idle.is_empty());
    assert_eq!(idle.batches, 1);
    let depth = case.queue.depth().await.unwrap();
    assert!(
        depth.contains(&("default".to_owned(), JobState::Queued, 5)),
        "{depth:?}"
    );
}

async fn a_long_poll_is_woken_by_a_submission<F: Fixture + Send + Sync + 'static>() {
    let case = Arc::new(Case::<F>::new("wake").await);
    let a = case.fixture.microscope("a", "100x-oil").await;
    let waiting = {
        let case = case.clone();
        tokio::spawn(async move { case.queue.claim(&a, Duration::from_secs(20)).await })
    };
    while case.queue.waiting() == 0 {
        // A claim that failed never waits: its error, rather than a hang.
        if waiting.is_finished() {
            panic!("the claim ended before waiting: {:?}", waiting.await);
        }
        tokio::task::yield_now().await;
    }
    let job = case.submit(spec(1)).await;
    let lease = tokio::time::timeout(Duration::from_secs(10), waiting)
        .await
        .expect("woken before its deadline")
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(lease.job_id, job);
}

async fn recent_stacks_credit_the_microscope_that_stored_them<F: Fixture>() {
    let case = Case::<F>::new("recent").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let b = case.fixture.microscope("b", "100x-oil").await;
    let first = case.submit(spec(2)).await;
    case.advance(10);
    let second = case.submit(spec(2)).await;
    let lease_a = case.claim(&a).await.unwrap();
    case.advance(1_000);
    let lease_b = case.claim(&b).await.unwrap();
    assert_eq!(
        (lease_a.job_id.as_str(), lease_b.job_id.as_str()),
        (first.as_str(), second.as_str())
    );
    for site in 0..2 {
        case.store_site(&a, &lease_a, site).await.unwrap();
        case.store_site(&b, &lease_b, site).await.unwrap();
    }
    let all = case
        .queue
        .recent_stacks(Scope::ALL, 10, None)
        .await
        .unwrap();
    let seen: Vec<(&str, &str)> = all
        .iter()
        .map(|r| (r.microscope.as_str(), r.job_id.as_str()))
        .collect();
    assert_eq!(
        seen,
        vec![
            ("a", first.as_str()),
            ("a", first.as_str()),
            ("b", second.as_str()),
            ("b", second.as_str())
        ]
    );
    // The newest started scan only.
    let newest = case.queue.recent_stacks(Scope::ALL, 1, None).await.unwrap();
    assert!(newest.iter().all(|r| r.job_id == second) && newest.len() == 2);
    // One microscope's: its own scans, even when others started later.
    let of_a = case
        .queue
        .recent_stacks(Scope::ALL, 1, Some("a"))
        .await
        .unwrap();
    assert!(
        of_a.iter()
            .all(|r| r.microscope == "a" && r.job_id == first),
        "{of_a:?}"
    );
    assert_eq!(of_a.len(), 2);
    assert!(
        case.queue
            .recent_stacks(Scope::ALL, 10, Some("nobody"))
            .await
            .unwrap()
            .is_empty()
    );
}

/// Instantiates every case of the suite for one fixture.
/// PostgreSQL's hot paths are each one guarded statement: a healthy cycle never falls back to
/// the locking path (which would pass every case above, only slower), and a retry does.
#[tokio::test]
async fn postgres_serves_a_healthy_cycle_without_the_locking_path() {
    if !<Postgres as Fixture>::available() {
        return;
    }
    let fixture = Postgres::open("hot-paths").await;
    let store = PostgresJobStore::new(fixture.pool.clone());
    let case = Case::over(fixture, Arc::new(store.clone()), 3, 2).await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(spec(2)).await;
    let lease = case.claim(&a).await.unwrap();
    let beat = Heartbeat {
        attempt: lease.attempt,
        progress: Progress {
            sites_done: 0,
            message: "scanning".into(),
        },
    };
    assert!(!case.queue.heartbeat(&a, &job, &beat).await.unwrap().cancel);
    for site in 0..2 {
        assert!(!case.store_site(&a, &lease, site).await.unwrap());
    }
    assert_eq!(store.locking_paths(), 0, "a claim, a heartbeat or a stack");
    // A retried stack is judged by the rule, under the lock.
    assert!(case.store_site(&a, &lease, 1).await.unwrap());
    assert_eq!(store.locking_paths(), 1);
    assert_eq!(
        case.complete(&a, &lease, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    assert_eq!(store.locking_paths(), 1, "the success");
}

/// The review loop on the store: the status rules, marks on stored fields only, the rescan of
/// exactly the marked fields linked both ways, scanned as a site list, each field's newest
/// version, and the marks against the machine's verdicts.
async fn a_review_marks_fields_and_their_rescan_replaces_them<F: Fixture>() {
    use bloodscan_protocol::review::{
        FieldMark, MarkField, RequestRescan, ReviewStatus, SetReview,
    };
    use bloodscan_server::jobs::review::{Agreement, agreement};
    let case = Case::<F>::new("review").await;
    let a = case.fixture.microscope("a", "100x-oil").await;
    let job = case.submit(common::spec(2, 2)).await;
    let set = |status| SetReview {
        status,
        comment: Some("looked at it".into()),
    };
    // Queued: nothing to review; a field not stored cannot be marked.
    let e = case
        .queue
        .set_review(&case.person("rita"), &job, &set(ReviewStatus::InReview))
        .await
        .unwrap_err();
    assert_eq!(conflict(&e), Some(Conflict::ReviewState), "{e}");
    let lease = case.claim(&a).await.unwrap();
    for site in 0..4 {
        let outcome = if site == 3 {
            StackOutcome::Unverified
        } else {
            StackOutcome::Accepted
        };
        case.store_outcome(&a, &lease, site, outcome).await.unwrap();
    }
    let mark = |mark| MarkField { mark, note: None };
    let e = case
        .queue
        .mark_field(
            &case.person("rita"),
            &job,
            9,
            Some(&mark(FieldMark::OutOfFocus)),
        )
        .await
        .unwrap_err();
    assert!(matches!(e, JobError::NotFound(_)), "{e}");
    // `other` needs a note.
    let e = case
        .queue
        .mark_field(&case.person("rita"), &job, 0, Some(&mark(FieldMark::Other)))
        .await
        .unwrap_err();
    assert!(
        matches!(&e, JobError::Invalid(i) if i.field == "note"),
        "{e}"
    );
    // The first mark puts the scan in review.
    let review = case
        .queue
        .mark_field(
            &case.person("rita"),
            &job,
            1,
            Some(&mark(FieldMark::OutOfFocus)),
        )
        .await
        .unwrap();
    assert_eq!(review.status, ReviewStatus::InReview);
    assert_eq!(review.reviewer.as_deref(), Some("rita"));
    case.queue
        .mark_field(
            &case.person("rita"),
            &job,
            2,
            Some(&MarkField {
                mark: FieldMark::Artefact,
                note: Some("oil bubble".into()),
            }),
        )
        .await
        .unwrap();
    case.queue
        .mark_field(
            &case.person("rita"),
            &job,
            3,
            Some(&mark(FieldMark::InFocus)),
        )
        .await
        .unwrap();
    case.queue
        .mark_field(
            &case.person("rita"),
            &job,
            0,
            Some(&mark(FieldMark::NoSample)),
        )
        .await
        .unwrap();
    // A mark changed, then cleared: the latest stands; the log has every change.
    case.queue
        .mark_field(&case.person("rita"), &job, 0, None)
        .await
        .unwrap();
    let review = case.queue.review(&case.who, &job).await.unwrap();
    let marked: Vec<(u32, FieldMark)> = review
        .marks
        .iter()
        .map(|m| (m.site_index, m.mark))
        .collect();
    assert_eq!(
        marked,
        vec![
            (1, FieldMark::OutOfFocus),
            (2, FieldMark::Artefact),
            (3, FieldMark::InFocus)
        ]
    );
    assert_eq!(review.sites_to_rescan(), vec![1, 2]);
    // The machine against the person: site 1 accepted but blurred, site 3 flagged but fine.
    let verdicts: Vec<(u32, Agreement)> = {
        let mut v: Vec<_> = case
            .queue
            .marked_stacks(Scope::ALL, Some("a"))
            .await
            .unwrap()
            .iter()
            .map(|m| (m.site_index, agreement(m)))
            .collect();
        v.sort_by_key(|x| x.0);
        v
    };
    assert_eq!(
        verdicts,
        vec![
            (1, Agreement::Missed),
            (2, Agreement::Unjudged),
            (3, Agreement::FalseAlarm)
        ]
    );
    assert!(
        case.queue
            .marked_stacks(Scope::ALL, Some("b"))
            .await
            .unwrap()
            .is_empty()
    );
    // Not accepted while it runs.
    let e = case
        .queue
        .set_review(&case.person("rita"), &job, &set(ReviewStatus::Accepted))
        .await
        .unwrap_err();
    assert_eq!(conflict(&e), Some(Conflict::ReviewState), "{e}");
    assert_eq!(
        case.complete(&a, &lease, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    // The rescan: exactly the marked fields, on the same microscope; asked twice, one job.
    let (rescan, created) = case
        .queue
        .request_rescan(&case.person("cora"), &job, &RequestRescan::default())
        .await
        .unwrap();
    assert!(created);
    let (again, created) = case
        .queue
        .request_rescan(&case.person("cora"), &job, &RequestRescan::default())
        .await
        .unwrap();
    assert!(!created);
    assert_eq!(again.id, rescan.id);
    assert_eq!(rescan.spec.sites, Some(vec![1, 2]));
    assert_eq!(rescan.sites_total, 2);
    assert_eq!(rescan.rescan_of.as_deref(), Some(job.as_str()));
    assert_eq!(rescan.spec.target, Target::Microscope("a".into()));
    let review = case.queue.review(&case.who, &job).await.unwrap();
    assert_eq!(review.status, ReviewStatus::RescanRequested);
    assert_eq!(review.rescans, vec![rescan.id.clone()]);
    assert_eq!(
        case.queue
            .review(&case.who, &rescan.id)
            .await
            .unwrap()
            .rescan_of
            .as_deref(),
        Some(job.as_str())
    );
    // Accepting waits for the rescan.
    let e = case
        .queue
        .set_review(&case.person("rita"), &job, &set(ReviewStatus::Accepted))
        .await
        .unwrap_err();
    assert!(e.to_string().contains(&rescan.id), "{e}");
    // The rescan runs as a site list: a site outside it is refused, its two complete it.
    let lease = case.claim(&a).await.unwrap();
    assert_eq!(lease.job_id, rescan.id);
    let e = case.store_site(&a, &lease, 0).await.unwrap_err();
    assert!(
        matches!(&e, JobError::Invalid(i) if i.field == "site_index"),
        "{e}"
    );
    case.store_site(&a, &lease, 1).await.unwrap();
    case.store_site(&a, &lease, 2).await.unwrap();
    assert_eq!(
        case.complete(&a, &lease, AttemptOutcome::Succeeded).await,
        JobState::Succeeded
    );
    // Each field's newest version: the rescan's for 1 and 2.
    let newest: Vec<(u32, bool)> = case
        .queue
        .newest_sites(&case.who, &job)
        .await
        .unwrap()
        .iter()
        .map(|(from, s)| (s.site_index, *from == rescan.id))
        .collect();
    assert_eq!(newest, vec![(0, false), (1, true), (2, true), (3, false)]);
    let review = case
        .queue
        .set_review(&case.person("rita"), &job, &set(ReviewStatus::Accepted))
        .await
        .unwrap();
    assert_eq!(review.status, ReviewStatus::Accepted);
    assert_eq!(review.comment.as_deref(), Some("looked at it"));
    assert_eq!(
        case.queue.job(&case.who, &job).await.unwrap().review_status,
        ReviewStatus::Accepted
    );
    let kinds: Vec<String> = case
        .queue
        .events(&case.who, &job)
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.kind)
        .collect();
    for kind in ["field_marked", "rescan_requested", "reviewed"] {
        assert!(
            kinds.iter().any(|k| k == kind),
            "{kind} missing from {kinds:?}"
        );
    }
    assert_eq!(kinds.iter().filter(|k| *k == "field_marked").count(), 5);
    // Nothing to rescan: a clear refusal.
    let plain = case.submit(common::spec(1, 1)).await;
    let e = case
        .queue
        .request_rescan(&case.person("cora"), &plain, &RequestRescan::default())
        .await
        .unwrap_err();
    assert_eq!(conflict(&e), Some(Conflict::NothingToRescan), "{e}");
}

macro_rules! conformance {
    ($module:ident, $fixture:ty) => {
        mod $module {
            use super::*;

            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn concurrent_claimers_each_get_a_different_job() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::concurrent_claimers_each_get_a_different_job::<$fixture>().await;
            }
            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn one_microscope_claiming_at_once_holds_one_job() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::one_microscope_claiming_at_once_holds_one_job::<$fixture>().await;
            }
            #[tokio::test]
            async fn claims_take_priority_then_age_and_respect_targets() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::claims_take_priority_then_age_and_respect_targets::<$fixture>().await;
            }
            #[tokio::test]
            async fn every_write_is_fenced_to_the_current_attempt() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::every_write_is_fenced_to_the_current_attempt::<$fixture>().await;
            }
            #[tokio::test]
            async fn stacks_are_stored_once() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::stacks_are_stored_once::<$fixture>().await;
            }
            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn concurrent_uploads_store_each_site_once() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::concurrent_uploads_store_each_site_once::<$fixture>().await;
            }
            #[tokio::test]
            async fn blobs_belong_to_the_job_that_uploaded_them() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::blobs_belong_to_the_job_that_uploaded_them::<$fixture>().await;
            }
            #[tokio::test]
            async fn an_expired_lease_requeues_until_the_retry_limit() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::an_expired_lease_requeues_until_the_retry_limit::<$fixture>().await;
            }
            #[tokio::test]
            async fn a_failed_attempt_requeues_and_the_last_fails_the_job() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::a_failed_attempt_requeues_and_the_last_fails_the_job::<$fixture>().await;
            }
            #[tokio::test]
            async fn a_failed_site_is_redone_by_the_next_attempt() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::a_failed_site_is_redone_by_the_next_attempt::<$fixture>().await;
            }
            #[tokio::test(flavor = "multi_thread", worker_threads = 4)]
            async fn a_completion_racing_the_last_upload_agrees_with_it() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::a_completion_racing_the_last_upload_agrees_with_it::<$fixture>().await;
            }
            #[tokio::test]
            async fn a_job_ends_by_what_its_sites_found() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::a_job_ends_by_what_its_sites_found::<$fixture>().await;
            }
            #[tokio::test]
            async fn restarts_of_the_holder_are_no_failed_attempts() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::restarts_of_the_holder_are_no_failed_attempts::<$fixture>().await;
            }
            #[tokio::test]
            async fn a_job_no_microscope_can_take_says_so() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::a_job_no_microscope_can_take_says_so::<$fixture>().await;
            }
            #[tokio::test]
            async fn cancellation_stops_the_holder_and_is_final() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::cancellation_stops_the_holder_and_is_final::<$fixture>().await;
            }
            #[tokio::test]
            async fn revocation_requeues_under_the_retry_rule() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::revocation_requeues_under_the_retry_rule::<$fixture>().await;
            }
            #[tokio::test]
            async fn the_reaper_works_in_bounded_batches_and_reports_them() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::the_reaper_works_in_bounded_batches_and_reports_them::<$fixture>().await;
            }
            #[tokio::test]
            async fn recent_stacks_credit_the_microscope_that_stored_them() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::recent_stacks_credit_the_microscope_that_stored_them::<$fixture>().await;
            }
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn a_long_poll_is_woken_by_a_submission() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::a_long_poll_is_woken_by_a_submission::<$fixture>().await;
            }
            #[tokio::test]
            async fn clinics_scope_reads_claims_and_a_microscope_moved_mid_scan() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::clinics_scope_reads_claims_and_a_microscope_moved_mid_scan::<$fixture>()
                    .await;
            }
            #[tokio::test]
            async fn a_review_marks_fields_and_their_rescan_replaces_them() {
                if !<$fixture as Fixture>::available() {
                    return;
                }
                super::a_review_marks_fields_and_their_rescan_replaces_them::<$fixture>().await;
            }
        }
    };
}

conformance!(sqlite, Sqlite);
conformance!(postgres, Postgres);
