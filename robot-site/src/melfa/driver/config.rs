//! Driver configuration, its validation, and the driver's errors.
//!
//! Owns: [`DriverConfig`] (the only place it is validated), [`HandIo`], [`DriverError`].
//! Must never: be consulted for validity anywhere else.

use super::super::packet::IoType;
use super::super::r3::R3Error;
use super::super::realtime::RtPolicy;
use super::super::{CYCLE_CR800_NS, R3_PORT, RV5AS_LIMITS};
use std::io;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::time::Duration;
use thiserror::Error;

/// The gripper's IO window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HandIo {
    /// First bit of the window (hand outputs are 900–907 on CR800).
    pub bit_top: u16,
    /// Which bits the driver may write (default 0x00FF = 900–907).
    pub bit_mask: u16,
    /// What to read back in the window: outputs (default, confirms the hand command) or inputs.
    pub readback: IoType,
}

impl Default for HandIo {
    fn default() -> Self {
        HandIo {
            bit_top: 900,
            bit_mask: 0x00FF,
            readback: IoType::Out,
        }
    }
}

/// How the driver paces its MOVE packets (docs/CONTRACT.md §6.4; see [`super::cycle`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Pacing {
    /// Send the next MOVE on the controller's reply to the previous one, with a deadline
    /// fallback: the controller's clock is the master, one MOVE per controller cycle whatever
    /// its period.
    #[default]
    Reply,
    /// A PC timer every `cycle`, replies never trigger a send (the former mode; the benchmark's
    /// baseline). Against a controller whose period differs, cycles are held or overwritten.
    Timer,
}

/// Driver configuration. Build with [`DriverConfig::new`], adjust, then [`Driver::start`]
/// validates it.
#[derive(Debug, Clone, PartialEq)]
pub struct DriverConfig {
    /// Controller Mxt address (default port 10000).
    pub robot_addr: SocketAddr,
    /// Local bind address (default: unspecified address, ephemeral port).
    pub local_addr: SocketAddr,
    /// Send pacing (default [`Pacing::Reply`]).
    pub pacing: Pacing,
    /// Control period: 3.5 ms for CR800-D, 7.11 ms for CR750 or CR800 with user mechanical.
    /// (the expected controller period: bounds the shaper's per-cycle steps, and paces the
    /// deadline fallback until the controller's real period has been measured).
    pub cycle: Duration,
    /// NULL packets tried during a handshake.
    pub handshake_retries: u32,
    /// Wait for a reply per handshake try.
    pub handshake_timeout: Duration,
    /// Gripper IO window.
    pub hand_io: HandIo,
    /// Joint speed limits (rad/s), used to validate `max_step_rad`.
    pub speed_limit_rad_s: [f64; 6],
    /// Largest per-cycle increment per joint relative to the last command sent (rad).
    pub max_step_rad: [f64; 6],
    /// Largest joint acceleration of the sent command (rad/s²), enforced by the step shaper
    /// relative to the increment sent the cycle before. Default twice the published MoveIt
    /// limits: above the pipeline's own 0.9× (so a healthy pipeline passes untouched), well
    /// below what trips the controller.
    pub max_acc_rad_s2: [f64; 6],
    /// Apply the step clamp and the acceleration shaping. Only tests that must provoke a
    /// controller alarm switch it off.
    pub clamp_steps: bool,
    /// Send intervals longer than this count as stalls (`long_intervals`); default cycle × 10/7
    /// (5 ms at 3.5 ms), where the controller has surely run a cycle without a fresh command.
    pub stall_threshold: Duration,
    /// Consecutive missed replies that declare the link lost (20 × 3.5 ms = 70 ms).
    pub link_lost_after: u32,
    /// Consecutive missed replies after which the driver stops following set-points and coasts
    /// the arm down at `max_acc_rad_s2` (docs/reference/melfa.md §4: never stop at speed). Default
    /// 2: one missed reply on a loaded PC is usually a late one (it is drained next cycle); two in
    /// a row mean the replies stopped. When replies resume, set-points are followed again.
    pub coast_after_missed: u32,
    /// SCHED_FIFO + mlockall on the driver thread ([`RtPolicy`]; a refusal warns, never fails).
    pub realtime: RtPolicy,
    /// SCHED_FIFO priority (1–99).
    pub rt_priority: i32,
    /// R3 text-protocol address for error text and reset (default controller IP, port 10001).
    pub r3_addr: Option<SocketAddr>,
    /// Timeout of each R3 operation.
    pub r3_timeout: Duration,
    /// Controller program restarted by [`DriverHandle::reset_controller`].
    pub program_name: String,
    /// F/T monitor address (port unconfirmed; `None` = no wrench in feedback).
    pub ft_addr: Option<SocketAddr>,
    /// Capacity of the feedback queue (newest wins).
    pub feedback_capacity: usize,
    /// Capacity of the event queue (newest wins).
    pub event_capacity: usize,
}

