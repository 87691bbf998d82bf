//! `teleop-robot-site`: parse the command line, load the configuration, set up logging, call the
//! library. Every subcommand's logic lives in the library.

use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use teleop_protocol::messages::FilterKind;
use teleop_robot_site::cli;
use teleop_robot_site::config::{Overrides, SiteConfig, ZenohMode, parse_realtime};
use teleop_robot_site::melfa::realtime::RtPolicy;

#[derive(Parser, Debug)]
#[command(
    name = "teleop-robot-site",
    version,
    about = "Teleop cell-PC agent: drives a MELFA arm (or the embedded simulator) from operators on Zenoh"
)]
// Each subcommand takes only its own options; the options of `run` before any subcommand (or
// none at all) mean `run`: `teleop-robot-site --sim --listen EP` runs the site.
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    run: RunArgs,
}

/// `run`, `check` and `print-config`: the site's configuration and the flags over it.
#[derive(clap::Args, Debug, Clone, Default)]
struct RunArgs {
    /// TOML configuration file.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Robot cell id (key expressions `teleop/{cell}/…`).
    #[arg(long)]
    cell: Option<String>,
    /// Real MELFA controller address (Mxt UDP), e.g. 192.168.0.20:10000.
    #[arg(long, conflicts_with = "sim")]
    robot: Option<std::net::SocketAddr>,
    /// Use the embedded controller simulator (the default without --robot).
    #[arg(long)]
    sim: bool,
    /// Motion filter.
    #[arg(long)]
    filter: Option<FilterKind>,
    /// Record every channel to this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Zenoh listen endpoint (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh connect endpoint (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh session mode.
    #[arg(long)]
    mode: Option<ZenohMode>,
    /// SCHED_FIFO + mlockall on the cycle-keeping threads: auto (default), on or off
    /// (`controller.realtime`).
    #[arg(long, overrides_with = "realtime", value_parser = parse_realtime)]
    realtime: Option<RtPolicy>,
    /// Live Foxglove WebSocket view on this address, e.g. 127.0.0.1:8765 (`foxglove.bind`).
    #[arg(long)]
    foxglove: Option<std::net::SocketAddr>,
    /// No camera at all: neither the file's `[[camera]]` tables nor, with the simulator, the
    /// default `sim` camera (docs/CAMERA.md).
    #[arg(long)]
    no_camera: bool,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run the site (the default).
    Run(RunArgs),
    /// Standalone controller simulator speaking the Mxt UDP protocol.
    Sim {
        /// Mxt UDP bind address.
        #[arg(long, default_value = "127.0.0.1:10000")]
        bind: std::net::SocketAddr,
        /// Controller cycle, ms.
        #[arg(long, default_value_t = 3.5)]
        cycle_ms: f64,
        /// Drift of the simulated controller's clock, ppm (+ = slower than the PC's; ±20000).
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        drift_ppm: f64,
        /// R3 text-protocol TCP bind address (reset, error text).
        #[arg(long, default_value = "127.0.0.1:10001")]
        r3: std::net::SocketAddr,
        /// Only this PC IP is served (the controller program's Open "ENET:…").
        #[arg(long)]
        allow: Option<std::net::IpAddr>,
        /// SCHED_FIFO + mlockall on the simulator's cycle thread: auto (default), on or off.
        #[arg(long, overrides_with = "realtime", value_parser = parse_realtime)]
        realtime: Option<RtPolicy>,
    },
    /// Site + simulator + synthetic operator over Zenoh on loopback; prints the paper's table.
    #[cfg(feature = "lab")]
    Demo {
        /// The site's TOML configuration. The demo sets `[zenoh]`, `record` and
        /// `controller.kind` itself (and `[sim.world]` with --fixtures): a file that sets them
        /// is refused.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Motion filter (over the file's `pipeline.filter`; default smooth).
        #[arg(long)]
        filter: Option<FilterKind>,
        /// SCHED_FIFO + mlockall on the cycle-keeping threads: auto (default), on or off
        /// (`controller.realtime`).
        #[arg(long, overrides_with = "realtime", value_parser = parse_realtime)]
        realtime: Option<RtPolicy>,
        /// Task name or `all`.
        #[arg(long, default_value = "peg-in-hole")]
        task: String,
        /// Output directory for recordings and plots.
        #[arg(long, default_value = "out")]
        out: PathBuf,
        /// Seed of the synthetic operator.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Stop each task after this many seconds (for quick runs).
        #[arg(long)]
        max_s: Option<f64>,
        /// Also export the recordings as a dataset: `lerobot` or `lerobot-v2.1` (in OUT/<format>).
        #[arg(long)]
        export: Option<teleop_robot_site::export::Format>,
        /// Put each task's fixtures (stacks, hole bottoms, plates, on the table) in the
        /// simulator's world as the task reaches them, so contact tasks touch them and
        /// `[contact]` acts (docs/CONTACT.md). Off: an empty world.
        #[arg(long)]
        fixtures: bool,
        /// No camera: without it the demo's site streams (and records) the default `sim` camera
        /// unless the file has `[[camera]]` tables (docs/CAMERA.md).
        #[arg(long)]
        no_camera: bool,
    },
    /// Offline lockstep evaluation, faster than real time.
    #[cfg(feature = "lab")]
    Eval {
        /// The site's TOML configuration: its `[pipeline]` is the base of every variant and its
        /// `[contact]` that of every run; any other key it sets is refused. Without --filters,
        /// the file's own filter (and safety switch) is the one variant run.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Comma-separated tasks or `all`.
        #[arg(long, default_value = "all")]
        tasks: String,
        /// Seeds per task.
        #[arg(long, default_value_t = 5)]
        seeds: u64,
        /// Comma-separated variants: none, paper, paper+safety, smooth, smooth-safety,
        /// smooth~TUNE [default: none,paper,paper+safety,smooth; with --config, the file's].
        #[arg(long)]
        filters: Option<String>,
        /// Print JSON instead of tables.
        #[arg(long)]
        json: bool,
        /// Stop each run after this many seconds.
        #[arg(long)]
        max_s: Option<f64>,
        /// Worker threads for the runs: 0 = one per core, 1 = sequential. Output is the same.
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Operator link profile: lan (1 ± 0.2 ms), wan (50 ± 20 ms), wifi (lossy, bursts).
        #[arg(long, default_value = "lan")]
        profile: String,
        /// `[contact] mode` of every run: stiffness or off (docs/CONTACT.md) [default: the
        /// file's `contact.mode`, else stiffness].
        #[arg(long)]
        contact: Option<String>,
        /// Run each task with its fixtures (stacks, hole bottoms, plates, on the table) in the
        /// simulator's world as the task reaches them, so contact tasks touch them
        /// (docs/CONTACT.md). Off: an empty world.
        #[arg(long)]
        fixtures: bool,
    },
    /// The paper's table (and more) from a recording.
    #[cfg(feature = "lab")]
    Metrics {
        /// MCAP recording.
        file: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Write plots (SVG and PNG) here.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Recordings to a LeRobot dataset (docs/DATASETS.md).
    #[cfg(feature = "lab")]
    Export {
        /// `lerobot` (dataset v3.0) or `lerobot-v2.1`.
        #[arg(long, default_value = "lerobot")]
        format: teleop_robot_site::export::Format,
        /// Output directory (created; must be empty).
        #[arg(long)]
        out: PathBuf,
        /// Frames per second on the site clock (at most the recording's feedback rate).
        #[arg(long, default_value_t = teleop_robot_site::export::DEFAULT_FPS)]
        fps: u32,
        /// Task text for every episode (default: each recording's task metadata).
        #[arg(long)]
        task: Option<String>,
        /// `recording` (one episode per file) or `epochs` (one per clutch epoch).
        #[arg(long, default_value = "recording")]
        split: String,
        /// MCAP recordings, in episode order.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Print the effective configuration (the file's tables and keys, every flag applied) as
    /// JSON, or with --toml as a config file that loads back to the same configuration.
    PrintConfig {
        #[command(flatten)]
        run: RunArgs,
        /// Print TOML (a complete `--config` file) instead of JSON.
        #[arg(long)]
        toml: bool,
    },
    /// Preflight checklist.
    Check(RunArgs),
    /// A deploy build (without the `lab` feature) has no demo, eval, metrics or export: say so.
    #[cfg(not(feature = "lab"))]
    #[command(external_subcommand)]
    NotBuilt(Vec<String>),
}

/// The effective configuration: the file (or the defaults) with every flag applied, validated
/// once after the flags (`SiteConfig::effective`), for every entry path.
fn load(args: &RunArgs) -> anyhow::Result<SiteConfig> {
    let overrides = Overrides {
        cell: args.cell.clone(),
        robot: args.robot,
        sim: args.sim,
        filter: args.filter,
        record: args.record.clone(),
        listen: args.listen.clone(),
        connect: args.connect.clone(),
        mode: args.mode,
        realtime: args.realtime,
        foxglove: args.foxglove,
        default_camera: true,
        no_camera: args.no_camera,
    };
    Ok(SiteConfig::effective(args.config.as_deref(), &overrides)?)
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match real_main(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", cli::error_chain(e.as_ref()));
            ExitCode::FAILURE
        }
    }
}

fn real_main(cli: Cli) -> anyhow::Result<ExitCode> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    match cli.cmd.unwrap_or(Cmd::Run(cli.run)) {
        Cmd::Run(run) => {
            let cfg = load(&run)?;
            rt.block_on(teleop_robot_site::site::run(cfg, cli::shutdown_signal()))?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::PrintConfig { run, toml } => {
            let cfg = load(&run)?;
            // `write!`, not `print!`: a closed pipe (`| head`) is an error, not a panic.
            let mut out = std::io::stdout().lock();
            if toml {
                writeln!(
                    out,
                    "# teleop-robot-site {}: effective configuration (print-config --toml)",
                    env!("CARGO_PKG_VERSION")
                )?;
                write!(out, "{}", cfg.to_toml()?)?;
            } else {
                writeln!(out, "{}", serde_json::to_string_pretty(&cfg.to_json())?)?;
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Sim {
            bind,
            cycle_ms,
            drift_ppm,
            r3,
            allow,
            realtime,
        } => {
            // The simulator's cycle thread keeps the controller's clock: real-time by default
            // where the process may (docs/CONTRACT.md §6.4), like the driver.
            let realtime = realtime.unwrap_or(RtPolicy::Auto);
            cli::run_sim(bind, cycle_ms, drift_ppm, r3, allow, realtime)?;
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(feature = "lab")]
        Cmd::Metrics { file, json, plot } => {
            let mut out = std::io::stdout().lock();
            teleop_robot_site::metrics::run_metrics(&file, json, plot.as_deref(), &mut out)?;
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(feature = "lab")]
        Cmd::Export {
            format,
            out,
            fps,
            task,
            split,
            files,
        } => {
            let opts = teleop_robot_site::export::ExportOptions {
                format,
                out,
                fps,
                task,
                split: teleop_robot_site::export::parse_split(&split)?,
                files,
            };
            let mut progress = std::io::stderr().lock();
            teleop_robot_site::export::run_export(&opts, &mut progress)?;
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(feature = "lab")]
        Cmd::Eval {
            config,
            tasks,
            seeds,
            filters,
            json,
            max_s,
            threads,
            profile,
            contact,
            fixtures,
        } => {
            let plan = teleop_robot_site::eval::EvalPlan::from_args(
                config.as_deref(),
                filters.as_deref(),
                contact.as_deref(),
            )?;
            let tasks = teleop_robot_site::eval::parse_tasks(&tasks)?;
            let profile = teleop_robot_site::eval::parse_profile(&profile)?;
            let mut out = std::io::stdout().lock();
            let mut progress = std::io::stderr().lock();
            teleop_robot_site::eval::run_eval_contact(
                &tasks,
                seeds,
                &plan.variants,
                max_s,
                json,
                threads,
                profile,
                &plan.base,
                &plan.contact,
                fixtures,
                &mut out,
                &mut progress,
            )?;
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(feature = "lab")]
        Cmd::Demo {
            config,
            filter,
            realtime,
            task,
            out,
            seed,
            max_s,
            export,
            fixtures,
            no_camera,
        } => {
            let overrides = Overrides {
                filter,
                realtime,
                default_camera: true,
                no_camera,
                ..Overrides::default()
            };
            let spec = teleop_robot_site::demo::DemoSpec {
                tasks: teleop_robot_site::demo::parse_task_arg(&task)
                    .map_err(anyhow::Error::msg)?,
                seed,
                site: teleop_robot_site::demo::demo_config(
                    config.as_deref(),
                    &overrides,
                    fixtures,
                )?,
                out_dir: out,
                max_s,
                export,
                fixtures,
            };
            let mut stdout = std::io::stdout();
            let mut stderr = std::io::stderr();
            rt.block_on(teleop_robot_site::demo::run_demo(
                &spec,
                &mut stdout,
                &mut stderr,
            ))?;
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(not(feature = "lab"))]
        Cmd::NotBuilt(args) => {
            let name = args.first().map_or("", String::as_str);
            if ["demo", "eval", "metrics", "export"].contains(&name) {
                anyhow::bail!(
                    "`{name}` is not in this build: it was built without the `lab` feature (a \
                     deploy build, the bare cell agent); build with the default features for it"
                );
            }
            anyhow::bail!("unrecognized subcommand '{name}' (see --help)");
        }
        Cmd::Check(run) => {
            let origin = run
                .config
                .as_ref()
                .map_or_else(|| "defaults".to_owned(), |p| p.display().to_string());
            let cfg = match load(&run) {
                Ok(c) => c,
                Err(e) => {
                    println!("FAIL  config: {}", cli::error_chain(e.as_ref()));
                    println!("      fix: correct the named key (print-config shows the defaults)");
                    return Ok(ExitCode::FAILURE);
                }
            };
            let report = teleop_robot_site::check::run_check(&cfg, &origin);
            write!(std::io::stdout().lock(), "{report}")?;
            Ok(if report.failed() {
                ExitCode::FAILURE
            } else {
                ExitCode::SUCCESS
            })
        }
    }
}
