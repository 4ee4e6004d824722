//! The agent's own cost during a scan: spool write and upload per stack against the modelled
//! stack time (target ≤ 5 %), and the agent process's peak resident memory (target ≤ 100 MB);
//! then the time to make that scan's Rerun recording (target ≤ 10 s for 10 × 10 × 9).
//!
//! `cargo bench -p bloodscan-tests --bench agent_run` (add `-- --quick` for a 3 × 3 scan).
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

#[path = "../tests/e2e/harness.rs"]
mod harness;

use std::time::Duration;

use harness::{AgentProcess, Fleet, Verdict};

fn field(line: &str, key: &str) -> Option<f64> {
    let start = line.find(&format!("{key}="))? + key.len() + 1;
    line[start..].split_whitespace().next()?.parse().ok()
}

fn peak_rss_mb(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick") || !args.iter().any(|a| a == "--bench");
    let n = if quick { 3 } else { 10 };
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let fleet = Fleet::start("bench-agent", |_| {}).await;
        let job = fleet.submit_with(n, n, "all").await;
        let agent = AgentProcess::spawn(&fleet.microscope("m").await);
        let started = std::time::Instant::now();
        fleet
            .wait_for(&job, Duration::from_secs(3600), |v| v["state"] == "succeeded")
            .await;
        let wall_s = started.elapsed().as_secs_f64();
        let rss = peak_rss_mb(agent.child.id());
        assert_eq!(fleet.check(&job, n * n, 9).await, Verdict::all_once(n * n));
        let log = agent.log();
        let (mut spool_ms, mut upload_ms, mut modelled_s) = (Vec::new(), Vec::new(), Vec::new());
        for line in log.lines() {
            if line.contains("site spooled") {
                spool_ms.extend(field(line, "spool_ms"));
                modelled_s.extend(field(line, "modelled_s"));
            } else if line.contains("site uploaded") {
                upload_ms.extend(field(line, "upload_ms"));
            }
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let overhead_ms = mean(&spool_ms) + mean(&upload_ms);
        let modelled_ms = mean(&modelled_s) * 1000.0;
        println!(
            "{n}×{n} scan, 9 stills of 832×624 kept per site: spool {:.1} ms + upload {:.1} ms per stack = {:.3} % of the modelled {:.1} s stack (target ≤ 5 %)",
            mean(&spool_ms),
            mean(&upload_ms),
            100.0 * overhead_ms / modelled_ms,
            modelled_ms / 1000.0
        );
        println!("agent peak resident memory {rss:.0} MB (target ≤ 100 MB); wall {wall_s:.1} s for {} sites", n * n);

        // The scan's Rerun recording through the API: cold (thumbnails made) and rebuilt with
        // the thumbnails cached (the recording file itself removed between the two).
        let url = format!("{}/api/v1/jobs/{job}/recording.rrd", fleet.base);
        let mut times = Vec::new();
        let mut size_bytes = 0;
        for _ in 0..2 {
            let t = std::time::Instant::now();
            let r = fleet.http.get(&url).bearer_auth(&fleet.token).send().await.unwrap();
            assert_eq!(r.status(), 200);
            size_bytes = r.bytes().await.unwrap().len();
            times.push(t.elapsed().as_secs_f64());
            for entry in std::fs::read_dir(fleet.dir.join("server/recordings")).unwrap() {
                std::fs::remove_file(entry.unwrap().path()).unwrap();
            }
        }
        println!(
            "{n}×{n}×9 scan's Rerun recording: {:.2} s cold, {:.2} s with thumbnails cached (target ≤ 10 s: {:.2}×), {:.1} MB",
            times[0],
            times[1],
            times[0] / 10.0,
            size_bytes as f64 / 1e6
        );
    });
}
