//! What derived work and logins cost the server in memory: the server binary in its own process,
//! its resident set sampled from `/proc` every 20 ms while it is made to
//!
//! - check 40 wrong passwords one after another, then 120 at once;
//! - answer the finding of a slide whose stored stage positions span 200,000 steps;
//! - build ten different 10 × 10 slides of 832 × 624 stills at once;
//! - build two 6 × 6 slides of full-size (3280 × 2464) stills at once;
//! - make 72 first-time thumbnails of full-size stills at once;
//! - serve eight downloads of one scan's recording at once.
//!
//! `cargo bench -p bloodscan-server --bench memory`; prints each phase's peak and growth beside
//! the bounds of issue 33 (≤ 1 GB peak on the default settings, ≤ 100 MB for 120 parallel wrong
//! logins, ≤ 50 MB for 40 sequential ones).
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../tests/common/mod.rs"]
mod common;
#[path = "../tests/support/serve.rs"]
mod support;

use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use bloodscan_protocol::api::{Grid, JobSpec, StackSpec, SubmitJob, Target};
use serde_json::{Value, json};

const PASSWORD: &str = "a long password for measuring";

fn rss_bytes(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(0, |kib| kib * 1024)
}

/// The server's resident set, sampled; `peak` since the last `reset`.
struct Sampler {
    pid: u32,
    peak: Arc<AtomicU64>,
    overall: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
}

