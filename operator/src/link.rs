//! The Zenoh side of the operator (docs/CONTRACT.md §4, §7): session, liveliness token, lease,
//! clock queryable, command and e-stop publishers, and feedback forwarding to the rosbridge
//! clients.
//!
//! - Session: mode `peer` or `client`, explicit `connect` / `listen` endpoints, multicast
//!   scouting **off by default** (containers and CI often have no multicast, and scouting can
//!   take minutes on multi-homed hosts; see docs/reference/stack.md §1.9). An optional Zenoh config
//!   file supplies TLS, user/password and other transport settings.
//! - Lease: acquired at start and renewed every `renew` (default 300 ms, TTL at the site 1 s)
//!   with `get(lease?op=ID;action=…)` (docs/CONTRACT.md §4), or `get(lease/{op}?action=…)` with
//!   [`LinkSettings::lease_form`] keyed; released on [`Link::close`].
//! - Clock: `operator/{op}/clock` answers `{"t_ns": now}` as soon as the query arrives.
//! - Feedback: the site's `joint_states`, `wrench`, `ee_pose` and `status` are validated,
//!   converted to ROS messages, rate-limited per topic, and queued to the subscribed clients;
//!   Zenoh callbacks never wait on a client.
//! - Link state (`no_site`, `no_lease`, `held_by_other`, `ready`, `engaged`) is published with
//!   the site status on the Unity status topic whenever it changes and at least once a second.
//!   While the clutch is held out by something other than the hand (the lease was lost, or the
//!   site ended the epoch), that status also carries `clutch_out: {code, message}`.
//! - Site events: a `SiteEvent` naming this operator whose code ends its epoch
//!   ([`EPOCH_ENDING_CODES`], e.g. `epoch_not_at_origin`, docs/CONTRACT.md §6.1) is counted in
//!   [`Link::epoch_refusals`]; the main loop clutches out on a change, as for a lost lease.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::Value;
use teleop_protocol::keys::{LeaseAction, LeaseForm};
use teleop_protocol::messages::{
    ClockReply, DeltaCommand, EStop, EePose, JointState, LeaseReply, SiteEvent, SiteStatus, Wrench,
};
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{CellId, Keys, OperatorId, decode_valid, encode};
use tokio::task::JoinHandle;
use zenoh::Session;
use zenoh::bytes::Encoding;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::{Sample, SampleKind};

use crate::predict::{Predictor, PredictorSettings, SiteSample};
use crate::rosbridge::{Bridge, HeaderStyle, OutboundKind, msgs};

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Peer (default): talks directly to the site, or through routers.
    #[default]
    Peer,
    /// Client: talks only through a router.
    Client,
}

/// How to open the Zenoh session.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ZenohSettings {
    /// Session mode.
    pub mode: Mode,
    /// Endpoints to connect to, e.g. `tcp/192.168.1.20:7447`.
    pub connect: Vec<String>,
    /// Endpoints to listen on (empty: Zenoh's default for the mode).
    pub listen: Vec<String>,
    /// Multicast scouting (default off).
    pub multicast: bool,
    /// A Zenoh JSON5/YAML config file loaded first (TLS, auth, …); the settings above override.
    pub config_file: Option<PathBuf>,
}

/// Why the Zenoh side failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LinkError {
    /// A Zenoh call failed.
    #[error("zenoh: {context}: {cause}")]
    Zenoh {
        /// What we were doing.
        context: &'static str,
        /// Zenoh's message.
        cause: String,
    },
    /// A message could not be encoded.
    #[error("cannot encode {what}: {cause}")]
    Encode {
        /// The message kind.
        what: &'static str,
        /// The codec's message.
        cause: String,
    },
}

fn zerr(context: &'static str) -> impl FnOnce(zenoh::Error) -> LinkError {
    move |e| LinkError::Zenoh {
        context,
        cause: e.to_string(),
    }
}

