//! Supervisor vocabulary: hold and fault reasons, the fixed-size [`PipelineEvent`], and the
//! joint-space [`Brake`] that takes the arm smoothly to rest in `holding` / `estop`.
//!
//! The transitions themselves (docs/CONTRACT.md §6.1) live in [`crate::pipeline::Pipeline`], which
//! owns the state; this module owns what they emit and how a hold decelerates.
//! Must never: allocate (events are `Copy`, codes are `&'static str`), log, or read a clock.
//!
//! ```text
//!   idle ──engaged cmd, new epoch──▶ engaged ──clutch-out / timeout / hold(..) / force──▶ holding
//!    ▲                                 ▲  │ new epoch: re-anchor                              │
//!    │                                 └──┴──────────── engaged cmd, new epoch ◀─────────────┤
//!    │                                                                                at rest ▼
//!   reset ◀── fault(..) / estop() from any state                          stopped ──new epoch──▶ engaged
//! ```
//! `estop` wins over `fault`: `estop()` in `fault` enters `estop`, a fault in `estop` stays
//! `estop` (and the reset re-seeds from the encoders).

use teleop_protocol::messages::{EventKind, SiteState};

use crate::kinematics::{JointLimits, Joints};

/// Why the pipeline holds. [`HoldReason::code`] is stable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// The operator released the clutch (`engaged = false`).
    ClutchOut,
    /// No accepted command for `hold_after`.
    CommandTimeout,
    /// The operator's liveliness token disappeared (site watchdog).
    LivelinessLost,
    /// One-way latency p95 above 500 ms (site watchdog, [`super::latency::speed_scale`]).
    LatencyHigh,
    /// `|F|` above `max_force`.
    ForceLimit,
    /// Lease released or revoked (site).
    LeaseLost,
    /// The wrench stopped arriving while engaged: force monitoring is blind (site watchdog).
    WrenchStale,
    /// The controller's replies stopped (no encoder reading for
    /// [`FEEDBACK_STALE_AFTER_CYCLES`] cycles): the driver coasts, so the pipeline must not
    /// keep stepping on stale feedback and run ahead of the arm (site watchdog).
    FeedbackStale,
    /// The process is stopping (SIGINT/SIGTERM, shutdown request): brake to rest, then END.
    Shutdown,
    /// Any other external request.
    External,
}

/// Consecutive control cycles without an encoder reading after which an engaged pipeline holds
/// ([`HoldReason::FeedbackStale`]). One more than the driver's default `coast_after_missed` (2),
/// which already coasts: one cycle without a reading is ordinary phase jitter between the two
/// threads (the next cycle then sees two).
pub const FEEDBACK_STALE_AFTER_CYCLES: u32 = 3;

impl HoldReason {
    /// Stable machine-readable code.
    pub fn code(self) -> &'static str {
        match self {
            HoldReason::ClutchOut => "clutch_out",
            HoldReason::CommandTimeout => "command_timeout",
            HoldReason::LivelinessLost => "liveliness_lost",
            HoldReason::LatencyHigh => "latency_high",
            HoldReason::ForceLimit => "force_limit",
            HoldReason::LeaseLost => "lease_lost",
            HoldReason::WrenchStale => "wrench_stale",
            HoldReason::FeedbackStale => "feedback_stale",
            HoldReason::Shutdown => "shutdown",
            HoldReason::External => "hold_requested",
        }
    }
}

/// Why the pipeline faulted (entered from outside). [`FaultReason::code`] is stable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FaultReason {
    /// The controller raised an alarm (number as on the pendant).
    ControllerAlarm {
        /// Alarm number.
        number: u32,
    },
    /// No controller reply for too long (docs/CONTRACT.md §6.2: 20 cycles).
    LinkLost,
    /// The measured joints were non-finite or outside the limits.
    BadFeedback,
    /// Anything else the site considers a fault.
    Other,
}

impl FaultReason {
    /// Stable machine-readable code.
    pub fn code(self) -> &'static str {
        match self {
            FaultReason::ControllerAlarm { .. } => "controller_alarm",
            FaultReason::LinkLost => "link_lost",
            FaultReason::BadFeedback => "bad_feedback",
            FaultReason::Other => "fault",
        }
    }
}

