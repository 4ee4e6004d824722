//! Server figures for the targets, printed with their ratio to target:
//! claim-to-completion cycles/s (in-process and over HTTP), stack upload MB/s over loopback, and
//! p99 claim latency with 1,000 agents long-polling, with the server process's resident memory.
//!
//! `cargo bench -p bloodscan-server --bench queue` (add `-- --quick` for a smaller run).
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::io::Write;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[path = "../tests/common/mod.rs"]
mod common;
#[path = "../tests/support/load.rs"]
mod load;
#[path = "../tests/support/serve.rs"]
mod support;

use bloodscan_protocol::api::{Grid, JobSpec, Lease, StackSpec, Target};
use bloodscan_protocol::{StackDiagnostics, StackImage, StackOutcome};
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

const BIN: &str = env!("CARGO_BIN_EXE_bloodscan-server");

fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

fn fresh_dir(label: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("bloodscan-bench-{label}-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

struct Server {
    child: Child,
    base: String,
    data: PathBuf,
}

impl Server {
    fn start(label: &str) -> Server {
        Self::start_with(label, &[], &[])
    }

    /// A server with its images in the test S3 server's bucket (a fresh prefix).
    fn start_on_s3(label: &str, endpoint: &str) -> Server {
        let blobs = format!(
            "s3://bloodscan-test/bench-{}",
            uuid::Uuid::new_v4().simple()
        );
        Self::start_with(
            label,
            &[
                "--blobs",
                &blobs,
                "--s3-endpoint",
                endpoint,
                "--s3-region",
                "us-east-1",
            ],
            &[
                ("AWS_ACCESS_KEY_ID", "bloodscan-test"),
                ("AWS_SECRET_ACCESS_KEY", "bloodscan-test-secret"),
            ],
        )
    }

    fn start_with(label: &str, args: &[&str], envs: &[(&str, &str)]) -> Server {
        let data = fresh_dir(label);
        let mut user = Command::new(BIN)
            .arg("--data-dir")
            .arg(&data)
            .args(["user", "add", "ada", "--role", "admin"])
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        user.stdin
            .take()
            .unwrap()
            .write_all(b"bench password\n")
            .unwrap();
        assert!(user.wait().unwrap().success());
        let (child, base) = support::serve_with(BIN, &data, args, envs, Stdio::inherit());
        Server { child, base, data }
    }

    fn rss_mb(&self) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))
            .unwrap_or_default();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .map_or(f64::NAN, |kb| kb / 1024.0)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.data);
    }
}

struct Client {
    http: reqwest::Client,
    base: String,
    admin: String,
}

