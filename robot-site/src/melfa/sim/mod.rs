//! Controller simulator speaking the Mxt UDP protocol (docs/reference/melfa.md §8).
//!
//! - [`SimCore`] (`core.rs`): the pure model — Mxt filter, heavy-arm servo dynamics, fault model,
//!   IO window, F/T contact. Time is injected (`now_ns` arguments); it never reads a clock or
//!   touches a socket, so the offline evaluator runs it faster than real time.
//! - [`contact`]: the world and the wrench formula.
//! - [`SimServer`] (`server.rs`): a thin server around a shared core — the Mxt UDP port, the
//!   controller's own cycle clock (a thread on absolute deadlines, optional drift), the R3 TCP
//!   text port for state/reset, and a UDP F/T monitor port — with network fault injection.
//!
//! The strict model (docs/CONTRACT.md §6.4, docs/reference/melfa.md §1.1–§1.3): datagrams are only
//! *received* between cycles; at each of its cycles the controller takes the newest one, applies it
//! and replies with the state of that cycle; a cycle without one reuses the previous command
//! (`held`), a datagram replaced before a cycle took it is lost (`overwritten`).
//!
//! Fault thresholds, one model: where the real CR800-D value is known it is used (joint limits,
//! the per-cycle speed limit, melfa.md §5.1); where it is unknown the alarm sits at the bound the
//! site itself claims to respect (the driver's step shaper: 2 × the MoveIt accelerations) plus
//! only the f32 wire rounding, never a comfortable multiple of it.
//!
//! Must never: send unsolicited Mxt datagrams, reply to a datagram that is not exactly one valid
//! packet, reply outside a controller cycle (strict model), or move after an alarm until reset.

pub mod contact;
pub mod core;
pub mod server;

pub use contact::{Aabb, ContactParams, SimSection, World};
pub use core::{ProgramState, R3Refusal, SimCore, SimStats};
pub use server::{
    CycleClock, NetFaults, SimCounters, SimHandle, SimServer, SimServerConfig, drifted_period_ns,
    r3_respond,
};

use crate::kinematics::{JointLimits, KinematicsError};
use nalgebra::Isometry3;
use std::time::Duration;

/// Alarm numbers raised by the simulator.
///
/// The real controller's numbers for these conditions are **not confirmed** (melfa.md §9); only
/// L6130 "Network communication error" is attested in Mxt use, and it is used here for the Mxt
/// timeout (an inference: it was seen when packets did not get through). The 9xxx numbers are
/// simulator-assigned; match on the constants, never on the digits.
pub mod codes {
    /// Commanded per-packet joint increment above the joint speed limit × cycle.
    pub const JOINT_SPEED_EXCEEDED: u32 = 9010;
    /// Joint acceleration of the filtered command above the configured limit.
    pub const JOINT_ACCEL_EXCEEDED: u32 = 9020;
    /// Commanded joint position outside the software limits.
    pub const JOINT_LIMIT: u32 = 9030;
    /// An additional axis that exists was commanded with a value other than its current one.
    pub const ADDITIONAL_AXIS: u32 = 9040;
    /// MOVE with a `SendType` that does not match the Mxt mode, or non-finite values.
    pub const BAD_COMMAND: u32 = 9050;
    /// Following error: |encoder − filtered command| above the per-joint bound
    /// ([`super::SimConfig::following_error_rad`]); the real controller's "excessive deviation"
    /// number is not in the reference (melfa.md §9), so this one is simulator-assigned.
    pub const FOLLOWING_ERROR: u32 = 9060;
    /// No packet within `MXTTOUT` (L6130, see the module note).
    pub const MXT_TIMEOUT: u32 = 6130;
    /// Contact force above the collision detection level
    /// ([`super::ContactParams::collision_force_n`]); simulator-assigned, the real collision
    /// alarm's number and level are not in the reference (docs/CONTACT.md).
    pub const COLLISION: u32 = 9070;
    /// Raised on request by a test ([`super::SimCore::inject_alarm`]).
    pub const INJECTED: u32 = 9099;
}

