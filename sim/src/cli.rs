//! The developer's commands on the simulator, as `bloodscan-agent` offers them when built with
//! its `sim` feature: `evaluate`, and `sim scan | zseries | serve-openflexure | serve-sangaboard`.

use std::path::PathBuf;

use bloodscan_microscope::hardware::openflexure::ApiVersion;
use clap::Subcommand;

use crate::evaluate::StackShape;
use crate::fault::Fault;
use crate::realtime::RealtimeSim;
use crate::scenario::Scenario;
use crate::{SimMicroscope, zseries};

/// The simulator's commands, flattened into the agent's command line.
// Clap turns field docs into help text; the nested and flattened fields have none of their own.
#[allow(missing_docs)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Evaluate focus methods on the simulator against ground truth.
    Evaluate {
        /// Scenario TOML (default: the built-in blood smear at 100×).
        #[arg(long, conflicts_with = "suite")]
        scenario: Option<PathBuf>,
        /// Evaluate every scenario TOML in this directory (e.g. sim/scenarios) and print one
        /// table; each scenario's results go to OUT/NAME.
        #[arg(long, conflicts_with = "compare")]
        suite: Option<PathBuf>,
        /// Method: plain, smart-paper, smart, autofocus-laplacian or autofocus-fast; with
        /// --compare, a comma-separated list (default plain,smart-paper,smart).
        #[arg(long)]
        method: Option<String>,
        /// Run several methods on the same seed and draw their histograms side by side.
        #[arg(long)]
        compare: bool,
        /// Sites to scan (snake order).
        #[arg(long, default_value_t = 100)]
        sites: usize,
        /// Seed of the simulated microscope and slide.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Images per stack, as a job asks for them: odd, 3–31.
        #[arg(long, default_value_t = 9)]
        images: usize,
        /// Spacing of the stack's images, steps (10 = the paper's 0.5 µm): 1–200.
        #[arg(long, default_value_t = 10)]
        dz_steps: i64,
        /// Output directory for stacks.csv and summary.json.
        #[arg(long)]
        out: PathBuf,
        /// Reach the simulator through a backend and its device double, in real time:
        /// direct, sangaboard, openflexure-v2 or openflexure-v3, optionally @SPEED
        /// (virtual seconds per real second, e.g. sangaboard@3).
        #[arg(long, default_value = "direct")]
        via: String,
        /// Print the full summaries as JSON instead of the short table.
        #[arg(long)]
        json: bool,
    },
    /// The simulated microscope.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
}

/// Runs one of the simulator's commands.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Evaluate {
            scenario: _,
            suite: Some(dir),
            method,
            sites,
            seed,
            images,
            dz_steps,
            out,
            via,
            ..
        } => suite(
            &dir,
            method,
            sites,
            seed,
            StackShape { images, dz_steps },
            &out,
            &via,
        ),
        Command::Evaluate {
            scenario,
            suite: None,
            method,
            compare,
            sites,
            seed,
            images,
            dz_steps,
            out,
            via,
            json,
        } => evaluate(
            scenario,
            method,
            compare,
            sites,
            seed,
            StackShape { images, dz_steps },
            &out,
            &via,
            json,
        ),
        Command::Sim { command } => sim(command),
    }
}

