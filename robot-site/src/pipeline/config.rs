//! Pipeline configuration: one plain struct per stage, with defaults and [`PipelineConfig::validate`].
//!
//! Owns: every tunable of the pipeline, its default and its admissible range. The structs derive
//! `serde::Deserialize` with `deny_unknown_fields` and `default`, so the site's TOML loader can map
//! a `[pipeline]` table straight into them (a misspelt key is an error naming the key), and
//! `serde::Serialize`, so `print-config` prints them as the same table.
//! Must never: read files or the environment, or be consulted per cycle for anything but plain
//! field reads (validation runs once, in [`crate::pipeline::Pipeline::new`]).
//!
//! Units are in the names: `_s` seconds, `_m` metres, `_rad` radians, `_hz` hertz, `_n` newtons.

use serde::{Deserialize, Serialize};
use teleop_protocol::messages::FilterKind;
use thiserror::Error;

/// A configuration value out of range; `field` is the dotted path, e.g. `smooth.k_pos_per_s`.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ConfigError {
    /// The value must be finite and strictly positive.
    #[error("{field} = {value}: must be finite and > 0")]
    NotPositive {
        /// Dotted field path.
        field: &'static str,
        /// The offending value.
        value: f64,
    },
    /// The value must lie in `[min, max]`.
    #[error("{field} = {value}: must lie in [{min}, {max}]")]
    OutOfRange {
        /// Dotted field path.
        field: &'static str,
        /// The offending value.
        value: f64,
        /// Inclusive lower bound.
        min: f64,
        /// Inclusive upper bound.
        max: f64,
    },
    /// Two values that must be ordered are not (e.g. deadband off ≥ on).
    #[error("{field}: {reason}")]
    Inconsistent {
        /// Dotted field path.
        field: &'static str,
        /// What is wrong.
        reason: &'static str,
    },
}

fn positive(field: &'static str, value: f64) -> Result<(), ConfigError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::NotPositive { field, value })
    }
}

fn in_range(field: &'static str, value: f64, min: f64, max: f64) -> Result<(), ConfigError> {
    if value.is_finite() && (min..=max).contains(&value) {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            min,
            max,
        })
    }
}

/// Whole-pipeline configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Nominal controller cycle (s); every per-cycle limit uses this, never elapsed time.
    /// 3.5 ms for the CR800-D. The site sets it from `controller.cycle_ms`, so it is not printed
    /// (`print-config` shows `controller.cycle_ms`).
    #[serde(skip_serializing)]
    pub cycle_s: f64,
    /// Selected motion filter.
    pub filter: FilterKind,
    /// Command intake gates.
    pub intake: IntakeConfig,
    /// Watchdogs and the hold (braking) profile.
    pub watchdog: WatchdogConfig,
    /// Algorithm 1 parameters.
    pub paper: PaperConfig,
    /// Smooth filter parameters.
    pub smooth: SmoothConfig,
    /// Safety layer after the filter.
    pub safety: SafetyConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            cycle_s: 0.0035,
            filter: FilterKind::Smooth,
            intake: IntakeConfig::default(),
            watchdog: WatchdogConfig::default(),
            paper: PaperConfig::default(),
            smooth: SmoothConfig::default(),
            safety: SafetyConfig::default(),
        }
    }
}

impl PipelineConfig {
    /// Checks every range; the pipeline refuses to start on the first error.
    pub fn validate(&self) -> Result<(), ConfigError> {
        in_range("cycle_s", self.cycle_s, 0.0005, 0.1)?;
        self.intake.validate()?;
        self.watchdog.validate()?;
        self.paper.validate()?;
        self.smooth.validate()?;
        self.safety.validate()
    }
}

/// Intake gates (docs/CONTRACT.md §6.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntakeConfig {
    /// A command whose age on the site clock exceeds the link's one-way latency by more than
    /// this is dropped (`age − link > max_age_s` → stale); above 500 ms it always is.
    pub max_age_s: f64,
    /// A command stamped further than this in the site's future is dropped (clock sync broken).
    pub max_future_s: f64,
    /// The first engaged command of a clutch epoch must lie within this distance of the epoch's
    /// origin (`|Δp|`, m), or the epoch is refused (docs/CONTRACT.md §6.1).
    pub epoch_origin_max_m: f64,
    /// The same for the rotation (`|Δr|`, rad).
    pub epoch_origin_max_rad: f64,
}

