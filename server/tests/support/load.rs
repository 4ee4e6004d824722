//! A fleet under load, over loopback HTTP: many simulated agents spread over several replicas
//! claim, heartbeat and upload small stacks while some are killed mid-job. A killed agent's
//! last attempt lives on as a zombie that writes once its job has moved on; the job either goes
//! back to its restarted agent (resume) or, when the agent stays dead, to whoever claims it
//! after the lease runs out. The report counts what the guarantees forbid (sites lost, sites
//! stored twice, a superseded attempt's write accepted) and the latency of each request.
// The test and the bench that include this file use different parts of it.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use bloodscan_protocol::api::{JobSpec, Lease, SubmitJob};
use rand::{RngExt, SeedableRng};
use serde_json::{Value, json};
use tokio::sync::Mutex;

use crate::common::{jpeg_like, sha256_hex, stack_upload};

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadPlan {
    /// Simulated agents, spread round-robin over the replicas.
    pub agents: usize,
    /// Jobs queued before the agents start.
    pub jobs: usize,
    /// Sites per job (one small image each).
    pub sites: u32,
    /// Chance that an agent dies during any one job it holds.
    pub kill_chance: f64,
    /// Of the killed, the share that restart at once (and resume); the rest stay dead.
    pub restart_share: f64,
    /// Seed of every random choice.
    pub seed: u64,
    /// Give up waiting for the jobs after this long.
    pub limit: Duration,
}

/// What happened.
#[derive(Debug, Default)]
pub struct LoadReport {
    /// Jobs that succeeded.
    pub succeeded: usize,
    /// Jobs in any other state at the end (each of their sites counts as lost).
    pub unfinished: Vec<String>,
    /// Sites of succeeded jobs missing from the store.
    pub lost: usize,
    /// Sites the server acknowledged as newly stored more than once (a retry must be answered
    /// `duplicate: true`; a second new store would have replaced the first one's images).
    pub duplicated: usize,
    /// Writes of a superseded attempt the server accepted.
    pub fenced_through: usize,
    /// Writes of a superseded attempt the server refused (409), as it must.
    pub fenced_refused: usize,
    /// A superseded attempt's writes answered neither with success nor with 409.
    pub fenced_other: usize,
    /// Agents killed mid-job.
    pub kills: usize,
    /// Requests that failed otherwise (5xx, transport), retried.
    pub errors: usize,
    /// Request latencies by kind, ms, sorted.
    pub latency_ms: BTreeMap<&'static str, Vec<f64>>,
    /// Wall time from the agents' start to the last job's end.
    pub elapsed_s: f64,
}

impl LoadReport {
    /// The `q` quantile of `kind`'s latency, ms (NaN when none was measured).
    pub fn quantile_ms(&self, kind: &str, q: f64) -> f64 {
        match self.latency_ms.get(kind) {
            Some(v) if !v.is_empty() => v[((v.len() - 1) as f64 * q).round() as usize],
            _ => f64::NAN,
        }
    }

    /// One line per request kind: count, p50, p99, max.
    pub fn latency_table(&self) -> String {
        let mut out = String::new();
        for (kind, v) in &self.latency_ms {
            out.push_str(&format!(
                "  {kind:<10} {:>7} requests  p50 {:>7.1} ms  p99 {:>7.1} ms  max {:>7.1} ms\n",
                v.len(),
                self.quantile_ms(kind, 0.5),
                self.quantile_ms(kind, 0.99),
                self.quantile_ms(kind, 1.0),
            ));
        }
        out
    }
}

/// One replica's base URL and an admin session valid on every replica.
#[derive(Debug, Clone)]
pub struct Fleet {
    /// Replica base URLs (`http://127.0.0.1:PORT`).
    pub replicas: Vec<String>,
    /// A session token of an admin (sessions are shared through the database).
    pub admin: String,
}

