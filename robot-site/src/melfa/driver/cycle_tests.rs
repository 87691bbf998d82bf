//! The driver's pure core ([`Streamer`]) against the strict simulator core ([`SimCore`]) on an
//! injected clock: a deterministic event loop with the controller's own cycle (its period need
//! not be the driver's configured one) and a fixed one-way delay per direction. No sockets, no
//! threads, no wall clock: every count asserted here is exact.

use super::config::{DriverConfig, Pacing};
use super::cycle::{JointCommand, PeriodEstimator, ReplyOutcome, Streamer};
use super::handle::cycle_mismatch;
use crate::melfa::packet::{self, Command, PACKET_LEN};
use crate::melfa::sim::{SimConfig, SimCore, SimStats};
use crate::melfa::stats::{CounterSnapshot, DriverCounters};
use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

/// PC → controller one-way delay (our choice: a switched LAN's order of magnitude).
const UP_NS: u64 = 150_000;
/// Controller → PC one-way delay (our choice, deliberately not equal to `UP_NS`).
const DOWN_NS: u64 = 230_000;

/// One controller period under test.
#[derive(Debug, Clone, Copy)]
struct Controller {
    /// The controller's real period (ns, fractional: 32/9 ms is not a whole number of ns).
    period_ns: f64,
}

impl Controller {
    fn cr800_nominal() -> Self {
        Controller {
            period_ns: 3_500_000.0,
        }
    }
    /// 32/9 ms, the value docs/reference/melfa.md §1.2 says may be the real CR800 one.
    fn cr800_32_9() -> Self {
        Controller {
            period_ns: 32.0e6 / 9.0,
        }
    }
    fn drifted(ppm: f64) -> Self {
        Controller {
            period_ns: 3_500_000.0 * (1.0 + ppm * 1e-6),
        }
    }
}

struct Harness {
    sim: SimCore,
    drv: Streamer,
    counters: Arc<DriverCounters>,
    ctl: Controller,
    /// Index of the next controller cycle.
    k: u64,
    t0_ns: u64,
    to_ctl: VecDeque<(u64, [u8; PACKET_LEN])>,
    to_pc: VecDeque<(u64, [u8; PACKET_LEN])>,
    handshaken: bool,
    /// Replies the controller produces from this time on are lost (one-way link loss).
    drop_replies_from_ns: u64,
    link_lost_at_ns: Option<u64>,
    /// The reply of this controller cycle is delayed by this much (ns; `u64::MAX`: lost).
    delay_reply: Option<(u64, u64)>,
    /// J1 of every MOVE sent, with its send time.
    moves: Vec<(u64, f64)>,
    /// The stream stops (no more sends) once this is set and the command is at rest.
    stopping: bool,
    seq: u64,
    /// Sends (by index) for which the producer publishes no new set-point (a starved control
    /// thread); its trajectory moves on meanwhile.
    gap: std::ops::Range<usize>,
    /// The producer's trajectory: J1 ramping at 5 rad/s² to 1 rad/s (instead of the sine).
    ramp: bool,
}

impl Harness {
    fn new(ctl: Controller, pacing: Pacing) -> Self {
        Self::with(ctl, |c| c.pacing = pacing)
    }

    fn with(ctl: Controller, edit: impl FnOnce(&mut DriverConfig)) -> Self {
        let sim_cfg = SimConfig {
            cycle: Duration::from_nanos(ctl.period_ns.round() as u64),
            ..SimConfig::default()
        };
        let sim = SimCore::new(sim_cfg).unwrap();
        let mut cfg = DriverConfig::new(SocketAddr::from(([127, 0, 0, 1], 10_000)));
        edit(&mut cfg);
        let counters = Arc::new(DriverCounters::default());
        let mut drv = Streamer::new(&cfg, counters.clone());
        let t0_ns = 1_000_000;
        let null = *drv.null_packet();
        let mut to_ctl = VecDeque::new();
        to_ctl.push_back((t0_ns / 2 + UP_NS, null));
        Harness {
            sim,
            drv,
            counters,
            ctl,
            k: 0,
            t0_ns,
            to_ctl,
            to_pc: VecDeque::new(),
            handshaken: false,
            drop_replies_from_ns: u64::MAX,
            link_lost_at_ns: None,
            delay_reply: None,
            moves: Vec::new(),
            stopping: false,
            seq: 0,
            gap: 0..0,
            ramp: false,
        }
    }

