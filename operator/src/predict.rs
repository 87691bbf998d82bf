//! The predictive ghost (docs/CONTRACT.md §7 `/teleop/predicted_pose`): where the arm will be
//! when the command the operator sends *now* takes effect at the site.
//!
//! What the operator knows at its time `t`: the site's newest end-effector sample (measured,
//! commanded and target pose), taken about one down-link latency ago; every delta it has sent
//! since; and the one-way latency `L` from the site's clock exchange. The command sent at `t`
//! reaches the site at `t + L_up`, so the prediction is the measured pose at `t + L_up`,
//! `L_down + L_up` after the sample. Between the two the site's target moves exactly as the
//! operator's deltas did one up-link latency earlier (`target = anchor ∘ delta`, docs/CONTRACT.md
//! §1), and the arm follows that target through a model of the site:
//!
//! - filter: the commanded pose moves toward the target with time constant
//!   [`PredictorSettings::filter_tau_s`], at most [`PredictorSettings::v_max_m_s`] (the smooth
//!   filter's proportional-then-saturated velocity law, docs/CONTRACT.md §6.3);
//! - servo: the measured pose follows the commanded one with time constant
//!   [`PredictorSettings::servo_tau_s`] (the heavy arm's lag behind the Mxt set-point).
//!
//! Both are integrated forward from the sample's measured and commanded poses in steps of
//! [`PredictorSettings::step_s`]. Rotation uses the same laws on rotation vectors relative to
//! the sampled orientation (the horizon is a tenth of a second; the angles stay small).
//!
//! Owns: the history of sent deltas (bounded by [`PredictorSettings::history_s`]), the newest
//! site sample and the forward integration.
//! Must never: read a clock (every time is passed in, ns on one caller-chosen clock), allocate
//! per prediction, or panic on any input (non-finite inputs give `None`).

use std::collections::VecDeque;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use teleop_protocol::pose::{quat_to_rotvec, rotvec_to_quat};

/// The model's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictorSettings {
    /// Time constant of the filter's approach to the target, s.
    pub filter_tau_s: f64,
    /// Cartesian speed cap of the commanded pose, m/s (the smooth filter's `v_max`).
    pub v_max_m_s: f64,
    /// Angular speed cap of the commanded pose, rad/s.
    pub w_max_rad_s: f64,
    /// Time constant of the measured pose behind the commanded one, s.
    pub servo_tau_s: f64,
    /// Integration step, s.
    pub step_s: f64,
    /// Sent deltas older than this are forgotten, s.
    pub history_s: f64,
    /// Longest horizon predicted, s (a longer one is clamped: the model is not meant for it).
    pub max_horizon_s: f64,
}

impl Default for PredictorSettings {
    fn default() -> Self {
        // Fitted (grid search, robot-site's `ghost` benchmark with GHOST_FIT) on three of the
        // eval's tasks over the WAN profile with the default smooth filter, then checked on all
        // eight (BENCHMARKS.md "Predictive ghost"); v_max is the smooth filter's default
        // (0.35 m/s; the fit is flat in it: 0.347 at 0.25, 0.348 at 0.35).
        Self {
            filter_tau_s: 0.1,
            v_max_m_s: 0.35,
            w_max_rad_s: 1.0,
            servo_tau_s: 0.07,
            step_s: 0.002,
            history_s: 2.0,
            max_horizon_s: 1.0,
        }
    }
}

/// One end-effector sample from the site, on the predictor's clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SiteSample {
    /// When the site measured it, ns (the receive time minus the down-link latency).
    pub at_ns: u64,
    /// Measured pose.
    pub measured: Isometry3<f64>,
    /// The filtered pose last sent to the controller, if any.
    pub commanded: Option<Isometry3<f64>>,
    /// The target `anchor ∘ delta`, if engaged.
    pub target: Option<Isometry3<f64>>,
}

/// A delta the operator sent.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sent {
    at_ns: u64,
    engaged: bool,
    p: Vector3<f64>,
    r: Vector3<f64>,
}

/// A prediction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// The predicted measured pose.
    pub pose: Isometry3<f64>,
    /// The time it is for, ns (`now + up`).
    pub for_ns: u64,
    /// How far ahead of the site sample it looks, s.
    pub horizon_s: f64,
}

/// The predictor. See the module documentation.
#[derive(Debug, Clone)]
pub struct Predictor {
    settings: PredictorSettings,
    sent: VecDeque<Sent>,
    sample: Option<SiteSample>,
}

fn finite3(v: &Vector3<f64>) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn finite_iso(i: &Isometry3<f64>) -> bool {
    finite3(&i.translation.vector) && i.rotation.coords.iter().all(|x| x.is_finite())
}

