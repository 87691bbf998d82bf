//! The operator agent assembled: rosbridge server + input mapper + Zenoh link, driven at the
//! VR rate. The binary calls [`run`]; an in-process user (the robot site's `demo`, tests)
//! calls [`start`] with its own session and, optionally, a synthetic [`VrSource`].
//!
//! Forward on arrival (docs/CONTRACT.md §7): a client's pose sample, or an input that changes
//! the clutch, is mapped and published as it arrives ([`InputMapper::on_arrival`]); the timer
//! (default 90 Hz, missed ticks skipped, never bunched) is then only the keep-alive
//! ([`InputMapper::keep_alive`]: the last delta again after `input.keepalive_ms` without a
//! command, for at most `input.stale_ms`, then clutch-out) and the release repeats. A synthetic
//! source is sampled on the timer, so each tick is an arrival ([`InputMapper::tick`]). A client that disconnects while holding the clutch clutches
//! out; `/teleop/estop` publishes an e-stop and clutches out. On shutdown the clutch is
//! released (a few `engaged=false` commands), the lease released and the token withdrawn.
//!
//! When the site ends the epoch from its side — the lease was lost, or a `SiteEvent` naming
//! this operator refused the epoch (`epoch_not_at_origin`, docs/CONTRACT.md §6.1) — the mapper
//! clutches out and stays out while the clutch is held ([`InputMapper::interrupt`]); the status
//! topic says why (`clutch_out`) until the operator engages again. A synthetic source cannot let go
//! by itself, so after a refused epoch it re-clutches ([`Reclutch`]): released for
//! [`RECLUTCH_S`], then a new epoch.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use teleop_protocol::time::unix_now_ns;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use zenoh::Session;

use crate::config::Config;
use crate::input::{InputMapper, InputMode, InputSettings, Now};
use crate::link::{self, ClutchOut, Link, LinkError, LinkState};
use crate::rosbridge::{BridgeError, BridgeServer, ClientEvent, ClientEventKind, Inbound};
use crate::tasks::Reclutch;
pub use crate::tasks::{VrSample, VrSource};

/// How long a synthetic source lets go of the clutch after the site refused its epoch, s.
pub const RECLUTCH_S: f64 = 0.2;

