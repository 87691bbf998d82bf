//! The operator's keep-alive against the site's watchdog (docs/CONTRACT.md §7): the
//! operator agent's own input mapper feeds the site's own pipeline on one injected clock. A hand
//! that moves, comes to rest, and then whose stream stalls for 200 ms keeps the site engaged
//! without motion; after 250 ms of stall the operator clutches out and the site holds. With the
//! keep-alive taken away (only the samples), the same stall trips the 100 ms command watchdog.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use teleop_operator::input::{InputMapper, InputSettings, Now};
use teleop_operator::rosbridge::Inbound;
use teleop_protocol::Validate;
use teleop_protocol::messages::SiteState;
use teleop_robot_site::kinematics::{Chain, Joints};
use teleop_robot_site::pipeline::intake::CmdAge;
use teleop_robot_site::pipeline::supervisor::HoldReason;
use teleop_robot_site::pipeline::{Pipeline, PipelineConfig};

const HOME: Joints = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];
const CYCLE_NS: u64 = 3_500_000;
const VR_PERIOD_NS: u64 = 11_111_111;
const MS: u64 = 1_000_000;
/// The hand moves until then, holds still until the stall, and its stream stalls from then on.
const MOVE_UNTIL_NS: u64 = 400 * MS;
const STALL_FROM_NS: u64 = 1_000 * MS;

fn now(mono_ns: u64) -> Now {
    Now {
        mono_ns,
        unix_ns: 1_767_225_600_000_000_000 + mono_ns,
    }
}

fn hand(t_ns: u64) -> Isometry3<f64> {
    // 30 mm along x at 0.075 m/s, then still.
    let s = (t_ns.min(MOVE_UNTIL_NS) as f64 * 1e-9 * 0.075).min(0.03);
    Isometry3::from_parts(
        Translation3::new(0.4 + s, 0.0, 0.5),
        UnitQuaternion::identity(),
    )
}

/// Per control cycle: the state and the commanded tool position.
struct Trace {
    state: Vec<(u64, SiteState)>,
    commanded_m: Vec<(u64, [f64; 3])>,
}

/// Runs the mapper (samples at 90 Hz, until the stall if `stall`; its keep-alive timer at 90 Hz
/// if `keep_alive`) into the pipeline (commands judged fresh on arrival; a perfect servo) for
/// 1.5 s.
fn run(keep_alive: bool, stall: bool) -> Trace {
    let chain = Chain::rv5as().unwrap();
    let mut p = Pipeline::new(PipelineConfig::default(), chain.clone()).unwrap();
    p.seed(&HOME);
    let mut m = InputMapper::new("alice", InputSettings::default());
    let mut q_meas = HOME;
    let mut trace = Trace {
        state: Vec::new(),
        commanded_m: Vec::new(),
    };
    let mut next_vr = 0u64;
    let mut pending = Vec::new();
    m.on_arrival(&Inbound::Engage(true), now(0));
    for k in 1..=(1_500 * MS / CYCLE_NS) {
        let t = k * CYCLE_NS;
        // The operator's side up to this cycle: samples on arrival, and the timer.
        while next_vr <= t {
            let input = Inbound::TargetPose {
                pose: hand(next_vr),
                stamp_ns: Some(now(next_vr).unix_ns),
            };
            if next_vr < STALL_FROM_NS || !stall {
                pending.extend(m.on_arrival(&input, now(next_vr)));
            }
            if keep_alive {
                pending.extend(m.keep_alive(now(next_vr + VR_PERIOD_NS / 2)));
            }
            next_vr += VR_PERIOD_NS;
        }
        for c in pending.drain(..) {
            let v = c.validate().unwrap();
            let age = CmdAge::Judged {
                age_ns: 0,
                link_ns: 0,
            };
            let _ = p.offer(&v, age, t);
        }
        let out = p.step(t, &q_meas, &[0.0; 6], 1.0);
        q_meas = out.q_cmd;
        trace.state.push((t, out.state));
        trace
            .commanded_m
            .push((t, out.commanded.translation.vector.into()));
    }
    trace
}

#[test]
fn keep_alive_holds_the_site_engaged_through_a_200_ms_stall_without_motion() {
    let tr = run(true, true);
    let in_window = |t: u64, a: u64, b: u64| t >= a && t < b;
    // Moving, then at rest, then stalled: engaged all the way to 200 ms into the stall.
    for &(t, s) in &tr.state {
        if in_window(t, 100 * MS, STALL_FROM_NS + 200 * MS) {
            assert_eq!(s, SiteState::Engaged, "at {} ms", t / MS);
        }
    }
    // It moved (the epoch engaged and followed the hand) …
    let at = |t0: u64| tr.commanded_m.iter().find(|(t, _)| *t >= t0).unwrap().1;
    let moved = (at(MOVE_UNTIL_NS + 300 * MS)[0] - at(50 * MS)[0]).abs();
    assert!(moved > 0.02, "the arm followed the hand: {moved} m");
    // … and the stall adds no motion: the commanded path is the one of a hand that kept
    // streaming its still pose (the filter is still settling the last 0.1 mm either way).
    let still = run(true, false);
    for (&(t, c), &(_, r)) in tr.commanded_m.iter().zip(&still.commanded_m) {
        if in_window(t, STALL_FROM_NS, STALL_FROM_NS + 200 * MS) {
            let d = ((c[0] - r[0]).powi(2) + (c[1] - r[1]).powi(2) + (c[2] - r[2]).powi(2)).sqrt();
            assert!(
                d < 2e-5,
                "{d} m off the streamed path {} ms into the stall",
                (t - STALL_FROM_NS) / MS
            );
        }
    }
    assert_eq!(
        still.state.last().unwrap().1,
        SiteState::Engaged,
        "a streaming hand stays engaged"
    );
    // After 250 ms of stall the operator clutched out: the site is no longer engaged (at 500 ms).
    let end = tr.state.last().unwrap().1;
    assert_ne!(
        end,
        SiteState::Engaged,
        "still engaged 500 ms into the stall"
    );
}

