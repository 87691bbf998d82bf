//! The Mxt UDP driver: one named `std::thread` (`melfa-rt`) that owns the controller socket.
//!
//! Owns: the NULL handshake, the per-cycle MOVE exchange in joint mode, the step clamp, the link
//! watchdog, END on shutdown, and the lock-free hand-over to the rest of the site
//! ([`CommandCell`] in; newest-wins queues of [`Feedback`] and [`DriverEvent`] out; atomic
//! counters and the send-period histogram).
//!
//! Must never, on the per-cycle path: allocate, await, take a lock, log, or compute a motion
//! increment from elapsed time. The one exception is deliberate and off the cycle path: when the
//! link is declared lost, streaming has already stopped, and the thread then asks the R3 port
//! (TCP, blocking, with a timeout) for the controller's error text.
//!
//! Layout (one seam per file): `config` (configuration, validation, errors), `cycle` (the pure
//! per-cycle core [`Streamer`]: packets, shaping, pacing, the missed / coast / link-lost state
//! machine, the period estimate; `now_ns` injected, no I/O — what the offline evaluation drives
//! against the simulator core), `thread` (the `melfa-rt` shell: socket, waits, clock, hand-over),
//! `handle` ([`DriverHandle`] and the shared lock-free state).
//!
//! Cycle (docs/CONTRACT.md §6.4; details and the timing argument in `cycle`): the controller's
//! clock is the master. With [`Pacing::Reply`] (default) the thread waits for a datagram or the
//! core's deadline; each reply is decoded into [`Feedback`], feeds the period estimate, and makes
//! the next MOVE due; the newest command is shaped relative to the last command *sent* (speed bound
//! `max_step_rad`, acceleration bound `max_acc_rad_s2`, coast when no fresh command came: see
//! [`super::shaper`]) and sent in joint mode, echoing j7/j8, with the hand IO window. No reply
//! by 1.5 periods after the previous send counts `missed` and sends anyway (then every period),
//! never two MOVEs in one controller cycle. From `coast_after_missed` consecutive misses on,
//! set-points are no longer followed and the command coasts to rest at the acceleration bound
//! (never keep going at speed on stale feedback, never stop dead — docs/reference/melfa.md §4);
//! `link_lost_after` consecutive misses raise [`DriverEvent::LinkLost`], finish that coast, and
//! stop streaming until [`DriverHandle::reconnect`] repeats the handshake. END only at rest.
//! [`Pacing::Timer`] (a PC timer every `cycle`) is kept as the benchmark's baseline. The
//! measured controller period is published for status and `check`
//! ([`DriverHandle::cycle_ms_measured`], a warning once past 2 % off `cycle`).
//!
//! The F/T monitor (when configured) is polled once per cycle; each [`Feedback`] carries the
//! newest sample with the monotonic time it arrived, so the consumer can judge its age.

mod config;
mod cycle;
#[cfg(test)]
mod cycle_tests;
mod handle;
mod thread;

pub use config::{DriverConfig, DriverError, HandIo, Pacing};
pub use cycle::{
    DeadlineOutcome, Feedback, JointCommand, PeriodEstimator, ReplyOutcome, Streamer, clamp_step,
};
pub use handle::{CommandCell, DriverEvent, DriverHandle, LinkState};

use super::stats::{DriverCounters, Histogram};
use config::duration_ns;
use crossbeam_queue::ArrayQueue;
use handle::Shared;
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64};
use thread::Rt;

/// Entry point.
#[derive(Debug)]
pub struct Driver;

impl Driver {
    /// Validate `cfg`, open the socket, do the NULL handshake on the calling thread (seeding the
    /// command from encoder feedback), then start the `melfa-rt` thread streaming MOVE packets
    /// that hold the encoder position until a command is published.
    pub fn start(cfg: DriverConfig) -> Result<DriverHandle, DriverError> {
        cfg.validate()?;
        let addr = cfg.robot_addr;
        let sock_err = |what| move |source| DriverError::Socket { what, addr, source };
        let sock = UdpSocket::bind(cfg.local_addr).map_err(sock_err("bind"))?;
        sock.connect(addr).map_err(sock_err("connect"))?;
        sock.set_nonblocking(true)
            .map_err(sock_err("set_nonblocking"))?;
        let local_addr = sock.local_addr().map_err(sock_err("local_addr"))?;
        let ft_sock = match cfg.ft_addr {
            Some(ft) => {
                let s = UdpSocket::bind(cfg.local_addr).map_err(sock_err("bind F/T"))?;
                s.connect(ft).map_err(sock_err("connect F/T"))?;
                s.set_nonblocking(true)
                    .map_err(sock_err("set_nonblocking F/T"))?;
                Some(s)
            }
            None => None,
        };
        let counters = Arc::new(DriverCounters::default());
        let shared = Arc::new(Shared {
            cell: CommandCell::default(),
            feedback: ArrayQueue::new(cfg.feedback_capacity),
            events: ArrayQueue::new(cfg.event_capacity),
            counters: counters.clone(),
            period: Histogram::new(),
            state: AtomicU8::new(LinkState::Streaming.code()),
            stop: AtomicBool::new(false),
            reconnect: AtomicBool::new(false),
            stall_ns: AtomicU64::new(0),
            last_send_mono_ns: AtomicU64::new(0),
            cycle_measured_ns: AtomicU64::new(0),
            cycle_warned: AtomicBool::new(false),
        });
        let mut rt_state = Rt {
            sock,
            ft_sock,
            core: Streamer::new(&cfg, counters),
            stall_ns: duration_ns(cfg.stall_threshold),
            cfg: cfg.clone(),
            shared: shared.clone(),
            last_send_ns: None,
            rx: [0; 512],
        };
        rt_state.handshake()?;
        let initial_q_rad = rt_state.core.last_sent_q();
        let thread = std::thread::Builder::new()
            .name("melfa-rt".to_owned())
            .spawn(move || rt_state.run())
            .map_err(DriverError::Spawn)?;
        Ok(DriverHandle {
            shared,
            thread: Some(thread),
            cfg,
            initial_q_rad,
            local_addr,
        })
    }
}

