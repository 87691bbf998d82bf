//! The pure per-cycle core of the driver: everything the `melfa-rt` thread decides, with the
//! clock injected (`now_ns`) and no I/O, so the offline evaluation can drive it against
//! [`SimCore`](super::super::sim::SimCore) exactly as the thread drives it against a socket.
//!
//! Owns: the per-cycle data ([`JointCommand`] in, [`Feedback`] out), the packets (NULL, MOVE in
//! joint mode echoing j7/j8 with the hand IO window, END) and their `CCount`, reply decoding, the
//! seq floor, the step shaper, the missed-reply / coast / link-lost state machine, the send
//! pacing ([`Pacing`]) and the measurement of the controller's period ([`PeriodEstimator`]).
//!
//! Must never: read a clock, touch a socket, sleep, allocate, lock or log. Its only side effect
//! besides its own state is bumping the lock-free [`DriverCounters`].
//!
//! Contract with the caller (the thread, or a test/eval harness on an injected clock):
//! 1. handshake: send [`Streamer::null_packet`] until [`Streamer::on_handshake_reply`] accepts a
//!    reply; pass commands published before that to [`Streamer::forget_commands`];
//! 2. then repeat: feed every datagram received to [`Streamer::on_reply`]; when
//!    [`Streamer::send_due`], build the packet with [`Streamer::next_move`], send it and report
//!    the result with [`Streamer::sent`]; otherwise, once `now_ns` reaches
//!    [`Streamer::deadline_ns`], call [`Streamer::on_deadline`] (which makes a send due);
//! 3. [`DeadlineOutcome::link_lost`] ends streaming; [`Streamer::begin_coast`] (stop, link loss)
//!    stops following set-points until [`Streamer::at_rest`]; END ([`Streamer::end_packet`])
//!    only then (docs/reference/melfa.md §4: never stop at speed).
//!
//! Pacing (docs/CONTRACT.md §6.4). The controller runs its own cycle of period `T`, consumes the
//! newest datagram that arrived since its previous cycle and replies to it at its cycle
//! (docs/reference/melfa.md §1.1, §1.3). [`Pacing::Reply`] sends the next MOVE on the reply to the
//! previous one: the reply leaves the controller at its cycle `k`, so a MOVE sent on it arrives
//! during cycle window `k+1` whenever the round trip plus our wake-up delay is below `T` —
//! exactly one MOVE per controller cycle, whatever `T` and however it drifts. When no reply
//! comes, the deadline fallback sends anyway (`missed`), at 1.5 `T` after the send that the
//! missing reply would have answered, then every `T`:
//!
//! - the send `s` on reply `k` lands early in window `k+1`; the fallback at `s + 1.5 T` lands in
//!   the middle of window `k+2` (not `k+1`: it is more than `T` after `s`), so the controller
//!   has a packet for its next cycle after the lost one, and fallbacks every `T` from there stay
//!   mid-window, half a period from either edge, while replies are absent;
//! - no MOVE is sent within `T/2` of the previous one: a reply that arrives then (a late reply
//!   to an older packet, whose window the fallback already filled) is feedback only (`late`).
//!   After a fallback, `T/2` later is past the end of its window, so the next send lands in a
//!   later window. Together: never two MOVEs in one controller cycle. The price of the rule is a
//!   held cycle (never an overwritten one) when our thread was more than `T/2` late on one reply
//!   and on time on the next.
//!
//! `T` is the measured period once known, else the configured `cycle`. [`Pacing::Timer`] is the
//! former mode (a PC timer every configured `cycle`, replies never trigger a send), kept as the
//! benchmark's baseline.

use super::super::packet::{self, Command, DataType, IoType, PACKET_LEN, Packet, Payload, PoseSi};
use super::super::shaper::{ShaperLimits, StepShaper};
use super::super::stats::DriverCounters;
use super::config::{DriverConfig, HandIo, Pacing, duration_ns};
use std::sync::Arc;

