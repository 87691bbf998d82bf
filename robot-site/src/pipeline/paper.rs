//! `paper`: Algorithm 1 of Rosen & Jha, exactly as published, as the baseline.
//!
//! Owns: the deadband / normalise / scale rule ([`algorithm1`]) and the linspace of each
//! filtered step into controller sub-steps ([`linspace_point`]).
//! Must never: smooth, predict or limit anything beyond what Algorithm 1 says (that is `smooth`'s
//! job and the safety layer's), allocate, or read a clock.
//!
//! # Interpretation (the paper gives the algorithm, not its numbers or units)
//! - **Δp** is `target ⊖ current` with **current = the measured tool pose** (FK of the freshest
//!   encoder feedback), as in the paper, where Δp was "the difference between the copy and the
//!   robot's end-effector transform" and that transform came from the real joint states. It is
//!   computed once per accepted operator command (rate `f`), at the site, so no network delay
//!   enters it. The servo lag therefore *does* enter it: that is the published behaviour.
//! - **s_p, s_o are speeds** ("max position speed"): m/s and rad/s. Above the noise threshold
//!   the filtered delta is `s_p · Δpᵖ/‖Δpᵖ‖`, a velocity; below it, zero.
//! - **linspace to f′**: one command period `1/f` is cut into `N = ⌈f′/f⌉` controller cycles
//!   (`f′ = 1/cycle`; 286 Hz / 90 Hz → N = 4). The step for the period is
//!   `S = [v_p; v_o] · N · T` (`T` = cycle) and the k-th sub-step is
//!   `linspace(0, S, N+1)[k] − linspace(0, S, N+1)[k−1] = S/N`, so the arm is commanded at
//!   exactly `s_p` and the sub-steps sum to `S`. Sub-steps are added to the **last commanded
//!   pose** (incremental position control, as the paper's "very small incremental commands").
//!   Rounding N up means a period is never left without motion while commands keep coming;
//!   a new command preempts the sub-steps left from the previous one, and when commands stop the
//!   motion stops after at most N cycles.
//! - Defaults (the paper publishes none): `s_p = 0.15 m/s`, `s_o = 0.5 rad/s`, `n_p = 2 mm`,
//!   `n_o = 0.02 rad`, `f = 90 Hz` ([`crate::pipeline::PaperConfig`]). The latency speed scale
//!   multiplies `s_p` and `s_o`.

use nalgebra::{Isometry3, Vector3, Vector6};
use teleop_protocol::pose::pose_error;

use super::config::PaperConfig;
use super::filter::{FilterCtx, MotionFilter, apply_twist};

/// Algorithm 1's first stage for one channel: `0` if `‖Δ‖ ≤ n`, else `s · Δ/‖Δ‖`.
pub fn deadband_normalise(delta: &Vector3<f64>, threshold: f64, speed: f64) -> Vector3<f64> {
    let n = delta.norm();
    if n > threshold && n > 0.0 {
        delta * (speed / n)
    } else {
        Vector3::zeros()
    }
}

/// Algorithm 1 on a pose delta: `(Δp_filtered^p, Δp_filtered^o)`, in m/s and rad/s.
pub fn algorithm1(
    dp_m: &Vector3<f64>,
    dr_rad: &Vector3<f64>,
    cfg: &PaperConfig,
    speed_scale: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    (
        deadband_normalise(dp_m, cfg.n_p_m, cfg.s_p_m_s * speed_scale),
        deadband_normalise(dr_rad, cfg.n_o_rad, cfg.s_o_rad_s * speed_scale),
    )
}

/// `linspace(0, step, n + 1)[k]` = `step · k / n` (k = 0 … n).
pub fn linspace_point(step: &Vector6<f64>, n: u32, k: u32) -> Vector6<f64> {
    if n == 0 {
        return Vector6::zeros();
    }
    step * (f64::from(k.min(n)) / f64::from(n))
}

/// Sub-steps per command period, `N = ⌈f′/f⌉ = ⌈1/(T·f)⌉`, at least 1.
pub fn substeps(cycle_s: f64, command_rate_hz: f64) -> u32 {
    let n = (1.0 / (cycle_s * command_rate_hz) - 1e-9).ceil();
    if n.is_finite() {
        n.clamp(1.0, 10_000.0) as u32
    } else {
        1
    }
}

/// The paper filter's state: the current period's step and how many sub-steps were emitted.
#[derive(Debug, Clone)]
pub struct PaperFilter {
    cfg: PaperConfig,
    n: u32,
    step: Vector6<f64>,
    emitted: u32,
}

