//! The admin command line on a live server's data directory.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
#[path = "support/serve.rs"]
mod support;

use std::path::Path;
use std::process::{Output, Stdio};

use common::fresh_dir;
use serde_json::json;

const BIN: &str = env!("CARGO_BIN_EXE_bloodscan-server");

fn run(data: &Path, args: &[&str], stdin: &str) -> Output {
    support::run(BIN, data, args, stdin)
}

#[tokio::test]
async fn user_revoke_ends_a_users_sessions_on_a_running_server() {
    let data = fresh_dir("cli-revoke");
    let added = run(
        &data,
        &["user", "add", "cora", "--role", "coordinator"],
        "a long password\n",
    );
    assert!(added.status.success());
    let (mut server, base) = support::serve(BIN, &data, Stdio::null());
    let http = reqwest::Client::new();
    let login = http
        .post(format!("{base}/api/v1/sessions"))
        .json(&json!({"username": "cora", "password": "a long password"}))
        .send()
        .await
        .unwrap();
    let token = login.json::<serde_json::Value>().await.unwrap()["token"]
        .as_str()
        .unwrap()
        .to_owned();
    let jobs = |token: String| {
        let http = http.clone();
        let url = format!("{base}/api/v1/jobs");
        async move {
            http.get(url)
                .bearer_auth(token)
                .send()
                .await
                .unwrap()
                .status()
        }
    };
    assert_eq!(jobs(token.clone()).await, 200);

    let revoked = run(&data, &["user", "revoke", "cora"], "");
    assert!(revoked.status.success());
    assert_eq!(
        String::from_utf8_lossy(&revoked.stdout).trim(),
        "revoked 1 session(s) of cora"
    );
    assert_eq!(jobs(token).await, 401, "the revoked token still works");

    // An unknown user: a non-zero exit and one line that says so.
    let unknown = run(&data, &["user", "revoke", "nobody"], "");
    assert!(!unknown.status.success());
    let stderr = String::from_utf8_lossy(&unknown.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("nobody"), "{stderr}");
    server.kill().unwrap();
    server.wait().unwrap();
}

#[test]
fn an_empty_password_is_named_as_missing_and_last_contact_is_shown_for_people() {
    let data = fresh_dir("cli-people");
    let added = run(&data, &["user", "add", "ada", "--role", "admin"], "");
    assert!(!added.status.success());
    let stderr = String::from_utf8_lossy(&added.stderr);
    assert!(stderr.contains("no password on standard input"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");

    let listed = run(&data, &["microscope", "add", "clinic-3"], "");
    assert!(listed.status.success());
    let listed = run(&data, &["microscope", "list"], "");
    let stdout = String::from_utf8_lossy(&listed.stdout);
    let mut lines = stdout.lines();
    assert_eq!(
        lines.next(),
        Some("name\tstatus\tobjective\tagent_version\tlast_seen")
    );
    let row: Vec<&str> = lines.next().unwrap().split('\t').collect();
    assert_eq!((row[0], row[4]), ("clinic-3", "never"), "{stdout}");
}

#[tokio::test]
async fn a_microscope_heard_from_is_listed_with_the_time_and_how_long_ago() {
    let data = fresh_dir("cli-seen");
    let added = run(&data, &["microscope", "add", "clinic-4"], "");
    assert!(added.status.success());
    let code = String::from_utf8_lossy(&added.stdout).trim().to_owned();
    let (mut server, base) = support::serve(BIN, &data, Stdio::null());
    let enrolled = reqwest::Client::new()
        .post(format!("{base}/api/v1/enrol"))
        .json(&json!({"code": code, "agent_version": "test", "capabilities": {"objective": "100x-oil"}}))
        .send()
        .await
        .unwrap();
    assert!(enrolled.status().is_success(), "{}", enrolled.status());
    server.kill().unwrap();
    server.wait().unwrap();
    let listed = run(&data, &["microscope", "list"], "");
    let stdout = String::from_utf8_lossy(&listed.stdout);
    let row: Vec<&str> = stdout.lines().nth(1).unwrap().split('\t').collect();
    // e.g. "Fri, 18 Dec 2026 19:40:00 GMT (0 s ago)"
    assert!(
        row[4].contains(" GMT (") && row[4].ends_with(" s ago)"),
        "{stdout}"
    );
}

#[test]
fn a_host_name_to_listen_on_is_refused_with_the_address_to_use() {
    let data = fresh_dir("cli-listen");
    let out = run(&data, &["serve", "--listen", "localhost:18180"], "");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("127.0.0.1:18180"), "{stderr}");
    // The same from the config file.
    let config = data.join("server.toml");
    std::fs::write(&config, "listen = \"localhost:18181\"\n").unwrap();
    let out = run(&data, &["serve", "--config", config.to_str().unwrap()], "");
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("127.0.0.1:18181"), "{stderr}");
}