/// One joint set-point from the site.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointCommand {
    /// Target J1..J6 (rad).
    pub q_rad: [f64; 6],
    /// Hand output bits (bit 0 = output `hand_io.bit_top`), masked by `hand_io.bit_mask`.
    /// `None` until the site has a gripper command: the outputs stay as the controller
    /// reported them at the handshake (a closed gripper never opens on a start or a reset).
    pub hand_out: Option<u16>,
    /// Producer sequence number; must increase. After a (re)handshake, commands whose `seq` is
    /// not above the last one seen are ignored, so a stale set-point is never resumed.
    pub seq: u64,
}

/// One controller reply, decoded and in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feedback {
    /// Driver cycle index at reception.
    pub cycle: u64,
    /// CLOCK_MONOTONIC at reception (ns), see [`super::mono_now_ns`].
    pub t_mono_ns: u64,
    /// Encoder joints J1..J6 (FB_JOINT, rad).
    pub q_rad: [f64; 6],
    /// Additional axes j7/j8 as reported (rad, or mm if linear).
    pub q_extra: [f64; 2],
    /// Tool pose from encoder feedback (FB_POSE), m and rad.
    pub pose: Option<PoseSi>,
    /// Joints after the Mxt filter (FJOINT, rad).
    pub q_filtered_rad: Option<[f64; 6]>,
    /// Current feedback (FBKCUR, %).
    pub current_pct: Option<[i32; 6]>,
    /// The last command sent before this reply arrived (rad).
    pub q_sent_rad: [f64; 6],
    /// `TCount` (timeouts counted by the controller).
    pub t_count: u16,
    /// `CCount` of the reply.
    pub c_count: u32,
    /// The IO window read back (`hand_io.readback` at `hand_io.bit_top`).
    pub io_window: u16,
    /// Newest F/T monitor sample (tool frame, N and N·m), when a monitor address is configured.
    /// It may be old: see `wrench_rx_mono_ns`.
    pub wrench_tool: Option<[f64; 6]>,
    /// CLOCK_MONOTONIC (ns) when `wrench_tool` arrived from the F/T monitor; `None` before the
    /// first sample. The consumer judges its age (a blind force watchdog must hold).
    pub wrench_rx_mono_ns: Option<u64>,
    /// The reply arrived after its cycle's window.
    pub late: bool,
}

/// Clamp each joint's increment `target − last_sent` to `±max_step_rad`. Returns the command to
/// send and whether any joint was clamped. Depends only on the last *sent* command, never on
/// time, so a late cycle cannot produce a larger step.
pub fn clamp_step(
    last_sent_rad: &[f64; 6],
    target_rad: &[f64; 6],
    max_step_rad: &[f64; 6],
) -> ([f64; 6], bool) {
    let mut clamped = false;
    let q = std::array::from_fn(|i| {
        let d = target_rad[i] - last_sent_rad[i];
        let m = max_step_rad[i];
        if d > m {
            clamped = true;
            last_sent_rad[i] + m
        } else if d < -m {
            clamped = true;
            last_sent_rad[i] - m
        } else {
            target_rad[i]
        }
    });
    (q, clamped)
}

/// What a datagram received from the controller was.
// Not boxed: the cycle path never allocates, and the value lives on the stack for one call.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ReplyOutcome {
    /// A valid reply with FB_JOINT, decoded.
    Feedback(Feedback),
    /// Not a reply we can use (undecodable, or without FB_JOINT); counted `malformed`.
    Malformed,
}

/// What a deadline without a reply meant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DeadlineOutcome {
    /// The reply to the newest send did not come in time (counted `missed`).
    pub missed: bool,
    /// `link_lost_after` consecutive misses: streaming must stop (after the coast to rest).
    pub link_lost: bool,
}

/// Why the next send is due.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Trigger {
    /// The reply to the previous packet arrived (or the handshake reply).
    Reply,
    /// The deadline passed without one (or the PC timer, in [`Pacing::Timer`]).
    Deadline,
}

