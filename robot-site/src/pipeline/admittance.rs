//! The site-side admittance stage of `[contact] mode = "stiffness"` (docs/CONTRACT.md §6.3a,
//! docs/CONTACT.md): the arm yields under contact like a stiffness-controlled arm, with the
//! configured stiffness, while the controller runs plain position control under Mxt.
//!
//! Per cycle, after the motion filter: `commanded = desired ⊕ y`, where the yield `y` follows
//! `K⁻¹ (F − F_bias)` through a first-order lag (the damping, `D = K·yield_time_constant_s`),
//! rate limits and a bound. `F` is the wrist wrench on the tool (the environment pushing the tool,
//! so the tool yields along it), taken to the tool point and into the base frame; `F_bias` is the
//! wrench at clutch-in ([`Admittance::begin`]). Below `deadband_n` (`deadband_nm`) nothing yields:
//! sensor noise never moves the arm.
//!
//! A position-controlled arm is slow (a servo lag of tens of ms) and a surface is stiff (tens of
//! kN/m), so a plain force loop `y = K⁻¹F` has a loop gain `k_env / K` (≈ 50) through that lag
//! and oscillates. The stage therefore acts on the force *predicted at the commanded pose*: the
//! measured force plus `surface_stiffness_n_m` × how far the desired pose lies beyond the measured
//! one along the force, solved for the yield that is consistent with itself (the yield moves
//! the command, which changes the prediction): along the force direction `n`,
//! `f = (|F| + k̂·m) / (1 + k̂·nᵀK⁻¹n)` with `m = (x_meas − x_des)·n`. With `k̂` near the real
//! surface stiffness the command no longer depends on the lagging servo at all; anywhere in
//! roughly `[0.6, 3] × k_env` the loop gain stays below one (overestimating is the safe side).
//! The prediction fades in over one deadband above the deadband, so the yield is continuous.
//! Once the arm has caught up with its command the prediction term vanishes, so the yield ends
//! at `K⁻¹ (F − F_bias)` whatever `k̂`: it adds damping, never stiffness. Against a soft push
//! (a hand on the tool in free space) that damping is large — with the defaults the yield
//! approaches `K⁻¹F` with a time constant of about 1.2 s — while against a stiff surface the
//! same stage settles within tens of ms (the surface closes the loop).
//!
//! Owns: the F/T bias, the yield state and its limits. Must never read a clock (the nominal cycle
//! is its only time), allocate, log, or touch the joint command.

use nalgebra::{Isometry3, Matrix3, Vector3, Vector6};
use serde::{Deserialize, Serialize};

/// Which contact behaviour the site gives the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ContactMode {
    /// Plain position control: the arm is as stiff as the controller makes it; contact shows
    /// as force (the force limit holds, the controller's collision detection alarms).
    Off,
    /// The paper's mode: the arm yields under contact with `stiffness_n_m` / `stiffness_nm_rad`.
    #[default]
    Stiffness,
}

impl ContactMode {
    /// The config / status spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            ContactMode::Off => "off",
            ContactMode::Stiffness => "stiffness",
        }
    }
}

/// Invalid `[contact]` values.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("contact.{key} {problem}")]
pub struct ContactConfigError {
    /// The key under `[contact]`.
    pub key: &'static str,
    /// What is wrong.
    pub problem: String,
}