impl Default for IntakeConfig {
    fn default() -> Self {
        IntakeConfig {
            max_age_s: 0.150,
            max_future_s: 0.100,
            epoch_origin_max_m: 0.02,
            epoch_origin_max_rad: 0.1,
        }
    }
}

impl IntakeConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        in_range("intake.max_age_s", self.max_age_s, 0.001, 10.0)?;
        in_range("intake.max_future_s", self.max_future_s, 0.0, 10.0)?;
        in_range(
            "intake.epoch_origin_max_m",
            self.epoch_origin_max_m,
            0.0,
            0.5,
        )?;
        in_range(
            "intake.epoch_origin_max_rad",
            self.epoch_origin_max_rad,
            0.0,
            1.0,
        )
    }
}

/// Watchdogs and the braking profile of `holding` / `estop`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WatchdogConfig {
    /// No accepted command for this long while engaged → `holding` (trips at exactly this age).
    pub hold_after_s: f64,
    /// `|F|` of the tool wrench above this → `holding` (`force_limit`).
    pub max_force_n: f64,
    /// Braking deceleration as a fraction of each joint's acceleration limit.
    pub brake_acc_frac: f64,
    /// Time for the braking deceleration to ramp from 0 to its maximum (sets the jerk), s.
    pub brake_ramp_s: f64,
}

impl Default for WatchdogConfig {
    fn default() -> Self {
        WatchdogConfig {
            hold_after_s: 0.100,
            max_force_n: 60.0,
            brake_acc_frac: 0.8,
            brake_ramp_s: 0.03,
        }
    }
}

impl WatchdogConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        in_range("watchdog.hold_after_s", self.hold_after_s, 0.005, 10.0)?;
        positive("watchdog.max_force_n", self.max_force_n)?;
        in_range("watchdog.brake_acc_frac", self.brake_acc_frac, 0.05, 1.0)?;
        in_range("watchdog.brake_ramp_s", self.brake_ramp_s, 0.0, 1.0)
    }
}

/// Algorithm 1 of Rosen & Jha. The paper publishes no numeric values; these defaults are ours
/// (see [`crate::pipeline::paper`] for the interpretation of each symbol).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PaperConfig {
    /// `s_p`: commanded translation speed when above the noise threshold, m/s.
    pub s_p_m_s: f64,
    /// `s_o`: commanded rotation speed when above the noise threshold, rad/s.
    pub s_o_rad_s: f64,
    /// `n_p`: position noise threshold (deadband on `‖Δp‖`), m.
    pub n_p_m: f64,
    /// `n_o`: orientation noise threshold (deadband on `‖Δr‖`), rad.
    pub n_o_rad: f64,
    /// `f`: the operator command rate the linspace is sized for, Hz (docs/CONTRACT.md §7: 90 Hz).
    pub command_rate_hz: f64,
}

impl Default for PaperConfig {
    fn default() -> Self {
        PaperConfig {
            s_p_m_s: 0.15,
            s_o_rad_s: 0.5,
            n_p_m: 0.002,
            n_o_rad: 0.02,
            command_rate_hz: 90.0,
        }
    }
}

impl PaperConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        in_range("paper.s_p_m_s", self.s_p_m_s, 1e-4, 2.0)?;
        in_range("paper.s_o_rad_s", self.s_o_rad_s, 1e-4, 6.0)?;
        in_range("paper.n_p_m", self.n_p_m, 0.0, 0.1)?;
        in_range("paper.n_o_rad", self.n_o_rad, 0.0, 1.0)?;
        in_range("paper.command_rate_hz", self.command_rate_hz, 1.0, 2000.0)
    }
}