impl DriverConfig {
    /// Defaults for an RV-5AS on a CR800-D at `robot_addr`.
    pub fn new(robot_addr: SocketAddr) -> Self {
        let cycle = Duration::from_nanos(CYCLE_CR800_NS);
        let speed = RV5AS_LIMITS.max_vel_rad_s;
        let local_ip = match robot_addr.ip() {
            IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::UNSPECIFIED),
            IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::UNSPECIFIED),
        };
        DriverConfig {
            robot_addr,
            local_addr: SocketAddr::new(local_ip, 0),
            pacing: Pacing::default(),
            cycle,
            handshake_retries: 50,
            handshake_timeout: Duration::from_millis(20),
            hand_io: HandIo::default(),
            speed_limit_rad_s: speed,
            max_step_rad: Self::default_max_step_rad(cycle, &speed),
            max_acc_rad_s2: RV5AS_LIMITS.max_acc_rad_s2.map(|a| 2.0 * a),
            clamp_steps: true,
            stall_threshold: cycle * 10 / 7,
            link_lost_after: 20,
            coast_after_missed: 2,
            realtime: RtPolicy::Off,
            rt_priority: 80,
            r3_addr: Some(SocketAddr::new(robot_addr.ip(), R3_PORT)),
            r3_timeout: Duration::from_millis(300),
            program_name: "TELEOP".to_owned(),
            ft_addr: None,
            feedback_capacity: 64,
            event_capacity: 64,
        }
    }

    /// 90 % of `speed_limit × cycle` per joint.
    pub fn default_max_step_rad(cycle: Duration, speed_limit_rad_s: &[f64; 6]) -> [f64; 6] {
        speed_limit_rad_s.map(|v| 0.9 * v * cycle.as_secs_f64())
    }

    /// Change the cycle and rescale `max_step_rad` and `stall_threshold` to their defaults.
    pub fn with_cycle(mut self, cycle: Duration) -> Self {
        self.cycle = cycle;
        self.stall_threshold = cycle * 10 / 7;
        self.max_step_rad = Self::default_max_step_rad(cycle, &self.speed_limit_rad_s);
        self
    }

    /// Check every field; the only place driver configuration is validated.
    pub fn validate(&self) -> Result<(), DriverError> {
        let bad = |field: &'static str, reason: String| Err(DriverError::Config { field, reason });
        if self.cycle < Duration::from_micros(500) || self.cycle > Duration::from_millis(50) {
            return bad("cycle", format!("{:?} outside 0.5..=50 ms", self.cycle));
        }
        if self.handshake_retries == 0 || self.handshake_timeout.is_zero() {
            return bad(
                "handshake",
                "retries and timeout must be positive".to_owned(),
            );
        }
        if self.stall_threshold <= self.cycle {
            return bad(
                "stall_threshold",
                "must be longer than the cycle".to_owned(),
            );
        }
        if self.link_lost_after == 0 {
            return bad("link_lost_after", "must be at least 1".to_owned());
        }
        if self.coast_after_missed == 0 || self.coast_after_missed > self.link_lost_after {
            return bad(
                "coast_after_missed",
                format!(
                    "{} outside 1..=link_lost_after ({})",
                    self.coast_after_missed, self.link_lost_after
                ),
            );
        }
        if !(1..=99).contains(&self.rt_priority) {
            return bad(
                "rt_priority",
                format!("{} outside 1..=99", self.rt_priority),
            );
        }
        if self.feedback_capacity == 0 || self.event_capacity == 0 {
            return bad("capacity", "queue capacities must be at least 1".to_owned());
        }
        let dt_s = self.cycle.as_secs_f64();
        for i in 0..6 {
            let v = self.speed_limit_rad_s[i];
            if !(v.is_finite() && v > 0.0) {
                return bad("speed_limit_rad_s", format!("J{}: {v} is not > 0", i + 1));
            }
            let a = self.max_acc_rad_s2[i];
            if !(a.is_finite() && a > 0.0) {
                return bad("max_acc_rad_s2", format!("J{}: {a} is not > 0", i + 1));
            }
            let s = self.max_step_rad[i];
            if !(s.is_finite() && s > 0.0) {
                return bad("max_step_rad", format!("J{}: {s} is not > 0", i + 1));
            }
            if self.clamp_steps && s > v * dt_s * (1.0 + 1e-9) {
                return bad(
                    "max_step_rad",
                    format!(
                        "J{}: {s} rad per cycle exceeds the speed limit {v} rad/s × {dt_s} s; \
                         the controller would raise a speed-exceed alarm",
                        i + 1
                    ),
                );
            }
        }
        if self.program_name.is_empty()
            || !self.program_name.chars().all(|c| c.is_ascii_alphanumeric())
        {
            return bad(
                "program_name",
                "must be non-empty ASCII alphanumerics".to_owned(),
            );
        }
        Ok(())
    }
}