/// Intervals kept per estimate (our choice: 64 × 3.5 ms = 0.22 s per update, a trimmed mean of
/// the middle half is robust to a quarter of outliers on either side).
const PERIOD_WINDOW: usize = 64;

/// The controller's period from reply arrival times: intervals between consecutive replies
/// within 0.25–3 × the configured cycle are collected (a reply burst after a stall, or a gap
/// from a missed reply, falls outside or in the trimmed tails); every [`PERIOD_WINDOW`] of
/// them, the mean of the middle half becomes the estimate. Pacing uses it once known, so a
/// controller slower than configured (e.g. 7.11 ms against 3.5 ms) is followed after one window.
#[derive(Debug, Clone)]
pub struct PeriodEstimator {
    cycle_cfg_ns: u64,
    last_reply_ns: Option<u64>,
    window: [u64; PERIOD_WINDOW],
    len: usize,
    estimate_ns: u64,
}

impl PeriodEstimator {
    /// No estimate yet; `cycle_cfg_ns` (the configured cycle) bounds the accepted intervals.
    pub fn new(cycle_cfg_ns: u64) -> Self {
        PeriodEstimator {
            cycle_cfg_ns,
            last_reply_ns: None,
            window: [0; PERIOD_WINDOW],
            len: 0,
            estimate_ns: 0,
        }
    }

    /// A reply arrived at `now_ns`. Returns the new estimate when one was just computed.
    pub fn on_reply(&mut self, now_ns: u64) -> Option<u64> {
        let prev = self.last_reply_ns.replace(now_ns)?;
        let dt_ns = now_ns.checked_sub(prev)?;
        if dt_ns < self.cycle_cfg_ns / 4 || dt_ns > 3 * self.cycle_cfg_ns {
            return None;
        }
        self.window[self.len] = dt_ns;
        self.len += 1;
        if self.len < PERIOD_WINDOW {
            return None;
        }
        self.len = 0;
        self.window.sort_unstable();
        let mid = &self.window[PERIOD_WINDOW / 4..PERIOD_WINDOW - PERIOD_WINDOW / 4];
        let sum: u64 = mid.iter().sum();
        self.estimate_ns = sum / mid.len() as u64;
        Some(self.estimate_ns)
    }

    /// A gap in the replies (handshake, link loss): the next interval is not a period.
    pub fn forget_last(&mut self) {
        self.last_reply_ns = None;
    }

    /// The estimate, ns; 0 until the first window is full.
    pub fn estimate_ns(&self) -> u64 {
        self.estimate_ns
    }
}

/// The driver's per-cycle core. See the module documentation for the contract.
#[derive(Debug)]
pub struct Streamer {
    hand_io: HandIo,
    clamp_steps: bool,
    coast_after_missed: u32,
    link_lost_after: u32,
    pacing: Pacing,
    cycle_cfg_ns: u64,
    limits: ShaperLimits,
    counters: Arc<DriverCounters>,
    c_count: u32,
    /// MOVE packets sent (the driver's cycle index).
    cycle: u64,
    consecutive_missed: u32,
    /// Set by [`Streamer::begin_coast`]: no set-point is followed.
    coast: bool,
    last_sent_q: [f64; 6],
    extra_q: [f32; 2],
    newest: Option<JointCommand>,
    /// A command newer than the last one sent arrived since the previous MOVE.
    fresh: bool,
    shaper: StepShaper,
    /// Highest `seq` seen at a (re)handshake; commands must exceed it.
    seq_floor: Option<u64>,
    hand_out: u16,
    /// Joints and hand bits of the MOVE in `tx`, not yet confirmed by [`Streamer::sent`].
    prepared: Option<([f64; 6], u16)>,
    wrench: Option<[f64; 6]>,
    wrench_rx_mono_ns: Option<u64>,
    due: Option<Trigger>,
    last_send_ns: Option<u64>,
    /// What made the newest send due: only after a deadline fallback can a reply to an older
    /// packet arrive while the controller still holds the fallback for its next cycle.
    last_trigger: Trigger,
    deadline_ns: u64,
    /// A reply arrived since the newest send.
    replied: bool,
    estimator: PeriodEstimator,
    tx: [u8; PACKET_LEN],
}

