//! A server on loopback with a hand-moved clock, and a small HTTP client for the tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use bloodscan_protocol::api::{
    Capabilities, EnrolRequest, Grid, ImageRef, JobSpec, Lease, StackSpec, StackUpload, SubmitJob,
    Target,
};
use bloodscan_protocol::{RecordIx, StackDiagnostics, StackImage, StackOutcome};
use bloodscan_server::admin::NewRoles;
use bloodscan_server::auth::{ClinicRole, GlobalRole};
use bloodscan_server::clock::ManualClock;
use bloodscan_server::{RunningServer, ServerConfig, admin};
use reqwest::StatusCode;
use serde_json::{Value, json};
use sha2::{Digest, Sha256};

pub const PASSWORD: &str = "correct horse battery";

/// Names the test PostgreSQL server (`scripts/postgres` starts one).
pub const POSTGRES_URL: &str = "BLOODSCAN_TEST_POSTGRES_URL";
/// Names the test S3 server (`scripts/s3` starts one).
pub const S3_ENDPOINT: &str = "BLOODSCAN_TEST_S3_ENDPOINT";

/// A fresh schema on the test PostgreSQL server, or None (with the skip said) where none runs;
/// CI must run it.
pub fn test_database(label: &str) -> Option<bloodscan_server::DatabaseConfig> {
    let Ok(url) = std::env::var(POSTGRES_URL) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs the PostgreSQL tests: set {POSTGRES_URL} (scripts/postgres starts a server)"
        );
        eprintln!("skipped: {POSTGRES_URL} is not set");
        return None;
    };
    let mut config = bloodscan_server::storage::postgres::PgConfig::new(&url);
    config.schema = Some(format!("{label}_{}", uuid::Uuid::new_v4().simple()));
    Some(bloodscan_server::DatabaseConfig::Postgres(config))
}

/// A fresh prefix in the test S3 server's bucket, or None (with the skip said) where none runs;
/// CI must run it.
pub fn test_s3(label: &str) -> Option<bloodscan_server::storage::objects::S3Config> {
    let Ok(endpoint) = std::env::var(S3_ENDPOINT) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs the S3 tests: set {S3_ENDPOINT} (scripts/s3 starts a server)"
        );
        eprintln!("skipped: {S3_ENDPOINT} is not set");
        return None;
    };
    let prefix = format!("{label}-{}", uuid::Uuid::new_v4().simple());
    let mut config = bloodscan_server::storage::objects::S3Config::from_url(&format!(
        "s3://bloodscan-test/{prefix}"
    ))
    .unwrap();
    config.endpoint = Some(endpoint);
    config.region = Some("us-east-1".into());
    config.credentials = Some(("bloodscan-test".into(), "bloodscan-test-secret".into()));
    Some(config)
}