struct Shared {
    http: reqwest::Client,
    fleet: Fleet,
    plan: LoadPlan,
    stop: AtomicBool,
    kills: AtomicU64,
    errors: AtomicU64,
    fenced_through: AtomicU64,
    fenced_refused: AtomicU64,
    zombie_other: AtomicU64,
    latency: Mutex<BTreeMap<&'static str, Vec<f64>>>,
    /// Per job and site, the stack uploads the server answered as newly stored.
    new_stores: Mutex<BTreeMap<(String, u32), usize>>,
}

impl Shared {
    /// Sends `request`, recording its latency under `kind` (a claim only when it leased: an
    /// empty long-poll lasts as long as it was asked to).
    async fn timed(
        &self,
        kind: &'static str,
        request: reqwest::RequestBuilder,
    ) -> Option<(u16, Value)> {
        let started = Instant::now();
        let Ok(response) = request.send().await else {
            self.errors.fetch_add(1, Ordering::Relaxed);
            return None;
        };
        let status = response.status().as_u16();
        let body = response.json::<Value>().await.unwrap_or(Value::Null);
        let ms = started.elapsed().as_secs_f64() * 1e3;
        if kind != "claim" || status == 200 {
            self.latency.lock().await.entry(kind).or_default().push(ms);
        }
        if status >= 500 {
            self.errors.fetch_add(1, Ordering::Relaxed);
        }
        Some((status, body))
    }

    fn post(&self, base: &str, token: &str, path: &str, body: &Value) -> reqwest::RequestBuilder {
        self.http
            .post(format!("{base}/api/v1{path}"))
            .bearer_auth(token)
            .json(body)
    }

    /// `GET /api/v1{path}` on the first replica as the admin; Null when it did not answer.
    async fn admin_get(&self, path: &str) -> Value {
        let base = &self.fleet.replicas[0];
        match self
            .http
            .get(format!("{base}/api/v1{path}"))
            .bearer_auth(&self.fleet.admin)
            .send()
            .await
        {
            Ok(r) => r.json().await.unwrap_or(Value::Null),
            Err(_) => Value::Null,
        }
    }

    async fn job_attempt(&self, job: &str) -> u64 {
        let view = self.admin_get(&format!("/jobs/{job}")).await;
        view["attempt"].as_u64().unwrap_or(0)
    }

    /// `PUT` of `image` as a blob of `lease`'s job, under its attempt.
    fn put_blob(
        &self,
        base: &str,
        token: &str,
        lease: &Lease,
        image: &[u8],
    ) -> reqwest::RequestBuilder {
        let sha = sha256_hex(image);
        self.http
            .put(format!(
                "{base}/api/v1/jobs/{}/blobs/{sha}?attempt={}",
                lease.job_id, lease.attempt
            ))
            .bearer_auth(token)
            .body(image.to_vec())
    }
}

