//! Dependencies point inward: the pure crates never pull in I/O stacks, and no crate depends on
//! another crate's binary side.
// Helpers in an integration test may panic: a panic is a failed test.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use serde_json::Value;

/// Crates that must stay pure (no async runtime, web, database or recording stack).
const PURE: [&str; 2] = ["bloodscan-focus", "bloodscan-protocol"];
/// Anything doing I/O or async that the pure crates must not reach, even transitively.
const FORBIDDEN_IN_PURE: [&str; 7] = ["tokio", "axum", "sqlx", "rerun", "reqwest", "hyper", "mio"];

/// The host triple, so metadata resolves only the platform we build for (and needs no download).
fn host_triple() -> String {
    let out = Command::new("rustc")
        .arg("-vV")
        .output()
        .expect("rustc runs");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: ").map(str::to_string))
        .expect("rustc -vV names the host")
}

fn metadata() -> Value {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "metadata",
            "--format-version",
            "1",
            "--offline",
            "--filter-platform",
        ])
        .arg(host_triple())
        // This checkout's, even if the binary was built from another (shared target dir).
        .current_dir(
            std::env::var_os("CARGO_MANIFEST_DIR")
                .unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()),
        )
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("cargo metadata prints JSON")
}

/// Package name → names of its normal (non-dev) dependencies, resolved.
fn graph(meta: &Value) -> (BTreeMap<String, String>, BTreeMap<String, Vec<String>>) {
    let names: BTreeMap<String, String> = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap().to_string(),
                p["name"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let mut deps = BTreeMap::new();
    for node in meta["resolve"]["nodes"].as_array().unwrap() {
        let id = node["id"].as_str().unwrap().to_string();
        let normal: Vec<String> = node["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k["kind"].is_null())
            })
            .map(|d| d["pkg"].as_str().unwrap().to_string())
            .collect();
        deps.insert(id, normal);
    }
    (names, deps)
}

fn transitive(
    start: &str,
    names: &BTreeMap<String, String>,
    deps: &BTreeMap<String, Vec<String>>,
) -> BTreeSet<String> {
    let start_id = names
        .iter()
        .find(|(_, n)| *n == start)
        .map(|(id, _)| id.clone())
        .unwrap();
    let mut seen = BTreeSet::new();
    let mut stack = vec![start_id];
    while let Some(id) = stack.pop() {
        for d in deps.get(&id).into_iter().flatten() {
            if seen.insert(d.clone()) {
                stack.push(d.clone());
            }
        }
    }
    seen.iter().map(|id| names[id].clone()).collect()
}

#[test]
fn pure_crates_reach_no_io_stack() {
    let meta = metadata();
    let (names, deps) = graph(&meta);
    for krate in PURE {
        let reach = transitive(krate, &names, &deps);
        let bad: Vec<&String> = reach
            .iter()
            .filter(|n| {
                FORBIDDEN_IN_PURE
                    .iter()
                    .any(|f| n.as_str() == *f || n.starts_with(&format!("{f}-")))
            })
            .collect();
        assert!(bad.is_empty(), "{krate} depends on {bad:?}");
        assert!(
            !reach.contains("bloodscan-agent") && !reach.contains("bloodscan-server"),
            "{krate} depends outward: {reach:?}"
        );
    }
}

#[test]
fn server_and_agent_do_not_depend_on_each_other() {
    let meta = metadata();
    let (names, deps) = graph(&meta);
    assert!(!transitive("bloodscan-server", &names, &deps).contains("bloodscan-agent"));
    assert!(!transitive("bloodscan-agent", &names, &deps).contains("bloodscan-server"));
}

#[test]
fn rerun_is_used_by_one_workspace_crate_only() {
    let meta = metadata();
    let (names, deps) = graph(&meta);
    // Ids of workspace members and the names of the packages each depends on directly.
    let direct: Vec<&String> = meta["workspace_members"]
        .as_array()
        .unwrap()
        .iter()
        .map(|id| id.as_str().unwrap())
        .filter(|id| {
            deps.get(*id)
                .is_some_and(|d| d.iter().any(|dep| names[dep] == "rerun"))
        })
        .map(|id| &names[id])
        .collect();
    assert_eq!(
        direct,
        vec!["bloodscan-recording"],
        "rerun must stay in one crate"
    );
}
