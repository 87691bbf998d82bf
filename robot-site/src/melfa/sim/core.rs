//! The pure controller model: one [`SimCore`] per simulated CR800-D.
//!
//! Owns: the Mxt program state machine, the servo and key-switch state the R3 preconditions
//! read, the Mxt filter, the servo dynamics, the fault model (speed, acceleration, joint limit,
//! following error, Mxt timeout, additional axes, collision), the IO bit space and the F/T
//! contact state: contact holds the measured (encoder) pose at the surface while the servo pose
//! goes on ([`super::contact::resolve`]).
//! Time comes only from the `now_ns` arguments. Must never read a clock, sleep, or do I/O.
//!
//! Two ways to drive it:
//! - **Strict, the model of a real controller** ([`SimCore::receive`] + [`SimCore::cycle`]):
//!   `receive` only decodes (malformed → counted, dropped) and keeps the newest datagram;
//!   `cycle` is one controller cycle — its caller is the controller's clock. It takes the newest
//!   datagram that arrived since the previous cycle, applies NULL / MOVE / END and the IO write,
//!   integrates one cycle (filter, servo, faults) and replies with the state of that cycle. A
//!   cycle with nothing new while streaming reuses the previous command (`held`); a datagram
//!   replaced before a cycle took it is lost (`overwritten`), as on a controller without a
//!   command buffer (docs/reference/melfa.md §1.3).
//! - **Immediate** ([`SimCore::handle`]): integrate whole cycles up to `now_ns`, then apply and
//!   reply at once — a convenience for offline callers that step the core themselves; it never
//!   holds or overwrites, so it cannot show what the strict model shows. Do not mix the two on
//!   one core.
//!
//! After an alarm, an END or a stop, the Mxt program is not running: the core neither moves nor
//! replies (a stopped MELFA-BASIC program does not serve the UDP port), until it is restarted
//! under the preconditions of the R3 model ([`SimCore::try_run`]).

use super::contact::{resolve, wrench_tool};
use super::{CCountMode, KeySwitch, SimConfig, SimError, codes};
use crate::kinematics::{Chain, dls_solve};
use crate::melfa::Alarm;
use crate::melfa::packet::{self, Command, DataType, IoType, PACKET_LEN, Packet, Payload, PoseMm};
use nalgebra::{Isometry3, Vector3, Vector6};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Servo integration substeps per controller cycle.
const SUBSTEPS: usize = 4;
/// IO bit space: 16-bit `BitTop` plus a 16-bit window.
const IO_WORDS: usize = (65_536 + 16) / 64 + 1;
/// Tolerance for an echoed additional-axis value (rad or mm).
const ADDITIONAL_AXIS_TOL: f64 = 1e-3;

/// State of the simulated Mxt program.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProgramState {
    /// `Mxt` is executing: packets are served.
    Running,
    /// The PC sent END: `Mxt` returned, the program finished.
    Ended,
    /// An alarm stopped the program.
    Alarm,
    /// The alarm was reset but the program has not been restarted.
    Stopped,
}

/// Counters and extremes observed by the core since construction (or [`SimCore::clear_stats`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SimStats {
    /// Datagrams handed to [`SimCore::handle`].
    pub datagrams: u64,
    /// Datagrams that failed to decode (no reply).
    pub malformed: u64,
    /// Valid datagrams received while the program was not running (no reply).
    pub ignored: u64,
    /// Replies produced.
    pub replies: u64,
    /// MOVE packets accepted.
    pub moves: u64,
    /// NULL packets.
    pub nulls: u64,
    /// END packets.
    pub ends: u64,
    /// Largest |increment| between consecutive accepted MOVE commands, per joint (rad).
    pub max_increment_rad: [f64; 6],
    /// Largest gap between consecutive MOVE packets (ns).
    pub max_move_gap_ns: u64,
    /// Alarms raised.
    pub alarms: u64,
    /// Controller cycles integrated (by [`SimCore::cycle`], or by [`SimCore::tick`] /
    /// [`SimCore::handle`] on the immediate path).
    pub cycles: u64,
    /// Strict model: cycles of a streaming program (a MOVE was applied since the program
    /// started, no END since) in which no new datagram had arrived, so the previous command was
    /// reused; the next MOVE then arrives as a jump (docs/reference/melfa.md §1.3).
    pub held: u64,
    /// Strict model: datagrams a newer one replaced before a cycle consumed them (two in one
    /// controller cycle: the older set-point is lost, never applied and never answered).
    pub overwritten: u64,
}

/// Why the simulated controller refused an R3 request (the text follows `QeR` on the port).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum R3Refusal {
    /// An alarm is active: `RSTALRM` first.
    #[error("alarm {0} active: reset it first (RSTALRM)")]
    AlarmActive(u32),
    /// The key switch is in MANUAL: "Mxt cannot run in MANUAL" (docs/reference/melfa.md §3.2).
    #[error("key switch in MANUAL: the Mxt program runs only in AUTOMATIC")]
    Manual,
    /// The program is already running: `STOP` first.
    #[error("the program is already running: STOP it first")]
    ProgramRunning,
    /// The servo is off and the program does not switch it on: `SRVON` first.
    #[error("servo off: switch it on first (SRVON)")]
    ServoOff,
}

impl R3Refusal {
    /// The number after `QeR`: the active alarm for [`R3Refusal::AlarmActive`], else 0.
    pub fn code(&self) -> u32 {
        match self {
            R3Refusal::AlarmActive(c) => *c,
            _ => 0,
        }
    }
}

/// A datagram received and decoded, waiting for the next controller cycle.
#[derive(Debug, Clone, Copy)]
struct Received {
    packet: Packet,
    rx_ns: u64,
}

/// The f32 wire-rounding allowance on the acceleration alarm (rad/s²) per joint: a joint value
/// within ±`max_abs_rad` rounds by at most half an ulp, so the second difference of the sent
/// command moves by at most (1 + 2 + 1) half-ulps = 2 ulp, divided by the cycle². The Mxt filter
/// averages it (weights summing to ≤ 1), so this bounds its output too. At 3.5 ms: 0.078 rad/s²
/// at J1 (ulp 4.8e-7 rad at 4.19 rad), 0.65 % of the 12 rad/s² bound.
pub fn f32_acc_margin_rad_s2(max_abs_rad: f64, cycle_s: f64) -> f64 {
    let x = max_abs_rad.abs() as f32;
    let ulp = f64::from(f32::from_bits(x.to_bits() + 1) - x);
    2.0 * ulp / (cycle_s * cycle_s)
}

/// The simulated controller. See the module documentation.
#[derive(Debug)]
pub struct SimCore {
    cfg: SimConfig,
    chain: Chain,
    cycle_ns: u64,
    dt_s: f64,
    /// Time of the last integrated cycle boundary; `None` until the first call.
    t_ns: Option<u64>,
    state: ProgramState,
    alarm: Option<Alarm>,
    /// Latched raw command (the newest accepted MOVE).
    cmd_q: [f64; 6],
    /// Output of the Mxt filter.
    filt_q: [f64; 6],
    filt_v: [f64; 6],
    filt_a: [f64; 6],
    /// Servo state: where the position loop drives the arm.
    q: [f64; 6],
    /// Measured (encoder) joints: the servo state, held back by contact
    /// ([`super::contact::resolve`]); equal to `q` in free space.
    q_meas: [f64; 6],
    /// Contact force on the tool this cycle, N (noise-free).
    contact_force_n: f64,
    qd: [f64; 6],
    qdd: [f64; 6],
    extra_q: [f64; 2],
    last_packet_ns: u64,
    packet_this_cycle: bool,
    t_count: u16,
    own_ccount: u32,
    outputs: Box<[u64]>,
    inputs: Box<[u64]>,
    wrench: [f64; 6],
    contact_tau_nm: [f64; 6],
    rng: ChaCha8Rng,
    last_move_ns: Option<u64>,
    stats: SimStats,
    /// The newest datagram not yet consumed by a cycle (strict model).
    pending: Option<Received>,
    /// A MOVE was applied since the program (re)started and no END since.
    streaming: bool,
    /// Consecutive held cycles (reset by a consumed datagram).
    held_run: u32,
    /// The acceleration check's own Mxt filter, fed with every MOVE as it arrives (one cycle
    /// per packet: the stream as the PC sent it), `None` until a MOVE seeds it: position, speed.
    sent_filt: Option<([f64; 6], [f64; 6])>,
    /// Servo power (R3 `SRVON`/`SRVOFF`; an H-level alarm switches it off).
    servo_on: bool,
    key_switch: KeySwitch,
    /// [`f32_acc_margin_rad_s2`] per joint for this cycle.
    acc_margin_rad_s2: [f64; 6],
}

fn get_window(bits: &[u64], top: u16) -> u16 {
    let mut v = 0u16;
    for i in 0..16 {
        let b = usize::from(top) + i;
        if (bits[b / 64] >> (b % 64)) & 1 == 1 {
            v |= 1 << i;
        }
    }
    v
}

