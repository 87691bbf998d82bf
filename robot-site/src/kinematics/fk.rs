//! Forward kinematics, geometric Jacobian, conditioning measures and the damped-least-squares
//! step. Everything here is allocation-free (fixed-size `nalgebra` on the stack).

use nalgebra::{Cholesky, Isometry3, Matrix6, UnitQuaternion, Vector3, Vector6};

use super::{Chain, DOF, Joints};

/// World-frame joint axes and points plus the flange pose for one configuration.
pub(crate) struct Frames {
    /// Unit axis of joint `i` in the base frame, `z_i = R_{0,i} a_i`.
    pub axes_w: [Vector3<f64>; DOF],
    /// A point on the axis of joint `i` (its frame origin) in the base frame, `p_i`.
    pub points_w: [Vector3<f64>; DOF],
    /// Flange pose in the base frame.
    pub flange: Isometry3<f64>,
}

impl Chain {
    /// One pass down the chain: `T ← T·O_i`, record `z_i`, `p_i`, then `T ← T·R(a_i, q_i)`.
    #[inline]
    pub(crate) fn frames(&self, q: &Joints) -> Frames {
        let mut axes_w = [Vector3::zeros(); DOF];
        let mut points_w = [Vector3::zeros(); DOF];
        let mut t = Isometry3::identity();
        for i in 0..DOF {
            t *= self.origins[i];
            axes_w[i] = t.rotation * self.axes[i].into_inner();
            points_w[i] = t.translation.vector;
            // Rotation about an axis through the joint-frame origin: the translation is unchanged.
            t.rotation *= UnitQuaternion::from_axis_angle(&self.axes[i], q[i]);
        }
        Frames {
            axes_w,
            points_w,
            flange: t * self.tip,
        }
    }

    /// Flange pose in the base frame, `T_flange(q) = Π_i O_i·R(a_i, q_i) · T_tip`.
    ///
    /// Non-finite `q` gives a non-finite pose (callers validate outside input first).
    #[inline]
    pub fn fk_flange(&self, q: &Joints) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for ((origin, axis), &qi) in self.origins.iter().zip(&self.axes).zip(q) {
            t *= *origin;
            t.rotation *= UnitQuaternion::from_axis_angle(axis, qi);
        }
        t * self.tip
    }

    /// Tool pose in the base frame, `T_tool(q) = T_flange(q) · T_tcp`.
    #[inline]
    pub fn fk_tool(&self, q: &Joints) -> Isometry3<f64> {
        self.fk_flange(q) * self.tool
    }

    /// Geometric Jacobian at the tool point in the base frame (see [`Chain::fk_and_jacobian`]).
    #[inline]
    pub fn jacobian(&self, q: &Joints) -> Matrix6<f64> {
        self.fk_and_jacobian(q).1
    }

    /// Tool pose and geometric Jacobian in one pass.
    ///
    /// Column `i` for a revolute joint with base-frame unit axis `z_i` through point `p_i`, at
    /// tool point `p_t`: `J_i = [ z_i × (p_t − p_i) ; z_i ]`, so that
    /// `[v; ω] = J(q)·q̇` with `v` the linear velocity of the tool point (m/s) and `ω` the angular
    /// velocity (rad/s), both in the base frame.
    #[inline]
    pub fn fk_and_jacobian(&self, q: &Joints) -> (Isometry3<f64>, Matrix6<f64>) {
        let f = self.frames(q);
        let tool = f.flange * self.tool;
        let p_t = tool.translation.vector;
        let mut j = Matrix6::zeros();
        for i in 0..DOF {
            let z = f.axes_w[i];
            let v = z.cross(&(p_t - f.points_w[i]));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        (tool, j)
    }

    /// Damped-least-squares joint increment for a base-frame twist `[Δp (m); Δθ (rad)]` at the
    /// tool point, with the adaptive law [`DampingLaw::with_max`]`(damping)`:
    ///
    /// `Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ twist`, `λ = λ(w)` from the manipulability `w = |det J|`.
    ///
    /// Returns zeros if the twist or configuration is non-finite (never moves on bad input).
    pub fn dls_step(&self, q: &Joints, twist: &Vector6<f64>, damping: f64) -> Joints {
        self.dls_step_with(q, twist, &DampingLaw::with_max(damping))
    }

    /// [`Chain::dls_step`] with an explicit damping law.
    pub fn dls_step_with(&self, q: &Joints, twist: &Vector6<f64>, law: &DampingLaw) -> Joints {
        let (_, j) = self.fk_and_jacobian(q);
        let lambda = law.lambda(manipulability(&j));
        let dq = dls_solve(&j, twist, lambda);
        let mut out = [0.0; DOF];
        if dq.iter().all(|v| v.is_finite()) {
            out.copy_from_slice(dq.as_slice());
        }
        out
    }
}

