//! The eval's operator and the site's async side, on the eval's clock.
//!
//! The synthetic operator does what the operator agent does: a liveliness token and a lease
//! query at start, the lease renewed every 300 ms (the operator's `lease.renew_ms` default), a
//! `DeltaCommand` from the input mapper at every VR tick ([`VrTicks`]: 90 Hz with jitter), its
//! clock queryable answered on its own wall clock ([`OP_CLOCK_AHEAD_NS`] ahead of the site's),
//! and a reset asked for when the site reports `fault` (as an operator would on the pendant).
//! Every message crosses a [`Link`] with the run's delay profile.
//!
//! The site's async side is `site::net`'s, minus Zenoh: each message goes, as JSON bytes, to the
//! same pure [`Desk`] handler at its arrival time, and after each the [`Signals`] are written into
//! the `ControlShared` atomics (before the command reaches the inbox, as `site::net` does), so
//! the clock-sync start-up (unsynced until the first exchange), the stale gate, the latency
//! window, the speed scale and the latency hold act as they do live. The clock exchange runs at
//! `lease.clock_sync_hz` (4 Hz) and at once for a new holder, one at a time with a 500 ms
//! timeout; the signals are refreshed every 50 ms.
//!
//! After a hold the operator re-aims: a person who sees the arm stop short (a force hold, a
//! timeout) and grasps the virtual copy again steers the arm to where the task's objects are,
//! not on from where the hand happened to be. So at the first clutch-in after the site reported
//! `holding` / `stopped`, the operator notes how far the arm (the site's measured pose, the
//! status it sees) is from the script's pose, and takes that offset out of its hand motion over
//! the next free-space reach ([`Reaim`]). Without it one hold shifted every later move by the
//! distance the hand went on while the arm stood, and the run ended crashing a reach into the
//! table (docs/CONTACT.md).
//!
//! Owns: the synthetic operator, the two link directions and the desk of one run.
//! Must never: read a clock, touch the network, or decide anything the desk or the control
//! cycle decides.

use std::cmp::{Ordering, Reverse};
use std::collections::BinaryHeap;

use teleop_operator::input::{InputMapper, InputSettings, Now as OpNow};
use teleop_operator::tasks::{Task, VrSource};
use teleop_protocol::keys::{LeaseAction, LeaseForm};
use teleop_protocol::messages::SiteState;
use teleop_protocol::time::ClockExchange;
use teleop_protocol::{CellId, IdError, Keys, OperatorId};

use super::link::{Link, Profile, VrTicks};
use crate::site::clock::Now;
use crate::site::control::{ControlShared, WallClock};
use crate::site::intake::{CmdVerdict, Desk, Payload, Signals};

/// The operator's wall clock runs this far ahead of the site's, ns. Our choice: a non-zero
/// offset, so the eval exercises the clock-offset estimate the live site depends on.
pub const OP_CLOCK_AHEAD_NS: u64 = 3_000_000_000;
/// The operator renews its lease this often, ns (operator `lease.renew_ms` default 300).
pub const LEASE_RENEW_NS: u64 = 300_000_000;
/// The site's lease time-to-live, ns (site `lease.ttl_ms` default 1000).
pub const LEASE_TTL_NS: u64 = 1_000_000_000;
/// Clock exchanges per second (site `lease.clock_sync_hz` default 4).
pub const CLOCK_SYNC_PERIOD_NS: u64 = 250_000_000;
/// A clock exchange with no reply gives up after this long (`site::net`: 500 ms).
pub const CLOCK_TIMEOUT_NS: u64 = 500_000_000;
/// The desk's periodic tick and signal refresh (`site::net`: 50 ms).
pub const REFRESH_NS: u64 = 50_000_000;

/// Counts of what happened on the links and at the desk.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorldCounters {
    /// Commands the mapper produced.
    pub commands_sent: u64,
    /// Commands lost on the link.
    pub commands_lost: u64,
    /// Commands the desk refused (unauthorized, invalid).
    pub commands_refused: u64,
    /// Clock exchanges that counted.
    pub clock_exchanges: u64,
    /// Resets the operator asked for.
    pub resets: u64,
}

