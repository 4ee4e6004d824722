//! The whole server on PostgreSQL (`--database-url`): people log in, microscopes enrol, and a
//! scan goes from submission to success through the API, with nothing kept in SQLite; two
//! servers on one database share sessions and the queue.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
#[path = "support/load.rs"]
mod load;

use bloodscan_server::DatabaseConfig;
use bloodscan_server::storage::postgres::PgConfig;
use common::*;

#[tokio::test]
async fn a_scan_runs_from_submission_to_success_on_postgres() {
    let Some(database) = test_database("server") else {
        return;
    };
    let t = start_with("pg-server", |c| c.database = database).await;
    assert!(t.server.state.db.is_none(), "no SQLite database opened");
    assert!(
        !t.server
            .state
            .config
            .data_dir
            .join("bloodscan.sqlite3")
            .exists()
    );
    let token = t.microscope("m1", "100x-oil").await;
    let job = t.submit(&spec(2, 1)).await;
    let lease = t.claim(&token).await.unwrap();
    assert_eq!(lease.job_id, job);
    for site in 0..2 {
        let r = t.upload_site(&token, &lease, site).await;
        assert!(r.status.is_success(), "{}", r.body);
    }
    let r = t.complete(&token, &job, lease.attempt, "succeeded").await;
    assert!(r.status.is_success(), "{}", r.body);
    let r = t.get(Some(&t.reviewer), &format!("/jobs/{job}")).await;
    assert_eq!(r.body["state"], "succeeded", "{}", r.body);
    let r = t.get(Some(&t.admin), "/microscopes").await;
    assert_eq!(r.body[0]["name"], "m1", "{}", r.body);
    assert_eq!(r.body[0]["status"], "active");
    // The fleet's focus quality reads the stacks' JSON in PostgreSQL's own dialect.
    let quality = t
        .server
        .state
        .review
        .quality(bloodscan_server::jobs::Scope::ALL)
        .await
        .unwrap();
    let scans = &quality["m1"];
    assert_eq!((scans.len(), scans[0].sites), (1, 2), "{scans:?}");
    assert!(scans[0].restarts_per_site.is_finite(), "{scans:?}");
}

