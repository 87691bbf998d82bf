//! The site's Zenoh side (docs/CONTRACT.md §4): declares the entities and spawns the tasks; every
//! decision is made by a pure handler elsewhere, with the time passed in.
//!
//! - commands, e-stops, lease queries, liveliness and clock replies → [`Desk`]
//!   (`site::intake`), under one short lock; after each, the values the control thread needs
//!   ([`Signals`]: lease deadline, link one-way latency, latency p95) are written into
//!   `ControlShared` atomics, still under the lock so they are never written out of order. The
//!   control thread decides the lease-expiry hold, the latency hold and the speed scale from
//!   them (`site::watch`); nothing here can stall them.
//! - feedback, status and events → `site::publish`, its own task.
//!
//! The lease is served on two queryables that share one handler: the docs/CONTRACT.md §4 key
//! `teleop/{cell}/site/lease` (operator in the `op=` parameter; refused with a reason naming the
//! keyed form when `lease.legacy_selector = false`) and the keyed `teleop/{cell}/site/lease/*`
//! (operator in the key, so a router ACL can bind it).
//!
//! Owns: the Zenoh session, its entities and tasks, and moving bytes between them and the
//! handlers: a payload's size is checked before it is copied (above the protocol cap it is never
//! copied), and the recorder takes a copy only within its byte budget.
//! Must never: block the control thread, read the wall clock for a receive time or an exchange
//! stamp (only the one `WallClock` mapping), hold a lock across an `.await`, or share a lock with
//! the control thread.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use teleop_protocol::camera::{CameraDrawn, KeyframeReply, VIDEO_H264};
use teleop_protocol::keys::LeaseForm;
use teleop_protocol::messages::*;
use teleop_protocol::time::ClockExchange;
use teleop_protocol::{Keys, MAX_PAYLOAD_BYTES, decode, decode_valid, encode};
use zenoh::Wait;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;

use super::clock::Now;
use super::control::{ControlShared, Request, Snapshot, WallClock};
use super::intake::{CmdVerdict, Counter, Desk, Notice, Payload, Refusal, Signals};
use super::live::SiteLive;
use super::publish::{self, Outgoing, Publishers, StatusParts};
use crate::camera::{CameraHub, CameraNotice};
use crate::melfa::mono_now_ns;
use crate::pipeline::supervisor::HoldReason;
use crate::record::{JsonTopic, RecordSink};

/// Zenoh-side failures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NetError {
    /// Opening the session or declaring an entity failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

fn zerr(e: impl std::fmt::Display) -> NetError {
    NetError::Zenoh(e.to_string())
}

/// Counters kept on the Zenoh side.
#[derive(Debug, Default)]
pub struct NetCounters {
    /// Payloads that failed the size cap, decoding or validation.
    pub invalid: AtomicU64,
    /// Commands from an operator without the lease.
    pub unauthorized: AtomicU64,
    /// E-stops received.
    pub estops: AtomicU64,
}

/// Static facts for status.
#[derive(Debug, Clone)]
pub struct NetInfo {
    /// Filter name.
    pub filter: FilterKind,
    /// Controller kind.
    pub controller: ControllerKind,
    /// Cycle, ms.
    pub cycle_ms: f64,
    /// Lease TTL, ns.
    pub lease_ttl_ns: u64,
    /// Whether the docs/CONTRACT.md §4 lease selector (`…/site/lease?op=ID;…`) is honoured
    /// (`lease.legacy_selector`); the keyed form always is.
    pub lease_legacy_selector: bool,
    /// Feedback rate, Hz.
    pub feedback_hz: f64,
    /// Status rate, Hz.
    pub status_hz: f64,
    /// Clock-sync rate, Hz.
    pub clock_sync_hz: f64,
    /// Effective configuration JSON.
    pub config_json: String,
    /// URDF text.
    pub urdf: String,
    /// The contact mode (`[contact] mode`).
    pub contact: crate::pipeline::ContactMode,
}

/// How often the lease expiry is announced and the signals refreshed (the latency p95 ages out
/// of its window between commands), ms.
const REFRESH_MS: u64 = 50;