/// Builds the Zenoh config of `z`.
pub fn zenoh_config(z: &ZenohSettings) -> Result<zenoh::Config, LinkError> {
    let mut c = match &z.config_file {
        Some(path) => {
            zenoh::Config::from_file(path).map_err(zerr("loading the zenoh config file"))?
        }
        None => zenoh::Config::default(),
    };
    let json = |v: Value| v.to_string();
    let mode = match z.mode {
        Mode::Peer => "peer",
        Mode::Client => "client",
    };
    c.insert_json5("mode", &json(Value::from(mode)))
        .map_err(zerr("setting mode"))?;
    c.insert_json5(
        "scouting/multicast/enabled",
        &json(Value::from(z.multicast)),
    )
    .map_err(zerr("setting scouting/multicast/enabled"))?;
    if !z.connect.is_empty() {
        c.insert_json5("connect/endpoints", &json(Value::from(z.connect.clone())))
            .map_err(zerr("setting connect/endpoints"))?;
    }
    if !z.listen.is_empty() {
        c.insert_json5("listen/endpoints", &json(Value::from(z.listen.clone())))
            .map_err(zerr("setting listen/endpoints"))?;
    }
    Ok(c)
}

/// Opens a session from `z`.
pub async fn open_session(z: &ZenohSettings) -> Result<Session, LinkError> {
    zenoh::open(zenoh_config(z)?)
        .await
        .map_err(zerr("opening the session"))
}

/// What the operator shows the Unity client about its link to the site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LinkState {
    /// The site's liveliness token is absent.
    NoSite,
    /// The site is alive but we hold no lease (no reply yet, or refused without a holder).
    NoLease,
    /// Another operator holds the lease.
    HeldByOther,
    /// Lease held, clutch out.
    Ready,
    /// Lease held, clutch in, commands flowing.
    Engaged,
}

impl LinkState {
    /// The wire spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::NoSite => "no_site",
            Self::NoLease => "no_lease",
            Self::HeldByOther => "held_by_other",
            Self::Ready => "ready",
            Self::Engaged => "engaged",
        }
    }
}

/// Per-topic forwarding limits, Hz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackRates {
    /// `/joint_states`.
    pub joint_states_hz: f64,
    /// `/wrench`.
    pub wrench_hz: f64,
    /// `/teleop/ee_pose`.
    pub ee_pose_hz: f64,
    /// `/teleop/status` (state changes are always forwarded).
    pub status_hz: f64,
}

impl Default for FeedbackRates {
    fn default() -> Self {
        Self {
            joint_states_hz: 60.0,
            wrench_hz: 60.0,
            ee_pose_hz: 30.0,
            status_hz: 10.0,
        }
    }
}

/// Link settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkSettings {
    /// Lease renewal period (the site's TTL is 1 s).
    pub renew: Duration,
    /// Timeout of lease and parameter queries.
    pub query_timeout: Duration,
    /// Which lease key to query (`[lease] keyed`).
    pub lease_form: LeaseForm,
    /// Forwarding limits.
    pub rates: FeedbackRates,
    /// Header style of forwarded messages.
    pub style: HeaderStyle,
}

impl Default for LinkSettings {
    fn default() -> Self {
        Self {
            renew: Duration::from_millis(300),
            query_timeout: Duration::from_millis(250),
            lease_form: LeaseForm::Legacy,
            rates: FeedbackRates::default(),
            style: HeaderStyle::Ros2,
        }
    }
}

/// Codes of the site events that end the named operator's clutch epoch (docs/CONTRACT.md §6.1).
pub const EPOCH_ENDING_CODES: [&str; 1] = ["epoch_not_at_origin"];

/// Why the clutch is held out although the hand may still hold it; shown to the VR client as
/// `clutch_out` in `/teleop/status` until the operator engages again.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClutchOut {
    /// Machine-readable: `lease_lost`, or the site event's code (`epoch_not_at_origin`).
    pub code: String,
    /// Human-readable, with what to do.
    pub message: String,
}

/// The last epoch-ending site event for this operator, and how many there were.
#[derive(Debug, Default)]
struct Refusals {
    count: u64,
    last: Option<ClutchOut>,
}

#[derive(Debug, Default)]
struct LeaseView {
    held: bool,
    /// How many times a held lease was lost (refused on renewal, or renewals unanswered).
    losses: u64,
    holder: Option<String>,
    last_granted: Option<Instant>,
}

