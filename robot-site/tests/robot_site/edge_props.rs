//! The workspace edge: slow ramps toward targets the arm cannot reach, on the
//! pure pipeline and the simulator core in lockstep on one injected clock (as `eval` drives
//! them: 90 Hz commands judged 5 ms old, one real Mxt MOVE datagram per 3.5 ms cycle, the reply's
//! FB_JOINT as the next feedback). Everything is measured on the **joint commands** through FK:
//! travel along the commanded line, distance off it, motion back against it, translation during
//! a pure rotation, branch changes, faults.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use nalgebra::Vector3;
use proptest::prelude::*;
use teleop_protocol::Validate;
use teleop_protocol::messages::{Delta, DeltaCommand, FilterKind, SiteState};
use teleop_robot_site::eval::{Profile, RunSpec, Variant, eval_driver_config, run_one, run_with};
use teleop_robot_site::kinematics::{Chain, Joints, manipulability};
use teleop_robot_site::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet, Payload};
use teleop_robot_site::melfa::sim::{SimConfig, SimCore};
use teleop_robot_site::pipeline::edge::W_SLOW;
use teleop_robot_site::pipeline::intake::CmdAge;
use teleop_robot_site::pipeline::supervisor::EdgeLimit;
use teleop_robot_site::pipeline::{Pipeline, PipelineConfig};

const HOME: Joints = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];
/// One-way delay (and judged age) of every command, as in `eval`.
const LATENCY_NS: u64 = 5_000_000;
const VR_PERIOD_NS: u64 = 11_111_111;

/// What one ramp did, measured on the joint commands.
#[derive(Debug, Clone, Default)]
struct Ramp {
    /// Furthest travel along the commanded direction, m.
    along_m: f64,
    /// Largest distance of the tool point from the commanded line, m.
    off_m: f64,
    /// Largest motion back against the command (from the furthest point reached, capped at the
    /// commanded end point), m.
    back_m: f64,
    /// Largest translation from the start (reported for rotation-only commands), m.
    translation_m: f64,
    /// Largest rotation progress about the commanded axis, rad.
    rot_along_rad: f64,
    /// Simulator alarms plus pipeline faults.
    faults: u64,
    /// The IK branch changed (shoulder, elbow or wrist indicator changed sign).
    branch_changed: bool,
    /// Tool speed over the last 0.2 s of the run, m/s.
    end_speed_m_s: f64,
    /// `StepOutput::limit` at the end.
    end_limit: Option<EdgeLimit>,
    /// State at the end.
    end_state: Option<SiteState>,
    /// `edge_limited` counter at the end.
    edge_limited: u64,
    /// Largest tool motion between two consecutive joint commands, m.
    max_step_m: f64,
    /// Tool distance from the start pose at the end of the run, m.
    end_from_start_m: f64,
}

fn move_packet(q: &Joints, tx: &mut [u8; PACKET_LEN]) {
    let j = [
        q[0] as f32,
        q[1] as f32,
        q[2] as f32,
        q[3] as f32,
        q[4] as f32,
        q[5] as f32,
        0.0,
        0.0,
    ];
    let p = Packet {
        command: Command::Move,
        send_type: DataType::Joint,
        dat: Payload::from_joint(&j),
        recv_type: DataType::FbJoint,
        ..Packet::null()
    };
    packet::encode(&p, tx);
}

fn cmd(seq: u64, t_ns: u64, p: [f64; 3], r: [f64; 3]) -> teleop_protocol::Valid<DeltaCommand> {
    DeltaCommand {
        op: "edge".into(),
        seq,
        t_ns,
        epoch: 1,
        engaged: true,
        delta: Delta { p, r },
        gripper: None,
        stamps: None,
    }
    .validate()
    .unwrap()
}

