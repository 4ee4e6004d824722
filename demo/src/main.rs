//! `bloodscan-demo`: starts the server on SQLite with embedded defaults, enrols simulated
//! microscopes running the agent's real run loop over loopback HTTP, submits a scan for each, and
//! shows their progress; then keeps serving so the results can be looked at.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use bloodscan_agent::link::run::{AgentConfig, Backend, run};
use bloodscan_protocol::api::{Grid, JobSpec, JobState, StackSpec, SubmitJob, Target};
use bloodscan_server::ServerConfig;
use bloodscan_server::admin::NewRoles;
use bloodscan_server::auth::GlobalRole;
use bloodscan_server::jobs::Access;
use bloodscan_sim::SimMicroscope;
use bloodscan_sim::scenario::Scenario;
use bloodscan_sim::via::{self, Via};
use clap::Parser;

/// The server with simulated microscopes and a demo scan each.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// Where the database, images and agent spools go: wiped first if an earlier demo made it,
    /// refused if it holds anything else.
    #[arg(long, default_value = "demo-data")]
    dir: PathBuf,
    /// Address to serve on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: SocketAddr,
    /// Simulated microscopes.
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u32).range(1..=16))]
    microscopes: u32,
    /// Grid of each scan (N × N sites).
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=20))]
    grid: u32,
    /// Exit when the scans finish instead of serving until Ctrl-C.
    #[arg(long)]
    exit: bool,
    /// How the agents reach their simulated microscopes: direct (virtual time), or in real
    /// time through a backend and its device double: sangaboard, openflexure-v2 or
    /// openflexure-v3, optionally @SPEED (e.g. sangaboard@3).
    #[arg(long, default_value = "direct")]
    via: String,
}

/// Marks a folder as the demo's own, so a later run may wipe it.
const MARKER: &str = ".bloodscan-demo";

