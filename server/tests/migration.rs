//! The clinic migration on databases the previous release made (`fixtures/release-2026-12-24.*`,
//! written by that release's own binaries: the demo's two scans on SQLite, a simulated agent's
//! scan on PostgreSQL, a reviewer's mark, a queued scan and live sessions on both). Today's
//! server opens each, moves everything into the clinic `default`, and nobody notices: the same
//! sessions work, each person may do what they could, and nothing stored is lost.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::sync::Arc;
use std::time::Duration;

use bloodscan_server::clock::ManualClock;
use bloodscan_server::{DatabaseConfig, ServerConfig};
use common::{fresh_dir, test_database};
use serde_json::{Value, json};

/// A time within the fixtures' sessions (opened at about 1_798_133_000_000, for 12 hours).
const NOW_MS: i64 = 1_798_140_000_000;

/// The sessions the release opened: the reviewer's and the coordinator's.
fn tokens(engine: &str) -> (String, String) {
    let text = include_str!("fixtures/release-2026-12-24.tokens");
    let line = text
        .lines()
        .find(|l| l.starts_with(engine))
        .expect("a line per engine");
    let mut words = line.split_whitespace().skip(1).map(str::to_owned);
    (words.next().unwrap(), words.next().unwrap())
}

async fn serve(config: ServerConfig) -> bloodscan_server::RunningServer {
    let clock = Arc::new(ManualClock::new(NOW_MS));
    bloodscan_server::start_with_clock(config, clock)
        .await
        .expect("today's server opens the release's database")
}

/// The release's images (the same three on both engines) and its store mark, laid out as its
/// data directory held them.
fn blobs_into(data_dir: &std::path::Path, engine: &str) {
    let from = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/release-2026-12-24-blobs"
    ));
    let to = data_dir.join("blobs");
    for entry in walk(from) {
        let name = entry.strip_prefix(from).unwrap();
        if name.to_string_lossy().starts_with("STORE_ID") {
            continue;
        }
        std::fs::create_dir_all(to.join(name).parent().unwrap()).unwrap();
        std::fs::copy(&entry, to.join(name)).unwrap();
    }
    std::fs::copy(from.join(format!("STORE_ID.{engine}")), to.join("STORE_ID")).unwrap();
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            files.extend(walk(&path));
        } else {
            files.push(path);
        }
    }
    files
}

fn config(data_dir: std::path::PathBuf) -> ServerConfig {
    let mut config = ServerConfig::new(data_dir);
    config.listen = "127.0.0.1:0".parse().unwrap();
    config.reap_every = Duration::from_secs(3600);
    config
}

#[tokio::test]
async fn a_sqlite_database_of_the_last_release_moves_into_one_default_clinic() {
    let dir = fresh_dir("migrate-sqlite");
    std::fs::copy(
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/release-2026-12-24.sqlite3"
        ),
        dir.join("bloodscan.sqlite3"),
    )
    .unwrap();
    blobs_into(&dir, "sqlite");
    let server = serve(config(dir)).await;
    let (reviewer, coordinator) = tokens("sqlite");
    let seen = nothing_changes_for_its_users(
        &format!("http://{}", server.addr),
        &reviewer,
        &coordinator,
        &["DEMO-001", "DEMO-002", "QUEUED-1"],
        3,
    )
    .await;
    eprintln!("sqlite: {seen}");
}

#[tokio::test]
async fn a_postgres_database_of_the_last_release_moves_into_one_default_clinic() {
    let Some(DatabaseConfig::Postgres(pg)) = test_database("migrate") else {
        return;
    };
    let schema = pg.schema.clone().unwrap();
    // The release's schema, dumped by pg_dump, loaded under this case's own name.
    let dump = include_str!("fixtures/release-2026-12-24.postgres.sql")
        .replace("bloodscan_release_fixture", &schema);
    let mut conn = <sqlx::PgConnection as sqlx::Connection>::connect(&pg.url)
        .await
        .unwrap();
    // Our own fixture with only the schema's name changed: nothing from outside.
    sqlx::raw_sql(sqlx::AssertSqlSafe(dump))
        .execute(&mut conn)
        .await
        .unwrap();
    drop(conn);
    let dir = fresh_dir("migrate-postgres");
    blobs_into(&dir, "postgres");
    let mut config = config(dir);
    config.database = DatabaseConfig::Postgres(pg);
    let server = serve(config).await;
    let (reviewer, coordinator) = tokens("postgres");
    let seen = nothing_changes_for_its_users(
        &format!("http://{}", server.addr),
        &reviewer,
        &coordinator,
        &["PG-DONE-1", "PG-QUEUED-1"],
        2,
    )
    .await;
    eprintln!("postgres: {seen}");
}

