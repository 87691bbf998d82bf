//! Safety layer after any filter: workspace box, joint-limit margins with braking distance,
//! per-cycle joint speed and acceleration caps, and the singularity damping law. The edge guard
//! ([`super::edge`]) runs just before [`clamp_joints`] and brakes before the same margins with
//! the same braking-room rule, for the whole step at once.
//!
//! Owns: the clamp arithmetic and its [`Clamps`] flags. Everything is relative to the **last
//! command sent** and the **nominal cycle** `T`: a stalled or late cycle never becomes a bigger
//! increment (there is no elapsed time in here at all).
//! Must never: allocate, log, read a clock, or widen what the filter asked for (it only shrinks
//! motion; the one exception is braking before a joint limit, which shortens it too).
//!
//! Per cycle, with `d = q_raw − q_sent`, `d_prev` the previous increment, and per joint `i`
//! `V_i = f_v·q̇_max,i·T`, `A_i = f_a·q̈_max,i·T²`:
//! 1. Joint limits with margin `m`: toward the upper limit `dᵢ ≤ min(room, −A_i/2 + √(A_i²/4 + 2A_i·room))`,
//!    `room = q_max,i − m − q_sent,i` (so the joint can still brake at `f_a·q̈_max` before the
//!    margin), mirrored for the lower limit; a joint already inside the margin may only move out
//!    of it, never further in.
//! 2. Speed: `d ← d · minᵢ(1, V_i/|dᵢ|)` (uniform scaling keeps the direction).
//! 3. Acceleration: `dᵢ ← clamp(dᵢ, d_prev,i − A_i, d_prev,i + A_i) ∩ [−V_i, V_i]` — the
//!    intersection is never empty because `|d_prev,i| ≤ V_i`. This runs last, so both
//!    `|dᵢ| ≤ V_i` and `|dᵢ − d_prev,i| ≤ A_i` hold for every command that leaves this layer.

use nalgebra::Vector3;

use super::config::{SafetyConfig, WorkspaceBox};
use crate::kinematics::{DampingLaw, JointLimits, Joints};

/// Which clamps acted in one cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Clamps {
    /// The tool position was pulled back into the workspace box.
    pub workspace: bool,
    /// A joint was slowed or stopped by its position limit (with margin).
    pub joint_limit: bool,
    /// The increment was scaled down to the joint speed caps.
    pub velocity: bool,
    /// The increment was changed to respect the joint acceleration caps.
    pub acceleration: bool,
}

impl Clamps {
    /// Any clamp acted.
    pub fn any(&self) -> bool {
        self.workspace || self.joint_limit || self.velocity || self.acceleration
    }
}

/// Pulls `p` back into `b`, widened per axis to include `p_last` (a command that starts outside
/// the box may move back in but never further out), **along the line from `p_last` to `p`**:
/// `p ← p_last + k·(p − p_last)` with the largest `k ∈ [0, 1]` that stays inside. So a motion
/// into a face stops at the face instead of sliding along it (sliding would leave the
/// commanded line: the workspace-edge rule of `tests/robot_site/edge_props.rs`). Returns true
/// if `p` changed.
pub fn clamp_workspace(p: &mut Vector3<f64>, p_last: &Vector3<f64>, b: &WorkspaceBox) -> bool {
    let mut k: f64 = 1.0;
    for i in 0..3 {
        let lo = b.min_m[i].min(p_last[i]);
        let hi = b.max_m[i].max(p_last[i]);
        let d = p[i] - p_last[i];
        if p[i] > hi && d > 0.0 {
            k = k.min((hi - p_last[i]) / d);
        } else if p[i] < lo && d < 0.0 {
            k = k.min((lo - p_last[i]) / d);
        }
    }
    if k >= 1.0 || !k.is_finite() {
        return false;
    }
    let k = k.max(0.0);
    let mut q = p_last + (*p - p_last) * k;
    // Rounding must not leave the (widened) box.
    for i in 0..3 {
        q[i] = q[i].clamp(b.min_m[i].min(p_last[i]), b.max_m[i].max(p_last[i]));
    }
    *p = q;
    true
}