impl PaperFilter {
    /// A filter for controller cycle `cycle_s`.
    pub fn new(cfg: &PaperConfig, cycle_s: f64) -> PaperFilter {
        let n = substeps(cycle_s, cfg.command_rate_hz);
        PaperFilter {
            cfg: cfg.clone(),
            n,
            step: Vector6::zeros(),
            emitted: n,
        }
    }

    /// Sub-steps per period.
    pub fn n_substeps(&self) -> u32 {
        self.n
    }
}

impl MotionFilter for PaperFilter {
    fn begin(&mut self, _commanded: &Isometry3<f64>, _twist: &Vector6<f64>) {
        self.step = Vector6::zeros();
        self.emitted = self.n;
    }

    fn on_target(&mut self, target: &Isometry3<f64>, _t: u64, _now: u64, ctx: &FilterCtx<'_>) {
        let current = ctx.chain.fk_tool(ctx.measured_q);
        let d = pose_error(target, &current);
        let (vp, vo) = algorithm1(
            &Vector3::from(d.p),
            &Vector3::from(d.r),
            &self.cfg,
            ctx.speed_scale,
        );
        let period_s = f64::from(self.n) * ctx.dt_s;
        self.step = Vector6::new(vp.x, vp.y, vp.z, vo.x, vo.y, vo.z) * period_s;
        self.emitted = 0;
    }

    fn update(&mut self, ctx: &FilterCtx<'_>) -> Isometry3<f64> {
        if self.emitted >= self.n {
            return *ctx.commanded;
        }
        let k = self.emitted + 1;
        let sub = linspace_point(&self.step, self.n, k) - linspace_point(&self.step, self.n, k - 1);
        self.emitted = k;
        apply_twist(ctx.commanded, &sub)
    }

    fn resync(&mut self, _sent: &Isometry3<f64>, _twist: &Vector6<f64>) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> PaperConfig {
        PaperConfig {
            s_p_m_s: 0.1,
            s_o_rad_s: 0.4,
            n_p_m: 0.002,
            n_o_rad: 0.02,
            command_rate_hz: 90.0,
        }
    }

    #[test]
    fn below_threshold_is_zero() {
        let (p, o) = algorithm1(
            &Vector3::new(0.001, 0.001, 0.0),
            &Vector3::new(0.0, 0.0, 0.019),
            &cfg(),
            1.0,
        );
        assert_eq!(p, Vector3::zeros());
        assert_eq!(o, Vector3::zeros());
        // Exactly at the threshold is still "not above".
        let (p, _) = algorithm1(
            &Vector3::new(0.002, 0.0, 0.0),
            &Vector3::zeros(),
            &cfg(),
            1.0,
        );
        assert_eq!(p, Vector3::zeros());
    }

    #[test]
    fn above_threshold_is_normalised_times_speed() {
        // (3, 4, 0) mm → unit (0.6, 0.8, 0) × 0.1 m/s = (0.06, 0.08, 0).
        let (p, o) = algorithm1(
            &Vector3::new(0.003, 0.004, 0.0),
            &Vector3::new(0.0, -0.5, 0.0),
            &cfg(),
            1.0,
        );
        assert!((p - Vector3::new(0.06, 0.08, 0.0)).norm() < 1e-15, "{p}");
        assert!((o - Vector3::new(0.0, -0.4, 0.0)).norm() < 1e-15, "{o}");
        // The latency scale multiplies the speed.
        let (p, _) = algorithm1(
            &Vector3::new(0.0, 0.0, 1.0),
            &Vector3::zeros(),
            &cfg(),
            0.25,
        );
        assert!((p.z - 0.025).abs() < 1e-15);
    }

    #[test]
    fn linspace_substeps_sum_to_the_step() {
        // 3.5 ms cycle, 90 Hz commands: ⌈2.857·…⌉ = ⌈3.17⌉ = 4 sub-steps.
        let n = substeps(0.0035, 90.0);
        assert_eq!(n, 4);
        assert_eq!(substeps(0.004, 250.0), 1);
        assert_eq!(substeps(0.002, 100.0), 5);
        let step = Vector6::new(0.06, 0.08, 0.0, 0.0, -0.4, 0.0) * (f64::from(n) * 0.0035);
        let mut sum = Vector6::zeros();
        for k in 1..=n {
            let sub = linspace_point(&step, n, k) - linspace_point(&step, n, k - 1);
            // Equal sub-steps of s·T: 0.1 m/s × 3.5 ms = 0.35 mm.
            assert!((sub.fixed_rows::<3>(0).norm() - 0.1 * 0.0035).abs() < 1e-15);
            sum += sub;
        }
        assert!((sum - step).norm() < 1e-15);
    }
}