#[derive(Debug)]
enum Ev {
    Vr,
    Cmd(Vec<u8>),
    LeaseSend,
    LeaseArrive,
    Token,
    ClockTick,
    ClockAtOp {
        generation: u64,
        t0_wall: u64,
        started: u64,
    },
    ClockReply {
        generation: u64,
        t0_wall: u64,
        t1_op: u64,
    },
    ClockTimeout,
    Refresh,
}

#[derive(Debug)]
struct Timed {
    t_ns: u64,
    order: u64,
    ev: Ev,
}

impl PartialEq for Timed {
    fn eq(&self, o: &Self) -> bool {
        (self.t_ns, self.order) == (o.t_ns, o.order)
    }
}
impl Eq for Timed {}
impl PartialOrd for Timed {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Timed {
    fn cmp(&self, o: &Self) -> Ordering {
        (self.t_ns, self.order).cmp(&(o.t_ns, o.order))
    }
}

/// The operator, the links and the desk of one run.
#[derive(Debug)]
pub struct World {
    op: OperatorId,
    cmd_key: String,
    lease_key: String,
    lease_params: String,
    desk: Desk,
    clock: WallClock,
    fwd: Link,
    rev: Link,
    task: Task,
    mapper: InputMapper,
    vr: VrTicks,
    t0_ns: u64,
    heap: BinaryHeap<Reverse<Timed>>,
    order: u64,
    clock_busy: bool,
    reset_asked: bool,
    reaim: Reaim,
    /// What happened.
    pub counters: WorldCounters,
}

/// An offset of the arm from where the script wants it that the operator notices and re-aims
/// for, m (our choice). At the 84 regrasps of the fixtures eval (8 tasks × 5 seeds) the arm
/// stood a median 2.0 mm, at the 90th percentile 5.2 mm, from there (the arm still settling
/// when the clutch opened). With a 5 mm threshold bandu seed 3 went on 4.6 mm low, its next
/// approach ended on the support instead of 5 mm above it, and the run ended in the collision
/// alarm. A person who sees the arm against the object it is about to set down corrects such an
/// offset; 2 mm is our guess at what they see in the headset.
const REAIM_MIN_M: f64 = 0.002;

/// The operator's re-aim after a hold (module documentation): the hand's offset from the script,
/// in the base frame, m.
#[derive(Debug, Clone, Copy, Default)]
struct Reaim {
    /// The site held (or stopped) since the last clutch-in.
    saw_hold: bool,
    /// The clutch as of the previous VR tick.
    engaged: bool,
    /// Offset taken out in full.
    done_m: nalgebra::Vector3<f64>,
    /// Offset being taken out over `[t0_s, t1_s]` (a reach).
    pending: Option<(nalgebra::Vector3<f64>, f64, f64)>,
}

impl Reaim {
    /// The hand's offset at task time `t_s`.
    fn offset_at(&mut self, t_s: f64) -> nalgebra::Vector3<f64> {
        match self.pending {
            Some((o, _, t1)) if t_s >= t1 => {
                self.done_m += o;
                self.pending = None;
                self.done_m
            }
            Some((o, t0, t1)) => {
                let tau = ((t_s - t0) / (t1 - t0)).clamp(0.0, 1.0);
                self.done_m + o * teleop_operator::tasks::motion::min_jerk(tau)
            }
            None => self.done_m,
        }
    }