/// The damping law of the IK step: λ grows as `|det J|` falls below the threshold.
pub fn damping_law(cfg: &SafetyConfig) -> DampingLaw {
    DampingLaw {
        lambda_min: 0.0,
        lambda_max: cfg.damping_max,
        manipulability_threshold: cfg.manipulability_threshold,
    }
}

/// Joint-space clamps (steps 1–3 of the module docs). Returns the joints to send.
pub fn clamp_joints(
    q_sent: &Joints,
    d_prev: &Joints,
    q_raw: &Joints,
    limits: &JointLimits,
    cfg: &SafetyConfig,
    dt_s: f64,
    clamps: &mut Clamps,
) -> Joints {
    let mut d = [0.0; 6];
    let mut v_cap = [0.0; 6];
    let mut a_cap = [0.0; 6];
    for i in 0..6 {
        d[i] = q_raw[i] - q_sent[i];
        if !d[i].is_finite() {
            d[i] = 0.0;
        }
        v_cap[i] = cfg.vel_frac * limits.max_vel_rad_s[i] * dt_s;
        a_cap[i] = cfg.acc_frac * limits.max_acc_rad_s2[i] * dt_s * dt_s;
    }
    // 1. Joint limits with braking distance.
    for i in 0..6 {
        let hi = limits.upper_rad[i] - cfg.joint_margin_rad;
        let lo = limits.lower_rad[i] + cfg.joint_margin_rad;
        let up_max = brake_room(hi - q_sent[i], a_cap[i]);
        let down_max = brake_room(q_sent[i] - lo, a_cap[i]);
        if d[i] > up_max {
            d[i] = up_max;
            clamps.joint_limit = true;
        } else if d[i] < -down_max {
            d[i] = -down_max;
            clamps.joint_limit = true;
        }
    }
    // 2. Speed, uniformly.
    let mut k: f64 = 1.0;
    for i in 0..6 {
        if d[i].abs() > v_cap[i] {
            k = k.min(v_cap[i] / d[i].abs());
        }
    }
    if k < 1.0 {
        for di in &mut d {
            *di *= k;
        }
        clamps.velocity = true;
    }
    // 3. Acceleration, per joint, intersected with the speed cap.
    for i in 0..6 {
        let lo = (d_prev[i] - a_cap[i]).max(-v_cap[i]);
        let hi = (d_prev[i] + a_cap[i]).min(v_cap[i]);
        let c = if lo <= hi {
            d[i].clamp(lo, hi)
        } else {
            // Only if d_prev broke the speed cap (it cannot after this layer): slow down.
            (d_prev[i] - a_cap[i] * d_prev[i].signum()).clamp(-v_cap[i], v_cap[i])
        };
        if c != d[i] {
            clamps.acceleration = true;
            d[i] = c;
        }
    }
    std::array::from_fn(|i| q_sent[i] + d[i])
}