/// Why the arm is slowed or stopped at the edge of what it can do (`SiteStatus.limit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EdgeLimit {
    /// Manipulability falling: near a singularity.
    Singularity,
    /// The target is out of the arm's reach.
    Reach,
    /// A joint at its limit margin.
    JointLimit,
    /// The configured workspace box.
    Workspace,
    /// Continuing would change the IK branch (elbow, wrist or shoulder).
    Branch,
}

impl EdgeLimit {
    /// Stable machine-readable code.
    pub fn code(self) -> &'static str {
        match self {
            EdgeLimit::Singularity => "singularity",
            EdgeLimit::Reach => "reach",
            EdgeLimit::JointLimit => "joint_limit",
            EdgeLimit::Workspace => "workspace",
            EdgeLimit::Branch => "branch",
        }
    }
}

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventCode {
    /// Clutch-in: a new epoch started from idle / holding / stopped; the anchor was captured.
    Engaged,
    /// A new epoch while engaged (clutch-out never seen): re-anchored from the measured pose.
    Reanchored,
    /// Entered `holding`.
    Hold(HoldReason),
    /// `holding` reached rest: `stopped`.
    Stopped,
    /// Entered `fault`.
    Fault(FaultReason),
    /// Entered `estop`.
    Estop,
    /// `fault` / `estop` cleared: `idle`.
    Reset,
    /// An epoch's first engaged command was far from its origin: refused, the epoch ended
    /// (docs/CONTRACT.md §6.1). The state does not change.
    EpochNotAtOrigin,
}

impl EventCode {
    /// Stable machine-readable code (the `SiteEvent.code` field).
    pub fn as_str(self) -> &'static str {
        match self {
            EventCode::Engaged => "engaged",
            EventCode::Reanchored => "reanchored",
            EventCode::Hold(r) => r.code(),
            EventCode::Stopped => "stopped",
            EventCode::Fault(f) => f.code(),
            EventCode::Estop => "estop",
            EventCode::Reset => "reset",
            EventCode::EpochNotAtOrigin => "epoch_not_at_origin",
        }
    }

    /// The `SiteEvent.kind` this maps to.
    pub fn kind(self) -> EventKind {
        match self {
            EventCode::Engaged | EventCode::Reanchored | EventCode::Stopped => EventKind::State,
            EventCode::Hold(HoldReason::ClutchOut) => EventKind::State,
            EventCode::Hold(HoldReason::LeaseLost) => EventKind::Lease,
            EventCode::Hold(_) | EventCode::EpochNotAtOrigin => EventKind::Watchdog,
            EventCode::Fault(_) => EventKind::Fault,
            EventCode::Estop => EventKind::Estop,
            EventCode::Reset => EventKind::Reset,
        }
    }
}

/// One transition or trip: fixed-size, `Copy`, no allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PipelineEvent {
    /// What happened.
    pub code: EventCode,
    /// State after the event.
    pub state: SiteState,
    /// Site monotonic time of the event, ns.
    pub t_ns: u64,
}

/// Jerk-limited joint-space stop along the current joint velocity direction.
///
/// The increment per cycle is `d_k = σ_k · d₀` (`d₀` the last increment sent when the hold
/// began, `σ₀ = 1`), so the stop is a straight line in joint space (tangent to the path in
/// Cartesian space). With `A = min_i(f_a·a_max,i·T²/|d₀,i|)` (the largest `|Δσ|` per cycle that
/// keeps every joint under `f_a × its acceleration limit`) and `J = A·T/t_ramp`:
///
/// `α* = −min(A, √(2·J·σ))`, `α ← α + clamp(α* − α, −J, J)`, `σ ← max(0, σ + α)`.
///
/// So the deceleration ramps in over `t_ramp` (bounded jerk), stays ≤ `f_a·a_max` on every
/// joint, eases out as `σ → 0`, and `|d_k| ≤ |d₀|` as long as the arm was not accelerating.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Brake {
    d0: Joints,
    sigma: f64,
    alpha: f64,
    a_lim: f64,
    j_lim: f64,
}

