//! The admittance stage in the loop: the pipeline against the simulator core with a table under
//! the tool (injected clock, the core's immediate path), the in-process twin of the end-to-end
//! contact test (tests/tests/site/contact_e2e.rs).

use teleop_protocol::messages::{Delta, DeltaCommand, FilterKind, SiteState};
use teleop_protocol::{Valid, Validate};

use super::intake::CmdAge;
use super::{Clamps, ContactConfig, ContactMode, HoldReason, Pipeline, PipelineConfig};
use crate::kinematics::Chain;
use crate::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet, Payload};
use crate::melfa::sim::{SimConfig, SimCore, World, codes};

const DT_NS: u64 = 3_500_000;
const J0: CmdAge = CmdAge::Judged {
    age_ns: 0,
    link_ns: 0,
};

fn move_packet(q: &[f64; 6]) -> [u8; PACKET_LEN] {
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

/// What one pressing run showed.
#[derive(Debug)]
struct Press {
    /// Mean |F| over the last 0.5 s, N.
    settled_n: f64,
    /// Largest |F|, N.
    peak_n: f64,
    /// Lowest measured tool z below the table top, m (positive = into it).
    deepest_m: f64,
    /// Measured tool z at the end minus the table top, m.
    end_above_m: f64,
    /// State at the end.
    end: SiteState,
    /// Force holds (`force_limit` events).
    force_holds: u32,
    /// The simulator's alarm, if any.
    alarm: Option<u32>,
    /// Largest joint change between consecutive commands from `watch_from_s` on, rad.
    moved_after_hold_rad: f64,
    /// When the site first reported `stopped` after a force hold, s.
    stopped_at_s: Option<f64>,
}

/// A table 10 mm below the tool; the operator's delta ramps from 0 to 30 mm down in 3 s and
/// stays there 2 s; `mode` and `K = 1000 N/m`.
fn press(mode: ContactMode) -> Press {
    press_in(mode, 3.0)
}

/// The rig of these tests: the simulator with a table 10 mm below the tool, and a seeded
/// `smooth` pipeline in `mode` with 1000 N/m; returns the chain, the simulator, the time (ns),
/// the table height (m) and the pipeline.
fn table_rig(mode: ContactMode) -> (Chain, SimCore, u64, f64, Pipeline) {
    let chain = Chain::rv5as().unwrap();
    let mut sim = SimCore::new(SimConfig::default()).unwrap();
    let t = 1_000_000_000u64;
    sim.tick(t);
    let table = chain.fk_tool(&sim.joints()).translation.vector.z - 0.010;
    sim.set_world(World {
        table_z_m: Some(table),
        boxes: vec![],
    });
    let mut p = Pipeline::new(
        PipelineConfig {
            filter: FilterKind::Smooth,
            ..PipelineConfig::default()
        },
        chain.clone(),
    )
    .unwrap();
    p.set_contact(&ContactConfig {
        mode,
        stiffness_n_m: [1000.0; 3],
        ..ContactConfig::default()
    })
    .unwrap();
    p.seed(&sim.joints());
    (chain, sim, t, table, p)
}

/// [`press`] with the 30 mm ramp taking `ramp_s`.
fn press_in(mode: ContactMode, ramp_s: f64) -> Press {
    press_with(mode, ramp_s, None, f64::INFINITY)
}

/// [`press_in`], with a hold requested every cycle from `hold_at_s` on (as the control cycle
/// does while a shutdown, a stale wrench or a lost lease lasts), and the commands' motion
/// watched from `watch_from_s` on.
fn press_with(mode: ContactMode, ramp_s: f64, hold_at_s: Option<f64>, watch_from_s: f64) -> Press {
    let (chain, mut sim, mut t, table, mut p) = table_rig(mode);
    let mut r = Press {
        settled_n: 0.0,
        peak_n: 0.0,
        deepest_m: f64::NEG_INFINITY,
        end_above_m: 0.0,
        end: SiteState::Idle,
        force_holds: 0,
        alarm: None,
        moved_after_hold_rad: 0.0,
        stopped_at_s: None,
    };
    let mut q_prev: Option<[f64; 6]> = None;
    let (mut settled_sum, mut settled_n) = (0.0, 0u32);
    let total = (5.0e9 / DT_NS as f64) as u64;
    let mut seq = 0;
    for k in 0..total {
        let ts = k as f64 * DT_NS as f64 * 1e-9;
        if k % 3 == 0 {
            seq += 1;
            let c = DeltaCommand {
                op: "alice".into(),
                seq,
                t_ns: t,
                epoch: 1,
                engaged: true,
                delta: Delta {
                    p: [0.0, 0.0, -0.030 * (ts / ramp_s).min(1.0)],
                    r: [0.0; 3],
                },
                gripper: None,
                stamps: None,
            }
            .validate()
            .unwrap();
            let _ = p.offer(&c, J0, t);
        }
        let w = sim.wrench_tool();
        let hold_at = hold_at_s.unwrap_or(f64::INFINITY);
        if ts >= hold_at {
            let _ = p.hold(HoldReason::External, t);
        }
        let out = p.step(t, &sim.joints(), &w, 1.0);
        if ts >= watch_from_s
            && let Some(q) = q_prev
        {
            let d = (0..6)
                .map(|i| (out.q_cmd[i] - q[i]).abs())
                .fold(0.0, f64::max);
            r.moved_after_hold_rad = r.moved_after_hold_rad.max(d);
        }
        q_prev = Some(out.q_cmd);
        if out.event.is_some_and(|e| e.code.as_str() == "force_limit") {
            r.force_holds += 1;
        }
        r.end = out.state;
        if out.state == SiteState::Stopped && r.force_holds > 0 && r.stopped_at_s.is_none() {
            r.stopped_at_s = Some(ts);
        }
        let f = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        r.peak_n = r.peak_n.max(f);
        if ts > 4.5 {
            settled_sum += f;
            settled_n += 1;
        }
        let z = chain.fk_tool(&sim.joints()).translation.vector.z;
        r.deepest_m = r.deepest_m.max(table - z);
        r.end_above_m = z - table;
        if sim.handle(&move_packet(&out.q_cmd), t).is_none() {
            r.alarm = sim.alarm().map(|a| a.code);
            break;
        }
        t += DT_NS;
        sim.tick(t);
    }
    r.alarm = r.alarm.or(sim.alarm().map(|a| a.code));
    r.settled_n = settled_sum / f64::from(settled_n.max(1));
    r
}

#[test]
fn stiffness_mode_rests_on_the_table_with_the_configured_stiffness() {
    let r = press(ContactMode::Stiffness);
    eprintln!("stiffness: {r:?}");
    assert_eq!(r.alarm, None, "{r:?}");
    assert_eq!(r.end, SiteState::Engaged, "{r:?}");
    assert_eq!(r.force_holds, 0, "{r:?}");
    // 1000 N/m × the 20 mm the target lies beyond the table: 20 N ± 30 %.
    assert!((14.0..=26.0).contains(&r.settled_n), "{r:?}");
    assert!(r.peak_n < 45.0, "{r:?}");
    // Resting on the table: in contact, penetrating only F / k_env (0.4 mm at 20 N).
    assert!(r.end_above_m < 0.0 && r.deepest_m < 0.001, "{r:?}");
}

#[test]
fn mode_off_never_stays_engaged_and_pushing_and_never_passes_through() {
    let r = press(ContactMode::Off);
    eprintln!("off: {r:?}");
    let held = r.force_holds > 0;
    let collided = r.alarm == Some(codes::COLLISION);
    assert!(held || collided, "{r:?}");
    assert_ne!(r.end, SiteState::Engaged, "{r:?}");
    // Stopped at the surface: the position-controlled arm sinks only F / k_env into it.
    assert!(r.deepest_m < 0.005, "{r:?}");
    assert!(
        r.peak_n > 60.0,
        "the stiff arm shows the spike a real one would: {r:?}"
    );
}

#[test]
fn a_force_hold_in_stiffness_mode_holds_the_yielded_pose_instead_of_pressing_on() {
    // The target goes the 30 mm down in 0.8 s: the table is met at ≈ 4 cm/s, the servo's lag
    // carries the arm past the force limit, and the site holds. The hold keeps the stage
    // yielding, and once stopped it goes on yielding while still pressed, so the arm comes to
    // rest where the stage puts it (≈ 11 N), not pressed into the table at the force the brake
    // left it with (without the yield in the hold it rests at ≈ 71 N; and since the brake comes
    // to rest before the yield has caught up, without the yield while stopped it rests at 75 N).
    let r = press_in(ContactMode::Stiffness, 0.8);
    eprintln!("fast stiffness: {r:?}");
    assert!(r.force_holds > 0, "{r:?}");
    assert_eq!(r.alarm, None, "{r:?}");
    assert_eq!(r.end, SiteState::Stopped, "{r:?}");
    assert!(r.settled_n < 40.0, "at rest after the hold: {r:?}");
    assert!(r.deepest_m < 0.005, "{r:?}");
}

#[test]
fn a_later_hold_ends_the_force_holds_settling_yield() {
    // After the force hold of the fast press the stopped arm settles by yielding (it moves);
    // a hold condition arriving then (shutdown, stale wrench, lease lost: here an external
    // hold requested every cycle from HOLD_S) ends that at once: the arm stays where it is.
    // The settling lasts ≈ 30 ms with the default filter (past 0.75 s without the tremor notch
    // and with a 4 Hz feed-forward): the later hold comes two cycles after the arm stopped,
    // wherever that is.
    let first = press_with(ContactMode::Stiffness, 0.8, None, f64::INFINITY);
    let stopped_s = first
        .stopped_at_s
        .expect("the fast press ends in a force hold and a stop");
    let hold_s = stopped_s + 0.007;
    let settling = press_with(ContactMode::Stiffness, 0.8, None, hold_s);
    let held = press_with(ContactMode::Stiffness, 0.8, Some(hold_s), hold_s + 0.004);
    eprintln!("no later hold: {settling:?}\nlater hold: {held:?}");
    assert!(settling.force_holds > 0, "{settling:?}");
    assert!(
        settling.moved_after_hold_rad > 1e-6,
        "the check must be able to fail: {settling:?}"
    );
    assert_eq!(held.end, SiteState::Stopped, "{held:?}");
    assert!(held.moved_after_hold_rad < 1e-12, "{held:?}");
}

#[test]
fn the_contact_mode_switches_only_at_rest() {
    let chain = Chain::rv5as().unwrap();
    let mut p = Pipeline::new(PipelineConfig::default(), chain).unwrap();
    let home = SimConfig::default().initial_q_rad;
    p.seed(&home);
    let off = ContactConfig {
        mode: ContactMode::Off,
        ..ContactConfig::default()
    };
    assert!(p.set_contact(&off).is_ok(), "idle is at rest");
    assert_eq!(p.contact().mode, ContactMode::Off);
    let c = DeltaCommand {
        op: "alice".into(),
        seq: 1,
        t_ns: 0,
        epoch: 1,
        engaged: true,
        delta: Delta {
            p: [0.0; 3],
            r: [0.0; 3],
        },
        gripper: None,
        stamps: None,
    }
    .validate()
    .unwrap();
    p.offer(&c, J0, 0).unwrap();
    assert_eq!(p.step(0, &home, &[0.0; 6], 1.0).state, SiteState::Engaged);
    let e = p.set_contact(&ContactConfig::default()).unwrap_err();
    assert!(e.to_string().contains("only at rest"), "{e}");
    assert_eq!(p.contact().mode, ContactMode::Off, "unchanged");
    // Invalid values are refused by name, whatever the state.
    let bad = ContactConfig {
        stiffness_n_m: [0.0; 3],
        ..ContactConfig::default()
    };
    assert!(
        p.set_contact(&bad)
            .unwrap_err()
            .to_string()
            .contains("contact.stiffness_n_m")
    );
}

/// The engaged operator's command of `epoch` at delta `z_m` (down is negative).
fn down_cmd(seq: u64, t_ns: u64, epoch: u64, engaged: bool, z_m: f64) -> Valid<DeltaCommand> {
    DeltaCommand {
        op: "alice".into(),
        seq,
        t_ns,
        epoch,
        engaged,
        delta: Delta {
            p: [0.0, 0.0, z_m],
            r: [0.0; 3],
        },
        gripper: None,
        stamps: None,
    }
    .validate()
    .unwrap()
}

fn norm3(w: &[f64; 6]) -> f64 {
    (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt()
}

#[test]
fn an_estop_while_yielding_wins_without_a_push_and_nothing_jumps_on_reset_or_resume() {
    // Pressed onto a table 10 mm below the tool, the target 30 mm down: the stage yields
    // ≈ 20 mm (the command rests on the table). Then the e-stop, a reset and a new epoch.
    let (chain, mut sim, mut t, table, mut p) = table_rig(ContactMode::Stiffness);
    let mut seq = 0;
    // One cycle: the operator's command every third cycle (if any), the step, the simulator.
    let mut cycle = |p: &mut Pipeline,
                     sim: &mut SimCore,
                     t: &mut u64,
                     cmd: Option<(u64, bool, f64)>,
                     k: u64| {
        if let Some((epoch, engaged, z)) = cmd
            && k % 3 == 0
        {
            seq += 1;
            let _ = p.offer(&down_cmd(seq, *t, epoch, engaged, z), J0, *t);
        }
        let w = sim.wrench_tool();
        let out = p.step(*t, &sim.joints(), &w, 1.0);
        assert!(
            sim.handle(&move_packet(&out.q_cmd), *t).is_some(),
            "{:?}",
            sim.alarm()
        );
        *t += DT_NS;
        sim.tick(*t);
        out
    };
    let n = |s: f64| (s * 1e9 / DT_NS as f64) as u64;
    let mut last = None;
    // The arm is never perfectly still on a contact (the yield follows the noisy force
    // direction: steps up to ≈ 1e-4 rad per cycle), so "no jump" is per
    // joint: the e-stop's brake never steps further than that joint was moving when it came.
    let mut steady = [0.0f64; 6];
    let (mut sq_sum, mut sq_n) = (0.0f64, 0u32);
    for k in 0..n(4.0) {
        let ts = k as f64 * DT_NS as f64 * 1e-9;
        let q_before = *p.q_sent();
        let out = cycle(
            &mut p,
            &mut sim,
            &mut t,
            Some((1, true, -0.030 * (ts / 3.0).min(1.0))),
            k,
        );
        let d_at_estop: [f64; 6] = std::array::from_fn(|i| out.q_cmd[i] - q_before[i]);
        if k + n(0.5) >= n(4.0) {
            for (m, d) in steady.iter_mut().zip(&d_at_estop) {
                *m = m.max(d.abs());
            }
            let step = d_at_estop.iter().map(|d| d.abs()).fold(0.0, f64::max);
            sq_sum += step * step;
            sq_n += 1;
        }
        last = Some(out);
    }
    let pressed = last.unwrap();
    // Measured over the last 0.5 s (largest joint step per cycle): RMS 4.9e-5, largest
    // 1.57e-4 rad with the default filter; 5.5e-5 / 1.30e-4 without the tremor notch and with a
    // 4 Hz feed-forward. A bound on the largest step alone (1.5e-4) sits at the noise's extreme.
    let rms_step = (sq_sum / f64::from(sq_n.max(1))).sqrt();
    assert!(
        rms_step < 7e-5 && steady.iter().all(|m| *m < 2e-4),
        "pressed, the arm is nearly still: RMS {rms_step} rad, largest {steady:?} rad per cycle"
    );
    assert_eq!(pressed.state, SiteState::Engaged);
    let yield_z = p.contact_yield()[2];
    assert!(yield_z > 0.015, "the stage is yielding: {yield_z}");
    let f_pressed = norm3(&sim.wrench_tool());
    assert!((14.0..=26.0).contains(&f_pressed), "{f_pressed}");

    // E-stop while yielding, the operator still pushing down: the state is estop and stays,
    // the arm never pushes harder than it did (no brake into the table, no yield dropped),
    // and the command stops without a jump.
    assert!(p.estop(t).is_some());
    let q_at_estop = *p.q_sent();
    let mut q_prev = q_at_estop;
    // No jump: the e-stop's brake starts from the step each joint had when it came and keeps
    // the joints' speed and acceleration caps on its own, so the safety layer never has to cut
    // its path (it would: a brake that stopped dead, or restarted from rest, asks for a step
    // change beyond the acceleration cap, which cuts it to size and says so in `clamps`).
    let before = *p.counters();
    let mut f_max = 0.0f64;
    for k in 0..n(1.0) {
        let out = cycle(&mut p, &mut sim, &mut t, Some((1, true, -0.030)), k);
        assert_eq!(out.state, SiteState::Estop);
        assert_eq!(
            out.clamps,
            Clamps::default(),
            "the safety layer cut the e-stop's brake at cycle {k}: q {:?} after {q_prev:?}",
            out.q_cmd
        );
        q_prev = out.q_cmd;
        f_max = f_max.max(norm3(&sim.wrench_tool()));
    }
    let after = *p.counters();
    assert_eq!(
        (
            after.clamp_velocity,
            after.clamp_acceleration,
            after.clamp_joint_limit
        ),
        (
            before.clamp_velocity,
            before.clamp_acceleration,
            before.clamp_joint_limit
        ),
        "the safety layer's counters moved in the e-stop"
    );
    assert!(
        f_max < f_pressed + 3.0,
        "no push: {f_max} N after {f_pressed} N"
    );
    let z = chain.fk_tool(&sim.joints()).translation.vector.z;
    assert!(
        z > table - 0.001,
        "on the table, not through it: {}",
        table - z
    );

    // Reset: idle, not a single cycle of motion.
    assert!(p.reset(t).is_some());
    for k in 0..n(0.5) {
        let out = cycle(&mut p, &mut sim, &mut t, None, k);
        assert_eq!(out.state, SiteState::Idle);
        assert_eq!(out.q_cmd, q_prev, "a reset never moves the arm");
    }

    // Resume with a new epoch from the origin: the filter starts from the last command (the
    // old yield in it), the yield from zero with the resting wrench as its bias, so the first
    // cycles move by no more than a cycle's worth, and the press does not grow.
    let mut f_max = 0.0f64;
    let mut engaged = false;
    for k in 0..n(1.5) {
        let out = cycle(&mut p, &mut sim, &mut t, Some((2, true, 0.0)), k);
        engaged |= out.state == SiteState::Engaged;
        let step = (0..6)
            .map(|i| (out.q_cmd[i] - q_prev[i]).abs())
            .fold(0.0, f64::max);
        assert!(step < 1e-3, "no jump on resume: {step} rad at cycle {k}");
        q_prev = out.q_cmd;
        f_max = f_max.max(norm3(&sim.wrench_tool()));
    }
    assert!(engaged, "the new epoch engaged");
    assert_eq!(p.state(), SiteState::Engaged);
    assert!(f_max < f_pressed + 3.0, "no push on resume: {f_max} N");
}

#[test]
fn a_touch_at_2_cm_s_is_yielded_as_fast_as_the_joint_caps_allow() {
    // The target goes the 30 mm down in 1.5 s: the table is met at ≈ 2 cm/s, the servo's lag
    // carries the arm on into it and the safety layer's joint acceleration caps bound how fast
    // the command can turn back. The stage's yield that the caps did not let through stays in
    // the stage (asked again next cycle): 34–35 N, engaged. When the core's resync took it into
    // the filter instead (the filter believed it had gone deeper), the command went on down for
    // 50 ms after the touch: 48–52 N.
    let r = press_in(ContactMode::Stiffness, 1.5);
    eprintln!("2 cm/s touch: {r:?}");
    assert_eq!(r.alarm, None, "{r:?}");
    assert_eq!(r.force_holds, 0, "{r:?}");
    assert_eq!(r.end, SiteState::Engaged, "{r:?}");
    assert!(r.peak_n < 42.0, "{r:?}");
    assert!((14.0..=26.0).contains(&r.settled_n), "{r:?}");
}