/// What each person of the release's server finds after the migration: their sessions, their
/// rights, every scan and mark, all in the clinic `default`. A summary of what was checked.
async fn nothing_changes_for_its_users(
    base: &str,
    reviewer: &str,
    coordinator: &str,
    samples: &[&str],
    microscopes: u32,
) -> String {
    let http = reqwest::Client::new();
    let get = |token: &str, path: &str| {
        http.get(format!("{base}/api/v1{path}"))
            .bearer_auth(token)
            .send()
    };
    // The reviewer's session from before still works, and lists every scan in `default`.
    let r = get(reviewer, "/jobs").await.unwrap();
    assert_eq!(r.status(), 200, "the release's session still works");
    let jobs: Vec<Value> = r.json().await.unwrap();
    let mut found: Vec<&str> = jobs
        .iter()
        .map(|j| j["spec"]["sample_id"].as_str().unwrap())
        .collect();
    found.sort_unstable();
    assert_eq!(found, samples);
    assert!(jobs.iter().all(|j| j["clinic"] == "default"), "{jobs:?}");
    // The mark set before is there, and the reviewer may still mark and not cancel.
    let marked: Vec<&Value> = jobs
        .iter()
        .filter(|j| j["review_status"] == "in_review")
        .collect();
    assert_eq!(marked.len(), 1, "one scan was in review");
    let marked_id = marked[0]["id"].as_str().unwrap();
    let review: Value = get(reviewer, &format!("/jobs/{marked_id}/review"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(review["marks"][0]["mark"], "out_of_focus", "{review}");
    // Its image is there, byte for byte.
    let stacks: Vec<Value> = get(reviewer, &format!("/jobs/{marked_id}/stacks"))
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let image = stacks[0]["images"][0].as_str().unwrap().to_owned();
    let bytes = get(reviewer, &format!("/blobs/{image}"))
        .await
        .unwrap()
        .bytes()
        .await
        .unwrap();
    assert_eq!(bloodscan_server::hash::sha256_hex(&bytes), image);
    let r = http
        .put(format!("{base}/api/v1/jobs/{marked_id}/stacks/0/mark"))
        .bearer_auth(reviewer)
        .json(&json!({"mark": "in_focus"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let queued = jobs.iter().find(|j| j["state"] == "queued").unwrap();
    let queued_id = queued["id"].as_str().unwrap();
    let r = http
        .post(format!("{base}/api/v1/jobs/{queued_id}/cancel"))
        .bearer_auth(reviewer)
        .json(&json!({}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 403, "a reviewer still cannot cancel");
    // The coordinator submits without naming a clinic, as before.
    let submit = json!({"spec": queued["spec"].clone()});
    let r = http
        .post(format!("{base}/api/v1/jobs"))
        .bearer_auth(coordinator)
        .json(&submit)
        .send()
        .await
        .unwrap();
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, 201, "{body}");
    assert_eq!(body["clinic"], "default");
    // The admin logs in with the release's password and finds one clinic holding everything.
    let session: Value = http
        .post(format!("{base}/api/v1/sessions"))
        .json(&json!({"username": "demo", "password": "giemsa stained smear"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(session["role"], "admin", "{session}");
    let admin = session["token"].as_str().unwrap();
    let clinics: Value = get(admin, "/clinics").await.unwrap().json().await.unwrap();
    assert_eq!(
        clinics,
        json!([{
            "name": "default",
            "microscopes": microscopes,
            "people": 2,
            "jobs": samples.len() + 1,
        }])
    );
    let fleet: Vec<Value> = get(reviewer, "/microscopes")
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(fleet.len(), microscopes as usize);
    assert!(fleet.iter().all(|m| m["clinic"] == "default"), "{fleet:?}");
    // A fresh login says the reviewer's role and where it holds.
    let session: Value = http
        .post(format!("{base}/api/v1/sessions"))
        .json(&json!({"username": "rita", "password": "a reviewer password here"}))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(session["role"], "reviewer");
    assert_eq!(
        session["clinics"],
        json!([{"clinic": "default", "role": "reviewer"}])
    );
    format!(
        "{} scans, {microscopes} microscopes, 1 mark, 2 sessions kept; reviewer and coordinator rights held",
        samples.len()
    )
}