/// Two replicas on one database and one bucket, on the real clock with their reapers running
/// (the test server's hand-moved clock would never expire a lease), and an admin's session.
pub async fn two_replicas(
    label: &str,
    lease_ms: i64,
) -> Option<([bloodscan_server::RunningServer; 2], Fleet)> {
    let database = crate::common::test_database(label)?;
    let s3 = crate::common::test_s3(label)?;
    let config = |side: &str| {
        let mut c = bloodscan_server::ServerConfig::new(crate::common::fresh_dir(&format!(
            "{label}-{side}"
        )));
        c.listen = "127.0.0.1:0".parse().unwrap();
        c.database = database.clone();
        c.blobs = bloodscan_server::BlobsConfig::S3(s3.clone());
        c.reap_every = std::time::Duration::from_millis(200);
        c.queue.lease_ms = lease_ms;
        // A job killed under several agents in a row must not fail for it.
        c.queue.max_attempts = 20;
        // Every simulated agent connects from loopback: the per-address cap would count them
        // as one client.
        c.connections.max_per_address = 100_000;
        c
    };
    let a = bloodscan_server::start(config("a")).await.unwrap();
    let b = bloodscan_server::start(config("b")).await.unwrap();
    bloodscan_server::admin::add_user(
        a.state.accounts.as_ref(),
        &bloodscan_server::clock::SystemClock,
        "ada",
        bloodscan_server::admin::NewRoles::global(bloodscan_server::auth::GlobalRole::Admin),
        crate::common::PASSWORD,
    )
    .await
    .unwrap();
    let replicas = vec![format!("http://{}", a.addr), format!("http://{}", b.addr)];
    let r: serde_json::Value = reqwest::Client::new()
        .post(format!("{}/api/v1/sessions", replicas[1]))
        .json(&serde_json::json!({"username": "ada", "password": crate::common::PASSWORD}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let admin = r["token"].as_str().unwrap().to_owned();
    Some(([a, b], Fleet { replicas, admin }))
}

/// The agents' scan: `sites` one-image stacks in a row.
pub fn load_spec(sites: u32) -> JobSpec {
    let mut spec = crate::common::spec(sites, 1);
    spec.sample_id = "LOAD".into();
    spec
}

/// Enrols `count` microscopes through the API of replica `i % replicas`; their tokens.
pub async fn enrol(http: &reqwest::Client, fleet: &Fleet, count: usize) -> Vec<String> {
    let mut tokens = Vec::with_capacity(count);
    for i in 0..count {
        let base = &fleet.replicas[i % fleet.replicas.len()];
        let r: Value = http
            .post(format!("{base}/api/v1/microscopes"))
            .bearer_auth(&fleet.admin)
            .json(&json!({"name": format!("load-{i}")}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let code = r["enrolment_code"].as_str().unwrap();
        let r: Value = http
            .post(format!("{base}/api/v1/enrol"))
            .json(&json!({"code": code, "agent_version": "load", "capabilities": {"objective": "100x-oil"}}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        tokens.push(r["token"].as_str().unwrap().to_owned());
    }
    tokens
}

/// Queues the plan's jobs, enrols its agents, runs them until every job has ended (or the
/// limit), and checks every site of every job.
pub async fn run(fleet: Fleet, plan: LoadPlan) -> LoadReport {
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(4 * plan.agents)
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap();
    let mut jobs = Vec::with_capacity(plan.jobs);
    for i in 0..plan.jobs {
        let base = &fleet.replicas[i % fleet.replicas.len()];
        let body = SubmitJob {
            spec: load_spec(plan.sites),
            idempotency_key: None,
            clinic: None,
        };
        let r = http
            .post(format!("{base}/api/v1/jobs"))
            .bearer_auth(&fleet.admin)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 201, "submitting");
        let v: Value = r.json().await.unwrap();
        jobs.push(v["id"].as_str().unwrap().to_owned());
    }
    let tokens = enrol(&http, &fleet, plan.agents).await;
    let shared = Arc::new(Shared {
        http,
        fleet,
        plan: plan.clone(),
        stop: AtomicBool::new(false),
        kills: AtomicU64::new(0),
        errors: AtomicU64::new(0),
        fenced_through: AtomicU64::new(0),
        fenced_refused: AtomicU64::new(0),
        zombie_other: AtomicU64::new(0),
        latency: Mutex::new(BTreeMap::new()),
        new_stores: Mutex::new(BTreeMap::new()),
    });
    let started = Instant::now();
    let mut agents = Vec::new();
    let zombies = Arc::new(Mutex::new(Vec::new()));
    for (i, token) in tokens.into_iter().enumerate() {
        let shared = shared.clone();
        let zombies = zombies.clone();
        agents.push(tokio::spawn(async move {
            agent(shared, i, token, zombies).await;
        }));
    }
    // Wait until every job has ended.
    let mut unfinished = jobs.clone();
    while !unfinished.is_empty() && started.elapsed() < plan.limit {
        tokio::time::sleep(Duration::from_millis(250)).await;
        let mut still = Vec::new();
        for job in unfinished {
            let view = shared.admin_get(&format!("/jobs/{job}")).await;
            if !matches!(
                view["state"].as_str(),
                Some("succeeded" | "failed" | "cancelled")
            ) {
                still.push(job);
            }
        }
        unfinished = still;
    }
    let elapsed_s = started.elapsed().as_secs_f64();
    shared.stop.store(true, Ordering::SeqCst);
    for a in agents {
        let _ = a.await;
    }
    let zombies = std::mem::take(&mut *zombies.lock().await);
    for z in zombies {
        let _ = z.await;
    }
    let mut report = LoadReport {
        kills: shared.kills.load(Ordering::SeqCst) as usize,
        errors: shared.errors.load(Ordering::SeqCst) as usize,
        fenced_through: shared.fenced_through.load(Ordering::SeqCst) as usize,
        fenced_refused: shared.fenced_refused.load(Ordering::SeqCst) as usize,
        fenced_other: shared.zombie_other.load(Ordering::SeqCst) as usize,
        elapsed_s,
        ..LoadReport::default()
    };
    // The checker: every site of every job stored exactly once.
    for job in &jobs {
        let view = shared.admin_get(&format!("/jobs/{job}")).await;
        let succeeded = view["state"] == "succeeded";
        if succeeded {
            report.succeeded += 1;
        } else {
            report.unfinished.push(format!("{job}: {}", view["state"]));
        }
        let stacks = shared.admin_get(&format!("/jobs/{job}/stacks")).await;
        let mut counts: BTreeMap<u64, usize> = BTreeMap::new();
        for s in stacks.as_array().map(Vec::as_slice).unwrap_or_default() {
            *counts.entry(s["site_index"].as_u64().unwrap()).or_default() += 1;
        }
        for site in 0..u64::from(plan.sites) {
            if counts.get(&site).copied().unwrap_or(0) == 0 && succeeded {
                report.lost += 1;
            }
        }
    }
    // `UNIQUE (job_id, site_index)` makes a second row impossible, so a duplicate is counted
    // where it can happen: the server answering two uploads of one site as new.
    report.duplicated = shared
        .new_stores
        .lock()
        .await
        .values()
        .filter(|&&n| n > 1)
        .count();
    let mut latency = std::mem::take(&mut *shared.latency.lock().await);
    for v in latency.values_mut() {
        v.sort_by(f64::total_cmp);
    }
    report.latency_ms = latency;
    report
}

/// One simulated agent: claim, then per site a blob, a stack and a heartbeat, then complete;
/// at random it dies mid-job, leaving a zombie of its attempt.
async fn agent(
    shared: Arc<Shared>,
    index: usize,
    token: String,
    zombies: Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>>,
) {
    let base = shared.fleet.replicas[index % shared.fleet.replicas.len()].clone();
    let mut rng = rand::rngs::StdRng::seed_from_u64(shared.plan.seed ^ ((index as u64) << 20));
    while !shared.stop.load(Ordering::SeqCst) {
        let claim = shared.post(&base, &token, "/claims", &json!({"wait_s": 1}));
        let Some((status, body)) = shared.timed("claim", claim).await else {
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        if status != 200 {
            continue; // 204: nothing queued; 5xx: counted, tried again
        }
        let Ok(lease) = serde_json::from_value::<Lease>(body) else {
            continue;
        };
        let dies_at = rng
            .random_bool(shared.plan.kill_chance)
            .then(|| rng.random_range(0..shared.plan.sites));
        let mut fenced = false;
        for site in 0..shared.plan.sites {
            if lease.completed_sites.contains(&site) {
                continue;
            }
            if dies_at == Some(site) {
                shared.kills.fetch_add(1, Ordering::SeqCst);
                let zombie = tokio::spawn(zombie(
                    shared.clone(),
                    base.clone(),
                    token.clone(),
                    lease.clone(),
                    site,
                ));
                zombies.lock().await.push(zombie);
                if !rng.random_bool(shared.plan.restart_share) {
                    return; // stays dead: its lease runs out and the reaper re-queues the job
                }
                fenced = true; // restarts at once: its next claim resumes the job
                break;
            }
            if !upload_site(&shared, &base, &token, &lease, site).await {
                fenced = true;
                break;
            }
            let beat = json!({"attempt": lease.attempt, "progress": {"sites_done": site + 1}});
            let path = format!("/jobs/{}/heartbeat", lease.job_id);
            if let Some((409, _)) = shared
                .timed("heartbeat", shared.post(&base, &token, &path, &beat))
                .await
            {
                fenced = true;
                break;
            }
        }
        if !fenced {
            let done = json!({"attempt": lease.attempt, "outcome": "succeeded"});
            let path = format!("/jobs/{}/complete", lease.job_id);
            shared
                .timed("complete", shared.post(&base, &token, &path, &done))
                .await;
        }
    }
}

/// Uploads `site`'s image and stack, retrying server errors; false when fenced.
async fn upload_site(shared: &Shared, base: &str, token: &str, lease: &Lease, site: u32) -> bool {
    let image = jpeg_like(&format!("{}/{site}", lease.job_id), 2000);
    let upload = serde_json::to_value(stack_upload(
        lease.attempt,
        site,
        std::slice::from_ref(&image),
    ))
    .unwrap();
    for _ in 0..20 {
        let put = shared.put_blob(base, token, lease, &image);
        match shared.timed("blob", put).await {
            Some((409, _)) => return false,
            Some((s, _)) if s < 300 => {}
            _ => {
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        }
        let path = format!("/jobs/{}/stacks", lease.job_id);
        match shared
            .timed("stack", shared.post(base, token, &path, &upload))
            .await
        {
            Some((409, _)) => return false,
            Some((s, receipt)) if s < 300 => {
                if receipt["duplicate"] == false {
                    *shared
                        .new_stores
                        .lock()
                        .await
                        .entry((lease.job_id.clone(), site))
                        .or_default() += 1;
                }
                return true;
            }
            _ => tokio::time::sleep(Duration::from_millis(100)).await,
        }
    }
    false
}

/// A dead agent's attempt, writing late: once its job has a newer attempt, it sends the stack
/// it never sent and claims success; the server must refuse both.
async fn zombie(shared: Arc<Shared>, base: String, token: String, lease: Lease, site: u32) {
    loop {
        if shared.job_attempt(&lease.job_id).await > u64::from(lease.attempt) {
            break;
        }
        if shared.stop.load(Ordering::SeqCst) {
            return; // never superseded: nothing to test
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let image = jpeg_like(&format!("{}/{site}/zombie", lease.job_id), 2000);
    let blob = shared.put_blob(&base, &token, &lease, &image);
    let upload = serde_json::to_value(stack_upload(
        lease.attempt,
        site,
        std::slice::from_ref(&image),
    ))
    .unwrap();
    let path = format!("/jobs/{}/stacks", lease.job_id);
    let stack = shared.post(&base, &token, &path, &upload);
    let done = json!({"attempt": lease.attempt, "outcome": "succeeded"});
    let complete_path = format!("/jobs/{}/complete", lease.job_id);
    let complete = shared.post(&base, &token, &complete_path, &done);
    for request in [blob, stack, complete] {
        match shared.timed("zombie", request).await {
            Some((s, _)) if s < 300 => {
                shared.fenced_through.fetch_add(1, Ordering::SeqCst);
            }
            Some((409, _)) => {
                shared.fenced_refused.fetch_add(1, Ordering::SeqCst);
            }
            _ => {
                shared.zombie_other.fetch_add(1, Ordering::SeqCst);
            }
        }
    }
}
