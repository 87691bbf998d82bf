//! The robot-site agent (docs/CONTRACT.md §1, §6): wires the controller (embedded simulator or a
//! real MELFA over UDP), the control thread with the pipeline, the recorder and the Zenoh side.
//!
//! Start order: simulator → driver (NULL handshake, seeded from the encoders) → control thread
//! → recorder → Zenoh. Stop order is the reverse, except that the control thread starts its
//! controlled stop (a hold) before Zenoh closes; the driver sends END last, at rest. The site always
//! comes up `idle`: nothing moves until an operator holds the lease and clutches in.

pub mod clock;
pub mod control;
pub mod cycle;
pub mod intake;
pub mod lease;
pub mod ledger;
pub mod live;
pub mod net;
pub mod publish;
pub mod watch;

use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;

use teleop_protocol::Keys;
use teleop_protocol::messages::{ControllerKind, SiteStatus};

use crate::camera::output::SiteOutput;
use crate::camera::source::SourceContext;
use crate::camera::stream::StreamDeps;
use crate::camera::{CameraHub, CameraThreads};
use crate::config::{ControllerChoice, SiteConfig};
use crate::kinematics::Chain;
use crate::melfa::driver::{Driver, DriverConfig, HandIo};
use crate::melfa::sim::{SimHandle, SimServer, SimServerConfig};
use crate::melfa::stats::{CounterSnapshot, HistogramSummary};
use crate::pipeline::Pipeline;
use crate::record::{RecordOptions, Recorder};
use control::{Control, WallClock};
use net::{Net, NetInfo};

