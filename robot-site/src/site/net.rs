//! The site's Zenoh side (DESIGN §4): command and e-stop intake, the lease, config and
//! robot-description queryables, the reset queryable, liveliness, per-operator clock sync,
//! latency-aware speed scaling, and publishing feedback, status and events.
//!
//! The lease is served on two queryables that share one handler ([`Inner::on_lease`]): the
//! DESIGN §4 key `teleop/{cell}/site/lease` (operator in the `op=` parameter; refused with a
//! reason naming the keyed form when `lease.legacy_selector = false`) and the keyed
//! `teleop/{cell}/site/lease/*` (operator in the key, so a router ACL can bind it).
//!
//! Runs on tokio. Touches the control thread only through [`ControlShared`]; never blocks it.
//! Locks here are short, never held across an `.await`, and never shared with the control
//! thread.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use teleop_protocol::keys::{LeaseAction, LeaseForm, parse_lease_params};
use teleop_protocol::messages::*;
use teleop_protocol::pose::iso_to_pose;
use teleop_protocol::time::{ClockExchange, unix_now_ns};
use teleop_protocol::{Keys, OperatorId, decode, decode_valid, encode};
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;

use super::clock::ClockSync;
use super::control::{ControlEvent, ControlShared, Inbound, Request, Snapshot};
use super::lease::{Lease, LeaseOutcome};
use crate::melfa::mono_now_ns;
use crate::pipeline::intake::CmdAge;
use crate::pipeline::latency::{LatencyAction, LatencyWindow, speed_scale};
use crate::pipeline::supervisor::HoldReason;
use crate::record::{JsonTopic, Record, RecordSink};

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
    /// Payloads that failed decoding or validation.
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
    /// Whether the DESIGN §4 lease selector (`…/site/lease?op=ID;…`) is honoured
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
}

