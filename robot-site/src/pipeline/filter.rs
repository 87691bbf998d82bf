//! The one small filter trait, the cycle context every filter sees, and the `none` filter.
//!
//! Owns: [`MotionFilter`] (what the core calls: `begin`, `on_target`, `update`, `resync`),
//! [`FilterCtx`], base-frame twist helpers, and [`NoneFilter`] (pass-through, evaluation only).
//! Must never: allocate, log, read a clock, or touch the joint command (the core does IK and the
//! safety layer; filters only say which tool pose to command this cycle).
//!
//! Convention: a "twist" here is a base-frame 6-vector `[Δp (m); Δθ (rad)]` (per cycle) or
//! `[v (m/s); ω (rad/s)]` (per second), applied as `p ← p + Δp`, `q ← exp(Δθ)·q`, matching
//! `teleop_protocol::pose::apply_delta` and the Jacobian's row order.

use nalgebra::{Isometry3, Matrix6, Translation3, Vector3, Vector6};
use teleop_protocol::pose::{quat_to_rotvec, rotvec_to_quat};

use crate::kinematics::{Chain, Joints};

/// What a filter may look at in one cycle. Built by the core; borrowed, never stored.
pub struct FilterCtx<'a> {
    /// Nominal controller cycle, s (never the elapsed time).
    pub dt_s: f64,
    /// Tool pose of the last joint command sent, `FK(q_sent)`.
    pub commanded: &'a Isometry3<f64>,
    /// Geometric Jacobian at `q_sent` (rows `v`, `ω`; base frame; at the tool point).
    pub jacobian: &'a Matrix6<f64>,
    /// Joint speed limits, rad/s.
    pub max_vel_rad_s: &'a Joints,
    /// Latest measured joints (encoder feedback), rad.
    pub measured_q: &'a Joints,
    /// The kinematic chain (for filters that need `FK(measured)`).
    pub chain: &'a Chain,
    /// Latency-aware speed scale in `[0, 1]`.
    pub speed_scale: f64,
    /// DLS damping for this configuration (from the manipulability).
    pub damping: f64,
}

/// A Cartesian motion filter between the operator's target and the IK.
pub trait MotionFilter {
    /// A new clutch epoch begins: forget the old target; continue from `commanded`, moving with
    /// `twist_per_s` (so re-engaging never jumps, not even in velocity).
    fn begin(&mut self, commanded: &Isometry3<f64>, twist_per_s: &Vector6<f64>);
    /// A new target `anchor ∘ delta` arrived: `sample_t_ns` is the command's stamp on the
    /// *sender's* clock (used only for sample spacing), `now_ns` the site time.
    fn on_target(
        &mut self,
        target: &Isometry3<f64>,
        sample_t_ns: u64,
        now_ns: u64,
        ctx: &FilterCtx<'_>,
    );
    /// The tool pose to command this cycle.
    fn update(&mut self, ctx: &FilterCtx<'_>) -> Isometry3<f64>;
    /// The safety layer changed the command: continue from what was really sent.
    fn resync(&mut self, sent: &Isometry3<f64>, twist_per_s: &Vector6<f64>);
    /// True if the filter's own speed limit was active this cycle (for counters).
    fn saturated(&self) -> bool {
        false
    }
}

/// `pose ⊕ twist`: `p + Δp`, `exp(Δθ)·q`.
pub fn apply_twist(pose: &Isometry3<f64>, twist: &Vector6<f64>) -> Isometry3<f64> {
    let dp = Vector3::new(twist[0], twist[1], twist[2]);
    let dr = Vector3::new(twist[3], twist[4], twist[5]);
    Isometry3::from_parts(
        Translation3::from(pose.translation.vector + dp),
        rotvec_to_quat(&dr) * pose.rotation,
    )
}

/// `target ⊖ current` as a 6-vector `[Δp; log(q_t·q_c⁻¹)]` (base frame).
pub fn twist_between(target: &Isometry3<f64>, current: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = quat_to_rotvec(&(target.rotation * current.rotation.inverse()));
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// `none`: commands the operator's target directly (evaluation only; the core refuses it with a
/// real controller only through the site's configuration check).
#[derive(Debug, Clone, Default)]
pub struct NoneFilter {
    target: Option<Isometry3<f64>>,
}

impl MotionFilter for NoneFilter {
    fn begin(&mut self, _commanded: &Isometry3<f64>, _twist: &Vector6<f64>) {
        self.target = None;
    }

    fn on_target(&mut self, target: &Isometry3<f64>, _t: u64, _now: u64, _ctx: &FilterCtx<'_>) {
        self.target = Some(*target);
    }

    fn update(&mut self, ctx: &FilterCtx<'_>) -> Isometry3<f64> {
        self.target.unwrap_or(*ctx.commanded)
    }

    fn resync(&mut self, _sent: &Isometry3<f64>, _twist: &Vector6<f64>) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn twist_roundtrip() {
        let a = Isometry3::from_parts(
            Translation3::new(0.3, -0.1, 0.5),
            rotvec_to_quat(&Vector3::new(0.1, 0.2, -0.3)),
        );
        let t = Vector6::new(0.01, 0.02, -0.03, 0.05, -0.02, 0.01);
        let b = apply_twist(&a, &t);
        let back = twist_between(&b, &a);
        assert!((back - t).norm() < 1e-12, "{back}");
    }
}