/// How the reply's `CCount` is filled (which one the real controller does is unconfirmed, §9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CCountMode {
    /// Echo the PC's counter.
    #[default]
    Echo,
    /// The controller's own reply counter.
    Own,
}

/// Position of the controller's mode key switch (docs/reference/melfa.md §3.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum KeySwitch {
    /// AUTOMATIC: programs (and so `Mxt`) may run.
    #[default]
    Automatic,
    /// MANUAL / teach: "Mxt cannot run in MANUAL" (tork-a/melfa_robot#28): `RUN` is refused and
    /// turning the switch stops a running program.
    Manual,
}

/// The lag of a servo of [`ServoParams`] following any command whose speed stays within
/// `v_max_rad_s` (rad). For ζ ≥ 1 the error kernel of the loop, `(s + 2ζωn)/(s² + 2ζωn s + ωn²)`
/// from velocity to error, is non-negative with integral `2ζ/ωn`, so `|e| ≤ 2ζ/ωn · v_max` for
/// every speed profile (a critically damped loop: 2/ωn · v_max, e.g. 2/35 s × 2.164 rad/s =
/// 0.124 rad at J1–J3). For ζ < 1 the kernel rings; the bound is scaled by the (our choice,
/// conservative) factor 1/ζ.
pub fn servo_lag_bound_rad(servo: &ServoParams, v_max_rad_s: &[f64; 6]) -> [f64; 6] {
    std::array::from_fn(|i| {
        let (w, z) = (servo.natural_freq_rad_s[i], servo.damping[i]);
        let ring = if z < 1.0 { 1.0 / z } else { 1.0 };
        2.0 * z / w * v_max_rad_s[i] * ring
    })
}

/// Following-error alarm bound over the worst lag of the modelled servo at full speed (our
/// choice): 1.5 leaves room for the discrete integration and the Mxt filter's transients (a
/// full-speed reversal through the driver's shaper measures 0.96 × the analytic lag, see the core
/// tests), while a joint
/// that trails its command by half as much again as the servo ever does at full speed is not
/// following (blocked, collided, overloaded). The real "excessive deviation" threshold of a
/// CR800-D is unpublished (melfa.md §9); 1.5 × 0.124 rad = 0.19 rad (10.6°) at J1–J3.
pub const FOLLOWING_ERROR_MARGIN: f64 = 1.5;

/// Second-order servo model per joint: `q̈ = ωn²(r − q) − 2ζωn q̇`, `r` the filtered command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoParams {
    /// Natural frequency ωn (rad/s) per joint.
    pub natural_freq_rad_s: [f64; 6],
    /// Damping ratio ζ per joint.
    pub damping: [f64; 6],
}

impl Default for ServoParams {
    /// Critically damped (no overshoot: a precision position servo), ωn = 35 rad/s for the
    /// heavy base axes J1–J3, 45 for J4, 60 for the wrist. A critically damped loop follows a
    /// ramp with a lag of 2/ωn: 57 ms at the base axes and 33–44 ms at the wrist, plus the
    /// Mxt filter time — "tens of ms", the latency of heavy industrial arms the paper
    /// describes. A step reaches 50 % after ≈1.68/ωn ≈ 48 ms (+ filter) at J1–J3.
    fn default() -> Self {
        ServoParams {
            natural_freq_rad_s: [35.0, 35.0, 35.0, 45.0, 60.0, 60.0],
            damping: [1.0; 6],
        }
    }
}