impl Streamer {
    /// A core for `cfg` (validated by the caller), bumping `counters`.
    pub fn new(cfg: &DriverConfig, counters: Arc<DriverCounters>) -> Self {
        let cycle_cfg_ns = duration_ns(cfg.cycle);
        Streamer {
            hand_io: cfg.hand_io,
            clamp_steps: cfg.clamp_steps,
            coast_after_missed: cfg.coast_after_missed,
            link_lost_after: cfg.link_lost_after,
            pacing: cfg.pacing,
            cycle_cfg_ns,
            limits: ShaperLimits::new(
                cfg.max_step_rad,
                &cfg.max_acc_rad_s2,
                cfg.cycle.as_secs_f64(),
            ),
            counters,
            c_count: 0,
            cycle: 0,
            consecutive_missed: 0,
            coast: false,
            last_sent_q: [0.0; 6],
            extra_q: [0.0; 2],
            newest: None,
            fresh: false,
            shaper: StepShaper::default(),
            seq_floor: None,
            hand_out: 0,
            prepared: None,
            wrench: None,
            wrench_rx_mono_ns: None,
            due: None,
            last_trigger: Trigger::Reply,
            last_send_ns: None,
            deadline_ns: u64::MAX,
            replied: false,
            estimator: PeriodEstimator::new(cycle_cfg_ns),
            tx: [0; PACKET_LEN],
        }
    }

    /// The period pacing works with: the measured one once known, else the configured one.
    pub fn period_ns(&self) -> u64 {
        match self.estimator.estimate_ns() {
            0 => self.cycle_cfg_ns,
            t => t,
        }
    }

    /// The controller's measured period, ns (0 until known).
    pub fn cycle_measured_ns(&self) -> u64 {
        self.estimator.estimate_ns()
    }

    /// MOVE packets sent so far.
    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    /// The joints last sent (after the handshake: the encoder position), at wire precision.
    pub fn last_sent_q(&self) -> [f64; 6] {
        self.last_sent_q
    }

    /// Consecutive deadlines without a reply.
    pub fn consecutive_missed(&self) -> u32 {
        self.consecutive_missed
    }

    /// The newest F/T monitor sample, stamped with its arrival time (it rides on every
    /// [`Feedback`]).
    pub fn set_wrench(&mut self, wrench_tool: [f64; 6], now_ns: u64) {
        self.wrench = Some(wrench_tool);
        self.wrench_rx_mono_ns = Some(now_ns);
    }

    fn base_packet(&mut self, command: Command) -> Packet {
        self.c_count = self.c_count.wrapping_add(1);
        Packet {
            command,
            recv_type: DataType::FbJoint,
            recv_type1: DataType::FbPose,
            recv_type2: DataType::FJoint,
            recv_type3: DataType::FbkCur,
            recv_io_type: self.hand_io.readback,
            bit_top: self.hand_io.bit_top,
            c_count: self.c_count,
            ..Packet::null()
        }
    }

    /// A NULL packet for the handshake (its `CCount` is the next one).
    pub fn null_packet(&mut self) -> &[u8; PACKET_LEN] {
        let p = self.base_packet(Command::Null);
        packet::encode(&p, &mut self.tx);
        &self.tx
    }

    /// An END packet (send it only at rest: [`Streamer::at_rest`]).
    pub fn end_packet(&mut self) -> &[u8; PACKET_LEN] {
        let p = self.base_packet(Command::End);
        packet::encode(&p, &mut self.tx);
        &self.tx
    }