/// `[contact]` (docs/CONTRACT.md §6.3a). The force limit stays `[pipeline.watchdog] max_force_n`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactConfig {
    /// `"off"` or `"stiffness"` (default, the paper's: all eight tasks ran in stiffness mode).
    pub mode: ContactMode,
    /// Translational stiffness along tool x, y, z, N/m.
    pub stiffness_n_m: [f64; 3],
    /// Rotational stiffness about tool x, y, z, N·m/rad.
    pub stiffness_nm_rad: [f64; 3],
    /// Time constant of the yield (the damping `D = K·τ`), s; 0 = none.
    pub yield_time_constant_s: f64,
    /// Largest yield speed, m/s.
    pub max_yield_speed_m_s: f64,
    /// Without a force above the deadband the yield lets go at least this fast, m/s (and
    /// faster only as the desired pose comes back out of the surface): the speed at which the
    /// command returns to a surface the yield lifted it off.
    pub release_speed_m_s: f64,
    /// Largest yield rotation rate, rad/s.
    pub max_yield_rate_rad_s: f64,
    /// Largest yield, m (the watchdog's force limit over the stiffness is reached first with the
    /// defaults: 60 N / 1000 N/m = 60 mm).
    pub max_yield_m: f64,
    /// Largest yield rotation, rad.
    pub max_yield_rad: f64,
    /// Force below which nothing yields (sensor noise), N.
    pub deadband_n: f64,
    /// Torque below which nothing yields, N·m.
    pub deadband_nm: f64,
    /// Estimate of the surfaces' stiffness `k̂` for the force prediction, N/m; 0 = plain force
    /// loop (only stable with a long `yield_time_constant_s`). Default 100 kN/m: twice the
    /// simulator's table (overestimating keeps the loop stable; it lowers the force by
    /// `k̂ / k_arm`, 10 % with the simulator's arm).
    pub surface_stiffness_n_m: f64,
    /// Position of the tool point relative to the F/T sensor, in the tool frame, m: the torque
    /// the sensor reads about itself is taken to the tool point. Default: the sensor at the tool
    /// point (the default TCP is the flange, where the 1F-FS001-W200 sits).
    pub tcp_from_sensor_m: [f64; 3],
}

impl Default for ContactConfig {
    fn default() -> Self {
        ContactConfig {
            mode: ContactMode::Stiffness,
            stiffness_n_m: [1000.0; 3],
            stiffness_nm_rad: [30.0; 3],
            yield_time_constant_s: 0.01,
            max_yield_speed_m_s: 0.25,
            release_speed_m_s: 0.005,
            max_yield_rate_rad_s: 1.0,
            max_yield_m: 0.08,
            max_yield_rad: 0.5,
            deadband_n: 1.0,
            deadband_nm: 0.1,
            surface_stiffness_n_m: 100_000.0,
            tcp_from_sensor_m: [0.0; 3],
        }
    }
}

impl ContactConfig {
    /// Ranges: stiffnesses > 0 and finite, the rest ≥ 0 and finite, limits > 0.
    pub fn validate(&self) -> Result<(), ContactConfigError> {
        let bad = |key: &'static str, problem: String| Err(ContactConfigError { key, problem });
        for (key, v) in [
            ("stiffness_n_m", &self.stiffness_n_m),
            ("stiffness_nm_rad", &self.stiffness_nm_rad),
        ] {
            if !v.iter().all(|k| k.is_finite() && *k > 0.0) {
                return bad(key, format!("{v:?}: every value must be finite and > 0"));
            }
        }
        for (key, v) in [
            ("max_yield_speed_m_s", self.max_yield_speed_m_s),
            ("release_speed_m_s", self.release_speed_m_s),
            ("max_yield_rate_rad_s", self.max_yield_rate_rad_s),
            ("max_yield_m", self.max_yield_m),
            ("max_yield_rad", self.max_yield_rad),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(key, format!("{v} must be finite and > 0"));
            }
        }
        for (key, v) in [
            ("yield_time_constant_s", self.yield_time_constant_s),
            ("deadband_n", self.deadband_n),
            ("deadband_nm", self.deadband_nm),
            ("surface_stiffness_n_m", self.surface_stiffness_n_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(key, format!("{v} must be finite and >= 0"));
            }
        }
        if !self.tcp_from_sensor_m.iter().all(|v| v.is_finite()) {
            return bad("tcp_from_sensor_m", "must be finite".into());
        }
        Ok(())
    }
}