    fn cycle_time_ns(&self, k: u64) -> u64 {
        self.t0_ns + (k as f64 * self.ctl.period_ns).round() as u64
    }

    /// A moving set-point for time `t_ns`: J1 and J2 on a 0.2 rad sine of period 3 s
    /// (0.42 rad/s, 0.88 rad/s²: well inside the RV-5AS limits of docs/reference/melfa.md §5.1).
    fn command(&mut self, t_ns: u64, q0: [f64; 6]) -> JointCommand {
        let t = t_ns as f64 * 1e-9;
        let s = if self.ramp {
            // 5 rad/s² up to 1 rad/s from t = 0.1 s: within the pipeline's limits.
            let t = (t - 0.1).max(0.0);
            if t < 0.2 {
                2.5 * t * t
            } else {
                0.1 + (t - 0.2)
            }
        } else {
            0.2 * (2.0 * std::f64::consts::PI * t / 3.0).sin()
        };
        let mut q = q0;
        q[0] += s;
        q[1] += 0.5 * s;
        self.seq += 1;
        JointCommand {
            q_rad: q,
            hand_out: Some(0),
            seq: self.seq,
        }
    }

    fn maybe_send(&mut self, t_ns: u64, q0: [f64; 6]) {
        if !self.drv.send_due() {
            return;
        }
        if self.stopping && self.drv.at_rest() {
            return;
        }
        let starved = self.gap.contains(&self.moves.len());
        let cmd = (!self.stopping && !starved).then(|| self.command(t_ns, q0));
        let bytes = *self.drv.next_move(cmd, t_ns);
        self.drv.sent(true, t_ns);
        let p = packet::decode(&bytes).unwrap();
        assert_eq!(p.command, Command::Move);
        self.moves.push((t_ns, p.dat.joint6_rad()[0]));
        self.to_ctl.push_back((t_ns + UP_NS, bytes));
    }

    /// Run the event loop until `t_end_ns`.
    fn run_until(&mut self, t_end_ns: u64) {
        let q0 = SimConfig::default().initial_q_rad;
        loop {
            let t_cycle = self.cycle_time_ns(self.k);
            let t_arrive = self.to_ctl.front().map_or(u64::MAX, |e| e.0);
            let t_reply = self.to_pc.front().map_or(u64::MAX, |e| e.0);
            let t_deadline = if self.handshaken && !(self.stopping && self.drv.at_rest()) {
                self.drv.deadline_ns()
            } else {
                u64::MAX
            };
            let t = t_cycle.min(t_arrive).min(t_reply).min(t_deadline);
            if t > t_end_ns {
                return;
            }
            // At equal times: a datagram arriving at a cycle boundary is in time for it.
            if t_arrive == t {
                let (_, bytes) = self.to_ctl.pop_front().unwrap();
                self.sim.receive(&bytes, t);
            } else if t_cycle == t {
                if let Some(reply) = self.sim.cycle(t)
                    && t < self.drop_replies_from_ns
                {
                    match self.delay_reply {
                        Some((k, u64::MAX)) if k == self.k => {}
                        Some((k, extra_ns)) if k == self.k => {
                            self.to_pc.push_back((t + DOWN_NS + extra_ns, reply))
                        }
                        _ => self.to_pc.push_back((t + DOWN_NS, reply)),
                    }
                }
                self.k += 1;
            } else if t_reply == t {
                let (_, bytes) = self.to_pc.pop_front().unwrap();
                if self.handshaken {
                    assert!(matches!(
                        self.drv.on_reply(&bytes, t),
                        ReplyOutcome::Feedback(_)
                    ));
                } else {
                    assert!(self.drv.on_handshake_reply(&bytes, t).is_some());
                    self.handshaken = true;
                }
                self.maybe_send(t, q0);
            } else {
                let d = self.drv.on_deadline(t);
                if d.link_lost && self.link_lost_at_ns.is_none() {
                    self.link_lost_at_ns = Some(t);
                    self.drv.begin_coast();
                    self.stopping = true;
                }
                self.maybe_send(t, q0);
            }
        }
    }

    fn stats(&self) -> SimStats {
        self.sim.stats()
    }

    fn counters(&self) -> CounterSnapshot {
        self.counters.snapshot()
    }
}