pub(super) struct Inner {
    pub(super) keys: Keys,
    pub(super) info: NetInfo,
    pub(super) shared: Arc<ControlShared>,
    recorder: Option<RecordSink>,
    /// The live Foxglove view, fed what the recorder is fed (`site::live`).
    pub(super) live: Option<Arc<SiteLive>>,
    counters: NetCounters,
    pub(super) desk: Mutex<Desk>,
    pub(super) fault: Mutex<Option<FaultInfo>>,
    clock: WallClock,
    events: tokio::sync::mpsc::Sender<Outgoing>,
    clock_wake: tokio::sync::Notify,
    log_limit: AtomicU64,
    /// The latency ledger's window for the status (fed by the publisher task).
    pub(super) ledger: Mutex<super::ledger::LedgerWindow>,
    /// The cameras, when the site has any.
    cameras: Option<Arc<CameraHub>>,
}

/// The status's latency ledger covers the commands of the last this many ns.
const LEDGER_WINDOW_NS: u64 = 5_000_000_000;

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A poisoned lock only means a panic elsewhere mid-update of plain data; keep going.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The payload of a sample, its size checked before any copy.
fn with_payload<R>(z: &ZBytes, f: impl FnOnce(Payload<'_>) -> R) -> R {
    let len = z.len();
    if len > MAX_PAYLOAD_BYTES {
        f(Payload::TooLarge { len })
    } else {
        f(Payload::of(&z.to_bytes()))
    }
}

impl Inner {
    /// The site's time now: monotonic, mapped once to wall time.
    pub(super) fn now(&self) -> Now {
        Now::at(&self.clock, mono_now_ns())
    }

    pub(super) fn record(&self, topic: JsonTopic, log_time_ns: u64, data: Vec<u8>) {
        if let Some(l) = &self.live {
            l.json(topic, log_time_ns, &data);
        }
        if let Some(r) = &self.recorder {
            r.push_json(topic, log_time_ns, data);
        }
    }

    fn notify(&self, notice: Notice, state: Option<SiteState>) {
        let _ = self.events.try_send((notice, state));
    }

    /// Tells the control thread (called with the desk locked, so writes never reorder).
    fn signal(&self, s: Signals) {
        self.shared.set_lease_deadline(s.lease_deadline_ns);
        self.shared.set_link_one_way(s.link_one_way_ns);
        self.shared.set_latency_p95(s.latency_p95_ns);
    }

    /// Runs `f` on the desk and then signals the control thread, under one lock.
    fn with_desk<R>(&self, now: Now, f: impl FnOnce(&mut Desk) -> R) -> R {
        let mut d = lock(&self.desk);
        let r = f(&mut d);
        self.signal(d.signals(now));
        r
    }

    /// At most ~1 warning per second about bad input.
    fn warn_limited(&self, msg: impl FnOnce() -> String) {
        let now_s = mono_now_ns() / 1_000_000_000;
        if self.log_limit.swap(now_s, Ordering::Relaxed) != now_s {
            tracing::warn!("{}", msg());
        }
    }

    fn reject(&self, r: &Refusal, t_ns: u64) {
        let j = serde_json::json!({"t_ns": t_ns, "op": r.op, "seq": r.seq,
                                   "code": r.code, "reason": r.reason});
        self.record(JsonTopic::Rejects, t_ns, j.to_string().into_bytes());
    }

    fn on_cmd(&self, key: &str, payload: Payload<'_>) {
        let now = self.now();
        if let (Some(r), Some(bytes)) = (&self.recorder, payload.recordable()) {
            r.push_json_copy(JsonTopic::OperatorCmd, now.wall_ns, bytes);
        }
        if let (Some(l), Some(bytes)) = (&self.live, payload.recordable()) {
            l.json(JsonTopic::OperatorCmd, now.wall_ns, bytes);
        }
        let verdict = {
            let mut d = lock(&self.desk);
            let v = d.on_cmd(key, payload, now);
            if matches!(v, CmdVerdict::Admit { .. }) {
                // Before the command reaches the inbox: the renewed deadline is what the
                // control thread sees when it engages on it.
                self.signal(d.signals(now));
            }
            v
        };
        match verdict {
            CmdVerdict::Admit {
                inbound,
                first_unsynced,
            } => {
                if first_unsynced {
                    let op = inbound.cmd.op.clone();
                    self.notify(
                        Notice {
                            kind: EventKind::Watchdog,
                            code: "clock_unsynced".into(),
                            message: format!(
                                "{op}'s clock offset is unknown (no clock exchange with its \
                                 session yet): its commands do not move the arm"
                            ),
                            op: Some(op),
                        },
                        None,
                    );
                }
                self.shared.admit(inbound);
            }
            CmdVerdict::Refuse(r) => {
                match r.counter {
                    Counter::Invalid => {
                        self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                        self.warn_limited(|| format!("invalid command on {key}: {}", r.reason));
                    }
                    Counter::Unauthorized => {
                        self.counters.unauthorized.fetch_add(1, Ordering::Relaxed);
                    }
                }
                self.reject(&r, now.wall_ns);
            }
        }
    }

    /// A viewer's draw report: judged on the site clock with the reporting operator's clock
    /// offset, recorded on `/site/camera_ledger`, counted in the status window.
    fn on_camera_drawn(&self, key: &str, payload: Payload<'_>) {
        let Some(hub) = &self.cameras else {
            return;
        };
        let decoded = match (self.keys.operator_of(key), payload) {
            (Some(op), Payload::Bytes(b)) => decode_valid::<CameraDrawn>(b)
                .map(|d| (op, d))
                .map_err(|e| e.to_string()),
            (None, _) => Err(format!("{key} is not an operator's key")),
            (_, Payload::TooLarge { len }) => Err(format!("{len} bytes")),
        };
        let (op, drawn) = match decoded {
            Ok(x) => x,
            Err(e) => {
                self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                self.warn_limited(|| format!("invalid camera draw report on {key}: {e}"));
                return;
            }
        };
        let now = self.now();
        let offset = lock(&self.desk).clock_offset_ns(&op);
        let entry = hub.ledger().drawn(op.as_str(), &drawn, offset, now.mono_ns);
        if let Ok(e) = entry {
            self.record(JsonTopic::CameraLedger, now.wall_ns, e.to_json(now.wall_ns));
        }
    }

    /// A camera failed or recovered: an event (the status carries the error meanwhile).
    pub(crate) fn camera_notice(&self, n: CameraNotice) {
        let (code, message) = match n {
            CameraNotice::Failed {
                name,
                error,
                retry_ms,
            } => (
                "camera_failed",
                format!("camera {name}: {error}; retrying every {retry_ms} ms or more"),
            ),
            CameraNotice::Recovered { name } => (
                "camera_recovered",
                format!("camera {name} delivers pictures again"),
            ),
        };
        self.notify(
            Notice {
                kind: EventKind::Camera,
                code: code.into(),
                message,
                op: None,
            },
            None,
        );
    }

    fn on_estop(&self, payload: Payload<'_>) {
        // The latch first, for every message, valid or not: someone pressed a button.
        self.shared.raise_estop();
        let now = self.now();
        let v = self.with_desk(now, |d| d.on_estop(payload));
        let former = v.former_holder.as_ref().map(|o| o.to_string());
        let source = match (&v.estop, &v.error) {
            (Some(e), _) => {
                self.counters.estops.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(
                    "E-STOP from {:?}: {:?}; lease revoked from {former:?}",
                    e.source,
                    e.reason
                );
                e.source.clone()
            }
            (None, err) => {
                self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                tracing::warn!("E-STOP with an invalid payload ({err:?}); stopping anyway");
                "unknown".to_owned()
            }
        };
        *lock(&self.fault) = Some(v.fault);
        self.notify(
            Notice {
                kind: EventKind::Estop,
                code: "estop_received".into(),
                message: format!("e-stop from {source}"),
                op: None,
            },
            Some(SiteState::Estop),
        );
    }

    fn on_lease(&self, form: LeaseForm, key: &str, params: &str) -> LeaseReply {
        let now = self.now();
        let a = self.with_desk(now, |d| d.on_lease(form, key, params, now));
        if a.malformed {
            self.counters.invalid.fetch_add(1, Ordering::Relaxed);
            self.warn_limited(|| {
                format!("lease query {key}?{params} refused: {:?}", a.reply.reason)
            });
        }
        if let Some(op) = &a.new_holder {
            // A fresh holder may count its seq from 1 again; sync its clock now, not at the
            // next tick.
            let _ = self.shared.forget.force_push(op.to_string());
            self.clock_wake.notify_one();
        }
        if let Some(n) = a.notice {
            self.notify(n, None);
        }
        a.reply
    }

    fn on_liveliness(&self, key: &str, kind: SampleKind) {
        let Some(op) = self.keys.operator_of(key) else {
            return;
        };
        let now = self.now();
        let appeared = kind == SampleKind::Put;
        let out = self.with_desk(now, |d| d.on_token(&op, appeared, now));
        if out.forget {
            let _ = self.shared.forget.force_push(op.to_string());
        }
        if out.revoked {
            self.shared
                .request(Request::Hold(HoldReason::LivelinessLost));
            self.notify(
                Notice {
                    kind: EventKind::Lease,
                    code: "lease_revoked".into(),
                    message: format!("{op} lost liveliness; lease revoked"),
                    op: Some(op.to_string()),
                },
                None,
            );
        }
    }

    /// One clock exchange with the holder, if there is one.
    async fn exchange_clock(&self, session: &zenoh::Session) {
        let Some((op, generation)) = lock(&self.desk).clock_target(self.now()) else {
            return;
        };
        let t0 = self.now();
        let Ok(replies) = session
            .get(self.keys.clock(&op))
            .timeout(Duration::from_millis(500))
            .await
        else {
            return;
        };
        let Ok(reply) = replies.recv_async().await else {
            return;
        };
        let t2 = self.now();
        let Ok(sample) = reply.result() else { return };
        let Ok(c) = with_payload(sample.payload(), |p| match p {
            Payload::Bytes(b) => decode::<ClockReply>(b).map_err(|_| ()),
            Payload::TooLarge { .. } => Err(()),
        }) else {
            return;
        };
        let x = ClockExchange {
            t0_site_ns: t0.wall_ns,
            t1_remote_ns: c.t_ns,
            t2_site_ns: t2.wall_ns,
        };
        self.with_desk(t2, |d| d.on_clock_reply(&op, generation, x));
    }

    pub(super) fn status(&self, snap: Option<&Snapshot>, state: Option<SiteState>) -> SiteStatus {
        let now = self.now();
        let view = lock(&self.desk).status_view(now);
        publish::status(StatusParts {
            info: &self.info,
            snap,
            state_override: state,
            view,
            speed_scale: self.shared.speed_scale(),
            invalid: self.counters.invalid.load(Ordering::Relaxed),
            unauthorized: self.counters.unauthorized.load(Ordering::Relaxed),
            recorder_dropped: self.recorder.as_ref().map_or(0, |r| r.dropped()),
            fault: lock(&self.fault).clone(),
            ledger: lock(&self.ledger).summary(now.mono_ns),
            cameras: self
                .cameras
                .as_ref()
                .map(|c| c.status(now.mono_ns, now.wall_ns))
                .unwrap_or_default(),
            camera_ms: self
                .cameras
                .as_ref()
                .and_then(|c| c.ledger().summary(now.mono_ns)),
            t_ns: now.wall_ns,
        })
    }
}

/// What the Zenoh side feeds besides Zenoh: the recording, the live Foxglove view, the cameras'
/// status and delay ledger.
#[derive(Default)]
pub struct NetSinks {
    /// The recorder's queue.
    pub recorder: Option<RecordSink>,
    /// The live Foxglove view.
    pub live: Option<Arc<SiteLive>>,
    /// The cameras.
    pub cameras: Option<Arc<CameraHub>>,
}

/// A running Zenoh side. Dropping it undeclares everything.
pub struct Net {
    inner: Arc<Inner>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    _token: zenoh::liveliness::LivelinessToken,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
    session: zenoh::Session,
    camera_publishers: Vec<zenoh::pubsub::Publisher<'static>>,
}

impl std::fmt::Debug for Net {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Net")
            .field("keys", &self.inner.keys)
            .finish()
    }
}

