//! The latency ledger: where the time from the hand to the arm goes, per
//! command, stage by stage.
//!
//! Stamps, each taken on one machine's clock:
//! - operator clock (in the command): `t_ns`, the VR sample (its header stamp when usable, else
//!   its arrival); `stamps.rx_ns`, the operator received it; `stamps.pub_ns`, it was handed to
//!   Zenoh;
//! - site monotonic clock: the site received it ([`super::control::Inbound::rx_mono_ns`]); the
//!   control cycle accepted it (the step that offered it); the first MOVE the driver sent after
//!   that step ([`super::cycle::ControllerPort::last_send_mono_ns`] moving past it); the MOVE
//!   whose set-point reached the command's target (the filter caught up, see below); the
//!   measured motion: the first encoder reading at or past that set-point along the set-point's
//!   own step (`(q_meas − q_set)·(q_set − q_prev) ≥ 0`), i.e. the servo caught up with it.
//!
//! "Reached the target": the target is the command's `anchor ∘ delta` (the step's
//! `StepOutput::target`); a set-point `s` (its tool pose `FK(q_cmd)`) reached it when the target
//! is no longer ahead along the set-point's own step, `(t ⊖ s)·(s ⊖ s_prev) ≤ 0` in the 6-vector
//! `(Δp, ρ·Δθ)` with `ρ` = [`ROT_LENGTH_M`] (a set-point that stopped has reached wherever the
//! filter settled). Without this `filter` stage the ledger ended at the servo's answer to the
//! first set-point after the command, which carries only the first cycle of the filter's way
//! there, and missed the filter's lag (the largest stage of all with `smooth`; the WAN ledger
//! check measured it: see `eval::ledger_check`).
//!
//! The operator's stamps reach the site clock through the command's judged age (the clock
//! exchange's offset, `CmdAge::Judged`): the sample was at `rx − age`, the publish at
//! `rx − age + (pub − t)`. The stages are
//! `vr_to_operator = rx_op − t`, `operator = pub − rx_op`, `network = rx_site − pub`,
//! `site_queue = accepted − rx_site`, `cycle_to_move = move − accepted`,
//! `filter = move_reached − move`, `servo = motion − move_reached`, in signed ns; they
//! telescope, so their sum is `motion − sample` exactly, and a clock-offset error shows as a
//! negative `network` stage instead of vanishing. A command without operator stamps (an older
//! operator) has the first two stages 0 and `network` from its `t_ns`. Only the newest command
//! accepted in a cycle is ledgered (the others never reach a MOVE of their own); a first
//! set-point that does not move the arm (every joint within 1 µrad of the previous one) has no
//! motion to wait for, and its entry ends at its MOVE without `filter` and `servo` stages.
//!
//! Owns: [`Ledger`] (the control thread's pending stamps, fixed capacity) and [`LedgerWindow`]
//! (the async side's p50/p99 over a time window, for the status).
//! Must never: read a clock or allocate in [`Ledger`] (it runs inside the control cycle), or
//! let a bad stamp panic (all arithmetic saturates or is signed).

use std::collections::VecDeque;

use nalgebra::{Isometry3, Vector6};
use serde::Serialize;
use teleop_protocol::messages::{DeltaCommand, LedgerMs, StageMs};
use teleop_protocol::pose::quat_to_rotvec;

use crate::kinematics::Joints;
use crate::pipeline::intake::CmdAge;

/// Stage names, in order from the hand to the arm.
pub const STAGES: [&str; 7] = [
    "vr_to_operator",
    "operator",
    "network",
    "site_queue",
    "cycle_to_move",
    "filter",
    "servo",
];

/// A set-point closer than this to the previous one on every joint does not move the arm, rad.
pub const MOVE_MIN_RAD: f64 = 1e-6;
/// Length that weighs rotation against translation in "the set-point reached the target", m/rad
/// (a tool 0.1 m long: 1 rad at its tip is 0.1 m).
pub const ROT_LENGTH_M: f64 = 0.1;
/// Entries in flight at most (90 Hz commands × a filter and servo lag of up to ~300 ms is ~27).
const AWAITING_MAX: usize = 48;
/// An entry whose motion has not come this long after its first MOVE is given up (counted), ns.
const MOTION_TIMEOUT_NS: u64 = 1_000_000_000;

