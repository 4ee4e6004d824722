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
        let outward = [
            "bloodscan-microscope",
            "bloodscan-sim",
            "bloodscan-agent",
            "bloodscan-server",
        ];
        assert!(
            outward.iter().all(|o| !reach.contains(*o)),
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

/// The crates of one `cargo tree` of `package` with `args`, normal and build dependencies only.
fn tree(package: &str, args: &[&str]) -> BTreeSet<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args([
            "tree",
            "--offline",
            "--locked",
            "-e",
            "normal,build",
            "--prefix",
            "none",
        ])
        .args(["--format", "{p}", "--target"])
        .arg(host_triple())
        .args(["-p", package])
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo tree runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next())
        .map(str::to_string)
        .collect()
}

#[test]
fn the_device_build_of_the_agent_links_no_simulator() {
    let device = tree("bloodscan-agent", &["--no-default-features"]);
    assert!(device.contains("bloodscan-microscope"), "{device:?}");
    assert!(
        !device.contains("bloodscan-sim"),
        "the device build links the simulator"
    );
    // The development build does have it, so the check above is not vacuous.
    assert!(tree("bloodscan-agent", &[]).contains("bloodscan-sim"));
}

#[test]
fn the_microscope_crate_knows_neither_the_simulator_nor_the_agent() {
    let meta = metadata();
    let (names, deps) = graph(&meta);
    let reach = transitive("bloodscan-microscope", &names, &deps);
    for outward in [
        "bloodscan-sim",
        "bloodscan-agent",
        "bloodscan-server",
        "bloodscan-recording",
    ] {
        assert!(
            !reach.contains(outward),
            "bloodscan-microscope depends on {outward}"
        );
    }
    assert!(!transitive("bloodscan-sim", &names, &deps).contains("bloodscan-agent"));
}

/// Every `.rs` file under `dir`, recursively, sorted.
fn rust_files(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

fn workspace_root() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

#[test]
fn the_procedures_and_the_link_never_name_the_simulator() {
    let root = workspace_root();
    let mut offenders = Vec::new();
    for dir in ["microscope/src/procedures", "agent/src/link"] {
        for file in rust_files(&root.join(dir)) {
            let text = std::fs::read_to_string(&file).unwrap();
            for (n, line) in text.lines().enumerate() {
                let code = line.split("//").next().unwrap_or("");
                if code.contains("bloodscan_sim") || code.contains("crate::sim") {
                    offenders.push(format!("{}:{}: {}", file.display(), n + 1, line.trim()));
                }
            }
        }
    }
    assert!(offenders.is_empty(), "{offenders:#?}");
}

/// The module paths of one crate's `src/`: `a`, `a::b` for `a/b.rs` or `a/b/mod.rs`
/// (the crate root and binaries' `main.rs` count as `main`).
fn modules(src: &std::path::Path) -> Vec<String> {
    rust_files(src)
        .iter()
        .filter_map(|file| {
            let rel = file.strip_prefix(src).ok()?.with_extension("");
            let parts: Vec<String> = rel
                .iter()
                .map(|p| p.to_string_lossy().into_owned())
                .filter(|p| p != "mod")
                .collect();
            match parts.as_slice() {
                [only] if only == "lib" => None,
                _ => Some(parts.join("::")),
            }
        })
        .collect()
}

#[test]
fn architecture_md_lists_every_module_of_every_crate() {
    let root = workspace_root();
    let doc = std::fs::read_to_string(root.join("ARCHITECTURE.md")).unwrap();
    let meta = metadata();
    let mut missing = Vec::new();
    for id in meta["workspace_members"].as_array().unwrap() {
        let package = meta["packages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["id"] == *id)
            .unwrap();
        let name = package["name"].as_str().unwrap();
        let manifest = std::path::Path::new(package["manifest_path"].as_str().unwrap());
        let src = manifest.parent().unwrap().join("src");
        // The crate's own section (`### `name``, to the next heading), then each of its
        // modules in backticks within that section.
        let heading = format!("### `{name}`");
        let Some(start) = doc.find(&heading) else {
            missing.push(format!("{name} (no `{heading}` section)"));
            continue;
        };
        let body = &doc[start + heading.len()..];
        let end = body
            .match_indices("\n#")
            .map(|(i, _)| i)
            .next()
            .unwrap_or(body.len());
        let section = &body[..end];
        if !src.is_dir() {
            continue;
        }
        for module in modules(&src) {
            if !section.contains(&format!("`{module}`")) {
                missing.push(format!("{name}: {module}"));
            }
        }
    }
    assert!(missing.is_empty(), "not in ARCHITECTURE.md: {missing:#?}");
}

/// Code lines of a Rust file: comments and doc comments dropped, `#[cfg(test)]` modules kept
/// (a test that imports upward is as much a tie as code that does).
fn code_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(n, line)| (n + 1, line.split("//").next().unwrap_or("")))
}