/// The largest message the site's Zenoh session reassembles, bytes (Zenoh's own default is
/// 1 GiB). Nothing the site receives is legitimately larger than a command (64 KiB,
/// docs/CONTRACT.md §5); without this a peer could make Zenoh buffer a huge fragmented message
/// before our size check sees it. Larger messages are dropped by Zenoh. A site in router mode drops
/// them for everyone it routes; a `config_file` sets its own value.
pub const ZENOH_MAX_MESSAGE_BYTES: usize = 1 << 20;

/// Builds a Zenoh configuration from our `[zenoh]` section.
pub fn zenoh_config(z: &crate::config::ZenohConfig) -> Result<zenoh::Config, NetError> {
    let mut c = match &z.config_file {
        Some(p) => zenoh::Config::from_file(p).map_err(zerr)?,
        None => zenoh::Config::default(),
    };
    let set = |c: &mut zenoh::Config, k: &str, v: serde_json::Value| {
        c.insert_json5(k, &v.to_string())
            .map_err(|e| NetError::Zenoh(format!("{k}: {e}")))
    };
    set(&mut c, "mode", serde_json::json!(z.mode.as_str()))?;
    if !z.listen.is_empty() {
        set(&mut c, "listen/endpoints", serde_json::json!(z.listen))?;
    }
    if !z.connect.is_empty() {
        set(&mut c, "connect/endpoints", serde_json::json!(z.connect))?;
    }
    set(
        &mut c,
        "scouting/multicast/enabled",
        serde_json::json!(z.multicast),
    )?;
    if z.config_file.is_none() {
        set(
            &mut c,
            "transport/link/rx/max_message_size",
            serde_json::json!(ZENOH_MAX_MESSAGE_BYTES),
        )?;
    }
    Ok(c)
}