fn write_window(bits: &mut [u64], top: u16, mask: u16, data: u16) {
    for i in 0..16 {
        if (mask >> i) & 1 == 0 {
            continue;
        }
        let b = usize::from(top) + i;
        if (data >> i) & 1 == 1 {
            bits[b / 64] |= 1 << (b % 64);
        } else {
            bits[b / 64] &= !(1 << (b % 64));
        }
    }
}

impl SimCore {
    /// Build a simulator; the program starts running at the first `cycle`/`handle`/`tick` time.
    pub fn new(cfg: SimConfig) -> Result<SimCore, SimError> {
        cfg.validate()?;
        let mut chain = Chain::rv5as()?;
        chain.set_tool(cfg.tool)?;
        let cycle_ns = u64::try_from(cfg.cycle.as_nanos()).unwrap_or(u64::MAX);
        let q0 = cfg.initial_q_rad;
        let extra = cfg.additional_axes.map(|a| a.unwrap_or(0.0));
        let dt_s = cfg.cycle.as_secs_f64();
        let key_switch = cfg.key_switch;
        let l = cfg.limits;
        let acc_margin_rad_s2 = std::array::from_fn(|i| {
            f32_acc_margin_rad_s2(l.lower_rad[i].abs().max(l.upper_rad[i].abs()), dt_s)
        });
        let mut core = SimCore {
            rng: ChaCha8Rng::seed_from_u64(cfg.contact.seed),
            dt_s,
            cfg,
            chain,
            cycle_ns,
            t_ns: None,
            state: ProgramState::Running,
            alarm: None,
            cmd_q: q0,
            filt_q: q0,
            filt_v: [0.0; 6],
            filt_a: [0.0; 6],
            q: q0,
            q_meas: q0,
            contact_force_n: 0.0,
            qd: [0.0; 6],
            qdd: [0.0; 6],
            extra_q: extra,
            last_packet_ns: 0,
            packet_this_cycle: false,
            t_count: 0,
            own_ccount: 0,
            outputs: vec![0u64; IO_WORDS].into_boxed_slice(),
            inputs: vec![0u64; IO_WORDS].into_boxed_slice(),
            wrench: [0.0; 6],
            contact_tau_nm: [0.0; 6],
            last_move_ns: None,
            stats: SimStats::default(),
            pending: None,
            streaming: false,
            held_run: 0,
            sent_filt: None,
            servo_on: true,
            key_switch,
            acc_margin_rad_s2,
        };
        core.update_contact();
        Ok(core)
    }

    /// The configuration in use.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }

    /// Controller cycle in ns.
    pub fn cycle_ns(&self) -> u64 {
        self.cycle_ns
    }

    /// Simulated time of the last integrated cycle boundary (ns), if started.
    pub fn time_ns(&self) -> Option<u64> {
        self.t_ns
    }

    /// Immediate path: advance the model to `now_ns` in whole controller cycles. Earlier times
    /// are ignored. The strict path advances only by [`SimCore::cycle`].
    pub fn tick(&mut self, now_ns: u64) {
        let Some(mut t) = self.t_ns else {
            self.t_ns = Some(now_ns);
            self.last_packet_ns = now_ns;
            return;
        };
        while now_ns >= t.saturating_add(self.cycle_ns) {
            t += self.cycle_ns;
            self.step(t);
        }
        self.t_ns = Some(t);
    }

    /// The immediate-reply convenience, **not** the strict controller model: integrate whole
    /// cycles up to `now_ns`, then apply the datagram and return the reply at once (`None` when
    /// it is malformed, the program is not running or the MOVE raised an alarm). It never holds
    /// or overwrites; the strict model is [`SimCore::receive`] + [`SimCore::cycle`].
    pub fn handle(&mut self, datagram: &[u8], now_ns: u64) -> Option<[u8; PACKET_LEN]> {
        self.tick(now_ns);
        self.stats.datagrams += 1;
        let Ok(p) = packet::decode(datagram) else {
            self.stats.malformed += 1;
            return None;
        };
        if self.state != ProgramState::Running {
            self.stats.ignored += 1;
            return None;
        }
        self.check_sent_stream(&p);
        if self.state != ProgramState::Running {
            return None;
        }
        if !self.consume(&p, now_ns) {
            return None;
        }
        Some(self.encode_reply(&p))
    }

    /// Strict model: a datagram arrived at `now_ns`. Decoded now (malformed → counted, dropped,
    /// never answered, and it displaces nothing); a valid one becomes the newest for the next
    /// [`SimCore::cycle`]; one still waiting is replaced and counted `overwritten`.
    pub fn receive(&mut self, datagram: &[u8], now_ns: u64) {
        let _ = self.receive_accepted(datagram, now_ns);
    }

    /// [`SimCore::receive`], telling whether the datagram was valid and is now the newest
    /// waiting (a server then takes its sender as the reply address).
    pub fn receive_accepted(&mut self, datagram: &[u8], now_ns: u64) -> bool {
        self.stats.datagrams += 1;
        let Ok(packet) = packet::decode(datagram) else {
            self.stats.malformed += 1;
            return false;
        };
        self.check_sent_stream(&packet);
        let newer = Received {
            packet,
            rx_ns: now_ns,
        };
        if self.pending.replace(newer).is_some() {
            self.stats.overwritten += 1;
        }
        true
    }

    /// Strict model: run one controller cycle at `now_ns` (the caller is the controller's clock:
    /// one call, one cycle of `cfg.cycle`, whatever the wall time since the previous call). Takes
    /// the newest datagram received since the previous cycle, applies it, integrates the cycle
    /// and returns the reply carrying the state of this cycle — for NULL, MOVE and END alike.
    /// `None`: nothing arrived (while streaming the previous command is reused and the cycle
    /// counts `held`), the program is not running, or an alarm stopped it in this cycle.
    pub fn cycle(&mut self, now_ns: u64) -> Option<[u8; PACKET_LEN]> {
        if self.t_ns.is_none() {
            // The program starts with the first cycle: the MXTTOUT clock starts here.
            self.last_packet_ns = now_ns;
        }
        self.t_ns = Some(now_ns);
        let alarms_before = self.stats.alarms;
        let mut answer = None;
        match self.pending.take() {
            Some(r) if self.state == ProgramState::Running => {
                self.held_run = 0;
                if self.consume(&r.packet, r.rx_ns) {
                    answer = Some(r.packet);
                }
            }
            Some(_) => self.stats.ignored += 1,
            None => {
                if self.state == ProgramState::Running && self.streaming {
                    self.stats.held += 1;
                    self.held_run = self.held_run.saturating_add(1);
                }
            }
        }
        self.step(now_ns);
        let p = answer?;
        if self.stats.alarms != alarms_before {
            return None;
        }
        Some(self.encode_reply(&p))
    }

    /// Apply one valid datagram to a running program; `false` when it raised an alarm (no reply).
    fn consume(&mut self, p: &Packet, rx_ns: u64) -> bool {
        self.last_packet_ns = rx_ns;
        self.packet_this_cycle = true;
        match p.command {
            Command::Null => self.stats.nulls += 1,
            Command::Move => {
                self.apply_move(p, rx_ns);
                if self.state != ProgramState::Running {
                    return false;
                }
                self.streaming = true;
            }
            Command::End => {
                self.stats.ends += 1;
                self.state = ProgramState::Ended;
                self.streaming = false;
            }
        }
        if p.send_io_type == IoType::Out {
            write_window(&mut self.outputs, p.bit_top, p.bit_mask, p.io_data);
        }
        true
    }

    fn encode_reply(&mut self, p: &Packet) -> [u8; PACKET_LEN] {
        let reply = self.reply_to(p);
        let mut buf = [0u8; PACKET_LEN];
        packet::encode(&reply, &mut buf);
        self.stats.replies += 1;
        buf
    }

    /// A MOVE was applied since the program (re)started and no END since (strict model).
    pub fn streaming(&self) -> bool {
        self.streaming
    }

    /// Consecutive held cycles up to now (strict model; 0 after a consumed datagram).
    pub fn held_run(&self) -> u32 {
        self.held_run
    }

    /// The datagram waiting for the next cycle is a MOVE.
    pub fn pending_is_move(&self) -> bool {
        self.pending
            .is_some_and(|r| r.packet.command == Command::Move)
    }