struct Shared {
    op: OperatorId,
    site_alive: AtomicBool,
    engaged: AtomicBool,
    lease: Mutex<LeaseView>,
    refusals: Mutex<Refusals>,
    clutch_out: Mutex<Option<ClutchOut>>,
    last_status: Mutex<Option<Value>>,
    status_gate: Mutex<(Option<Instant>, Option<String>, Option<LinkState>)>,
    bridge: Option<Bridge>,
    status_topic: Option<String>,
    status_period: Duration,
    /// The predictive ghost: every command sent and the newest end-effector sample.
    ghost: Mutex<Predictor>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Shared {
    /// A site event: counts those that end this operator's epoch.
    fn on_event(&self, ev: &SiteEvent) {
        if ev.op.as_deref() != Some(self.op.as_str())
            || !EPOCH_ENDING_CODES.contains(&ev.code.as_str())
        {
            return;
        }
        tracing::warn!(code = %ev.code, message = %ev.message, "the site ended this operator's epoch");
        let mut r = lock(&self.refusals);
        r.count += 1;
        r.last = Some(ClutchOut {
            code: ev.code.clone(),
            message: format!(
                "{}; release the clutch and engage again to start a new epoch",
                ev.message
            ),
        });
    }

    /// The one-way latency the site reports (`latency_ms.p50` of its status), ns; 0 before
    /// the first report.
    fn one_way_ns(&self) -> u64 {
        lock(&self.last_status)
            .as_ref()
            .and_then(|s| s.pointer("/latency_ms/p50"))
            .and_then(Value::as_f64)
            .filter(|ms| ms.is_finite() && *ms >= 0.0 && *ms < 10_000.0)
            .map_or(0, |ms| (ms * 1e6) as u64)
    }

    /// A site end-effector sample: the ghosts for the page (target, commanded, predicted).
    fn on_ee_pose(&self, e: &EePose, bridge: &Bridge, topics: &GhostTopics, seq: u64) {
        let style = topics.style;
        let now = unix_now_ns();
        let l_ns = self.one_way_ns();
        let iso = teleop_protocol::pose::pose_to_iso;
        let prediction = {
            let mut g = lock(&self.ghost);
            g.on_sample(SiteSample {
                at_ns: now.saturating_sub(l_ns),
                measured: iso(&e.measured),
                commanded: e.commanded.as_ref().map(iso),
                target: e.target.as_ref().map(iso),
            });
            match &topics.predicted {
                Some(t) if bridge.has_subscribers(t) => g.predict(now, l_ns),
                _ => None,
            }
        };
        if let (Some(t), Some(p)) = (&topics.predicted, prediction) {
            let pose = teleop_protocol::pose::iso_to_pose(&p.pose);
            bridge.publish(
                t,
                msgs::pose_stamped_msg(style, p.for_ns, seq, &e.frame, &pose),
            );
        }
        for (topic, pose) in [
            (&topics.target, &e.target),
            (&topics.commanded, &e.commanded),
        ] {
            if let (Some(t), Some(pose)) = (topic, pose)
                && bridge.has_subscribers(t)
            {
                bridge.publish(
                    t,
                    msgs::pose_stamped_msg(style, e.t_ns, seq, &e.frame, pose),
                );
            }
        }
    }

    fn state(&self) -> LinkState {
        if !self.site_alive.load(Ordering::Relaxed) {
            return LinkState::NoSite;
        }
        let lease = lock(&self.lease);
        if lease.held {
            if self.engaged.load(Ordering::Relaxed) {
                LinkState::Engaged
            } else {
                LinkState::Ready
            }
        } else if lease
            .holder
            .as_deref()
            .is_some_and(|h| h != self.op.as_str())
        {
            LinkState::HeldByOther
        } else {
            LinkState::NoLease
        }
    }

    /// Publishes the status topic if the link state or site state changed, or `force`, or
    /// the rate limit allows.
    fn publish_status(&self, force: bool) {
        let (Some(bridge), Some(topic)) = (&self.bridge, &self.status_topic) else {
            return;
        };
        let state = self.state();
        let status = lock(&self.last_status).clone();
        let site_state = status
            .as_ref()
            .and_then(|s| s.get("state"))
            .and_then(Value::as_str)
            .map(str::to_owned);
        {
            let mut gate = lock(&self.status_gate);
            let now = Instant::now();
            let changed = gate.1 != site_state || gate.2 != Some(state);
            let due = gate
                .0
                .is_none_or(|t| now.duration_since(t) >= self.status_period);
            if !(force || changed || due) {
                return;
            }
            *gate = (Some(now), site_state, Some(state));
        }
        let mut obj = match status {
            Some(Value::Object(m)) => m,
            _ => serde_json::Map::new(),
        };
        obj.insert("link".into(), state.as_str().into());
        obj.insert("operator".into(), self.op.as_str().into());
        if let Some(c) = lock(&self.clutch_out).as_ref() {
            obj.insert(
                "clutch_out".into(),
                serde_json::json!({"code": c.code, "message": c.message}),
            );
        }
        let text = Value::Object(obj).to_string();
        bridge.publish(topic, msgs::string_msg(&text));
    }
}

/// Caps the average rate of the samples passed (GCRA, i.e. a token bucket): at most `hz` on
/// average, with up to [`RATE_BURST`] samples back to back. A gate on the gap between two
/// samples would drop a stream well below the limit whenever scheduling or batching delivers
/// two of them close together (measured: ~3 % of a 286 Hz stream lost at a 1000 Hz limit,
/// operator/benches/fanout.rs).
struct RateGate {
    period: Duration,
    /// When the next sample would be due if every passed sample had been exactly on time.
    due: Mutex<Option<Instant>>,
}

/// Samples a [`RateGate`] lets through back to back after a pause.
const RATE_BURST: u32 = 3;

impl RateGate {
    fn new(hz: f64) -> Self {
        let period = if hz.is_finite() && hz > 0.0 {
            Duration::from_secs_f64(1.0 / hz)
        } else {
            Duration::ZERO
        };
        Self {
            period,
            due: Mutex::new(None),
        }
    }
    fn pass(&self) -> bool {
        self.pass_at(Instant::now())
    }
    fn pass_at(&self, now: Instant) -> bool {
        let mut due = lock(&self.due);
        let next = due.map_or(now, |d| d.max(now));
        if next > now + self.period * (RATE_BURST - 1) {
            return false;
        }
        *due = Some(next + self.period);
        true
    }
}

/// The operator's Zenoh presence. See the module docs.
pub struct Link {
    session: Session,
    keys: Keys,
    shared: Arc<Shared>,
    cmd_pub: Publisher<'static>,
    estop_pub: Publisher<'static>,
    token: Mutex<Option<LivelinessToken>>,
    subs: Mutex<Vec<Subscriber<()>>>,
    tasks: Mutex<Vec<JoinHandle<()>>>,
    query_timeout: Duration,
    lease_form: LeaseForm,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link")
            .field("op", &self.shared.op)
            .field("cell", self.keys.cell())
            .field("state", &self.state())
            .finish()
    }
}