/// The server's top-level module a file belongs to (`jobs` for `jobs/fence.rs`), or `None` for
/// the crate root and the binary.
fn server_module(src: &std::path::Path, file: &std::path::Path) -> Option<String> {
    let rel = file.strip_prefix(src).ok()?;
    let first = rel.iter().next()?.to_string_lossy().into_owned();
    let name = first.strip_suffix(".rs").unwrap_or(&first).to_owned();
    (name != "lib" && name != "main").then_some(name)
}

/// The top-level server modules a line names through `crate::` (`crate::jobs::…`,
/// `crate::{api, web}`); names re-exported at the root map to the module that defines them.
fn crate_references(line: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let root_items = [
        ("AppState", "state"),
        ("ServerConfig", "state"),
        ("StartError", "state"),
    ];
    let mut out = BTreeSet::new();
    let mut rest = line;
    while let Some(at) = rest.find("crate::") {
        rest = &rest[at + "crate::".len()..];
        let names: Vec<&str> = if let Some(group) = rest.strip_prefix('{') {
            let end = group.find('}').unwrap_or(group.len());
            group[..end]
                .split(',')
                .map(|n| n.trim().split("::").next().unwrap_or("").trim())
                .collect()
        } else {
            let end = rest
                .find(|c: char| !(c.is_alphanumeric() || c == '_'))
                .unwrap_or(rest.len());
            vec![&rest[..end]]
        };
        for name in names {
            if modules.contains(name) {
                out.insert(name.to_owned());
            } else if let Some((_, m)) = root_items.iter().find(|(item, _)| *item == name) {
                out.insert((*m).to_owned());
            }
        }
    }
    out
}

/// The server's module graph: top-level module → the top-level modules it names.
fn server_graph() -> BTreeMap<String, BTreeSet<String>> {
    let src = workspace_root().join("server/src");
    let files = rust_files(&src);
    let modules: BTreeSet<String> = files
        .iter()
        .filter_map(|f| server_module(&src, f))
        .collect();
    let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for file in &files {
        let Some(module) = server_module(&src, file) else {
            continue;
        };
        let text = std::fs::read_to_string(file).unwrap();
        let entry = graph.entry(module.clone()).or_default();
        for (_, line) in code_lines(&text) {
            for target in crate_references(line, &modules) {
                if target != module {
                    entry.insert(target);
                }
            }
        }
    }
    graph
}

/// The server's layers, top down, as ARCHITECTURE.md's server section lists them, and the layers
/// each may import (besides its own, without circles). Review and the engines stand side by side
/// over the domain: reviewers' work reads the domain's interfaces, and only the wiring names an
/// engine.
const SERVER_LAYERS: [(&str, &[&str], &[&str]); 7] = [
    (
        "edge",
        &["app", "serve"],
        &["http", "wiring", "review", "engines", "domain", "base"],
    ),
    (
        "http",
        &["api", "web", "http", "auth"],
        &["wiring", "review", "domain", "base"],
    ),
    // The edge's `AppState`, which the handlers take as their state: it opens the engines, so
    // nothing above it need name one.
    (
        "wiring",
        &["state"],
        &["review", "engines", "domain", "base"],
    ),
    ("review", &["review"], &["domain", "base"]),
    ("engines", &["storage"], &["domain", "base"]),
    (
        "domain",
        &[
            "jobs",
            "accounts",
            "admin",
            "credentials",
            "ratelimit",
            "validate",
            "sweep",
        ],
        &["base"],
    ),
    (
        "base",
        &["clock", "hash", "jpeg", "disk", "gates", "metrics"],
        &[],
    ),
];

/// Words no code of the review, domain or base layers may contain: an HTTP framework, a SQL
/// driver, or a path into the layers above or beside them.
const BELOW_HTTP_FORBIDS: [&str; 8] = [
    "axum",
    "sqlx",
    "crate::http",
    "crate::api",
    "crate::web",
    "crate::storage",
    "crate::state",
    "AppState",
];

fn layer_of(module: &str) -> Option<&'static str> {
    SERVER_LAYERS
        .iter()
        .find(|(_, modules, _)| modules.contains(&module))
        .map(|(name, _, _)| *name)
}

