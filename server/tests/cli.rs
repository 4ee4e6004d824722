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

    let revoked = run(&data, &["user", "logout", "cora"], "");
    assert!(revoked.status.success());
    assert_eq!(
        String::from_utf8_lossy(&revoked.stdout).trim(),
        "ended 1 session(s) of cora"
    );
    assert_eq!(jobs(token).await, 401, "the revoked token still works");

    // An unknown user: a non-zero exit and one line that says so.
    let unknown = run(&data, &["user", "logout", "nobody"], "");
    assert!(!unknown.status.success());
    let stderr = String::from_utf8_lossy(&unknown.stderr);
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("nobody"), "{stderr}");
    server.kill().unwrap();
    server.wait().unwrap();
}

/// Clinics, roles and moves from the command line: each step one line, each mistake one line
/// and a failing exit.
#[tokio::test]
async fn clinics_people_and_microscopes_are_managed_from_the_command_line() {
    let data = fresh_dir("cli-clinics");
    let ok = |args: &[&str], stdin: &str| {
        let out = run(&data, args, stdin);
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        stdout
    };
    let refused = |args: &[&str], stdin: &str, says: &str| {
        let out = run(&data, args, stdin);
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success(), "{args:?} succeeded");
        assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
        assert!(stderr.contains(says), "{args:?}: {stderr}");
    };
    // One clinic: nothing to name, as before clinics.
    assert_eq!(
        ok(
            &["user", "add", "cora", "--role", "coordinator"],
            "a long password\n"
        )
        .trim(),
        "added cora: coordinator in default"
    );
    ok(&["clinic", "add", "north"], "");
    refused(&["clinic", "add", "north"], "", "exists");
    // Two: a clinic role must name its clinic, and an unknown one is named.
    refused(
        &["user", "add", "rita", "--role", "reviewer"],
        "a long password\n",
        "name one (default, north)",
    );
    refused(
        &[
            "user", "add", "rita", "--role", "reviewer", "--clinic", "south",
        ],
        "a long password\n",
        "no clinic named south",
    );
    refused(
        &[
            "user",
            "add",
            "pat",
            "--role",
            "programme",
            "--clinic",
            "north",
        ],
        "a long password\n",
        "takes no --clinic",
    );
    assert_eq!(
        ok(
            &[
                "user",
                "add",
                "nora",
                "--role",
                "coordinator",
                "--clinic",
                "north"
            ],
            "a long password\n"
        )
        .trim(),
        "added nora: coordinator in north"
    );
    ok(
        &["user", "add", "pat", "--role", "programme"],
        "a long password\n",
    );
    assert_eq!(
        ok(
            &[
                "user", "grant", "nora", "--role", "reviewer", "--clinic", "default"
            ],
            ""
        )
        .trim(),
        "nora: reviewer in default, coordinator in north"
    );
    refused(&["user", "revoke", "nora"], "", "name the role to revoke");
    ok(&["microscope", "add", "m-north", "--clinic", "north"], "");
    refused(&["microscope", "add", "m-where"], "", "name one");
    ok(
        &["microscope", "add", "m-default", "--clinic", "default"],
        "",
    );
    let moved = ok(
        &["microscope", "move", "m-default", "--clinic", "north"],
        "",
    );
    assert_eq!(moved.trim(), "moved m-default from default to north");
    refused(
        &["microscope", "move", "nothing", "--clinic", "north"],
        "",
        "no microscope named nothing",
    );
    ok(&["clinic", "rename", "north", "kisumu"], "");
    let listed = ok(&["clinic", "list"], "");
    assert_eq!(
        listed,
        "name\tmicroscopes\tpeople\tscans\ndefault\t0\t2\t0\nkisumu\t2\t1\t0\n"
    );
    // Revoking the last role ends the sessions of a server that is running.
    let (mut server, base) = support::serve(BIN, &data, Stdio::null());
    let http = reqwest::Client::new();
    let login = http
        .post(format!("{base}/api/v1/sessions"))
        .json(&json!({"username": "nora", "password": "a long password"}))
        .send()
        .await
        .unwrap();
    let session: serde_json::Value = login.json().await.unwrap();
    let token = session["token"].as_str().unwrap().to_owned();
    let status = |token: String| {
        let (http, url) = (http.clone(), format!("{base}/api/v1/jobs"));
        async move {
            http.get(url)
                .bearer_auth(token)
                .send()
                .await
                .unwrap()
                .status()
        }
    };
    assert_eq!(status(token.clone()).await, 200);
    assert_eq!(
        ok(&["user", "revoke", "nora", "--clinic", "kisumu"], "").trim(),
        "nora: reviewer in default"
    );
    assert_eq!(status(token.clone()).await, 200, "one role is left");
    let last = ok(&["user", "revoke", "nora", "--clinic", "default"], "");
    assert!(last.contains("no role left: ended 1 session(s)"), "{last}");
    assert_eq!(status(token).await, 401, "no role, no session");
    // And she cannot log in to nothing.
    let again = http
        .post(format!("{base}/api/v1/sessions"))
        .json(&json!({"username": "nora", "password": "a long password"}))
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), 403);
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
        Some("name\tclinic\tstatus\tobjective\tagent_version\tlast_seen")
    );
    let row: Vec<&str> = lines.next().unwrap().split('\t').collect();
    assert_eq!(
        (row[0], row[1], row[5]),
        ("clinic-3", "default", "never"),
        "{stdout}"
    );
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
        row[5].contains(" GMT (") && row[5].ends_with(" s ago)"),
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