/// Configuration of [`SimCore`].
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Controller cycle (3.5 ms for CR800-D).
    pub cycle: Duration,
    /// Mxt filter time (ms), the third argument of `Mxt`; modelled as a first-order low-pass
    /// with time constant `filter_ms`; 0 = no filter.
    pub filter_ms: f64,
    /// Servo dynamics.
    pub servo: ServoParams,
    /// Joint position and speed limits (speed limit × cycle is the per-packet increment limit).
    pub limits: JointLimits,
    /// Acceleration limit of the *filtered* command (rad/s²); `None` disables the check. The
    /// core alarms above this plus the f32 wire-rounding margin of the cycle
    /// ([`super::SimCore::acc_alarm_rad_s2`]), never above it otherwise.
    pub acc_limit_rad_s2: Option<[f64; 6]>,
    /// Following-error bound per joint (rad): |encoder − filtered command| above it while the
    /// program runs raises [`codes::FOLLOWING_ERROR`]; `None` disables the check.
    pub following_error_rad: Option<[f64; 6]>,
    /// The Mxt program's first line switches the servo on (MEAP's program does, melfa.md §3.1):
    /// `RUN` then powers a servo that an alarm or `SRVOFF` switched off. `false`: a program
    /// without it (TORK's), `RUN` needs `SRVON` first.
    pub program_servo_on: bool,
    /// Mode key switch at power-up (melfa.md §3.2).
    pub key_switch: KeySwitch,
    /// `MXTTOUT` in ms: −1 = hold the last command forever; otherwise alarm after that many ms
    /// without a packet, counted from the program start.
    pub mxttout_ms: i64,
    /// Joint position at power-up (rad).
    pub initial_q_rad: [f64; 6],
    /// Additional axes j7/j8: `Some(position)` when the axis exists.
    pub additional_axes: [Option<f64>; 2],
    /// How `CCount` is filled in replies.
    pub ccount: CCountMode,
    /// Encoder pulses per joint radian for the PULSE views (simulator value, not the real one).
    pub pulses_per_rad: [f64; 6],
    /// Joint acceleration (rad/s²) that reads as 100 % current.
    pub current_acc_at_100pct_rad_s2: [f64; 6],
    /// Joint torque (N·m) from contact that reads as 100 % current.
    pub current_torque_at_100pct_nm: [f64; 6],
    /// Tool (TCP) offset from the flange.
    pub tool: Isometry3<f64>,
    /// The environment for the F/T model.
    pub world: World,
    /// Contact stiffness and noise.
    pub contact: ContactParams,
}

impl Default for SimConfig {
    fn default() -> Self {
        let l = crate::melfa::RV5AS_LIMITS;
        SimConfig {
            cycle: Duration::from_nanos(crate::melfa::CYCLE_CR800_NS),
            filter_ms: 10.0,
            servo: ServoParams::default(),
            limits: l,
            // The controller's own acceleration alarm is unpublished (melfa.md §9), so the alarm
            // sits at what the site claims to respect: the driver's step shaper bounds the
            // second difference of the sent command to 2 × the MoveIt accelerations · cycle²
            // (`DriverConfig::max_acc_rad_s2`, melfa.md §5.1 for the MoveIt values). The first-
            // order Mxt filter is a convex average of its input, so its output's acceleration
            // never exceeds its input's; the only margin added is the f32 wire rounding, computed
            // per cycle by the core (`SimCore::acc_alarm_rad_s2`). A velocity step trips it.
            acc_limit_rad_s2: Some(l.max_acc_rad_s2.map(|a| 2.0 * a)),
            following_error_rad: Some(
                servo_lag_bound_rad(&ServoParams::default(), &l.max_vel_rad_s)
                    .map(|b| FOLLOWING_ERROR_MARGIN * b),
            ),
            program_servo_on: true,
            key_switch: KeySwitch::Automatic,
            mxttout_ms: -1,
            // The home pose used by the official driver's simulation (melfa.md §5.1).
            initial_q_rad: [0.0, 0.0, 1.571, 0.0, 1.571, 0.0],
            additional_axes: [None, None],
            ccount: CCountMode::Echo,
            pulses_per_rad: [1.0e6; 6],
            current_acc_at_100pct_rad_s2: [20.0, 20.0, 20.0, 30.0, 60.0, 60.0],
            current_torque_at_100pct_nm: [60.0, 60.0, 30.0, 10.0, 10.0, 5.0],
            tool: Isometry3::identity(),
            world: World::default(),
            contact: ContactParams::default(),
        }
    }
}