/// Every import of `graph` that goes to a layer its module's layer may not import, and every
/// module that belongs to no layer.
fn layer_violations(graph: &BTreeMap<String, BTreeSet<String>>) -> Vec<String> {
    let mut out = Vec::new();
    for (module, targets) in graph {
        let Some(layer) = layer_of(module) else {
            out.push(format!("{module} is in no layer of SERVER_LAYERS"));
            continue;
        };
        let allowed = SERVER_LAYERS
            .iter()
            .find(|(name, _, _)| *name == layer)
            .map(|(_, _, allowed)| *allowed)
            .unwrap_or_default();
        for target in targets {
            let Some(target_layer) = layer_of(target) else {
                continue;
            };
            if target_layer != layer && !allowed.contains(&target_layer) {
                out.push(format!(
                    "{module} ({layer}) imports {target} ({target_layer})"
                ));
            }
        }
    }
    out
}

/// The lines of `text` (a file of a layer below HTTP) that name what such a layer may not.
fn forbidden_words(text: &str) -> Vec<(usize, String)> {
    code_lines(text)
        .filter(|(_, line)| BELOW_HTTP_FORBIDS.iter().any(|w| line.contains(w)))
        .map(|(n, line)| (n, line.trim().to_owned()))
        .collect()
}

#[test]
fn server_modules_import_only_the_layers_below_them() {
    let graph = server_graph();
    let violations = layer_violations(&graph);
    assert!(violations.is_empty(), "{violations:#?}");
    // Below HTTP, not even a word of it: no framework, no driver, no path upward.
    let src = workspace_root().join("server/src");
    let mut offenders = Vec::new();
    for file in rust_files(&src) {
        let Some(module) = server_module(&src, &file) else {
            continue;
        };
        if !matches!(layer_of(&module), Some("review" | "domain" | "base")) {
            continue;
        }
        let text = std::fs::read_to_string(&file).unwrap();
        for (n, line) in forbidden_words(&text) {
            offenders.push(format!("{}:{n}: {line}", file.display()));
        }
    }
    assert!(offenders.is_empty(), "{offenders:#?}");
    // The review layer exists and holds what reviewers see.
    assert!(graph.contains_key("review"), "{graph:?}");
    assert!(graph["review"].contains("jobs"), "{:?}", graph["review"]);
}

#[test]
fn the_layer_check_catches_a_domain_module_reaching_up_or_sideways() {
    let graph = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (from, to) in edges {
            g.entry((*from).into()).or_default().insert((*to).into());
        }
        g
    };
    // Allowed: HTTP over review over the domain over the base.
    assert!(
        layer_violations(&graph(&[
            ("api", "review"),
            ("review", "jobs"),
            ("jobs", "clock")
        ]))
        .is_empty()
    );
    for bad in [
        ("jobs", "storage"),
        ("jobs", "http"),
        ("review", "storage"),
        ("review", "state"),
        ("api", "storage"),
        ("metrics", "jobs"),
    ] {
        assert_eq!(layer_violations(&graph(&[bad])).len(), 1, "{bad:?} passed");
    }
    assert_eq!(layer_violations(&graph(&[("newthing", "jobs")])).len(), 1);
    assert_eq!(
        forbidden_words("use axum::Router;\n// axum in a comment\n").len(),
        1
    );
    assert_eq!(forbidden_words("use crate::storage::sqlite::Db;").len(), 1);
    assert!(forbidden_words("use crate::jobs::JobStore;").is_empty());
}

#[test]
fn the_pages_never_import_the_api() {
    let graph = server_graph();
    assert!(
        graph.contains_key("web") && graph.contains_key("api"),
        "{graph:?}"
    );
    assert!(!graph["web"].contains("api"), "web imports api");
    // The check can fail: the API does name the layers below it.
    assert!(graph["api"].contains("http") && graph["api"].contains("auth"));
}

#[test]
fn server_modules_import_in_one_direction() {
    let graph = server_graph();
    // Depth-first search for a cycle, reporting its path.
    fn visit(
        node: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|p| p == node) {
            let mut cycle = path[at..].to_vec();
            cycle.push(node.to_owned());
            return Some(cycle);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_owned());
        for next in graph.get(node).into_iter().flatten() {
            if let Some(cycle) = visit(next, graph, path, done) {
                return Some(cycle);
            }
        }
        path.pop();
        done.insert(node.to_owned());
        None
    }
    let mut done = BTreeSet::new();
    for node in graph.keys() {
        let cycle = visit(node, &graph, &mut Vec::new(), &mut done);
        assert!(
            cycle.is_none(),
            "server modules import in a circle: {cycle:?}"
        );
    }
    // The engines implement the domain's interfaces; the domain never names an engine.
    assert!(graph["storage"].contains("jobs"), "{:?}", graph["storage"]);
    assert!(!graph["jobs"].contains("storage"));
}
