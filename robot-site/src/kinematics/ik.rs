//! Position inverse kinematics: iterative damped least squares from a seed, with an optional
//! closed-form spherical-wrist guess as fallback. Allocation-free.

use std::f64::consts::{PI, TAU};

use nalgebra::{Isometry3, Matrix3, Rotation3, Vector3, Vector6};
use thiserror::Error;

use super::fk::{DampingLaw, dls_solve, manipulability};
use super::{Chain, DOF, Joints, SphericalWrist};

/// Error norm (mixed m / rad) above which the IK uses the full damping law.
const IK_DAMPING_ERROR_REF: f64 = 0.01;

/// Seed error norm (mixed m / rad) above which the closed-form candidates are tried first.
const FAR_SEED_ERROR: f64 = 0.2;

/// How [`Chain::ik`] treats joint limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LimitPolicy {
    /// Project every iterate into the limits (minus the margin). The solution is always inside.
    Clamp,
    /// Iterate freely; reject a converged solution outside the limits with
    /// [`IkError::OutOfLimits`] (after trying ±2π equivalents).
    Reject,
}

/// Options of [`Chain::ik`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IkOptions {
    /// DLS iterations per start point.
    pub max_iterations: u32,
    /// Convergence: position error `‖p_target − p‖ ≤ tol_m` (m) …
    pub tol_m: f64,
    /// … and rotation error `‖log(R_target·Rᵀ)‖ ≤ tol_rad` (rad).
    pub tol_rad: f64,
    /// Damping law for the iterations.
    pub damping: DampingLaw,
    /// Largest joint change per iteration (rad); bigger steps are scaled down uniformly.
    pub max_step_rad: f64,
    /// Joint-limit handling.
    pub limits: LimitPolicy,
    /// Margin inside the limits (rad) that solutions must respect.
    pub limit_margin_rad: f64,
    /// If the iteration from the seed fails, restart from the closed-form spherical-wrist
    /// solutions (nearest to the seed first), when the chain has that geometry.
    pub analytic_fallback: bool,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            max_iterations: 50,
            tol_m: 1e-9,
            tol_rad: 1e-9,
            damping: DampingLaw {
                lambda_min: 0.0,
                lambda_max: 0.05,
                manipulability_threshold: DampingLaw::DEFAULT_THRESHOLD,
            },
            max_step_rad: 0.5,
            limits: LimitPolicy::Clamp,
            limit_margin_rad: 0.0,
            analytic_fallback: true,
        }
    }
}

/// Why [`Chain::ik`] found no solution.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum IkError {
    /// The target or seed contains NaN / infinity, or the options are invalid.
    #[error("invalid IK input: {what}")]
    InvalidInput {
        /// What was invalid.
        what: &'static str,
    },
    /// Fast reject: the target is geometrically out of reach from the shoulder.
    #[error("target {distance_m} m from the shoulder, reachable range [{min_m}, {max_m}] m")]
    OutOfReach {
        /// Distance of the tool point (or wrist centre, for a spherical wrist) from the shoulder.
        distance_m: f64,
        /// Smallest reachable distance (m).
        min_m: f64,
        /// Largest reachable distance (m).
        max_m: f64,
    },
    /// Every solution found violates a joint limit (first offending joint of the nearest one).
    #[error(
        "solution needs joint {joint} at {value_rad} rad, outside [{lower_rad}, {upper_rad}] rad"
    )]
    OutOfLimits {
        /// Joint index, 0 = J1.
        joint: usize,
        /// Required value (rad).
        value_rad: f64,
        /// Lower limit incl. margin (rad).
        lower_rad: f64,
        /// Upper limit incl. margin (rad).
        upper_rad: f64,
    },
    /// No start point converged; the best residual reached.
    #[error("IK did not converge: residual {residual_m} m, {residual_rad} rad")]
    Unreachable {
        /// Best position residual (m).
        residual_m: f64,
        /// Rotation residual at that point (rad).
        residual_rad: f64,
    },
}

/// Result of iterating from one start point.
struct Attempt {
    q: Joints,
    err_m: f64,
    err_rad: f64,
    converged: bool,
}

