//! `teleop-operator`: the operator-PC agent (docs/CONTRACT.md §8). Thin: parse arguments, load and
//! validate the configuration, initialise logging, call the library.
//!
//! ```text
//! teleop-operator [run] [--config operator.toml] [--cell ID] [--id NAME] [--connect EP]…
//!                       [--listen EP]… [--rosbridge ADDR] [--task NAME [--seed N] | --replay FILE]
//!                       [--foxglove ADDR] [--web ADDR [--web-tls CERT KEY]]
//! teleop-operator estop [--config …] [--cell ID] [--connect EP]… [--reason TEXT]
//! teleop-operator print-config [--config …] [overrides…]
//! teleop-operator check [--config …] [overrides…] [--site-wait-ms MS]   preflight checklist
//! ```

use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use teleop_operator::check::{self, CheckSettings};
use teleop_operator::config::{Config, RawConfig};
use teleop_operator::link::{self, Mode};
use teleop_operator::replay::Replay;
use teleop_operator::rosbridge::HeaderStyle;
use teleop_operator::run::{self, VrSource};
use teleop_operator::tasks::{Task, TaskName, layout};

#[derive(Parser, Debug)]
#[command(
    name = "teleop-operator",
    version,
    about = "Operator agent: Unity (ROS#) rosbridge server → delta commands over Zenoh"
)]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run the agent (the default).
    Run(RunArgs),
    /// Publish one emergency stop to the cell and exit.
    Estop(EstopArgs),
    /// Print the effective configuration (file + overrides, defaults filled) as TOML.
    PrintConfig(Common),
    /// Preflight checklist: PASS/INFO/WARN/FAIL lines with fixes; exit status 1 on any FAIL.
    /// Acquires and releases the lease once; never sends a command.
    Check(CheckArgs),
}