/// The smooth filter (see [`crate::pipeline::smooth`] for the stages and the reasoning).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SmoothConfig {
    /// One Euro `mincutoff` for position, Hz.
    pub euro_mincutoff_pos_hz: f64,
    /// One Euro `β` for position, Hz per (m/s).
    pub euro_beta_pos_s_per_m: f64,
    /// One Euro `mincutoff` for orientation, Hz.
    pub euro_mincutoff_rot_hz: f64,
    /// One Euro `β` for orientation, Hz per (rad/s).
    pub euro_beta_rot_s_per_rad: f64,
    /// One Euro derivative cutoff, Hz (both channels).
    pub euro_dcutoff_hz: f64,
    /// Cutoff of the low-pass on the feed-forward velocity, Hz.
    pub ff_cutoff_hz: f64,
    /// Centre of the tremor notch on the target samples, Hz (0: none). Physiological tremor
    /// (8–12 Hz) taken out before the One Euro, so it neither rides on the reference (where
    /// the servo-lag lead amplifies it ≈ 4× at 10 Hz) nor on the feed-forward.
    pub tremor_notch_hz: f64,
    /// Quality factor of that notch (its −3 dB width is `tremor_notch_hz / tremor_notch_q`).
    pub tremor_notch_q: f64,
    /// Longest extrapolation of the filtered target along the feed-forward velocity, s.
    pub extrapolate_max_s: f64,
    /// One Euro lag compensation: the target is also extrapolated by this fraction of the One
    /// Euro's own ramp lag `1/(2π f_c)` at its current cut-off (0 = off, 1 = the whole lag).
    pub euro_lag_comp: f64,
    /// Longest One Euro lag compensation, s.
    pub euro_lag_comp_max_s: f64,
    /// Glitch gate: a target sample that jumps more than this from the previous one is held…
    pub glitch_jump_m: f64,
    /// … (same for orientation) …
    pub glitch_jump_rad: f64,
    /// … until the jump has persisted this long (then it is a real move and is accepted), s.
    pub glitch_confirm_s: f64,
    /// Deadband: motion starts when the position error exceeds this, m.
    pub deadband_on_m: f64,
    /// Deadband: motion stops when the position error is below this (and the target is still), m.
    pub deadband_off_m: f64,
    /// Deadband on orientation error, on, rad.
    pub deadband_on_rad: f64,
    /// Deadband on orientation error, off, rad.
    pub deadband_off_rad: f64,
    /// Target speed below which the target counts as still (deadband may switch off, and the
    /// feed-forward fades out below twice this), m/s.
    pub still_speed_m_s: f64,
    /// The same for the angular speed, rad/s.
    pub still_speed_rad_s: f64,
    /// Proportional gain on the position error, 1/s (DROID: 5; 8 overshoots a 20 mm step by
    /// 3–4 mm under the 20 m/s³ jerk limit, and by 8.6 mm under 15 m/s³).
    pub k_pos_per_s: f64,
    /// Proportional gain on the orientation error, 1/s (DROID: 2).
    pub k_rot_per_s: f64,
    /// Cartesian speed limit `v_max`, m/s (before the latency scale). Default 0.35 (at 0.25 it
    /// was the largest share of the lag: the law saturated on ordinary hand motions); the
    /// configuration-aware joint limit and the safety layer still bound every joint.
    pub v_max_m_s: f64,
    /// Angular speed limit, rad/s.
    pub w_max_rad_s: f64,
    /// Cartesian acceleration limit `a_max`, m/s².
    pub a_max_m_s2: f64,
    /// Angular acceleration limit, rad/s².
    pub alpha_max_rad_s2: f64,
    /// Cartesian jerk limit `j_max`, m/s³.
    pub j_max_m_s3: f64,
    /// Angular jerk limit, rad/s³.
    pub j_rot_max_rad_s3: f64,
    /// Configuration-aware limit: each joint may use at most this fraction of its speed limit.
    pub joint_speed_frac: f64,
    /// Servo-lag lead for translation, s: the pose sent is `p + L·v` (0 disables). It cancels
    /// the ramp-following lag of the position servo (critically damped, `L = 2/ωn` + Mxt filter
    /// time). The default 67 ms is the simulator's J1–J3 servo (2/35 s + 10 ms); identify it on
    /// the real arm with a ramp test.
    pub servo_lag_pos_s: f64,
    /// Servo-lag lead for orientation, s (simulator wrist: 2/60 s + 10 ms).
    pub servo_lag_rot_s: f64,
}