/// Pose error `[p_t − p ; log(R_t Rᵀ)]` in the base frame (matches the Jacobian's twist).
#[inline]
fn pose_error(target: &Isometry3<f64>, current: &Isometry3<f64>) -> Vector6<f64> {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

fn wrap_pi(a: f64) -> f64 {
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r.is_finite() { r } else { 0.0 }
}

impl Chain {
    fn lo_hi(&self, i: usize, margin: f64) -> (f64, f64) {
        (
            self.limits.lower_rad[i] + margin,
            self.limits.upper_rad[i] - margin,
        )
    }

    /// First joint outside the limits (with margin) as an [`IkError::OutOfLimits`].
    fn limit_violation(&self, q: &Joints, margin: f64) -> Option<IkError> {
        (0..DOF).find_map(|i| {
            let (lo, hi) = self.lo_hi(i, margin);
            (q[i] < lo || q[i] > hi).then_some(IkError::OutOfLimits {
                joint: i,
                value_rad: q[i],
                lower_rad: lo,
                upper_rad: hi,
            })
        })
    }

    /// Replaces each joint by its `±2πk` equivalent inside the limits that is nearest to
    /// `near`; joints with no equivalent inside are left as the value nearest to `near`.
    pub(super) fn wrap_into_limits(&self, q: &Joints, near: &Joints, margin: f64) -> Joints {
        let mut out = *q;
        for i in 0..DOF {
            let (lo, hi) = self.lo_hi(i, margin);
            let mut best = q[i];
            let mut best_inside = false;
            let mut best_d = f64::INFINITY;
            for k in -3..=3 {
                let v = q[i] + TAU * f64::from(k);
                let inside = v >= lo && v <= hi;
                let d = (v - near[i]).abs();
                if (inside && !best_inside) || (inside == best_inside && d < best_d) {
                    best = v;
                    best_inside = inside;
                    best_d = d;
                }
            }
            out[i] = best;
        }
        out
    }

    /// DLS iterations from `start`: `q ← q + clamp_step(Jᵀ(JJᵀ + λ²(w)I)⁻¹ e(q))`.
    fn iterate(&self, target: &Isometry3<f64>, start: &Joints, o: &IkOptions) -> Attempt {
        let clamp = o.limits == LimitPolicy::Clamp;
        let mut q = if clamp {
            self.limits.clamp(start, o.limit_margin_rad)
        } else {
            *start
        };
        let mut best = Attempt {
            q,
            err_m: f64::INFINITY,
            err_rad: f64::INFINITY,
            converged: false,
        };
        for _ in 0..=o.max_iterations {
            let (pose, j) = self.fk_and_jacobian(&q);
            let e = pose_error(target, &pose);
            let err_m = e.fixed_rows::<3>(0).norm();
            let err_rad = e.fixed_rows::<3>(3).norm();
            if !(err_m.is_finite() && err_rad.is_finite()) {
                break;
            }
            if err_m + err_rad < best.err_m + best.err_rad {
                best = Attempt {
                    q,
                    err_m,
                    err_rad,
                    converged: false,
                };
            }
            if err_m <= o.tol_m && err_rad <= o.tol_rad {
                best.converged = true;
                return best;
            }
            // Error-scaled damping: λ²_eff = λ²(w)·min(1, ‖e‖/E_REF). Far from the target this
            // is the full adaptive damping (robust near singularities); close to it the step
            // becomes the plain Gauss–Newton step, so convergence stays quadratic even where
            // w < w₀ (small errors give small steps anyway, and `max_step_rad` caps the rest).
            let scale_e = (e.norm() / IK_DAMPING_ERROR_REF).min(1.0);
            let lambda = o.damping.lambda(manipulability(&j)) * scale_e.sqrt();
            let dq = dls_solve(&j, &e, lambda);
            let step = dq.amax();
            let scale = if step > o.max_step_rad {
                o.max_step_rad / step
            } else {
                1.0
            };
            for (qi, di) in q.iter_mut().zip(dq.iter()) {
                *qi += scale * di;
            }
            if clamp {
                q = self.limits.clamp(&q, o.limit_margin_rad);
            }
        }
        best
    }

    /// Closed-form solutions for the in-line spherical wrist (up to 8: shoulder front/back ×
    /// elbow up/down × wrist flip), for a flange target. Returns the count written to `out`.
    ///
    /// Wrist centre `p_w = p_f − d6·z_f`. With `r = ±√(x²+y²)`, `h = z − d1`:
    /// `q1 = atan2(y, x)` (+π for `r < 0`), `cos q3 = (r² + h² − a2² − d4²)/(2·a2·d4)`,
    /// `q2 = atan2(r, h) − atan2(d4 sin q3, a2 + d4 cos q3)`; then
    /// `Rz(q4)·Ry(q5)·Rz(q6) = (Rz(q1)·Ry(q2+q3))ᵀ·R_f` (ZYZ Euler angles).
    pub(super) fn analytic_candidates(
        w: &SphericalWrist,
        flange: &Isometry3<f64>,
        seed: &Joints,
        out: &mut [Joints; 8],
    ) -> usize {
        let rf: Matrix3<f64> = *flange.rotation.to_rotation_matrix().matrix();
        let pw = flange.translation.vector - rf.column(2) * w.d6_m;
        let rho = (pw.x * pw.x + pw.y * pw.y).sqrt();
        let h = pw.z - w.d1_m;
        let base_q1 = if rho > 1e-9 {
            pw.y.atan2(pw.x)
        } else {
            seed[0]
        };
        let mut n = 0;
        for (r, q1) in [(rho, base_q1), (-rho, base_q1 + PI)] {
            let c3 = ((r * r + h * h - w.a2_m * w.a2_m - w.d4_m * w.d4_m)
                / (2.0 * w.a2_m * w.d4_m))
                .clamp(-1.0, 1.0);
            let s3_abs = (1.0 - c3 * c3).max(0.0).sqrt();
            for s3 in [s3_abs, -s3_abs] {
                let q3 = s3.atan2(c3);
                let q2 = r.atan2(h) - (w.d4_m * s3).atan2(w.a2_m + w.d4_m * c3);
                let r03 = Rotation3::from_axis_angle(&Vector3::z_axis(), q1)
                    * Rotation3::from_axis_angle(&Vector3::y_axis(), q2 + q3);
                let m = r03.matrix().transpose() * rf;
                let s5 = (m[(0, 2)] * m[(0, 2)] + m[(1, 2)] * m[(1, 2)]).sqrt();
                let c5 = m[(2, 2)];
                if s5 > 1e-9 {
                    let q5 = s5.atan2(c5);
                    let q4 = m[(1, 2)].atan2(m[(0, 2)]);
                    let q6 = m[(2, 1)].atan2(-m[(2, 0)]);
                    for (a, b, c) in [(q4, q5, q6), (q4 + PI, -q5, q6 + PI)] {
                        out[n] = [q1, q2, q3, wrap_pi(a), b, wrap_pi(c)];
                        n += 1;
                    }
                } else {
                    // Wrist singular: only q4 ± q6 is determined; keep q4 at the seed.
                    let q4 = seed[3];
                    let (q5, q6) = if c5 > 0.0 {
                        (0.0, m[(1, 0)].atan2(m[(0, 0)]) - q4)
                    } else {
                        (PI, q4 - (-m[(1, 0)]).atan2(-m[(0, 0)]))
                    };
                    out[n] = [q1, q2, q3, q4, q5, wrap_pi(q6)];
                    n += 1;
                }
            }
        }
        n
    }

    /// Fast geometric reject. For a spherical wrist the wrist centre must lie in the shell
    /// `|a2 − d4| ≤ ‖p_w − shoulder‖ ≤ a2 + d4`; otherwise the tool point must be within
    /// [`Chain::reach_m`] of the shoulder.
    fn reach_check(&self, target_tool: &Isometry3<f64>, slack_m: f64) -> Result<(), IkError> {
        if let Some(w) = &self.wrist {
            let flange = target_tool * self.tool.inverse();
            let pw = flange.translation.vector - flange.rotation * Vector3::z() * w.d6_m;
            let d = (pw - Vector3::new(0.0, 0.0, w.d1_m)).norm();
            let (min_m, max_m) = ((w.a2_m - w.d4_m).abs(), w.a2_m + w.d4_m);
            if d > max_m + slack_m || d < min_m - slack_m {
                return Err(IkError::OutOfReach {
                    distance_m: d,
                    min_m,
                    max_m,
                });
            }
        } else {
            let d = (target_tool.translation.vector - self.reach.shoulder_m).norm();
            if d > self.reach.reach_m + slack_m {
                return Err(IkError::OutOfReach {
                    distance_m: d,
                    min_m: 0.0,
                    max_m: self.reach.reach_m,
                });
            }
        }
        Ok(())
    }

    /// Inverse kinematics for a tool pose in the base frame.
    ///
    /// 1. Validates the input and rejects targets out of reach ([`IkError::OutOfReach`]).
    /// 2. Iterates damped least squares from `seed` (the teleop case: the seed is the previous
    ///    solution, a few mm away, so this converges in 2–4 iterations).
    /// 3. If that fails and `opts.analytic_fallback` is set and the chain has an in-line
    ///    spherical wrist, restarts from each closed-form solution (mapped by ±2π into the
    ///    limits, nearest to the seed first) and polishes it with the same iteration. When the
    ///    seed's pose error exceeds 0.2 (m + rad norm), these candidates are tried before the
    ///    seed itself.
    ///
    /// The returned joints satisfy `‖p_err‖ ≤ tol_m`, `‖r_err‖ ≤ tol_rad` and the limits (with
    /// margin). Errors: [`IkError::OutOfLimits`] if solutions exist only outside the limits,
    /// [`IkError::Unreachable`] with the best residual if nothing converged.
    pub fn ik(
        &self,
        target_tool: &Isometry3<f64>,
        seed: &Joints,
        opts: &IkOptions,
    ) -> Result<Joints, IkError> {
        let target_ok = target_tool.translation.vector.iter().all(|v| v.is_finite())
            && target_tool.rotation.coords.iter().all(|v| v.is_finite());
        if !target_ok {
            return Err(IkError::InvalidInput {
                what: "non-finite target",
            });
        }
        if !seed.iter().all(|v| v.is_finite()) {
            return Err(IkError::InvalidInput {
                what: "non-finite seed",
            });
        }
        if !(opts.tol_m > 0.0
            && opts.tol_rad > 0.0
            && opts.max_step_rad > 0.0
            && opts.limit_margin_rad >= 0.0
            && opts.limit_margin_rad.is_finite())
        {
            return Err(IkError::InvalidInput {
                what: "tolerances and max step must be > 0, margin ≥ 0",
            });
        }
        let mut target = *target_tool;
        target.rotation.renormalize();
        self.reach_check(&target, opts.tol_m)?;

        let margin = opts.limit_margin_rad;
        let mut best_residual = (f64::INFINITY, f64::INFINITY);
        let mut limit_err: Option<IkError> = None;

        // Iterate from `start`; Some(q) on an in-limit solution, else record why not.
        let try_start = |start: &Joints,
                         limit_err: &mut Option<IkError>,
                         best_residual: &mut (f64, f64)|
         -> Option<Joints> {
            let a = self.iterate(&target, start, opts);
            if a.converged {
                let q = self.wrap_into_limits(&a.q, seed, margin);
                match self.limit_violation(&q, margin) {
                    None => return Some(q),
                    Some(e) => {
                        limit_err.get_or_insert(e);
                    }
                }
            } else if a.err_m + a.err_rad < best_residual.0 + best_residual.1 {
                *best_residual = (a.err_m, a.err_rad);
            }
            None
        };

        // A seed far from the target (not the teleop case) would spend the whole iteration
        // budget wandering: start from the closed-form candidates instead, seed last.
        let seed_err = pose_error(&target, &self.fk_tool(seed)).norm();
        let analytic_first =
            opts.analytic_fallback && self.wrist.is_some() && seed_err > FAR_SEED_ERROR;
        if !analytic_first && let Some(q) = try_start(seed, &mut limit_err, &mut best_residual) {
            return Ok(q);
        }

        if opts.analytic_fallback
            && let Some(w) = &self.wrist
        {
            let flange = target * self.tool.inverse();
            let mut cands = [[0.0; DOF]; 8];
            let n = Self::analytic_candidates(w, &flange, seed, &mut cands);
            // Map into limits near the seed, then sort by distance to the seed.
            let mut dist = [f64::INFINITY; 8];
            for k in 0..n {
                cands[k] = self.wrap_into_limits(&cands[k], seed, margin);
                dist[k] = cands[k]
                    .iter()
                    .zip(seed.iter())
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
            }
            for a in 1..n {
                let mut b = a;
                while b > 0 && dist[b] < dist[b - 1] {
                    dist.swap(b, b - 1);
                    cands.swap(b, b - 1);
                    b -= 1;
                }
            }
            for cand in cands.iter().take(n) {
                if let Some(e) = self.limit_violation(cand, margin) {
                    limit_err.get_or_insert(e);
                    continue;
                }
                if let Some(q) = try_start(cand, &mut limit_err, &mut best_residual) {
                    return Ok(q);
                }
            }
        }

        if analytic_first && let Some(q) = try_start(seed, &mut limit_err, &mut best_residual) {
            return Ok(q);
        }
        if let Some(e) = limit_err {
            return Err(e);
        }
        Err(IkError::Unreachable {
            residual_m: best_residual.0,
            residual_rad: best_residual.1,
        })
    }
}