/// Yoshikawa manipulability `w = sqrt(det(J Jᵀ))`; for the square 6×6 Jacobian this equals
/// `|det J|` (computed that way: better conditioned than forming `J Jᵀ`). Zero at singularities.
/// Note the mixed units (m and rad): compare only against thresholds tuned for this arm.
#[inline]
pub fn manipulability(j: &Matrix6<f64>) -> f64 {
    let d = j.determinant().abs();
    if d.is_finite() { d } else { 0.0 }
}

/// Condition number `σ_max / σ_min` of `J` (SVD of the fixed 6×6). `+∞` at a singularity or for
/// a non-finite matrix. Unit-dependent, like [`manipulability`].
pub fn condition_number(j: &Matrix6<f64>) -> f64 {
    if !j.iter().all(|v| v.is_finite()) {
        return f64::INFINITY;
    }
    let s = j.singular_values();
    let max = s.max();
    let min = s.min();
    if min <= 0.0 || !(max / min).is_finite() {
        f64::INFINITY
    } else {
        max / min
    }
}

/// Solves `Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e` (Cholesky of the SPD 6×6). `λ² ` is floored at `1e-12` so
/// the system stays positive definite; returns zeros if the factorisation fails (NaN input).
#[inline]
pub fn dls_solve(j: &Matrix6<f64>, e: &Vector6<f64>, lambda: f64) -> Vector6<f64> {
    let l2 = (lambda * lambda).max(1e-12);
    let a = j * j.transpose() + Matrix6::identity() * l2;
    match Cholesky::new(a) {
        Some(c) => j.transpose() * c.solve(e),
        None => Vector6::zeros(),
    }
}

/// Adaptive damping (Nakamura–Hanafusa style): constant small damping while the arm is well
/// conditioned, growing quadratically as the manipulability `w` falls below a threshold `w₀`:
///
/// `λ²(w) = λ_min²` for `w ≥ w₀`, `λ²(w) = λ_min² + λ_max²·(1 − w/w₀)²` for `w < w₀`.
///
/// Far from singularities this is (almost) the exact inverse — quadratic IK convergence; at a
/// singularity the joint speed along the lost direction is bounded by `|e|/(2λ_max)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DampingLaw {
    /// Damping far from singularities (≥ 0).
    pub lambda_min: f64,
    /// Extra damping reached at `w = 0`.
    pub lambda_max: f64,
    /// Manipulability `w₀` below which damping grows. For the RV-5AS `w = |det J|` is ≈ 0.1 at
    /// the home pose (0, 0, π/2, 0, π/2, 0) and ≈ 0.01 when `|sin q5|` ≈ 0.1 (q5 ≈ 6°).
    pub manipulability_threshold: f64,
}

impl DampingLaw {
    /// Default threshold (see [`DampingLaw::manipulability_threshold`]).
    pub const DEFAULT_THRESHOLD: f64 = 0.01;

    /// `λ_min = 0`, the given `λ_max`, the default threshold.
    pub fn with_max(lambda_max: f64) -> Self {
        DampingLaw {
            lambda_min: 0.0,
            lambda_max,
            manipulability_threshold: Self::DEFAULT_THRESHOLD,
        }
    }

    /// `λ(w)`, see the type docs. Non-finite `w` is treated as a singularity.
    #[inline]
    pub fn lambda(&self, w: f64) -> f64 {
        let w0 = self.manipulability_threshold;
        let lmin2 = self.lambda_min * self.lambda_min;
        if w.is_finite() && w >= w0 {
            return self.lambda_min;
        }
        let r = if w.is_finite() && w0 > 0.0 {
            1.0 - (w / w0).clamp(0.0, 1.0)
        } else {
            1.0
        };
        (lmin2 + self.lambda_max * self.lambda_max * r * r).sqrt()
    }
}

impl Default for DampingLaw {
    /// `λ_min = 0`, `λ_max = 0.05`, `w₀ = 0.01`.
    fn default() -> Self {
        DampingLaw::with_max(0.05)
    }
}