type Queryable = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>;

impl Net {
    /// Opens the session and declares everything. `clock` is the site's one monotonic → wall
    /// mapping (the control thread's).
    pub async fn start(
        zcfg: zenoh::Config,
        keys: Keys,
        info: NetInfo,
        shared: Arc<ControlShared>,
        clock: WallClock,
        sinks: NetSinks,
    ) -> Result<Self, NetError> {
        let NetSinks {
            recorder,
            live,
            cameras,
        } = sinks;
        let session = zenoh::open(zcfg).await.map_err(zerr)?;
        let (ev_tx, ev_rx) = tokio::sync::mpsc::channel::<Outgoing>(256);
        let inner = Arc::new(Inner {
            desk: Mutex::new(Desk::new(
                keys.clone(),
                info.lease_legacy_selector,
                info.lease_ttl_ns,
            )),
            keys,
            info,
            shared,
            recorder,
            live,
            counters: NetCounters::default(),
            fault: Mutex::new(None),
            clock,
            events: ev_tx,
            clock_wake: tokio::sync::Notify::new(),
            log_limit: AtomicU64::new(0),
            ledger: Mutex::new(super::ledger::LedgerWindow::new(LEDGER_WINDOW_NS)),
            cameras,
        });
        let k = inner.keys.clone();

        let i = inner.clone();
        let cmd_sub = session
            .declare_subscriber(k.cmd_all())
            .callback(move |s| {
                let key = s.key_expr().as_str();
                with_payload(s.payload(), |p| i.on_cmd(key, p));
            })
            .await
            .map_err(zerr)?;

        let i = inner.clone();
        let estop_sub = session
            .declare_subscriber(k.estop())
            .callback(move |s| with_payload(s.payload(), |p| i.on_estop(p)))
            .await
            .map_err(zerr)?;

        let i = inner.clone();
        let drawn_sub = session
            .declare_subscriber(k.camera_drawn_all())
            .callback(move |s| {
                let key = s.key_expr().as_str();
                with_payload(s.payload(), |p| i.on_camera_drawn(key, p));
            })
            .await
            .map_err(zerr)?;

        let token = session
            .liveliness()
            .declare_token(k.alive_site())
            .await
            .map_err(zerr)?;

        let json_pub = |key: String, p: Priority, express: bool, cc: CongestionControl| {
            let s = session.clone();
            async move {
                s.declare_publisher(key)
                    .priority(p)
                    .express(express)
                    .congestion_control(cc)
                    .encoding(Encoding::APPLICATION_JSON)
                    .await
                    .map_err(zerr)
            }
        };
        use CongestionControl::{Block, Drop};
        use Priority::{Data, InteractiveLow};
        let publishers = Publishers {
            joint_states: json_pub(k.joint_states(), InteractiveLow, true, Drop).await?,
            ee_pose: json_pub(k.ee_pose(), InteractiveLow, true, Drop).await?,
            wrench: json_pub(k.wrench(), InteractiveLow, true, Drop).await?,
            status: json_pub(k.status(), Data, false, Block).await?,
            events: json_pub(k.events(), Data, false, Block).await?,
        };

        let mut tasks = Vec::new();

        // Queryables: lease (both forms), config, robot_description, reset.
        let q_lease = session.declare_queryable(k.lease()).await.map_err(zerr)?;
        let q_lease_keyed = session
            .declare_queryable(k.lease_all())
            .await
            .map_err(zerr)?;
        let q_cfg = session.declare_queryable(k.config()).await.map_err(zerr)?;
        let q_urdf = session
            .declare_queryable(k.robot_description())
            .await
            .map_err(zerr)?;
        let q_reset = session
            .declare_queryable(reset_key(&k))
            .await
            .map_err(zerr)?;

        for (q, form) in [
            (q_lease, LeaseForm::Legacy),
            (q_lease_keyed, LeaseForm::Keyed),
        ] {
            tasks.push(tokio::spawn(serve_lease(inner.clone(), q, form)));
        }
        let i = inner.clone();
        tasks.push(tokio::spawn(async move {
            while let Ok(q) = q_cfg.recv_async().await {
                let _ = q
                    .reply(q.key_expr().clone(), i.info.config_json.clone())
                    .encoding(Encoding::APPLICATION_JSON)
                    .await;
            }
        }));
        let i = inner.clone();
        tasks.push(tokio::spawn(async move {
            while let Ok(q) = q_urdf.recv_async().await {
                let _ = q
                    .reply(q.key_expr().clone(), i.info.urdf.clone())
                    .encoding(Encoding::TEXT_PLAIN)
                    .await;
            }
        }));
        let i = inner.clone();
        tasks.push(tokio::spawn(async move {
            while let Ok(q) = q_reset.recv_async().await {
                // The fault text is cleared by the control thread's `reset` event when the
                // reset takes effect (`publish::on_control_event`), not here: the e-stop latch
                // may refuse it, or the controller's R3 reset may fail.
                let ok = i.shared.request_reset();
                i.notify(
                    Notice {
                        kind: EventKind::Reset,
                        code: "reset_requested".into(),
                        message: format!("reset requested ({})", q.parameters().as_str()),
                        op: None,
                    },
                    None,
                );
                let body = serde_json::json!({"accepted": ok}).to_string();
                let _ = q
                    .reply(q.key_expr().clone(), body)
                    .encoding(Encoding::APPLICATION_JSON)
                    .await;
            }
        }));

        // Operators' liveliness: a token is a session (its clock); the holder's loss → hold
        // and release.
        let live = session
            .liveliness()
            .declare_subscriber(k.alive_operator_all())
            .history(true)
            .await
            .map_err(zerr)?;
        let i = inner.clone();
        tasks.push(tokio::spawn(async move {
            while let Ok(s) = live.recv_async().await {
                i.on_liveliness(s.key_expr().as_str(), s.kind());
            }
        }));

        // Clock sync with the lease holder: at clock_sync_hz, and at once for a new holder.
        let i = inner.clone();
        let s = session.clone();
        tasks.push(tokio::spawn(async move {
            let period = Duration::from_secs_f64(1.0 / i.info.clock_sync_hz);
            let mut tick = tokio::time::interval(period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    _ = i.clock_wake.notified() => {}
                }
                i.exchange_clock(&s).await;
            }
        }));

