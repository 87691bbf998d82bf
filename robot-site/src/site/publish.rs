//! What the site publishes (docs/CONTRACT.md §4, §5): feedback (`JointState`, `EePose`, `Wrench`),
//! `SiteStatus` and `SiteEvent`s, and the publisher task that puts them.
//!
//! Owns: building each message from a control-thread [`Snapshot`] and the Zenoh side's state
//! (pure functions with the time passed in: [`status`], [`feedback`], [`event`],
//! [`on_control_event`]) and the one task that puts them ([`run`]).
//! Must never: decide anything about safety (lease expiry, latency hold and speed scale are the
//! control thread's, `site::watch`), publish a `Wrench` without a live wrench source, or block
//! anything but itself (its `Block`-mode puts stall only this task).

use std::sync::Arc;
use std::time::Duration;

use teleop_protocol::OperatorId;
use teleop_protocol::encode;
use teleop_protocol::messages::*;
use teleop_protocol::pose::iso_to_pose;

use super::control::{ControlEvent, Snapshot};
use super::intake::{Notice, StatusView};
use super::net::{Inner, NetInfo, lock};
use crate::melfa::mono_now_ns;
use crate::pipeline::supervisor::{EventCode, PipelineEvent};
use crate::record::JsonTopic;

/// Pipeline event code of an epoch refused because it began far from its origin (docs/CONTRACT.md
/// §6.1).
pub const EPOCH_NOT_AT_ORIGIN: &str = "epoch_not_at_origin";

/// Everything a `SiteStatus` is built from.
#[derive(Debug, Clone)]
pub struct StatusParts<'a> {
    /// Static facts.
    pub info: &'a NetInfo,
    /// The control thread's newest snapshot.
    pub snap: Option<&'a Snapshot>,
    /// The state to report instead of the snapshot's (a transition's own status).
    pub state_override: Option<SiteState>,
    /// Lease, latency, clock.
    pub view: StatusView,
    /// The speed scale the control thread uses.
    pub speed_scale: f64,
    /// Zenoh-side counters: invalid, unauthorized.
    pub invalid: u64,
    /// See `invalid`.
    pub unauthorized: u64,
    /// Recorder drops.
    pub recorder_dropped: u64,
    /// The last fault or e-stop reason (shown in `fault`/`estop`).
    pub fault: Option<FaultInfo>,
    /// The latency ledger over its window.
    pub ledger: Option<LedgerMs>,
    /// The cameras (`SiteStatus.cameras`).
    pub cameras: Vec<teleop_protocol::camera::CameraStatus>,
    /// The camera delay ledger over its window (`SiteStatus.camera_ms`).
    pub camera_ms:
        Option<std::collections::BTreeMap<String, teleop_protocol::camera::CameraLedgerMs>>,
    /// Wall-clock time, ns.
    pub t_ns: u64,
}

/// The status. While the holder's clock is unknown, `clock_synced` is false (its commands do not
/// move the arm; `counters.unsynced` counts them) and `fault` stays null: it is not a fault.
pub fn status(p: StatusParts<'_>) -> SiteStatus {
    let snap = p.snap;
    let pc = snap.map(|s| s.counters).unwrap_or_default();
    let state = p
        .state_override
        .or(snap.map(|s| s.state))
        .unwrap_or(SiteState::Idle);
    let fault = match state {
        SiteState::Fault | SiteState::Estop => p.fault,
        _ => None,
    };
    SiteStatus {
        t_ns: p.t_ns,
        state,
        filter: p.info.filter,
        lease: p.view.lease,
        fault,
        latency_ms: p.view.latency_ms,
        speed_scale: p.speed_scale,
        controller: ControllerInfo {
            kind: p.info.controller,
            cycle_ms: p.info.cycle_ms,
            connected: snap.is_some_and(|s| s.connected),
            cycle_ms_measured: snap.and_then(|s| s.cycle_ms_measured),
        },
        counters: Counters {
            accepted: pc.accepted,
            stale: pc.stale + pc.from_future,
            invalid: p.invalid,
            unauthorized: p.unauthorized,
            duplicate: pc.duplicate,
            watchdog_holds: pc.watchdog_holds,
            missed_replies: snap.map_or(0, |s| s.missed_replies),
            faults: pc.faults,
            unsynced: pc.unsynced,
            epoch_not_at_origin: pc.epoch_not_at_origin,
            recorder_dropped: p.recorder_dropped,
        },
        clock_synced: p.view.clock_synced,
        force_monitoring: snap.is_some_and(|s| s.force_monitoring),
        limit: snap.and_then(|s| s.limit).map(|l| l.code().to_owned()),
        ledger_ms: p.ledger,
        contact: Some(p.info.contact.as_str().to_owned()),
        cameras: p.cameras,
        camera_ms: p.camera_ms,
    }
}