#[tokio::test]
async fn two_servers_on_one_database_share_sessions_and_the_queue() {
    let Some(database) = test_database("replicas") else {
        return;
    };
    let a = start_with("pg-replica-a", |c| c.database = database.clone()).await;
    // The second replica: its own data directory, the same database (users exist already).
    let mut config = bloodscan_server::ServerConfig::new(fresh_dir("pg-replica-b"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.database = database;
    let b = bloodscan_server::start(config).await.unwrap();
    let b_url = |path: &str| format!("http://{}/api/v1{path}", b.addr);
    // A session opened on one replica works on the other.
    let r = a
        .http
        .get(b_url("/jobs"))
        .bearer_auth(&a.reviewer)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // A job submitted on one is claimed through the other.
    let token = a.microscope("m1", "100x-oil").await;
    let job = a.submit(&spec(1, 1)).await;
    let r = a
        .http
        .post(b_url("/claims"))
        .bearer_auth(&token)
        .json(&serde_json::json!({"wait_s": 0}))
        .send()
        .await
        .unwrap();
    let status = r.status();
    let body: serde_json::Value = r.json().await.unwrap_or_default();
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["job_id"], job.as_str(), "{body}");
    // Logging out on one ends the session on both.
    let r = a
        .http
        .delete(b_url("/sessions/current"))
        .bearer_auth(&a.reviewer)
        .send()
        .await
        .unwrap();
    assert!(r.status().is_success());
    let r = a.get(Some(&a.reviewer), "/jobs").await;
    assert_eq!(r.status, 401, "{}", r.body);
    b.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_long_poll_on_one_server_is_woken_by_a_submission_on_another() {
    let Some(database) = test_database("wakeups") else {
        return;
    };
    let a = start_with("pg-wake-a", |c| c.database = database.clone()).await;
    let mut config = bloodscan_server::ServerConfig::new(fresh_dir("pg-wake-b"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.database = database;
    let b = bloodscan_server::start(config).await.unwrap();
    let token = a.microscope("m1", "100x-oil").await;
    // The microscope long-polls server B for as long as the API allows (30 s).
    let poll = {
        let (http, url, token) = (
            a.http.clone(),
            format!("http://{}/api/v1/claims", b.addr),
            token.clone(),
        );
        tokio::spawn(async move {
            let r = http
                .post(url)
                .bearer_auth(token)
                .json(&serde_json::json!({"wait_s": bloodscan_server::api::MAX_WAIT_S}))
                .send()
                .await
                .unwrap();
            (
                r.status(),
                r.json::<serde_json::Value>().await.unwrap_or_default(),
            )
        })
    };
    // Once it waits there, a coordinator submits on server A.
    for _ in 0..2000 {
        if b.state.queue.waiting() > 0 || poll.is_finished() {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    assert_eq!(b.state.queue.waiting(), 1, "the claimer waits on B");
    let job = a.submit(&spec(1, 1)).await;
    // Without a word from A, B would answer 204 when the 30 s are up.
    let (status, body) = tokio::time::timeout(std::time::Duration::from_secs(20), poll)
        .await
        .expect("B's claimer was woken, not left to its poll's end")
        .unwrap();
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["job_id"], job.as_str(), "{body}");
    b.stop().await.unwrap();
}

#[tokio::test]
async fn an_unreachable_database_stops_the_start_and_says_where_without_the_password() {
    // A loopback port nothing listens on.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let url = format!("postgres://bloodscan:hunter2-secret@127.0.0.1:{port}/bloodscan");
    let mut config = bloodscan_server::ServerConfig::new(fresh_dir("pg-unreachable"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.database = DatabaseConfig::Postgres(PgConfig::new(&url));
    let e = bloodscan_server::start(config)
        .await
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains(&format!("127.0.0.1:{port}")), "{e}");
    assert!(
        !e.contains("hunter2"),
        "the password stays out of messages: {e}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn agents_killed_at_random_under_load_lose_duplicate_and_fence_through_nothing() {
    let Some((servers, fleet)) = load::two_replicas("load", 3_000).await else {
        return;
    };
    let plan = load::LoadPlan {
        agents: 40,
        jobs: 120,
        sites: 2,
        kill_chance: 0.15,
        restart_share: 0.5,
        seed: 7,
        limit: std::time::Duration::from_secs(120),
    };
    let report = load::run(fleet, plan).await;
    eprintln!("{report:?}");
    assert!(report.unfinished.is_empty(), "{:?}", report.unfinished);
    assert_eq!(
        (
            report.succeeded,
            report.lost,
            report.duplicated,
            report.fenced_through
        ),
        (120, 0, 0, 0),
        "{report:?}"
    );
    // The faults happened and the fence held: without them this test would prove nothing.
    assert!(report.kills >= 5, "{report:?}");
    assert!(report.fenced_refused >= 5, "{report:?}");
    assert_eq!(report.fenced_other, 0, "{report:?}");
    for server in servers {
        server.stop().await.unwrap();
    }
}

/// A cluster of the test's own (the shared one must not stop under the other tests), stopped
/// and removed when dropped.
struct OwnCluster {
    url: String,
    dir: String,
}

impl OwnCluster {
    const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/postgres");

    fn script(args: &[&str]) -> String {
        let out = std::process::Command::new(Self::SCRIPT)
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "scripts/postgres {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    }

    fn start() -> OwnCluster {
        let line = Self::script(&["start"]);
        let (url, dir) = line.trim().split_once(' ').unwrap();
        OwnCluster {
            url: url.to_owned(),
            dir: dir.to_owned(),
        }
    }

    fn pause(&self) {
        Self::script(&["pause", &self.dir]);
    }

    fn resume(&self) {
        Self::script(&["resume", &self.dir]);
    }
}

impl Drop for OwnCluster {
    fn drop(&mut self) {
        let _ = std::process::Command::new(Self::SCRIPT)
            .args(["stop", &self.dir])
            .status();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_lost_mid_scan_answers_503_and_the_scan_resumes_when_it_returns() {
    // Where the shared test server runs, PostgreSQL is installed and the test makes its own.
    if test_database("outage").is_none() {
        return;
    }
    let cluster = OwnCluster::start();
    let t = start_with("pg-outage", |c| {
        c.database = DatabaseConfig::Postgres(PgConfig::new(&cluster.url));
    })
    .await;
    let token = t.microscope("m1", "100x-oil").await;
    let job = t.submit(&spec(2, 1)).await;
    let lease = t.claim(&token).await.unwrap();
    let r = t.upload_site(&token, &lease, 0).await;
    assert!(r.status.is_success(), "{}", r.body);

    cluster.pause();
    // The agent's writes are refused as retryable (it keeps its spool); so are people's reads.
    let r = t.upload_site(&token, &lease, 1).await;
    assert_eq!(r.status, 503, "{}", r.body);
    assert_eq!(r.body["error"], "unavailable", "{}", r.body);
    assert!(
        r.body["message"].as_str().unwrap().contains("try again"),
        "{}",
        r.body
    );
    let r = t.heartbeat(&token, &job, lease.attempt).await;
    assert_eq!(r.status, 503, "{}", r.body);
    let r = t.get(Some(&t.reviewer), &format!("/jobs/{job}")).await;
    assert_eq!(r.status, 503, "{}", r.body);
    // Each 503 comes within the pool's one-second wait, not after sqlx's reconnection attempts,
    // and says when to come back.
    let asked = std::time::Instant::now();
    let r = t
        .http
        .get(t.url(&format!("/jobs/{job}")))
        .bearer_auth(&t.reviewer)
        .send()
        .await
        .unwrap();
    let waited = asked.elapsed();
    assert_eq!(r.status(), 503);
    assert!(r.headers().contains_key("retry-after"), "{:?}", r.headers());
    assert!(
        waited < bloodscan_server::storage::postgres::ACQUIRE_TIMEOUT * 3,
        "the 503 took {waited:?}"
    );

    cluster.resume();
    // The same attempt goes on: the pool reconnects, nothing acknowledged was lost.
    let r = t.heartbeat(&token, &job, lease.attempt).await;
    assert!(r.status.is_success(), "{}", r.body);
    let r = t.upload_site(&token, &lease, 1).await;
    assert!(r.status.is_success(), "{}", r.body);
    let r = t.complete(&token, &job, lease.attempt, "succeeded").await;
    assert!(r.status.is_success(), "{}", r.body);
    let r = t
        .get(Some(&t.reviewer), &format!("/jobs/{job}/stacks"))
        .await;
    let sites: Vec<u64> = r
        .body
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["site_index"].as_u64().unwrap())
        .collect();
    assert_eq!(sites, [0, 1], "{}", r.body);
    let r = t.get(Some(&t.reviewer), &format!("/jobs/{job}")).await;
    assert_eq!(r.body["state"], "succeeded", "{}", r.body);
}

#[tokio::test]
async fn failed_logins_spread_over_two_servers_meet_one_limit() {
    let Some(database) = test_database("logins") else {
        return;
    };
    let a = start_with("pg-logins-a", |c| c.database = database.clone()).await;
    let mut config = bloodscan_server::ServerConfig::new(fresh_dir("pg-logins-b"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.database = database;
    // One clock for both, as NTP gives real replicas.
    let b = bloodscan_server::start_with_clock(config, a.clock.clone())
        .await
        .unwrap();
    let b_base = format!("http://{}", b.addr);
    let login = |base: &str, user: &str, password: &str| {
        let request = a
            .http
            .post(format!("{base}/api/v1/sessions"))
            .json(&serde_json::json!({"username": user, "password": password}));
        async move { request.send().await.unwrap().status().as_u16() }
    };
    // Five wrong guesses, three on A and two on B: neither server alone has seen five.
    for base in [&a.base, &b_base, &a.base, &b_base, &a.base] {
        assert_eq!(login(base, "ada", "wrong guess").await, 401);
    }
    // The sixth is refused on either, before its password is checked.
    assert_eq!(login(&b_base, "ada", PASSWORD).await, 429);
    assert_eq!(login(&a.base, "ada", PASSWORD).await, 429);

    // A success on one server clears the user's count on both.
    for _ in 0..4 {
        assert_eq!(login(&a.base, "cora", "wrong guess").await, 401);
    }
    assert_eq!(login(&b_base, "cora", PASSWORD).await, 200);
    for _ in 0..4 {
        assert_eq!(login(&b_base, "cora", "wrong guess").await, 401);
    }
    assert_eq!(login(&a.base, "cora", PASSWORD).await, 200);
    b.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_on_one_bucket_share_thumbnails_recordings_and_slides() {
    let (Some(database), Some(s3)) = (test_database("derived"), test_s3("derived")) else {
        return;
    };
    let tweak = |c: &mut bloodscan_server::ServerConfig| {
        c.database = database.clone();
        c.blobs = bloodscan_server::BlobsConfig::S3(s3.clone());
    };
    let a = start_with("pg-derived-a", tweak).await;
    let mut config = bloodscan_server::ServerConfig::new(fresh_dir("pg-derived-b"));
    config.listen = "127.0.0.1:0".parse().unwrap();
    tweak(&mut config);
    let b = bloodscan_server::start_with_clock(config, a.clock.clone())
        .await
        .unwrap();
    let token = a.microscope("m1", "100x-oil").await;
    let job = a.submit(&spec(2, 1)).await;
    let lease = a.claim(&token).await.unwrap();
    for site in 0..2 {
        let r = a.upload_site(&token, &lease, site).await;
        assert!(r.status.is_success(), "{}", r.body);
    }
    let r = a.complete(&token, &job, lease.attempt, "succeeded").await;
    assert!(r.status.is_success(), "{}", r.body);

    let download = |base: String| {
        let request = a
            .http
            .get(format!("{base}/api/v1/jobs/{job}/recording.rrd"))
            .bearer_auth(&a.reviewer);
        async move {
            let r = request.send().await.unwrap();
            assert!(r.status().is_success(), "{}", r.status());
            r.bytes().await.unwrap().to_vec()
        }
    };
    let made_on_a = download(a.base.clone()).await;
    // B hands out A's recording byte for byte (one made anew has its own recording id).
    let from_b = download(format!("http://{}", b.addr)).await;
    assert!(
        from_b == made_on_a,
        "B made its own recording ({} bytes; A's {})",
        from_b.len(),
        made_on_a.len()
    );
    // A thumbnail A makes (the review page's mosaic asks for them) goes into the bucket, and B
    // serves it from there.
    let cache = bloodscan_server::storage::objects::ObjectCache::beside(
        &bloodscan_server::storage::objects::ObjectBlobStore::s3(&s3).unwrap(),
    );
    let sha = sha256_hex(&site_images(&job, 0)[0]);
    let made = a.server.state.review.thumbnail(&sha).await.unwrap();
    let cached = bloodscan_server::jobs::SharedCache::get(
        &cache,
        &format!("thumbs/{}/{sha}.jpg", &sha[..2]),
    )
    .await
    .unwrap()
    .expect("A cached the thumbnail in the bucket");
    let on_b = b.state.review.thumbnail(&sha).await.unwrap();
    assert!(on_b == cached && cached == made, "B made its own thumbnail");
    for server in [&a.server.state, &b.state] {
        let thumbs = server.config.data_dir.join("thumbs");
        assert!(!thumbs.exists(), "no thumbnail under {}", thumbs.display());
    }
    // The whole slide A stitches goes into the bucket, and B copies it rather than stitching
    // its own: its slide.json, which records the build's own duration, is A's byte for byte.
    let get = |url: String| {
        let request = a.http.get(url).bearer_auth(&a.reviewer);
        async move {
            let r = request.send().await.unwrap();
            assert!(r.status().is_success(), "{}", r.status());
            r.bytes().await.unwrap().to_vec()
        }
    };
    let b_base = format!("http://{}", b.addr);
    let slide_on_a = get(format!("{}/api/v1/jobs/{job}/slide.json", a.base)).await;
    let slide_on_b = get(format!("{b_base}/api/v1/jobs/{job}/slide.json")).await;
    assert!(slide_on_a == slide_on_b, "B stitched its own slide");
    let tile = |base: &str| format!("{base}/api/v1/jobs/{job}/slide_files/0/0_0.jpg");
    assert_eq!(get(tile(&a.base)).await, get(tile(&b_base)).await);
    b.stop().await.unwrap();
}
