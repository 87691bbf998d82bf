//! Pipeline-level tests on the injected clock: intake through the core, watchdogs, epochs,
//! safety over time, smooth-filter behaviour, and a lockstep closed loop with the simulator.

#![allow(clippy::needless_range_loop)] // joint-indexed arithmetic reads best with indices

use nalgebra::{Isometry3, Vector3};
use teleop_protocol::messages::{Delta, DeltaCommand, FilterKind, SiteState};
use teleop_protocol::{Valid, Validate};

use super::intake::CmdAge;
use super::*;
use crate::kinematics::{Chain, Joints};
use crate::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet, Payload};
use crate::melfa::sim::{SimConfig, SimCore};

const DT_NS: u64 = 3_500_000;
const DT: f64 = 0.0035;
const HOME: Joints = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];
const NO_WRENCH: [f64; 6] = [0.0; 6];
/// Judged fresh on a zero-latency link.
const J0: CmdAge = CmdAge::Judged {
    age_ns: 0,
    link_ns: 0,
};

/// Judged `age_ns` old on a zero-latency link.
fn aged(age_ns: i64) -> CmdAge {
    CmdAge::Judged { age_ns, link_ns: 0 }
}

fn chain() -> Chain {
    Chain::rv5as().unwrap()
}

fn pipeline(filter: FilterKind) -> Pipeline {
    let cfg = PipelineConfig {
        filter,
        ..PipelineConfig::default()
    };
    let mut p = Pipeline::new(cfg, chain()).unwrap();
    p.seed(&HOME);
    p
}

fn cmd(seq: u64, epoch: u64, engaged: bool, p: [f64; 3]) -> Valid<DeltaCommand> {
    DeltaCommand {
        op: "alice".into(),
        seq,
        t_ns: 1_000_000_000 + seq * 11_111_111,
        epoch,
        engaged,
        delta: Delta { p, r: [0.0; 3] },
        gripper: None,
        stamps: None,
    }
    .validate()
    .unwrap()
}

/// First-order servo-lag stand-in: `q_meas += (q_cmd − q_meas)·T/τ`, τ = 50 ms.
fn lag(meas: &mut Joints, q_cmd: &Joints) {
    for i in 0..6 {
        meas[i] += (q_cmd[i] - meas[i]) * (DT / 0.05);
    }
}

fn pos(i: &Isometry3<f64>) -> Vector3<f64> {
    i.translation.vector
}

fn assert_within_limits(prev2: &Joints, prev: &Joints, q: &Joints, acc_frac: f64, what: &str) {
    let l = chain().limits().to_owned();
    for i in 0..6 {
        let d = q[i] - prev[i];
        let d_before = prev[i] - prev2[i];
        assert!(
            d.abs() <= 0.9 * l.max_vel_rad_s[i] * DT * (1.0 + 1e-9),
            "{what}: J{} increment {d} above 90 % of the speed limit",
            i + 1
        );
        let a = (d - d_before) / (DT * DT);
        assert!(
            a.abs() <= acc_frac * l.max_acc_rad_s2[i] * (1.0 + 1e-6),
            "{what}: J{} acceleration {a} rad/s² above {acc_frac} × limit",
            i + 1
        );
    }
}

// ---------------------------------------------------------------- intake through the core

#[test]
fn offer_gates_seq_age_and_seeding() {
    let mut p = Pipeline::new(PipelineConfig::default(), chain()).unwrap();
    assert_eq!(
        p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0),
        Err(Reject::NotSeeded)
    );
    p.seed(&HOME);
    assert!(p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0).is_ok());
    assert!(matches!(
        p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0),
        Err(Reject::Duplicate { .. })
    ));
    assert!(matches!(
        p.offer(&cmd(0, 1, true, [0.0; 3]), J0, 0),
        Err(Reject::Duplicate { .. })
    ));
    assert!(p.offer(&cmd(3, 1, true, [0.0; 3]), J0, 0).is_ok());
    // Out of order after 3: dropped.
    assert!(matches!(
        p.offer(&cmd(2, 1, true, [0.0; 3]), J0, 0),
        Err(Reject::Duplicate { .. })
    ));
    // Stale at > 150 ms, not at 150 ms.
    assert!(matches!(
        p.offer(&cmd(4, 1, true, [0.0; 3]), aged(150_000_001), 0),
        Err(Reject::Stale { .. })
    ));
    assert!(
        p.offer(&cmd(5, 1, true, [0.0; 3]), aged(150_000_000), 0)
            .is_ok()
    );
    let c = p.counters();
    assert_eq!(
        (c.accepted, c.duplicate, c.stale, c.inhibited),
        (3, 3, 1, 1)
    );
}

// ---------------------------------------------------------------- watchdogs

#[test]
fn command_timeout_trips_at_hold_after_and_not_before() {
    for filter in [FilterKind::Paper, FilterKind::Smooth, FilterKind::None] {
        let mut p = pipeline(filter);
        let t0 = 10_000_000_000;
        p.offer(&cmd(1, 1, true, [0.0; 3]), J0, t0).unwrap();
        let out = p.step(t0, &HOME, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged);
        assert_eq!(out.event.map(|e| e.code), Some(EventCode::Engaged));
        let mut t = t0;
        while t + DT_NS < t0 + 100_000_000 {
            t += DT_NS;
            let out = p.step(t, &HOME, &NO_WRENCH, 1.0);
            assert_eq!(
                out.state,
                SiteState::Engaged,
                "{filter:?} held early at {}",
                t - t0
            );
            assert!(out.event.is_none());
        }
        // 1 ns before the limit: still engaged; at the limit: holding.
        let out = p.step(t0 + 99_999_999, &HOME, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged);
        let out = p.step(t0 + 100_000_000, &HOME, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Holding, "{filter:?}");
        let ev = out.event.unwrap();
        assert_eq!(ev.code.as_str(), "command_timeout");
        assert_eq!(ev.state, SiteState::Holding);
        assert_eq!(p.counters().watchdog_holds, 1);
    }
}

/// Drives toward a target 0.3 m away along +x at full speed, then cuts the stream.
fn drive_then_cut(filter: FilterKind) -> (Pipeline, Joints, Joints, Joints, u64) {
    let mut p = pipeline(filter);
    let mut meas = HOME;
    let mut t = 1_000_000_000;
    let (mut prev2, mut prev) = (HOME, HOME);
    let mut seq = 0;
    for k in 0..200 {
        if k % 3 == 0 {
            seq += 1;
            // The delta ramps at 0.3 m/s: faster than any filter limit.
            let x = (0.3 * (k as f64) * DT).min(0.3);
            p.offer(&cmd(seq, 1, true, [x, 0.0, 0.0]), J0, t).unwrap();
        }
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged);
        prev2 = prev;
        prev = out.q_cmd;
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    (p, meas, prev2, prev, t)
}

#[test]
fn holding_decelerates_within_velocity_and_acceleration_limits_then_stops() {
    for filter in [FilterKind::Paper, FilterKind::Smooth, FilterKind::None] {
        let (mut p, mut meas, prev2, prev, mut t) = drive_then_cut(filter);
        let speed_before: f64 = (0..6).map(|i| (prev[i] - prev2[i]).abs()).sum();
        assert!(speed_before > 1e-4, "{filter:?}: the arm should be moving");
        let mut held = false;
        let mut stopped_at = None;
        for _ in 0..600 {
            let out = p.step(t, &meas, &NO_WRENCH, 1.0);
            if out.state == SiteState::Holding {
                held = true;
                // The brake keeps the joints' speed and acceleration caps on its own (it
                // decelerates at 0.8 × the limit): the safety layer never has to cut its path.
                assert_eq!(
                    out.clamps,
                    Clamps::default(),
                    "{filter:?}: the safety layer cut the brake's step"
                );
            }
            if let Some(e) = out.event
                && e.code == EventCode::Stopped
            {
                stopped_at = Some(out.q_cmd);
            }
            if let Some(q) = stopped_at {
                assert_eq!(out.q_cmd, q, "{filter:?}: moved after stopping");
            }
            lag(&mut meas, &out.q_cmd);
            t += DT_NS;
        }
        assert!(held, "{filter:?}");
        assert!(stopped_at.is_some(), "{filter:?}: never stopped");
        assert_eq!(p.state(), SiteState::Stopped);
    }
}