/// A fresh, empty directory under cargo's per-target temporary directory.
pub fn fresh_dir(label: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("server-tests")
        .join(format!("{label}-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A running server with one user of each role.
pub struct TestServer {
    pub server: RunningServer,
    pub clock: Arc<ManualClock>,
    pub base: String,
    pub http: reqwest::Client,
    pub admin: String,
    pub coordinator: String,
    pub reviewer: String,
}

/// Starts with `tweak` applied to the default configuration; the reaper never runs by itself.
pub async fn start_with(label: &str, tweak: impl FnOnce(&mut ServerConfig)) -> TestServer {
    let mut config = ServerConfig::new(fresh_dir(label));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.reap_every = Duration::from_secs(3600);
    tweak(&mut config);
    let clock = Arc::new(ManualClock::new(1_800_000_000_000));
    let server = bloodscan_server::start_with_clock(config, clock.clone())
        .await
        .unwrap();
    let base = format!("http://{}", server.addr);
    let http = reqwest::Client::new();
    let mut t = TestServer {
        server,
        clock,
        base,
        http,
        admin: String::new(),
        coordinator: String::new(),
        reviewer: String::new(),
    };
    for (name, role) in [
        ("ada", NewRoles::global(GlobalRole::Admin)),
        ("cora", NewRoles::clinic(ClinicRole::Coordinator)),
        ("rene", NewRoles::clinic(ClinicRole::Reviewer)),
    ] {
        admin::add_user(
            t.server.state.accounts.as_ref(),
            t.clock.as_ref(),
            name,
            role,
            PASSWORD,
        )
        .await
        .unwrap();
    }
    t.admin = t.login("ada").await;
    t.coordinator = t.login("cora").await;
    t.reviewer = t.login("rene").await;
    t
}

pub async fn start(label: &str) -> TestServer {
    start_with(label, |_| {}).await
}

/// A reply: status and JSON body (Null when empty).
pub struct Reply {
    pub status: StatusCode,
    pub body: Value,
}

impl Reply {
    /// Asserts an error reply with this status and code, returning its message.
    pub fn error(&self, status: u16, code: &str) -> String {
        assert_eq!(self.status.as_u16(), status, "body: {}", self.body);
        assert_eq!(self.body["error"], code, "body: {}", self.body);
        self.body["message"].as_str().unwrap().to_owned()
    }
}

pub async fn reply(response: reqwest::Response) -> Reply {
    let status = response.status();
    let bytes = response.bytes().await.unwrap();
    let body = if bytes.is_empty() {
        Value::Null
    } else {
        serde_json::from_slice(&bytes).unwrap_or_else(|_| {
            panic!(
                "non-JSON body ({status}): {}",
                String::from_utf8_lossy(&bytes)
            )
        })
    };
    Reply { status, body }
}

impl TestServer {
    pub fn url(&self, path: &str) -> String {
        format!("{}/api/v1{path}", self.base)
    }

    pub async fn login(&self, user: &str) -> String {
        let r = self
            .post(
                None,
                "/sessions",
                &json!({"username": user, "password": PASSWORD}),
            )
            .await;
        assert_eq!(r.status, 200, "{}", r.body);
        r.body["token"].as_str().unwrap().to_owned()
    }

    pub async fn post(&self, token: Option<&str>, path: &str, body: &Value) -> Reply {
        let mut request = self.http.post(self.url(path)).json(body);
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        reply(request.send().await.unwrap()).await
    }

    pub async fn put(&self, token: Option<&str>, path: &str, body: &Value) -> Reply {
        let mut request = self.http.put(self.url(path)).json(body);
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        reply(request.send().await.unwrap()).await
    }

    pub async fn get(&self, token: Option<&str>, path: &str) -> Reply {
        let mut request = self.http.get(self.url(path));
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        reply(request.send().await.unwrap()).await
    }

    /// Registers and enrols a microscope, returning its token.
    pub async fn microscope(&self, name: &str, objective: &str) -> String {
        let r = self
            .post(Some(&self.admin), "/microscopes", &json!({"name": name}))
            .await;
        assert_eq!(r.status, 201, "{}", r.body);
        let code = r.body["enrolment_code"].as_str().unwrap().to_owned();
        let enrol = EnrolRequest {
            code,
            agent_version: "test".into(),
            capabilities: Capabilities {
                objective: objective.into(),
            },
        };
        let r = self
            .post(None, "/enrol", &serde_json::to_value(&enrol).unwrap())
            .await;
        assert_eq!(r.status, 200, "{}", r.body);
        r.body["token"].as_str().unwrap().to_owned()
    }

    /// Submits a job, returning its id.
    pub async fn submit(&self, spec: &JobSpec) -> String {
        let submit = SubmitJob {
            spec: spec.clone(),
            idempotency_key: None,
            clinic: None,
        };
        let r = self
            .post(
                Some(&self.coordinator),
                "/jobs",
                &serde_json::to_value(&submit).unwrap(),
            )
            .await;
        assert_eq!(r.status, 201, "{}", r.body);
        r.body["id"].as_str().unwrap().to_owned()
    }

    /// Claims without waiting.
    pub async fn claim(&self, token: &str) -> Option<Lease> {
        let r = self
            .post(Some(token), "/claims", &json!({"wait_s": 0}))
            .await;
        match r.status.as_u16() {
            200 => Some(serde_json::from_value(r.body).unwrap()),
            204 => None,
            other => panic!("claim: {other} {}", r.body),
        }
    }

    pub async fn heartbeat(&self, token: &str, job: &str, attempt: u32) -> Reply {
        self.post(
            Some(token),
            &format!("/jobs/{job}/heartbeat"),
            &json!({"attempt": attempt, "progress": {"sites_done": 0}}),
        )
        .await
    }

    pub async fn complete(&self, token: &str, job: &str, attempt: u32, outcome: &str) -> Reply {
        self.post(
            Some(token),
            &format!("/jobs/{job}/complete"),
            &json!({"attempt": attempt, "outcome": outcome, "reason": "test"}),
        )
        .await
    }

    pub async fn put_blob(&self, token: &str, job: &str, attempt: u32, bytes: Vec<u8>) -> Reply {
        let sha = sha256_hex(&bytes);
        let r = self
            .http
            .put(self.url(&format!("/jobs/{job}/blobs/{sha}?attempt={attempt}")))
            .bearer_auth(token)
            .body(bytes)
            .send()
            .await
            .unwrap();
        reply(r).await
    }

    /// Uploads `site`'s images then its stack.
    pub async fn upload_site(&self, token: &str, lease: &Lease, site: u32) -> Reply {
        let images = site_images(&lease.job_id, site);
        for bytes in &images {
            let r = self
                .put_blob(token, &lease.job_id, lease.attempt, bytes.clone())
                .await;
            if !r.status.is_success() {
                return r;
            }
        }
        let upload = stack_upload(lease.attempt, site, &images);
        self.post(
            Some(token),
            &format!("/jobs/{}/stacks", lease.job_id),
            &serde_json::to_value(&upload).unwrap(),
        )
        .await
    }

    pub async fn reap(&self) -> bloodscan_server::jobs::Reaped {
        self.server.state.queue.reap().await.unwrap()
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// A scan of `columns` × `rows` for any 100× microscope.
pub fn spec(columns: u32, rows: u32) -> JobSpec {
    JobSpec {
        sample_id: "S-001".into(),
        target: Target::Objective("100x-oil".into()),
        grid: Grid {
            columns,
            rows,
            overlap: 0.4,
        },
        stack: StackSpec {
            images: 3,
            dz_steps: 10,
        },
        method: bloodscan_protocol::Method::Smart,
        save_policy: bloodscan_protocol::SavePolicy::All,
        priority: 0,
        max_failed_sites_in_a_row: bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW,
        sites: None,
    }
}

/// A small real JPEG (16 × 16, its pixels from `seed`), padded after its end marker to `size`
/// bytes: the server checks an image's headers, so stand-ins must be JPEGs.
pub fn jpeg_like(seed: &str, size: usize) -> Vec<u8> {
    let digest = Sha256::digest(seed.as_bytes());
    let pixels: Vec<u8> = digest.iter().copied().cycle().take(16 * 16).collect();
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(&pixels, 16, 16, jpeg_encoder::ColorType::Luma)
        .unwrap();
    let pad = size.saturating_sub(out.len());
    out.extend(digest.iter().copied().cycle().take(pad));
    out
}

/// Deterministic stand-ins for a site's three JPEGs.
pub fn site_images(job: &str, site: u32) -> Vec<Vec<u8>> {
    (0..3)
        .map(|i| jpeg_like(&format!("{job}/{site}/{i}"), 2000 + 100 * i))
        .collect()
}

/// A stack upload for `site` referencing `images`.
pub fn stack_upload(attempt: u32, site: u32, images: &[Vec<u8>]) -> StackUpload {
    let stack = (0..images.len())
        .map(|i| StackImage {
            z_steps: 100 + 10 * i as i64,
            jpeg_size_bytes: images[i].len() as u64,
            t_s: i as f64,
            in_final_stack: true,
            rejected: None,
        })
        .collect();
    StackUpload {
        attempt,
        site_index: site,
        // One stage position for every site: consistent with any grid's lattice (the server
        // refuses a site far from where the job's grid puts it, `jobs::grid`).
        x_steps: 0,
        y_steps: 0,
        diagnostics: StackDiagnostics {
            method: "smart".into(),
            outcome: StackOutcome::Accepted,
            focused_index: Some(1),
            sharpest_index: Some(1),
            fitted_peak_z_steps: Some(110.5),
            initial_sweep: None,
            second_curve: None,
            lag_steps: None,
            stack,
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
            modelled_s: 12.5,
            wall_s: 0.1,
            error: None,
        },
        images: images
            .iter()
            .enumerate()
            .map(|(i, b)| ImageRef {
                sha256: sha256_hex(b),
                record_index: RecordIx(i as u32),
                z_steps: 100 + 10 * i as i64,
            })
            .collect(),
    }
}