impl Link {
    /// Declares everything on `session` for operator `op` of cell `cell` and starts the lease
    /// and clock tasks. Feedback goes to `bridge` if given.
    pub async fn start(
        session: Session,
        cell: &CellId,
        op: &OperatorId,
        settings: &LinkSettings,
        bridge: Option<Bridge>,
    ) -> Result<Self, LinkError> {
        let keys = Keys::new(cell);
        let status_topic = bridge
            .as_ref()
            .and_then(|b| b.topics().outbound_topic(OutboundKind::Status))
            .map(str::to_owned);
        let shared = Arc::new(Shared {
            op: op.clone(),
            site_alive: AtomicBool::new(false),
            engaged: AtomicBool::new(false),
            lease: Mutex::new(LeaseView::default()),
            refusals: Mutex::new(Refusals::default()),
            clutch_out: Mutex::new(None),
            last_status: Mutex::new(None),
            status_gate: Mutex::new((None, None, None)),
            bridge: bridge.clone(),
            status_topic,
            status_period: RateGate::new(settings.rates.status_hz).period,
            ghost: Mutex::new(Predictor::new(PredictorSettings::default())),
        });

        let cmd_pub = session
            .declare_publisher(keys.cmd(op))
            .priority(Priority::InteractiveHigh)
            .express(true)
            .congestion_control(CongestionControl::Drop)
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .map_err(zerr("declaring the cmd publisher"))?;
        let estop_pub = estop_publisher(&session, &keys).await?;
        let token = session
            .liveliness()
            .declare_token(keys.alive_operator(op))
            .await
            .map_err(zerr("declaring the liveliness token"))?;

        let mut subs = Vec::new();
        let sh = shared.clone();
        subs.push(
            session
                .liveliness()
                .declare_subscriber(keys.alive_site())
                .history(true)
                .callback(move |s: Sample| {
                    let alive = s.kind() == SampleKind::Put;
                    if sh.site_alive.swap(alive, Ordering::Relaxed) != alive {
                        tracing::info!(alive, "site liveliness changed");
                        sh.publish_status(true);
                    }
                })
                .await
                .map_err(zerr("subscribing to the site's liveliness"))?,
        );
        let sh = shared.clone();
        subs.push(
            subscribe(&session, keys.events(), "events", move |bytes| {
                let ev = decode_valid::<SiteEvent>(bytes)?.into_inner();
                sh.on_event(&ev);
                Ok(())
            })
            .await?,
        );
        if let Some(b) = &bridge {
            subs.extend(forwarders(&session, &keys, settings, b, &shared).await?);
        }

        let mut tasks = Vec::new();
        let clock = session
            .declare_queryable(keys.clock(op))
            .await
            .map_err(zerr("declaring the clock queryable"))?;
        tasks.push(tokio::spawn(async move {
            while let Ok(q) = clock.recv_async().await {
                let reply = ClockReply {
                    t_ns: unix_now_ns(),
                };
                let Ok(body) = encode(&reply) else { continue };
                if let Err(e) = q
                    .reply(q.key_expr().clone(), body)
                    .encoding(Encoding::APPLICATION_JSON)
                    .await
                {
                    tracing::debug!(error = %e, "clock reply failed");
                }
            }
        }));
        tasks.push(tokio::spawn(lease_loop(
            session.clone(),
            keys.clone(),
            shared.clone(),
            settings.lease_form,
            settings.renew,
            settings.query_timeout,
        )));

        Ok(Self {
            session,
            keys,
            shared,
            cmd_pub,
            estop_pub,
            token: Mutex::new(Some(token)),
            subs: Mutex::new(subs),
            tasks: Mutex::new(tasks),
            query_timeout: settings.query_timeout,
            lease_form: settings.lease_form,
        })
    }