/// Errors of the simulator (configuration and server start-up; never per datagram).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A configuration value is out of range.
    #[error("invalid simulator configuration: {field}: {reason}")]
    Config {
        /// Field name.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// The kinematic model could not be built.
    #[error("simulator kinematics: {0}")]
    Kinematics(#[from] KinematicsError),
    /// A socket could not be opened.
    #[error("simulator {what} socket on {addr}: {source}")]
    Io {
        /// Which socket.
        what: &'static str,
        /// Address.
        addr: String,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
    /// A server thread could not be spawned.
    #[error("simulator thread {name}: {source}")]
    Spawn {
        /// Thread name.
        name: &'static str,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
}

impl SimConfig {
    /// Check ranges; the only place simulator configuration is validated.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field, reason: &str| {
            Err(SimError::Config {
                field,
                reason: reason.to_owned(),
            })
        };
        if self.cycle < Duration::from_micros(500) || self.cycle > Duration::from_millis(100) {
            return bad("cycle", "must be within 0.5..=100 ms");
        }
        if !(self.filter_ms.is_finite() && (0.0..=10_000.0).contains(&self.filter_ms)) {
            return bad("filter_ms", "must be finite and within 0..=10000 ms");
        }
        for i in 0..6 {
            let (w, z) = (self.servo.natural_freq_rad_s[i], self.servo.damping[i]);
            if !(w.is_finite() && w > 0.0 && z.is_finite() && z > 0.0) {
                return bad(
                    "servo",
                    "natural frequency and damping must be finite and > 0",
                );
            }
            // Semi-implicit Euler on 4 substeps is stable for ωn·h < 2.
            if w * self.cycle.as_secs_f64() / 4.0 >= 1.0 {
                return bad("servo", "natural frequency too high for the cycle");
            }
            let l = &self.limits;
            if !(l.lower_rad[i] < l.upper_rad[i] && l.max_vel_rad_s[i] > 0.0) {
                return bad("limits", "need lower < upper and a positive speed limit");
            }
            let q0 = self.initial_q_rad[i];
            if !(q0.is_finite() && q0 >= l.lower_rad[i] && q0 <= l.upper_rad[i]) {
                return bad(
                    "initial_q_rad",
                    "must be finite and within the joint limits",
                );
            }
            if let Some(a) = self.acc_limit_rad_s2
                && !(a[i].is_finite() && a[i] > 0.0)
            {
                return bad("acc_limit_rad_s2", "must be finite and > 0");
            }
            if let Some(b) = self.following_error_rad
                && !(b[i].is_finite() && b[i] > 0.0)
            {
                return bad("following_error_rad", "must be finite and > 0");
            }
            if !(self.pulses_per_rad[i].is_finite() && self.pulses_per_rad[i] > 0.0) {
                return bad("pulses_per_rad", "must be finite and > 0");
            }
        }
        if self.mxttout_ms < -1 {
            return bad("mxttout_ms", "must be -1 (no timeout) or >= 0 ms");
        }
        let c = &self.contact;
        let non_negative = [
            c.env_stiffness_n_m,
            c.arm_stiffness_n_m,
            c.controller_stiffness_n_m.unwrap_or(0.0),
            c.collision_force_n.unwrap_or(0.0),
            c.force_noise_n,
            c.torque_noise_nm,
        ];
        if !non_negative.iter().all(|v| v.is_finite() && *v >= 0.0) {
            return bad(
                "contact",
                "stiffness, collision level and noise must be finite, >= 0",
            );
        }
        if let Err(e) = self.world.validate() {
            return bad("world", &e);
        }
        Ok(())
    }
}