        // Lease expiry announcements and the signals' refresh.
        let i = inner.clone();
        tasks.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(REFRESH_MS));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                tick.tick().await;
                let now = i.now();
                if let Some(n) = i.with_desk(now, |d| d.tick(now)) {
                    i.notify(n, None);
                }
            }
        }));

        tasks.push(tokio::spawn(publish::run(inner.clone(), publishers, ev_rx)));

        // Cameras: each one's access units (the one binary payload: Data, express, Drop; a
        // frame lost in transit is a `seq` gap the viewer recovers from with a keyframe
        // request), and its keyframe queryable (rate-limited per camera).
        let mut camera_publishers = Vec::new();
        if let Some(hub) = inner.cameras.clone() {
            for cam in hub.cameras() {
                camera_publishers.push(
                    session
                        .declare_publisher(k.camera(&cam.name))
                        .priority(Data)
                        .express(true)
                        .congestion_control(Drop)
                        .encoding(Encoding::from(VIDEO_H264))
                        .await
                        .map_err(zerr)?,
                );
                let q = session
                    .declare_queryable(k.camera_keyframe(&cam.name))
                    .await
                    .map_err(zerr)?;
                let (i, cam) = (inner.clone(), cam.clone());
                tasks.push(tokio::spawn(async move {
                    while let Ok(q) = q.recv_async().await {
                        let accepted = cam.request_keyframe(i.now().mono_ns);
                        if let Ok(body) = encode(&KeyframeReply { accepted }) {
                            let _ = q
                                .reply(q.key_expr().clone(), body)
                                .encoding(Encoding::APPLICATION_JSON)
                                .await;
                        }
                    }
                }));
            }
        }

        Ok(Self {
            inner,
            tasks,
            _token: token,
            _subs: vec![cmd_sub, estop_sub, drawn_sub],
            session,
            camera_publishers,
        })
    }

    /// The session (for in-process tools and tests).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// The cameras' publishers, in camera order (moved to the cameras' encoder threads once).
    pub fn take_camera_publishers(&mut self) -> Vec<zenoh::pubsub::Publisher<'static>> {
        std::mem::take(&mut self.camera_publishers)
    }

    /// A sender of camera notices into the site's event stream, for the camera threads.
    pub fn camera_notices(&self) -> Box<dyn Fn(CameraNotice) + Send + Sync> {
        let i = self.inner.clone();
        Box::new(move |n| i.camera_notice(n))
    }

    /// The current status, as published.
    pub fn status(&self) -> SiteStatus {
        let snap = self.inner.shared.latest();
        self.inner.status(snap.as_ref(), None)
    }

    /// Stops the tasks and closes the session.
    pub async fn close(self) {
        for t in &self.tasks {
            t.abort();
        }
        let _ = self.session.close().await;
    }

    /// Blocking close, for drop paths outside async code.
    pub fn close_blocking(self) {
        for t in &self.tasks {
            t.abort();
        }
        let _ = self.session.close().wait();
    }
}

/// Answers the lease queries of one queryable (`form` says which key it is on).
async fn serve_lease(i: Arc<Inner>, q_lease: Queryable, form: LeaseForm) {
    while let Ok(q) = q_lease.recv_async().await {
        let reply = i.on_lease(form, q.key_expr().as_str(), q.parameters().as_str());
        if let Ok(bytes) = encode(&reply) {
            let _ = q
                .reply(q.key_expr().clone(), bytes)
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
    }
}

/// `teleop/{cell}/site/reset`: queryable that clears a fault or e-stop (addition to
/// docs/CONTRACT.md §4).
pub fn reset_key(k: &Keys) -> String {
    format!("{}/reset", k.site_all().trim_end_matches("/*"))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_session_reassembles_nothing_larger_than_a_mebibyte() {
        let z = crate::config::SiteConfig::defaults().unwrap().zenoh;
        let c = zenoh_config(&z).unwrap();
        let v = c.get_json("transport/link/rx/max_message_size").unwrap();
        assert_eq!(v, ZENOH_MAX_MESSAGE_BYTES.to_string());
    }
}