impl Client {
    async fn new(base: &str) -> Client {
        let http = reqwest::Client::builder()
            .pool_max_idle_per_host(2000)
            .build()
            .unwrap();
        let r: Value = http
            .post(format!("{base}/api/v1/sessions"))
            .json(&json!({"username": "ada", "password": "bench password"}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        Client {
            http,
            base: base.to_owned(),
            admin: r["token"].as_str().unwrap().to_owned(),
        }
    }

    async fn post(&self, token: &str, path: &str, body: &Value) -> reqwest::Response {
        self.http
            .post(format!("{}/api/v1{path}", self.base))
            .bearer_auth(token)
            .json(body)
            .send()
            .await
            .unwrap()
    }

    async fn microscope(&self, name: &str) -> String {
        let r: Value = self
            .post(&self.admin, "/microscopes", &json!({"name": name}))
            .await
            .json()
            .await
            .unwrap();
        let code = r["enrolment_code"].as_str().unwrap();
        let r: Value = self
            .post("", "/enrol", &json!({"code": code, "agent_version": "bench", "capabilities": {"objective": "100x-oil"}}))
            .await
            .json()
            .await
            .unwrap();
        r["token"].as_str().unwrap().to_owned()
    }

    async fn submit(&self, sites: u32) {
        let spec = JobSpec {
            sample_id: "bench".into(),
            target: Target::Objective("100x-oil".into()),
            grid: Grid {
                columns: sites,
                rows: 1,
                overlap: 0.4,
            },
            stack: StackSpec {
                images: 9,
                dz_steps: 10,
            },
            method: bloodscan_protocol::Method::Smart,
            save_policy: bloodscan_protocol::SavePolicy::All,
            priority: 0,
            max_failed_sites_in_a_row: bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW,
            sites: None,
        };
        let r = self
            .post(
                &self.admin,
                "/jobs",
                &json!({"spec": spec, "idempotency_key": null}),
            )
            .await;
        assert_eq!(r.status(), 201);
    }
}

fn diagnostics(images: usize) -> StackDiagnostics {
    StackDiagnostics {
        method: "smart".into(),
        outcome: StackOutcome::Accepted,
        focused_index: Some(4),
        sharpest_index: Some(4),
        fitted_peak_z_steps: Some(0.0),
        initial_sweep: None,
        second_curve: None,
        lag_steps: None,
        stack: (0..images)
            .map(|i| StackImage {
                z_steps: i as i64 * 10,
                jpeg_size_bytes: 1,
                t_s: 0.0,
                in_final_stack: true,
                rejected: None,
            })
            .collect(),
        fit: None,
        moves: vec![],
        decisions: vec![],
        restarts: 0,
        extensions: 0,
        retakes: 0,
        warnings: vec![],
        notes: vec![],
        z_step: None,
        time_spent: None,
        pixel_size_um: None,
        field_of_view_um: None,
        modelled_s: 30.0,
        wall_s: 0.0,
        error: None,
    }
}

/// Claim → stack → complete through the queue's own functions, from `agents` concurrent
/// microscopes: the database's share.
async fn cycles_in_process(
    quick: bool,
    durability: bloodscan_server::storage::sqlite::Durability,
    agents: i64,
) {
    let data = fresh_dir("inproc");
    let mut config = bloodscan_server::ServerConfig::new(data.clone());
    config.durability = durability;
    let state =
        bloodscan_server::AppState::open(config, Arc::new(bloodscan_server::clock::SystemClock))
            .await
            .unwrap();
    // This section measures SQLite's group commit itself.
    let db = state
        .db
        .clone()
        .expect("the default configuration runs on SQLite");
    let jobs = if quick { 300 } else { 3000 };
    let microscopes = seed(&state, agents, jobs).await;
    // Calibration: what one sqlx round trip and one committed write cost on this machine.
    let a = Instant::now();
    for _ in 0..1000 {
        sqlx::query("SELECT 1").execute(db.reader()).await.unwrap();
    }
    let select_us = a.elapsed().as_secs_f64() * 1e3;
    let a = Instant::now();
    for _ in 0..300 {
        let mut tx = db.write().await.unwrap();
        sqlx::query("UPDATE users SET created_ms = created_ms + 1 WHERE id = 1")
            .execute(&mut *tx)
            .await
            .unwrap();
        tx.commit().await.unwrap();
    }
    let update_us = a.elapsed().as_secs_f64() * 1e6 / 300.0;
    println!(
        "calibration, {durability:?}: `SELECT 1` round trip {select_us:.0} µs; one-row write transaction {update_us:.0} µs"
    );
    let counters = db.write_counters().clone();
    let (transactions, commits) = (counters.transactions.get(), counters.commits.get());
    let started = Instant::now();
    let done = drive(std::slice::from_ref(&state), microscopes).await;
    let per_s = f64::from(done) / started.elapsed().as_secs_f64();
    assert_eq!(done, jobs);
    let group = (counters.transactions.get() - transactions) as f64
        / (counters.commits.get() - commits).max(1) as f64;
    println!(
        "claim→stack→complete in process, {agents} agent(s), {durability:?}: {per_s:.0} cycles/s (target ≥ 1000: {:.2}×); {group:.1} transactions per commit",
        per_s / 1000.0
    );
    db.close().await;
    let _ = std::fs::remove_dir_all(&data);
}

/// A coordinator, `agents` enrolled microscopes and `jobs` one-site jobs on `state`'s stores.
async fn seed(
    state: &bloodscan_server::AppState,
    agents: i64,
    jobs: u32,
) -> Vec<bloodscan_server::auth::Agent> {
    use bloodscan_protocol::api::SubmitJob;
    use bloodscan_server::admin::NewRoles;
    use bloodscan_server::auth::{Agent, GlobalRole};
    use bloodscan_server::jobs::Access;
    let clock = bloodscan_server::clock::SystemClock;
    bloodscan_server::admin::add_user(
        state.accounts.as_ref(),
        &clock,
        "ada",
        NewRoles::global(GlobalRole::Admin),
        "bench password",
    )
    .await
    .unwrap();
    let user = Access::admin(1, "ada");
    let mut microscopes = Vec::new();
    for i in 0..agents {
        let name = format!("m{i}");
        let enrolment =
            bloodscan_server::admin::add_microscope(state.accounts.as_ref(), &clock, &name, None)
                .await
                .unwrap();
        let request = bloodscan_protocol::api::EnrolRequest {
            code: enrolment.enrolment_code,
            agent_version: "bench".into(),
            capabilities: bloodscan_protocol::api::Capabilities {
                objective: "100x-oil".into(),
            },
        };
        bloodscan_server::admin::enrol(state.accounts.as_ref(), &clock, &request)
            .await
            .unwrap();
        microscopes.push(Agent {
            id: i + 1,
            name,
            objective: "100x-oil".into(),
            clinic_id: 1,
        });
    }
    for _ in 0..jobs {
        let spec = JobSpec {
            sample_id: "bench".into(),
            target: Target::Objective("100x-oil".into()),
            grid: Grid {
                columns: 1,
                rows: 1,
                overlap: 0.4,
            },
            stack: StackSpec {
                images: 9,
                dz_steps: 10,
            },
            method: bloodscan_protocol::Method::Smart,
            save_policy: bloodscan_protocol::SavePolicy::All,
            priority: 0,
            max_failed_sites_in_a_row: bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW,
            sites: None,
        };
        state
            .queue
            .submit(
                &user,
                SubmitJob {
                    spec,
                    idempotency_key: None,
                    clinic: None,
                },
            )
            .await
            .unwrap();
    }
    microscopes
}

/// Every microscope claims, stores and completes until the queue is empty, through the
/// replicas in turn; the cycles done.
async fn drive(
    replicas: &[bloodscan_server::AppState],
    microscopes: Vec<bloodscan_server::auth::Agent>,
) -> u32 {
    use bloodscan_protocol::api::{AttemptOutcome, Complete, StackUpload};
    let mut tasks = Vec::new();
    for (i, agent) in microscopes.into_iter().enumerate() {
        // Agents spread over the replicas as a proxy would spread them.
        let state = replicas[i % replicas.len()].clone();
        tasks.push(tokio::spawn(async move {
            let mut done = 0u32;
            while let Some(lease) = state.queue.try_claim(&agent).await.unwrap() {
                let upload = StackUpload {
                    attempt: lease.attempt,
                    site_index: 0,
                    x_steps: 0,
                    y_steps: 0,
                    diagnostics: diagnostics(9),
                    images: vec![],
                };
                state
                    .queue
                    .store_stack(&agent, &lease.job_id, &upload)
                    .await
                    .unwrap();
                let complete = Complete {
                    attempt: lease.attempt,
                    outcome: AttemptOutcome::Succeeded,
                    reason: None,
                };
                state
                    .queue
                    .complete(&agent, &lease.job_id, &complete)
                    .await
                    .unwrap();
                done += 1;
            }
            done
        }));
    }
    let mut done = 0u32;
    for task in tasks {
        done += task.await.unwrap();
    }
    done
}

/// Claim → stack → complete in process on PostgreSQL, from `agents` microscopes spread over
/// `replicas` servers on one database.
async fn cycles_on_postgres(quick: bool, url: &str, agents: i64, replicas: usize, pool: u32) {
    use bloodscan_server::storage::postgres::PgConfig;
    let mut pg = PgConfig::new(url);
    pg.schema = Some(format!("bench_{}", uuid::Uuid::new_v4().simple()));
    pg.max_connections = pool;
    let mut states = Vec::new();
    for _ in 0..replicas {
        let mut config = bloodscan_server::ServerConfig::new(fresh_dir("inproc-pg"));
        config.database = bloodscan_server::DatabaseConfig::Postgres(pg.clone());
        let clock = Arc::new(bloodscan_server::clock::SystemClock);
        states.push(
            bloodscan_server::AppState::open(config, clock)
                .await
                .unwrap(),
        );
    }
    let jobs = if quick { 300 } else { 3000 };
    let microscopes = seed(&states[0], agents, jobs).await;
    let started = Instant::now();
    let done = drive(&states, microscopes).await;
    let per_s = f64::from(done) / started.elapsed().as_secs_f64();
    assert_eq!(done, jobs);
    println!(
        "claim→stack→complete in one process, {agents} agent(s), PostgreSQL, {replicas} in-process replica(s) of {pool} connections: {per_s:.0} cycles/s (target ≥ 1000: {:.2}×)",
        per_s / 1000.0
    );
}

/// How durable the PostgreSQL at `pool` is, as its own settings say (`fsync`, `synchronous_commit`).
async fn pg_durability(pool: &sqlx::PgPool) -> String {
    let show = |name: &'static str| async move {
        sqlx::query_scalar::<_, String>("SELECT current_setting($1)")
            .bind(name)
            .fetch_one(pool)
            .await
            .unwrap()
    };
    format!(
        "fsync {}, synchronous_commit {}",
        show("fsync").await,
        show("synchronous_commit").await
    )
}

/// The database's committed transactions and WAL flushes so far (`pg_stat_database`,
/// `pg_stat_wal`): per cycle, the round trips that wrote and the fsyncs that bound a durable run.
async fn pg_counters(pool: &sqlx::PgPool) -> (i64, i64) {
    // Statistics are reported at transaction end and read from a snapshot: clear it first.
    sqlx::query("SELECT pg_stat_clear_snapshot()")
        .execute(pool)
        .await
        .unwrap();
    let commits: i64 = sqlx::query_scalar(
        "SELECT xact_commit FROM pg_stat_database WHERE datname = current_database()",
    )
    .fetch_one(pool)
    .await
    .unwrap();
    let syncs: i64 = sqlx::query_scalar("SELECT wal_sync FROM pg_stat_wal")
        .fetch_one(pool)
        .await
        .unwrap();
    (commits, syncs)
}

/// One replica process's share of a run, from the bench binary itself started with
/// `--replica-worker URL SCHEMA POOL FIRST COUNT`: it opens its own server state (its own pool)
/// on the schema the parent seeded, says `ready`, waits for a line on stdin, drives microscopes
/// `m{FIRST}`… until the queue is empty, and prints `done CYCLES`.
fn replica_worker(args: &[String]) {
    let [url, schema, pool, first, count] = args else {
        panic!("--replica-worker URL SCHEMA POOL FIRST COUNT");
    };
    let (pool, first, count): (u32, i64, i64) = (
        pool.parse().unwrap(),
        first.parse().unwrap(),
        count.parse().unwrap(),
    );
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        use bloodscan_server::storage::postgres::PgConfig;
        let mut pg = PgConfig::new(url);
        pg.schema = Some(schema.clone());
        pg.max_connections = pool;
        let mut config = bloodscan_server::ServerConfig::new(fresh_dir("replica"));
        config.database = bloodscan_server::DatabaseConfig::Postgres(pg);
        let clock = Arc::new(bloodscan_server::clock::SystemClock);
        let state = bloodscan_server::AppState::open(config, clock)
            .await
            .unwrap();
        // The seed made microscope `m{i}` with id i + 1.
        let microscopes: Vec<_> = (first..first + count)
            .map(|i| bloodscan_server::auth::Agent {
                id: i + 1,
                name: format!("m{i}"),
                objective: "100x-oil".into(),
                clinic_id: 1,
            })
            .collect();
        println!("ready");
        std::io::stdout().flush().unwrap();
        let mut go = String::new();
        std::io::stdin().read_line(&mut go).unwrap();
        let done = drive(std::slice::from_ref(&state), microscopes).await;
        println!("done {done}");
    });
}