    /// The acceleration alarm (9020), judged on the stream the PC sent: every MOVE steps the
    /// check's own copy of the Mxt filter by one cycle as it arrives, so the alarm trips on what
    /// the PC commanded (the site claims the shaper's bound for that stream), not on a cycle the
    /// host's scheduling held or overwrote — those are counted (`held`, `overwritten`) and their
    /// jump still meets the real per-cycle speed limit (9010, docs/reference/melfa.md §1.3). Our
    /// choice, so that a simulator thread late on a shared host does not fault the arm for the
    /// PC: a real controller's cycle is hardware-timed. NULL, END and a non-running program
    /// end the stream; the next MOVE seeds the filter from the physical one.
    fn check_sent_stream(&mut self, p: &Packet) {
        if p.command != Command::Move
            || self.state != ProgramState::Running
            || p.send_type != DataType::Joint
        {
            self.sent_filt = None;
            return;
        }
        let j = p.dat.joint();
        if j.iter().take(6).any(|v| !v.is_finite()) {
            return; // `apply_move` refuses it (9050)
        }
        let dt = self.dt_s;
        let l = &self.cfg.limits;
        if (0..6).any(|i| (f64::from(j[i]) - self.cmd_q[i]).abs() > l.max_vel_rad_s[i] * dt) {
            // A step above the speed limit: `apply_move` raises 9010 when it is consumed.
            return;
        }
        let alpha = if self.cfg.filter_ms > 0.0 {
            1.0 - (-dt / (self.cfg.filter_ms * 1e-3)).exp()
        } else {
            1.0
        };
        let (mut q, mut v) = self.sent_filt.unwrap_or((self.filt_q, self.filt_v));
        let acc_alarm = self.acc_alarm_rad_s2();
        let mut exceeded = None;
        for i in 0..6 {
            let prev = q[i];
            q[i] += alpha * (f64::from(j[i]) - prev);
            let vi = (q[i] - prev) / dt;
            let a = (vi - v[i]) / dt;
            v[i] = vi;
            if let Some(lim) = acc_alarm
                && a.abs() > lim[i]
                && exceeded.is_none()
            {
                exceeded = Some((i, a, lim[i]));
            }
        }
        self.sent_filt = Some((q, v));
        if let Some((i, a, lim)) = exceeded {
            self.sent_filt = None;
            self.raise(
                codes::JOINT_ACCEL_EXCEEDED,
                format!(
                    "J{} acceleration {:.1} rad/s² after the Mxt filter above the limit {:.1} rad/s²",
                    i + 1,
                    a.abs(),
                    lim
                ),
            );
        }
    }

    /// The acceleration alarm level per joint (rad/s²): the configured limit plus the f32
    /// wire-rounding margin of this cycle ([`f32_acc_margin_rad_s2`]); `None` = unchecked.
    pub fn acc_alarm_rad_s2(&self) -> Option<[f64; 6]> {
        let m = self.acc_margin_rad_s2;
        self.cfg
            .acc_limit_rad_s2
            .map(|l| std::array::from_fn(|i| l[i] + m[i]))
    }

    fn apply_move(&mut self, p: &Packet, now_ns: u64) {
        if p.send_type != DataType::Joint {
            self.raise(
                codes::BAD_COMMAND,
                format!(
                    "MOVE with SendType {} in joint mode (Mxt 1,1): command type mismatch",
                    p.send_type.code()
                ),
            );
            return;
        }
        let j = p.dat.joint();
        if j.iter().any(|v| !v.is_finite()) {
            self.raise(
                codes::BAD_COMMAND,
                "MOVE with a non-finite joint value".into(),
            );
            return;
        }
        let new_q: [f64; 6] = std::array::from_fn(|i| f64::from(j[i]));
        let l = self.cfg.limits;
        for (i, &v) in new_q.iter().enumerate() {
            if v < l.lower_rad[i] || v > l.upper_rad[i] {
                self.raise(
                    codes::JOINT_LIMIT,
                    format!(
                        "J{} command {:.5} rad outside the limits [{:.5}, {:.5}] rad",
                        i + 1,
                        v,
                        l.lower_rad[i],
                        l.upper_rad[i]
                    ),
                );
                return;
            }
        }
        for (i, &v) in new_q.iter().enumerate() {
            let step = (v - self.cmd_q[i]).abs();
            let max = l.max_vel_rad_s[i] * self.dt_s;
            if step > max {
                self.raise(
                    codes::JOINT_SPEED_EXCEEDED,
                    format!(
                        "J{} joint speed exceeded: commanded step {:.6} rad in one {:.3} ms cycle \
                         ({:.3} rad/s) above the limit {:.3} rad/s",
                        i + 1,
                        step,
                        self.dt_s * 1e3,
                        step / self.dt_s,
                        l.max_vel_rad_s[i]
                    ),
                );
                return;
            }
        }
        for k in 0..2 {
            if self.cfg.additional_axes[k].is_some()
                && (f64::from(j[6 + k]) - self.extra_q[k]).abs() > ADDITIONAL_AXIS_TOL
            {
                self.raise(
                    codes::ADDITIONAL_AXIS,
                    format!(
                        "J{} (additional axis) commanded {:.4}, current {:.4}: \
                         echo the real value of every existing axis",
                        7 + k,
                        j[6 + k],
                        self.extra_q[k]
                    ),
                );
                return;
            }
        }
        for (i, m) in self.stats.max_increment_rad.iter_mut().enumerate() {
            *m = m.max((new_q[i] - self.cmd_q[i]).abs());
        }
        if let Some(prev) = self.last_move_ns {
            self.stats.max_move_gap_ns =
                self.stats.max_move_gap_ns.max(now_ns.saturating_sub(prev));
        }
        self.last_move_ns = Some(now_ns);
        self.stats.moves += 1;
        self.cmd_q = new_q;
    }

    /// One controller cycle ending at `t_ns`.
    fn step(&mut self, t_ns: u64) {
        self.stats.cycles += 1;
        if self.state == ProgramState::Running {
            if self.cfg.mxttout_ms >= 0 {
                if !self.packet_this_cycle {
                    self.t_count = self.t_count.wrapping_add(1);
                }
                let timeout_ns = (self.cfg.mxttout_ms as u64).saturating_mul(1_000_000);
                let silent_ns = t_ns.saturating_sub(self.last_packet_ns);
                if silent_ns > timeout_ns {
                    self.raise(
                        codes::MXT_TIMEOUT,
                        format!(
                            "Network communication error: no Mxt packet for {:.1} ms (MXTTOUT = {} ms)",
                            silent_ns as f64 * 1e-6,
                            self.cfg.mxttout_ms
                        ),
                    );
                }
            }
            self.packet_this_cycle = false;
        }
        let dt = self.dt_s;
        if self.state == ProgramState::Running {
            let alpha = if self.cfg.filter_ms > 0.0 {
                1.0 - (-dt / (self.cfg.filter_ms * 1e-3)).exp()
            } else {
                1.0
            };
            // The acceleration alarm judges the stream as sent: `check_sent_stream`.
            for i in 0..6 {
                let prev = self.filt_q[i];
                self.filt_q[i] += alpha * (self.cmd_q[i] - prev);
                let v = (self.filt_q[i] - prev) / dt;
                self.filt_a[i] = (v - self.filt_v[i]) / dt;
                self.filt_v[i] = v;
            }
        }
        let h = dt / SUBSTEPS as f64;
        for i in 0..6 {
            let w = self.cfg.servo.natural_freq_rad_s[i];
            let z = self.cfg.servo.damping[i];
            for _ in 0..SUBSTEPS {
                let a = w * w * (self.filt_q[i] - self.q[i]) - 2.0 * z * w * self.qd[i];
                self.qd[i] += a * h;
                self.q[i] += self.qd[i] * h;
                self.qdd[i] = a;
            }
        }
        if self.state == ProgramState::Running
            && let Some(bound) = self.cfg.following_error_rad
            && let Some(i) = (0..6).find(|&i| (self.q_meas[i] - self.filt_q[i]).abs() > bound[i])
        {
            let e = self.q_meas[i] - self.filt_q[i];
            self.raise(
                codes::FOLLOWING_ERROR,
                format!(
                    "J{} following error: encoder {:.5} rad trails the filtered command {:.5} rad \
                     by {:.4} rad, above the bound {:.4} rad",
                    i + 1,
                    self.q_meas[i],
                    self.filt_q[i],
                    e.abs(),
                    bound[i]
                ),
            );
        }
        self.update_contact();
        if self.state == ProgramState::Running
            && let Some(limit) = self.cfg.contact.collision_force_n
            && self.contact_force_n > limit
        {
            self.raise(
                codes::COLLISION,
                format!(
                    "collision detected: contact force {:.1} N above the detection level {:.1} N",
                    self.contact_force_n, limit
                ),
            );
        }
    }

    /// Resolves contact from the servo state: the measured joints, the force, the wrench.
    fn update_contact(&mut self) {
        let (tool_servo, jac_servo) = self.chain.fk_and_jacobian(&self.q);
        let contact = resolve(
            &self.cfg.world,
            &self.cfg.contact,
            &tool_servo.translation.vector,
        );
        let (q_meas, f_base) = match contact {
            Some(c) => {
                // The surface holds the tool point back along its normal; the orientation is
                // kept (one damped least-squares step: the hold-back is sub-millimetre for a
                // position-controlled arm, a few cm at most for a compliant one).
                let back = c.normal * c.held_back_m;
                let twist = Vector6::new(back.x, back.y, back.z, 0.0, 0.0, 0.0);
                let dq = dls_solve(&jac_servo, &twist, 1e-3);
                let q: [f64; 6] = std::array::from_fn(|i| {
                    self.q[i] + if dq[i].is_finite() { dq[i] } else { 0.0 }
                });
                (q, c.normal * c.force_n)
            }
            None => (self.q, Vector3::zeros()),
        };
        self.q_meas = q_meas;
        self.contact_force_n = f_base.norm();
        let (tool, jac) = self.chain.fk_and_jacobian(&self.q_meas);
        let flange = self.chain.fk_flange(&self.q_meas);
        let w = wrench_tool(&self.cfg.contact, &f_base, &tool, &flange, &mut self.rng);
        self.wrench = w;
        let f = Vector6::new(f_base.x, f_base.y, f_base.z, 0.0, 0.0, 0.0);
        let tau = jac.transpose() * f;
        self.contact_tau_nm = std::array::from_fn(|i| tau[i]);
    }