struct Inner {
    keys: Keys,
    info: NetInfo,
    shared: Arc<ControlShared>,
    recorder: Option<RecordSink>,
    counters: NetCounters,
    lease: Mutex<Lease>,
    clocks: Mutex<HashMap<OperatorId, ClockSync>>,
    latency: Mutex<LatencyWindow>,
    last_latency_ms: Mutex<Option<f64>>,
    fault: Mutex<Option<FaultInfo>>,
    log_limit: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A poisoned lock only means a panic elsewhere mid-update of plain data; keep going.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Inner {
    fn record(&self, topic: JsonTopic, data: Vec<u8>) {
        if let Some(r) = &self.recorder {
            r.push(Record::Json {
                topic,
                log_time_ns: unix_now_ns(),
                data,
            });
        }
    }

    /// At most ~1 warning per second about bad input.
    fn warn_limited(&self, msg: impl FnOnce() -> String) {
        let now_s = mono_now_ns() / 1_000_000_000;
        if self.log_limit.swap(now_s, Ordering::Relaxed) != now_s {
            tracing::warn!("{}", msg());
        }
    }

    fn reject(&self, op: Option<&str>, seq: Option<u64>, code: &str, reason: String) {
        let j = serde_json::json!({"t_ns": unix_now_ns(), "op": op, "seq": seq,
                                   "code": code, "reason": reason});
        self.record(JsonTopic::Rejects, j.to_string().into_bytes());
    }

    fn on_cmd(&self, key: &str, payload: &[u8]) {
        let recv_wall = unix_now_ns();
        let now = mono_now_ns();
        self.record(JsonTopic::OperatorCmd, payload.to_vec());
        let key_op = self.keys.operator_of(key);
        let cmd = match decode_valid::<DeltaCommand>(payload) {
            Ok(c) => c,
            Err(e) => {
                self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                self.warn_limited(|| format!("invalid command on {key}: {e}"));
                self.reject(
                    key_op.as_ref().map(|o| o.as_str()),
                    None,
                    e.code(),
                    e.to_string(),
                );
                return;
            }
        };
        let Some(op) = key_op.filter(|o| o.as_str() == cmd.op) else {
            self.counters.invalid.fetch_add(1, Ordering::Relaxed);
            self.warn_limited(|| format!("command on {key} claims op {:?}", cmd.op));
            self.reject(
                Some(&cmd.op),
                Some(cmd.seq),
                "op_mismatch",
                format!("op {:?} does not match key {key}", cmd.op),
            );
            return;
        };
        {
            let mut lease = lock(&self.lease);
            if !lease.is_held_by(&op, now) {
                drop(lease);
                self.counters.unauthorized.fetch_add(1, Ordering::Relaxed);
                self.reject(
                    Some(op.as_str()),
                    Some(cmd.seq),
                    "unauthorized",
                    format!("{op} does not hold the lease"),
                );
                return;
            }
            lease.touch(&op, now);
        }
        let latency_ns = lock(&self.clocks)
            .get(&op)
            .and_then(|c| c.latency_ns(cmd.t_ns, recv_wall));
        let age = match latency_ns {
            Some(l) => {
                lock(&self.latency).push(now, l as f64 * 1e-9);
                *lock(&self.last_latency_ms) = Some(l as f64 * 1e-6);
                CmdAge::Judged {
                    age_ns: l,
                    link_ns: 0,
                }
            }
            None => CmdAge::Unsynced,
        };
        self.shared.admit(Inbound { cmd, age });
    }

    fn on_estop(&self, payload: &[u8]) -> Option<EStop> {
        match decode_valid::<EStop>(payload) {
            Ok(e) => {
                self.counters.estops.fetch_add(1, Ordering::Relaxed);
                self.shared.request(Request::Estop);
                let former = lock(&self.lease).revoke();
                tracing::warn!(
                    "E-STOP from {:?}: {:?}; lease revoked from {:?}",
                    e.source,
                    e.reason,
                    former.as_ref().map(|o| o.as_str())
                );
                *lock(&self.fault) = Some(FaultInfo {
                    code: "estop".into(),
                    message: format!("e-stop by {}: {}", e.source, e.reason),
                });
                Some(e.into_inner())
            }
            Err(err) => {
                // An e-stop that does not decode is still someone pressing a button: stop.
                self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                self.shared.request(Request::Estop);
                lock(&self.lease).revoke();
                tracing::warn!("E-STOP with an undecodable payload ({err}); stopping anyway");
                *lock(&self.fault) = Some(FaultInfo {
                    code: "estop".into(),
                    message: format!("e-stop with invalid payload: {err}"),
                });
                None
            }
        }
    }

    /// Who asks for what in a lease query on `key` with `params` in `form`, or why the query
    /// is refused before the lease is looked at.
    fn lease_request(
        &self,
        form: LeaseForm,
        key: &str,
        params: &str,
    ) -> Result<(OperatorId, LeaseAction), String> {
        match form {
            LeaseForm::Legacy if !self.info.lease_legacy_selector => Err(format!(
                "the selector {}?op=ID;action=ACTION is disabled at this site \
                 (lease.legacy_selector = false): query {}/ID?action=acquire|renew|release \
                 instead (operator: [lease] keyed = true)",
                self.keys.lease(),
                self.keys.lease()
            )),
            LeaseForm::Legacy => parse_lease_params(params).map_err(|e| e.to_string()),
            LeaseForm::Keyed => self
                .keys
                .parse_keyed_lease(key, params)
                .map_err(|e| e.to_string()),
        }
    }

    /// Answers one lease query (either form): the reply, and the event to publish if the
    /// holder changed.
    fn on_lease(
        &self,
        form: LeaseForm,
        key: &str,
        params: &str,
    ) -> (LeaseReply, Option<(EventKind, String, String)>) {
        let now = mono_now_ns();
        let wall_of = |mono: u64| unix_now_ns().saturating_add(mono.saturating_sub(now));
        let (op, action) = match self.lease_request(form, key, params) {
            Ok(x) => x,
            Err(reason) => {
                self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                self.warn_limited(|| format!("lease query {key}?{params} refused: {reason}"));
                return (
                    LeaseReply {
                        granted: false,
                        holder: None,
                        expires_ns: None,
                        reason: Some(reason),
                    },
                    None,
                );
            }
        };
        let mut lease = lock(&self.lease);
        let outcome = lease.request(&op, action, now);
        let holder = lease.holder(now).map(|(h, e)| (h.to_string(), wall_of(e)));
        drop(lease);
        let (granted, reason, event) = match outcome {
            LeaseOutcome::Granted { changed, .. } => {
                let ev = changed.then(|| {
                    lock(&self.clocks).entry(op.clone()).or_default().clear();
                    // A fresh session may count its seq from 1 again.
                    let _ = self.shared.forget.force_push(op.to_string());
                    (
                        EventKind::Lease,
                        "lease_granted".to_owned(),
                        format!("lease granted to {op}"),
                    )
                });
                (true, None, ev)
            }
            LeaseOutcome::Released => {
                self.shared.request(Request::Hold(HoldReason::LeaseLost));
                (
                    true,
                    None,
                    Some((
                        EventKind::Lease,
                        "lease_released".to_owned(),
                        format!("{op} released the lease"),
                    )),
                )
            }
            LeaseOutcome::Refused(r) => (false, Some(r), None),
        };
        (
            LeaseReply {
                granted,
                holder: holder.as_ref().map(|h| h.0.clone()),
                expires_ns: holder.map(|h| h.1),
                reason,
            },
            event,
        )
    }

    fn holder(&self) -> Option<(OperatorId, u64)> {
        let now = mono_now_ns();
        lock(&self.lease)
            .holder(now)
            .map(|(h, e)| (h.clone(), e.saturating_sub(now)))
    }

    /// Latency p95 of the holder's commands over the last second, else half the clock RTT.
    fn update_speed_scale(&self) -> (Option<LatencyMs>, bool, LatencyAction) {
        let now = mono_now_ns();
        let holder = self.holder();
        let est = holder
            .as_ref()
            .and_then(|(op, _)| lock(&self.clocks).get(op).and_then(|c| c.estimate()));
        let pct = lock(&self.latency).percentiles(now);
        let synced = est.is_some();
        let latency_s = match (synced, pct) {
            (false, _) => None,
            (true, Some(p)) => Some(p.p95_s),
            (true, None) => est.map(|e| e.rtt_ns as f64 * 0.5e-9),
        };
        let action = speed_scale(latency_s);
        if let LatencyAction::Scale(s) = action {
            self.shared.set_speed_scale(s);
        }
        let ms = pct.map(|p| LatencyMs {
            last: p.last_s * 1e3,
            p50: p.p50_s * 1e3,
            p99: p.p99_s * 1e3,
        });
        (ms, synced, action)
    }

    fn status(&self, snap: Option<&Snapshot>, state_override: Option<SiteState>) -> SiteStatus {
        let (latency_ms, synced, _) = self.update_speed_scale();
        let lease = self.holder().map(|(h, rem)| LeaseInfo {
            holder: h.to_string(),
            expires_ns: unix_now_ns().saturating_add(rem),
        });
        let pc = snap.map(|s| s.counters).unwrap_or_default();
        let state = state_override
            .or(snap.map(|s| s.state))
            .unwrap_or(SiteState::Idle);
        let fault = match state {
            SiteState::Fault | SiteState::Estop => lock(&self.fault).clone(),
            _ => None,
        };
        SiteStatus {
            t_ns: unix_now_ns(),
            state,
            filter: self.info.filter,
            lease,
            fault,
            latency_ms,
            speed_scale: self.shared.speed_scale(),
            controller: ControllerInfo {
                kind: self.info.controller,
                cycle_ms: self.info.cycle_ms,
                connected: snap.is_some_and(|s| s.connected),
            },
            counters: Counters {
                accepted: pc.accepted,
                stale: pc.stale + pc.from_future,
                invalid: self.counters.invalid.load(Ordering::Relaxed),
                unauthorized: self.counters.unauthorized.load(Ordering::Relaxed),
                duplicate: pc.duplicate,
                watchdog_holds: pc.watchdog_holds,
                missed_replies: snap.map_or(0, |s| s.missed_replies),
                faults: pc.faults,
                unsynced: pc.unsynced,
                epoch_not_at_origin: pc.epoch_not_at_origin,
                recorder_dropped: 0,
            },
            clock_synced: synced,
            force_monitoring: snap.is_some_and(|s| s.force_monitoring),
            limit: snap.and_then(|s| s.limit).map(|l| l.code().to_owned()),
        }
    }
}

/// A running Zenoh side. Dropping it undeclares everything.
pub struct Net {
    inner: Arc<Inner>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    _token: zenoh::liveliness::LivelinessToken,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
    session: zenoh::Session,
}

impl std::fmt::Debug for Net {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Net")
            .field("keys", &self.inner.keys)
            .finish()
    }
}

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
    Ok(c)
}

