//! `teleop-robot-site`: parse the command line, load the configuration, set up logging, call the
//! library. Every subcommand's logic lives in the library.

use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use teleop_protocol::messages::FilterKind;
use teleop_robot_site::cli;
use teleop_robot_site::config::{Overrides, SiteConfig, ZenohMode};

#[derive(Parser, Debug)]
#[command(
    name = "teleop-robot-site",
    version,
    about = "Teleop cell-PC agent: drives a MELFA arm (or the embedded simulator) from operators on Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(clap::Args, Debug, Clone, Default)]
struct RunArgs {
    /// TOML configuration file.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// Robot cell id (key expressions `teleop/{cell}/…`).
    #[arg(long, global = true)]
    cell: Option<String>,
    /// Real MELFA controller address (Mxt UDP), e.g. 192.168.0.20:10000.
    #[arg(long, global = true, conflicts_with = "sim")]
    robot: Option<std::net::SocketAddr>,
    /// Use the embedded controller simulator (the default without --robot).
    #[arg(long, global = true)]
    sim: bool,
    /// Motion filter.
    #[arg(long, global = true)]
    filter: Option<FilterKind>,
    /// Record every channel to this MCAP file.
    #[arg(long, global = true)]
    record: Option<PathBuf>,
    /// Zenoh listen endpoint (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long, global = true)]
    listen: Vec<String>,
    /// Zenoh connect endpoint (repeatable).
    #[arg(long, global = true)]
    connect: Vec<String>,
    /// Zenoh session mode.
    #[arg(long, global = true)]
    mode: Option<ZenohMode>,
    /// SCHED_FIFO + mlockall on the cycle-keeping threads: auto (default), on or off
    /// (`controller.realtime`).
    #[arg(long, global = true, overrides_with = "realtime", value_parser = teleop_robot_site::config::parse_realtime)]
    realtime: Option<teleop_robot_site::melfa::realtime::RtPolicy>,
    /// Live Foxglove WebSocket view on this address, e.g. 127.0.0.1:8765 (`foxglove.bind`).
    #[arg(long, global = true)]
    foxglove: Option<std::net::SocketAddr>,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run the site (the default).
    Run,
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
    },
    /// Site + simulator + synthetic operator over Zenoh on loopback; prints the paper's table.
    #[cfg(feature = "lab")]
    Demo {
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
        /// Put the task's fixtures in the simulator's world (contact tasks make contact:
        /// docs/CONTACT.md). Off: an empty world.
        #[arg(long)]
        fixtures: bool,
    },
    /// Offline lockstep evaluation, faster than real time.
    #[cfg(feature = "lab")]
    Eval {
        /// Comma-separated task names or `all`.
        #[arg(long, default_value = "all")]
        tasks: String,
        /// Seeds per task.
        #[arg(long, default_value_t = 5)]
        seeds: u64,
        /// Comma-separated: none, paper, paper+safety, smooth, smooth-safety, smooth~TUNE
        /// (docs/EVAL.md).
        #[arg(long, default_value = "none,paper,paper+safety,smooth")]
        filters: String,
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
        /// `[contact] mode` of every run: stiffness (default) or off (docs/CONTACT.md).
        #[arg(long, default_value = "stiffness")]
        contact: String,
        /// Run in the tasks' worlds (their fixtures) instead of an empty one (docs/CONTACT.md;
        /// opt-in, so the motion figures stay comparable with the empty world's).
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
        /// Print TOML (a complete `--config` file) instead of JSON.
        #[arg(long)]
        toml: bool,
    },
    /// Preflight checklist.
    Check,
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
    match cli.cmd.unwrap_or(Cmd::Run) {
        Cmd::Run => {
            let cfg = load(&cli.run)?;
            rt.block_on(teleop_robot_site::site::run(cfg, cli::shutdown_signal()))?;
            Ok(ExitCode::SUCCESS)
        }
        Cmd::PrintConfig { toml } => {
            let cfg = load(&cli.run)?;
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
        } => {
            // The simulator's cycle thread keeps the controller's clock: real-time by default
            // where the process may (docs/CONTRACT.md §6.4), like the driver.
            let realtime = cli
                .run
                .realtime
                .unwrap_or(teleop_robot_site::melfa::realtime::RtPolicy::Auto);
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
            let tasks = teleop_robot_site::eval::parse_tasks(&tasks)?;
            let contact = teleop_robot_site::pipeline::ContactConfig {
                mode: teleop_robot_site::eval::parse_contact_mode(&contact)?,
                ..teleop_robot_site::pipeline::ContactConfig::default()
            };
            let profile = teleop_robot_site::eval::parse_profile(&profile)?;
            let variants = teleop_robot_site::eval::parse_variants(&filters)?;
            let mut out = std::io::stdout().lock();
            let mut progress = std::io::stderr().lock();
            teleop_robot_site::eval::run_eval_contact(
                &tasks,
                seeds,
                &variants,
                max_s,
                json,
                threads,
                profile,
                &contact,
                fixtures,
                &mut out,
                &mut progress,
            )?;
            Ok(ExitCode::SUCCESS)
        }
        #[cfg(feature = "lab")]
        Cmd::Demo {
            task,
            out,
            seed,
            max_s,
            export,
            fixtures,
        } => {
            let spec = teleop_robot_site::demo::DemoSpec {
                tasks: teleop_robot_site::demo::parse_task_arg(&task)
                    .map_err(anyhow::Error::msg)?,
                seed,
                filter: cli.run.filter.unwrap_or(FilterKind::Smooth),
                out_dir: out,
                max_s,
                realtime: cli.run.realtime,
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
        Cmd::Check => {
            let origin = cli
                .run
                .config
                .as_ref()
                .map_or_else(|| "defaults".to_owned(), |p| p.display().to_string());
            let cfg = match load(&cli.run) {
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