impl Default for SmoothConfig {
    fn default() -> Self {
        SmoothConfig {
            euro_mincutoff_pos_hz: 1.0,
            euro_beta_pos_s_per_m: 60.0,
            euro_mincutoff_rot_hz: 1.0,
            euro_beta_rot_s_per_rad: 10.0,
            euro_dcutoff_hz: 2.0,
            ff_cutoff_hz: 6.0,
            tremor_notch_hz: 10.0,
            tremor_notch_q: 0.8,
            extrapolate_max_s: 0.03,
            euro_lag_comp: 0.0,
            euro_lag_comp_max_s: 0.0,
            // 5 mm + 1 m/s·Tₑ = 16 mm between 90 Hz samples (a hand at 1.45 m/s, four times the
            // arm's v_max): the tracker's 2–5 cm glitches are held back
            // (docs/reference/filtering.md stage 1: a 2 cm floor). A 30 mm gate lets the 2–4 cm
            // ones through: one at a placement's slow descent drove the command 3 mm below the
            // target into the support (fixtures eval: 143 N).
            glitch_jump_m: 0.005,
            glitch_jump_rad: 0.3,
            glitch_confirm_s: 0.15,
            deadband_on_m: 0.001,
            deadband_off_m: 0.0003,
            deadband_on_rad: 0.01,
            deadband_off_rad: 0.003,
            still_speed_m_s: 0.004,
            still_speed_rad_s: 0.03,
            // smooth.rs, "Where the lag was": 5.5 /s, 0.35 m/s and 15 m/s³ instead of the
            // slower set's 5 /s, 0.25 m/s and 20 m/s³ (`smooth~slow`): lag 154 → 77 ms in the
            // eval with less executed jerk, both without the tremor notch (62 ms with it).
            // 0.35 m/s is the lowest limit that no longer clips the eval's hand motions (0.4 and
            // 0.5 give the same lag); the stop after a link loss is bounded by
            // v_max·(hold_after + 1 cycle) plus the joint brake's distance (docs/SAFETY.md §3).
            // A cell with a person inside the safeguarded space sets 0.25 (ISO 10218-1, T1).
            k_pos_per_s: 5.5,
            k_rot_per_s: 5.0,
            v_max_m_s: 0.35,
            w_max_rad_s: 1.0,
            a_max_m_s2: 1.5,
            alpha_max_rad_s2: 4.0,
            j_max_m_s3: 15.0,
            j_rot_max_rad_s3: 60.0,
            joint_speed_frac: 0.8,
            servo_lag_pos_s: 0.067,
            servo_lag_rot_s: 0.043,
        }
    }
}

impl SmoothConfig {
    /// A slower parameter set: gain 5 /s, `v_max` 0.25 m/s, jerk 20 m/s³, a 30 mm glitch gate,
    /// no tremor notch and a 4 Hz feed-forward (154 ms lag in the eval against the defaults'
    /// 62 ms; smooth.rs, "Where the lag was"). `eval` runs it as `smooth~slow` beside `smooth` on
    /// the same loop and simulator.
    pub fn slow() -> Self {
        SmoothConfig {
            euro_mincutoff_pos_hz: 1.0,
            euro_beta_pos_s_per_m: 60.0,
            euro_mincutoff_rot_hz: 1.0,
            euro_beta_rot_s_per_rad: 10.0,
            euro_dcutoff_hz: 2.0,
            ff_cutoff_hz: 4.0,
            tremor_notch_hz: 0.0,
            tremor_notch_q: 0.8,
            extrapolate_max_s: 0.03,
            euro_lag_comp: 0.0,
            euro_lag_comp_max_s: 0.0,
            glitch_jump_m: 0.03,
            glitch_jump_rad: 0.3,
            glitch_confirm_s: 0.15,
            deadband_on_m: 0.001,
            deadband_off_m: 0.0003,
            deadband_on_rad: 0.01,
            deadband_off_rad: 0.003,
            still_speed_m_s: 0.004,
            still_speed_rad_s: 0.03,
            k_pos_per_s: 5.0,
            k_rot_per_s: 5.0,
            v_max_m_s: 0.25,
            w_max_rad_s: 1.0,
            a_max_m_s2: 1.5,
            alpha_max_rad_s2: 4.0,
            j_max_m_s3: 20.0,
            j_rot_max_rad_s3: 60.0,
            joint_speed_frac: 0.8,
            servo_lag_pos_s: 0.067,
            servo_lag_rot_s: 0.043,
        }
    }
}