/// `bloodscan-agent sim …`.
#[allow(missing_docs)] // As above: the flattened double arguments document themselves.
#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// Scan an NX × NY grid on the simulator and write the kept stills (OpenFlexure names and
    /// metadata) and scan.json (every site's focus diagnostics) to OUT.
    Scan {
        /// Scenario TOML (default: the built-in blood smear at 100×).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Sites across.
        #[arg(long, default_value_t = 3)]
        nx: u32,
        /// Sites down.
        #[arg(long, default_value_t = 3)]
        ny: u32,
        /// Fraction of the field shared by neighbours.
        #[arg(long, default_value_t = 0.4)]
        overlap: f64,
        /// Focus method: plain, smart-paper or smart.
        #[arg(long, default_value = "smart")]
        method: String,
        /// Stills kept: all, focused, or focused:K (the focused one ± K).
        #[arg(long, default_value = "focused:1")]
        save: String,
        /// Still resolution, WIDTHxHEIGHT.
        #[arg(long, default_value = "832x624")]
        resolution: String,
        /// Seed of the slide, the stage's quirks and the noise, instead of the scenario's own
        /// (the same seed and arguments write the same stills).
        #[arg(long)]
        seed: Option<u64>,
        /// Output directory: new or empty, unless --force.
        #[arg(long)]
        out: PathBuf,
        /// Replace an earlier scan in --out (its `.jpeg` stills and scan.json; nothing else)
        /// instead of refusing a folder that is not empty.
        #[arg(long)]
        force: bool,
    },
    /// Serve a simulated Sangaboard on a pseudo-terminal (its path is the first line printed)
    /// until stopped; with --camera-listen, also the microscope's camera over HTTP.
    ServeSangaboard {
        #[command(flatten)]
        double: DoubleArgs,
        /// Also serve the same microscope's OpenFlexure API (camera and stage) here, e.g.
        /// 127.0.0.1:5000 (its URL is the second line printed).
        #[arg(long)]
        camera_listen: Option<std::net::SocketAddr>,
        /// The API generation of that camera server: v2 or v3.
        #[arg(long, default_value = "v3")]
        camera_api: ApiVersion,
    },
    /// Serve an HTTP double of the OpenFlexure server (v2 or v3 paths) driven by the simulator
    /// until stopped; its URL is the first line printed.
    ServeOpenflexure {
        /// API generation: v2 or v3.
        #[arg(long)]
        api: ApiVersion,
        /// Address to listen on (port 0 picks a free one).
        #[arg(long, default_value = "127.0.0.1:5000")]
        listen: std::net::SocketAddr,
        #[command(flatten)]
        double: DoubleArgs,
    },
    /// Render frames at heights relative to true focus at the first site; write curve.csv and
    /// the stills to OUT.
    Zseries {
        /// Scenario TOML (default: the built-in blood smear at 100×).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Lowest height, µm relative to true focus.
        #[arg(long, allow_hyphen_values = true)]
        from_um: f64,
        /// Highest height, µm relative to true focus.
        #[arg(long, allow_hyphen_values = true)]
        to_um: f64,
        /// Step between heights, µm.
        #[arg(long)]
        step_um: f64,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
}

/// What every device double is served from.
#[derive(Debug, clap::Args)]
pub struct DoubleArgs {
    /// Scenario TOML (default: the built-in blood smear at 100×).
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// Virtual seconds per real second (motor, frame rate and captures scale together).
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Misbehave: none, silent, garbage, hang-up-mid-move or wrong-position.
    #[arg(long, default_value = "none")]
    fault: Fault,
}

impl DoubleArgs {
    /// The simulated microscope in real time × speed.
    fn sim(&self) -> anyhow::Result<RealtimeSim> {
        let microscope = SimMicroscope::new(load_scenario(self.scenario.as_ref())?);
        Ok(RealtimeSim::new(microscope, self.speed)?)
    }
}

/// Blocks until SIGINT or SIGTERM.
fn wait_for_signal() -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let mut term = signal(SignalKind::terminate())?;
            tokio::select! {
                _ = term.recv() => {}
                r = tokio::signal::ctrl_c() => r?,
            }
        }
        #[cfg(not(unix))]
        tokio::signal::ctrl_c().await?;
        anyhow::Ok(())
    })
}

fn load_scenario(path: Option<&PathBuf>) -> anyhow::Result<Scenario> {
    Ok(match path {
        Some(p) => Scenario::load(p)?,
        None => Scenario::default_blood(),
    })
}