    fn decode(&mut self, bytes: &[u8], now_ns: u64, late: bool) -> Option<(Packet, Feedback)> {
        let Ok(p) = packet::decode(bytes) else {
            DriverCounters::bump(&self.counters.malformed);
            return None;
        };
        let Some(fb) = p.monitor(DataType::FbJoint) else {
            DriverCounters::bump(&self.counters.malformed);
            return None;
        };
        DriverCounters::bump(&self.counters.received);
        let j = fb.joint();
        self.extra_q = [j[6], j[7]];
        let six = |d: &Payload| d.joint6_rad();
        let feedback = Feedback {
            cycle: self.cycle,
            t_mono_ns: now_ns,
            q_rad: fb.joint6_rad(),
            q_extra: [f64::from(j[6]), f64::from(j[7])],
            pose: p.monitor(DataType::FbPose).map(|d| d.pose().to_si()),
            q_filtered_rad: p.monitor(DataType::FJoint).map(six),
            current_pct: p.monitor(DataType::FbkCur).map(|d| {
                let v = d.integers();
                [v[0], v[1], v[2], v[3], v[4], v[5]]
            }),
            q_sent_rad: self.last_sent_q,
            t_count: p.t_count,
            c_count: p.c_count,
            io_window: p.io_data,
            wrench_tool: self.wrench,
            wrench_rx_mono_ns: self.wrench_rx_mono_ns,
            late,
        };
        Some((p, feedback))
    }

    /// A datagram arrived during the handshake. A valid reply seeds the command from its
    /// encoder joints (the first MOVE carries no step, docs/reference/melfa.md §4), keeps the
    /// gripper as it is, and makes the first MOVE due at once (reply pacing) or one configured
    /// cycle later (timer pacing). `None`: not a usable reply, keep trying.
    pub fn on_handshake_reply(&mut self, bytes: &[u8], now_ns: u64) -> Option<Feedback> {
        let (reply, feedback) = self.decode(bytes, now_ns, false)?;
        self.last_sent_q = feedback.q_rad;
        // At rest at the encoder position; no set-point yet.
        self.shaper.reset();
        self.coast = false;
        self.fresh = false;
        self.prepared = None;
        if let Some(c) = self.newest.take() {
            self.raise_floor(c.seq);
        }
        // Keep the gripper as it is: never open or close it on a (re)connect.
        if self.hand_io.readback == IoType::Out {
            self.hand_out = reply.io_data & self.hand_io.bit_mask;
        }
        self.consecutive_missed = 0;
        self.last_send_ns = None;
        self.replied = true;
        self.estimator.forget_last();
        match self.pacing {
            Pacing::Reply => {
                self.due = Some(Trigger::Reply);
                self.deadline_ns = now_ns.saturating_add(self.period_ns() * 3 / 2);
            }
            Pacing::Timer => {
                self.due = None;
                self.deadline_ns = now_ns.saturating_add(self.cycle_cfg_ns);
            }
        }
        Some(feedback)
    }

    fn raise_floor(&mut self, seq: u64) {
        self.seq_floor = Some(self.seq_floor.map_or(seq, |f| f.max(seq)));
    }

    /// Commands published before the handshake are stale: never resume them.
    pub fn forget_commands(&mut self, stale: Option<JointCommand>) {
        if let Some(c) = stale {
            self.raise_floor(c.seq);
        }
    }

    /// A datagram arrived while streaming (or coasting). A valid reply resets the missed count,
    /// feeds the period estimate and, with reply pacing, makes the next MOVE due unless the
    /// previous one went out less than `T/2` ago (then it is `late`: see the module docs).
    pub fn on_reply(&mut self, bytes: &[u8], now_ns: u64) -> ReplyOutcome {
        // Only a fallback's send can share a controller cycle with a send on a (late) reply: the
        // controller answers once per cycle, so after a send on a reply the next reply is from a
        // later cycle and always makes a send due. Applying the rule after every send turned a
        // controller cycle run more than T/2 late (its reply, and so our send, late by as much)
        // into a held cycle — 0.3–0.7 % of cycles against the simulator's own clock.
        let too_soon = self.last_trigger == Trigger::Deadline
            && self
                .last_send_ns
                .is_some_and(|s| now_ns < s.saturating_add(self.period_ns() / 2));
        // Late: with reply pacing, a reply whose send the T/2 rule refused (its cycle was
        // already served by the fallback); with the timer, one that came after its window.
        let late = match self.pacing {
            Pacing::Reply => too_soon,
            Pacing::Timer => self.consecutive_missed > 0,
        };
        let Some((_, feedback)) = self.decode(bytes, now_ns, late) else {
            return ReplyOutcome::Malformed;
        };
        if late {
            DriverCounters::bump(&self.counters.late);
        }
        self.consecutive_missed = 0;
        self.replied = true;
        let _ = self.estimator.on_reply(now_ns);
        if self.pacing == Pacing::Reply && !too_soon && self.due.is_none() {
            self.due = Some(Trigger::Reply);
        }
        ReplyOutcome::Feedback(feedback)
    }