impl Brake {
    /// Starts braking from the last increment `d_last` (and the one before, for the current
    /// acceleration). `dt_s` is the nominal cycle.
    pub fn start(
        d_last: &Joints,
        d_before: &Joints,
        limits: &JointLimits,
        acc_frac: f64,
        ramp_s: f64,
        dt_s: f64,
    ) -> Brake {
        let mut a_lim = f64::INFINITY;
        let mut norm2 = 0.0;
        let mut dot = 0.0;
        for i in 0..6 {
            let d = d_last[i].abs();
            if d > 1e-15 {
                a_lim = a_lim.min(acc_frac * limits.max_acc_rad_s2[i] * dt_s * dt_s / d);
            }
            norm2 += d_last[i] * d_last[i];
            dot += (d_last[i] - d_before[i]) * d_last[i];
        }
        if !a_lim.is_finite() || norm2 <= 0.0 {
            return Brake {
                d0: [0.0; 6],
                sigma: 0.0,
                alpha: 0.0,
                a_lim: 0.0,
                j_lim: 0.0,
            };
        }
        let j_lim = if ramp_s > dt_s {
            a_lim * dt_s / ramp_s
        } else {
            a_lim
        };
        Brake {
            d0: *d_last,
            sigma: 1.0,
            alpha: (dot / norm2).clamp(-a_lim, a_lim),
            a_lim,
            j_lim,
        }
    }

    /// At rest (the next increments are all zero).
    pub fn at_rest(&self) -> bool {
        self.sigma <= 0.0
    }

    /// The joint increment for this cycle.
    pub fn next_increment(&mut self) -> Joints {
        if self.sigma <= 0.0 {
            return [0.0; 6];
        }
        let target = -(self.a_lim.min((2.0 * self.j_lim * self.sigma).sqrt()));
        self.alpha += (target - self.alpha).clamp(-self.j_lim, self.j_lim);
        self.sigma = (self.sigma + self.alpha).max(0.0);
        self.d0.map(|d| d * self.sigma)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::melfa::RV5AS_LIMITS;

    #[test]
    fn brake_stops_within_acceleration_limits_and_never_speeds_up() {
        let l = RV5AS_LIMITS;
        let dt = 0.0035;
        // Cruising at 80 % of every joint's speed limit.
        let d: Joints = std::array::from_fn(|i| 0.8 * l.max_vel_rad_s[i] * dt);
        let mut b = Brake::start(&d, &d, &l, 0.8, 0.03, dt);
        let mut prev = d;
        let mut cycles = 0;
        while !b.at_rest() {
            let n = b.next_increment();
            for i in 0..6 {
                let acc = (n[i] - prev[i]) / (dt * dt);
                assert!(
                    acc.abs() <= 0.8 * l.max_acc_rad_s2[i] * (1.0 + 1e-9),
                    "J{i} {acc}"
                );
                assert!(n[i].abs() <= d[i].abs() + 1e-15);
            }
            prev = n;
            cycles += 1;
            assert!(cycles < 2000, "brake never finished");
        }
        // 0.8·v / (0.8·a) = v/a ≈ 0.36 s for J1 plus the ramp: between 0.3 and 0.6 s.
        let t = cycles as f64 * dt;
        assert!((0.3..0.6).contains(&t), "{t}");
        assert_eq!(b.next_increment(), [0.0; 6]);
    }

    #[test]
    fn brake_from_rest_is_at_rest() {
        let b = Brake::start(&[0.0; 6], &[0.0; 6], &RV5AS_LIMITS, 0.8, 0.03, 0.0035);
        assert!(b.at_rest());
    }

    #[test]
    fn event_codes_are_stable() {
        assert_eq!(
            EventCode::Hold(HoldReason::CommandTimeout).as_str(),
            "command_timeout"
        );
        assert_eq!(
            EventCode::Hold(HoldReason::ForceLimit).as_str(),
            "force_limit"
        );
        assert_eq!(
            EventCode::Fault(FaultReason::LinkLost).as_str(),
            "link_lost"
        );
        assert_eq!(
            EventCode::Hold(HoldReason::LatencyHigh).kind(),
            EventKind::Watchdog
        );
    }
}