/// Moves `x` toward `goal` by the first-order law with time constant `tau_s` over `dt_s`, the
/// step capped at `cap` (≤ 0: no cap).
fn approach(x: &mut Vector3<f64>, goal: &Vector3<f64>, tau_s: f64, dt_s: f64, cap: f64) {
    let alpha = 1.0 - (-dt_s / tau_s.max(1e-6)).exp();
    let mut step = (goal - *x) * alpha;
    let n = step.norm();
    if cap > 0.0 && n > cap {
        step *= cap / n;
    }
    *x += step;
}

impl Predictor {
    /// A predictor with no history.
    pub fn new(settings: PredictorSettings) -> Self {
        Self {
            settings,
            sent: VecDeque::with_capacity(512),
            sample: None,
        }
    }

    /// The settings.
    pub fn settings(&self) -> &PredictorSettings {
        &self.settings
    }

    /// Records a delta sent at `at_ns` (position `p`, rotation vector `r`, base frame), or a
    /// clutch-out (`engaged = false`). Out-of-order or non-finite input is ignored.
    pub fn on_sent(&mut self, at_ns: u64, engaged: bool, p: [f64; 3], r: [f64; 3]) {
        let (p, r) = (Vector3::from(p), Vector3::from(r));
        if !(finite3(&p) && finite3(&r)) {
            return;
        }
        if self.sent.back().is_some_and(|s| s.at_ns > at_ns) {
            return;
        }
        self.sent.push_back(Sent {
            at_ns,
            engaged,
            p,
            r,
        });
        let keep_ns = (self.settings.history_s * 1e9) as u64;
        while self
            .sent
            .front()
            .is_some_and(|s| at_ns.saturating_sub(s.at_ns) > keep_ns)
            && self.sent.len() > 1
        {
            self.sent.pop_front();
        }
    }

    /// The newest site sample (an older one than the current is ignored).
    pub fn on_sample(&mut self, s: SiteSample) {
        if !finite_iso(&s.measured)
            || s.commanded.is_some_and(|c| !finite_iso(&c))
            || s.target.is_some_and(|t| !finite_iso(&t))
        {
            return;
        }
        if self.sample.is_some_and(|old| old.at_ns > s.at_ns) {
            return;
        }
        self.sample = Some(s);
    }

    /// The newest sent delta at or before `t_ns`.
    fn sent_at(&self, t_ns: u64) -> Option<&Sent> {
        let i = self.sent.partition_point(|s| s.at_ns <= t_ns);
        i.checked_sub(1).and_then(|i| self.sent.get(i))
    }