/// Empties `dir` for a new demo when an earlier demo made it (its marker is there); refuses a
/// folder that holds anything else rather than delete someone's files.
fn clear_demo_dir(dir: &std::path::Path) -> anyhow::Result<()> {
    let holds_anything = match std::fs::read_dir(dir) {
        Ok(mut entries) => entries.next().is_some(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => false,
        Err(e) => return Err(anyhow::anyhow!("--dir {}: {e}", dir.display())),
    };
    if holds_anything {
        if !dir.join(MARKER).exists() {
            anyhow::bail!(
                "--dir {} is not empty and no earlier demo made it (no {MARKER} in it): name a new or empty folder",
                dir.display()
            );
        }
        std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    std::fs::write(
        dir.join(MARKER),
        "made by bloodscan-demo; the next run wipes this folder\n",
    )
    .with_context(|| format!("marking {}", dir.display()))
}

fn main() -> anyhow::Result<()> {
    bloodscan_logging::init("warn,re_chunk=error");
    let args = Args::parse();
    tokio::runtime::Runtime::new()?.block_on(demo(args))
}

async fn demo(args: Args) -> anyhow::Result<()> {
    clear_demo_dir(&args.dir)?;
    let data_dir = args.dir.join("server");
    let mut config = ServerConfig::new(data_dir.clone());
    config.listen = args.listen;
    let server = bloodscan_server::start(config)
        .await
        .with_context(|| format!("starting the server on {}", args.listen))?;
    let base = format!("http://{}", server.addr);
    let state = server.state.clone();
    let clock = bloodscan_server::clock::SystemClock;
    bloodscan_server::admin::add_user(
        state.accounts.as_ref(),
        &clock,
        "demo",
        NewRoles::global(GlobalRole::Admin),
        "giemsa stained smear",
    )
    .await?;
    let user = Access::admin(1, "demo");

    let via: Via = args.via.parse()?;
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let mut agents = Vec::new();
    // Device doubles serve until the demo ends.
    let mut doubles = Vec::new();
    let mut jobs = Vec::new();
    for i in 1..=args.microscopes {
        let name = format!("sim-{i}");
        let enrolment =
            bloodscan_server::admin::add_microscope(state.accounts.as_ref(), &clock, &name, None)
                .await?;
        let agent = AgentConfig {
            server: bloodscan_agent::link::run::Servers(vec![base.clone()]),
            ca_file: None,
            state_dir: args.dir.join("agents").join(&name),
            enrolment_code: Some(enrolment.enrolment_code),
            objective: "100x-oil".into(),
            backend: match via {
                Via::Direct => Backend::Sim,
                via => {
                    // The same slide as the direct simulator's, so outcomes compare.
                    let microscope = SimMicroscope::new(Scenario::default_blood());
                    let served = via::serve(microscope, via)?;
                    let backend = Backend::from(served.device.clone());
                    doubles.push(served);
                    backend
                }
            },
            heartbeat_s: 5.0,
            poll_s: 5,
            min_free_mb: 100,
            exit_when_idle: false,
            rerun_connect: None,
        };
        agents.push(tokio::spawn(run(agent, stopped.clone())));
        let spec = JobSpec {
            sample_id: format!("DEMO-{i:03}"),
            target: Target::Microscope(name.clone()),
            grid: Grid {
                columns: args.grid,
                rows: args.grid,
                overlap: 0.4,
            },
            stack: StackSpec {
                images: 9,
                dz_steps: 10,
            },
            method: bloodscan_protocol::Method::Smart,
            save_policy: bloodscan_protocol::SavePolicy::Focused { plus_minus: 1 },
            priority: 0,
            max_failed_sites_in_a_row: bloodscan_protocol::DEFAULT_MAX_FAILED_SITES_IN_A_ROW,
            sites: None,
        };
        let (job, _) = state
            .queue
            .submit(
                &user,
                SubmitJob {
                    spec,
                    idempotency_key: None,
                    clinic: None,
                },
            )
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        jobs.push(job.id);
    }

    println!(
        "bloodscan demo: server on {base}, {} simulated microscopes",
        args.microscopes
    );
    let bars = indicatif::MultiProgress::new();
    let style =
        indicatif::ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} sites {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar());
    let progress: Vec<_> = jobs
        .iter()
        .enumerate()
        .map(|(i, _)| {
            let bar = bars.add(indicatif::ProgressBar::new(u64::from(
                args.grid * args.grid,
            )));
            bar.set_style(style.clone());
            bar.set_prefix(format!("sim-{}", i + 1));
            bar
        })
        .collect();
    loop {
        let mut all_final = true;
        for (job_id, bar) in jobs.iter().zip(&progress) {
            let job = state
                .queue
                .job(&user, job_id)
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            bar.set_position(u64::from(job.sites_done));
            bar.set_message(job.state.as_str().to_owned());
            all_final &= job.state.is_final();
        }
        if all_final {
            break;
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    for bar in &progress {
        bar.finish();
    }
    for job_id in &jobs {
        let job = state
            .queue
            .job(&user, job_id)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let verdict = if job.state == JobState::Succeeded {
            "ok"
        } else {
            "NOT ok"
        };
        println!(
            "  job {} ({}) on {}: {} — {}/{} sites stored [{verdict}]",
            job.id,
            job.spec.sample_id,
            job.microscope.as_deref().unwrap_or("?"),
            job.state.as_str(),
            job.sites_done,
            job.sites_total
        );
    }
    println!("\nWhere to look (log in as demo / giemsa stained smear):");
    println!("  web:     {base}/jobs (review each scan: mosaic, histogram, curves; {base}/fleet)");
    if let Some(first) = jobs.first() {
        println!("  a scan:  {base}/jobs/{first}");
    }
    println!("  API:     {base}/api/v1/openapi.json");
    for job_id in &jobs {
        match state.review.scan_recording(&user, job_id).await {
            Ok(made) => println!("  Rerun:   rerun {}", made.path.display()),
            Err(e) => println!("  Rerun:   the recording of {job_id} failed: {e}"),
        }
    }
    println!(
        "  jobs:    curl -s -H \"Authorization: Bearer $(curl -s -X POST -H 'content-type: application/json' -d '{{\"username\":\"demo\",\"password\":\"giemsa stained smear\"}}' {base}/api/v1/sessions | sed 's/.*\"token\":\"\\([^\"]*\\)\".*/\\1/')\" {base}/api/v1/jobs"
    );
    println!("  metrics: {base}/metrics");
    println!(
        "  files:   {} (SQLite database and content-addressed images)",
        data_dir.display()
    );
    if args.exit {
        let _ = stop.send(true);
        for agent in agents {
            let _ = agent.await;
        }
        server.stop().await?;
        return Ok(());
    }
    println!("\nServing until Ctrl-C.");
    tokio::signal::ctrl_c().await?;
    let _ = stop.send(true);
    server.stop().await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_an_earlier_demo_made_is_wiped_and_marked_again() {
        let dir = std::env::temp_dir().join(format!("bloodscan-demo-own-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        clear_demo_dir(&dir).unwrap();
        std::fs::write(dir.join("old.sqlite3"), "an earlier demo").unwrap();
        clear_demo_dir(&dir).unwrap();
        assert!(!dir.join("old.sqlite3").exists());
        assert!(dir.join(MARKER).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