    /// A clutch-in after a hold at task time `t_s`: the arm at `arm_m`, the script's hand at
    /// `script_m` (without this offset); `reach`: the next free-space reach `(t0_s, t1_s)`, if any.
    /// The site anchors the target at the arm and moves it with the hand from there (target =
    /// arm + hand − hand at the clutch-in), so from now on the target is `arm_m − script_m` off
    /// the script whatever offset the hand carries: what brings it back is a *change* of the
    /// hand's offset by the opposite, from its value now. That replaces a change still pending
    /// from an earlier clutch-in (the new anchor has made it moot; applying it counted one offset
    /// twice), and what was taken out so far stays.
    fn clutch_in(
        &mut self,
        t_s: f64,
        arm_m: &nalgebra::Vector3<f64>,
        script_m: &nalgebra::Vector3<f64>,
        reach: Option<(f64, f64)>,
    ) {
        let o_m = arm_m - script_m;
        self.done_m = self.offset_at(t_s);
        self.pending = None;
        if let Some((t0_s, t1_s)) = reach
            && o_m.norm() > REAIM_MIN_M
        {
            self.pending = Some((-o_m, t0_s, t1_s));
        }
    }
}

impl World {
    /// Operator `eval` on `task` from site monotonic `t0_ns`, over `profile` for run `seed`.
    pub fn new(
        task: Task,
        profile: Profile,
        seed: u64,
        t0_ns: u64,
        clock: WallClock,
    ) -> Result<Self, IdError> {
        let cell = CellId::new("eval")?;
        let op = OperatorId::new("eval")?;
        let keys = Keys::new(&cell);
        let selector = keys.lease_selector(&op, LeaseAction::Acquire);
        let (lease_key, lease_params) = match selector.split_once('?') {
            Some((k, p)) => (k.to_owned(), p.to_owned()),
            None => (selector.clone(), String::new()),
        };
        let mut w = World {
            cmd_key: keys.cmd(&op),
            lease_key,
            lease_params,
            desk: Desk::new(keys, true, LEASE_TTL_NS),
            clock,
            fwd: Link::new(profile, seed, 1),
            rev: Link::new(profile, seed, 2),
            task,
            mapper: InputMapper::new(op.as_str(), InputSettings::default()),
            vr: VrTicks::new(t0_ns, seed, !matches!(profile, Profile::Fixed(_))),
            t0_ns,
            heap: BinaryHeap::new(),
            order: 0,
            clock_busy: false,
            reset_asked: false,
            reaim: Reaim::default(),
            counters: WorldCounters::default(),
            op,
        };
        if let Some(a) = w.fwd.send(t0_ns) {
            w.at(a, Ev::Token);
        }
        w.at(t0_ns, Ev::LeaseSend);
        let first = w.vr.next_tick();
        w.at(first, Ev::Vr);
        w.at(t0_ns, Ev::ClockTick);
        w.at(t0_ns, Ev::Refresh);
        Ok(w)
    }

    fn at(&mut self, t_ns: u64, ev: Ev) {
        self.order += 1;
        self.heap.push(Reverse(Timed {
            t_ns,
            order: self.order,
            ev,
        }));
    }

    /// Everything due up to site monotonic `now_ns`, in time order. First the operator looks
    /// at the site's newest state (its status): a `fault` gets one reset request.
    pub fn advance_to(&mut self, now_ns: u64, shared: &ControlShared) {
        let faulted = shared.latest().is_some_and(|s| s.state == SiteState::Fault);
        if faulted && !self.reset_asked {
            self.reset_asked = shared.request_reset();
            self.counters.resets += u64::from(self.reset_asked);
        } else if !faulted {
            self.reset_asked = false;
        }
        while self.heap.peek().is_some_and(|Reverse(e)| e.t_ns <= now_ns) {
            if let Some(Reverse(e)) = self.heap.pop() {
                self.handle(e.t_ns, e.ev, shared);
            }
        }
    }

    fn now(&self, t_ns: u64) -> Now {
        Now::at(&self.clock, t_ns)
    }

    /// `site::net`'s `signal`: what the control thread must know, into its atomics.
    fn signal(shared: &ControlShared, s: Signals) {
        shared.set_lease_deadline(s.lease_deadline_ns);
        shared.set_link_one_way(s.link_one_way_ns);
        shared.set_latency_p95(s.latency_p95_ns);
    }