/// Why the site could not start or stop cleanly.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SiteError {
    /// Kinematic model.
    #[error("robot model: {0}")]
    Kinematics(#[from] crate::kinematics::KinematicsError),
    /// Simulator.
    #[error("controller simulator: {0}")]
    Sim(#[from] crate::melfa::sim::SimError),
    /// Controller link.
    #[error("controller: {0}")]
    Driver(#[from] crate::melfa::driver::DriverError),
    /// Pipeline configuration.
    #[error("pipeline: {0}")]
    Pipeline(#[from] crate::pipeline::config::ConfigError),
    /// Recorder.
    #[error("recorder: {0}")]
    Record(#[from] crate::record::RecordError),
    /// Zenoh.
    #[error(transparent)]
    Net(#[from] net::NetError),
    /// Threads.
    #[error("cannot start the control thread: {0}")]
    Thread(std::io::Error),
    /// Configuration.
    #[error("{0}")]
    Config(String),
    /// The live Foxglove view.
    #[error("Foxglove view: {0}")]
    Live(#[from] live::SiteLiveError),
}

/// A running site.
pub struct RunningSite {
    net: Net,
    control: Control,
    recorder: Option<Recorder>,
    sim: Option<SimHandle>,
    keys: Keys,
    live: Option<Arc<live::SiteLive>>,
    cameras: Option<CameraThreads>,
    camera_hub: Option<Arc<CameraHub>>,
}

impl std::fmt::Debug for RunningSite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunningSite")
            .field("keys", &self.keys)
            .finish()
    }
}

/// Starts the site. `metadata` goes into the recording's `teleop` metadata record.
pub async fn start(
    cfg: &SiteConfig,
    mut metadata: BTreeMap<String, String>,
) -> Result<RunningSite, SiteError> {
    // Callers that build or edit a `SiteConfig` in code (demo, tests, embedders) get the same
    // effective-config check as the CLI (`SiteConfig::effective`): never a real controller with
    // the filter or the safety layer off.
    cfg.validate()
        .map_err(|e| SiteError::Config(e.to_string()))?;
    let chain = Chain::rv5as()?;
    let (robot, sim, kind): (SocketAddr, Option<SimHandle>, ControllerKind) =
        match cfg.controller.kind {
            ControllerChoice::Sim => {
                let mut sc = SimServerConfig::loopback_ephemeral();
                sc.sim.cycle = cfg.cycle();
                sc.sim.world = cfg.sim.world.clone();
                // The simulator's cycle keeps the controller's clock: the driver's policy.
                sc.realtime = cfg.controller.realtime;
                let h = SimServer::spawn(sc)?;
                (h.local_addr(), Some(h), ControllerKind::Sim)
            }
            ControllerChoice::Melfa => {
                let addr = cfg.controller.robot.ok_or_else(|| {
                    SiteError::Config("controller.robot is required for melfa".into())
                })?;
                (addr, None, ControllerKind::Melfa)
            }
        };
    let mut dcfg = DriverConfig::new(robot).with_cycle(cfg.cycle());
    // The cycle-keeping thread asks for SCHED_FIFO + mlockall per `controller.realtime`
    // (docs/CONTRACT.md §6.4); the control thread asks for the same policy one priority below it
    // (the driver still coasts when the step is late, but the step is no longer starved by the
    // process's own bursts, e.g. at a shutdown).
    dcfg.realtime = cfg.controller.realtime;
    let control_rt = (
        cfg.controller.realtime,
        dcfg.rt_priority.saturating_sub(1).max(1),
    );
    dcfg.hand_io = HandIo {
        bit_top: cfg.controller.hand_bit_top,
        ..HandIo::default()
    };
    if let Some(h) = &sim {
        dcfg.r3_addr = h.r3_addr();
        dcfg.ft_addr = h.ft_addr();
    } else {
        if cfg.controller.ft_monitor.is_some() {
            dcfg.ft_addr = cfg.controller.ft_monitor;
        }
        if cfg.controller.r3.is_some() {
            dcfg.r3_addr = cfg.controller.r3;
        }
    }
    let driver = Driver::start(dcfg)?;
    let mut pipeline = Pipeline::new(cfg.pipeline.clone(), chain.clone())?;
    pipeline
        .set_contact(&cfg.contact)
        .map_err(|e| SiteError::Config(e.to_string()))?;

    metadata
        .entry("filter".into())
        .or_insert_with(|| cfg.pipeline.filter.as_str().into());
    metadata
        .entry("safety".into())
        .or_insert_with(|| cfg.pipeline.safety.enabled.to_string());
    metadata.insert("config".into(), cfg.to_json().to_string());
    metadata.insert("version".into(), env!("CARGO_PKG_VERSION").into());
    let camera_models: Vec<_> = cfg.cameras.iter().map(crate::camera::model_of).collect();
    let record_options = RecordOptions {
        urdf: chain.urdf_text().to_owned(),
        tf_period_ns: (1e9 / cfg.publish.feedback_hz) as u64,
        cameras: camera_models.clone(),
    };
    let recorder = match &cfg.record {
        Some(p) => Some(Recorder::start_with(p, metadata, record_options)?),
        None => None,
    };
    let cycle_ns = cfg.cycle().as_nanos() as u64;
    // The one monotonic → wall mapping, shared by the control thread and the Zenoh side.
    let wall_clock = WallClock::now_offset();
    let control = Control::start(
        pipeline,
        driver,
        cycle_ns,
        recorder.as_ref().map(|r| r.sink()),
        wall_clock,
        control_rt,
    )
    .map_err(SiteError::Thread)?;

    let keys = Keys::new(&cfg.cell);
    let info = NetInfo {
        filter: cfg.pipeline.filter,
        controller: kind,
        cycle_ms: cfg.controller.cycle_ms,
        lease_ttl_ns: cfg.lease.ttl_ms * 1_000_000,
        lease_legacy_selector: cfg.lease.legacy_selector,
        feedback_hz: cfg.publish.feedback_hz,
        status_hz: cfg.publish.status_hz,
        clock_sync_hz: cfg.lease.clock_sync_hz,
        config_json: cfg.to_json().to_string(),
        urdf: chain.urdf_text().to_owned(),
        contact: cfg.contact.mode,
    };
    let live = match cfg.foxglove.bind {
        Some(addr) => {
            let t_ns = wall_clock.wall_ns(crate::melfa::mono_now_ns());
            Some(Arc::new(
                live::SiteLive::start(addr, chain.urdf_text(), t_ns, camera_models).await?,
            ))
        }
        None => None,
    };
    let camera_hub = (!cfg.cameras.is_empty()).then(|| CameraHub::new(&cfg.cameras));
    let mut net = Net::start(
        net::zenoh_config(&cfg.zenoh)?,
        keys.clone(),
        info,
        control.shared().clone(),
        recorder.as_ref().map(|r| r.sink()),
        wall_clock,
        live.clone(),
        camera_hub.clone(),
    )
    .await?;
    // The cameras last: their threads read the control thread's snapshots and feed Zenoh, the
    // recorder and the live view, which are all up now.
    let cameras = match &camera_hub {
        Some(hub) => {
            let output = SiteOutput {
                publishers: net.take_camera_publishers(),
                recorder: recorder.as_ref().map(|r| r.sink()),
                live: live.clone(),
            };
            let deps = StreamDeps {
                ctx: SourceContext {
                    urdf: chain.urdf_text().to_owned(),
                    world: cfg.sim.world.clone(),
                    joints: Some(control.shared().clone()),
                },
                clock: wall_clock,
                output: Arc::new(output),
                notices: net.camera_notices(),
            };
            Some(CameraThreads::start(hub, deps).map_err(SiteError::Thread)?)
        }
        None => None,
    };
    tracing::info!(
        "site up: cell {}, controller {:?} at {robot}, filter {}, state idle",
        cfg.cell,
        kind,
        cfg.pipeline.filter.as_str()
    );
    Ok(RunningSite {
        net,
        control,
        recorder,
        sim,
        keys,
        live,
        cameras,
        camera_hub,
    })
}

impl RunningSite {
    /// The status as it would be published now.
    pub fn status(&self) -> SiteStatus {
        self.net.status()
    }

    /// The embedded simulator, if any.
    pub fn sim(&self) -> Option<&SimHandle> {
        self.sim.as_ref()
    }

    /// The cameras' shared state (counters, keyframe requests, the delay ledger), when the site
    /// has cameras.
    pub fn cameras(&self) -> Option<&Arc<CameraHub>> {
        self.camera_hub.as_ref()
    }

    /// The live Foxglove view, when `foxglove.bind` is set.
    pub fn live(&self) -> Option<&live::SiteLive> {
        self.live.as_deref()
    }

    /// The control thread's late steps and step-margin histogram (see
    /// [`control::ControlShared::step_margins`]).
    pub fn step_margins(&self) -> (u64, [u64; control::MARGIN_BUCKETS]) {
        self.control.shared().step_margins()
    }

    /// The Zenoh session.
    pub fn session(&self) -> &zenoh::Session {
        self.net.session()
    }

    /// Stops everything in order (docs/CONTRACT.md §6.1, stopping the process is a hold): the
    /// control thread holds first (brake to rest; commands are no longer read), then Zenoh closes,
    /// the control thread ends once the arm is at rest (at most 2 s), the driver sends END, then
    /// the recorder and the simulator stop. Returns the entries recorded.
    pub async fn shutdown(self) -> Result<u64, SiteError> {
        Ok(self.shutdown_report().await?.recorded)
    }

    /// [`RunningSite::shutdown`], returning what the controller link saw over the whole run
    /// (the driver's counters and send-period statistics, read just before END).
    pub async fn shutdown_report(self) -> Result<SiteReport, SiteError> {
        let RunningSite {
            net,
            control,
            recorder,
            sim,
            live,
            cameras,
            ..
        } = self;
        // The cameras first: they read the control thread and feed Zenoh and the recorder.
        if let Some(c) = cameras {
            tokio::task::spawn_blocking(move || c.stop()).await.ok();
        }
        if let Some(l) = &live {
            let s = l.stats();
            tracing::info!(
                "Foxglove view: {} viewers served, {} frames queued, {} dropped (slow viewers)",
                s.accepted,
                s.queued,
                s.dropped
            );
            l.shutdown();
        }
        let shared = control.shared().clone();
        control.begin_stop();
        // The Zenoh side stays up while the arm brakes (bounded, 2 s), so an e-stop during the
        // controlled stop is still heard (docs/CONTRACT.md §6.1: e-stop wins); the wait runs off
        // the async threads so the Zenoh tasks keep running on any runtime.
        let driver = tokio::task::spawn_blocking(move || control.stop())
            .await
            .ok()
            .flatten();
        net.close().await;
        let mut report = SiteReport {
            late_steps: shared.step_margins().0,
            ..SiteReport::default()
        };
        if let Some(d) = driver {
            report.link = Some(LinkReport {
                counters: d.counters(),
                send_period: d.period_stats(),
                cycle_ms_measured: d.cycle_ms_measured(),
            });
            d.shutdown()?;
        }
        report.recorded = match recorder {
            Some(r) => r.finish()?,
            None => 0,
        };
        if let Some(s) = sim {
            s.shutdown();
        }
        Ok(report)
    }
}

/// What a stopped site reports ([`RunningSite::shutdown_report`]).
#[derive(Debug, Clone, Default)]
pub struct SiteReport {
    /// Entries written to the recording (0 without one).
    pub recorded: u64,
    /// The controller link over the whole run; `None` if the control thread could not hand the
    /// driver back (it panicked).
    pub link: Option<LinkReport>,
    /// Control steps over the whole run, the controlled stop included, that ended after the
    /// driver's send was due (their set-point waited a cycle: [`RunningSite::step_margins`]).
    pub late_steps: u64,
}

/// The controller link over a run, as the driver counted it.
#[derive(Debug, Clone, Copy)]
pub struct LinkReport {
    /// Sent, received, missed and late replies, coasted cycles, link losses, …
    pub counters: CounterSnapshot,
    /// |send interval − cycle| (p50 / p99 / max).
    pub send_period: HistogramSummary,
    /// The controller's period as measured from its replies, ms (`None` until known).
    pub cycle_ms_measured: Option<f64>,
}

/// Runs the site until `shutdown` resolves.
pub async fn run(cfg: SiteConfig, shutdown: impl Future<Output = ()>) -> Result<(), SiteError> {
    let site = start(&cfg, BTreeMap::new()).await?;
    shutdown.await;
    tracing::info!("shutting down: holding, then END to the controller");
    site.shutdown().await?;
    Ok(())
}