/// 60 s of a moving command, reply-paced: returns the simulator's and the driver's counts.
fn stream_60_s(ctl: Controller, pacing: Pacing) -> (SimStats, CounterSnapshot, u64) {
    let mut h = Harness::new(ctl, pacing);
    h.run_until(60_000_000_000);
    assert_eq!(h.sim.alarm(), None, "{:?} {:?}", h.stats(), h.counters());
    (h.stats(), h.counters(), h.drv.cycle_measured_ns())
}

fn assert_one_move_per_cycle(ctl: Controller) {
    let (s, c, measured_ns) = stream_60_s(ctl, Pacing::Reply);
    assert!(s.cycles > 16_000, "{s:?}");
    assert_eq!((s.held, s.overwritten), (0, 0), "{s:?} {c:?}");
    assert_eq!((c.missed, c.late), (0, 0), "{c:?}");
    // Every cycle after the handshake carried a MOVE.
    assert!(s.moves + 2 >= s.cycles, "{s:?}");
    // The period estimate is the controller's, not the configured 3.5 ms.
    let err = (measured_ns as f64 - ctl.period_ns).abs();
    assert!(
        err < 1e-4 * ctl.period_ns,
        "measured {measured_ns} ns, controller {} ns",
        ctl.period_ns
    );
}

#[test]
fn reply_pacing_puts_one_move_in_every_cycle_at_3_5_ms() {
    assert_one_move_per_cycle(Controller::cr800_nominal());
}

#[test]
fn reply_pacing_puts_one_move_in_every_cycle_at_32_9_ms() {
    assert_one_move_per_cycle(Controller::cr800_32_9());
}

#[test]
fn reply_pacing_puts_one_move_in_every_cycle_with_half_a_percent_drift() {
    assert_one_move_per_cycle(Controller::drifted(5_000.0));
    assert_one_move_per_cycle(Controller::drifted(-5_000.0));
}

#[test]
fn the_timer_baseline_holds_and_overwrites_against_another_period() {
    // The timer mode against a controller whose period is not the configured one: the harness
    // sees what a mismatched period does (held and overwritten cycles), so the tests above can
    // fail.
    let mut h = Harness::new(Controller::cr800_32_9(), Pacing::Timer);
    h.sim.set_acc_limit_rad_s2(None);
    h.run_until(20_000_000_000);
    // A slower controller: more MOVEs than cycles.
    let s = h.stats();
    assert!(s.overwritten > 50, "{s:?}");
    // A faster one: cycles without a MOVE.
    let mut h = Harness::new(Controller::drifted(5_000.0), Pacing::Timer);
    h.sim.set_acc_limit_rad_s2(None);
    h.run_until(20_000_000_000);
    let s = h.stats();
    assert!(s.overwritten > 10, "{s:?}");
    let mut h = Harness::new(Controller::drifted(-5_000.0), Pacing::Timer);
    h.sim.set_acc_limit_rad_s2(None);
    h.run_until(20_000_000_000);
    let s = h.stats();
    assert!(s.held > 10, "{s:?}");
}

#[test]
fn lost_replies_fall_back_mid_window_coast_to_rest_and_declare_the_link_lost() {
    // One-way loss: the controller still receives every MOVE, its replies vanish from t = 10 s.
    // The fallback chain must keep one MOVE per controller cycle, the coast must decay to rest
    // at the acceleration bound, and the link is declared lost after `link_lost_after` misses.
    let ctl = Controller::cr800_32_9();
    let mut h = Harness::new(ctl, Pacing::Reply);
    h.drop_replies_from_ns = 10_000_000_000;
    h.run_until(10_000_000_000);
    let before = h.stats();
    assert_eq!((before.held, before.overwritten), (0, 0), "{before:?}");
    h.run_until(11_000_000_000);
    let lost_at = h.link_lost_at_ns.expect("link declared lost");
    let c = h.counters();
    assert_eq!(c.missed, 20, "{c:?}");
    // Streaming ended at rest; the controller saw no double and no gap while it lasted.
    assert!(h.drv.at_rest());
    let last_move_ns = h.moves.last().unwrap().0;
    // MOVEs went on (the fallback chain) until the link was declared lost.
    assert!(last_move_ns + 2 * ctl.period_ns as u64 >= lost_at);
    let s = h.stats();
    assert_eq!(s.overwritten, 0, "{s:?}");
    // Held cycles only after the last MOVE (the controller then holds the rest position).
    let cycles_after_last_move =
        ((h.cycle_time_ns(h.k) - last_move_ns) as f64 / ctl.period_ns).floor() as u64;
    assert!(s.held <= cycles_after_last_move + 1, "{s:?}");
    assert_eq!(h.sim.alarm(), None);
    // The coast: from the first unanswered MOVE on, J1's step never grows once coasting and
    // never shrinks faster than the bound.
    let a_dstep = 12.0 * 0.0035 * 0.0035;
    let silent: Vec<f64> = h
        .moves
        .iter()
        .filter(|(t, _)| *t >= 10_000_000_000)
        .map(|m| m.1)
        .collect();
    let steps: Vec<f64> = silent.windows(2).map(|w| w[1] - w[0]).collect();
    for w in steps[2..].windows(2) {
        assert!(w[1].abs() <= w[0].abs() + 1e-6, "{steps:?}");
        assert!((w[0] - w[1]).abs() <= a_dstep + 1e-6, "{steps:?}");
    }
    assert!(steps.last().unwrap().abs() < 1e-6, "{steps:?}");
}