#[derive(Args, Debug, Default)]
struct Common {
    /// TOML configuration file.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Robot cell id.
    #[arg(long, value_name = "ID")]
    cell: Option<String>,
    /// Operator id.
    #[arg(long, value_name = "NAME")]
    id: Option<String>,
    /// Zenoh endpoint to connect to (repeatable), e.g. tcp/192.168.1.20:7447.
    #[arg(long, value_name = "EP")]
    connect: Vec<String>,
    /// Zenoh endpoint to listen on (repeatable).
    #[arg(long, value_name = "EP")]
    listen: Vec<String>,
    /// Zenoh mode.
    #[arg(long, value_enum)]
    mode: Option<ModeArg>,
    /// Enable multicast scouting (off by default).
    #[arg(long)]
    multicast: bool,
    /// rosbridge listen address, e.g. 0.0.0.0:9090; "off" disables the server.
    #[arg(long, value_name = "ADDR")]
    rosbridge: Option<String>,
    /// Header style of messages sent to Unity.
    #[arg(long, value_enum)]
    header_style: Option<StyleArg>,
    /// Live Foxglove WebSocket view of the site's feedback on this address, e.g.
    /// 127.0.0.1:8765 (`foxglove.bind`).
    #[arg(long, value_name = "ADDR")]
    foxglove: Option<std::net::SocketAddr>,
    /// Browser page (WebXR / desktop) and its rosbridge WebSocket (`/rosbridge`) on this
    /// address, e.g. 127.0.0.1:8080 (`web.bind`; docs/WEB.md).
    #[arg(long, value_name = "ADDR")]
    web: Option<std::net::SocketAddr>,
    /// Serve the page over https/wss with this PEM certificate chain and key (`web.tls_cert`,
    /// `web.tls_key`).
    #[arg(long, value_names = ["CERT", "KEY"], num_args = 2, requires = "web")]
    web_tls: Option<Vec<PathBuf>>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum ModeArg {
    Peer,
    Client,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum StyleArg {
    Ros1,
    Ros2,
}

#[derive(Args, Debug, Default)]
struct RunArgs {
    #[command(flatten)]
    common: Common,
    /// Drive with the synthetic operator for one of the paper's tasks instead of Unity.
    #[arg(long, value_name = "NAME", conflicts_with = "replay")]
    task: Option<String>,
    /// Seed of the synthetic operator.
    #[arg(long, default_value_t = 0, requires = "task")]
    seed: u64,
    /// Drive by replaying recorded VR input (CSV or MCAP).
    #[arg(long, value_name = "FILE")]
    replay: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct EstopArgs {
    #[command(flatten)]
    common: Common,
    /// Reason sent with the e-stop.
    #[arg(long, default_value = "operator e-stop (command line)")]
    reason: String,
    /// How long to wait for the site to be reachable before publishing, ms.
    #[arg(long, default_value_t = 2000)]
    wait_ms: u64,
}

#[derive(Args, Debug)]
struct CheckArgs {
    #[command(flatten)]
    common: Common,
    /// How long to wait for the site's liveliness token, ms.
    #[arg(long, default_value_t = 3000)]
    site_wait_ms: u64,
}

fn load(c: &Common) -> Result<RawConfig> {
    let mut raw = match &c.config {
        Some(p) => RawConfig::from_file(p)?,
        None => RawConfig::default(),
    };
    if let Some(cell) = &c.cell {
        raw.operator.cell = cell.clone();
    }
    if let Some(id) = &c.id {
        raw.operator.id = id.clone();
    }
    if !c.connect.is_empty() {
        raw.zenoh.connect = c.connect.clone();
    }
    if !c.listen.is_empty() {
        raw.zenoh.listen = c.listen.clone();
    }
    if let Some(m) = c.mode {
        raw.zenoh.mode = match m {
            ModeArg::Peer => Mode::Peer,
            ModeArg::Client => Mode::Client,
        };
    }
    if c.multicast {
        raw.zenoh.multicast = true;
    }
    match c.rosbridge.as_deref() {
        Some("off") => raw.rosbridge.enabled = false,
        Some(addr) => {
            raw.rosbridge.enabled = true;
            raw.rosbridge.bind = addr.to_owned();
        }
        None => {}
    }
    if let Some(a) = c.foxglove {
        raw.foxglove.bind = Some(a);
    }
    if let Some(a) = c.web {
        raw.web.bind = Some(a);
    }
    if let Some([cert, key]) = c.web_tls.as_deref() {
        raw.web.tls_cert = Some(cert.clone());
        raw.web.tls_key = Some(key.clone());
    }
    if let Some(s) = c.header_style {
        raw.rosbridge.header_style = match s {
            StyleArg::Ros1 => HeaderStyle::Ros1,
            StyleArg::Ros2 => HeaderStyle::Ros2,
        };
    }
    Ok(raw)
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

fn source(args: &RunArgs) -> Result<Option<Box<dyn VrSource + Send>>> {
    if let Some(name) = &args.task {
        let name: TaskName = name.parse().map_err(|e| anyhow::anyhow!("--task: {e}"))?;
        return Ok(Some(Box::new(Task::new(
            name,
            args.seed,
            layout::nominal_home(),
        ))));
    }
    if let Some(path) = &args.replay {
        let r = Replay::from_path(path).with_context(|| format!("--replay {}", path.display()))?;
        if r.is_empty() {
            bail!("--replay {}: no samples", path.display());
        }
        return Ok(Some(Box::new(r)));
    }
    Ok(None)
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> Result<ExitCode> {
    let cli = Cli::parse();
    // The checklist owns stdout: logs go to stderr, warnings only unless RUST_LOG says more.
    let checking = matches!(cli.cmd, Some(Cmd::Check(_)));
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new(if checking { "warn" } else { "info" })
    });
    if checking {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .init();
    } else {
        tracing_subscriber::fmt().with_env_filter(filter).init();
    }
    match cli.cmd {
        Some(Cmd::Check(c)) => {
            let origin = c
                .common
                .config
                .as_ref()
                .map_or_else(|| "defaults".to_owned(), |p| p.display().to_string());
            let settings = CheckSettings {
                site_wait: Duration::from_millis(c.site_wait_ms),
                ..CheckSettings::default()
            };
            let report = match load(&c.common).and_then(|raw| Ok(Config::from_raw(raw)?)) {
                Ok(config) => check::run_check(&config, &origin, &settings).await,
                Err(e) => check::config_error(&origin, &format!("{e:#}")),
            };
            write!(std::io::stdout().lock(), "{report}")?;
            Ok(if report.failed() {
                ExitCode::FAILURE
            } else {
                ExitCode::SUCCESS
            })
        }
        Some(Cmd::PrintConfig(c)) => {
            let raw = load(&c)?;
            Config::from_raw(raw.clone())?;
            print!("{}", raw.to_toml());
            Ok(ExitCode::SUCCESS)
        }
        Some(Cmd::Estop(e)) => {
            let config = Config::from_raw(load(&e.common)?)?;
            let session = link::open_session(&config.zenoh).await?;
            let matched = link::send_estop(
                &session,
                &config.cell,
                config.operator.as_str(),
                &e.reason,
                Duration::from_millis(e.wait_ms),
            )
            .await?;
            // Give the Block-congestion publication time to leave before the session closes.
            tokio::time::sleep(Duration::from_millis(200)).await;
            let _ = session.close().await;
            if !matched {
                bail!(
                    "e-stop published, but no subscriber (robot site) was reachable on {}",
                    config.cell
                );
            }
            println!("e-stop sent to cell {}", config.cell);
            Ok(ExitCode::SUCCESS)
        }
        Some(Cmd::Run(args)) => run_agent(args).await.map(|()| ExitCode::SUCCESS),
        None => run_agent(cli.run).await.map(|()| ExitCode::SUCCESS),
    }
}

async fn run_agent(args: RunArgs) -> Result<()> {
    let config = Config::from_raw(load(&args.common)?)?;
    let src = source(&args)?;
    run::run(config, src, shutdown_signal()).await?;
    Ok(())
}