/// Errors of the driver (start-up, reset, shutdown; never per cycle).
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum DriverError {
    /// A configuration value is out of range.
    #[error("invalid driver configuration: {field}: {reason}")]
    Config {
        /// Field name.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The UDP socket could not be set up.
    #[error("Mxt socket ({what}) for {addr}: {source}")]
    Socket {
        /// The failing step.
        what: &'static str,
        /// Robot address.
        addr: SocketAddr,
        /// OS error.
        #[source]
        source: io::Error,
    },
    /// The NULL handshake got no reply.
    #[error(
        "no reply from the MELFA controller at {robot_addr} after {attempts} NULL packets \
         ({timeout_ms} ms each). Check: the controller IP and UDP port ({robot_addr}); that the \
         controller program opens this PC's address, `Open \"ENET:{local_ip}\" As #1`; that the \
         key switch is AUTOMATIC (Mxt does not run in MANUAL) and no pendant holds control; and \
         that the Mxt program (TELEOP.prg) is running"
    )]
    NoReply {
        /// Robot address.
        robot_addr: SocketAddr,
        /// The local address the controller must be told.
        local_ip: IpAddr,
        /// Packets sent.
        attempts: u32,
        /// Wait per packet (ms).
        timeout_ms: u64,
    },
    /// The driver thread could not be spawned.
    #[error("spawning the melfa-rt thread: {0}")]
    Spawn(#[source] io::Error),
    /// An R3 operation failed.
    #[error(transparent)]
    R3(#[from] R3Error),
    /// No R3 address configured.
    #[error("no R3 address configured: reset the alarm on the pendant and restart the program")]
    NoR3,
    /// The driver thread panicked (END was attempted).
    #[error("the melfa-rt thread panicked; END was sent on the way out")]
    Panicked,
}

pub(super) fn duration_ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}