/// From `start`, ramps the delta linearly from zero to `(dp, dr)` over `ramp_s`, then holds it
/// for `hold_s`. Safety on, `smooth` filter, default configuration.
fn ramp(start: &Joints, dp: [f64; 3], dr: [f64; 3], ramp_s: f64, hold_s: f64) -> Ramp {
    let profile = |t_s: f64| (t_s / ramp_s).clamp(0.0, 1.0);
    run(start, dp, dr, &profile, ramp_s + hold_s, ramp_s + hold_s)
}

/// The rig: the delta is `profile(t)·(dp, dr)` for `total_s`; the line metrics are taken while
/// `t ≤ push_s` (the push), the step size and the end pose over the whole run.
fn run(
    start: &Joints,
    dp: [f64; 3],
    dr: [f64; 3],
    profile: &dyn Fn(f64) -> f64,
    total_s: f64,
    push_s: f64,
) -> Ramp {
    let chain = Chain::rv5as().unwrap();
    let sim_cfg = SimConfig {
        initial_q_rad: *start,
        ..SimConfig::default()
    };
    let cycle_ns = sim_cfg.cycle.as_nanos() as u64;
    let mut sim = SimCore::new(sim_cfg).unwrap();
    let cfg = PipelineConfig {
        filter: FilterKind::Smooth,
        cycle_s: cycle_ns as f64 * 1e-9,
        ..PipelineConfig::default()
    };
    let mut pl = Pipeline::new(cfg, chain.clone()).unwrap();
    let t0: u64 = 1_000_000_000;
    sim.tick(t0);
    let mut q_meas = sim.joints();
    pl.seed(&q_meas);

    let p0 = chain.fk_tool(&q_meas);
    let dpv = Vector3::from(dp);
    let u = if dpv.norm() > 1e-9 {
        dpv / dpv.norm()
    } else {
        Vector3::zeros()
    };
    let drv = Vector3::from(dr);
    let ur = if drv.norm() > 1e-9 {
        drv / drv.norm()
    } else {
        Vector3::zeros()
    };
    let b0 = chain.branch(start).unwrap();

    let mut m = Ramp::default();
    let mut wrench = [0.0; 6];
    let mut tx = [0u8; PACKET_LEN];
    let mut seq = 0u64;
    let mut next_vr = t0;
    let mut in_flight: std::collections::VecDeque<(u64, _)> = Default::default();
    let total_ns = (total_s * 1e9) as u64;
    let push_ns = (push_s * 1e9) as u64;
    let mut x_prev = p0;
    let n = total_ns / cycle_ns;
    let tail = (0.2e9 as u64 / cycle_ns).max(1);
    let mut p_tail_start = p0.translation.vector;
    let mut max_along = 0.0f64;
    for k in 0..n {
        let now = t0 + k * cycle_ns;
        while next_vr <= now {
            let s = profile((next_vr - t0) as f64 * 1e-9);
            seq += 1;
            let c = cmd(seq, next_vr, (dpv * s).into(), (drv * s).into());
            in_flight.push_back((next_vr + LATENCY_NS, c));
            next_vr += VR_PERIOD_NS;
        }
        while in_flight.front().is_some_and(|(due, _)| *due <= now) {
            let (_, c) = in_flight.pop_front().unwrap();
            let age = CmdAge::Judged {
                age_ns: LATENCY_NS as i64,
                link_ns: LATENCY_NS as i64,
            };
            let _ = pl.offer(&c, age, now);
        }
        let out = pl.step(now, &q_meas, &wrench, 1.0);
        move_packet(&out.q_cmd, &mut tx);
        match sim.handle(&tx, now).and_then(|r| packet::decode(&r).ok()) {
            Some(reply) => {
                if let Some(fb) = reply.monitor(DataType::FbJoint) {
                    q_meas = fb.joint6_rad();
                }
                wrench = sim.wrench_tool();
            }
            None => {
                m.faults += 1;
                break;
            }
        }
        let x = chain.fk_tool(&out.q_cmd);
        let rel = x.translation.vector - p0.translation.vector;
        m.max_step_m = m
            .max_step_m
            .max((x.translation.vector - x_prev.translation.vector).norm());
        x_prev = x;
        m.end_from_start_m = rel.norm();
        if now - t0 <= push_ns {
            m.translation_m = m.translation_m.max(rel.norm());
            if dpv.norm() > 1e-9 {
                let along = rel.dot(&u);
                max_along = max_along.max(along);
                m.along_m = max_along;
                m.off_m = m.off_m.max((rel - u * along).norm());
                // Back against the command: from the furthest point reached, but not beyond the
                // commanded end point — returning to the target after passing it (the smooth
                // filter's servo-lag lead `L·v` puts the command ahead of the reference when a
                // reachable ramp ends) follows the command.
                m.back_m = m.back_m.max(max_along.min(dpv.norm()) - along);
            }
            if drv.norm() > 1e-9 {
                let rv = (x.rotation * p0.rotation.inverse()).scaled_axis();
                m.rot_along_rad = m.rot_along_rad.max(rv.dot(&ur));
            }
        }
        if let Some(b) = chain.branch(&out.q_cmd) {
            m.branch_changed |= b0.differs(&b);
        }
        if k + tail == n {
            p_tail_start = x.translation.vector;
        }
        if k + 1 == n {
            m.end_speed_m_s = (x.translation.vector - p_tail_start).norm()
                / (tail as f64 * cycle_ns as f64 * 1e-9);
            m.end_limit = out.limit;
            m.end_state = Some(out.state);
        }
    }
    m.faults += pl.counters().faults + sim.stats().alarms;
    m.edge_limited = pl.counters().edge_limited;
    m
}