    fn raise(&mut self, code: u32, message: String) {
        self.stats.alarms += 1;
        self.alarm = Some(Alarm { code, message });
        self.state = ProgramState::Alarm;
        self.streaming = false;
        // L-level errors (the attested L6130, melfa.md §4) stop the program and keep the servo
        // on; the simulator-assigned motion alarms are treated as H-level (our choice, the
        // conservative one): the servo goes off and the arm brakes where it is.
        if code != codes::MXT_TIMEOUT {
            self.servo_on = false;
        }
        // The servo brakes where it is: no more motion until reset.
        self.cmd_q = self.q;
        self.filt_q = self.q;
        self.filt_v = [0.0; 6];
        self.filt_a = [0.0; 6];
        self.qd = [0.0; 6];
    }

    fn pose_of(&self, q: &[f64; 6]) -> PoseMm {
        let iso: Isometry3<f64> = self.chain.fk_tool(q);
        let (a, b, c) = iso.rotation.euler_angles();
        let t = iso.translation.vector;
        PoseMm {
            xyz_mm: [(t.x * 1e3) as f32, (t.y * 1e3) as f32, (t.z * 1e3) as f32],
            abc_rad: [a as f32, b as f32, c as f32],
            l: [self.extra_q[0] as f32, self.extra_q[1] as f32],
            sflg1: 0,
            sflg2: 0,
        }
    }

    fn joints8(&self, q: &[f64; 6]) -> [f32; 8] {
        std::array::from_fn(|i| {
            if i < 6 {
                q[i] as f32
            } else {
                self.extra_q[i - 6] as f32
            }
        })
    }

    fn pulses(&self, q: &[f64; 6]) -> [i32; 8] {
        std::array::from_fn(|i| {
            if i < 6 {
                (q[i] * self.cfg.pulses_per_rad[i])
                    .round()
                    .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
            } else {
                0
            }
        })
    }

    fn currents(&self, acc: &[f64; 6], with_contact: bool) -> [i32; 8] {
        std::array::from_fn(|i| {
            if i >= 6 {
                return 0;
            }
            let mut pct = 100.0 * acc[i] / self.cfg.current_acc_at_100pct_rad_s2[i];
            if with_contact {
                pct += 100.0 * self.contact_tau_nm[i] / self.cfg.current_torque_at_100pct_nm[i];
            }
            pct.round().clamp(-1000.0, 1000.0) as i32
        })
    }

    /// The monitor data of type `kind` at the present state.
    pub fn monitor(&self, kind: DataType) -> Payload {
        match kind {
            DataType::Null => Payload::ZERO,
            DataType::Joint => Payload::from_joint(&self.joints8(&self.cmd_q)),
            DataType::FJoint => Payload::from_joint(&self.joints8(&self.filt_q)),
            DataType::FbJoint => Payload::from_joint(&self.joints8(&self.q_meas)),
            DataType::Pose => Payload::from_pose(&self.pose_of(&self.cmd_q)),
            DataType::FPose => Payload::from_pose(&self.pose_of(&self.filt_q)),
            DataType::FbPose => Payload::from_pose(&self.pose_of(&self.q_meas)),
            DataType::Pulse => Payload::from_integers(&self.pulses(&self.cmd_q)),
            DataType::FPulse => Payload::from_integers(&self.pulses(&self.filt_q)),
            DataType::FbPulse => Payload::from_integers(&self.pulses(&self.q_meas)),
            DataType::CmdCur => Payload::from_integers(&self.currents(&self.filt_a, false)),
            DataType::FbkCur => Payload::from_integers(&self.currents(&self.qdd, true)),
        }
    }

    fn reply_to(&mut self, p: &Packet) -> Packet {
        self.own_ccount = self.own_ccount.wrapping_add(1);
        let io_data = match p.recv_io_type {
            IoType::Null => 0,
            IoType::Out => get_window(&self.outputs, p.bit_top),
            IoType::In => get_window(&self.inputs, p.bit_top),
        };
        Packet {
            command: p.command,
            send_type: p.recv_type,
            recv_type: p.recv_type,
            dat: self.monitor(p.recv_type),
            send_io_type: p.recv_io_type,
            recv_io_type: p.recv_io_type,
            bit_top: p.bit_top,
            bit_mask: 0,
            io_data,
            t_count: self.t_count,
            c_count: match self.cfg.ccount {
                CCountMode::Echo => p.c_count,
                CCountMode::Own => self.own_ccount,
            },
            recv_type1: p.recv_type1,
            dat1: self.monitor(p.recv_type1),
            recv_type2: p.recv_type2,
            dat2: self.monitor(p.recv_type2),
            recv_type3: p.recv_type3,
            dat3: self.monitor(p.recv_type3),
        }
    }

    /// Encoder joint positions (rad): the measured arm, held back at a surface in contact.
    pub fn joints(&self) -> [f64; 6] {
        self.q_meas
    }

    /// The servo state (rad): where the position loop drives the arm; deeper than
    /// [`SimCore::joints`] by the following error contact adds.
    pub fn servo_joints(&self) -> [f64; 6] {
        self.q
    }

    /// Contact force on the tool as of the last cycle, N (noise-free).
    pub fn contact_force_n(&self) -> f64 {
        self.contact_force_n
    }

    /// Encoder joint velocities (rad/s).
    pub fn joint_velocities(&self) -> [f64; 6] {
        self.qd
    }

    /// The latched raw command (rad).
    pub fn commanded(&self) -> [f64; 6] {
        self.cmd_q
    }

    /// The command after the Mxt filter (rad).
    pub fn filtered(&self) -> [f64; 6] {
        self.filt_q
    }

    /// The active alarm, if any.
    pub fn alarm(&self) -> Option<Alarm> {
        self.alarm.clone()
    }

    /// Program state.
    pub fn state(&self) -> ProgramState {
        self.state
    }

    /// Contact wrench at the wrist sensor in the tool frame `[fx, fy, fz, tx, ty, tz]`
    /// (N, N·m), with sensor noise, as of the last cycle.
    pub fn wrench_tool(&self) -> [f64; 6] {
        self.wrench
    }

    /// Counters and extremes.
    pub fn stats(&self) -> SimStats {
        self.stats
    }

    /// Forget counters and extremes.
    pub fn clear_stats(&mut self) {
        self.stats = SimStats::default();
    }

    /// `TCount`: cycles without a packet while `MXTTOUT` ≠ −1 (wraps).
    pub fn t_count(&self) -> u16 {
        self.t_count
    }

    /// Output bits `[bit_top, bit_top + 16)`.
    pub fn outputs(&self, bit_top: u16) -> u16 {
        get_window(&self.outputs, bit_top)
    }

    /// Set input bits `[bit_top, bit_top + 16)` (test stimulus).
    pub fn set_inputs(&mut self, bit_top: u16, value: u16) {
        write_window(&mut self.inputs, bit_top, 0xFFFF, value);
    }

    /// Raise an alarm now (fault injection).
    pub fn inject_alarm(&mut self, code: u32, message: &str) {
        self.raise(code, message.to_owned());
    }

    /// Change `MXTTOUT` (ms, −1 = none).
    pub fn set_mxttout_ms(&mut self, mxttout_ms: i64) {
        self.cfg.mxttout_ms = mxttout_ms.max(-1);
    }

    /// Change the acceleration limit of the filtered command (`None` = unchecked).
    pub fn set_acc_limit_rad_s2(&mut self, limit: Option<[f64; 6]>) {
        self.cfg.acc_limit_rad_s2 = limit;
    }

    /// Change the Mxt filter time (ms, clamped to ≥ 0).
    pub fn set_filter_ms(&mut self, filter_ms: f64) {
        if filter_ms.is_finite() {
            self.cfg.filter_ms = filter_ms.max(0.0);
        }
    }

    /// Replace the contact world.
    pub fn set_world(&mut self, world: super::World) {
        self.cfg.world = world;
        self.update_contact();
    }

    /// Clear the alarm (R3 `RSTALRM`; always accepted, a no-op without an alarm). The program
    /// stays stopped and the servo off until [`SimCore::try_run`].
    pub fn reset_alarm(&mut self) {
        if self.state == ProgramState::Alarm {
            self.state = ProgramState::Stopped;
        }
        self.alarm = None;
    }