/// Claim → stack → complete on PostgreSQL from `agents` microscopes spread over `replicas`
/// replica *processes* (each its own pool of `pool` connections), as a fleet behind a proxy
/// runs them; `runs` times, each on a fresh schema; cycles/s per run and their median.
async fn cycles_on_postgres_processes(
    quick: bool,
    url: &str,
    agents: i64,
    replicas: i64,
    pool: u32,
    runs: usize,
) -> f64 {
    use bloodscan_server::storage::postgres::PgConfig;
    let jobs = if quick { 300 } else { 3000 };
    let mut rates = Vec::new();
    let mut durability = String::new();
    let mut per_cycle = (0.0, 0.0);
    for _ in 0..runs {
        let schema = format!("bench_{}", uuid::Uuid::new_v4().simple());
        let mut pg = PgConfig::new(url);
        pg.schema = Some(schema.clone());
        pg.max_connections = 4;
        let mut config = bloodscan_server::ServerConfig::new(fresh_dir("seed-pg"));
        config.database = bloodscan_server::DatabaseConfig::Postgres(pg);
        let clock = Arc::new(bloodscan_server::clock::SystemClock);
        let state = bloodscan_server::AppState::open(config, clock)
            .await
            .unwrap();
        let seeded = seed(&state, agents, jobs).await;
        assert!(
            seeded
                .iter()
                .enumerate()
                .all(|(i, a)| a.id == i as i64 + 1 && a.name == format!("m{i}")),
            "the workers rebuild the seed's microscopes by index"
        );
        let admin = sqlx::PgPool::connect(url).await.unwrap();
        durability = pg_durability(&admin).await;
        let exe = std::env::current_exe().unwrap();
        let per = agents / replicas;
        let mut children: Vec<Child> = (0..replicas)
            .map(|r| {
                let count = if r == replicas - 1 {
                    agents - per * r
                } else {
                    per
                };
                Command::new(&exe)
                    .args(["--replica-worker", url, &schema, &pool.to_string()])
                    .args([(per * r).to_string(), count.to_string()])
                    .stdin(Stdio::piped())
                    .stdout(Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        let mut outputs: Vec<_> = children
            .iter_mut()
            .map(|c| std::io::BufReader::new(c.stdout.take().unwrap()))
            .collect();
        for out in &mut outputs {
            let mut line = String::new();
            std::io::BufRead::read_line(out, &mut line).unwrap();
            assert_eq!(line.trim(), "ready", "a replica did not start");
        }
        let before = pg_counters(&admin).await;
        let started = Instant::now();
        for c in &mut children {
            writeln!(c.stdin.as_mut().unwrap(), "go").unwrap();
        }
        let mut done = 0u32;
        for (c, out) in children.iter_mut().zip(&mut outputs) {
            let mut line = String::new();
            std::io::BufRead::read_line(out, &mut line).unwrap();
            done += line
                .trim()
                .strip_prefix("done ")
                .unwrap()
                .parse::<u32>()
                .unwrap();
            assert!(c.wait().unwrap().success());
        }
        let per_s = f64::from(done) / started.elapsed().as_secs_f64();
        assert_eq!(done, jobs);
        // Give the statistics collector its moment: counters are flushed at most every 500 ms
        // (PostgreSQL 15's `pgstat` interval for idle backends is 1 s).
        tokio::time::sleep(Duration::from_millis(1500)).await;
        let after = pg_counters(&admin).await;
        per_cycle = (
            (after.0 - before.0) as f64 / f64::from(done),
            (after.1 - before.1) as f64 / f64::from(done),
        );
        rates.push(per_s);
        state.queue.close();
        // The schema's name is ours (`bench_` and a UUID's hex).
        sqlx::query(sqlx::AssertSqlSafe(format!("DROP SCHEMA {schema} CASCADE")))
            .execute(&admin)
            .await
            .unwrap();
        admin.close().await;
    }
    let runs_text: Vec<String> = rates.iter().map(|r| format!("{r:.0}")).collect();
    rates.sort_by(f64::total_cmp);
    let median = rates[rates.len() / 2];
    println!(
        "claim→stack→complete, {agents} agents over {replicas} replica process(es) of {pool} connections, PostgreSQL ({durability}): median {median:.0} cycles/s of runs [{}] (target ≥ 1000: {:.2}×); per cycle {:.1} transactions, {:.2} WAL flushes",
        runs_text.join(", "),
        median / 1000.0,
        per_cycle.0,
        per_cycle.1
    );
    median
}

/// Claim → stack → complete, over HTTP from `agents` concurrent agents.
async fn cycles(quick: bool) {
    let server = Server::start("cycles");
    let client = Arc::new(Client::new(&server.base).await);
    let jobs = if quick { 300 } else { 3000 };
    let agents = 8;
    for _ in 0..jobs {
        client.submit(1).await;
    }
    let mut tokens = Vec::new();
    for i in 0..agents {
        tokens.push(client.microscope(&format!("c{i}")).await);
    }
    let started = Instant::now();
    let mut tasks = Vec::new();
    for token in tokens {
        let client = client.clone();
        tasks.push(tokio::spawn(async move {
            let mut done = 0u32;
            loop {
                let r = client.post(&token, "/claims", &json!({"wait_s": 0})).await;
                if r.status() == 204 {
                    return done;
                }
                let lease: Lease = r.json().await.unwrap();
                let upload = json!({"attempt": lease.attempt, "site_index": 0, "x_steps": 0, "y_steps": 0,
                    "diagnostics": diagnostics(9), "images": []});
                let r = client.post(&token, &format!("/jobs/{}/stacks", lease.job_id), &upload).await;
                assert_eq!(r.status(), 201);
                let r = client
                    .post(&token, &format!("/jobs/{}/complete", lease.job_id), &json!({"attempt": lease.attempt, "outcome": "succeeded"}))
                    .await;
                assert_eq!(r.status(), 200);
                done += 1;
            }
        }));
    }
    let mut total = 0;
    for t in tasks {
        total += t.await.unwrap();
    }
    let per_s = f64::from(total) / started.elapsed().as_secs_f64();
    assert_eq!(total, jobs);
    println!(
        "claim→stack→complete over HTTP, {agents} agents: {per_s:.0} cycles/s (target ≥ 1000: {:.2}×)",
        per_s / 1000.0
    );
}

/// Streams stacks of nine 2 MB images from `agents` agents and reports MB/s of image bytes
/// stored, on local disk or, given an endpoint, in the S3 server's bucket.
async fn uploads(quick: bool, s3: Option<&str>, agents: u32) {
    let server = match s3 {
        Some(endpoint) => Server::start_on_s3("uploads-s3", endpoint),
        None => Server::start("uploads"),
    };
    let client = Arc::new(Client::new(&server.base).await);

    let sites_each = if quick { 3 } else { 12 };
    for _ in 0..agents {
        client.submit(sites_each).await;
    }
    let mut leases = Vec::new();
    for i in 0..agents {
        let token = client.microscope(&format!("u{i}")).await;
        let r = client.post(&token, "/claims", &json!({})).await;
        let lease: Lease = r.json().await.unwrap();
        leases.push((token, lease));
    }
    let started = Instant::now();
    let mut tasks = Vec::new();
    for (a, (token, lease)) in leases.into_iter().enumerate() {
        let client = client.clone();
        tasks.push(tokio::spawn(async move {
            let mut bytes_sent = 0u64;
            for site in 0..sites_each {
                let mut refs = Vec::new();
                for i in 0..9u32 {
                    let seed = format!("{a}/{site}/{i}");
                    let body = common::jpeg_like(&seed, 2_000_000);
                    let sha = sha256_hex(&body);
                    bytes_sent += body.len() as u64;
                    let url = format!("{}/api/v1/jobs/{}/blobs/{sha}?attempt={}", client.base, lease.job_id, lease.attempt);
                    let r = client.http.put(url).bearer_auth(&token).body(body).send().await.unwrap();
                    assert_eq!(r.status(), 201);
                    refs.push(json!({"sha256": sha, "stack_index": i, "z_steps": i * 10}));
                }
                let upload = json!({"attempt": lease.attempt, "site_index": site, "x_steps": 0, "y_steps": 0,
                    "diagnostics": diagnostics(9), "images": refs});
                let r = client.post(&token, &format!("/jobs/{}/stacks", lease.job_id), &upload).await;
                assert_eq!(r.status(), 201);
            }
            bytes_sent
        }));
    }
    let mut bytes = 0;
    for t in tasks {
        bytes += t.await.unwrap();
    }
    let mb_s = bytes as f64 / 1e6 / started.elapsed().as_secs_f64();
    let store = if s3.is_some() {
        "to the loopback S3 server (moto)"
    } else {
        "to local disk, fsynced"
    };
    println!(
        "stack uploads (9 × 2 MB, SHA-256 verified) {store}, {agents} agents: {mb_s:.0} MB/s (target ≥ 100: {:.2}×)",
        mb_s / 100.0
    );
}

/// 1,000 agents long-poll; jobs are queued one at a time and the time to the lease is measured.
async fn long_poll(quick: bool) {
    let server = Server::start("longpoll");
    let client = Arc::new(Client::new(&server.base).await);
    let agents = if quick { 200 } else { 1000 };
    let jobs = if quick { 50 } else { 200 };
    let mut tokens = Vec::new();
    for i in 0..agents {
        tokens.push(client.microscope(&format!("p{i}")).await);
    }
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Instant>();
    for token in tokens {
        let client = client.clone();
        let tx = tx.clone();
        tokio::spawn(async move {
            loop {
                let Ok(r) = client
                    .http
                    .post(format!("{}/api/v1/claims", client.base))
                    .bearer_auth(&token)
                    .json(&json!({"wait_s": 30}))
                    .send()
                    .await
                else {
                    return; // the server has gone: the bench is over
                };
                if r.status() == 200 {
                    let _ = tx.send(Instant::now());
                    return; // holds its job; the others keep polling
                }
            }
        });
    }
    // Let every agent reach its long-poll.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let rss_polling = server.rss_mb();
    let mut latencies_ms = Vec::new();
    for _ in 0..jobs {
        // From the submit's request: an agent woken before the submit's reply arrives counts
        // its full wait, not zero.
        let sent = Instant::now();
        client.submit(1).await;
        let claimed = rx.recv().await.unwrap();
        latencies_ms.push(claimed.saturating_duration_since(sent).as_secs_f64() * 1000.0);
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let rss_after = server.rss_mb();
    latencies_ms.sort_by(f64::total_cmp);
    let p = |q: f64| latencies_ms[((latencies_ms.len() - 1) as f64 * q).round() as usize];
    println!(
        "{agents} agents long-polling, {jobs} jobs queued one by one: claim latency from the submit's request p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms (target p99 < 100: {:.2}× headroom)",
        p(0.5),
        p(0.99),
        p(1.0),
        100.0 / p(0.99)
    );
    println!(
        "server resident memory: {rss_polling:.0} MB while polling, {rss_after:.0} MB after (target < 200 MB)"
    );
}

/// The loopback S3 server's own ceiling: the same 2 MB objects put straight into its bucket
/// through `object_store`, four at a time, with no bloodscan server in the way.
async fn s3_ceiling(quick: bool, endpoint: &str) {
    use object_store::ObjectStoreExt;
    // The tests' own bucket settings, on the same endpoint the server above used.
    let config = common::test_s3("ceiling").expect("the S3 endpoint is set");
    assert_eq!(config.endpoint.as_deref(), Some(endpoint));
    let store = Arc::new(bloodscan_server::storage::objects::s3_client(&config).unwrap());
    let objects = if quick { 27 } else { 108 };
    let started = Instant::now();
    let mut tasks = Vec::new();
    for worker in 0..4 {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let mut bytes = 0u64;
            for i in (worker..objects).step_by(4) {
                let body = common::jpeg_like(&format!("ceiling/{i}"), 2_000_000);
                bytes += body.len() as u64;
                let path = object_store::path::Path::from(format!("ceiling/{i}"));
                store.put(&path, body.into()).await.unwrap();
            }
            bytes
        }));
    }
    let mut bytes = 0;
    for t in tasks {
        bytes += t.await.unwrap();
    }
    let mb_s = bytes as f64 / 1e6 / started.elapsed().as_secs_f64();
    println!(
        "the loopback S3 server's own ceiling (2 MB puts straight through object_store, 4 at a time): {mb_s:.0} MB/s"
    );
}

/// The load section's lease: long enough for an upload queued behind 1,000 agents at the loopback
/// S3 server, short enough that agents killed for good hand their jobs on within the run.
const LOAD_LEASE_MS: i64 = 30_000;

/// 1,000 agents over two replicas on PostgreSQL and S3, some killed mid-job: what was lost,
/// stored twice or written through the fence, and each request's latency.
async fn fleet_under_load(quick: bool) {
    let Some((servers, fleet)) = load::two_replicas("bench_load", LOAD_LEASE_MS).await else {
        println!(
            "load: skipped (needs BLOODSCAN_TEST_POSTGRES_URL and BLOODSCAN_TEST_S3_ENDPOINT)"
        );
        return;
    };
    let plan = load::LoadPlan {
        agents: if quick { 100 } else { 1000 },
        jobs: if quick { 200 } else { 2000 },
        sites: 2,
        kill_chance: 0.05,
        restart_share: 0.5,
        seed: 1,
        limit: Duration::from_secs(900),
    };
    let report = load::run(fleet, plan.clone()).await;
    println!(
        "fleet under load, {} agents over 2 replicas (PostgreSQL + S3), {} jobs × {} sites, {:.0} % killed per job, lease {} s: {:.1} s; {} succeeded, {} unfinished; lost {}, duplicated {}, fenced through {} (targets 0); {} kills, {} stale writes refused (409), {} answered otherwise, {} server errors",
        plan.agents,
        plan.jobs,
        plan.sites,
        plan.kill_chance * 100.0,
        LOAD_LEASE_MS / 1000,
        report.elapsed_s,
        report.succeeded,
        report.unfinished.len(),
        report.lost,
        report.duplicated,
        report.fenced_through,
        report.kills,
        report.fenced_refused,
        report.fenced_other,
        report.errors,
    );
    print!("{}", report.latency_table());
    for server in servers {
        server.stop().await.unwrap();
    }
}

/// The long-poll section on PostgreSQL: agents spread over two replicas, jobs submitted on one,
/// each woken through LISTEN/NOTIFY when it waits on the other.
async fn long_poll_on_postgres(quick: bool) {
    let Some((servers, fleet)) = load::two_replicas("bench_poll", 60_000).await else {
        println!(
            "long_poll on PostgreSQL: skipped (needs BLOODSCAN_TEST_POSTGRES_URL and BLOODSCAN_TEST_S3_ENDPOINT)"
        );
        return;
    };
    let agents = if quick { 200 } else { 1000 };
    let jobs = if quick { 50 } else { 200 };
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(2 * agents)
        .build()
        .unwrap();
    let tokens = load::enrol(&http, &fleet, agents).await;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Instant>();
    for (i, token) in tokens.into_iter().enumerate() {
        let http = http.clone();
        let base = fleet.replicas[i % 2].clone();
        let tx = tx.clone();
        tokio::spawn(async move {
            loop {
                let Ok(r) = http
                    .post(format!("{base}/api/v1/claims"))
                    .bearer_auth(&token)
                    .json(&json!({"wait_s": 30}))
                    .send()
                    .await
                else {
                    return;
                };
                if r.status() == 200 {
                    let _ = tx.send(Instant::now());
                    return;
                }
            }
        });
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    let mut latencies_ms = Vec::new();
    for _ in 0..jobs {
        let body = json!({"spec": load::load_spec(1), "idempotency_key": null});
        // From the submit's request, as above.
        let sent = Instant::now();
        let r = http
            .post(format!("{}/api/v1/jobs", fleet.replicas[0]))
            .bearer_auth(&fleet.admin)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 201);
        let claimed = rx.recv().await.unwrap();
        latencies_ms.push(claimed.saturating_duration_since(sent).as_secs_f64() * 1000.0);
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    latencies_ms.sort_by(f64::total_cmp);
    let p = |q: f64| latencies_ms[((latencies_ms.len() - 1) as f64 * q).round() as usize];
    println!(
        "{agents} agents long-polling over 2 replicas (PostgreSQL), {jobs} jobs queued one by one on one: claim latency from the submit's request p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms (target p99 < 100: {:.2}× headroom)",
        p(0.5),
        p(0.99),
        p(1.0),
        100.0 / p(0.99)
    );
    for server in servers {
        server.stop().await.unwrap();
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(at) = args.iter().position(|a| a == "--replica-worker") {
        replica_worker(&args[at + 1..]);
        return;
    }
    // `cargo test --benches` runs this with no `--bench`: keep that quick.
    let quick = args.iter().any(|a| a == "--quick") || !args.iter().any(|a| a == "--bench");
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    // Words after `--` pick sections: in_process, http, uploads, long_poll, load (all when none).
    let picked: Vec<&str> = args[1..]
        .iter()
        .map(String::as_str)
        .filter(|a| !a.starts_with("--") && !matches!(*a, "sqlite" | "postgres"))
        .collect();
    let run = |name: &str| picked.is_empty() || picked.contains(&name);
    runtime.block_on(async {
        use bloodscan_server::storage::sqlite::Durability::{Full, Normal};
        // `--store sqlite` or `--store postgres` (the latter on BLOODSCAN_TEST_POSTGRES_URL)
        // picks one store; both run when it is not given and the URL is set.
        let store = args
            .iter()
            .position(|a| a == "--store")
            .and_then(|i| args.get(i + 1))
            .map(String::as_str);
        let postgres = std::env::var("BLOODSCAN_TEST_POSTGRES_URL").ok();
        if run("in_process") && store != Some("postgres") {
            cycles_in_process(quick, Full, 1).await;
            cycles_in_process(quick, Full, 8).await;
            cycles_in_process(quick, Full, 32).await;
            cycles_in_process(quick, Normal, 1).await;
            cycles_in_process(quick, Normal, 8).await;
        }
        if run("in_process") && store != Some("sqlite") {
            match &postgres {
                Some(url) => {
                    // Pools sized for this 2-core box (`--database-pool`), and the target's
                    // case beside larger pools: PostgreSQL loses to its own contention.
                    cycles_on_postgres(quick, url, 1, 1, 8).await;
                    cycles_on_postgres(quick, url, 8, 1, 8).await;
                    cycles_on_postgres(quick, url, 32, 1, 8).await;
                    for pool in [4, 8, 16, 32] {
                        cycles_on_postgres(quick, url, 32, 2, pool).await;
                    }
                    // Replicas as they run: processes of their own, each with its own pool.
                    let runs = if quick { 1 } else { 3 };
                    cycles_on_postgres_processes(quick, url, 32, 1, 8, runs).await;
                    for pool in [4, 8, 16, 32] {
                        cycles_on_postgres_processes(quick, url, 32, 2, pool, runs).await;
                    }
                }
                None if store == Some("postgres") => {
                    panic!("--store postgres needs BLOODSCAN_TEST_POSTGRES_URL (scripts/postgres)")
                }
                None => println!("PostgreSQL: skipped (BLOODSCAN_TEST_POSTGRES_URL is not set)"),
            }
        }
        if run("http") {
            cycles(quick).await;
        }
        if run("uploads") && store != Some("postgres") {
            uploads(quick, None, 4).await;
        }
        if run("uploads") && store != Some("sqlite") {
            match std::env::var("BLOODSCAN_TEST_S3_ENDPOINT") {
                Ok(endpoint) => {
                    // A store across the network is latency as much as bandwidth: more agents
                    // at once hide it, as a fleet does.
                    uploads(quick, Some(&endpoint), 4).await;
                    uploads(quick, Some(&endpoint), 16).await;
                    s3_ceiling(quick, &endpoint).await;
                }
                Err(_) => {
                    println!("uploads to S3: skipped (BLOODSCAN_TEST_S3_ENDPOINT is not set)")
                }
            }
        }
        if run("long_poll") && store != Some("postgres") {
            long_poll(quick).await;
        }
        if run("long_poll") && store != Some("sqlite") {
            long_poll_on_postgres(quick).await;
        }
        if run("load") && store != Some("sqlite") {
            fleet_under_load(quick).await;
        }
    });
}