    fn handle(&mut self, t: u64, ev: Ev, shared: &ControlShared) {
        let now = self.now(t);
        match ev {
            Ev::Vr => {
                let t_s = (t - self.t0_ns) as f64 * 1e-9;
                let mut vr = self.task.sample(t_s);
                let site = shared.latest();
                if site.is_some_and(|s| matches!(s.state, SiteState::Holding | SiteState::Stopped))
                {
                    self.reaim.saw_hold = true;
                }
                let offset = self.reaim.offset_at(t_s);
                if vr.engaged && !self.reaim.engaged && self.reaim.saw_hold {
                    self.reaim.saw_hold = false;
                    if let Some(s) = site {
                        // Where the arm is against where the script wants it; out over the
                        // next reach, if there is one.
                        let reach = self.task.segments().iter().find(|g| {
                            g.t0_s >= t_s && g.kind == teleop_operator::tasks::SegmentKind::Reach
                        });
                        self.reaim.clutch_in(
                            t_s,
                            &s.measured.translation.vector,
                            &vr.pose.translation.vector,
                            reach.map(|g| (g.t0_s, g.t0_s + g.dur_s)),
                        );
                    }
                }
                self.reaim.engaged = vr.engaged;
                vr.pose.translation.vector += offset;
                self.mapper.set_pose(vr.pose, t);
                self.mapper.set_clutch(vr.engaged);
                self.mapper.set_gripper(vr.gripper);
                let op_now = OpNow {
                    mono_ns: t,
                    unix_ns: now.wall_ns + OP_CLOCK_AHEAD_NS,
                };
                if let Some(cmd) = self.mapper.tick(op_now)
                    && let Ok(bytes) = teleop_protocol::encode(&cmd)
                {
                    self.counters.commands_sent += 1;
                    match self.fwd.send(t) {
                        Some(a) => self.at(a, Ev::Cmd(bytes)),
                        None => self.counters.commands_lost += 1,
                    }
                }
                let next = self.vr.next_tick();
                self.at(next, Ev::Vr);
            }
            Ev::Cmd(bytes) => {
                let v = self.desk.on_cmd(&self.cmd_key, Payload::of(&bytes), now);
                match v {
                    CmdVerdict::Admit { inbound, .. } => {
                        // Before the command reaches the inbox (`site::net::on_cmd`).
                        Self::signal(shared, self.desk.signals(now));
                        shared.admit(inbound);
                    }
                    CmdVerdict::Refuse(_) => self.counters.commands_refused += 1,
                }
            }
            Ev::LeaseSend => {
                if let Some(a) = self.fwd.send(t) {
                    self.at(a, Ev::LeaseArrive);
                }
                self.at(t + LEASE_RENEW_NS, Ev::LeaseSend);
            }
            Ev::LeaseArrive => {
                let a =
                    self.desk
                        .on_lease(LeaseForm::Legacy, &self.lease_key, &self.lease_params, now);
                Self::signal(shared, self.desk.signals(now));
                if a.new_holder.is_some() {
                    let _ = shared.forget.force_push(self.op.to_string());
                    // A new holder: sync its clock now, not at the next tick.
                    self.start_clock_exchange(t);
                }
            }
            Ev::Token => {
                let out = self.desk.on_token(&self.op, true, now);
                Self::signal(shared, self.desk.signals(now));
                if out.forget {
                    let _ = shared.forget.force_push(self.op.to_string());
                }
            }
            Ev::ClockTick => {
                self.start_clock_exchange(t);
                self.at(t + CLOCK_SYNC_PERIOD_NS, Ev::ClockTick);
            }
            Ev::ClockAtOp {
                generation,
                t0_wall,
                started,
            } => {
                // The operator answers on its own clock; the reply crosses back.
                let t1_op = now.wall_ns + OP_CLOCK_AHEAD_NS;
                match self.fwd.send(t) {
                    Some(b) if b <= started + CLOCK_TIMEOUT_NS => self.at(
                        b,
                        Ev::ClockReply {
                            generation,
                            t0_wall,
                            t1_op,
                        },
                    ),
                    _ => self.at(started + CLOCK_TIMEOUT_NS, Ev::ClockTimeout),
                }
            }
            Ev::ClockReply {
                generation,
                t0_wall,
                t1_op,
            } => {
                self.clock_busy = false;
                let x = ClockExchange {
                    t0_site_ns: t0_wall,
                    t1_remote_ns: t1_op,
                    t2_site_ns: now.wall_ns,
                };
                if self.desk.on_clock_reply(&self.op, generation, x) {
                    self.counters.clock_exchanges += 1;
                }
                Self::signal(shared, self.desk.signals(now));
            }
            Ev::ClockTimeout => self.clock_busy = false,
            Ev::Refresh => {
                let _ = self.desk.tick(now);
                Self::signal(shared, self.desk.signals(now));
                self.at(t + REFRESH_NS, Ev::Refresh);
            }
        }
    }

