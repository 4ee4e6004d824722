//! kill -9 the server while stacks stream in, restart it: every acknowledged stack is intact,
//! no row points at a missing or corrupt blob, and no half-written blob exists.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
#[path = "support/serve.rs"]
mod support;

use std::path::Path;
use std::process::{Child, Stdio};
use std::sync::{Arc, Mutex};

use bloodscan_protocol::api::Lease;
use common::{fresh_dir, reply, sha256_hex, spec, stack_upload};
use serde_json::json;

const BIN: &str = env!("CARGO_BIN_EXE_bloodscan-server");

fn admin(data: &Path, args: &[&str], stdin: &str) -> String {
    let out = support::run(BIN, data, args, stdin);
    assert!(out.status.success(), "{args:?}");
    String::from_utf8(out.stdout).unwrap()
}

fn serve(data: &Path) -> (Child, String) {
    support::serve(BIN, data, Stdio::null())
}

/// Large enough that a kill lands mid-stream; distinct per site and image.
fn image(site: u32, i: u32) -> Vec<u8> {
    common::jpeg_like(&format!("{site}/{i}"), 300_000 + 1000 * i as usize)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn acknowledged_stacks_survive_kill_9() {
    let data = fresh_dir("crash");
    admin(
        &data,
        &["user", "add", "cora", "--role", "coordinator"],
        "a long password\n",
    );
    let code = admin(&data, &["microscope", "add", "m"], "");
    let (mut server, base) = serve(&data);
    let http = reqwest::Client::new();
    let api = |p: &str| format!("{base}/api/v1{p}");

    let r = reply(
        http.post(api("/enrol"))
            .json(&json!({"code": code.trim(), "agent_version": "t", "capabilities": {"objective": "100x-oil"}}))
            .send()
            .await
            .unwrap(),
    )
    .await;
    let token = r.body["token"].as_str().unwrap().to_owned();
    let r = reply(
        http.post(api("/sessions"))
            .json(&json!({"username": "cora", "password": "a long password"}))
            .send()
            .await
            .unwrap(),
    )
    .await;
    let user = r.body["token"].as_str().unwrap().to_owned();
    reply(
        http.post(api("/jobs"))
            .bearer_auth(&user)
            .json(&json!({"spec": spec(20, 10), "idempotency_key": null}))
            .send()
            .await
            .unwrap(),
    )
    .await;
    let r = reply(
        http.post(api("/claims"))
            .bearer_auth(&token)
            .json(&json!({}))
            .send()
            .await
            .unwrap(),
    )
    .await;
    let lease: Lease = serde_json::from_value(r.body).unwrap();

    // Four uploaders stream sites until the server dies under them.
    let acked: Arc<Mutex<Vec<u32>>> = Arc::default();
    let mut tasks = Vec::new();
    for worker in 0..4u32 {
        let (http, token, lease, acked, base) = (
            http.clone(),
            token.clone(),
            lease.clone(),
            acked.clone(),
            base.clone(),
        );
        tasks.push(tokio::spawn(async move {
            for site in (worker..200).step_by(4) {
                let images: Vec<Vec<u8>> = (0..3).map(|i| image(site, i)).collect();
                for bytes in &images {
                    let url = format!(
                        "{base}/api/v1/jobs/{}/blobs/{}?attempt={}",
                        lease.job_id,
                        sha256_hex(bytes),
                        lease.attempt
                    );
                    match http
                        .put(url)
                        .bearer_auth(&token)
                        .body(bytes.clone())
                        .send()
                        .await
                    {
                        Ok(r) if r.status().is_success() => {}
                        _ => return,
                    }
                }
                let upload = stack_upload(lease.attempt, site, &images);
                let url = format!("{base}/api/v1/jobs/{}/stacks", lease.job_id);
                match http
                    .post(url)
                    .bearer_auth(&token)
                    .json(&upload)
                    .send()
                    .await
                {
                    Ok(r) if r.status().is_success() => acked.lock().unwrap().push(site),
                    _ => return,
                }
            }
        }));
    }
    while acked.lock().unwrap().len() < 25 {
        tokio::time::sleep(std::time::Duration::from_millis(5)).await;
    }
    server.kill().unwrap(); // SIGKILL
    server.wait().unwrap();
    for task in tasks {
        task.await.unwrap();
    }
    let acked = acked.lock().unwrap().clone();
    assert!(acked.len() >= 25 && acked.len() < 200, "{}", acked.len());

    let (mut server, base) = serve(&data);
    let r = reply(
        http.post(format!("{base}/api/v1/sessions"))
            .json(&json!({"username": "cora", "password": "a long password"}))
            .send()
            .await
            .unwrap(),
    )
    .await;
    let user = r.body["token"].as_str().unwrap().to_owned();
    let stacks = reply(
        http.get(format!("{base}/api/v1/jobs/{}/stacks", lease.job_id))
            .bearer_auth(&user)
            .send()
            .await
            .unwrap(),
    )
    .await;
    let stacks = stacks.body.as_array().unwrap().clone();
    let stored: Vec<u32> = stacks
        .iter()
        .map(|s| s["site_index"].as_u64().unwrap() as u32)
        .collect();
    for site in &acked {
        assert!(stored.contains(site), "acknowledged site {site} lost");
    }
    // Every stored stack (acknowledged or not) is whole: three images, each readable and intact.
    for stack in &stacks {
        let site = stack["site_index"].as_u64().unwrap() as u32;
        let images = stack["images"].as_array().unwrap();
        assert_eq!(images.len(), 3, "site {site}");
        for (i, sha) in images.iter().enumerate() {
            let sha = sha.as_str().unwrap();
            assert_eq!(sha, sha256_hex(&image(site, i as u32)));
            let bytes = http
                .get(format!("{base}/api/v1/blobs/{sha}"))
                .bearer_auth(&user)
                .send()
                .await
                .unwrap()
                .bytes()
                .await
                .unwrap();
            assert_eq!(sha256_hex(&bytes), sha, "blob of site {site} corrupt");
        }
    }
    // No half-written blob: every file in the store hashes to its name; staging is empty.
    let mut files = 0;
    for shard in walk(&data.join("blobs")) {
        let name = shard.file_name().unwrap().to_str().unwrap().to_owned();
        // The store identity's mark sits beside the blobs.
        if name == bloodscan_server::storage::blobs::IDENTITY_FILE {
            continue;
        }
        assert_eq!(sha256_hex(&std::fs::read(&shard).unwrap()), name);
        files += 1;
    }
    assert!(files >= stacks.len() * 3);
    assert_eq!(std::fs::read_dir(data.join("staging")).unwrap().count(), 0);
    // And every blob row has its file.
    let db = bloodscan_server::storage::sqlite::Db::open(&data)
        .await
        .unwrap();
    let rows: Vec<(String,)> = sqlx::query_as("SELECT sha256 FROM blobs")
        .fetch_all(db.reader())
        .await
        .unwrap();
    for (sha,) in rows {
        assert!(
            walk(&data.join("blobs")).iter().any(|p| p.ends_with(&sha)),
            "row {sha} without file"
        );
    }
    let (dangling,): (i64,) = sqlx::query_as(
        "SELECT COUNT(*) FROM stack_images i LEFT JOIN blobs b ON b.sha256 = i.sha256 WHERE b.sha256 IS NULL",
    )
    .fetch_one(db.reader())
    .await
    .unwrap();
    assert_eq!(dangling, 0);
    server.kill().unwrap();
    server.wait().unwrap();
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            out.extend(walk(&path));
        } else {
            out.push(path);
        }
    }
    out
}