/// A ledger entry as recorded on `/site/ledger` (JSON, ms).
pub fn ledger_json(e: &super::ledger::LedgerEntry) -> Vec<u8> {
    let ms = |ns: i64| ns as f64 * 1e-6;
    let stages: serde_json::Map<String, serde_json::Value> = super::ledger::STAGES
        .iter()
        .zip(e.stages_ns)
        .map(|(n, s)| ((*n).to_owned(), s.map(ms).into()))
        .collect();
    serde_json::json!({"t_ns": e.end_ns, "seq": e.seq, "sample_ns": e.sample_ns,
                       "stages_ms": stages, "whole_ms": ms(e.whole_ns)})
    .to_string()
    .into_bytes()
}

/// One round of feedback.
#[derive(Debug, Clone, PartialEq)]
pub struct Feedback {
    /// Measured joints.
    pub joints: JointState,
    /// Measured, target and commanded tool pose.
    pub ee: EePose,
    /// The wrench, only with a live wrench source (never zeros standing in for none).
    pub wrench: Option<Wrench>,
}

/// Feedback from a snapshot; `seq` numbers the `JointState`.
pub fn feedback(s: &Snapshot, seq: u64) -> Feedback {
    let w = &s.wrench_tool;
    Feedback {
        joints: JointState {
            t_ns: s.t_ns,
            seq,
            name: JOINT_NAMES.iter().map(|n| (*n).to_owned()).collect(),
            position: s.q_meas_rad.to_vec(),
            velocity: s.qd_meas_rad_s.to_vec(),
        },
        ee: EePose {
            t_ns: s.t_ns,
            frame: "base".into(),
            measured: iso_to_pose(&s.measured),
            target: s.target.as_ref().map(iso_to_pose),
            commanded: Some(iso_to_pose(&s.commanded)),
        },
        wrench: s.force_monitoring.then(|| Wrench {
            t_ns: s.t_ns,
            frame: "tool".into(),
            force: [w[0], w[1], w[2]],
            torque: [w[3], w[4], w[5]],
        }),
    }
}

/// A `SiteEvent` for `notice` in `state` at wall time `t_ns`.
pub fn event(notice: &Notice, state: SiteState, t_ns: u64) -> SiteEvent {
    SiteEvent {
        t_ns,
        kind: notice.kind,
        code: notice.code.clone(),
        message: notice.message.clone(),
        state,
        op: notice.op.clone(),
    }
}

/// What a control event changes in the reported fault.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FaultUpdate {
    /// Nothing.
    Keep,
    /// Replace it.
    Set(FaultInfo),
    /// Set it unless one is already reported (the first cause wins).
    SetIfNone(FaultInfo),
    /// A reset cleared it.
    Clear,
}

/// What to do about one control event.
#[derive(Debug, Clone, PartialEq)]
pub struct ControlOutcome {
    /// The event to publish and the state it reports.
    pub notice: Option<(Notice, SiteState)>,
    /// The fault to report.
    pub fault: FaultUpdate,
    /// A `/site/rejects` record (JSON).
    pub reject: Option<Vec<u8>>,
}

/// The notice of a pipeline event. An epoch refused at its origin names the lease holder, so
/// its agent clutches out (docs/CONTRACT.md §6.1).
pub fn pipeline_notice(e: &PipelineEvent, holder: Option<&OperatorId>) -> Notice {
    notice_of(e.code.as_str(), e.code.kind(), e.state, holder)
}

fn notice_of(code: &str, kind: EventKind, state: SiteState, holder: Option<&OperatorId>) -> Notice {
    Notice {
        kind,
        code: code.to_owned(),
        message: format!("{code} → {}", state.as_str()),
        op: (code == EPOCH_NOT_AT_ORIGIN)
            .then(|| holder.map(|h| h.to_string()))
            .flatten(),
    }
}