/// The stage. See the module documentation.
#[derive(Debug, Clone)]
pub struct Admittance {
    cfg: ContactConfig,
    compliance_tool: Matrix3<f64>,
    compliance_rot_tool: Matrix3<f64>,
    bias: [f64; 6],
    /// Base-frame yield `[Δp (m); Δθ (rad)]`.
    yield_: Vector6<f64>,
}

impl Admittance {
    /// A stage for `cfg` (validated by the caller), at rest with no bias.
    pub fn new(cfg: &ContactConfig) -> Self {
        let k = cfg.stiffness_n_m;
        let kr = cfg.stiffness_nm_rad;
        Admittance {
            compliance_tool: Matrix3::from_diagonal(&Vector3::new(
                1.0 / k[0],
                1.0 / k[1],
                1.0 / k[2],
            )),
            compliance_rot_tool: Matrix3::from_diagonal(&Vector3::new(
                1.0 / kr[0],
                1.0 / kr[1],
                1.0 / kr[2],
            )),
            cfg: cfg.clone(),
            bias: [0.0; 6],
            yield_: Vector6::zeros(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &ContactConfig {
        &self.cfg
    }

    /// Whether the stage acts (`mode = "stiffness"`).
    pub fn active(&self) -> bool {
        self.cfg.mode == ContactMode::Stiffness
    }

    /// Clutch-in: the wrench now is the bias (a tool resting on a part, a held object's weight),
    /// and the yield restarts from zero (the last command, yield included, is where the new
    /// epoch's filter starts). A non-finite wrench leaves the bias at zero.
    pub fn begin(&mut self, wrench_tool: &[f64; 6]) {
        self.bias = if wrench_tool.iter().all(|v| v.is_finite()) {
            *wrench_tool
        } else {
            [0.0; 6]
        };
        self.yield_ = Vector6::zeros();
    }

    /// Whether the force less the bias is above the deadband (a finite wrench only).
    pub fn pressed(&self, wrench_tool: &[f64; 6]) -> bool {
        if !wrench_tool.iter().all(|v| v.is_finite()) {
            return false;
        }
        let f: [f64; 3] = std::array::from_fn(|i| wrench_tool[i] - self.bias[i]);
        (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt() > self.cfg.deadband_n
    }

    /// The F/T bias in use (tool frame, N and N·m).
    pub fn bias(&self) -> &[f64; 6] {
        &self.bias
    }

    /// The current yield (base frame, m and rad).
    pub fn yield_twist(&self) -> &Vector6<f64> {
        &self.yield_
    }

    /// One cycle of `dt_s` (the nominal cycle): the yield to add to `desired` (the filter's
    /// output, base frame) for the wrench `wrench_tool` measured at the tool pose `measured`.
    /// Zero when the stage is off; a non-finite wrench yields nothing new (the force watchdog
    /// holds on it).
    pub fn step(
        &mut self,
        wrench_tool: &[f64; 6],
        desired: &Isometry3<f64>,
        measured: &Isometry3<f64>,
        dt_s: f64,
    ) -> Vector6<f64> {
        if !self.active() {
            self.yield_ = Vector6::zeros();
            return self.yield_;
        }
        if !(wrench_tool.iter().all(|v| v.is_finite()) && dt_s.is_finite() && dt_s > 0.0) {
            return self.yield_;
        }
        let w: [f64; 6] = std::array::from_fn(|i| wrench_tool[i] - self.bias[i]);
        let f_tool = Vector3::new(w[0], w[1], w[2]);
        // The sensor reads the torque about itself; about the tool point it is τ − r × F.
        let r = Vector3::from(self.cfg.tcp_from_sensor_m);
        let t_tool = Vector3::new(w[3], w[4], w[5]) - r.cross(&f_tool);
        let rot = desired.rotation.to_rotation_matrix();
        let rm = rot.matrix();
        let f = rm * f_tool;
        let t = rm * t_tool;
        let c = rm * self.compliance_tool * rm.transpose();
        let cr = rm * self.compliance_rot_tool * rm.transpose();

        let dp_target = {
            let mag = f.norm();
            let excess = mag - self.cfg.deadband_n;
            let held = self.yield_.fixed_rows::<3>(0).into_owned();
            // The contact: the force's direction, or while the stage still yields and the force
            // has dropped below the deadband (the arm lifted off by the yield, the servo lagging)
            // the direction it yields in. Releasing the yield then would drive the command back
            // into the surface it just left at the rate limit; the prediction instead holds the
            // command at the measured pose and lets it down at the damping's pace.
            let contact = if excess > 0.0 {
                // The prediction fades in over one deadband at first contact (the yield starts
                // continuous) and acts in full once the stage yields.
                let fade = if self.cfg.deadband_n > 0.0 && held.norm() == 0.0 {
                    (excess / self.cfg.deadband_n).min(1.0)
                } else {
                    1.0
                };
                Some((f / mag, excess, fade))
            } else if held.norm() > 0.0 {
                Some((held / held.norm(), 0.0, 1.0))
            } else {
                None
            };
            match contact {
                Some((n, excess, fade)) => {
                    let k_hat = fade * self.cfg.surface_stiffness_n_m;
                    let m = (measured.translation.vector - desired.translation.vector).dot(&n);
                    let c_nn = n.dot(&(c * n));
                    let f_pred = ((excess + k_hat * m) / (1.0 + k_hat * c_nn)).max(0.0);
                    let target = c * n * f_pred;
                    if excess > 0.0 {
                        target
                    } else {
                        // Without a force the yield never grows, and lets go at least at the
                        // release speed: the command comes back down to the surface that slowly,
                        // and in free space (the desired pose moving on along the normal) the
                        // held yield is gone within its size over that speed.
                        let held_n = held.norm();
                        let most = (held_n - self.cfg.release_speed_m_s * dt_s).max(0.0);
                        if target.norm() > most {
                            held * (most / held_n)
                        } else {
                            target
                        }
                    }
                }
                None => Vector3::zeros(),
            }
        };
        let dr_target = {
            let mag = t.norm();
            let excess = mag - self.cfg.deadband_nm;
            if excess > 0.0 {
                cr * (t / mag * excess)
            } else {
                Vector3::zeros()
            }
        };

        let alpha = if self.cfg.yield_time_constant_s > 0.0 {
            1.0 - (-dt_s / self.cfg.yield_time_constant_s).exp()
        } else {
            1.0
        };
        let p = self.yield_.fixed_rows::<3>(0).into_owned();
        let q = self.yield_.fixed_rows::<3>(3).into_owned();
        let p_new = limited(
            p,
            (dp_target - p) * alpha,
            self.cfg.max_yield_speed_m_s * dt_s,
            self.cfg.max_yield_m,
        );
        let q_new = limited(
            q,
            (dr_target - q) * alpha,
            self.cfg.max_yield_rate_rad_s * dt_s,
            self.cfg.max_yield_rad,
        );
        self.yield_ = Vector6::new(p_new.x, p_new.y, p_new.z, q_new.x, q_new.y, q_new.z);
        self.yield_
    }
}

impl Admittance {
    /// The safety layer or the edge guard sent less than was asked: `shortfall` = asked ⊖ sent
    /// (base frame `[Δp; Δθ]`). The part of it along this cycle's change of the yield (from
    /// `before`) was not realised, so the yield becomes what was sent: the next cycle asks for
    /// the rest again. Without this the core's resync of the filter to "sent minus the yield"
    /// took the unrealised yield into the filter, which then went on into the contact (a hit
    /// with the joint acceleration caps acting never yielded at all). Translation and rotation
    /// separately; a shortfall against the change (or across it) leaves the yield as it is.
    pub fn keep_realised(&mut self, before: &Vector6<f64>, shortfall: &Vector6<f64>) {
        let mut y = self.yield_;
        for r in [0, 3] {
            let dy = y.fixed_rows::<3>(r) - before.fixed_rows::<3>(r);
            let n2 = dy.norm_squared();
            if n2.is_nan() || n2 <= 0.0 {
                continue;
            }
            let k = (shortfall.fixed_rows::<3>(r).dot(&dy) / n2).clamp(0.0, 1.0);
            if k.is_finite() {
                let kept = y.fixed_rows::<3>(r) - dy * k;
                y.fixed_rows_mut::<3>(r).copy_from(&kept);
            }
        }
        self.yield_ = y;
    }
}

/// `x + step`, the step at most `max_step` long and the result at most `max_norm` long.
fn limited(x: Vector3<f64>, step: Vector3<f64>, max_step: f64, max_norm: f64) -> Vector3<f64> {
    let s = step.norm();
    let step = if s > max_step {
        step * (max_step / s)
    } else {
        step
    };
    let y = x + step;
    let n = y.norm();
    if n > max_norm { y * (max_norm / n) } else { y }
}

#[cfg(test)]
mod tests {
    //! The stage alone on an injected clock (each `step` is one nominal cycle).
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    const DT: f64 = 0.0035;

    fn down() -> Isometry3<f64> {
        // Tool z pointing down (a half turn about base y), as at the RV-5AS home pose.
        Isometry3::from_parts(
            Translation3::new(0.5, 0.0, 0.3),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI),
        )
    }

    /// The plain law (no surface prediction), so the yield is exactly first order.
    fn cfg() -> ContactConfig {
        ContactConfig {
            yield_time_constant_s: 0.05,
            surface_stiffness_n_m: 0.0,
            ..ContactConfig::default()
        }
    }

    /// The base-frame wrench `f_base` as the sensor reports it (tool frame) at `pose`.
    fn sensed(pose: &Isometry3<f64>, f_base: Vector3<f64>) -> [f64; 6] {
        let f = pose.rotation.inverse() * f_base;
        [f.x, f.y, f.z, 0.0, 0.0, 0.0]
    }

    #[test]
    fn a_yield_the_caps_did_not_let_through_stays_in_the_stage() {
        let mut a = Admittance::new(&cfg());
        let x = down();
        a.begin(&[0.0; 6]);
        let w = sensed(&x, Vector3::new(0.0, 0.0, 21.0));
        let before = *a.yield_twist();
        let y = a.step(&w, &x, &x, DT);
        assert!(y[2] > 1e-5, "{y}");
        // Only a quarter of the change was sent (the rest is the shortfall along it): the
        // yield is the quarter, and the next step goes on from there.
        let mut short = Vector6::zeros();
        short[2] = 0.75 * y[2];
        a.keep_realised(&before, &short);
        assert!(
            (a.yield_twist()[2] - 0.25 * y[2]).abs() < 1e-15,
            "{}",
            a.yield_twist()
        );
        // A shortfall across or against the change keeps the yield; more than the change
        // takes it all back, never past where it was.
        let kept = *a.yield_twist();
        let mut across = Vector6::zeros();
        across[0] = 0.01;
        across[2] = -0.01;
        a.keep_realised(
            &(kept - Vector6::new(0.0, 0.0, 1e-4, 0.0, 0.0, 0.0)),
            &across,
        );
        assert_eq!(*a.yield_twist(), kept);
        let mut all = Vector6::zeros();
        all[2] = 1.0;
        a.keep_realised(&before, &all);
        assert_eq!(*a.yield_twist(), before);
    }

    #[test]
    fn a_step_force_yields_first_order_to_the_force_over_the_stiffness() {
        let cfg = cfg();
        let mut a = Admittance::new(&cfg);
        let x = down();
        a.begin(&[0.0; 6]);
        // 11 N upward on the tool; the measured pose is the desired one (no servo lag).
        let w = sensed(&x, Vector3::new(0.0, 0.0, 11.0));
        let want = (11.0 - cfg.deadband_n) / 1000.0;
        let tau_cycles = (cfg.yield_time_constant_s / DT).round() as usize;
        let mut at_tau = 0.0;
        let mut y = Vector6::zeros();
        for k in 1..=20 * tau_cycles {
            y = a.step(&w, &x, &x, DT);
            if k == tau_cycles {
                at_tau = y[2];
            }
            // Monotonic, never past the equilibrium, only along the force.
            assert!(y[2] >= 0.0 && y[2] <= want + 1e-12, "{y}");
            assert!(y[0].abs() < 1e-12 && y[1].abs() < 1e-12);
        }
        // First order: 1 − 1/e of the way after one time constant, there after twenty.
        assert!(
            (at_tau / want - (1.0 - (-1.0f64).exp())).abs() < 0.02,
            "{at_tau} of {want}"
        );
        assert!((y[2] - want).abs() < 1e-6, "{} vs {want}", y[2]);
        // The yield is K⁻¹ per axis: 5 N along base x at half the stiffness there.
        let soft_x = ContactConfig {
            // Tool z is base −z; tool x is base −x at this pose: soften tool x.
            stiffness_n_m: [500.0, 1000.0, 1000.0],
            ..cfg.clone()
        };
        let mut b = Admittance::new(&soft_x);
        let w = sensed(&x, Vector3::new(6.0, 0.0, 0.0));
        for _ in 0..20 * tau_cycles {
            y = b.step(&w, &x, &x, DT);
        }
        assert!((y[0] - 5.0 / 500.0).abs() < 1e-6, "{y}");
        // With the surface prediction (the default) and an arm that follows the command
        // (measured = desired ⊕ yield), the same force ends at the same yield: the prediction
        // only adds damping (k̂·dt per cycle), never stiffness.
        let mut c = Admittance::new(&ContactConfig::default());
        c.begin(&[0.0; 6]);
        let w = sensed(&x, Vector3::new(0.0, 0.0, 11.0));
        let mut measured = x;
        let mut prev = 0.0;
        // Slow in free space: about 1.2 s per e-fold with the defaults (k̂ / K = 100 cycles,
        // through the 10 ms lag).
        for _ in 0..6000 {
            y = c.step(&w, &x, &measured, DT);
            measured = crate::pipeline::filter::apply_twist(&x, &y);
            assert!(y[2] >= prev - 1e-15, "not monotonic: {} after {prev}", y[2]);
            prev = y[2];
        }
        assert!((y[2] - want).abs() < 1e-6, "{} vs {want}", y[2]);
    }

    #[test]
    fn the_bias_taken_at_clutch_in_is_removed() {
        let mut a = Admittance::new(&cfg());
        let x = down();
        // Resting on a part with 8 N at clutch-in: nothing yields while that stays.
        let rest = sensed(&x, Vector3::new(0.0, 0.0, 8.0));
        a.begin(&rest);
        for _ in 0..500 {
            let y = a.step(&rest, &x, &x, DT);
            assert_eq!(y, Vector6::zeros());
        }
        // Pressing 5 N more yields for those 5 N only.
        let more = sensed(&x, Vector3::new(0.0, 0.0, 13.0));
        let mut y = Vector6::zeros();
        for _ in 0..2000 {
            y = a.step(&more, &x, &x, DT);
        }
        assert!((y[2] - 4.0 / 1000.0).abs() < 1e-6, "{y}");
        // Without the bias the same reading yields for all of it.
        let mut b = Admittance::new(&cfg());
        b.begin(&[0.0; 6]);
        for _ in 0..2000 {
            y = b.step(&more, &x, &x, DT);
        }
        assert!((y[2] - 12.0 / 1000.0).abs() < 1e-6, "{y}");
        // A new clutch-in restarts the yield and takes the new bias.
        b.begin(&more);
        assert_eq!(*b.yield_twist(), Vector6::zeros());
        assert_eq!(b.step(&more, &x, &x, DT), Vector6::zeros());
    }

    #[test]
    fn yield_speed_rotation_rate_and_size_are_limited() {
        let cfg = ContactConfig {
            yield_time_constant_s: 0.0,
            surface_stiffness_n_m: 0.0,
            ..ContactConfig::default()
        };
        let mut a = Admittance::new(&cfg);
        let x = down();
        a.begin(&[0.0; 6]);
        // 500 N wants 0.5 m: at most max speed × cycle per cycle, at most max_yield_m in all.
        let w = sensed(&x, Vector3::new(0.0, 0.0, 500.0));
        let mut prev = 0.0;
        for _ in 0..400 {
            let y = a.step(&w, &x, &x, DT);
            assert!(
                y[2] - prev <= cfg.max_yield_speed_m_s * DT + 1e-12,
                "{}",
                y[2] - prev
            );
            prev = y[2];
        }
        assert!((prev - cfg.max_yield_m).abs() < 1e-12, "{prev}");
        // A torque: rotation rate and size bounded the same way.
        let mut b = Admittance::new(&cfg);
        b.begin(&[0.0; 6]);
        let tq = [0.0, 0.0, 0.0, 0.0, 0.0, 100.0];
        let mut prev = Vector3::zeros();
        for _ in 0..400 {
            let y = b.step(&tq, &x, &x, DT);
            let r = y.fixed_rows::<3>(3).into_owned();
            assert!((r - prev).norm() <= cfg.max_yield_rate_rad_s * DT + 1e-12);
            prev = r;
        }
        assert!((prev.norm() - cfg.max_yield_rad).abs() < 1e-12, "{prev}");
        // Below the deadband (sensor noise) nothing moves.
        let mut c = Admittance::new(&cfg);
        c.begin(&[0.0; 6]);
        let noise = [0.3, -0.4, 0.5, 0.01, -0.02, 0.03];
        assert_eq!(c.step(&noise, &x, &x, DT), Vector6::zeros());
    }

    #[test]
    fn the_prediction_holds_the_command_back_where_the_desired_pose_lies_beyond_the_surface() {
        // The servo lags 5 mm behind a desired pose moving down into a surface: the measured
        // 3 N is about to become 250 N. The yield brings the command back near the measured
        // pose at once instead of waiting for the force.
        let cfg = ContactConfig {
            yield_time_constant_s: 0.0,
            max_yield_speed_m_s: 10.0,
            ..ContactConfig::default()
        };
        let mut a = Admittance::new(&cfg);
        let desired = down();
        let mut measured = desired;
        measured.translation.vector.z += 0.005;
        a.begin(&[0.0; 6]);
        let w = sensed(&measured, Vector3::new(0.0, 0.0, 3.0));
        let y = a.step(&w, &desired, &measured, DT);
        let k_hat = cfg.surface_stiffness_n_m;
        let want = (2.0 + k_hat * 0.005) / (1.0 + k_hat / 1000.0) / 1000.0;
        assert!((y[2] - want).abs() < 1e-9, "{} vs {want}", y[2]);
        assert!(y[2] > 0.0045, "{y}");
        // Without a surface estimate: only the measured force yields.
        let plain = ContactConfig {
            surface_stiffness_n_m: 0.0,
            ..cfg
        };
        let mut b = Admittance::new(&plain);
        b.begin(&[0.0; 6]);
        let y = b.step(&w, &desired, &measured, DT);
        assert!((y[2] - 2.0 / 1000.0).abs() < 1e-9, "{y}");
    }

    #[test]
    fn a_force_dropping_below_the_deadband_does_not_release_the_yield_into_the_surface() {
        // Pressed: the desired pose 2 mm below the measured one, 3 N. The yield holds the
        // command near the measured pose.
        let cfg = ContactConfig {
            yield_time_constant_s: 0.0,
            ..ContactConfig::default()
        };
        let mut a = Admittance::new(&cfg);
        let desired = down();
        let mut measured = desired;
        measured.translation.vector.z += 0.002;
        a.begin(&[0.0; 6]);
        let w = sensed(&measured, Vector3::new(0.0, 0.0, 3.0));
        let mut y = Vector6::zeros();
        for _ in 0..50 {
            y = a.step(&w, &desired, &measured, DT);
        }
        assert!(y[2] > 0.0019, "{y}");
        // The arm lifts off (the servo overshot the yield): no force, the desired pose still
        // below. The yield lets go at the release speed (the command comes down to the surface
        // at 5 mm/s) instead of dropping to zero at the rate limit, which would drive the
        // command 2 mm down at 0.25 m/s; it never grows without a force.
        let held = y[2];
        for k in 0..50 {
            let before = a.yield_twist()[2];
            y = a.step(&[0.0; 6], &desired, &measured, DT);
            let released = before - y[2];
            // (The first cycle also drops the 2 N over the deadband from the prediction:
            // 2 N / (1 + k̂/K) = 0.02 mm.)
            assert!(
                (0.0..=2.5e-5).contains(&released),
                "released {} mm in cycle {k}",
                released * 1e3
            );
        }
        assert!(
            y[2] > held - 50.0 * cfg.release_speed_m_s * DT - 2.5e-5,
            "{y}"
        );
        // In free space with the desired pose moving on along the normal, the held yield is
        // gone within its size over the release speed.
        let mut deeper = desired;
        deeper.translation.vector.z -= 0.05;
        for _ in 0..((held / (cfg.release_speed_m_s * DT)).ceil() as usize) {
            y = a.step(&[0.0; 6], &deeper, &measured, DT);
        }
        assert_eq!(y, Vector6::zeros());
        // Again pressed, then the desired pose comes up above the measured one (the operator
        // withdraws): released at once.
        for _ in 0..50 {
            y = a.step(&w, &desired, &measured, DT);
        }
        assert!(y[2] > 0.0019, "{y}");
        // The desired pose comes up above the measured one (the operator withdraws): released.
        let mut up = desired;
        up.translation.vector.z += 0.004;
        for _ in 0..50 {
            y = a.step(&[0.0; 6], &up, &measured, DT);
        }
        assert_eq!(y, Vector6::zeros());
    }

    #[test]
    fn off_never_yields_and_bad_values_are_refused_by_name() {
        let off = ContactConfig {
            mode: ContactMode::Off,
            ..ContactConfig::default()
        };
        let mut a = Admittance::new(&off);
        let x = down();
        a.begin(&[0.0; 6]);
        let w = sensed(&x, Vector3::new(0.0, 0.0, 50.0));
        assert_eq!(a.step(&w, &x, &x, DT), Vector6::zeros());
        assert!(!a.active());
        // A non-finite wrench changes nothing.
        let mut b = Admittance::new(&ContactConfig::default());
        b.begin(&[f64::NAN; 6]);
        assert_eq!(*b.bias(), [0.0; 6]);
        let y = b.step(&[f64::NAN; 6], &x, &x, DT);
        assert_eq!(y, Vector6::zeros());
        for (c, key) in [
            (
                ContactConfig {
                    stiffness_n_m: [1000.0, 0.0, 1000.0],
                    ..ContactConfig::default()
                },
                "stiffness_n_m",
            ),
            (
                ContactConfig {
                    stiffness_nm_rad: [f64::NAN, 1.0, 1.0],
                    ..ContactConfig::default()
                },
                "stiffness_nm_rad",
            ),
            (
                ContactConfig {
                    max_yield_m: 0.0,
                    ..ContactConfig::default()
                },
                "max_yield_m",
            ),
            (
                ContactConfig {
                    deadband_n: -1.0,
                    ..ContactConfig::default()
                },
                "deadband_n",
            ),
        ] {
            let e = c.validate().unwrap_err();
            assert_eq!(e.key, key);
            assert!(e.to_string().starts_with(&format!("contact.{key}")), "{e}");
        }
        assert!(ContactConfig::default().validate().is_ok());
    }
}