    /// One exchange at a time (`site::net` awaits each); a tick while one is in flight is
    /// skipped (our simplification of tokio's delayed tick).
    fn start_clock_exchange(&mut self, t: u64) {
        if self.clock_busy {
            return;
        }
        let now = self.now(t);
        let Some((_, generation)) = self.desk.clock_target(now) else {
            return;
        };
        self.clock_busy = true;
        match self.rev.send(t) {
            Some(a) => self.at(
                a,
                Ev::ClockAtOp {
                    generation,
                    t0_wall: now.wall_ns,
                    started: t,
                },
            ),
            None => self.at(t + CLOCK_TIMEOUT_NS, Ev::ClockTimeout),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn z_mm(r: &mut Reaim, t_s: f64) -> f64 {
        r.offset_at(t_s).z * 1e3
    }

    fn mm(z_m: f64) -> Vector3<f64> {
        Vector3::new(0.0, 0.0, z_m * 1e-3)
    }

    #[test]
    fn the_newest_clutch_in_offset_replaces_one_still_pending() {
        let mut r = Reaim::default();
        let script = Vector3::zeros();
        // The arm 2.5 mm above the script's hand; the next reach is at 20–22 s.
        r.clutch_in(10.0, &mm(2.5), &script, Some((20.0, 22.0)));
        assert_eq!(z_mm(&mut r, 19.0), 0.0);
        // Before that reach, another clutch-in: the arm now 3.3 mm below. The target is anchored
        // at the arm again, so only this offset is left to take out.
        r.clutch_in(15.0, &mm(-3.3), &script, Some((20.0, 22.0)));
        let after = z_mm(&mut r, 23.0);
        assert!((after - 3.3).abs() < 1e-9, "took out {after} mm, not 3.3");
        // Below the threshold, or with no reach left, nothing more is taken out.
        r.clutch_in(30.0, &mm(1.5), &script, Some((40.0, 42.0)));
        r.clutch_in(31.0, &mm(4.0), &script, None);
        assert!((z_mm(&mut r, 50.0) - after).abs() < 1e-12);
    }

    /// The site's anchoring (target = arm + hand − hand at the clutch-in) with an arm that
    /// follows its target: one offset seen at a regrasp is taken out once, and later regrasps
    /// that find the arm on the script add nothing (were the offset measured against the hand
    /// with its offset, each of them would take the same offset out again).
    #[test]
    fn re_aims_bring_the_target_back_to_the_script_and_never_add_up() {
        let script = |t_s: f64| Vector3::new(0.01 * t_s, 0.002 * t_s, -0.001 * t_s);
        let mut r = Reaim::default();
        let mut anchor: Option<(Vector3<f64>, Vector3<f64>)> = None;
        let target = |r: &mut Reaim, a: &Option<(Vector3<f64>, Vector3<f64>)>, t_s: f64| {
            let (arm_c, hand_c) = a.expect("engaged");
            arm_c + (script(t_s) + r.offset_at(t_s)) - hand_c
        };
        for (k, t_c) in [0.0, 10.0, 20.0, 30.0].into_iter().enumerate() {
            // The arm where its target left it, the first time 4.6 mm low and 1 mm aside.
            let arm = match anchor {
                None => script(t_c) + Vector3::new(0.001, 0.0, -0.0046),
                Some(_) => target(&mut r, &anchor, t_c),
            };
            r.clutch_in(t_c, &arm, &script(t_c), Some((t_c + 5.0, t_c + 7.0)));
            anchor = Some((arm, script(t_c) + r.offset_at(t_c)));
            let off = target(&mut r, &anchor, t_c + 8.0) - script(t_c + 8.0);
            assert!(
                off.norm() < 1e-9,
                "after the reach of clutch-in {k}: {off:?} m off the script"
            );
        }
    }
}