/// One command's way from the hand to the arm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LedgerEntry {
    /// The command's `seq`.
    pub seq: u64,
    /// The VR sample's time on the site's wall clock, ns.
    pub sample_ns: i64,
    /// The end of the entry (motion, or the MOVE for a set-point that does not move), site wall
    /// clock, ns.
    pub end_ns: i64,
    /// Each stage of [`STAGES`], ns; `None` for a stage that did not happen (`filter` and
    /// `servo` of a set-point that does not move).
    pub stages_ns: [Option<i64>; 7],
    /// `end − sample`, ns: the sum of the stages.
    pub whole_ns: i64,
}

/// A command accepted by the cycle, waiting for its MOVE.
#[derive(Debug, Clone, Copy)]
struct Accepted {
    seq: u64,
    /// Sample, operator receive, publish, site receive, accepted: site monotonic, ns.
    at_ns: [i64; 5],
    /// The set-point of the step that accepted it and the one before, rad.
    q_set: Joints,
    q_prev: Joints,
    /// The command's target (`None`: the step had none, e.g. not engaged).
    target: Option<Isometry3<f64>>,
    /// The accepting step's set-point already reached the target.
    reached: bool,
}

/// Where an entry past its first MOVE is.
#[derive(Debug, Clone, Copy)]
enum Phase {
    /// The set-points are still on their way to the target.
    Filtering,
    /// The set-point of the step at `step_ns` reached it; waiting for the MOVE carrying it.
    Reached {
        step_ns: i64,
        q_set: Joints,
        q_prev: Joints,
    },
    /// That MOVE went out at `reach_move_ns`; waiting for the encoders to reach its set-point.
    Servo {
        reach_move_ns: i64,
        q_set: Joints,
        q_prev: Joints,
    },
}

/// Past its first MOVE (at `move_ns`).
#[derive(Debug, Clone, Copy)]
struct Moving {
    acc: Accepted,
    move_ns: i64,
    phase: Phase,
}

/// The control thread's side: stamps pending a MOVE or a motion. Fixed capacity, no clock.
#[derive(Debug, Clone)]
pub struct Ledger {
    /// Accepted this cycle (the newest), waiting for the step's set-point.
    this_cycle: Option<Accepted>,
    /// Accepted with its set-point, waiting for the driver to send it.
    awaiting_move: Option<Accepted>,
    awaiting_motion: [Option<Moving>; AWAITING_MAX],
    /// The previous step's set-point tool pose.
    prev_pose: Option<Isometry3<f64>>,
    /// `wall − mono` of the last cycle, ns.
    wall_minus_mono_ns: i64,
    /// Entries given up (no motion within [`MOTION_TIMEOUT_NS`], or no room).
    pub dropped: u64,
}

impl Default for Ledger {
    fn default() -> Self {
        Self {
            this_cycle: None,
            awaiting_move: None,
            awaiting_motion: [None; AWAITING_MAX],
            prev_pose: None,
            wall_minus_mono_ns: 0,
            dropped: 0,
        }
    }
}

fn signed(x: u64) -> i64 {
    i64::try_from(x).unwrap_or(i64::MAX)
}