    /// The key expressions of this cell.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// Current link state.
    pub fn state(&self) -> LinkState {
        self.shared.state()
    }

    /// Whether the lease is held.
    pub fn lease_held(&self) -> bool {
        lock(&self.shared.lease).held
    }

    /// How many times the held lease has been lost so far. A change means the site has ended
    /// the clutch epoch: the caller must clutch out ([`crate::input::InputMapper::interrupt`]).
    pub fn lease_losses(&self) -> u64 {
        lock(&self.shared.lease).losses
    }

    /// How many site events so far ended this operator's epoch ([`EPOCH_ENDING_CODES`]). A
    /// change means the site refused the epoch: the caller must clutch out
    /// ([`crate::input::InputMapper::interrupt`]); [`Link::last_refusal`] says why.
    pub fn epoch_refusals(&self) -> u64 {
        lock(&self.shared.refusals).count
    }

    /// The last epoch-ending site event for this operator, as a [`ClutchOut`].
    pub fn last_refusal(&self) -> Option<ClutchOut> {
        lock(&self.shared.refusals).last.clone()
    }

    /// Sets (or clears) why the clutch is held out; shown as `clutch_out` in the status topic,
    /// published at once on a change.
    pub fn set_clutch_out(&self, why: Option<ClutchOut>) {
        let changed = {
            let mut c = lock(&self.shared.clutch_out);
            let changed = *c != why;
            *c = why;
            changed
        };
        if changed {
            self.shared.publish_status(true);
        }
    }

    /// Why the clutch is held out, if it is (what the status topic shows).
    pub fn clutch_out(&self) -> Option<ClutchOut> {
        lock(&self.shared.clutch_out).clone()
    }

    /// Tells the link whether the clutch is in (shown as `engaged` / `ready`).
    pub fn set_engaged(&self, engaged: bool) {
        if self.shared.engaged.swap(engaged, Ordering::Relaxed) != engaged {
            self.shared.publish_status(true);
        }
    }

    /// Publishes one command.
    pub async fn publish_cmd(&self, cmd: &DeltaCommand) -> Result<(), LinkError> {
        // The ledger's publish stamp: the last instant before the command leaves this agent.
        let mut cmd = cmd.clone();
        if let Some(s) = cmd.stamps.as_mut() {
            s.pub_ns = teleop_protocol::time::unix_now_ns().max(s.rx_ns);
        }
        lock(&self.shared.ghost).on_sent(unix_now_ns(), cmd.engaged, cmd.delta.p, cmd.delta.r);
        let body = encode(&cmd).map_err(|e| LinkError::Encode {
            what: "DeltaCommand",
            cause: e.to_string(),
        })?;
        self.cmd_pub
            .put(body)
            .await
            .map_err(zerr("publishing a command"))
    }