/// Why the operator stopped or could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RunError {
    /// Zenoh failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The rosbridge server could not start.
    #[error(transparent)]
    Bridge(#[from] BridgeError),
    /// The live Foxglove view could not start.
    #[error(transparent)]
    Live(#[from] crate::foxglove::OperatorLiveError),
    /// The browser page could not start (`--web`).
    #[error(transparent)]
    Web(#[from] crate::web::WebError),
    /// The cameras could not start.
    #[error(transparent)]
    Camera(#[from] crate::camera::CameraError),
    /// The main loop panicked or was cancelled.
    #[error("operator main loop ended abnormally: {0}")]
    Join(String),
}

/// A running operator. Stop it with [`OperatorHandle::shutdown`].
pub struct OperatorHandle {
    link: Arc<Link>,
    bridge: Option<BridgeServer>,
    stop: watch::Sender<bool>,
    main: JoinHandle<()>,
    live: Option<crate::foxglove::OperatorLive>,
    web: Option<crate::web::WebServer>,
    cameras: Option<crate::camera::CameraService>,
}

impl std::fmt::Debug for OperatorHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OperatorHandle")
            .field("link", &self.link)
            .field("rosbridge", &self.rosbridge_addr())
            .finish()
    }
}

impl OperatorHandle {
    /// The rosbridge server's bound address, if enabled.
    pub fn rosbridge_addr(&self) -> Option<SocketAddr> {
        self.bridge.as_ref().map(BridgeServer::local_addr)
    }

    /// The browser page's bound address, if enabled (`--web`).
    pub fn web_addr(&self) -> Option<SocketAddr> {
        self.web.as_ref().map(crate::web::WebServer::local_addr)
    }

    /// The live Foxglove view, if enabled (`--foxglove`).
    pub fn foxglove(&self) -> Option<&crate::foxglove::OperatorLive> {
        self.live.as_ref()
    }

    /// The camera side (`[camera]`, on by default): its hub and counters.
    pub fn cameras(&self) -> Option<&crate::camera::CameraService> {
        self.cameras.as_ref()
    }

    /// The link state shown to Unity.
    pub fn link_state(&self) -> LinkState {
        self.link.state()
    }

    /// Whether the lease is held.
    pub fn lease_held(&self) -> bool {
        self.link.lease_held()
    }

    /// Whether the main loop has ended by itself (the input source finished).
    pub fn is_finished(&self) -> bool {
        self.main.is_finished()
    }

    /// Waits until the input source has finished and its clutch-out was sent.
    pub async fn finished(&mut self) {
        while !self.main.is_finished() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// Clutches out, releases the lease, withdraws the token and stops the rosbridge server.
    pub async fn shutdown(self) -> Result<(), RunError> {
        let _ = self.stop.send(true);
        let joined = self.main.await;
        self.link.close().await;
        if let Some(b) = self.bridge {
            b.shutdown();
        }
        drop(self.live);
        drop(self.web);
        drop(self.cameras);
        joined.map_err(|e| RunError::Join(e.to_string()))
    }
}

/// Starts the operator on `session`. With `source`, VR input comes from it (a synthetic task
/// or a replay, in the base frame, unscaled) instead of the Unity client; the rosbridge server
/// still runs for monitoring. The main loop ends by itself when the source is exhausted.
pub async fn start(
    session: Session,
    config: &Config,
    source: Option<Box<dyn VrSource + Send>>,
) -> Result<OperatorHandle, RunError> {
    let live = match config.foxglove {
        Some(addr) => {
            // Its camera channels are made at start: the site's cameras now, if it answers.
            let cameras = if config.camera.is_some() {
                crate::camera::service::site_camera_names(
                    &session,
                    &config.cell,
                    Duration::from_secs(2),
                )
                .await
            } else {
                Vec::new()
            };
            let live = crate::foxglove::OperatorLive::start_with_cameras(
                session.clone(),
                &config.cell,
                addr,
                &cameras,
            )
            .await?;
            Some(live)
        }
        None => None,
    };
    let (tx, rx) = mpsc::channel(1024);
    let mut bridge = None;
    let mut web = None;
    let cameras;
    let link = if let Some(settings) = &config.rosbridge {
        // The fetcher needs the link's session and keys; build it from the session directly
        // so the server can start before the link's subscriptions (which feed the server).
        let fetch = link::robot_description_fetcher(session.clone(), &config.cell);
        let server = BridgeServer::start(settings.clone(), Arc::new(fetch), tx).await?;
        let b = server.bridge();
        bridge = Some(server);
        cameras = start_cameras(&session, config, Some((b.clone(), config.link.style))).await?;
        if let Some(w) = &config.web {
            let hub = cameras.as_ref().map(crate::camera::CameraService::hub);
            web = Some(crate::web::WebServer::start_with_cameras(w, b.clone(), hub).await?);
        }
        Link::start(
            session,
            &config.cell,
            &config.operator,
            &config.link,
            Some(b),
        )
        .await?
    } else {
        drop(tx);
        if config.web.is_some() {
            return Err(crate::web::WebError::NoBridge.into());
        }
        cameras = start_cameras(&session, config, None).await?;
        Link::start(session, &config.cell, &config.operator, &config.link, None).await?
    };
    let link = Arc::new(link);
    if let (Some(l), Some(c)) = (&live, &cameras) {
        c.hub().add_sink(l.camera_sink());
    }
    let input = if source.is_some() {
        // Synthetic input is already the virtual end-effector copy in the base frame.
        InputSettings {
            mode: InputMode::TargetPose,
            release_repeats: config.input.release_repeats,
            stale_ns: config.input.stale_ns,
            ..InputSettings::default()
        }
    } else {
        config.input.clone()
    };
    let mapper = InputMapper::new(config.operator.as_str(), input);
    let (stop, stop_rx) = watch::channel(false);
    let period = Duration::from_secs_f64(1.0 / config.rate_hz);
    let main = tokio::spawn(main_loop(link.clone(), mapper, rx, source, period, stop_rx));
    Ok(OperatorHandle {
        link,
        bridge,
        stop,
        main,
        live,
        web,
        cameras,
    })
}

async fn start_cameras(
    session: &Session,
    config: &Config,
    bridge: Option<(crate::rosbridge::Bridge, crate::rosbridge::HeaderStyle)>,
) -> Result<Option<crate::camera::CameraService>, RunError> {
    let Some(settings) = &config.camera else {
        return Ok(None);
    };
    let s = crate::camera::CameraService::start(
        session.clone(),
        &config.cell,
        &config.operator,
        settings.clone(),
        bridge,
    )
    .await?;
    Ok(Some(s))
}

/// Opens the session from `config`, runs until `shutdown` completes (or the input source is
/// exhausted), then shuts down cleanly.
pub async fn run(
    config: Config,
    source: Option<Box<dyn VrSource + Send>>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RunError> {
    let session = link::open_session(&config.zenoh).await?;
    tracing::info!(
        op = %config.operator,
        cell = %config.cell,
        zid = %session.zid(),
        "operator session open"
    );
    let mut handle = start(session.clone(), &config, source).await?;
    tokio::select! {
        () = shutdown => tracing::info!("shutdown requested"),
        () = handle.finished() => tracing::info!("input source finished"),
    }
    let result = handle.shutdown().await;
    if let Err(e) = session.close().await {
        tracing::debug!(error = %e, "session close failed");
    }
    result
}

/// Publishes one command, counting (and now and then logging) failures.
async fn publish(link: &Link, cmd: &teleop_protocol::messages::DeltaCommand, errors: &mut u64) {
    if let Err(e) = link.publish_cmd(cmd).await {
        *errors += 1;
        if errors.is_power_of_two() {
            tracing::warn!(error = %e, count = *errors, "command publish failed");
        }
    }
}

async fn main_loop(
    link: Arc<Link>,
    mut mapper: InputMapper,
    mut events: mpsc::Receiver<ClientEvent>,
    mut source: Option<Box<dyn VrSource + Send>>,
    period: Duration,
    mut stop: watch::Receiver<bool>,
) {
    let origin = Instant::now();
    let mono = move || u64::try_from(origin.elapsed().as_nanos()).unwrap_or(u64::MAX);
    let now = || Now {
        mono_ns: mono(),
        unix_ns: unix_now_ns(),
    };
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut input_client: Option<u64> = None;
    let mut events_open = true;
    let mut publish_errors = 0u64;
    let mut source_done = false;
    let mut lease_losses = link.lease_losses();
    let mut epoch_refusals = link.epoch_refusals();
    let reclutch_ticks = (RECLUTCH_S / period.as_secs_f64().max(1e-3)).ceil() as u32;
    let mut reclutch = Reclutch::new(reclutch_ticks);
    loop {
        tokio::select! {
            _ = stop.changed() => break,
            ev = events.recv(), if events_open => match ev {
                None => events_open = false,
                Some(ClientEvent { client, kind: ClientEventKind::Input(input) }) => {
                    if let Inbound::Estop(reason) = &input {
                        mapper.set_clutch(false);
                        if let Err(e) = link.estop(reason).await {
                            tracing::error!(error = %e, "e-stop from the VR client could not be published");
                        }
                        continue;
                    }
                    if source.is_none() {
                        input_client = Some(client);
                        mapper.set_lease_held(link.lease_held());
                        if let Some(cmd) = mapper.on_arrival(&input, now()) {
                            publish(&link, &cmd, &mut publish_errors).await;
                            link.set_engaged(mapper.engaged());
                        }
                    }
                }
                Some(ClientEvent { client, kind: ClientEventKind::Disconnected }) => {
                    if input_client == Some(client) {
                        tracing::info!(client, "input client disconnected; clutch out");
                        mapper.set_clutch(false);
                        input_client = None;
                    }
                }
            },
            _ = tick.tick() => {
                if let Some(src) = &source {
                    let t_s = origin.elapsed().as_secs_f64();
                    if t_s > src.duration_s() {
                        if !source_done {
                            tracing::info!(t_s, "input source exhausted; clutch out");
                            source_done = true;
                        }
                        mapper.release();
                    } else {
                        let s = src.sample(t_s);
                        mapper.set_pose(s.pose, mono());
                        mapper.set_clutch(reclutch.clutch(s.engaged));
                        mapper.set_gripper(s.gripper);
                    }
                }
                let losses = link.lease_losses();
                if losses != lease_losses {
                    lease_losses = losses;
                    if mapper.clutch_requested() {
                        tracing::warn!("lease lost: clutch out until the clutch is released and engaged again");
                        mapper.interrupt();
                        link.set_clutch_out(Some(ClutchOut {
                            code: "lease_lost".into(),
                            message: "the lease was lost; release the clutch and engage again".into(),
                        }));
                    }
                }
                let refusals = link.epoch_refusals();
                if refusals != epoch_refusals {
                    epoch_refusals = refusals;
                    // Whatever the clutch does now: the site has ended this epoch.
                    tracing::warn!("the site refused this epoch: clutch out until the clutch is released and engaged again");
                    mapper.interrupt();
                    link.set_clutch_out(link.last_refusal());
                    if source.is_some() {
                        reclutch.start();
                    }
                }
                mapper.set_lease_held(link.lease_held());
                let bad_before = mapper.bad_poses();
                let cmd = if source.is_some() {
                    mapper.tick(now())
                } else {
                    mapper.keep_alive(now())
                };
                if mapper.bad_poses() != bad_before && mapper.bad_poses().is_power_of_two() {
                    tracing::warn!(count = mapper.bad_poses(), "pose too far out for a finite delta; kept the last delta");
                }
                if let Some(cmd) = cmd {
                    publish(&link, &cmd, &mut publish_errors).await;
                } else if source_done {
                    break;
                }
                link.set_engaged(mapper.engaged());
                if mapper.engaged() {
                    link.set_clutch_out(None);
                }
            }
        }
    }
    // Clutch out before leaving, so the site holds at once instead of waiting for its watchdog.
    mapper.release();
    while let Some(cmd) = mapper.tick(now()) {
        if link.publish_cmd(&cmd).await.is_err() {
            break;
        }
    }
    link.set_engaged(false);
    if let Some(s) = source.take() {
        drop(s);
    }
}