#[cfg(test)]
mod tests {
    //! Pure parts of the driver: the step clamp and configuration validation.
    use super::*;
    use crate::melfa::RV5AS_LIMITS;
    use crate::melfa::packet::{self, Command, DataType};
    use std::net::SocketAddr;
    use std::time::Duration;

    #[test]
    fn clamp_limits_each_joint_relative_to_the_last_sent() {
        let last = [0.0, 1.0, -1.0, 0.0, 0.0, 0.0];
        let target = [0.5, 1.001, -2.0, 0.0, -0.002, 0.0];
        let max = [0.01, 0.01, 0.01, 0.01, 0.001, 0.01];
        let (q, clamped) = clamp_step(&last, &target, &max);
        assert!(clamped);
        assert_eq!(q, [0.01, 1.001, -1.01, 0.0, -0.001, 0.0]);
        let (q, clamped) = clamp_step(&last, &last, &max);
        assert!(!clamped);
        assert_eq!(q, last);
    }

    #[test]
    fn default_step_is_ninety_percent_of_the_speed_limit() {
        let cfg = DriverConfig::new(SocketAddr::from(([192, 168, 0, 20], 10_000)));
        for i in 0..6 {
            let limit = RV5AS_LIMITS.max_vel_rad_s[i] * 0.0035;
            assert!((cfg.max_step_rad[i] - 0.9 * limit).abs() < 1e-12);
        }
        assert!(cfg.validate().is_ok());
        let cr750 = cfg
            .clone()
            .with_cycle(Duration::from_nanos(super::super::CYCLE_CR750_NS));
        assert!(cr750.max_step_rad[0] > 2.0 * cfg.max_step_rad[0]);
        assert!(cr750.validate().is_ok());
    }

    #[test]
    fn validation_rejects_unsafe_or_nonsense_values() {
        let base = DriverConfig::new(SocketAddr::from(([127, 0, 0, 1], 10_000)));
        let mut c = base.clone();
        c.max_step_rad[2] = 0.02; // above 2.16 rad/s × 3.5 ms
        assert!(matches!(
            c.validate(),
            Err(DriverError::Config {
                field: "max_step_rad",
                ..
            })
        ));
        c.clamp_steps = false;
        assert!(
            c.validate().is_ok(),
            "an unclamped driver is allowed (tests, eval)"
        );
        let mut c = base.clone();
        c.max_step_rad[0] = f64::NAN;
        assert!(c.validate().is_err());
        let mut c = base.clone();
        c.cycle = Duration::from_micros(10);
        assert!(c.validate().is_err());
        let mut c = base.clone();
        c.link_lost_after = 0;
        assert!(c.validate().is_err());
        let mut c = base;
        c.program_name = "TELE OP".to_owned();
        assert!(c.validate().is_err());
    }

    #[test]
    fn no_reply_error_names_what_to_check() {
        // Nothing listens on this port.
        let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = silent.local_addr().unwrap();
        let mut cfg = DriverConfig::new(addr);
        cfg.handshake_retries = 3;
        cfg.handshake_timeout = Duration::from_millis(5);
        cfg.r3_addr = None;
        let err = Driver::start(cfg).unwrap_err();
        let text = err.to_string();
        assert!(
            matches!(err, DriverError::NoReply { attempts: 3, .. }),
            "{text}"
        );
        for needle in [
            "ENET:127.0.0.1",
            "AUTOMATIC",
            "Mxt program",
            &addr.to_string(),
        ] {
            assert!(text.contains(needle), "`{needle}` missing from: {text}");
        }
        // The handshake did send its NULL packets.
        let mut buf = [0u8; 512];
        silent.set_nonblocking(true).unwrap();
        let (n, _) = silent.recv_from(&mut buf).unwrap();
        let p = packet::decode(&buf[..n]).unwrap();
        assert_eq!(p.command, Command::Null);
        assert_eq!(p.send_type, DataType::Null);
        assert_eq!(p.recv_type, DataType::FbJoint);
    }
}
