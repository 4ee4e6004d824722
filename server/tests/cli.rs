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