impl Net {
    /// Opens the session and declares everything.
    pub async fn start(
        zcfg: zenoh::Config,
        keys: Keys,
        info: NetInfo,
        shared: Arc<ControlShared>,
        recorder: Option<RecordSink>,
    ) -> Result<Self, NetError> {
        let session = zenoh::open(zcfg).await.map_err(zerr)?;
        let inner = Arc::new(Inner {
            lease: Mutex::new(Lease::new(info.lease_ttl_ns)),
            keys,
            info,
            shared,
            recorder,
            counters: NetCounters::default(),
            clocks: Mutex::new(HashMap::new()),
            latency: Mutex::new(LatencyWindow::new(1_000_000_000)),
            last_latency_ms: Mutex::new(None),
            fault: Mutex::new(None),
            log_limit: AtomicU64::new(0),
        });
        let k = inner.keys.clone();

        let i = inner.clone();
        let cmd_sub = session
            .declare_subscriber(k.cmd_all())
            .callback(move |s| {
                i.on_cmd(s.key_expr().as_str(), &s.payload().to_bytes());
            })
            .await
            .map_err(zerr)?;

        let (estop_tx, mut estop_rx) = tokio::sync::mpsc::channel::<Option<EStop>>(16);
        let i = inner.clone();
        let estop_sub = session
            .declare_subscriber(k.estop())
            .callback(move |s| {
                let e = i.on_estop(&s.payload().to_bytes());
                let _ = estop_tx.try_send(e);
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
        let p_js = json_pub(k.joint_states(), InteractiveLow, true, Drop).await?;
        let p_ee = json_pub(k.ee_pose(), InteractiveLow, true, Drop).await?;
        let p_wr = json_pub(k.wrench(), InteractiveLow, true, Drop).await?;
        let p_st = json_pub(k.status(), Data, false, Block).await?;
        let p_ev = json_pub(k.events(), Data, false, Block).await?;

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
        let (ev_tx, mut ev_rx) = tokio::sync::mpsc::channel::<(EventKind, String, String)>(256);

        for (q, form) in [
            (q_lease, LeaseForm::Legacy),
            (q_lease_keyed, LeaseForm::Keyed),
        ] {
            tasks.push(tokio::spawn(serve_lease(
                inner.clone(),
                q,
                form,
                ev_tx.clone(),
            )));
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
        let etx = ev_tx.clone();
        tasks.push(tokio::spawn(async move {
            while let Ok(q) = q_reset.recv_async().await {
                let ok = i.shared.request_reset();
                *lock(&i.fault) = None;
                let _ = etx.try_send((
                    EventKind::Reset,
                    "reset_requested".into(),
                    format!("reset requested ({})", q.parameters().as_str()),
                ));
                let body = serde_json::json!({"accepted": ok}).to_string();
                let _ = q
                    .reply(q.key_expr().clone(), body)
                    .encoding(Encoding::APPLICATION_JSON)
                    .await;
            }
        }));

        // Operators' liveliness: the holder's loss → hold and release.
        let live = session
            .liveliness()
            .declare_subscriber(k.alive_operator_all())
            .history(true)
            .await
            .map_err(zerr)?;
        let i = inner.clone();
        let etx = ev_tx.clone();
        tasks.push(tokio::spawn(async move {
            while let Ok(s) = live.recv_async().await {
                if s.kind() != SampleKind::Delete {
                    continue;
                }
                let Some(op) = i.keys.operator_of(s.key_expr().as_str()) else {
                    continue;
                };
                lock(&i.clocks).remove(&op);
                let _ = i.shared.forget.force_push(op.to_string());
                if lock(&i.lease).revoke_if(&op) {
                    i.shared.request(Request::Hold(HoldReason::LivelinessLost));
                    let _ = etx.try_send((
                        EventKind::Lease,
                        "lease_revoked".into(),
                        format!("{op} lost liveliness; lease revoked"),
                    ));
                }
            }
        }));

        // Clock sync with the lease holder.
        let i = inner.clone();
        let s = session.clone();
        tasks.push(tokio::spawn(async move {
            let period = Duration::from_secs_f64(1.0 / i.info.clock_sync_hz);
            let mut tick = tokio::time::interval(period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                tick.tick().await;
                let Some((op, _)) = i.holder() else { continue };
                let t0 = unix_now_ns();
                let Ok(replies) = s
                    .get(i.keys.clock(&op))
                    .timeout(Duration::from_millis(500))
                    .await
                else {
                    continue;
                };
                if let Ok(reply) = replies.recv_async().await {
                    let t2 = unix_now_ns();
                    if let Ok(sample) = reply.result() {
                        if let Ok(c) = decode::<ClockReply>(&sample.payload().to_bytes()) {
                            lock(&i.clocks).entry(op).or_default().add(ClockExchange {
                                t0_site_ns: t0,
                                t1_remote_ns: c.t_ns,
                                t2_site_ns: t2,
                            });
                        }
                    }
                }
            }
        }));

        // Publisher: feedback at feedback_hz, status at status_hz and on change, events.
        let i = inner.clone();
        tasks.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / i.info.feedback_hz));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            let status_every_ns = (1e9 / i.info.status_hz) as u64;
            let mut last_status = 0u64;
            let mut last_state: Option<SiteState> = None;
            let mut seq = 0u64;
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    Some(e) = estop_rx.recv() => {
                        let src = e.map_or_else(|| "unknown".to_owned(), |e| e.source);
                        publish_event(&i, &p_ev, EventKind::Estop, "estop_received",
                                      &format!("e-stop from {src}"), SiteState::Estop).await;
                    }
                    Some((kind, code, msg)) = ev_rx.recv() => {
                        let st = last_state.unwrap_or(SiteState::Idle);
                        publish_event(&i, &p_ev, kind, &code, &msg, st).await;
                    }
                }
                let now = mono_now_ns();
                // Expired lease → hold.
                let expired = lock(&i.lease).expire(now);
                if let Some(op) = expired {
                    i.shared.request(Request::Hold(HoldReason::LeaseLost));
                    publish_event(
                        &i,
                        &p_ev,
                        EventKind::Lease,
                        "lease_expired",
                        &format!("lease of {op} expired"),
                        last_state.unwrap_or(SiteState::Idle),
                    )
                    .await;
                }
                let (_, _, action) = i.update_speed_scale();
                if action == LatencyAction::Hold {
                    i.shared.request(Request::Hold(HoldReason::LatencyHigh));
                }
                let snap = i.shared.latest();
                while let Some(ev) = i.shared.events.pop() {
                    // Every transition gets its own status, even one shorter than a tick.
                    if let ControlEvent::Pipeline(pe) = &ev {
                        let st = i.status(snap.as_ref(), Some(pe.state));
                        if let Ok(b) = encode(&st) {
                            i.record(JsonTopic::Status, b.clone());
                            let _ = p_st.put(b).await;
                        }
                    }
                    handle_control_event(&i, &p_ev, ev).await;
                }
                if let Some(s) = &snap {
                    seq += 1;
                    let js = JointState {
                        t_ns: s.t_ns,
                        seq,
                        name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
                        position: s.q_meas_rad.to_vec(),
                        velocity: s.qd_meas_rad_s.to_vec(),
                    };
                    put_json(&p_js, &js).await;
                    let ee = EePose {
                        t_ns: s.t_ns,
                        frame: "base".into(),
                        measured: iso_to_pose(&s.measured),
                        target: s.target.as_ref().map(iso_to_pose),
                        commanded: Some(iso_to_pose(&s.commanded)),
                    };
                    put_json(&p_ee, &ee).await;
                    let w = &s.wrench_tool;
                    let wr = Wrench {
                        t_ns: s.t_ns,
                        frame: "tool".into(),
                        force: [w[0], w[1], w[2]],
                        torque: [w[3], w[4], w[5]],
                    };
                    put_json(&p_wr, &wr).await;
                }
                let state = snap.as_ref().map(|s| s.state);
                if state != last_state || now.saturating_sub(last_status) >= status_every_ns {
                    let st = i.status(snap.as_ref(), None);
                    if let Ok(b) = encode(&st) {
                        i.record(JsonTopic::Status, b.clone());
                        let _ = p_st.put(b).await;
                    }
                    last_status = now;
                    last_state = state;
                }
                // Free commands the control thread handed back.
                while i.shared.spent.pop().is_some() {}
            }
        }));

        Ok(Self {
            inner,
            tasks,
            _token: token,
            _subs: vec![cmd_sub, estop_sub],
            session,
        })
    }

    /// The session (for in-process tools and tests).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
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
async fn serve_lease(
    i: Arc<Inner>,
    q_lease: zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<zenoh::query::Query>>,
    form: LeaseForm,
    etx: tokio::sync::mpsc::Sender<(EventKind, String, String)>,
) {
    while let Ok(q) = q_lease.recv_async().await {
        let (reply, ev) = i.on_lease(form, q.key_expr().as_str(), q.parameters().as_str());
        if let Some(ev) = ev {
            let _ = etx.try_send(ev);
        }
        if let Ok(bytes) = encode(&reply) {
            let _ = q
                .reply(q.key_expr().clone(), bytes)
                .encoding(Encoding::APPLICATION_JSON)
                .await;
        }
    }
}