#[test]
fn new_epoch_after_stop_continues_from_the_last_command() {
    let (mut p, mut meas, _, _, mut t) = drive_then_cut(FilterKind::Smooth);
    while p.state() != SiteState::Stopped {
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    // Still lagging a little behind the command; the old epoch cannot resume.
    let last = *p.q_sent();
    assert_eq!(
        p.offer(&cmd(1000, 1, true, [0.0; 3]), J0, t),
        Err(Reject::EpochEnded { epoch: 1 })
    );
    assert!(p.offer(&cmd(1001, 2, true, [0.0; 3]), J0, t).is_ok());
    let out = p.step(t, &meas, &NO_WRENCH, 1.0);
    assert_eq!(out.event.map(|e| e.code), Some(EventCode::Engaged));
    assert_eq!(out.state, SiteState::Engaged);
    // The anchor is the measured pose, the command continues from the last one sent.
    let anchor = *p.anchor().unwrap();
    assert!((pos(&anchor) - pos(&chain().fk_tool(&meas))).norm() < 1e-12);
    // The filter starts from the last command, with the velocity it had, so its own path
    // stays within the joints' speed and acceleration caps: the safety layer never has to cut
    // it, nor the edge guard. A filter that restarted from the measured pose would ask for a
    // ~1e-3 rad step in the first cycle (~80 rad/s² against 6): the edge guard's braking room
    // or the acceleration cap would cut it to size (so a bound on the step sent cannot tell),
    // and `limit` / `clamps` say they did.
    assert_eq!(
        out.clamps,
        Clamps::default(),
        "the safety layer cut the first step of the new epoch"
    );
    assert!(
        out.limit.is_none(),
        "the edge guard cut the first step of the new epoch: {:?}",
        out.limit
    );
    for i in 0..6 {
        let d = out.q_cmd[i] - last[i];
        assert!(d.abs() < 1e-4, "J{} jumped {d}", i + 1);
    }
    let before = *p.counters();
    for k in 0..200u64 {
        p.offer(&cmd(1002 + k, 2, true, [0.0; 3]), J0, t).unwrap();
        t += DT_NS;
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged);
        assert_eq!(
            out.clamps,
            Clamps::default(),
            "the safety layer cut the new epoch at cycle {k}"
        );
        assert!(
            out.limit.is_none(),
            "the edge guard cut the new epoch at cycle {k}: {:?}",
            out.limit
        );
        lag(&mut meas, &out.q_cmd);
    }
    let after = *p.counters();
    assert_eq!(
        (after.clamp_velocity, after.clamp_acceleration),
        (before.clamp_velocity, before.clamp_acceleration)
    );
}

/// Runs `p` until it reports `stopped`; returns the time after the last step.
fn run_until_stopped(p: &mut Pipeline, meas: &mut Joints, mut t: u64) -> u64 {
    while p.state() != SiteState::Stopped {
        let out = p.step(t, meas, &NO_WRENCH, 1.0);
        lag(meas, &out.q_cmd);
        t += DT_NS;
    }
    t
}

#[test]
fn the_same_session_after_a_forget_is_bound_by_its_ended_epoch() {
    // The partition case: the lease lapses mid-motion (hold), the site forgets the operator
    // (liveliness lost, then the lease granted anew), and the same session comes back still
    // holding the clutch of epoch 1 with its whole 0.3 m delta.
    let (mut p, mut meas, _, _, t) = drive_then_cut(FilterKind::Smooth);
    let mut t = run_until_stopped(&mut p, &mut meas, t);
    let seq = 1000; // the same session: above every seq drive_then_cut sent
    p.forget_operator("alice");
    p.forget_operator("alice"); // liveliness loss and lease re-grant both forget
    let held = *p.q_sent();
    for k in 1..=50 {
        assert_eq!(
            p.offer(&cmd(seq + k, 1, true, [0.3, 0.0, 0.0]), J0, t),
            Err(Reject::EpochEnded { epoch: 1 })
        );
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Stopped);
        assert_eq!(out.q_cmd, held, "moved without a clutch-in");
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    // Clutch-out, then a new epoch: engages at the measured pose.
    p.offer(&cmd(seq + 51, 1, false, [0.3, 0.0, 0.0]), J0, t)
        .unwrap();
    p.offer(&cmd(seq + 52, 2, true, [0.0; 3]), J0, t).unwrap();
    let out = p.step(t, &meas, &NO_WRENCH, 1.0);
    assert_eq!(out.event.map(|e| e.code), Some(EventCode::Engaged));
    let anchor = *p.anchor().unwrap();
    assert!((pos(&anchor) - pos(&chain().fk_tool(&meas))).norm() < 1e-12);
}