    /// Publishes an emergency stop from this operator.
    pub async fn estop(&self, reason: &str) -> Result<(), LinkError> {
        publish_estop(&self.estop_pub, self.shared.op.as_str(), reason).await
    }

    /// Releases the lease, withdraws the liveliness token and stops the tasks. The session
    /// stays open (the caller owns it).
    pub async fn close(&self) {
        for t in lock(&self.tasks).drain(..) {
            t.abort();
        }
        if lock(&self.shared.lease).held {
            match lease_query(
                &self.session,
                &self.keys,
                self.lease_form,
                &self.shared.op,
                LeaseAction::Release,
                self.query_timeout,
            )
            .await
            {
                Some(r) => tracing::info!(granted = r.granted, "lease released"),
                None => {
                    tracing::warn!("no reply to the lease release; the site's TTL will expire it")
                }
            }
            lock(&self.shared.lease).held = false;
        }
        lock(&self.subs).clear();
        let token = lock(&self.token).take();
        if let Some(t) = token {
            if let Err(e) = t.undeclare().await {
                tracing::debug!(error = %e, "liveliness undeclare failed");
            }
        }
    }
}

async fn estop_publisher(session: &Session, keys: &Keys) -> Result<Publisher<'static>, LinkError> {
    session
        .declare_publisher(keys.estop())
        .priority(Priority::RealTime)
        .congestion_control(CongestionControl::Block)
        .encoding(Encoding::APPLICATION_JSON)
        .await
        .map_err(zerr("declaring the e-stop publisher"))
}

async fn publish_estop(
    p: &Publisher<'static>,
    source: &str,
    reason: &str,
) -> Result<(), LinkError> {
    let msg = EStop {
        source: source.to_owned(),
        reason: reason.to_owned(),
        t_ns: unix_now_ns(),
    };
    let body = encode(&msg).map_err(|e| LinkError::Encode {
        what: "EStop",
        cause: e.to_string(),
    })?;
    p.put(body).await.map_err(zerr("publishing the e-stop"))?;
    tracing::warn!(source, reason, "e-stop published");
    Ok(())
}

/// Publishes one e-stop on `session` (the `teleop-operator estop` subcommand). Waits up to
/// `wait` for a matching subscriber (the site) first, so a freshly opened session does not
/// publish into the void; returns whether one matched.
pub async fn send_estop(
    session: &Session,
    cell: &CellId,
    source: &str,
    reason: &str,
    wait: Duration,
) -> Result<bool, LinkError> {
    let keys = Keys::new(cell);
    let p = estop_publisher(session, &keys).await?;
    let deadline = Instant::now() + wait;
    let matched = loop {
        let m = p
            .matching_status()
            .await
            .map_err(zerr("checking e-stop subscribers"))?
            .matching();
        if m || Instant::now() >= deadline {
            break m;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    publish_estop(&p, source, reason).await?;
    Ok(matched)
}

/// A fetcher of the URDF from the site's `robot_description` queryable, for the rosbridge
/// `/rosapi/get_param` service.
pub fn robot_description_fetcher(
    session: Session,
    cell: &CellId,
) -> impl Fn() -> crate::rosbridge::ParamFuture + Send + Sync + 'static {
    let key = Keys::new(cell).robot_description();
    move || {
        Box::pin(fetch_text(
            session.clone(),
            key.clone(),
            Duration::from_secs(3),
        ))
    }
}

async fn fetch_text(session: Session, key: String, timeout: Duration) -> Result<String, String> {
    let replies = session
        .get(&key)
        .timeout(timeout)
        .await
        .map_err(|e| format!("query {key} failed: {e}"))?;
    let Ok(reply) = replies.recv_async().await else {
        return Err(format!("no reply from {key} (is the robot site running?)"));
    };
    match reply.result() {
        Ok(sample) => sample
            .payload()
            .try_to_string()
            .map(|s| s.into_owned())
            .map_err(|e| format!("{key} replied with non-UTF-8 text: {e}")),
        Err(e) => {
            let why = e
                .payload()
                .try_to_string()
                .map(|s| s.into_owned())
                .unwrap_or_default();
            Err(format!("{key} replied with an error: {why}"))
        }
    }
}

/// One lease query (`acquire`, `renew` or `release`) for `op` on the lease key of `form`; the
/// first valid reply, or `None` when nothing answered within `timeout` (also used by
/// [`crate::check`]).
pub async fn lease_query(
    session: &Session,
    keys: &Keys,
    form: LeaseForm,
    op: &OperatorId,
    action: LeaseAction,
    timeout: Duration,
) -> Option<LeaseReply> {
    let replies = match session
        .get(keys.lease_selector_in(form, op, action))
        .timeout(timeout)
        .await
    {
        Ok(r) => r,
        Err(e) => {
            tracing::debug!(error = %e, "lease query failed");
            return None;
        }
    };
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        match decode_valid::<LeaseReply>(&sample.payload().to_bytes()) {
            Ok(r) => return Some(r.into_inner()),
            Err(e) => tracing::warn!(error = %e, "bad lease reply"),
        }
    }
    None
}

