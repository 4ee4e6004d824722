//! `bloodscan-agent`: the command line of the agent that runs on each microscope.

use std::path::PathBuf;
use std::process::ExitCode;

use bloodscan_agent::image_file::ImageFile;
use bloodscan_focus::Metric;
use clap::{Parser, Subcommand};

/// The bloodscan agent: drives a microscope and talks to the bloodscan server.
#[derive(Debug, Parser)]
#[command(name = "bloodscan-agent", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Score image files (JPEG or PNG) with a sharpness metric: one `PATH<TAB>VALUE` line each.
    Sharpness {
        /// Metric name: laplacian, laplacian-ofm, laplacian-variance, normalized-variance,
        /// brenner, tenengrad, vollath-f4, dct-energy or jpeg-size.
        #[arg(long, default_value = "laplacian", value_parser = parse_metric)]
        metric: Metric,
        /// Average K×K pixel blocks before scoring (1 = full resolution; ignored by jpeg-size).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
        bin: u32,
        /// Image files to score.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Run as a fleet agent: enrol, claim scans from the server, scan, spool and upload.
    Run {
        /// Agent config (TOML): server, state_dir, enrolment_code, objective, backend, ...
        #[arg(long)]
        config: PathBuf,
        /// Stream each finished site live to the Rerun viewer at this URL
        /// (`rerun+http://HOST:9876/proxy`; start one with `rerun`); off by default.
        #[arg(long)]
        rerun_connect: Option<String>,
    },
    /// The simulator's commands (a build with the `sim` feature).
    #[cfg(feature = "sim")]
    #[command(flatten)]
    Simulator(bloodscan_sim::cli::Command),
}

fn parse_metric(s: &str) -> Result<Metric, String> {
    s.parse()
        .map_err(|e: bloodscan_focus::FocusError| e.to_string())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Sharpness { metric, bin, files } => sharpness(metric, bin as usize, &files),
        Command::Run {
            config,
            rerun_connect,
        } => match run_agent(&config, rerun_connect) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!(
                    "bloodscan-agent: {}",
                    bloodscan_logging::error_line(e.chain())
                );
                ExitCode::FAILURE
            }
        },
        #[cfg(feature = "sim")]
        Command::Simulator(command) => match bloodscan_sim::cli::run(command) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!(
                    "bloodscan-agent: {}",
                    bloodscan_logging::error_line(e.chain())
                );
                ExitCode::FAILURE
            }
        },
    }
}

/// The run loop on a tokio runtime, stopping cleanly on SIGINT or SIGTERM.
fn run_agent(config: &std::path::Path, rerun_connect: Option<String>) -> anyhow::Result<()> {
    use bloodscan_agent::link::run::{AgentConfig, run};
    bloodscan_logging::init("info");
    let mut config = AgentConfig::load(config)?;
    if rerun_connect.is_some() {
        config.rerun_connect = rerun_connect;
    }
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async move {
        let (stop, stopped) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            #[cfg(unix)]
            {
                use tokio::signal::unix::{SignalKind, signal};
                if let Ok(mut term) = signal(SignalKind::terminate()) {
                    tokio::select! {
                        _ = term.recv() => {}
                        _ = tokio::signal::ctrl_c() => {}
                    }
                }
            }
            #[cfg(not(unix))]
            let _ = tokio::signal::ctrl_c().await;
            tracing::info!("stopping after the current site");
            let _ = stop.send(true);
        });
        let end = run(config, stopped).await?;
        tracing::info!(?end, "agent stopped");
        Ok(())
    })
}

/// Scores every file; a bad file is reported on stderr and makes the exit status 1.
fn sharpness(metric: Metric, bin: usize, files: &[PathBuf]) -> ExitCode {
    let mut failed = false;
    for path in files {
        match ImageFile::open(path).and_then(|f| f.score(metric, bin, path)) {
            // 10 significant digits: enough to compare against NumPy to its last useful place.
            Ok(value) => println!("{}\t{value:.9e}", path.display()),
            Err(e) => {
                eprintln!("bloodscan-agent: {e}");
                failed = true;
            }
        }
    }
    if failed {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    }
}
