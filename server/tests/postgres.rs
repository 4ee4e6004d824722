//! The whole server on PostgreSQL (`--database-url`): people log in, microscopes enrol, and a
//! scan goes from submission to success through the API, with nothing kept in SQLite; two
//! servers on one database share sessions and the queue.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use bloodscan_server::DatabaseConfig;
use bloodscan_server::storage::postgres::PgConfig;
use common::*;

const POSTGRES_URL: &str = "BLOODSCAN_TEST_POSTGRES_URL";

/// A fresh schema on the test server, or None (with the skip said) where none runs.
fn database(label: &str) -> Option<DatabaseConfig> {
    let Ok(url) = std::env::var(POSTGRES_URL) else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI runs the PostgreSQL tests: set {POSTGRES_URL} (scripts/postgres starts a server)"
        );
        eprintln!("skipped: {POSTGRES_URL} is not set");
        return None;
    };
    let mut config = PgConfig::new(&url);
    config.schema = Some(format!("{label}_{}", uuid::Uuid::new_v4().simple()));
    Some(DatabaseConfig::Postgres(config))
}

#[tokio::test]
async fn a_scan_runs_from_submission_to_success_on_postgres() {
    let Some(database) = database("server") else {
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
    let quality = bloodscan_server::quality::quality(&t.server.state)
        .await
        .unwrap();
    let scans = &quality["m1"];
    assert_eq!((scans.len(), scans[0].sites), (1, 2), "{scans:?}");
    assert!(scans[0].restarts_per_site.is_finite(), "{scans:?}");
}

#[tokio::test]
async fn two_servers_on_one_database_share_sessions_and_the_queue() {
    let Some(database) = database("replicas") else {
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
    let Some(database) = database("wakeups") else {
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