    /// Stop the program (R3 `STOP`).
    pub fn stop_program(&mut self) {
        if self.state == ProgramState::Running || self.state == ProgramState::Ended {
            self.state = ProgramState::Stopped;
        }
        self.streaming = false;
    }

    /// Servo power is on.
    pub fn servo_on(&self) -> bool {
        self.servo_on
    }

    /// The mode key switch.
    pub fn key_switch(&self) -> KeySwitch {
        self.key_switch
    }

    /// Turn the key switch; MANUAL stops a running program (Mxt cannot run in MANUAL,
    /// docs/reference/melfa.md §3.2).
    pub fn set_key_switch(&mut self, k: KeySwitch) {
        self.key_switch = k;
        if k == KeySwitch::Manual && self.state == ProgramState::Running {
            self.stop_program();
        }
    }

    /// R3 `SRVON`: refused while an alarm is active (our choice: an unreset error keeps the
    /// servo power off, as the RL restart sequence resets before `SRVON`, melfa.md §4).
    pub fn try_servo_on(&mut self) -> Result<(), R3Refusal> {
        if let Some(a) = &self.alarm {
            return Err(R3Refusal::AlarmActive(a.code));
        }
        self.servo_on = true;
        Ok(())
    }

    /// R3 `SRVOFF`: always accepted. A running program cannot move without the servo, so it
    /// stops (our choice; the arm holds where it is).
    pub fn servo_off(&mut self) {
        self.servo_on = false;
        if self.state == ProgramState::Running {
            self.stop_program();
            self.cmd_q = self.q;
            self.filt_q = self.q;
            self.filt_v = [0.0; 6];
            self.filt_a = [0.0; 6];
            self.qd = [0.0; 6];
        }
    }

    /// R3 `RUN`: start the Mxt program again, in the states the model allows
    /// (docs/reference/melfa.md §3.2, §4): no active alarm, key switch in AUTOMATIC, the program
    /// not already running, and the servo on — or switched on by the program's own first line
    /// ([`SimConfig::program_servo_on`]). The command is re-seeded from the encoder position; the
    /// `MXTTOUT` clock and `TCount` restart.
    pub fn try_run(&mut self) -> Result<(), R3Refusal> {
        if let Some(a) = &self.alarm {
            return Err(R3Refusal::AlarmActive(a.code));
        }
        if self.key_switch == KeySwitch::Manual {
            return Err(R3Refusal::Manual);
        }
        if self.state == ProgramState::Running {
            return Err(R3Refusal::ProgramRunning);
        }
        if !self.servo_on {
            if !self.cfg.program_servo_on {
                return Err(R3Refusal::ServoOff);
            }
            self.servo_on = true;
        }
        self.state = ProgramState::Running;
        self.streaming = false;
        self.pending = None;
        self.cmd_q = self.q;
        self.filt_q = self.q;
        self.filt_v = [0.0; 6];
        self.filt_a = [0.0; 6];
        self.t_count = 0;
        self.packet_this_cycle = false;
        self.last_move_ns = None;
        if let Some(t) = self.t_ns {
            self.last_packet_ns = t;
        }
        Ok(())
    }

    /// [`SimCore::try_run`] as a flag (`false` = refused), for callers that only need that.
    pub fn restart(&mut self) -> bool {
        self.try_run().is_ok()
    }

    /// Reset the alarm and restart the program (the in-process equivalent of `RSTALRM` + `RUN`,
    /// under the same preconditions; a program already running is left as it is).
    pub fn try_reset(&mut self) -> Result<(), R3Refusal> {
        self.reset_alarm();
        match self.try_run() {
            Err(R3Refusal::ProgramRunning) => Ok(()),
            r => r,
        }
    }

    /// [`SimCore::try_reset`], ignoring a refusal (inspect [`SimCore::state`] afterwards).
    pub fn reset(&mut self) {
        let _ = self.try_reset();
    }
}

#[cfg(test)]
mod tests {
    //! The fault model, timeouts, servo lag, IO window and malformed input of the pure core.
    use super::*;
    use crate::melfa::packet::{PACKET_LEN, Payload};
    use std::time::Duration;

    const CYCLE_NS: u64 = 3_500_000;

    fn core_with(f: impl FnOnce(&mut SimConfig)) -> SimCore {
        let mut cfg = SimConfig::default();
        f(&mut cfg);
        SimCore::new(cfg).unwrap()
    }

    fn request(command: Command, q: &[f64; 6], c_count: u32) -> [u8; PACKET_LEN] {
        let j: [f32; 8] = std::array::from_fn(|i| if i < 6 { q[i] as f32 } else { 0.0 });
        let p = Packet {
            command,
            send_type: if command == Command::Move {
                DataType::Joint
            } else {
                DataType::Null
            },
            recv_type: DataType::FbJoint,
            dat: Payload::from_joint(&j),
            c_count,
            recv_type1: DataType::FbPose,
            recv_type2: DataType::FJoint,
            recv_type3: DataType::FbkCur,
            ..Packet::null()
        };
        let mut buf = [0u8; PACKET_LEN];
        packet::encode(&p, &mut buf);
        buf
    }

    fn fb_joints(reply: &[u8]) -> [f64; 6] {
        let p = packet::decode(reply).unwrap();
        p.monitor(DataType::FbJoint).unwrap().joint6_rad()
    }

    /// Stream MOVEs to `target` growing `step_rad` per cycle on joint `joint`; returns the
    /// alarm if any.
    fn ramp(core: &mut SimCore, joint: usize, step_rad: f64, cycles: u64) -> Option<Alarm> {
        let mut t = 0;
        let mut q = core.joints();
        core.handle(&request(Command::Null, &q, 0), t)?;
        for k in 0..cycles {
            t += CYCLE_NS;
            q[joint] += step_rad;
            if core
                .handle(&request(Command::Move, &q, k as u32), t)
                .is_none()
            {
                return core.alarm();
            }
        }
        core.alarm()
    }

    #[test]
    fn null_handshake_reports_the_encoder_position_and_echoes_ccount() {
        let mut core = core_with(|_| {});
        let q0 = core.joints();
        let reply = core.handle(&request(Command::Null, &q0, 77), 0).unwrap();
        let p = packet::decode(&reply).unwrap();
        assert_eq!(p.c_count, 77);
        assert_eq!(p.recv_type, DataType::FbJoint);
        assert_eq!(p.send_type, DataType::FbJoint);
        assert_eq!(p.recv_type1, DataType::FbPose);
        for (a, b) in fb_joints(&reply).iter().zip(q0.iter()) {
            assert!((a - b).abs() < 1e-6);
        }
        // FB_POSE is the tool pose by FK, in mm.
        let pose = p.monitor(DataType::FbPose).unwrap().pose().to_si();
        let chain = Chain::rv5as().unwrap();
        let iso = chain.fk_tool(&q0);
        for i in 0..3 {
            assert!((pose.p_m[i] - iso.translation.vector[i]).abs() < 1e-4);
        }
    }

