//! MELFA real-time external control ("Mxt") for the CR800-D: codec, driver thread, simulator.
//!
//! - [`packet`]: the 196-byte packet codec, pure; the only place wire units (mm, f32) are converted.
//! - [`driver`]: the UDP driver on its own named thread `melfa-rt`: NULL handshake, one MOVE in
//!   joint mode per *controller* cycle (paced by its replies), link watchdog, END on shutdown;
//!   its decisions live in the pure core [`driver::Streamer`]. Input is a latest-value
//!   [`driver::CommandCell`]; output is bounded newest-wins queues of [`driver::Feedback`] and
//!   [`driver::DriverEvent`].
//! - [`sim`]: the controller simulator: a pure [`sim::SimCore`] with injected time (offline
//!   evaluation, faster than real time) and a thin UDP/TCP server ([`sim::SimServer`]).
//! - [`r3`]: the R3 text protocol (TCP 10001) subset for error text, alarm reset and program
//!   restart; blocking, never on the cycle path.
//! - [`stats`]: lock-free counters and the send-period histogram.
//! - `rt`: the only `unsafe` code (clock, absolute sleep, SCHED_FIFO, mlockall).
//!
//! Owns everything that speaks the Mxt wire. Must never run on a tokio task, and its per-cycle
//! path must never allocate, await, block on a lock or log.
//!
//! - [`shaper`]: the per-joint step shaper (speed and acceleration bounds, coast), pure.
//!
//! Safety invariant of the driver: it never invents motion and never steps velocity. Each cycle
//! it sends the newest command through the [`shaper`]: the increment relative to the last
//! command *sent* is bounded per joint to `max_step_rad` (default 90 % of the speed limit ×
//! cycle) and its change to `max_acc_rad_s2 · cycle²`; a cycle without a fresh command coasts
//! down at that deceleration instead of stopping dead. Nothing depends on elapsed wall time, so
//! a stall of the PC never turns into a catch-up jump.

pub mod driver;
#[cfg(test)]
mod link_tests;
pub mod packet;
pub mod r3;
pub mod realtime;
mod rt;
pub mod shaper;
pub mod sim;
pub mod stats;

pub use rt::{mono_now_ns, set_thread_nice};

use crate::kinematics::JointLimits;

/// CR800-D Mxt control period (docs/reference/melfa.md §1.2: "approx. 3.5 ms").
pub const CYCLE_CR800_NS: u64 = 3_500_000;
/// CR750/CR751 (and CR800 with user mechanical) period, 64/9 ms ≈ 7.11 ms.
pub const CYCLE_CR750_NS: u64 = 7_111_111;
/// Default controller UDP port for Mxt.
pub const MXT_PORT: u16 = 10_000;
/// Default R3 text-protocol TCP port.
pub const R3_PORT: u16 = 10_001;

/// RV-5AS limits as published in Mitsubishi's URDF / MoveIt config (docs/reference/melfa.md §5.1).
/// The same numbers as `assets/rv5as.urdf` (a test checks they agree with the kinematics chain);
/// kept here so that driver and simulator defaults need no fallible URDF parse.
/// J6's 6.28318 rad/s is the published figure (360 °/s), not a rounded 2π.
#[allow(clippy::approx_constant)]
pub const RV5AS_LIMITS: JointLimits = JointLimits {
    lower_rad: [-4.18879, -2.58309, -2.61799, -3.49066, -2.0944, -3.49066],
    upper_rad: [4.18879, 2.58309, 2.61799, 3.49066, 2.0944, 3.49066],
    max_vel_rad_s: [2.16421, 2.16421, 2.16421, 3.4383, 6.21337, 6.28318],
    max_acc_rad_s2: [6.0, 6.0, 6.0, 9.0, 18.0, 18.0],
};

/// A controller alarm (error) as the simulator raises it and the driver reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Alarm {
    /// Error number (the pendant shows it with an H/L/C level prefix, e.g. L6130).
    pub code: u32,
    /// Human-readable text.
    pub message: String,
}

impl std::fmt::Display for Alarm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.code, self.message)
    }
}

#[cfg(test)]
mod tests {
    //! The limit table agrees with the embedded URDF.
    use super::*;
    use crate::kinematics::Chain;

    #[test]
    fn rv5as_limits_match_the_kinematics_chain() {
        let chain = Chain::rv5as().expect("embedded URDF parses");
        let l = chain.limits();
        for i in 0..6 {
            assert!(
                (l.lower_rad[i] - RV5AS_LIMITS.lower_rad[i]).abs() < 1e-9,
                "J{}",
                i + 1
            );
            assert!(
                (l.upper_rad[i] - RV5AS_LIMITS.upper_rad[i]).abs() < 1e-9,
                "J{}",
                i + 1
            );
            assert!((l.max_vel_rad_s[i] - RV5AS_LIMITS.max_vel_rad_s[i]).abs() < 1e-9);
            assert!((l.max_acc_rad_s2[i] - RV5AS_LIMITS.max_acc_rad_s2[i]).abs() < 1e-9);
        }
    }
}
