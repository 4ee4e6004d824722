//! `/metrics` as Prometheus reads it: the content type says OpenMetrics, and the OpenMetrics
//! parser of Prometheus's own Python client (PyPI, installed by `.ci/run`) reads every family
//! with the type the server declares.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::Write;
use std::process::{Command, Stdio};

use common::*;

/// The Python of the API tools' virtual environment (`tests/schemathesis/requirements.txt`).
fn api_tools_python() -> std::path::PathBuf {
    let venv = std::env::var_os("BLOODSCAN_SCHEMATHESIS_VENV")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::PathBuf::from(std::env::var_os("HOME").expect("HOME is set"))
                .join(".cache/bloodscan-venv-schemathesis")
        });
    let python = venv.join("bin/python");
    assert!(
        python.exists(),
        "{} is missing: run .ci/run, or make that virtual environment from tests/schemathesis/requirements.txt",
        python.display()
    );
    python
}

/// Families and their types as `prometheus_client`'s OpenMetrics parser reads `text`.
fn parse_openmetrics(text: &str) -> serde_json::Value {
    let mut child = Command::new(api_tools_python())
        .args([
            "-c",
            "import json, sys\n\
             from prometheus_client.openmetrics.parser import text_string_to_metric_families\n\
             families = {f.name: {'type': f.type, 'samples': len(f.samples)}\n\
                         for f in text_string_to_metric_families(sys.stdin.read())}\n\
             print(json.dumps(families))",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "Prometheus's OpenMetrics parser refused /metrics: {}\n{text}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// `/metrics` as an anonymous scraper reads it.
async fn metrics_text(t: &TestServer) -> String {
    t.http
        .get(format!("{}/metrics", t.base))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

#[tokio::test]
async fn prometheus_reads_every_family_with_its_declared_type() {
    let t = start("metrics-openmetrics").await;
    // Traffic, so the histogram and the counters have samples.
    let m = t.microscope("m", "100x-oil").await;
    t.submit(&spec(1, 1)).await;
    let lease = t.claim(&m).await.unwrap();
    t.upload_site(&m, &lease, 0).await;
    t.get(Some(&t.reviewer), "/jobs").await;
    let r = t
        .http
        .get(format!("{}/metrics", t.base))
        .send()
        .await
        .unwrap();
    let content_type = r.headers()["content-type"].to_str().unwrap().to_owned();
    assert!(
        content_type.starts_with("application/openmetrics-text; version=1.0.0"),
        "{content_type}"
    );
    let text = r.text().await.unwrap();
    let families = parse_openmetrics(&text);
    let families = families.as_object().unwrap();
    for (name, kind) in [
        ("bloodscan_stacks_stored", "counter"),
        ("bloodscan_blobs_stored", "counter"),
        ("bloodscan_stored_bytes", "counter"),
        ("bloodscan_db_transactions", "counter"),
        ("bloodscan_db_commits", "counter"),
        ("bloodscan_jobs", "gauge"),
        ("bloodscan_active_leases", "gauge"),
        ("bloodscan_http_request_duration_seconds", "histogram"),
    ] {
        assert_eq!(families[name]["type"], kind, "{name} in {families:?}");
        assert!(families[name]["samples"].as_u64().unwrap() > 0, "{name}");
    }
    // Nothing the server declares is left for Prometheus to guess.
    for (name, family) in families {
        assert_ne!(family["type"], "unknown", "{name}");
    }
}

#[tokio::test]
async fn the_alerts_series_say_what_the_fleet_and_queue_are_doing() {
    let t = start("metrics-fleet").await;
    let m = t.microscope("m", "100x-oil").await;
    t.microscope("silent", "100x-oil").await;
    let job = t.submit(&spec(2, 1)).await;
    t.submit(&spec(1, 1)).await;
    // Both were heard from at enrolment; then only `m`, 60 s later, and 40 s pass.
    let lease = t.claim(&m).await.unwrap();
    assert_eq!(lease.job_id, job);
    t.clock.advance_ms(60_000);
    assert_eq!(t.heartbeat(&m, &job, lease.attempt).await.status, 200);
    t.clock.advance_ms(40_000);
    let text = metrics_text(&t).await;
    for line in [
        "bloodscan_microscopes{status=\"online\",clinic=\"default\"} 1",
        "bloodscan_microscopes{status=\"offline\",clinic=\"default\"} 1",
        "bloodscan_microscopes{status=\"revoked\",clinic=\"default\"} 0",
        // The second job has waited the 100 s the clock moved.
        "bloodscan_oldest_queued_job_age_seconds 100.0",
    ] {
        assert!(text.contains(line), "{line} not in\n{text}");
    }
    // Stacks are counted by outcome, which the focus-quality alert divides, and by warning.
    let before = metrics_text(&t).await;
    assert!(
        before.contains("bloodscan_stacks_warned_total 0"),
        "exported at zero before the first"
    );
    // Every outcome too, so the first failure is an increase `increase()` sees.
    for outcome in [
        "accepted",
        "unverified",
        "failsafe_tripped",
        "failed",
        "no_sample",
    ] {
        let line = format!("bloodscan_stacks_stored_total{{outcome=\"{outcome}\"}} 0");
        assert!(before.contains(&line), "{line} not in\n{before}");
    }
    // Only a warning counts as one: a note on what the procedure chose does not.
    let text = store_site(&t, &m, &job, lease.attempt, 0, |d| {
        d.outcome = bloodscan_protocol::StackOutcome::Unverified;
        d.notes = vec!["judged by the binned Laplacian".into()];
    })
    .await;
    assert!(
        text.contains("bloodscan_stacks_stored_total{outcome=\"unverified\"} 1"),
        "{text}"
    );
    assert!(text.contains("bloodscan_stacks_warned_total 0"), "{text}");
    let text = store_site(&t, &m, &job, lease.attempt, 1, |d| {
        d.warnings = vec!["no centred stack after 3 restarts".into()];
    })
    .await;
    assert!(text.contains("bloodscan_stacks_warned_total 1"), "{text}");
    // Reviewers' marks against the machine, per clinic: every verdict at zero first.
    for line in [
        "bloodscan_review_marks{clinic=\"default\",verdict=\"missed\"} 0",
        "bloodscan_review_marks{clinic=\"default\",verdict=\"false_alarm\"} 0",
    ] {
        assert!(text.contains(line), "{line} not in\n{text}");
    }
    // Site 1 was accepted (with a warning, so flagged) and site 0 unverified: a reviewer finds
    // both in focus, two false alarms; then marks site 0 blurred after all.
    for site in [0, 1] {
        let r = t
            .put(
                Some(&t.reviewer),
                &format!("/jobs/{job}/stacks/{site}/mark"),
                &serde_json::json!({"mark": "in_focus"}),
            )
            .await;
        assert_eq!(r.status, 200, "{}", r.body);
    }
    let text = metrics_text(&t).await;
    assert!(
        text.contains("bloodscan_review_marks{clinic=\"default\",verdict=\"false_alarm\"} 2"),
        "{text}"
    );
    let r = t
        .put(
            Some(&t.reviewer),
            &format!("/jobs/{job}/stacks/0/mark"),
            &serde_json::json!({"mark": "out_of_focus"}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.body["status"], "in_review", "{}", r.body);
    let text = metrics_text(&t).await;
    for line in [
        "bloodscan_review_marks{clinic=\"default\",verdict=\"false_alarm\"} 1",
        "bloodscan_review_marks{clinic=\"default\",verdict=\"agreed\"} 1",
    ] {
        assert!(text.contains(line), "{line} not in\n{text}");
    }
}

/// Stores site `site` of `job` with its diagnostics as `edit` leaves them; returns `/metrics`.
async fn store_site(
    t: &TestServer,
    microscope: &str,
    job: &str,
    attempt: u32,
    site: u32,
    edit: impl FnOnce(&mut bloodscan_protocol::StackDiagnostics),
) -> String {
    let images = site_images(job, site);
    for bytes in &images {
        t.put_blob(microscope, job, attempt, bytes.clone()).await;
    }
    let mut upload = stack_upload(attempt, site, &images);
    edit(&mut upload.diagnostics);
    let r = t
        .post(
            Some(microscope),
            &format!("/jobs/{job}/stacks"),
            &serde_json::to_value(&upload).unwrap(),
        )
        .await;
    assert_eq!(r.status, 201, "{}", r.body);
    metrics_text(t).await
}

#[tokio::test]
async fn a_metrics_token_closes_the_endpoint_to_everyone_else() {
    let token = "a scrape token of some length";
    let t = start_with("metrics-token", |c| c.metrics_token = Some(token.into())).await;
    let url = format!("{}/metrics", t.base);
    let open = t.http.get(&url).send().await.unwrap();
    assert_eq!(open.status(), 401);
    let wrong = t.http.get(&url).bearer_auth("guess").send().await.unwrap();
    assert_eq!(wrong.status(), 401);
    // A user's session is not the scrape token either.
    let user = t
        .http
        .get(&url)
        .bearer_auth(&t.reviewer)
        .send()
        .await
        .unwrap();
    assert_eq!(user.status(), 401);
    let scrape = t.http.get(&url).bearer_auth(token).send().await.unwrap();
    assert_eq!(scrape.status(), 200);
    assert!(scrape.text().await.unwrap().ends_with("# EOF\n"));
}

/// Every `expr` of a Grafana dashboard's panels.
fn dashboard_exprs(dashboard: &serde_json::Value) -> Vec<String> {
    dashboard["panels"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|p| p["targets"].as_array().cloned().unwrap_or_default())
        .map(|t| t["expr"].as_str().unwrap().to_owned())
        .collect()
}

#[tokio::test]
async fn the_grafana_dashboard_asks_prometheus_only_for_what_the_server_exports() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../deploy/grafana/bloodscan.json"
    );
    let dashboard: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let exprs = dashboard_exprs(&dashboard);
    assert!(exprs.len() >= 8, "{exprs:?}");
    // The clinic variable lists the clinics /metrics names, and every panel over a series that
    // carries the label follows it.
    let variables = dashboard["templating"]["list"].as_array().unwrap();
    let clinic = variables
        .iter()
        .find(|v| v["name"] == "clinic")
        .expect("a clinic variable");
    assert_eq!(clinic["definition"], "label_values(bloodscan_jobs, clinic)");
    for expr in &exprs {
        for series in [
            "bloodscan_jobs",
            "bloodscan_microscopes",
            "bloodscan_review_marks",
        ] {
            let uses = expr.matches(series).count();
            assert_eq!(
                expr.matches(&format!("{series}{{")).count(),
                uses,
                "{expr}: {series} without a selector"
            );
            if uses > 0 {
                assert_eq!(expr.matches("clinic=~\"$clinic\"").count(), uses, "{expr}");
            }
        }
    }

    // Each series a panel names is one /metrics serves (a histogram's as `_bucket`), after a
    // little traffic: a stack stored, requests timed.
    let t = start("metrics-dashboard").await;
    let m = t.microscope("m", "100x-oil").await;
    t.submit(&spec(1, 1)).await;
    let lease = t.claim(&m).await.unwrap();
    t.upload_site(&m, &lease, 0).await;
    let text = metrics_text(&t).await;
    let served: std::collections::BTreeSet<&str> = text
        .lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| l.split(['{', ' ']).next())
        .collect();
    for expr in &exprs {
        let names = expr
            .split(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .filter(|w| w.starts_with("bloodscan_"));
        for name in names {
            // A family is declared by its base name; its samples carry the type's suffix.
            let family = ["_total", "_bucket", "_count", "_sum"]
                .iter()
                .find_map(|suffix| name.strip_suffix(suffix))
                .unwrap_or(name);
            let declared = text.contains(&format!("# TYPE {family} "));
            assert!(
                served.contains(name) || declared,
                "the dashboard asks for {name}, which /metrics does not serve ({expr}):\n{text}"
            );
        }
    }

    // Each expression is PromQL Prometheus's own parser accepts: promtool checks them as the
    // expressions of recording rules.
    let rules = fresh_dir("dashboard-rules").join("dashboard.rules.yml");
    let mut yaml = String::from("groups:\n  - name: dashboard\n    rules:\n");
    for (i, expr) in exprs.iter().enumerate() {
        let quoted = serde_json::to_string(expr).unwrap();
        yaml.push_str(&format!(
            "      - record: dashboard:panel_{i}\n        expr: {quoted}\n"
        ));
    }
    std::fs::write(&rules, yaml).unwrap();
    let checked = match Command::new("promtool")
        .arg("check")
        .arg("rules")
        .arg(&rules)
        .output()
    {
        Ok(out) => out,
        Err(e) => {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI checks the dashboard with promtool (.ci/run installs it): {e}"
            );
            eprintln!("skipped the PromQL check: no promtool ({e})");
            return;
        }
    };
    assert!(
        checked.status.success(),
        "promtool refused a panel's expression:\n{}{}",
        String::from_utf8_lossy(&checked.stdout),
        String::from_utf8_lossy(&checked.stderr)
    );
}