async fn lease_loop(
    session: Session,
    keys: Keys,
    shared: Arc<Shared>,
    form: LeaseForm,
    renew: Duration,
    timeout: Duration,
) {
    let ttl = Duration::from_secs(1);
    let mut tick = tokio::time::interval(renew);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let held = lock(&shared.lease).held;
        let action = if held {
            LeaseAction::Renew
        } else {
            LeaseAction::Acquire
        };
        let reply = lease_query(&session, &keys, form, &shared.op, action, timeout).await;
        let before = shared.state();
        {
            let mut lease = lock(&shared.lease);
            match reply {
                Some(r) if r.granted => {
                    if !lease.held {
                        tracing::info!(op = %shared.op, "lease granted");
                    }
                    lease.held = true;
                    lease.holder = Some(shared.op.as_str().to_owned());
                    lease.last_granted = Some(Instant::now());
                }
                Some(r) => {
                    if lease.held {
                        tracing::warn!(reason = ?r.reason, holder = ?r.holder, "lease lost");
                        lease.losses += 1;
                    }
                    lease.held = false;
                    lease.holder = r.holder;
                }
                None => {
                    // No answer: keep the lease until the site's TTL must have expired it.
                    if lease.held && lease.last_granted.is_none_or(|t| t.elapsed() >= ttl) {
                        tracing::warn!("lease renewals unanswered for 1 s; lease considered lost");
                        lease.losses += 1;
                        lease.held = false;
                        lease.holder = None;
                    }
                }
            }
        }
        shared.publish_status(shared.state() != before);
    }
}

async fn forwarders(
    session: &Session,
    keys: &Keys,
    settings: &LinkSettings,
    bridge: &Bridge,
    shared: &Arc<Shared>,
) -> Result<Vec<Subscriber<()>>, LinkError> {
    let style = settings.style;
    let rates = settings.rates;
    let topics = bridge.topics();
    let mut subs = Vec::new();

    if let Some(topic) = topics.outbound_topic(OutboundKind::JointStates) {
        let (b, topic, gate) = (
            bridge.clone(),
            topic.to_owned(),
            RateGate::new(rates.joint_states_hz),
        );
        subs.push(
            subscribe(session, keys.joint_states(), "joint_states", move |bytes| {
                if !b.has_subscribers(&topic) || !gate.pass() {
                    return Ok(());
                }
                let js = decode_valid::<JointState>(bytes)?;
                b.publish(&topic, msgs::joint_state_msg(style, &js));
                Ok(())
            })
            .await?,
        );
    }
    if let Some(topic) = topics.outbound_topic(OutboundKind::Wrench) {
        let (b, topic, gate) = (
            bridge.clone(),
            topic.to_owned(),
            RateGate::new(rates.wrench_hz),
        );
        let seq = std::sync::atomic::AtomicU64::new(0);
        subs.push(
            subscribe(session, keys.wrench(), "wrench", move |bytes| {
                if !b.has_subscribers(&topic) || !gate.pass() {
                    return Ok(());
                }
                let w = decode_valid::<Wrench>(bytes)?;
                let n = seq.fetch_add(1, Ordering::Relaxed);
                b.publish(&topic, msgs::wrench_msg(style, &w, n));
                Ok(())
            })
            .await?,
        );
    }
    {
        let topic = topics
            .outbound_topic(OutboundKind::EePose)
            .map(str::to_owned);
        let ghosts = GhostTopics {
            style,
            target: topics
                .outbound_topic(OutboundKind::SiteTarget)
                .map(str::to_owned),
            commanded: topics
                .outbound_topic(OutboundKind::CommandedPose)
                .map(str::to_owned),
            predicted: topics
                .outbound_topic(OutboundKind::PredictedPose)
                .map(str::to_owned),
        };
        let (b, sh, gate) = (
            bridge.clone(),
            shared.clone(),
            RateGate::new(rates.ee_pose_hz),
        );
        let seq = std::sync::atomic::AtomicU64::new(0);
        subs.push(
            subscribe(session, keys.ee_pose(), "ee_pose", move |bytes| {
                if !gate.pass() {
                    return Ok(());
                }
                let e = decode_valid::<EePose>(bytes)?;
                let n = seq.fetch_add(1, Ordering::Relaxed);
                if let Some(topic) = &topic
                    && b.has_subscribers(topic)
                {
                    b.publish(topic, msgs::ee_pose_msg(style, &e, n));
                }
                sh.on_ee_pose(&e, &b, &ghosts, n);
                Ok(())
            })
            .await?,
        );
    }
    let sh = shared.clone();
    subs.push(
        subscribe(session, keys.status(), "status", move |bytes| {
            decode_valid::<SiteStatus>(bytes)?;
            // Forward the site's JSON as sent (fields added by newer sites survive).
            let raw: Value =
                serde_json::from_slice(bytes).map_err(teleop_protocol::CodecError::from)?;
            *lock(&sh.last_status) = Some(raw);
            sh.publish_status(false);
            Ok(())
        })
        .await?,
    );
    Ok(subs)
}