    /// When [`Streamer::on_deadline`] is due if no reply makes a send due first (ns).
    pub fn deadline_ns(&self) -> u64 {
        self.deadline_ns
    }

    /// A MOVE should be sent now.
    pub fn send_due(&self) -> bool {
        self.due.is_some()
    }

    /// `now_ns` reached [`Streamer::deadline_ns`] with no send due: count a miss if the newest
    /// send got no reply, and make the next (fallback) MOVE due.
    pub fn on_deadline(&mut self, now_ns: u64) -> DeadlineOutcome {
        let _ = now_ns;
        let mut out = DeadlineOutcome::default();
        if self.due.is_some() {
            return out;
        }
        if !self.replied {
            out.missed = true;
            DriverCounters::bump(&self.counters.missed);
            self.consecutive_missed = self.consecutive_missed.saturating_add(1);
            out.link_lost = self.consecutive_missed >= self.link_lost_after;
            // The interval spanning a miss (≈ 2 T) stays in the estimator's window: the trimmed
            // mean drops it. Forgetting it instead would never measure a controller slower
            // than 1.5 × the configured cycle, whose every reply comes after the fallback.
        }
        self.due = Some(Trigger::Deadline);
        out
    }

    /// Stop following set-points: from now on the command coasts to rest at the acceleration
    /// bound (a stop request, a link loss).
    pub fn begin_coast(&mut self) {
        self.coast = true;
    }

    /// The last increment sent was zero on every joint.
    pub fn at_rest(&self) -> bool {
        self.shaper.last_step_rad().iter().all(|d| *d == 0.0)
    }

    /// An upper bound on the MOVEs a coast to rest takes: it loses `max_dstep` per cycle, so it
    /// ends within ⌈max_step / max_dstep⌉ + 1 cycles.
    pub fn coast_bound_cycles(&self) -> u32 {
        let bound = (0..6)
            .map(|i| (self.limits.max_step_rad[i] / self.limits.max_dstep_rad[i]).ceil())
            .fold(0.0, f64::max);
        if bound.is_finite() {
            bound as u32 + 1
        } else {
            1
        }
    }

    fn take_newest(&mut self, newest: Option<JointCommand>) {
        let Some(c) = newest else { return };
        if self.seq_floor.is_some_and(|f| c.seq <= f) {
            return;
        }
        if !c.q_rad.iter().all(|v| v.is_finite()) {
            DriverCounters::bump(&self.counters.rejected);
            self.newest = None;
            return;
        }
        self.newest = Some(c);
        self.fresh = true;
    }