impl SmoothConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        positive("smooth.euro_mincutoff_pos_hz", self.euro_mincutoff_pos_hz)?;
        in_range(
            "smooth.euro_beta_pos_s_per_m",
            self.euro_beta_pos_s_per_m,
            0.0,
            1e5,
        )?;
        positive("smooth.euro_mincutoff_rot_hz", self.euro_mincutoff_rot_hz)?;
        in_range(
            "smooth.euro_beta_rot_s_per_rad",
            self.euro_beta_rot_s_per_rad,
            0.0,
            1e5,
        )?;
        positive("smooth.euro_dcutoff_hz", self.euro_dcutoff_hz)?;
        positive("smooth.ff_cutoff_hz", self.ff_cutoff_hz)?;
        in_range("smooth.tremor_notch_hz", self.tremor_notch_hz, 0.0, 40.0)?;
        // Above 0.5: the notch's `G` is written for the underdamped case.
        in_range("smooth.tremor_notch_q", self.tremor_notch_q, 0.51, 20.0)?;
        in_range("smooth.extrapolate_max_s", self.extrapolate_max_s, 0.0, 0.2)?;
        in_range("smooth.euro_lag_comp", self.euro_lag_comp, 0.0, 1.0)?;
        in_range(
            "smooth.euro_lag_comp_max_s",
            self.euro_lag_comp_max_s,
            0.0,
            0.2,
        )?;
        positive("smooth.glitch_jump_m", self.glitch_jump_m)?;
        positive("smooth.glitch_jump_rad", self.glitch_jump_rad)?;
        in_range("smooth.glitch_confirm_s", self.glitch_confirm_s, 0.0, 2.0)?;
        in_range("smooth.deadband_on_m", self.deadband_on_m, 0.0, 0.05)?;
        in_range("smooth.deadband_off_m", self.deadband_off_m, 0.0, 0.05)?;
        in_range("smooth.deadband_on_rad", self.deadband_on_rad, 0.0, 0.5)?;
        in_range("smooth.deadband_off_rad", self.deadband_off_rad, 0.0, 0.5)?;
        if self.deadband_off_m > self.deadband_on_m || self.deadband_off_rad > self.deadband_on_rad
        {
            return Err(ConfigError::Inconsistent {
                field: "smooth.deadband_off_*",
                reason: "the off threshold must not exceed the on threshold (hysteresis)",
            });
        }
        in_range("smooth.still_speed_m_s", self.still_speed_m_s, 1e-6, 1.0)?;
        in_range(
            "smooth.still_speed_rad_s",
            self.still_speed_rad_s,
            1e-6,
            1.0,
        )?;
        positive("smooth.k_pos_per_s", self.k_pos_per_s)?;
        positive("smooth.k_rot_per_s", self.k_rot_per_s)?;
        in_range("smooth.v_max_m_s", self.v_max_m_s, 1e-3, 2.0)?;
        in_range("smooth.w_max_rad_s", self.w_max_rad_s, 1e-3, 6.0)?;
        positive("smooth.a_max_m_s2", self.a_max_m_s2)?;
        positive("smooth.alpha_max_rad_s2", self.alpha_max_rad_s2)?;
        positive("smooth.j_max_m_s3", self.j_max_m_s3)?;
        positive("smooth.j_rot_max_rad_s3", self.j_rot_max_rad_s3)?;
        in_range("smooth.joint_speed_frac", self.joint_speed_frac, 0.05, 1.0)?;
        in_range("smooth.servo_lag_pos_s", self.servo_lag_pos_s, 0.0, 0.3)?;
        in_range("smooth.servo_lag_rot_s", self.servo_lag_rot_s, 0.0, 0.3)
    }
}

/// Axis-aligned workspace box in the base frame, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceBox {
    /// Lower corner `[x, y, z]`, m.
    pub min_m: [f64; 3],
    /// Upper corner `[x, y, z]`, m.
    pub max_m: [f64; 3],
}

/// Safety layer (docs/CONTRACT.md §6.3), after any filter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Off only for evaluation ("what does the filter alone do").
    pub enabled: bool,
    /// Per-cycle joint increment ≤ this × speed limit × cycle (relative to the last command sent).
    pub vel_frac: f64,
    /// Per-cycle change of the increment ≤ this × acceleration limit × cycle².
    pub acc_frac: f64,
    /// Margin inside each joint's position limits, rad.
    pub joint_margin_rad: f64,
    /// Workspace box for the tool point; `None` = unbounded.
    pub workspace: Option<WorkspaceBox>,
    /// DLS damping reached at a singularity (λ_max).
    pub damping_max: f64,
    /// Manipulability `|det J|` below which the damping grows (RV-5AS: ≈0.1 at home).
    pub manipulability_threshold: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            enabled: true,
            vel_frac: 0.9,
            acc_frac: 0.9,
            joint_margin_rad: 0.1,
            // Generous default around the RV-5AS (reach 0.91 m from the 0.254 m shoulder); sites
            // narrow it to their table.
            workspace: Some(WorkspaceBox {
                min_m: [-1.0, -1.0, -0.1],
                max_m: [1.0, 1.0, 1.3],
            }),
            damping_max: 0.05,
            manipulability_threshold: 0.01,
        }
    }
}