#[test]
fn the_period_estimator_ignores_gaps_and_bursts() {
    let mut e = PeriodEstimator::new(3_500_000);
    let mut t = 0u64;
    let mut last = None;
    for i in 0..(64 * 3 + 10) {
        // 3.556 ms with ±20 µs jitter, a missed reply (a double gap) every 17th, a burst
        // (a reply 50 µs after the previous) every 23rd.
        let jitter = [0i64, 20_000, -20_000, 10_000][i % 4];
        let dt = if i % 17 == 16 {
            2 * 3_555_556
        } else if i % 23 == 22 {
            50_000
        } else {
            3_555_556
        };
        t = (t as i64 + dt as i64 + jitter) as u64;
        if let Some(v) = e.on_reply(t) {
            last = Some(v);
        }
    }
    let v = last.expect("an estimate");
    assert!(v.abs_diff(3_555_556) < 15_000, "{v}");
    assert_eq!(e.estimate_ns(), v);
    // 32/9 ms against a configured 3.5 ms is within 2 %; 7.11 ms is not.
    assert!(!cycle_mismatch(3_555_556, 3_500_000));
    assert!(cycle_mismatch(3_580_000, 3_500_000));
    assert!(cycle_mismatch(7_111_111, 3_500_000));
}

#[test]
fn the_first_move_goes_on_the_handshake_reply_from_the_encoder_position() {
    let mut h = Harness::new(Controller::cr800_32_9(), Pacing::Reply);
    h.run_until(h.t0_ns + 10_000_000);
    let q0 = SimConfig::default().initial_q_rad;
    let (t_first, q_first) = h.moves[0];
    // NULL reaches the controller before cycle 0; its reply arrives DOWN_NS after it.
    assert_eq!(t_first, h.t0_ns + DOWN_NS);
    // Seeded from the encoder: the first increment is within one cycle's acceleration bound
    // from rest (12 rad/s² × (3.5 ms)²), not a jump to wherever the set-point is.
    assert!((q_first - q0[0]).abs() <= 12.0 * 0.0035 * 0.0035 + 1e-6);
    assert_eq!(h.stats().nulls, 1);
}

#[test]
fn a_lost_reply_is_bridged_by_the_fallback_without_a_gap_or_a_double() {
    let ctl = Controller::cr800_32_9();
    let mut h = Harness::new(ctl, Pacing::Reply);
    h.delay_reply = Some((500, u64::MAX));
    h.run_until(5_000_000_000);
    let (s, c) = (h.stats(), h.counters());
    assert_eq!((s.held, s.overwritten), (0, 0), "{s:?}");
    assert_eq!((c.missed, c.late), (1, 0), "{c:?}");
    assert_eq!(h.sim.alarm(), None);
}

#[test]
fn a_reply_later_than_the_fallback_does_not_add_a_second_move_to_its_cycle() {
    // The reply of cycle 500 arrives 0.7 T late: after the fallback (1.5 T after the previous
    // send, i.e. 0.5 T after this reply was due) has filled the next cycle. Sending on it would
    // put two MOVEs in that cycle; the T/2 rule makes it feedback only.
    let ctl = Controller::cr800_32_9();
    let mut h = Harness::new(ctl, Pacing::Reply);
    h.delay_reply = Some((500, (0.7 * ctl.period_ns) as u64));
    h.run_until(5_000_000_000);
    let (s, c) = (h.stats(), h.counters());
    assert_eq!((s.held, s.overwritten), (0, 0), "{s:?}");
    assert_eq!((c.missed, c.late), (1, 1), "{c:?}");
    assert_eq!(h.sim.alarm(), None);
}