/// `(Δp, ρ·Δθ)` of `a ⊖ b`.
fn pose_diff(a: &Isometry3<f64>, b: &Isometry3<f64>) -> Vector6<f64> {
    let dp = a.translation.vector - b.translation.vector;
    let dr = quat_to_rotvec(&(a.rotation * b.rotation.inverse())) * ROT_LENGTH_M;
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// The set-point `set` (after `prev`) reached `target`: the target is not ahead along its step.
fn reached(target: &Isometry3<f64>, set: &Isometry3<f64>, prev: Option<&Isometry3<f64>>) -> bool {
    let Some(prev) = prev else {
        return true;
    };
    pose_diff(target, set).dot(&pose_diff(set, prev)) <= 0.0
}

impl Ledger {
    /// A command the cycle accepted at `now_ns` (site monotonic), received at `rx_mono_ns`, with
    /// the age the desk judged. Unsynced commands cannot be placed on the site clock: ignored.
    pub fn accepted(&mut self, cmd: &DeltaCommand, age: CmdAge, rx_mono_ns: u64, now_ns: u64) {
        let CmdAge::Judged { age_ns, .. } = age else {
            return;
        };
        let rx = signed(rx_mono_ns);
        let sample = rx.saturating_sub(age_ns);
        let (op_rx, op_pub) = match cmd.stamps {
            Some(s) => (
                signed(s.rx_ns).saturating_sub(signed(cmd.t_ns)),
                signed(s.pub_ns).saturating_sub(signed(cmd.t_ns)),
            ),
            None => (0, 0),
        };
        self.this_cycle = Some(Accepted {
            seq: cmd.seq,
            at_ns: [
                sample,
                sample.saturating_add(op_rx),
                sample.saturating_add(op_pub),
                rx,
                signed(now_ns),
            ],
            q_set: [0.0; 6],
            q_prev: [0.0; 6],
            target: None,
            reached: true,
        });
    }

    /// The end of a cycle's step at `now_ns` (`t_wall_ns` on the wall clock): the set-point
    /// `q_set` (tool pose `set_pose`) went to the driver (`sent`), after `q_prev`; the step's
    /// target was `target`.
    #[allow(clippy::too_many_arguments)] // one call site, the step's outputs by name
    pub fn stepped(
        &mut self,
        now_ns: u64,
        t_wall_ns: u64,
        sent: bool,
        q_set: &Joints,
        q_prev: &Joints,
        set_pose: &Isometry3<f64>,
        target: Option<&Isometry3<f64>>,
    ) {
        self.wall_minus_mono_ns = signed(t_wall_ns).saturating_sub(signed(now_ns));
        let prev_pose = self.prev_pose.replace(*set_pose);
        let now = signed(now_ns);
        // Entries past their first MOVE: has this set-point reached their target?
        if sent {
            for m in self.awaiting_motion.iter_mut().flatten() {
                if let Phase::Filtering = m.phase
                    && m.acc
                        .target
                        .is_none_or(|t| reached(&t, set_pose, prev_pose.as_ref()))
                {
                    m.phase = Phase::Reached {
                        step_ns: now,
                        q_set: *q_set,
                        q_prev: *q_prev,
                    };
                }
            }
        }
        if let Some(mut a) = self.this_cycle.take()
            && sent
        {
            a.q_set = *q_set;
            a.q_prev = *q_prev;
            a.target = target.copied();
            a.reached = target.is_none_or(|t| reached(t, set_pose, prev_pose.as_ref()));
            self.awaiting_move = Some(a);
        }
    }

    /// The start of a cycle: the driver's last send was at `last_send_ns`, and the newest
    /// encoder reading (if one came) is `q_meas` at `now_ns`. Finished entries go to `out`.
    pub fn observe(
        &mut self,
        now_ns: u64,
        last_send_ns: u64,
        q_meas: Option<&Joints>,
        mut out: impl FnMut(LedgerEntry),
    ) {
        let now = signed(now_ns);
        let sent = (last_send_ns != 0).then(|| signed(last_send_ns));
        if let Some(a) = self.awaiting_move
            && let Some(move_ns) = sent.filter(|&s| s > a.at_ns[4])
        {
            self.awaiting_move = None;
            let moves = (0..6).any(|i| (a.q_set[i] - a.q_prev[i]).abs() > MOVE_MIN_RAD);
            if moves {
                let phase = if a.reached {
                    Phase::Servo {
                        reach_move_ns: move_ns,
                        q_set: a.q_set,
                        q_prev: a.q_prev,
                    }
                } else {
                    Phase::Filtering
                };
                match self.awaiting_motion.iter_mut().find(|s| s.is_none()) {
                    Some(slot) => {
                        *slot = Some(Moving {
                            acc: a,
                            move_ns,
                            phase,
                        })
                    }
                    None => self.dropped += 1,
                }
            } else {
                out(self.entry(&a, move_ns, None));
            }
        }
        for i in 0..AWAITING_MAX {
            let Some(mut m) = self.awaiting_motion[i] else {
                continue;
            };
            if now.saturating_sub(m.move_ns) > signed(MOTION_TIMEOUT_NS) {
                self.awaiting_motion[i] = None;
                self.dropped += 1;
                continue;
            }
            if let Phase::Reached {
                step_ns,
                q_set,
                q_prev,
            } = m.phase
                && let Some(s) = sent.filter(|&s| s > step_ns)
            {
                m.phase = Phase::Servo {
                    reach_move_ns: s,
                    q_set,
                    q_prev,
                };
                self.awaiting_motion[i] = Some(m);
            }
            let Phase::Servo {
                reach_move_ns,
                q_set,
                q_prev,
            } = m.phase
            else {
                continue;
            };
            let Some(q) = q_meas else { continue };
            let past: f64 = (0..6)
                .map(|j| (q[j] - q_set[j]) * (q_set[j] - q_prev[j]))
                .sum();
            if past >= 0.0 {
                self.awaiting_motion[i] = None;
                out(self.entry(&m.acc, m.move_ns, Some((reach_move_ns, now))));
            }
        }
    }

    /// The entry of `a`, first MOVE at `move_ns`, and (for a set-point that moves) the MOVE that
    /// reached the target and the motion.
    fn entry(&self, a: &Accepted, move_ns: i64, moved: Option<(i64, i64)>) -> LedgerEntry {
        let [sample, op_rx, op_pub, rx, acc] = a.at_ns;
        let end = moved.map_or(move_ns, |(_, m)| m);
        let wall = |t: i64| t.saturating_add(self.wall_minus_mono_ns);
        LedgerEntry {
            seq: a.seq,
            sample_ns: wall(sample),
            end_ns: wall(end),
            stages_ns: [
                Some(op_rx - sample),
                Some(op_pub - op_rx),
                Some(rx - op_pub),
                Some(acc - rx),
                Some(move_ns - acc),
                moved.map(|(r, _)| r - move_ns),
                moved.map(|(r, m)| m - r),
            ],
            whole_ns: end.saturating_sub(sample),
        }
    }
}

/// The median and 99th percentile of `v` (nearest rank); `None` when empty.
pub fn p50_p99(mut v: Vec<f64>) -> Option<(f64, f64)> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    Some((at(0.5), at(0.99)))
}