impl SafetyConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        in_range("safety.vel_frac", self.vel_frac, 0.01, 1.0)?;
        in_range("safety.acc_frac", self.acc_frac, 0.01, 1.0)?;
        in_range("safety.joint_margin_rad", self.joint_margin_rad, 0.0, 0.5)?;
        in_range("safety.damping_max", self.damping_max, 0.0, 1.0)?;
        in_range(
            "safety.manipulability_threshold",
            self.manipulability_threshold,
            0.0,
            10.0,
        )?;
        if let Some(b) = &self.workspace {
            for i in 0..3 {
                in_range("safety.workspace.min_m", b.min_m[i], -10.0, 10.0)?;
                in_range("safety.workspace.max_m", b.max_m[i], -10.0, 10.0)?;
                if b.min_m[i] >= b.max_m[i] {
                    return Err(ConfigError::Inconsistent {
                        field: "safety.workspace",
                        reason: "min_m must be below max_m on every axis",
                    });
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        assert_eq!(PipelineConfig::default().validate(), Ok(()));
    }

    #[test]
    fn bad_values_are_named() {
        let mut c = PipelineConfig::default();
        c.smooth.deadband_off_m = 0.01;
        assert!(matches!(
            c.validate(),
            Err(ConfigError::Inconsistent {
                field: "smooth.deadband_off_*",
                ..
            })
        ));
        let mut c = PipelineConfig::default();
        c.watchdog.hold_after_s = f64::NAN;
        assert!(matches!(
            c.validate(),
            Err(ConfigError::OutOfRange {
                field: "watchdog.hold_after_s",
                ..
            })
        ));
        let mut c = PipelineConfig::default();
        c.safety.workspace = Some(WorkspaceBox {
            min_m: [0.0; 3],
            max_m: [1.0, -1.0, 1.0],
        });
        assert!(c.validate().is_err());
    }

    #[test]
    fn toml_maps_and_rejects_unknown_keys() {
        let c: PipelineConfig =
            toml::from_str("filter = \"paper\"\n[paper]\ns_p_m_s = 0.2\n").unwrap();
        assert_eq!(c.filter, FilterKind::Paper);
        assert!((c.paper.s_p_m_s - 0.2).abs() < 1e-12);
        assert!((c.paper.n_p_m - 0.002).abs() < 1e-12);
        let e = toml::from_str::<PipelineConfig>("[paper]\ns_q = 1.0\n").unwrap_err();
        assert!(e.to_string().contains("s_q"), "{e}");
    }

    #[test]
    fn epoch_origin_keys_map_and_are_range_checked() {
        let c: PipelineConfig =
            toml::from_str("[intake]\nepoch_origin_max_m = 0.01\nepoch_origin_max_rad = 0.05\n")
                .unwrap();
        assert_eq!(
            (c.intake.epoch_origin_max_m, c.intake.epoch_origin_max_rad),
            (0.01, 0.05)
        );
        assert_eq!(c.validate(), Ok(()));
        let d = IntakeConfig::default();
        assert_eq!((d.epoch_origin_max_m, d.epoch_origin_max_rad), (0.02, 0.1));
        for (m, rad, field) in [
            (-0.01, 0.1, "intake.epoch_origin_max_m"),
            (f64::NAN, 0.1, "intake.epoch_origin_max_m"),
            (0.02, 2.0, "intake.epoch_origin_max_rad"),
        ] {
            let mut c = PipelineConfig::default();
            c.intake.epoch_origin_max_m = m;
            c.intake.epoch_origin_max_rad = rad;
            assert!(
                matches!(c.validate(), Err(ConfigError::OutOfRange { field: f, .. }) if f == field),
                "{m} {rad}"
            );
        }
        let e = toml::from_str::<PipelineConfig>("[intake]\nepoch_origin_m = 0.01\n").unwrap_err();
        assert!(e.to_string().contains("epoch_origin_m"), "{e}");
    }
}