#[test]
fn the_same_session_forgotten_while_engaged_keeps_its_anchor() {
    let mut p = pipeline(FilterKind::Smooth);
    let mut t = 0;
    for seq in 1..=20 {
        p.offer(&cmd(seq, 1, true, [0.001 * seq as f64, 0.0, 0.0]), J0, t)
            .unwrap();
        p.step(t, &HOME, &NO_WRENCH, 1.0);
        t += DT_NS;
    }
    let anchor = *p.anchor().unwrap();
    p.forget_operator("alice");
    p.offer(&cmd(21, 1, true, [0.021, 0.0, 0.0]), J0, t)
        .unwrap();
    let out = p.step(t, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(out.state, SiteState::Engaged);
    assert!(out.event.is_none(), "no re-anchoring for the same epoch");
    assert_eq!(*p.anchor().unwrap(), anchor);
    // And the counter is live again: a replay is a duplicate.
    assert!(matches!(
        p.offer(&cmd(21, 1, true, [0.021, 0.0, 0.0]), J0, t),
        Err(Reject::Duplicate { .. })
    ));
}

#[test]
fn a_restarted_session_begins_a_new_epoch_from_one() {
    let mut p = pipeline(FilterKind::Smooth);
    let mut meas = HOME;
    let mut t = 0;
    for seq in 1..=30 {
        let engaged = seq <= 20;
        p.offer(&cmd(seq, 3, engaged, [0.0; 3]), J0, t).unwrap();
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    let t = run_until_stopped(&mut p, &mut meas, t);
    p.forget_operator("alice");
    // seq and epoch count from 1 again.
    p.offer(&cmd(1, 1, true, [0.0; 3]), J0, t).unwrap();
    let out = p.step(t, &meas, &NO_WRENCH, 1.0);
    assert_eq!(out.event.map(|e| e.code), Some(EventCode::Engaged));
    assert_eq!(out.state, SiteState::Engaged);
}

#[test]
fn clutch_out_force_and_external_holds() {
    // Clutch-out.
    let mut p = pipeline(FilterKind::Smooth);
    p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0).unwrap();
    p.step(0, &HOME, &NO_WRENCH, 1.0);
    p.offer(&cmd(2, 1, false, [0.0; 3]), J0, DT_NS).unwrap();
    let out = p.step(DT_NS, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(out.event.map(|e| e.code.as_str()), Some("clutch_out"));
    assert_eq!(out.state, SiteState::Holding);

    // Force: 59 N is fine, 61 N holds.
    let mut p = pipeline(FilterKind::Smooth);
    p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0).unwrap();
    p.step(0, &HOME, &NO_WRENCH, 1.0);
    let out = p.step(DT_NS, &HOME, &[0.0, 59.0, 0.0, 0.0, 0.0, 0.0], 1.0);
    assert_eq!(out.state, SiteState::Engaged);
    let out = p.step(2 * DT_NS, &HOME, &[0.0, 61.0, 0.0, 0.0, 0.0, 0.0], 1.0);
    assert_eq!(out.state, SiteState::Holding);
    assert_eq!(out.event.map(|e| e.code.as_str()), Some("force_limit"));

    // Latency too high (from the site's latency watchdog).
    let mut p = pipeline(FilterKind::Smooth);
    p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0).unwrap();
    p.step(0, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(speed_scale(Some(0.6)), LatencyAction::Hold);
    let ev = p.hold(HoldReason::LatencyHigh, DT_NS).unwrap();
    assert_eq!(
        (ev.code.as_str(), ev.state),
        ("latency_high", SiteState::Holding)
    );
    assert_eq!(
        p.hold(HoldReason::LivelinessLost, DT_NS),
        None,
        "already holding"
    );
}

#[test]
fn fault_inhibits_and_reset_reseeds_from_measured() {
    let mut p = pipeline(FilterKind::Paper);
    p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0).unwrap();
    p.step(0, &HOME, &NO_WRENCH, 1.0);
    let ev = p
        .fault(FaultReason::ControllerAlarm { number: 9010 }, 1)
        .unwrap();
    assert_eq!(
        (ev.code.as_str(), ev.state),
        ("controller_alarm", SiteState::Fault)
    );
    assert_eq!(
        p.offer(&cmd(2, 1, true, [0.0; 3]), J0, 2),
        Err(Reject::Inhibited)
    );
    let out = p.step(DT_NS, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(out.q_cmd, HOME);
    assert_eq!(out.state, SiteState::Fault);
    let ev = p.reset(2 * DT_NS).unwrap();
    assert_eq!(ev.state, SiteState::Idle);
    let elsewhere = [0.1, 0.0, 1.5, 0.0, 1.571, 0.0];
    let out = p.step(3 * DT_NS, &elsewhere, &NO_WRENCH, 1.0);
    assert_eq!(out.q_cmd, elsewhere, "reset re-seeds from the encoders");
    assert_eq!(out.state, SiteState::Idle);
    // Non-finite feedback is a fault, never a command.
    let out = p.step(4 * DT_NS, &[f64::NAN; 6], &NO_WRENCH, 1.0);
    assert_eq!(out.state, SiteState::Fault);
    assert_eq!(out.q_cmd, elsewhere);
}

/// The gripper after a fault: the controller's outputs are what they are after its stop, so a
/// reset never re-sends the value from before the fault; the next gripper command sets it.
#[test]
fn a_reset_after_a_fault_forgets_the_gripper_value() {
    let mut p = pipeline(FilterKind::Smooth);
    assert_eq!(
        p.step(0, &HOME, &NO_WRENCH, 1.0).gripper,
        None,
        "none before any command"
    );
    let mut c = cmd(1, 1, true, [0.0; 3]).into_inner();
    c.gripper = Some(1.0);
    p.offer(&c.validate().unwrap(), J0, 0).unwrap();
    assert_eq!(p.step(DT_NS, &HOME, &NO_WRENCH, 1.0).gripper, Some(1.0));
    p.fault(FaultReason::LinkLost, 2 * DT_NS).unwrap();
    p.reset(3 * DT_NS).unwrap();
    let out = p.step(4 * DT_NS, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(
        out.gripper, None,
        "the pre-fault gripper value is not re-sent"
    );
    let mut c = cmd(2, 2, true, [0.0; 3]).into_inner();
    c.gripper = Some(0.0);
    p.offer(&c.validate().unwrap(), J0, 5 * DT_NS).unwrap();
    assert_eq!(p.step(6 * DT_NS, &HOME, &NO_WRENCH, 1.0).gripper, Some(0.0));
}

// ---------------------------------------------------------------- no judged age, no motion

/// A command from `op` with a translation and a rotation delta.
fn cmd_from(
    op: &str,
    seq: u64,
    epoch: u64,
    engaged: bool,
    p: [f64; 3],
    r: [f64; 3],
) -> Valid<DeltaCommand> {
    DeltaCommand {
        op: op.into(),
        seq,
        t_ns: 1_000_000_000 + seq * 11_111_111,
        epoch,
        engaged,
        delta: Delta { p, r },
        gripper: None,
        stamps: None,
    }
    .validate()
    .unwrap()
}

/// Largest joint distance between two commands, rad.
fn joint_dist(a: &Joints, b: &Joints) -> f64 {
    (0..6).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max)
}

/// Tool displacement between two joint commands, m.
fn tool_dist(a: &Joints, b: &Joints) -> f64 {
    (pos(&chain().fk_tool(a)) - pos(&chain().fk_tool(b))).norm()
}

#[test]
fn unsynced_commands_move_nothing_then_the_epoch_engages_from_its_first_anchor() {
    let mut p = pipeline(FilterKind::Smooth);
    let mut t = 1_000_000_000;
    // The arm sits a little off HOME when the operator clutches in (unsynced), then the
    // encoders read HOME again: the anchor must be the pose at the *first* command.
    let at_clutch_in: Joints = [0.002, 0.0, 1.571, 0.0, 1.571, 0.0];
    let mut meas = at_clutch_in;
    for seq in 1..=60u64 {
        // Any age: the clock offset is unknown. The hand moves on (within the origin bound).
        let x = 0.00025 * seq as f64; // up to 15 mm
        assert_eq!(
            p.offer(&cmd(seq, 1, true, [x, 0.0, 0.0]), CmdAge::Unsynced, t),
            Err(Reject::Unsynced)
        );
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Idle, "unsynced engaged at seq {seq}");
        assert!(out.event.is_none());
        assert_eq!(out.q_cmd, HOME, "unsynced moved the arm at seq {seq}");
        meas = HOME;
        t += DT_NS;
    }
    let c = p.counters();
    assert_eq!((c.unsynced, c.accepted, c.epoch_not_at_origin), (60, 0, 0));
    let anchor = *p.anchor().unwrap();
    assert!((pos(&anchor) - pos(&chain().fk_tool(&at_clutch_in))).norm() < 1e-12);
    // The clock syncs: the same epoch's judged commands engage it from that anchor. Its delta is
    // 15 mm by now (within the origin bound, checked again at the first judged command), then
    // the operator goes on to 30 mm.
    let mut prev = *p.q_sent();
    let mut seq = 60;
    for k in 0..600u64 {
        if k % 3 == 0 {
            seq += 1;
            let x = if k == 0 { 0.015 } else { 0.03 };
            p.offer(&cmd(seq, 1, true, [x, 0.0, 0.0]), J0, t).unwrap();
        }
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        if k < 3 {
            // Engaging continues from the last command at rest, toward the 15 mm target: the
            // filter's first steps need no cut from the safety layer (a jump would: the
            // acceleration cap would cut it to size, so the step sent cannot tell, `clamps`
            // can). Later, on its way to the 15 mm step of the target, the filter's Cartesian
            // limits may ask a joint for more than its cap, which the safety layer then cuts.
            assert_eq!(
                out.clamps,
                Clamps::default(),
                "engaging after sync, cycle {k}"
            );
        }
        if k == 0 {
            assert_eq!(out.event.map(|e| e.code), Some(EventCode::Engaged));
            assert!(
                joint_dist(&out.q_cmd, &HOME) < 1e-4,
                "engaging jumped {}",
                joint_dist(&out.q_cmd, &HOME)
            );
        }
        assert_eq!(out.state, SiteState::Engaged);
        assert_eq!(*p.anchor().unwrap(), anchor, "re-anchored at cycle {k}");
        prev = out.q_cmd;
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    // Where the operator asked, relative to the clutch-in pose.
    let want = pos(&anchor) + Vector3::new(0.03, 0.0, 0.0);
    let got = pos(&chain().fk_tool(&prev));
    assert!((got - want).norm() < 1e-3, "{}", (got - want).norm());
}

#[test]
fn a_delta_built_up_while_unsynced_is_not_driven_when_the_clock_syncs() {
    // The epoch registers at the origin while unsynced; the operator, seeing nothing move,
    // pushes on to 60 mm. Engaging on the first judged command would drive those 60 mm at once
    // with no new input: it is refused by the origin rule and the epoch ends.
    let mut p = pipeline(FilterKind::Smooth);
    let mut t = 0;
    for seq in 1..=60u64 {
        let x = 0.001 * seq as f64;
        assert_eq!(
            p.offer(&cmd(seq, 1, true, [x, 0.0, 0.0]), CmdAge::Unsynced, t),
            Err(Reject::Unsynced)
        );
        p.step(t, &HOME, &NO_WRENCH, 1.0);
        t += DT_NS;
    }
    let r = p.offer(&cmd(61, 1, true, [0.06, 0.0, 0.0]), J0, t);
    let Err(reject) = r else {
        panic!("the first judged command 60 mm from the origin was accepted: {r:?}");
    };
    assert!(matches!(reject, Reject::EpochNotAtOrigin { epoch: 1, .. }));
    assert!(p.announcement(&reject, t).is_some());
    assert_eq!(p.counters().epoch_not_at_origin, 1);
    let mut meas = HOME;
    for k in 0..300u64 {
        if k % 3 == 0 {
            let r = p.offer(&cmd(62 + k, 1, true, [0.06, 0.0, 0.0]), J0, t);
            assert!(matches!(r, Err(Reject::EpochEnded { epoch: 1 })), "{r:?}");
        }
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        assert_ne!(out.state, SiteState::Engaged);
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    assert!(joint_dist(p.q_sent(), &HOME) < 1e-9, "the arm moved");
    // A new epoch from the origin drives (control).
    let mut seq = 1000;
    for k in 0..600u64 {
        if k % 3 == 0 {
            seq += 1;
            let x = (0.0002 * k as f64).min(0.03);
            p.offer(&cmd(seq, 2, true, [x, 0.0, 0.0]), J0, t).unwrap();
        }
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    assert!(
        (pos(&chain().fk_tool(p.q_sent())) - pos(&chain().fk_tool(&HOME))).norm() > 0.02,
        "a new epoch from the origin must move"
    );
}

#[test]
fn a_clutch_out_with_a_newer_epoch_number_holds() {
    // A client that numbers its clutch changes sends its release as epoch 2 while epoch 1 is
    // engaged: the site must hold, not keep driving to the last target.
    let mut p = pipeline(FilterKind::Smooth);
    let mut t = 0;
    let mut meas = HOME;
    for seq in 1..=60u64 {
        let x = 0.0005 * seq as f64;
        p.offer(&cmd(seq, 1, true, [x, 0.0, 0.0]), J0, t).unwrap();
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    assert_eq!(p.state(), SiteState::Engaged);
    p.offer(&cmd(61, 2, false, [0.03, 0.0, 0.0]), J0, t)
        .unwrap();
    let out = p.step(t, &meas, &NO_WRENCH, 1.0);
    assert_eq!(
        out.event.map(|e| e.code),
        Some(EventCode::Hold(HoldReason::ClutchOut))
    );
    assert_eq!(out.state, SiteState::Holding);
}

#[test]
fn an_unsynced_first_command_far_from_the_origin_still_ends_its_epoch() {
    let mut p = pipeline(FilterKind::Smooth);
    let mut t = 0;
    assert!(matches!(
        p.offer(&cmd(1, 1, true, [0.2, 0.0, 0.0]), CmdAge::Unsynced, t),
        Err(Reject::EpochNotAtOrigin { epoch: 1, .. })
    ));
    p.step(t, &HOME, &NO_WRENCH, 1.0);
    // Synced now: the refused epoch stays refused.
    for seq in 2..=40 {
        t += DT_NS;
        assert_eq!(
            p.offer(&cmd(seq, 1, true, [0.2, 0.0, 0.0]), J0, t),
            Err(Reject::EpochEnded { epoch: 1 })
        );
        let out = p.step(t, &HOME, &NO_WRENCH, 1.0);
        assert_eq!(out.q_cmd, HOME);
        assert_eq!(out.state, SiteState::Idle);
    }
    assert_eq!(p.counters().epoch_not_at_origin, 1);
    // A new epoch at its origin engages.
    p.offer(&cmd(41, 2, true, [0.0; 3]), J0, t).unwrap();
    let out = p.step(t, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(out.state, SiteState::Engaged);
}

#[test]
fn the_stale_gate_is_relative_to_the_link_latency() {
    let mut p = pipeline(FilterKind::Smooth);
    let on_wan = |age_ns: i64| CmdAge::Judged {
        age_ns,
        link_ns: 200_000_000,
    };
    // A 200 ms hop: 250 ms old is 50 ms late (fresh), 360 ms is 160 ms late (stale).
    assert!(
        p.offer(&cmd(1, 1, true, [0.0; 3]), on_wan(250_000_000), 0)
            .is_ok()
    );
    let out = p.step(0, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(out.state, SiteState::Engaged);
    assert!(matches!(
        p.offer(&cmd(2, 1, true, [0.0; 3]), on_wan(360_000_000), 0),
        Err(Reject::Stale { .. })
    ));
    // Above 500 ms always stale, whatever the link.
    for (seq, link_ns) in [(3, 200_000_000), (4, 450_000_000), (5, i64::MAX)] {
        assert!(matches!(
            p.offer(
                &cmd(seq, 1, true, [0.0; 3]),
                CmdAge::Judged {
                    age_ns: 520_000_000,
                    link_ns
                },
                0
            ),
            Err(Reject::Stale { .. })
        ));
    }
    assert_eq!((p.counters().accepted, p.counters().stale), (1, 4));
}

// ---------------------------------------------------------------- epoch origin rule

/// Offers a refused far first command of `epoch`, then keeps sending that epoch for 0.5 s with a
/// servo-lagged arm: every one refused, an `epoch_not_at_origin` announcement, the arm moving
/// less than 1 mm. Returns the time after the last step and the next seq.
fn refuse_far_epoch(
    p: &mut Pipeline,
    meas: &mut Joints,
    op: &str,
    mut seq: u64,
    epoch: u64,
    far: ([f64; 3], [f64; 3]),
    mut t: u64,
) -> (u64, u64) {
    let before = p.counters().epoch_not_at_origin;
    let start = *p.q_sent();
    let r = p.offer(&cmd_from(op, seq, epoch, true, far.0, far.1), J0, t);
    let Err(reject) = r else {
        panic!("{op}: a first command {far:?} from the origin was accepted");
    };
    assert!(
        matches!(reject, Reject::EpochNotAtOrigin { epoch: e, .. } if e == epoch),
        "{reject:?}"
    );
    assert_eq!(reject.code(), "epoch_not_at_origin");
    let ev = p.announcement(&reject, t).expect("announced");
    assert_eq!(ev.code, EventCode::EpochNotAtOrigin);
    assert_eq!(ev.code.as_str(), "epoch_not_at_origin");
    assert_eq!(
        ev.code.kind(),
        teleop_protocol::messages::EventKind::Watchdog
    );
    assert_eq!(p.counters().epoch_not_at_origin, before + 1);
    for k in 0..143u64 {
        if k > 0 && k % 3 == 0 {
            seq += 1;
            let r = p.offer(&cmd_from(op, seq, epoch, true, far.0, far.1), J0, t);
            assert_eq!(r, Err(Reject::EpochEnded { epoch }), "{op}: later command");
            assert!(p.announcement(&Reject::EpochEnded { epoch }, t).is_none());
        }
        let out = p.step(t, meas, &NO_WRENCH, 1.0);
        assert_ne!(
            out.state,
            SiteState::Engaged,
            "{op}: engaged a refused epoch"
        );
        lag(meas, &out.q_cmd);
        t += DT_NS;
    }
    let moved = tool_dist(&start, p.q_sent());
    assert!(
        moved < 1e-3,
        "{op}: the refused epoch moved the arm {moved} m"
    );
    (t, seq + 1)
}

/// A new epoch at its origin, ramping to 30 mm along +x: the arm follows (control).
fn proper_epoch_moves(
    p: &mut Pipeline,
    meas: &mut Joints,
    op: &str,
    mut seq: u64,
    epoch: u64,
    mut t: u64,
) -> u64 {
    let start = *p.q_sent();
    for k in 0..600u64 {
        if k % 3 == 0 {
            let x = (0.0001 * k as f64).min(0.03);
            p.offer(
                &cmd_from(op, seq, epoch, true, [x, 0.0, 0.0], [0.0; 3]),
                J0,
                t,
            )
            .unwrap();
            seq += 1;
        }
        let out = p.step(t, meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged, "{op}: epoch {epoch}");
        lag(meas, &out.q_cmd);
        t += DT_NS;
    }
    let moved = tool_dist(&start, p.q_sent());
    assert!(moved > 0.02, "{op}: a proper epoch moved only {moved} m");
    seq
}

#[test]
fn a_first_command_far_from_the_origin_is_refused_and_ends_its_epoch() {
    let far_p = ([0.2, 0.0, 0.0], [0.0; 3]);
    let far_r = ([0.0; 3], [0.0, 0.0, 0.2]);
    let mut p = pipeline(FilterKind::Smooth);
    let mut meas = HOME;
    let (t, seq) = refuse_far_epoch(&mut p, &mut meas, "alice", 1, 1, far_p, 0);
    // Clutch-out, a new epoch at the origin: moves.
    p.offer(&cmd(seq, 1, false, [0.2, 0.0, 0.0]), J0, t)
        .unwrap();
    let seq = proper_epoch_moves(&mut p, &mut meas, "alice", seq + 1, 2, t);
    // The rotation bound too (clutch-out first: the hold brakes to rest).
    let t = run_until_stopped(&mut p, &mut meas, 10_000_000_000);
    let (t, seq) = refuse_far_epoch(&mut p, &mut meas, "alice", seq, 3, far_r, t);
    let _ = proper_epoch_moves(&mut p, &mut meas, "alice", seq, 4, t);
}

#[test]
fn the_origin_rule_holds_after_a_lease_grant_and_a_site_restart() {
    let far = ([0.0, 0.2, 0.0], [0.0; 3]);
    // Site restart: a fresh pipeline, an operator already deep into an epoch.
    let mut p = pipeline(FilterKind::Smooth);
    let mut meas = HOME;
    let (t, seq) = refuse_far_epoch(&mut p, &mut meas, "alice", 500, 7, far, 0);
    let seq = proper_epoch_moves(&mut p, &mut meas, "alice", seq, 8, t);
    let t = run_until_stopped(&mut p, &mut meas, 10_000_000_000);

    // The lease granted anew to the same session (forget): its next epoch far → refused.
    p.forget_operator("alice");
    let (t, _) = refuse_far_epoch(&mut p, &mut meas, "alice", seq, 9, far, t);
    // …and to a restarted session counting from 1, whose epoch began before the grant.
    p.forget_operator("alice");
    let (t, _) = refuse_far_epoch(&mut p, &mut meas, "alice", 1, 1, far, t);
    // A third party granted the lease, its epoch begun before it held the lease.
    let (t, bob_seq) = refuse_far_epoch(&mut p, &mut meas, "bob", 40, 3, far, t);
    let _ = proper_epoch_moves(&mut p, &mut meas, "bob", bob_seq, 4, t);
}

#[test]
fn a_far_new_epoch_while_engaged_is_refused_and_the_old_one_holds() {
    // The clutch-out was lost: the operator's next epoch arrives while engaged, far away.
    let mut p = pipeline(FilterKind::Smooth);
    let mut meas = HOME;
    let seq = proper_epoch_moves(&mut p, &mut meas, "alice", 1, 1, 0);
    let t = 600 * DT_NS;
    let r = p.offer(&cmd(seq, 2, true, [0.2, 0.0, 0.0]), J0, t);
    assert!(matches!(r, Err(Reject::EpochNotAtOrigin { epoch: 2, .. })));
    let out = p.step(t, &meas, &NO_WRENCH, 1.0);
    assert_eq!(out.state, SiteState::Holding);
    assert_eq!(out.event.map(|e| e.code.as_str()), Some("clutch_out"));
    // Neither epoch moves again.
    assert_eq!(
        p.offer(&cmd(seq + 1, 1, true, [0.03, 0.0, 0.0]), J0, t),
        Err(Reject::OldEpoch {
            epoch: 1,
            current: 2
        })
    );
    let t = run_until_stopped(&mut p, &mut meas, t + DT_NS);
    assert_eq!(
        p.offer(&cmd(seq + 2, 2, true, [0.2, 0.0, 0.0]), J0, t),
        Err(Reject::EpochEnded { epoch: 2 })
    );
}

// ---------------------------------------------------------------- e-stop wins

#[test]
fn estop_in_fault_wins_and_its_reset_reseeds() {
    let mut p = pipeline(FilterKind::Smooth);
    let mut meas = HOME;
    let _ = proper_epoch_moves(&mut p, &mut meas, "alice", 1, 1, 0);
    let t = 600 * DT_NS;
    p.fault(FaultReason::LinkLost, t).unwrap();
    assert!(!p.command_is_live());
    let ev = p.estop(t + 1).expect("an e-stop in fault is not ignored");
    assert_eq!((ev.code, ev.state), (EventCode::Estop, SiteState::Estop));
    assert_eq!(p.counters().estops, 1);
    let held = *p.q_sent();
    for k in 1..=20 {
        let out = p.step(t + k * DT_NS, &meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Estop);
        assert_eq!(out.q_cmd, held, "no brake in fault: the controller stopped");
    }
    // A further fault keeps the e-stop.
    assert_eq!(p.fault(FaultReason::BadFeedback, t), None);
    assert_eq!(p.state(), SiteState::Estop);
    assert!(!p.command_is_live(), "a pre-fault set-point is never sent");
    // The reset comes up idle and re-seeds from the encoders (the controller stopped there).
    let ev = p.reset(t + 30 * DT_NS).unwrap();
    assert_eq!(ev.state, SiteState::Idle);
    let elsewhere = [0.05, 0.0, 1.55, 0.0, 1.571, 0.0];
    let out = p.step(t + 31 * DT_NS, &elsewhere, &NO_WRENCH, 1.0);
    assert_eq!(out.q_cmd, elsewhere);
    assert!(p.command_is_live());
}

#[test]
fn after_an_estop_nothing_moves_until_reset_then_only_a_new_epoch() {
    let mut p = pipeline(FilterKind::Smooth);
    let mut meas = HOME;
    let seq = proper_epoch_moves(&mut p, &mut meas, "alice", 1, 1, 0);
    let mut t = 600 * DT_NS;
    p.estop(t).unwrap();
    let mut rest = None;
    let mut restarted_seq = 0;
    for k in 0..400u64 {
        // Same epoch, a new epoch, then a re-acquired lease (forget, a restarted session).
        let r = match k {
            0..100 => p.offer(&cmd(seq + k, 1, true, [0.03, 0.0, 0.0]), J0, t),
            100..200 => p.offer(&cmd(seq + k, 2, true, [0.0; 3]), J0, t),
            _ => {
                if k == 200 {
                    p.forget_operator("alice");
                }
                restarted_seq = k - 199;
                p.offer(&cmd(restarted_seq, 1, true, [0.0; 3]), J0, t)
            }
        };
        assert_eq!(r, Err(Reject::Inhibited), "k = {k}");
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Estop);
        if k > 300 {
            // Braked to rest within 300 cycles and stays there.
            let q = *rest.get_or_insert(out.q_cmd);
            assert_eq!(out.q_cmd, q, "moved in estop at k = {k}");
        }
        lag(&mut meas, &out.q_cmd);
        t += DT_NS;
    }
    let rest = rest.unwrap();
    assert_eq!(p.reset(t).map(|e| e.state), Some(SiteState::Idle));
    // A reset never resumes motion: the epoch begun during the e-stop stays ended.
    for k in 1..=20 {
        assert_eq!(
            p.offer(&cmd(restarted_seq + k, 1, true, [0.0; 3]), J0, t),
            Err(Reject::EpochEnded { epoch: 1 })
        );
        let out = p.step(t, &meas, &NO_WRENCH, 1.0);
        assert_eq!((out.state, out.q_cmd), (SiteState::Idle, rest));
        t += DT_NS;
    }
    // A new clutch epoch drives again.
    let _ = proper_epoch_moves(&mut p, &mut meas, "alice", restarted_seq + 21, 2, t);
}

// ---------------------------------------------------------------- safety over time

#[test]
fn huge_target_step_is_capped_every_cycle() {
    let mut p = pipeline(FilterKind::None);
    let (mut prev2, mut prev) = (HOME, HOME);
    let mut t = 0;
    for k in 0..300u64 {
        if k % 3 == 0 {
            // The epoch begins at its origin (docs/CONTRACT.md §6.1), then jumps.
            let d = if k == 0 { [0.0; 3] } else { [0.3, 0.2, -0.2] };
            p.offer(&cmd(k + 1, 1, true, d), J0, t).unwrap();
        }
        let out = p.step(t, &HOME, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged);
        assert_within_limits(&prev2, &prev, &out.q_cmd, 0.9, "none + safety");
        prev2 = prev;
        prev = out.q_cmd;
        t += DT_NS;
    }
    assert!(p.counters().clamp_velocity > 0);
    assert!(p.counters().clamp_acceleration > 0);
}

#[test]
fn a_stalled_cycle_is_not_a_catch_up_jump() {
    for filter in [FilterKind::Paper, FilterKind::Smooth, FilterKind::None] {
        let mut p = pipeline(filter);
        let mut t = 0;
        let mut seq = 0;
        let mut max_inc: f64 = 0.0;
        let (mut prev2, mut prev) = (HOME, HOME);
        for k in 0..400u64 {
            if k % 3 == 0 {
                seq += 1;
                let x = 0.1 * (k as f64 * DT);
                p.offer(&cmd(seq, 1, true, [x, 0.0, 0.0]), J0, t).unwrap();
            }
            let out = p.step(t, &prev, &NO_WRENCH, 1.0);
            let inc = (0..6)
                .map(|i| (out.q_cmd[i] - prev[i]).abs())
                .fold(0.0, f64::max);
            if k > 300 {
                max_inc = max_inc.max(inc);
            }
            prev2 = prev;
            prev = out.q_cmd;
            t += DT_NS;
        }
        // 50 ms without a step (the target kept moving meanwhile), then one step.
        t += 50_000_000;
        seq += 1;
        let x = 0.1 * ((400.0 * DT) + 0.05);
        p.offer(&cmd(seq, 1, true, [x, 0.0, 0.0]), J0, t).unwrap();
        let out = p.step(t, &prev, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged);
        // Speed and acceleration caps hold across the gap (relative to the last command sent).
        assert_within_limits(&prev2, &prev, &out.q_cmd, 0.9, "after the gap");
        let inc = (0..6)
            .map(|i| (out.q_cmd[i] - prev[i]).abs())
            .fold(0.0, f64::max);
        if filter != FilterKind::None {
            assert!(
                inc <= max_inc * 1.05 + 1e-6,
                "{filter:?}: increment after the gap {inc} vs {max_inc} before"
            );
        }
    }
}

// ---------------------------------------------------------------- smooth filter behaviour

/// Runs the smooth pipeline with a first-order servo lag; `target(t_s)` gives the delta.
fn run_smooth(
    seconds: f64,
    lead: bool,
    target: impl Fn(f64) -> [f64; 3],
) -> Vec<(f64, Vector3<f64>)> {
    run_smooth_at(seconds, lead, 90.0, target).0
}

/// [`run_smooth`] with the operator sampling at `rate_hz`; also the samples the glitch gate
/// held back.
fn run_smooth_at(
    seconds: f64,
    lead: bool,
    rate_hz: f64,
    target: impl Fn(f64) -> [f64; 3],
) -> (Vec<(f64, Vector3<f64>)>, u64) {
    let mut cfg = PipelineConfig::default();
    if !lead {
        cfg.smooth.servo_lag_pos_s = 0.0;
        cfg.smooth.servo_lag_rot_s = 0.0;
    }
    run_smooth_with(cfg, seconds, rate_hz, target)
}

/// [`run_smooth_at`] with a whole pipeline configuration.
fn run_smooth_with(
    cfg: PipelineConfig,
    seconds: f64,
    rate_hz: f64,
    target: impl Fn(f64) -> [f64; 3],
) -> (Vec<(f64, Vector3<f64>)>, u64) {
    let period_ns = (1e9 / rate_hz) as u64;
    let mut p = Pipeline::new(cfg, chain()).unwrap();
    p.seed(&HOME);
    let mut meas = HOME;
    let mut out_log = Vec::new();
    let steps = (seconds / DT) as u64;
    let mut seq = 0;
    for k in 0..steps {
        let t_ns = k * DT_NS;
        let t_s = k as f64 * DT;
        // Operator samples at `rate_hz` (90 Hz: every 11.1 ms).
        if k == 0 || (t_ns / period_ns) != ((t_ns - DT_NS) / period_ns) {
            seq += 1;
            let c = DeltaCommand {
                op: "alice".into(),
                seq,
                t_ns: 5_000_000_000 + t_ns,
                epoch: 1,
                engaged: true,
                delta: Delta {
                    p: target(t_s),
                    r: [0.0; 3],
                },
                gripper: None,
                stamps: None,
            }
            .validate()
            .unwrap();
            p.offer(&c, J0, t_ns).unwrap();
        }
        let out = p.step(t_ns, &meas, &NO_WRENCH, 1.0);
        assert_eq!(out.state, SiteState::Engaged);
        lag(&mut meas, &out.q_cmd);
        out_log.push((t_s, pos(&out.commanded)));
    }
    (out_log, p.glitches())
}

#[test]
fn smooth_tracks_a_step_without_overshoot() {
    let x0 = pos(&chain().fk_tool(&HOME));
    // Without the servo-lag lead the commanded pose is the filter's reference itself.
    let log = run_smooth(2.0, false, |t| {
        if t < 0.1 { [0.0; 3] } else { [0.02, 0.0, 0.0] }
    });
    let max_x = log.iter().map(|(_, p)| p.x - x0.x).fold(f64::MIN, f64::max);
    assert!(max_x <= 0.02 + 0.0005, "overshoot {max_x}");
    let (_, last) = log.last().unwrap();
    assert!(((last.x - x0.x) - 0.02).abs() < 0.0005, "{}", last.x - x0.x);
    assert!((last.y - x0.y).abs() < 1e-4 && (last.z - x0.z).abs() < 1e-4);
    // Within 2 mm after 0.6 s (bounded velocity and acceleration, no crawl).
    let at = log.iter().find(|(t, _)| *t >= 0.7).unwrap().1;
    assert!(((at.x - x0.x) - 0.02).abs() < 0.002, "{}", at.x - x0.x);
}

#[test]
fn smooth_suppresses_tremor() {
    let x0 = pos(&chain().fk_tool(&HOME));
    // 10 Hz, 1 mm amplitude (2 mm peak to peak) in x and z.
    let w = 2.0 * std::f64::consts::PI * 10.0;
    let log = run_smooth(3.0, true, |t| {
        [0.001 * (w * t).sin(), 0.0, 0.001 * (w * t).cos()]
    });
    let tail = &log[log.len() / 3..];
    let span = |f: &dyn Fn(&Vector3<f64>) -> f64| {
        let lo = tail.iter().map(|(_, p)| f(p)).fold(f64::MAX, f64::min);
        let hi = tail.iter().map(|(_, p)| f(p)).fold(f64::MIN, f64::max);
        hi - lo
    };
    let sx = span(&|p| p.x - x0.x);
    let sz = span(&|p| p.z - x0.z);
    assert!(
        sx < 0.2e-3 && sz < 0.2e-3,
        "commanded peak-to-peak {sx} / {sz} m for 2 mm input"
    );
}

/// The fastest commanded speed over 3-cycle windows after `from_s`, m/s.
fn peak_speed_after(log: &[(f64, Vector3<f64>)], from_s: f64) -> f64 {
    log.windows(4)
        .filter(|w| w[0].0 >= from_s)
        .map(|w| (w[3].1 - w[0].1).norm() / (w[3].0 - w[0].0))
        .fold(0.0, f64::max)
}

/// A careful placement: the hand goes down at 6 mm/s with a 9 Hz, 0.6 mm tremor on it (the
/// eval's slow final descent). Without the tremor notch the tremor rode on the reference (the
/// servo-lag lead multiplies it by ≈ 4 at 10 Hz) and on the feed-forward (flipping its
/// still-speed fade), and the command went down in bursts at several times the hand's speed;
/// what meets a surface at that speed sets the contact force (docs/CONTACT.md §5).
#[test]
fn smooth_takes_a_slow_trembling_descent_steadily() {
    let w = 2.0 * std::f64::consts::PI * 9.0;
    let hand = |t: f64| [0.0, 0.0, -0.006 * t + 0.0006 * (w * t).sin()];
    // The peak commanded speed over 3-cycle windows, and the RMS of the commanded vertical
    // speed about the hand's 6 mm/s, after the start.
    let run = |cfg: PipelineConfig| {
        let log = run_smooth_with(cfg, 3.0, 90.0, hand).0;
        let dev: Vec<f64> = log
            .windows(4)
            .filter(|w| w[0].0 >= 0.8)
            .map(|w| (w[3].1 - w[0].1).z / (w[3].0 - w[0].0) + 0.006)
            .collect();
        let rms = (dev.iter().map(|d| d * d).sum::<f64>() / dev.len().max(1) as f64).sqrt();
        (peak_speed_after(&log, 0.8), rms)
    };
    let shipped = run(PipelineConfig::default());
    let mut no_notch = PipelineConfig::default();
    no_notch.smooth.tremor_notch_hz = 0.0;
    let without = run(no_notch);
    // Measured: peak 21 mm/s, RMS 7.7 mm/s with the notch; 40 and 17.1 without it.
    assert!(
        shipped.0 < 0.025 && shipped.0 < 0.6 * without.0 && shipped.1 < 0.6 * without.1,
        "peak, RMS commanded speed {shipped:?} m/s (without the notch: {without:?})"
    );
}

#[test]
fn smooth_ignores_a_tracking_glitch() {
    let x0 = pos(&chain().fk_tool(&HOME));
    // One 10 cm outlier sample at t = 0.5 s, otherwise still.
    let log = run_smooth(1.5, true, |t| {
        if (0.5..0.511).contains(&t) {
            [0.1, 0.0, 0.0]
        } else {
            [0.0; 3]
        }
    });
    let dev = log.iter().map(|(_, p)| (p - x0).norm()).fold(0.0, f64::max);
    assert!(dev < 1e-3, "glitch moved the arm by {dev} m");
}

#[test]
fn smooth_ignores_the_eval_operators_glitches_of_two_and_three_frames() {
    // The synthetic operator's glitches (tasks::human): 2–5 cm for 1–3 frames at 90 Hz. Each
    // sample of one must be judged against the sample spacing, not the time since the last
    // sample accepted (that allowance grew with each held-back frame and let the second pass).
    let x0 = pos(&chain().fk_tool(&HOME));
    for frames in [1.0, 2.0, 3.0] {
        for jump_m in [0.021, 0.03, 0.05] {
            let log = run_smooth(1.5, true, |t| {
                if (0.5..0.5 + frames / 90.0).contains(&t) {
                    [jump_m * 0.6, 0.0, jump_m * 0.8]
                } else {
                    [0.0; 3]
                }
            });
            let dev = log.iter().map(|(_, p)| (p - x0).norm()).fold(0.0, f64::max);
            assert!(
                dev < 1e-3,
                "a {jump_m} m, {frames}-frame glitch moved the arm by {dev} m"
            );
        }
    }
}

#[test]
fn smooth_never_holds_back_a_real_hand_motion_of_up_to_1_m_s() {
    // The gate's allowance is 5 mm + 1 m/s × the sample spacing: a hand at 1 m/s (three times
    // the arm's v_max) passes at 90 Hz and at 30 Hz, and the target is followed.
    for rate_hz in [90.0, 30.0] {
        let (log, held) = run_smooth_at(1.0, true, rate_hz, |t| {
            [(t - 0.2).clamp(0.0, 0.3), 0.0, 0.0]
        });
        assert_eq!(held, 0, "{rate_hz} Hz: {held} samples held back");
        let x0 = log[0].1.x;
        let end = log.last().map_or(0.0, |(_, p)| p.x - x0);
        assert!(end > 0.2, "{rate_hz} Hz: followed only {end} m of 0.3");
    }
}

// ---------------------------------------------------------------- closed loop with the simulator

/// A synthetic operator: minimum-jerk moves between waypoints with 9 Hz tremor and 0.2 mm
/// tracker noise (deterministic), as a delta from the anchor.
fn operator_delta(t: f64) -> [f64; 3] {
    let way = [
        [0.0, 0.0, 0.0],
        [0.08, 0.03, -0.04],
        [0.08, -0.06, -0.02],
        [0.0, -0.03, 0.03],
        [0.05, 0.05, 0.0],
        [0.0, 0.0, 0.0],
    ];
    let seg = 1.2;
    let k = ((t / seg) as usize).min(way.len() - 2);
    let s = ((t - k as f64 * seg) / seg).clamp(0.0, 1.0);
    let mj = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s);
    let w = 2.0 * std::f64::consts::PI * 9.0;
    let noise = |i: u64| ((i as f64 * 12.9898).sin() * 43_758.547).fract() - 0.5;
    let n = (t * 90.0) as u64;
    std::array::from_fn(|i| {
        way[k][i]
            + (way[k + 1][i] - way[k][i]) * mj
            + 0.0005 * (w * t + i as f64).sin()
            + 0.0004 * noise(n * 3 + i as u64)
    })
}

fn move_packet(q: &Joints) -> [u8; PACKET_LEN] {
    let j: [f32; 8] = std::array::from_fn(|i| if i < 6 { q[i] as f32 } else { 0.0 });
    let p = Packet {
        command: Command::Move,
        send_type: DataType::Joint,
        recv_type: DataType::Joint,
        dat: Payload::from_joint(&j),
        ..Packet::null()
    };
    let mut buf = [0u8; PACKET_LEN];
    packet::encode(&p, &mut buf);
    buf
}

/// RMS of target vs measured tool position (m) and the simulator's alarm count.
fn closed_loop(filter: FilterKind) -> (f64, u64) {
    let mut sim = SimCore::new(SimConfig::default()).unwrap();
    let mut p = pipeline(filter);
    let ch = chain();
    let mut t = 1_000_000_000;
    sim.tick(t);
    p.seed(&sim.joints());
    let mut seq = 0;
    let (mut sum, mut n) = (0.0, 0usize);
    let total = (7.0 / DT) as u64;
    for k in 0..total {
        let ts = k as f64 * DT;
        if k == 0 || (k * DT_NS / 11_111_111) != ((k - 1) * DT_NS / 11_111_111) {
            seq += 1;
            let c = DeltaCommand {
                op: "alice".into(),
                seq,
                t_ns: t,
                epoch: 1,
                engaged: true,
                delta: Delta {
                    p: operator_delta(ts),
                    r: [0.0; 3],
                },
                gripper: None,
                stamps: None,
            }
            .validate()
            .unwrap();
            p.offer(&c, J0, t).unwrap();
        }
        let meas = sim.joints();
        let out = p.step(t, &meas, &sim.wrench_tool(), 1.0);
        if sim.handle(&move_packet(&out.q_cmd), t).is_none() {
            break;
        }
        if let Some(target) = out.target
            && ts > 0.5
        {
            sum += (pos(&target) - pos(&ch.fk_tool(&sim.joints()))).norm_squared();
            n += 1;
        }
        t += DT_NS;
        sim.tick(t);
    }
    ((sum / n.max(1) as f64).sqrt(), sim.stats().alarms)
}

#[test]
fn lockstep_with_the_simulator_smooth_beats_paper() {
    let (rms_smooth, alarms_smooth) = closed_loop(FilterKind::Smooth);
    let (rms_paper, alarms_paper) = closed_loop(FilterKind::Paper);
    assert_eq!(alarms_smooth, 0, "smooth faulted the simulator");
    assert_eq!(
        alarms_paper, 0,
        "paper faulted the simulator (safety layer on)"
    );
    eprintln!(
        "closed loop RMS: smooth {:.2} mm, paper {:.2} mm",
        rms_smooth * 1e3,
        rms_paper * 1e3
    );
    assert!(
        rms_smooth <= 0.5 * rms_paper,
        "RMS smooth {:.2} mm vs paper {:.2} mm",
        rms_smooth * 1e3,
        rms_paper * 1e3
    );
}

// ------------------------------------------------------- holds judged before an epoch engages

/// Engaged, then held by a clutch-out: the state a new epoch engages from.
fn held_after_a_clutch_out() -> (Pipeline, u64) {
    let mut p = pipeline(FilterKind::Smooth);
    p.offer(&cmd(1, 1, true, [0.0; 3]), J0, 0).unwrap();
    p.step(0, &HOME, &NO_WRENCH, 1.0);
    p.offer(&cmd(2, 1, false, [0.0; 3]), J0, DT_NS).unwrap();
    let out = p.step(DT_NS, &HOME, &NO_WRENCH, 1.0);
    assert_eq!(out.state, SiteState::Holding);
    // Brake to rest (holding → stopped).
    let mut t = 2 * DT_NS;
    for _ in 0..400 {
        p.step(t, &HOME, &NO_WRENCH, 1.0);
        t += DT_NS;
    }
    (p, t)
}

#[test]
fn a_hold_asked_for_in_the_cycle_an_epoch_would_engage_ends_that_epoch_unbegun() {
    for reason in [
        HoldReason::LeaseLost,
        HoldReason::LatencyHigh,
        HoldReason::WrenchStale,
    ] {
        let (mut p, mut t) = held_after_a_clutch_out();
        let q_before = p.step(t, &HOME, &NO_WRENCH, 1.0).q_cmd;
        t += DT_NS;
        // The new epoch's first command and the hold condition arrive in the same cycle.
        p.offer(&cmd(10, 2, true, [0.0; 3]), J0, t).unwrap();
        assert_eq!(p.hold(reason, t), None, "not engaged: no event of its own");
        let out = p.step(t, &HOME, &NO_WRENCH, 1.0);
        assert_ne!(out.state, SiteState::Engaged, "{reason:?}: must not engage");
        assert_eq!(out.event.map(|e| e.code.as_str()), Some(reason.code()));
        assert_eq!(out.q_cmd, q_before, "{reason:?}: nothing moved");
        // The epoch ended: its later commands do not engage once the condition is gone.
        for k in 1..20u64 {
            t += DT_NS;
            assert!(matches!(
                p.offer(&cmd(10 + k, 2, true, [0.001 * k as f64, 0.0, 0.0]), J0, t),
                Err(Reject::EpochEnded { epoch: 2 })
            ));
            let out = p.step(t, &HOME, &NO_WRENCH, 1.0);
            assert_ne!(out.state, SiteState::Engaged, "{reason:?}: epoch 2 ended");
        }
        // A new epoch, from the origin, engages.
        t += DT_NS;
        p.offer(&cmd(40, 3, true, [0.0; 3]), J0, t).unwrap();
        assert_eq!(p.step(t, &HOME, &NO_WRENCH, 1.0).state, SiteState::Engaged);
    }
}

#[test]
fn an_epoch_does_not_engage_into_a_force_above_the_limit() {
    let (mut p, mut t) = held_after_a_clutch_out();
    t += DT_NS;
    p.offer(&cmd(10, 2, true, [0.0; 3]), J0, t).unwrap();
    let out = p.step(t, &HOME, &[0.0, 0.0, 61.0, 0.0, 0.0, 0.0], 1.0);
    assert_ne!(out.state, SiteState::Engaged);
    assert_eq!(out.event.map(|e| e.code.as_str()), Some("force_limit"));
    // At 59 N a new epoch engages.
    t += DT_NS;
    p.offer(&cmd(11, 3, true, [0.0; 3]), J0, t).unwrap();
    let out = p.step(t, &HOME, &[0.0, 0.0, 59.0, 0.0, 0.0, 0.0], 1.0);
    assert_eq!(out.state, SiteState::Engaged);
}