fn home_z() -> f64 {
    Chain::rv5as().unwrap().fk_tool(&HOME).translation.z
}

/// The deterministic edge ramps. Returns `(name, result, commanded_m)`.
fn edge_ramps() -> Vec<(&'static str, Ramp, f64)> {
    let floor_m = PipelineConfig::default()
        .safety
        .workspace
        .map(|b| b.min_m[2])
        .unwrap();
    let down = home_z() - floor_m + 0.2;
    vec![
        (
            "up +z 0.9 m",
            ramp(&HOME, [0.0, 0.0, 0.9], [0.0; 3], 6.0, 1.5),
            0.9,
        ),
        (
            "sideways +y 0.9 m",
            ramp(&HOME, [0.0, 0.9, 0.0], [0.0; 3], 6.0, 1.5),
            0.9,
        ),
        (
            "back -x 0.9 m",
            ramp(&HOME, [-0.9, 0.0, 0.0], [0.0; 3], 6.0, 1.5),
            0.9,
        ),
        (
            "forward +x 0.9 m",
            ramp(&HOME, [0.9, 0.0, 0.0], [0.0; 3], 6.0, 1.5),
            0.9,
        ),
        (
            "down to the floor",
            ramp(&HOME, [0.0, 0.0, -down], [0.0; 3], 6.0, 1.5),
            down,
        ),
        (
            "diagonal into the floor",
            ramp(&HOME, [0.1, 0.1, -down], [0.0; 3], 6.0, 1.5),
            (0.02 + down * down).sqrt(),
        ),
        (
            "pitch +1.5 rad",
            ramp(&HOME, [0.0; 3], [0.0, 1.5, 0.0], 6.0, 1.5),
            0.0,
        ),
        (
            "pitch -1.5 rad",
            ramp(&HOME, [0.0; 3], [0.0, -1.5, 0.0], 6.0, 1.5),
            0.0,
        ),
    ]
}