/// The ghost topics a site end-effector sample feeds.
struct GhostTopics {
    style: HeaderStyle,
    target: Option<String>,
    commanded: Option<String>,
    predicted: Option<String>,
}

/// A callback subscriber that counts and logs (rate-limited) the samples `f` refuses.
async fn subscribe<F>(
    session: &Session,
    key: String,
    what: &'static str,
    f: F,
) -> Result<Subscriber<()>, LinkError>
where
    F: Fn(&[u8]) -> Result<(), teleop_protocol::InboundError> + Send + Sync + 'static,
{
    let bad = std::sync::atomic::AtomicU64::new(0);
    let log_gate = RateGate::new(1.0);
    session
        .declare_subscriber(key)
        .callback(move |s: Sample| {
            if s.kind() != SampleKind::Put {
                return;
            }
            if let Err(e) = f(&s.payload().to_bytes()) {
                let n = bad.fetch_add(1, Ordering::Relaxed) + 1;
                if log_gate.pass() {
                    tracing::warn!(topic = what, code = e.code(), error = %e, dropped = n, "site sample refused");
                }
            }
        })
        .await
        .map_err(zerr("subscribing to site feedback"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Passes of `gate` over arrivals at these offsets (µs) from a common start.
    fn passes(gate: &RateGate, arrivals_us: impl Iterator<Item = u64>) -> usize {
        let t0 = Instant::now();
        arrivals_us
            .filter(|us| gate.pass_at(t0 + Duration::from_micros(*us)))
            .count()
    }

    #[test]
    fn jittered_stream_below_the_limit_passes_whole() {
        // 286 Hz with every 10th sample 3 ms late, so it lands 0.5 ms before the next one.
        let arrivals = (0..10_000u64).map(|k| k * 3500 + if k % 10 == 5 { 3000 } else { 0 });
        assert_eq!(passes(&RateGate::new(1000.0), arrivals), 10_000);
    }

    #[test]
    fn faster_stream_is_capped_at_the_average_rate() {
        // 286 Hz for 35 s through a 60 Hz gate: 60 Hz on average (+ the initial burst).
        let n = passes(&RateGate::new(60.0), (0..10_000u64).map(|k| k * 3500));
        let expected = 35.0 * 60.0;
        assert!(
            (n as f64 - expected).abs() <= f64::from(RATE_BURST) + 1.0,
            "{n} passed, expected about {expected}"
        );
    }

    #[test]
    fn burst_is_bounded() {
        let gate = RateGate::new(10.0);
        assert_eq!(
            passes(&gate, std::iter::repeat_n(0, 20)),
            RATE_BURST as usize
        );
    }
}