    /// The MOVE to send now: `newest` (the command cell's content, if any) through the seq
    /// floor and the shaper, or the coast when replies stopped (`coast_after_missed`) or
    /// [`Streamer::begin_coast`] was called. Joint mode; j7/j8 echo the feedback
    /// (docs/reference/melfa.md §4); the hand IO window carries the command's bits. Report the send
    /// with [`Streamer::sent`].
    pub fn next_move(&mut self, newest: Option<JointCommand>, now_ns: u64) -> &[u8; PACKET_LEN] {
        let _ = now_ns;
        self.take_newest(newest);
        // Replies stopped: the link may be gone one way only, so keep the controller's command
        // decelerating instead of following set-points made from stale feedback at speed.
        let coast = self.coast || self.consecutive_missed >= self.coast_after_missed;
        let hand = match self.newest {
            Some(c) if !coast => c.hand_out.unwrap_or(self.hand_out),
            _ => self.hand_out,
        };
        let q = self.next_q(coast);
        let mut p = self.base_packet(Command::Move);
        p.send_type = DataType::Joint;
        let j: [f32; 8] = std::array::from_fn(|i| {
            if i < 6 {
                q[i] as f32
            } else {
                self.extra_q[i - 6]
            }
        });
        p.dat = Payload::from_joint(&j);
        p.send_io_type = IoType::Out;
        p.bit_mask = self.hand_io.bit_mask;
        p.io_data = hand & self.hand_io.bit_mask;
        packet::encode(&p, &mut self.tx);
        // What the controller receives, at wire precision.
        self.prepared = Some((std::array::from_fn(|i| f64::from(j[i])), hand));
        &self.tx
    }

    /// The joints to send this cycle. Normally the newest set-point through the shaper (or raw
    /// when `clamp_steps` is off). With `coast`, no set-point is followed: the previous
    /// increment decays by `max_acc_rad_s2 · cycle²` per cycle to rest (the shaper's coast).
    fn next_q(&mut self, coast: bool) -> [f64; 6] {
        if !self.clamp_steps && !coast {
            return self.newest.map_or(self.last_sent_q, |c| c.q_rad);
        }
        let (target, fresh) = if coast {
            (None, false)
        } else {
            (self.newest.as_ref().map(|c| &c.q_rad), self.fresh)
        };
        let (q, o) = self
            .shaper
            .step(&self.last_sent_q, target, fresh, &self.limits);
        let c = &self.counters;
        if o.speed_limited {
            DriverCounters::bump(&c.clamped);
        }
        if o.accel_limited {
            DriverCounters::bump(&c.shaped);
        }
        if o.coasting {
            DriverCounters::bump(&c.coasted);
        }
        q
    }

    /// The packet from [`Streamer::next_move`] went out at `now_ns` (`ok`) or could not be sent
    /// (the controller then holds the previous command, and so do we). Sets the next deadline.
    pub fn sent(&mut self, ok: bool, now_ns: u64) {
        let Some((sent, hand)) = self.prepared.take() else {
            return;
        };
        if ok {
            self.shaper.sent(&self.last_sent_q, &sent);
            self.last_sent_q = sent;
            self.hand_out = hand;
        } else {
            self.shaper.sent(&self.last_sent_q, &self.last_sent_q);
        }
        self.fresh = false;
        self.cycle += 1;
        let t = self.period_ns();
        let trigger = self.due.take().unwrap_or(Trigger::Deadline);
        self.last_trigger = trigger;
        if now_ns > self.deadline_ns.saturating_add(t) && self.deadline_ns != u64::MAX {
            // More than a period past the deadline: the thread was held up.
            DriverCounters::bump(&self.counters.overruns);
        }
        self.deadline_ns = match (self.pacing, trigger) {
            // Reply pacing: 1.5 T after the send the missing reply would have answered, then
            // every T, keeping the fallback mid-window (module docs).
            (Pacing::Reply, Trigger::Reply) => now_ns.saturating_add(t * 3 / 2),
            (Pacing::Reply, Trigger::Deadline) => next_deadline(self.deadline_ns, now_ns, t),
            // The PC timer runs at the configured cycle.
            (Pacing::Timer, _) => next_deadline(self.deadline_ns, now_ns, self.cycle_cfg_ns),
        };
        self.last_send_ns = Some(now_ns);
        self.replied = false;
    }
}

/// The deadline one `period_ns` after `deadline_ns` on the same schedule, or one period from
/// `now_ns` when the send was more than a period late (no burst of catch-up packets).
fn next_deadline(deadline_ns: u64, now_ns: u64, period_ns: u64) -> u64 {
    if deadline_ns == u64::MAX || now_ns > deadline_ns.saturating_add(period_ns) {
        now_ns.saturating_add(period_ns)
    } else {
        deadline_ns.saturating_add(period_ns)
    }
}