#[test]
fn pushing_past_the_edge_slows_and_stops_on_the_line() {
    let mut failures = Vec::new();
    for (name, r, commanded_m) in edge_ramps() {
        println!(
            "{name:<20} along {:>6.1} mm  off {:>5.2} mm  back {:>5.2} mm  translation {:>6.1} mm  \
             rot {:>5.3} rad  faults {}  branch {}  end {:.4} m/s {:?} {:?}  edge_limited {}",
            r.along_m * 1e3,
            r.off_m * 1e3,
            r.back_m * 1e3,
            r.translation_m * 1e3,
            r.rot_along_rad,
            r.faults,
            r.branch_changed,
            r.end_speed_m_s,
            r.end_limit,
            r.end_state,
            r.edge_limited,
        );
        let mut fail = |what: String| failures.push(format!("{name}: {what}"));
        if r.faults != 0 {
            fail(format!("{} faults", r.faults));
        }
        if r.branch_changed {
            fail("IK branch changed".into());
        }
        if r.end_state != Some(SiteState::Engaged) {
            fail(format!("ended {:?}", r.end_state));
        }
        if commanded_m > 0.0 {
            if r.off_m > 0.010 {
                fail(format!("{:.1} mm off the commanded line", r.off_m * 1e3));
            }
            if r.back_m > 0.005 {
                fail(format!("{:.1} mm back against the command", r.back_m * 1e3));
            }
            // It went somewhere along the command, and stopped short of the unreachable target.
            if r.along_m < 0.02 || r.along_m > commanded_m - 0.01 {
                fail(format!("{:.1} mm along", r.along_m * 1e3));
            }
        } else {
            if r.translation_m > 0.010 {
                fail(format!(
                    "a pure rotation translated the tool {:.1} mm",
                    r.translation_m * 1e3
                ));
            }
            if r.rot_along_rad < 0.05 || r.rot_along_rad > 1.45 {
                fail(format!("{:.3} rad of rotation", r.rot_along_rad));
            }
        }
        // Stopped at the edge, and says why.
        if r.end_speed_m_s > 0.002 {
            fail(format!("still moving at {:.4} m/s", r.end_speed_m_s));
        }
        if r.end_limit.is_none() || r.edge_limited == 0 {
            fail("no edge limit reported".into());
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

#[test]
fn the_reason_is_reported() {
    // Past the reach the elbow stretches while the wrist holds the orientation near its J5
    // limit: either edge may be the one that holds the arm in the last cycle.
    let reach = [EdgeLimit::Reach, EdgeLimit::JointLimit];
    let want: [(&str, &[EdgeLimit]); 6] = [
        ("sideways +y 0.9 m", &reach),
        ("forward +x 0.9 m", &reach),
        ("down to the floor", &[EdgeLimit::Workspace]),
        ("diagonal into the floor", &[EdgeLimit::Workspace]),
        ("pitch +1.5 rad", &[EdgeLimit::JointLimit]),
        ("pitch -1.5 rad", &[EdgeLimit::Singularity]),
    ];
    for (name, r, _) in edge_ramps() {
        if let Some((_, w)) = want.iter().find(|(n, _)| *n == name) {
            assert!(
                r.end_limit.is_some_and(|l| w.contains(&l)),
                "{name}: {:?}",
                r.end_limit
            );
        }
    }
}

/// Pushed past the reach and held there, then brought back: the filter was re-synced to what
/// was sent while the guard held it, so it has not wound up — the arm starts back when the
/// target does, at a normal speed (no jump), and ends where it started.
#[test]
fn coming_back_from_the_edge_does_not_jump() {
    let ramp_s = 6.0;
    let profile = |t: f64| {
        if t < ramp_s {
            t / ramp_s
        } else if t < ramp_s + 2.0 {
            1.0
        } else {
            (1.0 - (t - ramp_s - 2.0) / ramp_s).max(0.0)
        }
    };
    let r = run(
        &HOME,
        [0.9, 0.0, 0.0],
        [0.0; 3],
        &profile,
        2.0 * ramp_s + 4.0,
        ramp_s + 2.0,
    );
    println!("{r:?}");
    assert_eq!(r.faults, 0);
    assert!(!r.branch_changed);
    assert!(r.off_m <= 0.010 && r.back_m <= 0.005, "{r:?}");
    // `smooth` caps the tool at 0.25 m/s: ≤ 0.875 mm per 3.5 ms cycle (+ the lead's share).
    assert!(
        r.max_step_m <= 0.0011,
        "{:.3} mm in one cycle",
        r.max_step_m * 1e3
    );
    assert!(
        r.end_from_start_m <= 0.002,
        "{:.1} mm from the start",
        r.end_from_start_m * 1e3
    );
    assert_eq!(r.end_state, Some(SiteState::Engaged));
}

#[test]
fn the_floor_is_the_workspace_limit() {
    let (_, r, _) = edge_ramps()
        .into_iter()
        .find(|(n, _, _)| *n == "down to the floor")
        .unwrap();
    let floor_m = PipelineConfig::default()
        .safety
        .workspace
        .map(|b| b.min_m[2])
        .unwrap();
    // Along the command = down: the arm reached the floor (within the braking distance), no
    // further, unless a joint limit came first.
    let reached = home_z() - r.along_m;
    assert!(reached >= floor_m - 0.002, "went {reached:.4} m below");
    if r.end_limit == Some(EdgeLimit::Workspace) {
        assert!(reached <= floor_m + 0.005, "stopped at {reached:.4} m");
    }
}

// ---------------------------------------------------------------- property: random ramps

/// Well-conditioned, reachable start configurations.
fn start_pose() -> impl Strategy<Value = Joints> {
    (
        -1.5f64..1.5,
        -0.6f64..0.9,
        0.5f64..2.0,
        -1.5f64..1.5,
        0.5f64..1.8,
        -1.5f64..1.5,
    )
        .prop_map(|(a, b, c, d, e, f)| [a, b, c, d, e, f])
        .prop_filter("well conditioned", |q| {
            let ch = Chain::rv5as().unwrap();
            let w = manipulability(&ch.jacobian(q));
            let z = ch.fk_tool(q).translation.z;
            w > 1.5 * W_SLOW && z > 0.05
        })
}

fn unit_vector() -> impl Strategy<Value = Vector3<f64>> {
    (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0)
        .prop_map(|(x, y, z)| Vector3::new(x, y, z))
        .prop_filter("non-zero", |v| v.norm() > 0.2)
        .prop_map(|v| v / v.norm())
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 400,
        max_shrink_iters: 64,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x00ED_6E12),
        failure_persistence: Some(Box::new(
            proptest::test_runner::FileFailurePersistence::WithSource("proptest-regressions"),
        )),
        ..ProptestConfig::default()
    })]

    /// Hundreds of slow ramps from random reachable poses toward random targets (reachable and
    /// not) with random rotations: never more than 10 mm off the commanded line, never more
    /// than 5 mm back against it, never a fault, never a branch change.
    #[test]
    fn random_ramps_never_wander(
        start in start_pose(),
        dir in unit_vector(),
        length_m in 0.05f64..0.9,
        axis in unit_vector(),
        angle_rad in 0.0f64..1.2,
    ) {
        let dp: [f64; 3] = (dir * length_m).into();
        let dr: [f64; 3] = (axis * angle_rad).into();
        let r = ramp(&start, dp, dr, 3.0, 0.5);
        prop_assert_eq!(r.faults, 0, "{:?}", r);
        prop_assert!(!r.branch_changed, "{:?}", r);
        prop_assert!(r.off_m <= 0.010, "{:.2} mm off: {:?}", r.off_m * 1e3, r);
        prop_assert!(r.back_m <= 0.005, "{:.2} mm back: {:?}", r.back_m * 1e3, r);
    }
}