/// One control event: its notice, its effect on the fault, its reject record. Commands reach
/// the control thread only from the lease holder, so a reject names `holder`.
pub fn on_control_event(ev: &ControlEvent, holder: Option<&OperatorId>) -> ControlOutcome {
    let notice = |kind, code: &str, message: String, state| {
        Some((
            Notice {
                kind,
                code: code.to_owned(),
                message,
                op: None,
            },
            state,
        ))
    };
    match *ev {
        ControlEvent::Pipeline(e) => ControlOutcome {
            notice: Some((pipeline_notice(&e, holder), e.state)),
            fault: match e.code {
                EventCode::Fault(f) => FaultUpdate::SetIfNone(FaultInfo {
                    code: f.code().to_owned(),
                    message: format!("fault: {}", f.code()),
                }),
                EventCode::Reset => FaultUpdate::Clear,
                _ => FaultUpdate::Keep,
            },
            reject: None,
        },
        ControlEvent::Rejected { seq, reject, t_ns } => ControlOutcome {
            notice: None,
            fault: FaultUpdate::Keep,
            reject: Some(
                serde_json::json!({"t_ns": t_ns, "op": holder.map(|h| h.as_str()), "seq": seq,
                                   "code": reject.code(), "reason": reject.to_string()})
                .to_string()
                .into_bytes(),
            ),
        },
        ControlEvent::LinkLost { missed_cycles, .. } => ControlOutcome {
            notice: notice(
                EventKind::Fault,
                "link_lost",
                format!("no controller reply for {missed_cycles} consecutive cycles"),
                SiteState::Fault,
            ),
            fault: FaultUpdate::Set(FaultInfo {
                code: "link_lost".into(),
                message: format!("no controller reply for {missed_cycles} cycles"),
            }),
            reject: None,
        },
        ControlEvent::Alarm { number, .. } => ControlOutcome {
            notice: notice(
                EventKind::Fault,
                "controller_alarm",
                format!("controller alarm {number}"),
                SiteState::Fault,
            ),
            fault: FaultUpdate::Set(FaultInfo {
                code: "controller_alarm".into(),
                message: format!("controller alarm {number}"),
            }),
            reject: None,
        },
        ControlEvent::LinkRestored { .. } => ControlOutcome {
            notice: notice(
                EventKind::State,
                "link_restored",
                "controller link restored".into(),
                SiteState::Fault,
            ),
            fault: FaultUpdate::Keep,
            reject: None,
        },
        ControlEvent::ResetFailed { .. } => ControlOutcome {
            notice: notice(
                EventKind::Fault,
                "reset_failed",
                "controller reset failed".into(),
                SiteState::Fault,
            ),
            fault: FaultUpdate::Keep,
            reject: None,
        },
    }
}

/// The site's publishers.
pub(super) struct Publishers {
    pub(super) joint_states: zenoh::pubsub::Publisher<'static>,
    pub(super) ee_pose: zenoh::pubsub::Publisher<'static>,
    pub(super) wrench: zenoh::pubsub::Publisher<'static>,
    pub(super) status: zenoh::pubsub::Publisher<'static>,
    pub(super) events: zenoh::pubsub::Publisher<'static>,
}

/// A notice to publish, with the state to report (`None`: the last one published).
pub(super) type Outgoing = (Notice, Option<SiteState>);

async fn put_json<T: serde::Serialize>(p: &zenoh::pubsub::Publisher<'_>, msg: &T) {
    if let Ok(b) = encode(msg) {
        let _ = p.put(b).await;
    }
}

async fn publish_event(i: &Inner, p: &Publishers, notice: &Notice, state: SiteState) {
    let e = event(notice, state, i.now().wall_ns);
    let (code, message) = (&notice.code, &notice.message);
    match notice.kind {
        EventKind::Fault | EventKind::Estop => tracing::warn!("{code}: {message}"),
        _ => tracing::info!("{code}: {message}"),
    }
    if let Ok(b) = encode(&e) {
        i.record(JsonTopic::Events, e.t_ns, b.clone());
        let _ = p.events.put(b).await;
    }
}

async fn publish_status(
    i: &Inner,
    p: &Publishers,
    snap: Option<&Snapshot>,
    state: Option<SiteState>,
) {
    let st = i.status(snap, state);
    if let Ok(b) = encode(&st) {
        i.record(JsonTopic::Status, st.t_ns, b.clone());
        let _ = p.status.put(b).await;
    }
}