/// The async side's window of finished entries: p50/p99 per stage over the last `window_ns`.
#[derive(Debug, Clone)]
pub struct LedgerWindow {
    window_ns: u64,
    entries: VecDeque<(u64, LedgerEntry)>,
}

/// Entries kept at most (a 5 s window at 90 Hz is 450).
const WINDOW_MAX: usize = 2048;

impl LedgerWindow {
    /// A window of `window_ns`.
    pub fn new(window_ns: u64) -> Self {
        Self {
            window_ns,
            entries: VecDeque::new(),
        }
    }

    /// Adds an entry finished at site monotonic `now_ns`.
    pub fn push(&mut self, now_ns: u64, e: LedgerEntry) {
        if self.entries.len() == WINDOW_MAX {
            self.entries.pop_front();
        }
        self.entries.push_back((now_ns, e));
    }

    /// p50/p99 per stage and of the whole over the window ending at `now_ns`; `None` when empty.
    pub fn summary(&mut self, now_ns: u64) -> Option<LedgerMs> {
        while let Some((t, _)) = self.entries.front() {
            if now_ns.saturating_sub(*t) > self.window_ns {
                self.entries.pop_front();
            } else {
                break;
            }
        }
        if self.entries.is_empty() {
            return None;
        }
        let pct = p50_p99;
        let ms = |ns: i64| ns as f64 * 1e-6;
        let stages = (0..STAGES.len())
            .filter_map(|i| {
                let v: Vec<f64> = self
                    .entries
                    .iter()
                    .filter_map(|(_, e)| e.stages_ns[i].map(ms))
                    .collect();
                pct(v).map(|(p50, p99)| StageMs {
                    stage: STAGES[i].to_owned(),
                    p50,
                    p99,
                })
            })
            .collect();
        let (p50, p99) = pct(self.entries.iter().map(|(_, e)| ms(e.whole_ns)).collect())?;
        Some(LedgerMs {
            n: self.entries.len() as u64,
            stages,
            whole_p50: p50,
            whole_p99: p99,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_protocol::messages::{CmdStamps, Delta};

    const MS: u64 = 1_000_000;

    fn cmd(seq: u64, t_ns: u64, stamps: Option<CmdStamps>) -> DeltaCommand {
        DeltaCommand {
            op: "alice".into(),
            seq,
            t_ns,
            epoch: 1,
            engaged: true,
            delta: Delta::default(),
            gripper: None,
            stamps,
        }
    }

    #[test]
    fn stages_telescope_to_the_whole_and_wait_for_the_move_and_the_motion() {
        let mut l = Ledger::default();
        let op = 5_000 * MS; // operator wall clock, any origin
        let c = cmd(
            7,
            op,
            Some(CmdStamps {
                rx_ns: op + 2 * MS,
                pub_ns: op + 3 * MS,
            }),
        );
        // Received at site mono 100 ms, judged 4 ms old: sampled at 96, published at 99.
        let age = CmdAge::Judged {
            age_ns: 4_000_000,
            link_ns: 1_000_000,
        };
        l.accepted(&c, age, 100 * MS, 101 * MS);
        let q0 = [0.0; 6];
        let mut q1 = q0;
        q1[0] = 1e-3;
        // The first set-point is the target: the filter stage is empty.
        let at = Isometry3::translation(0.3, 0.0, 0.4);
        l.stepped(101 * MS, 1_000_101 * MS, true, &q1, &q0, &at, Some(&at));
        let mut got = Vec::new();
        // No send yet after the step: nothing.
        l.observe(102 * MS, 100 * MS, Some(&q0), |e| got.push(e));
        assert!(got.is_empty());
        // Sent at 103; the arm has not reached the set-point at 104 …
        l.observe(
            104 * MS,
            103 * MS,
            Some(&[0.5e-3, 0., 0., 0., 0., 0.]),
            |e| got.push(e),
        );
        assert!(got.is_empty());
        // … and has at 160.
        l.observe(
            160 * MS,
            103 * MS,
            Some(&[1.2e-3, 0., 0., 0., 0., 0.]),
            |e| got.push(e),
        );
        assert_eq!(got.len(), 1);
        let e = got[0];
        let ms = |x: i64| Some(x * MS as i64);
        assert_eq!(
            e.stages_ns,
            [ms(2), ms(1), ms(1), ms(1), ms(2), ms(0), ms(57)]
        );
        assert_eq!(e.whole_ns, 64 * MS as i64);
        assert_eq!(e.stages_ns.iter().flatten().sum::<i64>(), e.whole_ns);
        assert_eq!(
            e.sample_ns,
            (1_000_096 * MS) as i64,
            "on the site wall clock"
        );
        assert_eq!(e.end_ns - e.sample_ns, e.whole_ns);
    }

    /// A target 10 mm ahead: the set-points walk 1 mm per cycle towards it; the filter stage
    /// ends at the MOVE of the set-point that reaches it (not the first one), the servo stage at
    /// the encoders reaching that set-point.
    #[test]
    fn the_filter_stage_lasts_until_a_set_point_reaches_the_target() {
        let mut l = Ledger::default();
        let judged = CmdAge::Judged {
            age_ns: 0,
            link_ns: 0,
        };
        let pose = |x_mm: f64| Isometry3::translation(0.3 + x_mm * 1e-3, 0.0, 0.4);
        let q_of = |k: u64| -> Joints {
            let mut q = [0.0; 6];
            q[0] = k.min(10) as f64 * 1e-3;
            q
        };
        let target = pose(10.0);
        let mut got = Vec::new();
        // Cycle k at 100 + 10·k ms: observe (the last send was 1 ms after the previous step),
        // accept at k = 1, step to set-point min(k, 10) mm / mrad; the encoders trail by 2.5.
        for k in 0..=20u64 {
            let now = (100 + k * 10) * MS;
            let q = [(k as f64 - 2.5) * 1e-3, 0., 0., 0., 0., 0.];
            l.observe(now, now - 9 * MS, Some(&q), |e| got.push(e));
            if k == 1 {
                l.accepted(&cmd(1, 10, None), judged, now, now);
            }
            let prev = q_of(k.saturating_sub(1));
            l.stepped(
                now,
                now,
                true,
                &q_of(k),
                &prev,
                &pose(k.min(10) as f64),
                Some(&target),
            );
        }
        assert_eq!(got.len(), 1, "{got:?}");
        let e = got[0];
        let ms = |x: i64| Some(x * MS as i64);
        // Accepted at 110, first MOVE at 111; the set-point of the step at 200 reached the
        // target, its MOVE went at 201; the encoders passed 10 mrad at 230 (10.5 mrad).
        assert_eq!(e.stages_ns[4..], [ms(1), ms(90), ms(29)]);
        assert_eq!(e.whole_ns, 120 * MS as i64);
        assert_eq!(e.stages_ns.iter().flatten().sum::<i64>(), e.whole_ns);
        assert_eq!(l.dropped, 0);
    }

    #[test]
    fn a_still_set_point_ends_at_its_move_and_unsynced_or_unsent_commands_are_skipped() {
        let mut l = Ledger::default();
        let q = [0.1; 6];
        let judged = CmdAge::Judged {
            age_ns: 0,
            link_ns: 0,
        };
        l.accepted(&cmd(1, 10, None), CmdAge::Unsynced, 5 * MS, 6 * MS);
        let at = Isometry3::identity();
        l.stepped(6 * MS, 6 * MS, true, &q, &q, &at, Some(&at));
        l.accepted(&cmd(2, 10, None), judged, 10 * MS, 11 * MS);
        l.stepped(11 * MS, 11 * MS, false, &q, &q, &at, Some(&at));
        let mut got = Vec::new();
        l.observe(20 * MS, 19 * MS, Some(&q), |e| got.push(e));
        assert!(got.is_empty(), "unsynced and unsent commands have no entry");
        l.accepted(&cmd(3, 10, None), judged, 30 * MS, 31 * MS);
        l.stepped(31 * MS, 31 * MS, true, &q, &q, &at, Some(&at));
        l.observe(35 * MS, 33 * MS, Some(&q), |e| got.push(e));
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].stages_ns[5..], [None, None]);
        assert_eq!(got[0].whole_ns, 3 * MS as i64);
    }

    #[test]
    fn the_window_gives_percentiles_per_stage() {
        let mut w = LedgerWindow::new(1_000 * MS);
        assert!(w.summary(0).is_none());
        for k in 0..100i64 {
            let s = k * MS as i64;
            w.push(
                k as u64 * MS,
                LedgerEntry {
                    seq: k as u64,
                    sample_ns: 0,
                    end_ns: s,
                    stages_ns: [Some(0), Some(0), Some(s), Some(0), Some(0), None, None],
                    whole_ns: s,
                },
            );
        }
        let m = w.summary(100 * MS).unwrap();
        assert_eq!(m.n, 100);
        assert_eq!(m.stages.len(), 5, "servo never happened");
        let net = m.stages.iter().find(|s| s.stage == "network").unwrap();
        assert!((net.p50 - 50.0).abs() <= 1.0 && (net.p99 - 98.0).abs() <= 1.0);
        // 1.5 s later everything has left the window.
        assert!(w.summary(1_600 * MS).is_none());
    }
}
