//! `teleop-robot-site demo`: the whole system on one machine — the controller simulator (real
//! UDP on loopback), the site, and the synthetic operator in its own Zenoh session connected
//! over loopback TCP — running one of the paper's tasks (or all), recorded to MCAP, then measured
//! and plotted from the recording exactly as `metrics` would. After each task it prints what the
//! controller link saw (faults, missed replies, coasted cycles, send-period p99): the numbers
//! that say whether the demo kept the controller's cycle on this machine.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::config::{ConfigError, Overrides, SiteConfig, key_in};
use crate::kinematics::Chain;
use crate::melfa::sim::SimConfig;
use crate::metrics::report::TaskMetrics;
use crate::site::LinkReport;
use teleop_operator::config::{Config as OperatorConfig, RawConfig as RawOperatorConfig};
use teleop_operator::tasks::{Task, TaskName, VrSample, VrSource};

/// Demo failures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DemoError {
    /// Site.
    #[error("site: {0}")]
    Site(#[from] crate::site::SiteError),
    /// Operator.
    #[error("operator: {0}")]
    Operator(String),
    /// The site's configuration, or a key of it the demo sets itself.
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// Metrics.
    #[error("metrics: {0}")]
    Metrics(#[from] crate::metrics::MetricsError),
    /// Files.
    #[error("{0}")]
    Io(#[from] std::io::Error),
    /// Robot model.
    #[error("robot model: {0}")]
    Kinematics(#[from] crate::kinematics::KinematicsError),
    /// `--export`.
    #[error("export: {0}")]
    Export(#[from] crate::export::ExportError),
}

/// A source cut off after `max_s` seconds (quick runs and CI).
struct Truncated<S> {
    inner: S,
    max_s: f64,
}

impl<S: VrSource> VrSource for Truncated<S> {
    fn duration_s(&self) -> f64 {
        self.inner.duration_s().min(self.max_s)
    }
    fn sample(&self, t_s: f64) -> VrSample {
        self.inner.sample(t_s.min(self.max_s))
    }
}

/// Demo parameters.
#[derive(Debug, Clone)]
pub struct DemoSpec {
    /// Tasks to run, in order.
    pub tasks: Vec<TaskName>,
    /// Synthetic-operator seed.
    pub seed: u64,
    /// The site's effective configuration ([`demo_config`]: the `--config` file or the
    /// defaults, `--filter` and `--realtime` applied, validated once). The demo sets its Zenoh
    /// endpoints and the recording itself; [`run_demo`] refuses a configuration that sets them.
    pub site: SiteConfig,
    /// Output directory.
    pub out_dir: PathBuf,
    /// Cut each task after this many seconds.
    pub max_s: Option<f64>,
    /// `--export FORMAT`: the recordings also become a dataset in `out_dir/<format>/`.
    pub export: Option<crate::export::Format>,
    /// `--fixtures`: the task's fixtures become the simulator's world (else it is empty).
    pub fixtures: bool,
}

/// One task of the demo: the paper's metrics from the recording, and what the site and its
/// controller link counted.
#[derive(Debug, Clone)]
pub struct DemoRun {
    /// The metrics, read back from the recording.
    pub metrics: TaskMetrics,
    /// Faults the site entered (`SiteStatus.counters.faults` at the end of the run).
    pub site_faults: u64,
    /// The fault (or hold reason) the site reported at the end, `code: message`.
    pub fault: Option<String>,
    /// The driver's counters and send-period statistics over the run.
    pub link: Option<LinkReport>,
}

/// The demo's site configuration: the file (or the defaults) with `overrides` applied, validated
/// once ([`SiteConfig::effective`]), then refused by name if it sets what the demo sets itself
/// ([`check_demo_config`]).
pub fn demo_config(
    file: Option<&Path>,
    overrides: &Overrides,
    fixtures: bool,
) -> Result<SiteConfig, ConfigError> {
    let cfg = SiteConfig::effective(file, overrides)?;
    check_demo_config(&cfg, fixtures)?;
    Ok(cfg)
}

/// Every key of the site's configuration reaches the demo's site, except those the demo sets
/// itself: `[zenoh]` (the site listens on a free loopback port, the synthetic operator connects
/// to it), `record` (one recording per task in the output directory), `controller.kind` (the
/// embedded simulator) and, with `--fixtures`, `[sim.world]` (the task's fixtures). A file that
/// sets one of those is refused, naming the key.
pub fn check_demo_config(cfg: &SiteConfig, fixtures: bool) -> Result<(), ConfigError> {
    cfg.refuse_unused("demo", |k| {
        if key_in(k, "zenoh") {
            Some("the demo runs its own Zenoh session on a free loopback port")
        } else if key_in(k, "record") {
            Some("the demo records each task to OUT/<task>_<filter>.mcap")
        } else if key_in(k, "controller.kind") {
            Some("the demo drives the embedded simulator")
        } else if fixtures && key_in(k, "sim.world") {
            Some("with --fixtures the simulator's world is the task's fixtures")
        } else {
            None
        }
    })
}

fn free_port() -> std::io::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// Runs the demo; prints progress to `progress`, the table and file list to `out`.
pub async fn run_demo(
    spec: &DemoSpec,
    out: &mut (impl Write + Send),
    progress: &mut (impl Write + Send),
) -> Result<Vec<DemoRun>, DemoError> {
    check_demo_config(&spec.site, spec.fixtures)?;
    std::fs::create_dir_all(&spec.out_dir)?;
    let mut all = Vec::new();
    let mut files = Vec::new();
    for &task in &spec.tasks {
        let (run, mut f) = run_task(spec, task, progress).await?;
        all.push(run);
        files.append(&mut f);
    }
    if let Some(format) = spec.export {
        files.push(export_recordings(spec, format, &files, progress)?);
    }
    writeln!(out)?;
    let metrics: Vec<TaskMetrics> = all.iter().map(|r| r.metrics.clone()).collect();
    crate::metrics::report::write_table(&metrics, out)?;
    writeln!(out, "\nfiles:")?;
    for f in files {
        writeln!(out, "  {}", f.display())?;
    }
    Ok(all)
}

/// `demo --export`: the run's recordings as one dataset in `out_dir/<format>/` (a dataset left
/// there by an earlier demo is replaced, as its recordings are).
fn export_recordings(
    spec: &DemoSpec,
    format: crate::export::Format,
    files: &[PathBuf],
    progress: &mut (impl Write + Send),
) -> Result<PathBuf, DemoError> {
    let dir = spec.out_dir.join(format.as_str());
    if dir.join("meta").join("info.json").is_file() {
        std::fs::remove_dir_all(&dir)?;
    }
    let opts = crate::export::ExportOptions {
        format,
        out: dir.clone(),
        fps: crate::export::DEFAULT_FPS,
        task: None,
        split: crate::export::Split::Recording,
        files: files
            .iter()
            .filter(|f| f.extension().is_some_and(|e| e == "mcap"))
            .cloned()
            .collect(),
    };
    crate::export::run_export(&opts, progress)?;
    Ok(dir)
}

/// The link line printed after each task (parsed by tests/benches/busy.rs: keep the keys).
pub fn link_line(site_faults: u64, link: Option<&LinkReport>, fault: Option<&str>) -> String {
    let line = match link {
        Some(l) => format!(
            "link: faults {site_faults}, missed replies {}, late {}, coasted {}, link losses {}, \
             send period |dev| p99 {:.3} ms max {:.3} ms over {} sends",
            l.counters.missed,
            l.counters.late,
            l.counters.coasted,
            l.counters.link_losses,
            l.send_period.p99_ns as f64 * 1e-6,
            l.send_period.max_ns as f64 * 1e-6,
            l.send_period.count,
        ),
        None => format!("link: faults {site_faults}, driver counters unavailable"),
    };
    match fault {
        Some(f) if site_faults > 0 => format!("{line}; last fault {f}"),
        _ => line,
    }
}

async fn run_task(
    spec: &DemoSpec,
    task: TaskName,
    progress: &mut (impl Write + Send),
) -> Result<(DemoRun, Vec<PathBuf>), DemoError> {
    let port = free_port()?;
    let filter = spec.site.pipeline.filter;
    let stem = format!("{}_{}", task.as_str(), filter.as_str());
    let rec = spec.out_dir.join(format!("{stem}.mcap"));
    // What the demo sets itself (`check_demo_config` refused a configuration that sets it).
    let mut cfg = spec.site.clone();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    cfg.record = Some(rec.clone());
    let mut meta = BTreeMap::new();
    meta.insert("task".to_owned(), task.as_str().to_owned());
    meta.insert("seed".to_owned(), spec.seed.to_string());
    let site = crate::site::start(&cfg, meta).await?;

    // The operator: its own Zenoh session, connected over loopback TCP.
    let mut zc = zenoh::Config::default();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    for (k, v) in [
        ("mode", serde_json::json!("peer")),
        ("scouting/multicast/enabled", serde_json::json!(false)),
        ("listen/endpoints", serde_json::json!([])),
        ("connect/endpoints", serde_json::json!([endpoint])),
    ] {
        zc.insert_json5(k, &v.to_string())
            .map_err(|e| DemoError::Operator(format!("{k}: {e}")))?;
    }
    let session = zenoh::open(zc)
        .await
        .map_err(|e| DemoError::Operator(e.to_string()))?;
    let mut raw = RawOperatorConfig::default();
    raw.operator.id = "demo".into();
    raw.operator.cell = cfg.cell.to_string();
    raw.rosbridge.enabled = false;
    let ocfg = OperatorConfig::from_raw(raw).map_err(|e| DemoError::Operator(e.to_string()))?;
    let home = Chain::rv5as()?.fk_tool(&SimConfig::default().initial_q_rad);
    let t = Task::new(task, spec.seed, home);
    // The task's fixtures become the embedded simulator's world as the task reaches them.
    let fixtures = if spec.fixtures {
        t.fixtures().to_vec()
    } else {
        Vec::new()
    };
    let mut present = crate::eval::present_fixtures(&fixtures, 0.0);
    if spec.fixtures
        && let Some(sim) = site.sim()
    {
        let w = crate::eval::task_world(&fixtures, present);
        sim.with_core(|c| c.set_world(w));
    }
    let duration = spec.max_s.map_or(t.duration_s(), |m| m.min(t.duration_s()));
    let source = Truncated {
        inner: t,
        max_s: duration,
    };
    writeln!(
        progress,
        "demo: {} (seed {}, filter {}, {:.0} s of operator input, realtime {}) — site on \
         {endpoint}, recording {}",
        task.as_str(),
        spec.seed,
        filter.as_str(),
        duration,
        cfg.controller.realtime.as_str(),
        rec.display()
    )?;
    let mut op = teleop_operator::run::start(session.clone(), &ocfg, Some(Box::new(source)))
        .await
        .map_err(|e| DemoError::Operator(e.to_string()))?;
    let started = Instant::now();
    let mut next_report = 0.0;
    while !op.is_finished() {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let el = started.elapsed().as_secs_f64();
        let p = crate::eval::present_fixtures(&fixtures, el);
        if p != present
            && let Some(sim) = site.sim()
        {
            present = p;
            let w = crate::eval::task_world(&fixtures, present);
            sim.with_core(|c| c.set_world(w));
        }
        if el >= next_report {
            let s = site.status();
            writeln!(
                progress,
                "  t={el:5.1}/{duration:.0} s  state {:<8} accepted {:>6}  faults {}  latency p50 {}",
                s.state.as_str(),
                s.counters.accepted,
                s.counters.faults,
                s.latency_ms
                    .map_or_else(|| "-".to_owned(), |l| format!("{:.2} ms", l.p50)),
            )?;
            next_report += 5.0;
        }
        if el > duration + 30.0 {
            break;
        }
    }
    op.finished().await;
    op.shutdown()
        .await
        .map_err(|e| DemoError::Operator(e.to_string()))?;
    // Let the arm come to rest and the last samples reach the recorder.
    tokio::time::sleep(Duration::from_millis(800)).await;
    let _ = session.close().await;
    let status = site.status();
    let site_faults = status.counters.faults;
    let fault = status.fault.map(|f| format!("{}: {}", f.code, f.message));
    let report = site.shutdown_report().await?;
    writeln!(
        progress,
        "  {}",
        link_line(site_faults, report.link.as_ref(), fault.as_deref())
    )?;
    let plot_dir = spec.out_dir.join("plots");
    std::fs::create_dir_all(&plot_dir)?;
    let mut sink = Vec::new();
    let r = crate::metrics::run_metrics(&rec, false, Some(&plot_dir), &mut sink)?;
    let mut files = vec![rec];
    files.extend(r.plots);
    let run = DemoRun {
        metrics: r.metrics,
        site_faults,
        fault,
        link: report.link,
    };
    Ok((run, files))
}

/// Parses `--task NAME|all`.
pub fn parse_task_arg(s: &str) -> Result<Vec<TaskName>, String> {
    if s == "all" {
        Ok(TaskName::ALL.to_vec())
    } else {
        s.parse::<TaskName>()
            .map(|t| vec![t])
            .map_err(|e| e.to_string())
    }
}

/// Default output directory.
pub fn default_out() -> &'static Path {
    Path::new("out")
}