impl Sampler {
    fn start(pid: u32) -> Sampler {
        let (peak, overall) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
        let stop = Arc::new(AtomicBool::new(false));
        let (p, o, s) = (peak.clone(), overall.clone(), stop.clone());
        std::thread::spawn(move || {
            while !s.load(Ordering::Relaxed) {
                let now = rss_bytes(pid);
                p.fetch_max(now, Ordering::Relaxed);
                o.fetch_max(now, Ordering::Relaxed);
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        Sampler {
            pid,
            peak,
            overall,
            stop,
        }
    }

    fn now(&self) -> u64 {
        rss_bytes(self.pid)
    }

    fn reset(&self) -> u64 {
        let now = self.now();
        self.peak.store(now, Ordering::Relaxed);
        now
    }

    fn peak(&self) -> u64 {
        self.peak.load(Ordering::Relaxed).max(self.now())
    }
}

impl Drop for Sampler {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

struct Server {
    http: reqwest::Client,
    base: String,
    admin: String,
}

impl Server {
    fn url(&self, path: &str) -> String {
        format!("{}/api/v1{path}", self.base)
    }

    async fn login(&self, user: &str, password: &str, from: &str) -> u16 {
        self.http
            .post(self.url("/sessions"))
            .header("x-forwarded-for", from)
            .json(&json!({"username": user, "password": password}))
            .send()
            .await
            .unwrap()
            .status()
            .as_u16()
    }

    async fn microscope(&self, name: &str) -> String {
        let r: Value = self
            .http
            .post(self.url("/microscopes"))
            .bearer_auth(&self.admin)
            .json(&json!({"name": name}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let code = r["enrolment_code"].as_str().unwrap();
        let r: Value = self
            .http
            .post(self.url("/enrol"))
            .json(&json!({"code": code, "agent_version": "bench", "capabilities": {"objective": "100x-oil"}}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        r["token"].as_str().unwrap().to_owned()
    }

    /// Submits a `columns` × `rows` job for microscope `name`, claims it as `token`; (job id,
    /// attempt).
    async fn job(&self, name: &str, token: &str, columns: u32, rows: u32) -> (String, u32) {
        let spec = JobSpec {
            sample_id: "memory".into(),
            target: Target::Microscope(name.into()),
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
            save_policy: "all".parse().unwrap(),
            priority: 0,
            max_failed_sites_in_a_row: 3,
            sites: None,
        };
        let r: Value = self
            .http
            .post(self.url("/jobs"))
            .bearer_auth(&self.admin)
            .json(&SubmitJob {
                spec,
                idempotency_key: None,
                clinic: None,
            })
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let job = r["id"].as_str().unwrap().to_owned();
        let lease: Value = self
            .http
            .post(self.url("/claims"))
            .bearer_auth(token)
            .json(&json!({"wait_s": 1}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert_eq!(lease["job_id"], job.as_str(), "{lease}");
        (job, lease["attempt"].as_u64().unwrap() as u32)
    }

    /// Stores site `site` at (`x`, `y`) with `still` as its focused image; the stack's status.
    async fn site(
        &self,
        token: &str,
        (job, attempt): &(String, u32),
        site: u32,
        at: (i64, i64),
        still: &[u8],
    ) -> u16 {
        let images = vec![
            common::jpeg_like(&format!("{job}/{site}/0"), 2000),
            still.to_vec(),
            common::jpeg_like(&format!("{job}/{site}/2"), 2000),
        ];
        for bytes in &images {
            let sha = common::sha256_hex(bytes);
            let r = self
                .http
                .put(self.url(&format!("/jobs/{job}/blobs/{sha}?attempt={attempt}")))
                .bearer_auth(token)
                .body(bytes.clone())
                .send()
                .await
                .unwrap();
            assert!(r.status().is_success(), "{}", r.status());
        }
        let mut upload = common::stack_upload(*attempt, site, &images);
        (upload.x_steps, upload.y_steps) = at;
        self.http
            .post(self.url(&format!("/jobs/{job}/stacks")))
            .bearer_auth(token)
            .json(&upload)
            .send()
            .await
            .unwrap()
            .status()
            .as_u16()
    }

    async fn get(&self, path: String) -> (u16, usize) {
        let r = self
            .http
            .get(self.url(&path))
            .bearer_auth(&self.admin)
            .send()
            .await
            .unwrap();
        let status = r.status().as_u16();
        let bytes = r.bytes().await.map_or(0, |b| b.len());
        (status, bytes)
    }
}

/// A textured RGB still of `w` × `h` (cells of a smear's scale), encoded at OpenFlexure's quality.
fn still(seed: u32, w: u16, h: u16) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(usize::from(w) * usize::from(h) * 3);
    let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
    for y in 0..u32::from(h) {
        for x in 0..u32::from(w) {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let cell = (((x + seed * 37) / 23 + (y + seed * 11) / 19) % 3) as u8;
            let noise = (state % 24) as u8;
            rgb.extend_from_slice(&[170 + cell * 20 + noise, 120 + noise, 150 + cell * 10]);
        }
    }
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 85)
        .encode(&rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    out
}

fn snake(columns: u32, site: u32) -> (i64, i64) {
    let (row, k) = (site / columns, site % columns);
    let col = if row % 2 == 1 { columns - 1 - k } else { k };
    (i64::from(col) * 600, i64::from(row) * 450)
}

const MB: f64 = 1e6;

fn row(name: &str, before: u64, peak: u64, after: u64, note: &str) {
    println!(
        "{name:<44} before {:>7.1} MB  peak {:>7.1} MB  after {:>7.1} MB  (+{:.1} MB)  {note}",
        before as f64 / MB,
        peak as f64 / MB,
        after as f64 / MB,
        after.saturating_sub(before) as f64 / MB,
    );
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let bin = env!("CARGO_BIN_EXE_bloodscan-server");
    let data = std::env::temp_dir().join(format!("bloodscan-memory-{}", uuid::Uuid::new_v4()));
    std::fs::create_dir_all(&data).unwrap();
    let added = support::run(
        bin,
        &data,
        &["user", "add", "ada", "--role", "admin"],
        PASSWORD,
    );
    assert!(added.status.success(), "{added:?}");
    let (mut child, base) = support::serve_with(
        bin,
        &data,
        &["--trusted-proxy", "127.0.0.1"],
        &[],
        Stdio::inherit(),
    );
    let sampler = Sampler::start(child.id());
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(64)
        .build()
        .unwrap();
    let mut server = Server {
        http,
        base,
        admin: String::new(),
    };
    let r: Value = server
        .http
        .post(server.url("/sessions"))
        .json(&json!({"username": "ada", "password": PASSWORD}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    server.admin = r["token"].as_str().unwrap().to_owned();
    println!(
        "server at start: {:.1} MB resident",
        sampler.now() as f64 / MB
    );

    // Logins: each from its own address, so every one is checked (no limit refuses it).
    let before = sampler.reset();
    for k in 0..40 {
        assert_eq!(
            server.login("ada", "wrong", &format!("10.0.{k}.1")).await,
            401
        );
    }
    row(
        "40 sequential wrong logins",
        before,
        sampler.peak(),
        sampler.now(),
        "target ≤ +50 MB",
    );
    let before = sampler.reset();
    let started = Instant::now();
    let statuses = futures_util::future::join_all((0..120).map(|k| {
        let s = &server;
        async move {
            s.login(&format!("nobody{k}"), "wrong", &format!("10.1.{k}.1"))
                .await
        }
    }))
    .await;
    let checked = statuses.iter().filter(|&&s| s == 401).count();
    row(
        "120 parallel wrong logins",
        before,
        sampler.peak(),
        sampler.now(),
        &format!(
            "target ≤ +100 MB; {checked} checked in {:.1} s",
            started.elapsed().as_secs_f64()
        ),
    );

    let token = server.microscope("m").await;
    // The finding: three fields of one 64 × 48 JPEG at (0, 0), (10, 10), (200000, 200000).
    let before = sampler.reset();
    let tiny = still(1, 64, 48);
    let attack = server.job("m", &token, 2, 2).await;
    let mut codes = Vec::new();
    for (i, at) in [(0, 0), (10, 10), (200_000, 200_000)]
        .into_iter()
        .enumerate()
    {
        codes.push(server.site(&token, &attack, i as u32, at, &tiny).await);
    }
    let (status, _) = server.get(format!("/jobs/{}/slide.dzi", attack.0)).await;
    row(
        "the slide attack (positions to 200,000 steps)",
        before,
        sampler.peak(),
        sampler.now(),
        &format!("stacks answered {codes:?}, slide.dzi {status}"),
    );

    // Ten different 10 × 10 slides of 832 × 624 stills, requested at once.
    let mut jobs = Vec::new();
    for j in 0..10u32 {
        // A microscope per job: the one holding a job is handed it again by every claim.
        let token = server.microscope(&format!("m{j}")).await;
        let job = server.job(&format!("m{j}"), &token, 10, 10).await;
        for site in 0..100 {
            let bytes = still(j * 1000 + site, 832, 624);
            assert_eq!(
                server
                    .site(&token, &job, site, snake(10, site), &bytes)
                    .await,
                201
            );
        }
        jobs.push(job.0);
    }
    let before = sampler.reset();
    let started = Instant::now();
    let answers = futures_util::future::join_all(
        jobs.iter()
            .map(|j| server.get(format!("/jobs/{j}/slide.json"))),
    )
    .await;
    let ok = answers.iter().filter(|a| a.0 == 200).count();
    row(
        "ten 10 × 10 slides (832 × 624) at once",
        before,
        sampler.peak(),
        sampler.now(),
        &format!(
            "{ok} built, {} answered 503, {:.1} s",
            answers.iter().filter(|a| a.0 == 503).count(),
            started.elapsed().as_secs_f64()
        ),
    );

    // Two 6 × 6 slides of full-size stills at once.
    let mut full = Vec::new();
    for j in 0..2u32 {
        let token = server.microscope(&format!("full{j}")).await;
        let job = server.job(&format!("full{j}"), &token, 6, 6).await;
        for site in 0..36 {
            let bytes = still(50_000 + j * 100 + site, 3280, 2464);
            assert_eq!(
                server
                    .site(&token, &job, site, snake(6, site), &bytes)
                    .await,
                201
            );
        }
        full.push(job.0);
    }
    let before = sampler.reset();
    let answers = futures_util::future::join_all(
        full.iter()
            .map(|j| server.get(format!("/jobs/{j}/slide.json"))),
    )
    .await;
    row(
        "two 6 × 6 slides (3280 × 2464) at once",
        before,
        sampler.peak(),
        sampler.now(),
        &format!(
            "answers {:?}",
            answers.iter().map(|a| a.0).collect::<Vec<_>>()
        ),
    );

    // First-time thumbnails of the 72 full-size stills, at once (as a review page asks).
    let mut stills = Vec::new();
    for j in &full {
        let r: Value = server
            .http
            .get(server.url(&format!("/jobs/{j}/stacks")))
            .bearer_auth(&server.admin)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        for s in r.as_array().unwrap() {
            stills.push(s["images"][1].as_str().unwrap().to_owned());
        }
    }
    let before = sampler.reset();
    let thumbs = futures_util::future::join_all(stills.iter().map(|sha| {
        let s = &server;
        async move {
            s.http
                .get(format!("{}/thumbs/{sha}", s.base))
                .header("cookie", format!("bloodscan_session={}", s.admin))
                .send()
                .await
                .map_or(0, |r| r.status().as_u16())
        }
    }))
    .await;
    row(
        "72 first-time thumbnails of full-size stills",
        before,
        sampler.peak(),
        sampler.now(),
        &format!(
            "{} made, {} answered 503",
            thumbs.iter().filter(|&&s| s == 200).count(),
            thumbs.iter().filter(|&&s| s == 503).count()
        ),
    );

    // Eight downloads of one full-size scan's recording at once (made by the first).
    let (status, size) = server.get(format!("/jobs/{}/recording.rrd", full[0])).await;
    let before = sampler.reset();
    let downloads = futures_util::future::join_all(
        (0..8).map(|_| server.get(format!("/jobs/{}/recording.rrd", full[0]))),
    )
    .await;
    row(
        "eight downloads of one recording at once",
        before,
        sampler.peak(),
        sampler.now(),
        &format!(
            "{:.0} MB recording ({status}); answers {:?}",
            size as f64 / MB,
            downloads.iter().map(|d| d.0).collect::<Vec<_>>()
        ),
    );
    println!(
        "peak over the whole run: {:.1} MB resident (bound: 1,000 MB on the default settings)",
        sampler.overall.load(Ordering::Relaxed).max(sampler.now()) as f64 / MB
    );
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_dir_all(&data);
}