    #[test]
    fn speed_exceed_alarms_just_above_the_threshold_and_not_below() {
        let limit_step = RV_VEL_J2 * CYCLE_NS as f64 * 1e-9;
        let mut below = core_with(|c| c.acc_limit_rad_s2 = None);
        assert_eq!(ramp(&mut below, 1, limit_step * 0.995, 50), None);
        assert_eq!(below.state(), ProgramState::Running);

        let mut above = core_with(|c| c.acc_limit_rad_s2 = None);
        let alarm = ramp(&mut above, 1, limit_step * 1.005, 50).unwrap();
        assert_eq!(alarm.code, codes::JOINT_SPEED_EXCEEDED);
        assert!(alarm.message.contains("J2"), "{}", alarm.message);
        assert_eq!(above.state(), ProgramState::Alarm);
        // Stopped program: no reply, no motion.
        let q = above.joints();
        assert!(
            above
                .handle(&request(Command::Null, &q, 1), 1_000_000_000)
                .is_none()
        );
        for (a, b) in above.joints().iter().zip(q.iter()) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    const RV_VEL_J2: f64 = 2.16421;

    #[test]
    fn acceleration_limit_trips_on_a_velocity_step_through_the_filter() {
        // A velocity step v through a 10 ms first-order filter peaks at α·v/dt at the filter
        // output (α = 1 − e^(−3.5/10) = 0.295): 0.2 rad/s → 16.9 rad/s², above J2's alarm at
        // 2 × 6 rad/s² (+ 0.04 f32 margin) …
        let step = 0.2 * CYCLE_NS as f64 * 1e-9;
        let mut core = core_with(|_| {});
        let alarm = ramp(&mut core, 1, step, 20).unwrap();
        assert_eq!(alarm.code, codes::JOINT_ACCEL_EXCEEDED);
        // … while a 0.1 rad/s step (8.4 rad/s²) stays below it.
        let mut core = core_with(|_| {});
        assert_eq!(ramp(&mut core, 1, 0.1 * CYCLE_NS as f64 * 1e-9, 100), None);
        // And a 100 ms filter smooths even a 1 rad/s step to 9.8 rad/s² (the #27 advice).
        let step = 1.0 * CYCLE_NS as f64 * 1e-9;
        let mut core = core_with(|c| c.filter_ms = 100.0);
        assert_eq!(ramp(&mut core, 1, step, 100), None);
    }

    #[test]
    fn joint_limit_alarms() {
        let mut core = core_with(|c| {
            c.initial_q_rad[4] = 2.09;
            c.acc_limit_rad_s2 = None;
        });
        let alarm = ramp(&mut core, 4, 0.002, 10).unwrap();
        assert_eq!(alarm.code, codes::JOINT_LIMIT);
        assert!(alarm.message.contains("J5"));
    }

    #[test]
    fn mxttout_raises_after_the_timeout_and_minus_one_holds_forever() {
        let mut core = core_with(|c| c.mxttout_ms = 100);
        let q = core.joints();
        core.handle(&request(Command::Null, &q, 0), 0).unwrap();
        core.tick(90_000_000);
        assert_eq!(core.alarm(), None);
        assert!(core.t_count() > 20, "TCount counts silent cycles");
        core.tick(110_000_000);
        assert_eq!(core.alarm().map(|a| a.code), Some(codes::MXT_TIMEOUT));

        let mut hold = core_with(|c| c.mxttout_ms = -1);
        let mut q = hold.joints();
        hold.handle(&request(Command::Null, &q, 0), 0).unwrap();
        q[0] += 0.0003; // small enough for the acceleration check (7 rad/s² after the filter)
        hold.handle(&request(Command::Move, &q, 1), CYCLE_NS)
            .unwrap();
        hold.tick(60_000_000_000); // a minute of silence
        assert_eq!(hold.alarm(), None);
        assert_eq!(hold.t_count(), 0);
        assert!(
            (hold.joints()[0] - q[0]).abs() < 1e-6,
            "servo holds the last command"
        );
        assert!(
            hold.handle(&request(Command::Null, &q, 2), 60_000_000_001)
                .is_some()
        );
    }

    #[test]
    fn mxttout_counts_from_program_start() {
        let mut core = core_with(|c| c.mxttout_ms = 50);
        core.tick(0);
        core.tick(60_000_000);
        assert_eq!(core.alarm().map(|a| a.code), Some(codes::MXT_TIMEOUT));
    }

    #[test]
    fn servo_lag_for_a_step_is_tens_of_ms() {
        // A small step (within one cycle's speed limit) on J1 and J6; time to 50 %.
        let mut core = core_with(|c| c.acc_limit_rad_s2 = None);
        let mut q = core.joints();
        let q0 = q;
        core.handle(&request(Command::Null, &q, 0), 0).unwrap();
        q[0] += 0.005;
        q[5] += 0.005;
        core.handle(&request(Command::Move, &q, 1), 1).unwrap();
        let mut t50 = [None; 6];
        let mut t = 1;
        while t < 500_000_000 {
            t += CYCLE_NS;
            core.handle(&request(Command::Null, &q, 2), t).unwrap();
            for j in [0, 5] {
                if t50[j].is_none() && core.joints()[j] - q0[j] >= 0.0025 {
                    t50[j] = Some(t);
                }
            }
        }
        let ms = |j: usize| t50[j].unwrap() as f64 * 1e-6;
        assert!((30.0..=90.0).contains(&ms(0)), "J1 50 % after {} ms", ms(0));
        assert!((15.0..=60.0).contains(&ms(5)), "J6 50 % after {} ms", ms(5));
        assert!(ms(5) < ms(0), "the wrist is faster than the base");
        // Settles onto the command without overshoot (critical damping).
        assert!((core.joints()[0] - q[0]).abs() < 1e-5);
        assert!(core.joints()[0] <= q[0] + 1e-7);
    }

    #[test]
    fn malformed_datagrams_get_no_reply_and_are_counted() {
        let mut core = core_with(|_| {});
        assert!(core.handle(&[0u8; 10], 0).is_none());
        let mut bad = request(Command::Null, &core.joints(), 0);
        bad[0] = 7; // unknown Command
        assert!(core.handle(&bad, 1).is_none());
        assert!(core.handle(&[0u8; PACKET_LEN + 1], 2).is_none());
        assert_eq!(core.stats().malformed, 3);
        assert_eq!(
            core.state(),
            ProgramState::Running,
            "garbage does not stop the program"
        );
        assert!(
            core.handle(&request(Command::Null, &core.joints(), 0), 3)
                .is_some()
        );
    }

    #[test]
    fn end_stops_the_program_and_reset_restarts_it() {
        let mut core = core_with(|_| {});
        let q = core.joints();
        assert!(core.handle(&request(Command::End, &q, 0), 0).is_some());
        assert_eq!(core.state(), ProgramState::Ended);
        assert!(core.handle(&request(Command::Null, &q, 1), 1).is_none());
        core.reset();
        assert_eq!(core.state(), ProgramState::Running);
        assert!(core.handle(&request(Command::Null, &q, 2), 2).is_some());
    }

    #[test]
    fn restart_is_refused_while_an_alarm_is_active() {
        let mut core = core_with(|_| {});
        core.tick(0);
        core.inject_alarm(codes::INJECTED, "test");
        assert!(!core.restart());
        assert_eq!(core.state(), ProgramState::Alarm);
        core.reset_alarm();
        assert_eq!(core.state(), ProgramState::Stopped);
        assert!(core.restart());
        assert_eq!(core.alarm(), None);
    }

    #[test]
    fn io_window_writes_through_the_mask_and_reads_back() {
        let mut core = core_with(|_| {});
        core.set_inputs(16, 0xA5A5);
        let q = core.joints();
        let mut p = packet::decode(&request(Command::Null, &q, 0)).unwrap();
        p.send_io_type = IoType::Out;
        p.recv_io_type = IoType::Out;
        p.bit_top = 900;
        p.bit_mask = 0x00FF;
        p.io_data = 0xFF02;
        let mut buf = [0u8; PACKET_LEN];
        packet::encode(&p, &mut buf);
        let r = packet::decode(&core.handle(&buf, 0).unwrap()).unwrap();
        assert_eq!(r.io_data, 0x0002, "bits outside the mask are not written");
        assert_eq!(core.outputs(900), 0x0002);
        p.send_io_type = IoType::Null;
        p.recv_io_type = IoType::In;
        p.bit_top = 16;
        packet::encode(&p, &mut buf);
        let r = packet::decode(&core.handle(&buf, 1).unwrap()).unwrap();
        assert_eq!(r.io_data, 0xA5A5);
    }

    #[test]
    fn additional_axis_must_be_echoed() {
        let mut core = core_with(|c| c.additional_axes = [Some(0.3), None]);
        let q = core.joints();
        core.handle(&request(Command::Null, &q, 0), 0).unwrap();
        // `request` sends 0 for j7: the RV-7FL failure of melfa.md §4.
        assert!(
            core.handle(&request(Command::Move, &q, 1), CYCLE_NS)
                .is_none()
        );
        assert_eq!(core.alarm().map(|a| a.code), Some(codes::ADDITIONAL_AXIS));
    }

    #[test]
    fn contact_with_the_table_shows_in_the_wrench() {
        let mut core = core_with(|c| {
            c.contact.force_noise_n = 0.0;
            c.contact.torque_noise_nm = 0.0;
        });
        core.tick(0);
        assert_eq!(core.wrench_tool(), [0.0; 6]);
        let tool_z = Chain::rv5as()
            .unwrap()
            .fk_tool(&core.joints())
            .translation
            .vector
            .z;
        core.set_world(crate::melfa::sim::World {
            table_z_m: Some(tool_z + 0.01),
            boxes: vec![],
        });
        let w = core.wrench_tool();
        let f = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        let k = core.config().contact.effective_stiffness_n_m();
        assert!((f - 0.01 * k).abs() < 1e-6, "{f}");
    }

    #[test]
    fn contact_holds_the_measured_arm_at_the_surface_and_a_hard_hit_is_a_collision() {
        let mut core = core_with(|c| {
            c.contact.force_noise_n = 0.0;
            c.contact.torque_noise_nm = 0.0;
            c.contact.collision_force_n = Some(150.0);
        });
        core.tick(0);
        let chain = Chain::rv5as().unwrap();
        let tool_z = |q: &[f64; 6]| chain.fk_tool(q).translation.vector.z;
        let servo_z = tool_z(&core.servo_joints());
        // The servo pose 2 mm into a table: 95 N, below the collision level.
        let table = servo_z + 0.002;
        core.set_world(crate::melfa::sim::World {
            table_z_m: Some(table),
            boxes: vec![],
        });
        let k_env = core.config().contact.env_stiffness_n_m;
        let f = core.contact_force_n();
        assert!((f - 0.002 * core.config().contact.effective_stiffness_n_m()).abs() < 1e-6);
        // The encoders show the tool F / k_env into the table (1.9 mm), not the servo's 2 mm.
        let depth = table - tool_z(&core.joints());
        assert!((depth - f / k_env).abs() < 2e-5, "{depth} vs {}", f / k_env);
        // The rest, F / k_arm, is how far the surface holds the arm back from its servo.
        let k_arm = core.config().contact.arm_stiffness_n_m;
        let held = tool_z(&core.joints()) - servo_z;
        assert!((held - f / k_arm).abs() < 2e-5, "{held} vs {}", f / k_arm);
        core.tick(core.cycle_ns());
        assert_eq!(core.alarm(), None);
        // 4 mm: 190 N, above it: the collision alarm, the program stops.
        core.set_world(crate::melfa::sim::World {
            table_z_m: Some(servo_z + 0.004),
            boxes: vec![],
        });
        core.tick(2 * core.cycle_ns());
        assert_eq!(core.alarm().map(|a| a.code), Some(codes::COLLISION));
        assert_eq!(core.state(), ProgramState::Alarm);
    }

    // ---- The strict cycle model (receive + cycle on an injected clock) ----

    fn ccount(reply: &[u8]) -> u32 {
        packet::decode(reply).unwrap().c_count
    }

    #[test]
    fn two_datagrams_in_one_cycle_the_newest_is_applied_and_answered_the_older_is_lost() {
        let mut core = core_with(|_| {});
        let mut q = core.joints();
        core.receive(&request(Command::Null, &q, 1), 0);
        assert_eq!(
            ccount(&core.cycle(CYCLE_NS).unwrap()),
            1,
            "NULL answered at the cycle"
        );
        let older = q;
        q[0] += 1e-4;
        let mut newer = older;
        newer[0] += 2e-4;
        core.receive(&request(Command::Move, &q, 2), CYCLE_NS + 100_000);
        core.receive(&request(Command::Move, &newer, 3), CYCLE_NS + 200_000);
        let reply = core.cycle(2 * CYCLE_NS).unwrap();
        assert_eq!(
            ccount(&reply),
            3,
            "the reply answers the newest datagram only"
        );
        assert_eq!(core.stats().overwritten, 1);
        assert_eq!(core.stats().moves, 1, "the older MOVE was never applied");
        assert!((core.commanded()[0] - f64::from(newer[0] as f32)).abs() < 1e-9);
        // Nothing more was received: the next cycle answers nothing.
        assert!(core.cycle(3 * CYCLE_NS).is_none());
        assert_eq!(core.stats().replies, 2);
        assert_eq!(core.stats().cycles, 3);
    }

    #[test]
    fn a_cycle_without_a_datagram_while_streaming_is_held_and_reuses_the_command() {
        let mut core = core_with(|_| {});
        let mut q = core.joints();
        core.receive(&request(Command::Null, &q, 1), 0);
        core.cycle(CYCLE_NS).unwrap();
        // Not streaming yet (only a NULL): an empty cycle is not a held one.
        assert!(core.cycle(2 * CYCLE_NS).is_none());
        assert_eq!(core.stats().held, 0);
        q[0] += 1e-4;
        core.receive(&request(Command::Move, &q, 2), 2 * CYCLE_NS + 1);
        core.cycle(3 * CYCLE_NS).unwrap();
        let cmd = core.commanded();
        assert!(core.cycle(4 * CYCLE_NS).is_none(), "no datagram, no reply");
        assert!(core.cycle(5 * CYCLE_NS).is_none());
        assert_eq!(core.stats().held, 2);
        assert_eq!(core.commanded(), cmd, "the previous command is reused");
        // END ends streaming: later empty cycles are not held.
        core.receive(&request(Command::End, &q, 3), 5 * CYCLE_NS + 1);
        assert!(
            core.cycle(6 * CYCLE_NS).is_some(),
            "END is answered at its cycle"
        );
        assert_eq!(core.state(), ProgramState::Ended);
        core.cycle(7 * CYCLE_NS);
        assert_eq!(core.stats().held, 2);
        assert_eq!(core.stats().overwritten, 0);
    }

    #[test]
    fn a_malformed_datagram_is_counted_never_answered_and_displaces_nothing() {
        let mut core = core_with(|_| {});
        let q = core.joints();
        core.receive(&request(Command::Null, &q, 5), 0);
        core.receive(&[0u8; 10], 1);
        let mut bad = request(Command::Null, &q, 6);
        bad[0] = 7;
        core.receive(&bad, 2);
        assert_eq!(ccount(&core.cycle(CYCLE_NS).unwrap()), 5);
        assert_eq!(core.stats().malformed, 2);
        assert_eq!(core.stats().overwritten, 0);
        core.receive(&[0u8; PACKET_LEN + 1], CYCLE_NS + 1);
        assert!(core.cycle(2 * CYCLE_NS).is_none());
        assert_eq!(core.stats().malformed, 3);
    }

    #[test]
    fn a_held_cycle_at_speed_arrives_as_a_jump_the_controller_alarms_on() {
        // docs/reference/melfa.md §1.3: no command buffer — a cycle missed by the PC reuses the
        // command and the next one jumps. At the driver's 90 % speed clamp the jump is 1.8× the
        // per-cycle speed limit.
        let mut core = core_with(|c| c.acc_limit_rad_s2 = None);
        let mut q = core.joints();
        let step = 0.9 * RV_VEL_J2 * CYCLE_NS as f64 * 1e-9;
        let mut t = 0;
        core.receive(&request(Command::Null, &q, 0), t);
        for k in 1..=20u32 {
            t += CYCLE_NS;
            assert!(core.cycle(t).is_some(), "cycle {k}");
            q[1] += step;
            core.receive(&request(Command::Move, &q, k), t + 1_000_000);
        }
        t += CYCLE_NS;
        core.cycle(t).unwrap();
        // The PC misses this cycle, then sends the next set-point.
        t += CYCLE_NS;
        assert!(core.cycle(t).is_none());
        assert_eq!(core.stats().held, 1);
        q[1] += 2.0 * step;
        core.receive(&request(Command::Move, &q, 99), t + 1_000_000);
        assert!(core.cycle(t + CYCLE_NS).is_none());
        assert_eq!(
            core.alarm().map(|a| a.code),
            Some(codes::JOINT_SPEED_EXCEEDED)
        );
    }

    /// A PC sending on its own timer every `pc_ns` to a controller cycling every `ctl_ns`, both
    /// on one injected clock; datagrams arrive 100 µs after they are sent.
    fn pc_timer_against_controller(pc_ns: u64, ctl_cfg: Duration, cycles: u64) -> SimStats {
        let mut core = core_with(|c| {
            c.cycle = ctl_cfg;
            c.acc_limit_rad_s2 = None;
        });
        let ctl_ns = core.cycle_ns();
        let q = core.joints();
        let mut next_send = 0u64;
        let mut c = 0;
        for k in 1..=cycles {
            let t = k * ctl_ns;
            while next_send + 100_000 <= t {
                c += 1;
                let cmd = if c == 1 { Command::Null } else { Command::Move };
                core.receive(&request(cmd, &q, c), next_send + 100_000);
                next_send += pc_ns;
            }
            core.cycle(t);
        }
        core.stats()
    }

    #[test]
    fn a_3_5_ms_pc_timer_against_a_32_9_ms_controller_overwrites_and_the_reverse_holds() {
        // The cycle mismatch on an injected clock: 32/9 ms (melfa.md §1.2, the possible
        // real CR800 value) against a 3.5 ms PC timer: the PC sends 1.59 % more datagrams than
        // the controller has cycles, so about 16 in 1000 cycles are overwritten.
        let ctl = Duration::from_nanos(3_555_556);
        let s = pc_timer_against_controller(3_500_000, ctl, 1000);
        assert_eq!(s.cycles, 1000);
        assert!((14..=18).contains(&s.overwritten), "{s:?}");
        assert_eq!(s.held, 0, "{s:?}");
        // A PC timer at 32/9 ms against a 3.5 ms controller: cycles without a datagram.
        let s = pc_timer_against_controller(3_555_556, Duration::from_nanos(3_500_000), 1000);
        assert!((14..=18).contains(&s.held), "{s:?}");
        assert_eq!(s.overwritten, 0, "{s:?}");
        // Matched periods: neither.
        let s = pc_timer_against_controller(3_555_556, ctl, 1000);
        assert_eq!((s.held, s.overwritten), (0, 0), "{s:?}");
    }

    // ---- Thresholds ----

    #[test]
    fn the_f32_rounding_margin_is_a_fraction_of_a_percent_at_3_5_ms() {
        let core = core_with(|_| {});
        let alarm = core.acc_alarm_rad_s2().unwrap();
        let l = crate::melfa::RV5AS_LIMITS;
        for (i, (al, a)) in alarm.iter().zip(l.max_acc_rad_s2.iter()).enumerate() {
            let margin = al - 2.0 * a;
            assert!(margin > 0.0 && margin < 0.01 * 2.0 * a, "J{}", i + 1);
        }
        // J1: 2 ulp(4.19 rad as f32) / (3.5 ms)² = 2 · 4.77e-7 / 1.225e-5 = 0.078 rad/s².
        assert!((f32_acc_margin_rad_s2(4.18879, 0.0035) - 0.0779).abs() < 1e-3);
    }

    /// Drive the strict core with the driver's own step shaper (default bounds: 90 % speed,
    /// 2 × MoveIt acceleration) at one datagram per controller cycle; returns the largest
    /// |filtered acceleration| / alarm level and |following error| / analytic lag at the speed
    /// reached, over all joints, and the alarm if any.
    fn shaped_reversal(cfg: impl FnOnce(&mut SimConfig)) -> (f64, f64, Option<Alarm>) {
        use crate::melfa::shaper::{ShaperLimits, StepShaper};
        let mut core = core_with(cfg);
        let l = crate::melfa::RV5AS_LIMITS;
        let cyc = core.cycle_ns();
        let dt = cyc as f64 * 1e-9;
        let lim = ShaperLimits::new(
            l.max_vel_rad_s.map(|v| 0.9 * v * dt),
            &l.max_acc_rad_s2.map(|a| 2.0 * a),
            dt,
        );
        let q0 = core.joints();
        // Far targets, then the opposite ones while at full speed (J5 stays: its range from
        // the home pose is too short for a full-speed reversal; J6 covers its speed class).
        let reach = [1.2, 1.2, 1.0, 2.5, 0.0, 3.0];
        let out: [f64; 6] = std::array::from_fn(|i| q0[i] + reach[i]);
        let back: [f64; 6] = std::array::from_fn(|i| q0[i] - reach[i].min(1.2));
        let mut shaper = StepShaper::default();
        let mut sent = q0;
        let mut t = 0;
        core.receive(&request(Command::Null, &q0, 0), t);
        let (mut acc_ratio, mut lag_ratio) = (0.0f64, 0.0f64);
        let alarm = core.acc_alarm_rad_s2().unwrap();
        let w = core.config().servo.natural_freq_rad_s;
        let mut prev_f = core.filtered();
        let mut prev_v = [0.0; 6];
        let mut v_peak = [0.0f64; 6];
        for k in 1..=900u32 {
            t += cyc;
            if core.cycle(t).is_none() {
                return (acc_ratio, lag_ratio, core.alarm());
            }
            let f = core.filtered();
            let qm = core.joints();
            for i in 0..6 {
                let v = (f[i] - prev_f[i]) / dt;
                acc_ratio = acc_ratio.max(((v - prev_v[i]) / dt).abs() / alarm[i]);
                prev_v[i] = v;
                // |e| ≤ 2/ωn · (the largest speed so far), see `servo_lag_bound_rad`.
                v_peak[i] = v_peak[i].max(v.abs());
                if v_peak[i] > 0.5 * l.max_vel_rad_s[i] {
                    lag_ratio = lag_ratio.max((qm[i] - f[i]).abs() / (2.0 / w[i] * v_peak[i]));
                }
            }
            prev_f = f;
            let target = if k < 120 { out } else { back };
            let (q, _) = shaper.step(&sent, Some(&target), true, &lim);
            let wire: [f64; 6] = std::array::from_fn(|i| f64::from(q[i] as f32));
            shaper.sent(&sent, &wire);
            sent = wire;
            core.receive(&request(Command::Move, &wire, k), t + 1_000_000);
        }
        (acc_ratio, lag_ratio, core.alarm())
    }

    #[test]
    fn a_shaper_limited_full_speed_reversal_passes_every_check() {
        let (acc, lag, alarm) = shaped_reversal(|_| {});
        assert_eq!(alarm, None);
        assert!(
            acc > 0.9 && acc <= 1.0,
            "reaches the bound, never above: {acc}"
        );
        // The servo's lag at speed reaches the analytic 2/ωn · v (within 2 %), so the
        // following-error bound at 1.5 × that at full speed leaves a healthy servo a margin.
        assert!(lag > 0.9 && lag < 1.02, "lag / (2 v_peak/ωn) = {lag}");
    }

    #[test]
    fn the_acceleration_alarm_is_no_more_lenient_than_the_shaper() {
        // The same reversal against an alarm 5 % below the shaper's bound trips: the alarm sits
        // at the bound, not at a comfortable multiple of it.
        let (_, _, alarm) = shaped_reversal(|c| {
            c.acc_limit_rad_s2 = Some(crate::melfa::RV5AS_LIMITS.max_acc_rad_s2.map(|a| 1.9 * a));
        });
        assert_eq!(alarm.map(|a| a.code), Some(codes::JOINT_ACCEL_EXCEEDED));
    }

    #[test]
    fn a_servo_that_lags_beyond_the_bound_raises_the_following_error() {
        // A servo at half the modelled bandwidth (a heavier load than the model's) lags twice
        // as much: 2/17.5 s × 1.95 rad/s = 0.22 rad at J1, above the 0.186 rad bound.
        let (_, _, alarm) = shaped_reversal(|c| c.servo.natural_freq_rad_s[0] = 17.5);
        let alarm = alarm.unwrap();
        assert_eq!(alarm.code, codes::FOLLOWING_ERROR);
        assert!(alarm.message.contains("J1"), "{}", alarm.message);
        // Without the check the same run has no alarm at all.
        let (_, _, alarm) = shaped_reversal(|c| {
            c.servo.natural_freq_rad_s[0] = 17.5;
            c.following_error_rad = None;
        });
        assert_eq!(alarm, None);
    }

    #[test]
    fn the_shaped_reversal_also_passes_at_a_32_9_ms_cycle() {
        // The shaper's bounds scale with the cycle it is given; the controller's period is the
        // one the site measures and configures (docs/CONTRACT.md §6.4).
        let (acc, lag, alarm) = shaped_reversal(|c| c.cycle = Duration::from_nanos(3_555_556));
        assert_eq!(alarm, None, "{acc} {lag}");
        let mut core = core_with(|c| c.cycle = Duration::from_nanos(3_555_556));
        let margin = core.acc_alarm_rad_s2().unwrap()[0] - 12.0;
        assert!(margin > 0.0 && margin < 0.08, "{margin}");
        // 32/9 ms streaming at its own period: every cycle consumes exactly one datagram.
        let q = core.joints();
        let c = core.cycle_ns();
        core.receive(&request(Command::Null, &q, 0), 0);
        for k in 1..=100u64 {
            assert!(core.cycle(k * c).is_some());
            core.receive(&request(Command::Move, &q, k as u32), k * c + 1);
        }
        assert_eq!((core.stats().held, core.stats().overwritten), (0, 0));
    }

    // ---- R3 preconditions ----

    #[test]
    fn run_and_servo_on_are_refused_until_the_alarm_is_reset() {
        let mut core = core_with(|c| c.program_servo_on = false);
        core.cycle(0);
        core.inject_alarm(codes::INJECTED, "test");
        assert!(!core.servo_on(), "an H-level alarm switches the servo off");
        assert_eq!(core.try_run(), Err(R3Refusal::AlarmActive(codes::INJECTED)));
        assert_eq!(
            core.try_servo_on(),
            Err(R3Refusal::AlarmActive(codes::INJECTED))
        );
        core.reset_alarm();
        assert_eq!(core.state(), ProgramState::Stopped);
        // A program without a servo-on line needs SRVON first.
        assert_eq!(core.try_run(), Err(R3Refusal::ServoOff));
        assert_eq!(core.try_servo_on(), Ok(()));
        assert_eq!(core.try_run(), Ok(()));
        assert_eq!(core.state(), ProgramState::Running);
        // Already running: refused, nothing re-seeded.
        assert_eq!(core.try_run(), Err(R3Refusal::ProgramRunning));
    }

    #[test]
    fn a_program_that_switches_the_servo_on_itself_runs_after_rstalrm() {
        let mut core = core_with(|_| {});
        core.cycle(0);
        core.inject_alarm(codes::INJECTED, "test");
        core.reset_alarm();
        assert!(!core.servo_on());
        assert_eq!(core.try_run(), Ok(()));
        assert!(core.servo_on());
    }

    #[test]
    fn the_mxt_timeout_keeps_the_servo_on_and_manual_refuses_run() {
        let mut core = core_with(|c| c.mxttout_ms = 10);
        core.cycle(0);
        for k in 1..=5 {
            core.cycle(k * CYCLE_NS);
        }
        assert_eq!(core.alarm().map(|a| a.code), Some(codes::MXT_TIMEOUT));
        assert!(core.servo_on(), "L6130 is an L-level error");
        core.reset_alarm();
        core.set_key_switch(KeySwitch::Manual);
        assert_eq!(core.try_run(), Err(R3Refusal::Manual));
        core.set_key_switch(KeySwitch::Automatic);
        assert_eq!(core.try_run(), Ok(()));
        // Turning the key to MANUAL stops a running program; SRVOFF does too.
        core.set_key_switch(KeySwitch::Manual);
        assert_eq!(core.state(), ProgramState::Stopped);
        core.set_key_switch(KeySwitch::Automatic);
        assert_eq!(core.try_run(), Ok(()));
        core.servo_off();
        assert_eq!(core.state(), ProgramState::Stopped);
    }
}