/// Largest increment toward a limit `room` away (rad) that still allows braking at `a_cap`
/// (rad per cycle²) in whole cycles: braking from `v` covers `v + (v − A) + … ≈ v²/(2A) + v/2`,
/// so `v ≤ −A/2 + √(A²/4 + 2·A·room)`, and never more than `room`; `0` at or past the limit.
#[inline]
pub(crate) fn brake_room(room: f64, a_cap: f64) -> f64 {
    if room <= 0.0 {
        0.0
    } else {
        let v = -0.5 * a_cap + (0.25 * a_cap * a_cap + 2.0 * a_cap * room).sqrt();
        room.min(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::melfa::RV5AS_LIMITS;

    const DT: f64 = 0.0035;

    #[test]
    fn huge_step_is_capped_at_90_percent_and_accel_limited() {
        let l = RV5AS_LIMITS;
        let cfg = SafetyConfig::default();
        let q0 = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];
        let q_raw = [1.0, -1.0, 0.5, 2.0, -1.0, 3.0];
        let mut q = q0;
        let mut d_prev = [0.0; 6];
        let mut saw_velocity_cap = false;
        let mut closest: f64 = f64::MAX;
        for _ in 0..2000 {
            let mut c = Clamps::default();
            let next = clamp_joints(&q, &d_prev, &q_raw, &l, &cfg, DT, &mut c);
            for i in 0..6 {
                let d = next[i] - q[i];
                assert!(
                    d.abs() <= 0.9 * l.max_vel_rad_s[i] * DT * (1.0 + 1e-12),
                    "J{i}"
                );
                let a = (d - d_prev[i]) / (DT * DT);
                assert!(
                    a.abs() <= 0.9 * l.max_acc_rad_s2[i] * (1.0 + 1e-9),
                    "J{i} {a}"
                );
                d_prev[i] = d;
            }
            saw_velocity_cap |= c.velocity;
            q = next;
            closest = closest.min((0..6).map(|i| (q[i] - q_raw[i]).abs()).fold(0.0, f64::max));
        }
        assert!(saw_velocity_cap);
        // It gets there (the layer limits; it does not plan a stop at a fixed target, so it may
        // circle it: reaching it is what matters here).
        assert!(closest < 0.01, "{closest}");
    }

    #[test]
    fn joint_limit_margin_is_respected_with_braking() {
        let l = RV5AS_LIMITS;
        let cfg = SafetyConfig::default();
        let mut q = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];
        let mut d_prev = [0.0; 6];
        let target = [0.0, 0.0, 1.571, 0.0, 3.0, 0.0]; // J5 beyond its 2.0944 rad limit
        for _ in 0..3000 {
            let mut c = Clamps::default();
            let next = clamp_joints(&q, &d_prev, &target, &l, &cfg, DT, &mut c);
            d_prev = std::array::from_fn(|i| next[i] - q[i]);
            q = next;
            // The acceleration cap has priority over the margin: at most a few 1e-5 rad into it.
            assert!(
                q[4] <= l.upper_rad[4] - cfg.joint_margin_rad + 1e-4,
                "{}",
                q[4]
            );
        }
        assert!((q[4] - (l.upper_rad[4] - cfg.joint_margin_rad)).abs() < 1e-3);
    }

    #[test]
    fn workspace_box_stops_on_the_line_instead_of_sliding() {
        let b = WorkspaceBox {
            min_m: [-1.0, -1.0, 0.0],
            max_m: [1.0, 1.0, 1.0],
        };
        // Diagonally down into the floor from 0.1 m above it: stop where the line meets it.
        let last = Vector3::new(0.5, 0.0, 0.1);
        let mut p = Vector3::new(0.7, 0.0, -0.1);
        assert!(clamp_workspace(&mut p, &last, &b));
        assert!((p - Vector3::new(0.6, 0.0, 0.0)).norm() < 1e-12, "{p}");
        // At the floor, pushing down and sideways: no motion at all.
        let last = Vector3::new(0.5, 0.0, 0.0);
        let mut p = Vector3::new(0.6, 0.1, -0.1);
        assert!(clamp_workspace(&mut p, &last, &b));
        assert!((p - last).norm() < 1e-12, "{p}");
    }

    #[test]
    fn workspace_box_never_pushes_further_out() {
        let b = WorkspaceBox {
            min_m: [-1.0, -1.0, 0.0],
            max_m: [1.0, 1.0, 1.0],
        };
        let mut p = Vector3::new(0.5, 0.0, -0.2);
        assert!(clamp_workspace(&mut p, &Vector3::new(0.5, 0.0, 0.1), &b));
        assert_eq!(p.z, 0.0);
        // Starting below the floor: may stay, may rise, may not sink further.
        let last = Vector3::new(0.5, 0.0, -0.1);
        let mut p = Vector3::new(0.5, 0.0, -0.05);
        assert!(!clamp_workspace(&mut p, &last, &b));
        let mut p = Vector3::new(0.5, 0.0, -0.3);
        assert!(clamp_workspace(&mut p, &last, &b));
        assert_eq!(p.z, -0.1);
    }
}