/// The publisher task: feedback at `feedback_hz`, status at `status_hz` and on every state
/// change, events as they come. Only puts; a stalled put delays only this task.
pub(super) async fn run(
    i: Arc<Inner>,
    p: Publishers,
    mut rx: tokio::sync::mpsc::Receiver<Outgoing>,
) {
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / i.info.feedback_hz));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let status_every_ns = (1e9 / i.info.status_hz) as u64;
    let mut last_status = 0u64;
    let mut last_state: Option<SiteState> = None;
    let mut seq = 0u64;
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            Some((notice, state)) = rx.recv() => {
                let st = state.or(last_state).unwrap_or(SiteState::Idle);
                publish_event(&i, &p, &notice, st).await;
            }
        }
        let now = mono_now_ns();
        let snap = i.shared.latest();
        while let Some(ev) = i.shared.events.pop() {
            // Every transition gets its own status, even one shorter than a tick.
            if let ControlEvent::Pipeline(pe) = &ev {
                publish_status(&i, &p, snap.as_ref(), Some(pe.state)).await;
            }
            let holder = lock(&i.desk).holder(i.now());
            let out = on_control_event(&ev, holder.as_ref());
            {
                let mut fault = lock(&i.fault);
                match out.fault {
                    FaultUpdate::Keep => {}
                    FaultUpdate::Set(f) => *fault = Some(f),
                    FaultUpdate::SetIfNone(f) => {
                        fault.get_or_insert(f);
                    }
                    FaultUpdate::Clear => *fault = None,
                }
            }
            if let Some(r) = out.reject {
                i.record(JsonTopic::Rejects, i.now().wall_ns, r);
            }
            if let Some((notice, st)) = out.notice {
                publish_event(&i, &p, &notice, st).await;
            }
        }
        if let Some(s) = &snap {
            seq += 1;
            let f = feedback(s, seq);
            if let Some(l) = &i.live {
                l.feed(s, &f);
            }
            put_json(&p.joint_states, &f.joints).await;
            put_json(&p.ee_pose, &f.ee).await;
            if let Some(w) = &f.wrench {
                put_json(&p.wrench, w).await;
            }
        }
        let state = snap.as_ref().map(|s| s.state);
        if state != last_state || now.saturating_sub(last_status) >= status_every_ns {
            publish_status(&i, &p, snap.as_ref(), None).await;
            last_status = now;
            last_state = state;
        }
        // The latency ledger: recorded per command, summarised for the status.
        while let Some(e) = i.shared.ledger.pop() {
            i.record(
                JsonTopic::Ledger,
                u64::try_from(e.end_ns).unwrap_or(0),
                ledger_json(&e),
            );
            lock(&i.ledger).push(now, e);
        }
        // Free commands the control thread handed back.
        while i.shared.spent.pop().is_some() {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::PipelineCounters;
    use crate::pipeline::intake::Reject;
    use crate::pipeline::supervisor::{EdgeLimit, FaultReason, HoldReason};
    use nalgebra::Isometry3;

    fn info() -> NetInfo {
        NetInfo {
            filter: FilterKind::Smooth,
            controller: ControllerKind::Sim,
            cycle_ms: 3.5,
            lease_ttl_ns: 1_000_000_000,
            lease_legacy_selector: true,
            feedback_hz: 50.0,
            status_hz: 5.0,
            clock_sync_hz: 4.0,
            config_json: "{}".into(),
            urdf: String::new(),
            contact: crate::pipeline::ContactMode::Stiffness,
        }
    }

    fn snap(force_monitoring: bool) -> Snapshot {
        Snapshot {
            t_ns: 7,
            cycle: 1,
            state: SiteState::Engaged,
            q_meas_rad: [0.1; 6],
            qd_meas_rad_s: [0.0; 6],
            q_cmd_rad: [0.1; 6],
            measured: Isometry3::identity(),
            target: None,
            commanded: Isometry3::identity(),
            wrench_tool: [0.0; 6],
            counters: PipelineCounters {
                unsynced: 4,
                epoch_not_at_origin: 2,
                ..PipelineCounters::default()
            },
            connected: true,
            missed_replies: 3,
            force_monitoring,
            limit: Some(EdgeLimit::Reach),
            cycle_ms_measured: Some(3.52),
        }
    }

    fn view(synced: bool) -> StatusView {
        StatusView {
            lease: None,
            latency_ms: None,
            clock_synced: synced,
        }
    }

    fn parts<'a>(info: &'a NetInfo, snap: Option<&'a Snapshot>) -> StatusParts<'a> {
        StatusParts {
            info,
            snap,
            state_override: None,
            view: view(false),
            speed_scale: 0.25,
            invalid: 5,
            unauthorized: 6,
            recorder_dropped: 9,
            fault: Some(FaultInfo {
                code: "estop".into(),
                message: "m".into(),
            }),
            ledger: None,
            cameras: Vec::new(),
            camera_ms: None,
            t_ns: 11,
        }
    }

    #[test]
    fn no_wrench_without_force_monitoring() {
        assert!(feedback(&snap(false), 1).wrench.is_none());
        let f = feedback(&snap(true), 2);
        assert_eq!(f.wrench.unwrap().frame, "tool");
        assert_eq!(f.joints.seq, 2);
    }

    #[test]
    fn status_carries_the_new_counters_and_fields() {
        let info = info();
        let s = snap(false);
        let st = status(parts(&info, Some(&s)));
        let c = st.counters;
        assert_eq!(
            (c.unsynced, c.epoch_not_at_origin, c.recorder_dropped),
            (4, 2, 9)
        );
        assert_eq!((c.invalid, c.unauthorized, c.missed_replies), (5, 6, 3));
        assert!(!st.force_monitoring);
        assert_eq!(st.limit.as_deref(), Some("reach"));
        assert!(!st.clock_synced);
        assert_eq!(st.fault, None, "unsynced or engaged: no fault shown");
        let mut p = parts(&info, Some(&s));
        p.state_override = Some(SiteState::Estop);
        assert_eq!(status(p).fault.unwrap().code, "estop");
        let st = status(parts(&info, None));
        assert_eq!(st.state, SiteState::Idle);
        assert!(!st.controller.connected);
    }

    #[test]
    fn epoch_not_at_origin_names_the_holder() {
        let alice = OperatorId::new("alice").unwrap();
        let hold = PipelineEvent {
            code: EventCode::Hold(HoldReason::LeaseLost),
            state: SiteState::Holding,
            t_ns: 1,
        };
        assert_eq!(pipeline_notice(&hold, Some(&alice)).op, None);
        let out = on_control_event(&ControlEvent::Pipeline(hold), Some(&alice));
        assert_eq!(out.fault, FaultUpdate::Keep);
        assert_eq!(out.notice.unwrap().0.code, "lease_lost");
        // The refused epoch's event names the holder, and the SiteEvent carries it.
        let n = notice_of(
            EPOCH_NOT_AT_ORIGIN,
            EventKind::Watchdog,
            SiteState::Idle,
            Some(&alice),
        );
        assert_eq!(n.op.as_deref(), Some("alice"));
        let e = event(&n, SiteState::Idle, 5);
        assert_eq!(
            (e.op.as_deref(), e.code.as_str()),
            (Some("alice"), EPOCH_NOT_AT_ORIGIN)
        );
        assert_eq!(
            notice_of(
                EPOCH_NOT_AT_ORIGIN,
                EventKind::Watchdog,
                SiteState::Idle,
                None
            )
            .op,
            None
        );
        let fault = PipelineEvent {
            code: EventCode::Fault(FaultReason::LinkLost),
            state: SiteState::Fault,
            t_ns: 1,
        };
        assert!(matches!(
            on_control_event(&ControlEvent::Pipeline(fault), None).fault,
            FaultUpdate::SetIfNone(f) if f.code == "link_lost"
        ));
    }

    #[test]
    fn pipeline_rejects_are_recorded_with_the_holder() {
        let alice = OperatorId::new("alice").unwrap();
        let out = on_control_event(
            &ControlEvent::Rejected {
                seq: 3,
                reject: Reject::Duplicate { seq: 3, last: 5 },
                t_ns: 9,
            },
            Some(&alice),
        );
        assert!(out.notice.is_none());
        let j: serde_json::Value = serde_json::from_slice(&out.reject.unwrap()).unwrap();
        assert_eq!(
            (j["op"].as_str(), j["seq"].as_u64()),
            (Some("alice"), Some(3))
        );
    }
}