/// `teleop/{cell}/site/reset`: queryable that clears a fault or e-stop (addition to DESIGN §4).
pub fn reset_key(k: &Keys) -> String {
    format!("{}/reset", k.site_all().trim_end_matches("/*"))
}

async fn put_json<T: serde::Serialize>(p: &zenoh::pubsub::Publisher<'_>, msg: &T) {
    if let Ok(b) = encode(msg) {
        let _ = p.put(b).await;
    }
}

async fn publish_event(
    i: &Inner,
    p: &zenoh::pubsub::Publisher<'_>,
    kind: EventKind,
    code: &str,
    message: &str,
    state: SiteState,
) {
    let e = SiteEvent {
        t_ns: unix_now_ns(),
        kind,
        code: code.to_owned(),
        message: message.to_owned(),
        state,
        op: None,
    };
    match kind {
        EventKind::Fault | EventKind::Estop => tracing::warn!("{code}: {message}"),
        _ => tracing::info!("{code}: {message}"),
    }
    if let Ok(b) = encode(&e) {
        i.record(JsonTopic::Events, b.clone());
        let _ = p.put(b).await;
    }
}

async fn handle_control_event(i: &Inner, p: &zenoh::pubsub::Publisher<'_>, ev: ControlEvent) {
    match ev {
        ControlEvent::Pipeline(e) => {
            if let crate::pipeline::supervisor::EventCode::Fault(f) = e.code {
                let mut fault = lock(&i.fault);
                if fault.is_none() {
                    *fault = Some(FaultInfo {
                        code: f.code().to_owned(),
                        message: format!("fault: {}", f.code()),
                    });
                }
            }
            if e.code.as_str() == "reset" {
                *lock(&i.fault) = None;
            }
            let msg = format!("{} → {}", e.code.as_str(), e.state.as_str());
            publish_event(i, p, e.code.kind(), e.code.as_str(), &msg, e.state).await;
        }
        ControlEvent::Rejected { seq, reject, t_ns } => {
            let j = serde_json::json!({"t_ns": t_ns, "op": null, "seq": seq,
                                       "code": reject.code(), "reason": reject.to_string()});
            i.record(JsonTopic::Rejects, j.to_string().into_bytes());
        }
        ControlEvent::LinkLost { missed_cycles, .. } => {
            *lock(&i.fault) = Some(FaultInfo {
                code: "link_lost".into(),
                message: format!("no controller reply for {missed_cycles} cycles"),
            });
            publish_event(
                i,
                p,
                EventKind::Fault,
                "link_lost",
                &format!("no controller reply for {missed_cycles} consecutive cycles"),
                SiteState::Fault,
            )
            .await;
        }
        ControlEvent::Alarm { number, .. } => {
            *lock(&i.fault) = Some(FaultInfo {
                code: "controller_alarm".into(),
                message: format!("controller alarm {number}"),
            });
            publish_event(
                i,
                p,
                EventKind::Fault,
                "controller_alarm",
                &format!("controller alarm {number}"),
                SiteState::Fault,
            )
            .await;
        }
        ControlEvent::LinkRestored { .. } => {
            publish_event(
                i,
                p,
                EventKind::State,
                "link_restored",
                "controller link restored",
                SiteState::Fault,
            )
            .await;
        }
        ControlEvent::ResetFailed { .. } => {
            publish_event(
                i,
                p,
                EventKind::Fault,
                "reset_failed",
                "controller reset failed",
                SiteState::Fault,
            )
            .await;
        }
    }
}