#[test]
fn a_controller_twice_as_slow_as_configured_is_followed_once_measured() {
    // 64/9 ms (CR750, or CR800 with "user mechanical", docs/reference/melfa.md §1.2) against the
    // configured 3.5 ms: every reply comes after the 1.5 T fallback until the first estimate,
    // then pacing uses the measured period and each cycle gets exactly one MOVE.
    let ctl = Controller {
        period_ns: 64.0e6 / 9.0,
    };
    let mut h = Harness::new(ctl, Pacing::Reply);
    h.sim.set_acc_limit_rad_s2(None);
    h.run_until(2_000_000_000);
    assert!(h.drv.cycle_measured_ns().abs_diff(7_111_111) < 10);
    let before = h.stats();
    h.run_until(12_000_000_000);
    let s = h.stats();
    assert_eq!(
        (s.held - before.held, s.overwritten - before.overwritten),
        (0, 0),
        "{s:?}"
    );
    assert!(s.cycles - before.cycles > 1_400);
}

/// The shaper, not the OS (the deterministic twin of the real-UDP link test): a producer that
/// misses ten consecutive set-points while J1 moves at up to 1 rad/s is coasted through and
/// caught up within the acceleration bound — no alarm from the strict simulator; the same
/// producer unshaped (raw pass-through) trips it.
#[test]
fn a_producer_gap_mid_motion_is_coasted_through_and_unshaped_it_alarms() {
    let run = |clamp: bool| {
        let mut h = Harness::with(Controller::cr800_nominal(), |c| c.clamp_steps = clamp);
        h.ramp = true;
        h.gap = 150..160;
        h.run_until(1_500_000_000);
        (h.sim.alarm(), h.counters(), h.stats())
    };
    let (alarm, c, st) = run(true);
    assert_eq!(alarm, None, "{c:?}");
    assert!(st.moves > 300, "{st:?}");
    assert!(c.coasted >= 5, "the gap was coasted through: {c:?}");
    assert!(
        c.shaped >= 1,
        "the catch-up was acceleration-bounded: {c:?}"
    );
    assert_eq!((st.held, st.overwritten), (0, 0));
    let (alarm, c, _) = run(false);
    assert!(
        alarm.is_some(),
        "unshaped, the gap must trip the simulator: {c:?}"
    );
}

/// A restarted site (a new driver session) leaves a closed gripper closed: until the site has a
/// gripper command, the MOVEs carry the hand outputs the controller reported at the handshake
/// (before, the first MOVE wrote them 0 and a held part was dropped); a gripper command acts.
#[test]
fn a_new_session_keeps_the_hand_outputs_until_a_gripper_command() {
    const T_NS: u64 = 3_500_000;
    let mut sim = SimCore::new(SimConfig::default()).unwrap();
    let cfg = DriverConfig::new(SocketAddr::from(([127, 0, 0, 1], 10_000)));
    let bit_top = cfg.hand_io.bit_top;
    let mut stream = |drv: &mut Streamer, t0_ns: u64, hand: &[Option<u16>]| -> Vec<u16> {
        let reply = sim.handle(drv.null_packet(), t0_ns).unwrap();
        let fb = drv.on_handshake_reply(&reply, t0_ns).unwrap();
        let mut out = Vec::new();
        for (k, h) in hand.iter().enumerate() {
            let now = t0_ns + (k as u64 + 1) * T_NS;
            let cmd = JointCommand {
                q_rad: fb.q_rad,
                hand_out: *h,
                seq: k as u64 + 1,
            };
            let mv = *drv.next_move(Some(cmd), now);
            drv.sent(true, now);
            let reply = sim.handle(&mv, now).unwrap();
            let _ = drv.on_reply(&reply, now + 100_000);
            out.push(sim.outputs(bit_top) & 1);
        }
        out
    };
    let mut first = Streamer::new(&cfg, Arc::new(DriverCounters::default()));
    assert_eq!(
        stream(&mut first, 0, &[Some(1); 3]),
        [1, 1, 1],
        "the gripper closes"
    );
    let mut second = Streamer::new(&cfg, Arc::new(DriverCounters::default()));
    let got = stream(
        &mut second,
        20 * T_NS,
        &[None, None, None, None, Some(0), Some(0)],
    );
    assert_eq!(
        got,
        [1, 1, 1, 1, 0, 0],
        "kept closed until the operator opens it"
    );
}