#[test]
fn without_the_keep_alive_the_same_stall_trips_the_watchdog() {
    let tr = run(false, true);
    let held = tr
        .state
        .iter()
        .find(|(t, s)| *t > STALL_FROM_NS && *s != SiteState::Engaged)
        .expect("the watchdog holds");
    assert!(
        held.0 < STALL_FROM_NS + 200 * MS,
        "held only {} ms into the stall",
        (held.0 - STALL_FROM_NS) / MS
    );
}

/// The lease lapses 50 ms into the stall (renewals lost: the site's watch holds every cycle
/// while it is gone) and comes back 100 ms later, while the operator, not noticing, keeps
/// re-sending the engaged epoch's last delta. The hold ended the epoch: the
/// keep-alive's commands are refused as of an ended epoch, the site never engages again and
/// the command does not move once stopped. (A lapse is not a stall the keep-alive may bridge.)
#[test]
fn the_keep_alive_does_not_keep_a_lapsed_leases_epoch_driving() {
    const LAPSE_FROM_NS: u64 = STALL_FROM_NS + 50 * MS;
    const LAPSE_TO_NS: u64 = STALL_FROM_NS + 150 * MS;
    let chain = Chain::rv5as().unwrap();
    let mut p = Pipeline::new(PipelineConfig::default(), chain).unwrap();
    p.seed(&HOME);
    let mut m = InputMapper::new("alice", InputSettings::default());
    let mut q_meas = HOME;
    let mut next_vr = 0u64;
    let mut pending = Vec::new();
    let (mut after_lapse, mut refused_ended, mut accepted_after) = (0, 0, 0);
    let mut stopped_at: Option<[f64; 6]> = None;
    let mut states = Vec::new();
    m.on_arrival(&Inbound::Engage(true), now(0));
    for k in 1..=(1_500 * MS / CYCLE_NS) {
        let t = k * CYCLE_NS;
        while next_vr <= t {
            if next_vr < STALL_FROM_NS {
                let input = Inbound::TargetPose {
                    pose: hand(next_vr),
                    stamp_ns: Some(now(next_vr).unix_ns),
                };
                pending.extend(m.on_arrival(&input, now(next_vr)));
            }
            pending.extend(m.keep_alive(now(next_vr + VR_PERIOD_NS / 2)));
            next_vr += VR_PERIOD_NS;
        }
        let lapsed = (LAPSE_FROM_NS..LAPSE_TO_NS).contains(&t);
        for c in pending.drain(..) {
            let engaged = c.engaged;
            let v = c.validate().unwrap();
            let age = CmdAge::Judged {
                age_ns: 0,
                link_ns: 0,
            };
            let r = p.offer(&v, age, t);
            if t >= LAPSE_TO_NS && engaged {
                after_lapse += 1;
                match r {
                    Err(teleop_robot_site::pipeline::Reject::EpochEnded { .. }) => {
                        refused_ended += 1
                    }
                    Ok(_) => accepted_after += 1,
                    Err(_) => {}
                }
            }
        }
        if lapsed {
            // As the control cycle does while `watch::decide` finds the lease gone.
            let _ = p.hold(HoldReason::LeaseLost, t);
        }
        let out = p.step(t, &q_meas, &[0.0; 6], 1.0);
        q_meas = out.q_cmd;
        if (100 * MS..LAPSE_FROM_NS).contains(&t) {
            assert_eq!(out.state, SiteState::Engaged, "at {} ms", t / MS);
        }
        if t >= LAPSE_FROM_NS {
            states.push(out.state);
            assert_ne!(
                out.state,
                SiteState::Engaged,
                "engaged again {} ms after the lapse began",
                (t - LAPSE_FROM_NS) / MS
            );
        }
        if out.state == SiteState::Stopped && stopped_at.is_none() {
            stopped_at = Some(out.q_cmd);
        }
        if let Some(q) = stopped_at {
            assert_eq!(out.q_cmd, q, "moved after stopping, at {} ms", t / MS);
        }
    }
    // The hold took effect at the lapse: holding (braking), or at once stopped when the arm was
    // already at rest (it has been still for 650 ms: the default filter settles exactly there;
    // without the tremor notch and with a 4 Hz feed-forward it still creeps and holds for one
    // cycle).
    assert!(
        matches!(
            states.first(),
            Some(SiteState::Holding | SiteState::Stopped)
        ),
        "{states:?}"
    );
    assert!(stopped_at.is_some(), "never stopped");
    // The keep-alive kept sending the engaged epoch after the lease came back (it clutches out
    // only 250 ms into the stall) and every one of those commands was refused as ended.
    assert!(
        after_lapse >= 3,
        "{after_lapse} engaged commands after the lapse"
    );
    assert_eq!(
        accepted_after, 0,
        "an engaged command of the lapsed epoch was accepted"
    );
    assert_eq!(refused_ended, after_lapse);
}