// ---------------------------------------------------------------- eval tasks

/// Tracking RMS (target vs measured, mm) of each eval task, `smooth`, seed 0, with the guard on:
/// the eval runs the live control cycle and the driver's step shaper against the strict
/// simulator, where the guard cannot be switched off on its own (on a simpler loop that could,
/// every task came within 5 % + 0.5 mm of its guard-off figure). A regression bound, so normal
/// driving cannot get worse unnoticed.
const RMS_BEFORE_MM: [(&str, f64); 8] = [
    ("bandu", 39.30),
    ("block-stacking", 21.49),
    ("block-destacking", 17.45),
    ("block-stacking-irregular", 18.49),
    ("flipping", 7.69),
    ("handover", 16.91),
    ("peg-in-hole", 18.98),
    ("peg-unplugging", 15.37),
];

/// The eval's synthetic tasks with `smooth` (safety on), one seed: no fault, nothing wanders
/// (the command never far from the target), and the guard does not hurt normal driving.
#[test]
fn eval_tasks_do_not_fault_or_wander() {
    let base = PipelineConfig::default();
    let mut failures = Vec::new();
    for &task in teleop_operator::tasks::TaskName::ALL.iter() {
        let spec = RunSpec {
            task,
            seed: 0,
            variant: Variant::new(FilterKind::Smooth, true),
            max_s: None,
            latency_ns: LATENCY_NS,
            contact: Default::default(),
            // The motion's faults, in the empty world (no fixtures): contact faults are judged
            // by the contact tests and reported in docs/CONTACT.md.
            fixtures: false,
        };
        let (m, series) = run_one(&spec, &base).unwrap();
        // Wander = the commanded tool far from the operator's target while engaged (the
        // filter's lag through fast task moves is ≤ 160 mm before the guard; wandering was
        // hundreds of mm).
        let mut worst_m = 0.0f64;
        let mut ci = 0;
        for t in &series.target {
            while ci < series.commanded.len() && series.commanded[ci].t_s < t.t_s - 1e-9 {
                ci += 1;
            }
            if let Some(c) = series.commanded.get(ci)
                && (c.t_s - t.t_s).abs() < 1e-9
            {
                let d = Vector3::from(c.p_m) - Vector3::from(t.p_m);
                worst_m = worst_m.max(d.norm());
            }
        }
        let rms = m.rms_mm.unwrap_or(f64::NAN);
        println!(
            "{:<26} rms {rms:>6.2} mm  worst |cmd - target| {:>6.1} mm  faults {}",
            task.as_str(),
            worst_m * 1e3,
            m.faults
        );
        let name = task.as_str();
        if m.faults != 0 {
            failures.push(format!("{name}: {} faults {:?}", m.faults, m.fault_codes));
        }
        if worst_m > 0.2 {
            failures.push(format!(
                "{name}: commanded {:.1} mm from the target",
                worst_m * 1e3
            ));
        }
        match RMS_BEFORE_MM.iter().find(|(n, _)| *n == name) {
            Some((_, before)) if rms <= before * 1.05 + 0.5 => {}
            Some((_, before)) => failures.push(format!("{name}: rms {rms:.2} mm, before {before}")),
            None => failures.push(format!("{name}: no baseline")),
        }
    }
    // The `none` filter (safety off in eval, so no guard either) without the driver's step
    // shaper still faults: the simulator's fault model bites, and the guard did not change it.
    // (With the shaper, which ships and which the eval runs, it does not.)
    let spec = RunSpec {
        task: teleop_operator::tasks::TaskName::ALL[0],
        seed: 0,
        variant: Variant::new(FilterKind::None, false),
        max_s: None,
        latency_ns: LATENCY_NS,
        contact: Default::default(),
        // The motion's faults, in the empty world (no fixtures): contact faults are judged
        // by the contact tests and reported in docs/CONTACT.md.
        fixtures: false,
    };
    let mut unshaped = eval_driver_config();
    unshaped.clamp_steps = false;
    let (m, _) = run_with(&spec, Profile::Fixed(LATENCY_NS), &base, &unshaped).unwrap();
    println!("none (safety off, no step shaper): faults {}", m.faults);
    if m.faults == 0 {
        failures.push("none without safety no longer faults".into());
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