/// `evaluate --suite DIR`: one method over every scenario, one table.
fn suite(
    dir: &std::path::Path,
    method: Option<String>,
    sites: usize,
    seed: u64,
    shape: StackShape,
    out: &std::path::Path,
    via: &str,
) -> anyhow::Result<()> {
    use crate::evaluate::{EvalMethod, Via};
    shape.validate()?;
    if via.parse::<Via>()? != Via::Direct {
        anyhow::bail!("--suite runs on the simulator directly (no --via)");
    }
    let method: EvalMethod = method.as_deref().unwrap_or("smart").parse()?;
    let bar = indicatif::ProgressBar::new(sites as u64).with_style(
        indicatif::ProgressStyle::with_template(
            "{prefix:>20} [{bar:40}] {pos}/{len} sites {elapsed}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let rows = crate::suite::run(dir, method, sites, seed, shape, out, |name, done, _| {
        bar.set_prefix(name.to_string());
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    let table = crate::suite::table(&rows);
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("suite.md"), &table)?;
    std::fs::write(
        out.join("suite.json"),
        serde_json::to_string_pretty(&rows)? + "\n",
    )?;
    println!(
        "{method}, {sites} sites per scenario, stacks of {} × {} steps, seed {seed}\n\n{table}",
        shape.images, shape.dz_steps
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn evaluate(
    scenario: Option<PathBuf>,
    method: Option<String>,
    compare: bool,
    sites: usize,
    seed: u64,
    shape: StackShape,
    out: &std::path::Path,
    via: &str,
    json: bool,
) -> anyhow::Result<()> {
    use crate::evaluate::{self, EvalMethod, Via};
    let via: Via = via.parse()?;
    let names = method.unwrap_or_else(|| {
        if compare {
            "plain,smart-paper,smart".into()
        } else {
            "smart".into()
        }
    });
    let methods: Vec<EvalMethod> = names
        .split(',')
        .map(|m| m.trim().parse())
        .collect::<Result<_, _>>()?;
    if methods.len() > 1 && !compare {
        anyhow::bail!("several methods need --compare");
    }
    let scenario = load_scenario(scenario.as_ref())?;
    let mut series = Vec::new();
    let mut summaries = Vec::new();
    for &m in &methods {
        let bar = indicatif::ProgressBar::new(sites as u64).with_style(
            indicatif::ProgressStyle::with_template(
                "{prefix:>12} [{bar:40}] {pos}/{len} sites {elapsed}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_prefix(m.name());
        let (rows, diags, summary) =
            evaluate::evaluate_via(&scenario, m, sites, seed, shape, via, |done, _| {
                bar.set_position(done as u64)
            })?;
        bar.finish();
        let dir = if compare {
            out.join(m.name())
        } else {
            out.to_path_buf()
        };
        evaluate::write(&dir, &rows, &diags, &summary)?;
        series.push((
            m.name().to_string(),
            summary.sharpest_index_histogram.clone(),
        ));
        summaries.push(summary);
    }
    if methods.iter().any(|m| !m.is_autofocus_only()) {
        let stacks: Vec<_> = series
            .into_iter()
            .zip(&methods)
            .filter(|(_, m)| !m.is_autofocus_only())
            .map(|(s, _)| s)
            .collect();
        crate::plot::histogram_png(&stacks, &out.join("histogram.png"))
            .map_err(anyhow::Error::msg)?;
    }
    if compare {
        std::fs::write(
            out.join("comparison.json"),
            serde_json::to_string_pretty(&summaries)? + "\n",
        )?;
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&summaries)?);
    } else {
        print!("{}", evaluate::summary_table(&summaries));
        println!(
            "The rest is in {}: summary.json and stacks.csv{}, histogram.png; --json prints the summaries.",
            out.display(),
            if compare { " per method" } else { "" }
        );
    }
    Ok(())
}

/// Makes sure a scan into `out` cannot mix with what is there: a folder that is not empty is
/// refused, or with `force` loses what an earlier scan wrote (stills, scan.json) and only that.
fn clear_for_scan(out: &std::path::Path, force: bool) -> anyhow::Result<()> {
    let entries = match std::fs::read_dir(out) {
        Ok(entries) => entries.collect::<Result<Vec<_>, _>>()?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(anyhow::anyhow!("--out {}: {e}", out.display())),
    };
    if entries.is_empty() {
        return Ok(());
    }
    if !force {
        anyhow::bail!(
            "--out {} is not empty ({} entries): a scan there would mix with them; name a new folder, or --force to replace an earlier scan",
            out.display(),
            entries.len()
        );
    }
    for entry in entries {
        let path = entry.path();
        let scan_file = path.extension().is_some_and(|x| x == "jpeg")
            || path.file_name().is_some_and(|n| n == "scan.json");
        if scan_file && entry.file_type()?.is_file() {
            std::fs::remove_file(&path)?;
        }
    }
    Ok(())
}

fn sim(command: SimCommand) -> anyhow::Result<()> {
    match command {
        SimCommand::Scan {
            scenario,
            nx,
            ny,
            overlap,
            method,
            save,
            resolution,
            seed,
            out,
            force,
        } => {
            use bloodscan_microscope::hardware::{Clock, Resolution, Stage, Steps3};
            use bloodscan_microscope::procedures::scan::{
                Keep, KeptSite, SavePolicy, ScanPlan, run_scan,
            };
            use bloodscan_microscope::procedures::sink::{self, Flow};
            let method: bloodscan_protocol::Method = method
                .parse()
                .map_err(|e| anyhow::anyhow!("--method: {e}"))?;
            let save: SavePolicy = save.parse().map_err(|e| anyhow::anyhow!("--save: {e}"))?;
            let (w, h) = resolution
                .split_once('x')
                .and_then(|(a, b)| Some((a.parse::<u32>().ok()?, b.parse::<u32>().ok()?)))
                .ok_or_else(|| {
                    anyhow::anyhow!("--resolution must be WIDTHxHEIGHT, got {resolution}")
                })?;
            let mut scenario = load_scenario(scenario.as_ref())?;
            if let Some(seed) = seed {
                scenario.seed = seed;
            }
            let plan = ScanPlan {
                nx,
                ny,
                overlap,
                fov_um: scenario.optics.fov_um(),
                xy_step_um: scenario.stage.xy_step_um,
                centre: Steps3::default(),
            };
            let um_per_px = scenario.optics.fov_um().0 / f64::from(w);
            let microscope = SimMicroscope::new(scenario);
            let (mut stage, mut camera, clock) =
                (microscope.stage(), microscope.camera(), microscope.clock());
            // Where the stage really was (backlash and step error included): ground truth for
            // judging a stitcher's registration, never read by the procedures.
            let truth = microscope.truth();
            let sites = plan.sites(&stage.travel())?;
            clear_for_scan(&out, force)?;
            std::fs::create_dir_all(&out)?;
            let mut focus = bloodscan_microscope::procedures::method::MethodFocus::new(
                method,
                Resolution::new(w, h),
            );
            let mut hw = bloodscan_microscope::procedures::Hardware {
                stage: &mut stage,
                camera: &mut camera,
                clock: &clock,
            };
            let bar = indicatif::ProgressBar::new(sites.len() as u64);
            let mut records = Vec::new();
            let (mut kept, total) = (0usize, sites.len());
            let write = sink::from_fn(|site: &KeptSite| {
                for img in &site.images {
                    std::fs::write(out.join(&img.name), &img.jpeg)?;
                    kept += 1;
                }
                // x and y stay put while a site focuses, so the stage's position now is where
                // every still of the site was taken.
                let [x_um, y_um, _] = truth.physical_um();
                records.push(serde_json::json!({
                    "site": site.index,
                    "position": site.position,
                    "true_stage_um": [x_um, y_um],
                    "images": site.images.iter().map(|i| i.name.as_str()).collect::<Vec<_>>(),
                    "diagnostics": site.diagnostics,
                }));
                bar.inc(1);
                Ok::<_, anyhow::Error>(Flow::Continue)
            });
            let mut sink = Keep::new(save, &plan, (w, h), write);
            run_scan(&mut hw, &sites, 0, 0, &mut focus, &mut sink)?;
            bar.finish();
            let modelled_min = clock.now_s() / 60.0;
            std::fs::write(
                out.join("scan.json"),
                serde_json::to_string_pretty(&serde_json::json!({
                    "plan": { "nx": nx, "ny": ny, "overlap": overlap, "method": method.name(), "save": save.to_string(), "resolution": [w, h], "um_per_px": um_per_px },
                    "modelled_min": modelled_min,
                    "sites": records,
                }))? + "\n",
            )?;
            println!(
                "{total} sites, {kept} images and scan.json in {} ({modelled_min:.1} modelled minutes)",
                out.display()
            );
            Ok(())
        }
        SimCommand::ServeSangaboard {
            double,
            camera_listen,
            camera_api,
        } => {
            bloodscan_logging::init("info");
            let sim = double.sim()?;
            let camera = camera_listen
                .map(|addr| {
                    crate::openflexure_double::spawn(sim.clone(), camera_api, Fault::None, addr)
                })
                .transpose()?;
            let board = crate::sangaboard_double::spawn(sim, double.fault)?;
            println!("{}", board.path().display());
            if let Some(c) = &camera {
                println!("{}", c.url());
            }
            std::io::Write::flush(&mut std::io::stdout())?;
            wait_for_signal()?;
            drop(board);
            drop(camera);
            Ok(())
        }
        SimCommand::ServeOpenflexure {
            api,
            listen,
            double,
        } => {
            bloodscan_logging::init("info");
            let served =
                crate::openflexure_double::spawn(double.sim()?, api, double.fault, listen)?;
            println!("{}", served.url());
            std::io::Write::flush(&mut std::io::stdout())?;
            wait_for_signal()?;
            drop(served);
            Ok(())
        }
        SimCommand::Zseries {
            scenario,
            from_um,
            to_um,
            step_um,
            out,
        } => {
            let heights = zseries::heights(from_um, to_um, step_um)?;
            let microscope = SimMicroscope::new(load_scenario(scenario.as_ref())?);
            let rows = zseries::write(&microscope, &heights, &out)?;
            println!(
                "wrote {} frames and {}",
                rows.len(),
                out.join("curve.csv").display()
            );
            Ok(())
        }
    }
}