    /// The measured pose predicted for `now_ns + up_ns`: where the arm will be when the command
    /// sent at `now_ns` reaches the site `up_ns` later. `None` before the first site sample.
    pub fn predict(&self, now_ns: u64, up_ns: u64) -> Option<Prediction> {
        let s = self.sample?;
        let set = &self.settings;
        let for_ns = now_ns.saturating_add(up_ns);
        let horizon_s = (for_ns.saturating_sub(s.at_ns) as f64 * 1e-9)
            .min(set.max_horizon_s)
            .max(0.0);
        let q0 = s.measured.rotation;
        let rel = |q: &UnitQuaternion<f64>| quat_to_rotvec(&(q * q0.inverse()));
        let mut x = s.measured.translation.vector;
        let mut xr = Vector3::zeros();
        let c_iso = s.commanded.unwrap_or(s.measured);
        let mut c = c_iso.translation.vector;
        let mut cr = rel(&c_iso.rotation);
        // Without a target the site is not following the operator: the filter settles where
        // it is headed (its last command).
        let g_iso = s.target.unwrap_or(c_iso);
        let (g0, g0r) = (g_iso.translation.vector, rel(&g_iso.rotation));
        // The delta in effect at the site when it took the sample, and the site's target at
        // site time τ: the sample's target moved by the deltas sent since, one up-link later.
        let base = self.sent_at(s.at_ns.saturating_sub(up_ns)).copied();
        // Steps of at most `step_s` that end exactly at the horizon.
        let n = (horizon_s / set.step_s.max(1e-4)).ceil().max(1.0) as u64;
        let dt = horizon_s / n as f64;
        let dt_ns = dt * 1e9;
        let v_cap = set.v_max_m_s * dt;
        let w_cap = set.w_max_rad_s * dt;
        for k in 0..n {
            let tau_ns = s.at_ns as f64 + (k as f64 + 1.0) * dt_ns;
            let sent_ns = (tau_ns as u64).saturating_sub(up_ns);
            let (g, gr) = match (s.target, base, self.sent_at(sent_ns)) {
                (Some(_), Some(b), Some(d)) if d.engaged && b.engaged => {
                    (g0 + (d.p - b.p), g0r + (d.r - b.r))
                }
                // The operator clutched out since: the site holds where the filter is.
                (Some(_), _, Some(d)) if !d.engaged => (c, cr),
                _ => (g0, g0r),
            };
            approach(&mut c, &g, set.filter_tau_s, dt, v_cap);
            approach(&mut cr, &gr, set.filter_tau_s, dt, w_cap);
            approach(&mut x, &c, set.servo_tau_s, dt, 0.0);
            approach(&mut xr, &cr, set.servo_tau_s, dt, 0.0);
        }
        if !(finite3(&x) && finite3(&xr)) {
            return None;
        }
        let pose = Isometry3::from_parts(Translation3::from(x), rotvec_to_quat(&xr) * q0);
        Some(Prediction {
            pose,
            for_ns,
            horizon_s,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn at(p: [f64; 3]) -> Isometry3<f64> {
        Isometry3::translation(p[0], p[1], p[2])
    }

    #[test]
    fn at_rest_predicts_the_sample() {
        let mut pr = Predictor::new(PredictorSettings::default());
        assert!(pr.predict(0, 0).is_none());
        pr.on_sent(0, true, [0.0; 3], [0.0; 3]);
        pr.on_sample(SiteSample {
            at_ns: 100 * MS,
            measured: at([0.3, 0.0, 0.4]),
            commanded: Some(at([0.3, 0.0, 0.4])),
            target: Some(at([0.3, 0.0, 0.4])),
        });
        let p = pr.predict(150 * MS, 50 * MS).unwrap();
        assert!((p.pose.translation.vector - Vector3::new(0.3, 0.0, 0.4)).norm() < 1e-12);
        assert_eq!(p.for_ns, 200 * MS);
        assert!((p.horizon_s - 0.1).abs() < 1e-9);
    }

    #[test]
    fn a_step_sent_after_the_sample_moves_the_prediction_toward_it() {
        let mut pr = Predictor::new(PredictorSettings::default());
        pr.on_sent(0, true, [0.0; 3], [0.0; 3]);
        // 10 mm along x sent at 100 ms; the sample is from 110 ms, when it had not arrived.
        pr.on_sent(100 * MS, true, [0.01, 0.0, 0.0], [0.0; 3]);
        pr.on_sample(SiteSample {
            at_ns: 110 * MS,
            measured: at([0.0; 3]),
            commanded: Some(at([0.0; 3])),
            target: Some(at([0.0; 3])),
        });
        // Well after it took effect: close to the full 10 mm.
        let far = pr.predict(1000 * MS, 50 * MS).unwrap();
        assert!((far.pose.translation.x - 0.01).abs() < 1e-4, "{far:?}");
        // For a time before it reaches the site (sent at 100 ms, 40 ms up): nothing yet.
        let early = pr.predict(99 * MS, 40 * MS).unwrap();
        assert!(early.pose.translation.x.abs() < 1e-12, "{early:?}");
        // In between, partway and monotone.
        let mid = pr.predict(150 * MS, 50 * MS).unwrap();
        assert!(mid.pose.translation.x > 0.0 && mid.pose.translation.x < far.pose.translation.x);
    }

    #[test]
    fn the_speed_cap_bounds_a_far_target() {
        let set = PredictorSettings::default();
        let mut pr = Predictor::new(set);
        pr.on_sent(0, true, [0.0; 3], [0.0; 3]);
        pr.on_sample(SiteSample {
            at_ns: 0,
            measured: at([0.0; 3]),
            commanded: Some(at([0.0; 3])),
            target: Some(at([1.0, 0.0, 0.0])),
        });
        let p = pr.predict(100 * MS, 100 * MS).unwrap();
        assert!(p.pose.translation.x <= set.v_max_m_s * 0.2 + 1e-9, "{p:?}");
        assert!(p.pose.translation.x > 0.0);
    }

    #[test]
    fn bad_input_is_ignored() {
        let mut pr = Predictor::new(PredictorSettings::default());
        pr.on_sent(10, true, [f64::NAN, 0.0, 0.0], [0.0; 3]);
        pr.on_sample(SiteSample {
            at_ns: 0,
            measured: at([f64::INFINITY, 0.0, 0.0]),
            commanded: None,
            target: None,
        });
        assert!(pr.predict(0, 0).is_none());
        pr.on_sample(SiteSample {
            at_ns: 5,
            measured: at([0.1, 0.0, 0.0]),
            commanded: None,
            target: None,
        });
        // An older sample does not replace a newer one.
        pr.on_sample(SiteSample {
            at_ns: 1,
            measured: at([0.9, 0.0, 0.0]),
            commanded: None,
            target: None,
        });
        let p = pr.predict(u64::MAX, u64::MAX).unwrap();
        assert!((p.pose.translation.x - 0.1).abs() < 1e-12);
    }
}
