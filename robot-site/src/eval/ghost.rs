//! Scores the operator's predictive ghost ([`teleop_operator::predict`]) on an eval
//! run: how far the predicted pose at operator time `t` is from the measured pose at `t + L`
//! (L the link's one-way latency), against the plain delayed measured pose (what a viewer
//! without prediction shows at `t`).
//!
//! The run is the ordinary lockstep eval over a [`Profile`] (the site, the simulator and the
//! synthetic operator as `eval` runs them). The operator's side of the ghost is then replayed on
//! the same clock: the deltas it sent (the task's poses at its 90 Hz ticks, which is what its
//! input mapper turns into deltas: only their differences matter), and the site's end-effector
//! samples at the operator's forwarding rate, each crossing the down-link with a delay drawn
//! from the profile (its own seeded stream). At each arrival the operator knows only the
//! profile's median one-way latency (what the clock exchange reports), and predicts for
//! arrival + L.
//!
//! Owns: the replay of the operator's view and the two error series.
//! Must never: read a clock or draw from an unseeded source.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use teleop_operator::predict::{Predictor, PredictorSettings, SiteSample};
use teleop_operator::tasks::{Task, VrSource};
use teleop_protocol::pose::quat_to_rotvec;

use super::link::{Link, Profile, VR_RATE_HZ};
use super::{EvalError, RunSpec, run_one_profile};
use crate::kinematics::Chain;
use crate::melfa::sim::SimConfig;
use crate::metrics::report::PoseSample;
use crate::pipeline::PipelineConfig;

/// The operator's forwarding rate of `/teleop/ee_pose`, Hz (operator `feedback.ee_pose_hz`).
pub const EE_POSE_HZ: f64 = 30.0;

/// The ghost's score on one run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GhostScore {
    /// Site samples scored (those that arrived while the operator was engaged).
    pub samples: usize,
    /// RMS position error of the predicted pose vs the measured pose one latency later, mm.
    pub rms_predicted_mm: f64,
    /// RMS position error of the delayed measured pose (the newest sample) vs the same, mm.
    pub rms_delayed_mm: f64,
}

impl GhostScore {
    /// `rms_predicted / rms_delayed` (the target: ≤ 0.4).
    pub fn ratio(&self) -> f64 {
        self.rms_predicted_mm / self.rms_delayed_mm.max(1e-12)
    }
}

fn iso(s: &PoseSample) -> Isometry3<f64> {
    let [x, y, z, w] = s.q_xyzw;
    Isometry3::from_parts(
        Translation3::new(s.p_m[0], s.p_m[1], s.p_m[2]),
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
    )
}

/// The sample of `series` at or before `t_s`.
fn at(series: &[PoseSample], t_s: f64) -> Option<&PoseSample> {
    let i = series.partition_point(|s| s.t_s <= t_s);
    i.checked_sub(1).and_then(|i| series.get(i))
}

/// The median one-way latency of `profile`, ns (what the operator's clock exchange reports).
pub fn nominal_one_way_ns(profile: Profile) -> u64 {
    match profile {
        Profile::Lan => 1_000_000,
        Profile::Wan => 50_000_000,
        Profile::Wifi => 5_000_000,
        Profile::Fixed(ns) => ns,
    }
}

/// Runs `spec` over `profile` and scores the predictor with `settings` on it.
pub fn score_ghost(
    spec: &RunSpec,
    profile: Profile,
    settings: PredictorSettings,
) -> Result<GhostScore, EvalError> {
    let (_, series) = run_one_profile(spec, profile, &PipelineConfig::default())?;
    let chain = Chain::rv5as()?;
    let task = Task::new(
        spec.task,
        spec.seed,
        chain.fk_tool(&SimConfig::default().initial_q_rad),
    );
    let end_s = series.measured.last().map_or(0.0, |s| s.t_s);
    let l_ns = nominal_one_way_ns(profile);
    let l_s = l_ns as f64 * 1e-9;

    // Down-link arrivals of the site's samples, in arrival order.
    let mut down = Link::new(profile, spec.seed, 0x0067_686f_7374); // "ghost"
    let mut arrivals: Vec<(u64, f64)> = Vec::new();
    let mut k = 0u64;
    loop {
        let t_s = k as f64 / EE_POSE_HZ;
        if t_s > end_s {
            break;
        }
        let t_ns = (t_s * 1e9) as u64;
        if let Some(a) = down.send(t_ns) {
            arrivals.push((a, t_s));
        }
        k += 1;
    }
    arrivals.sort_by_key(|a| a.0);

    let mut pred = Predictor::new(settings);
    let q_ref = task.sample(0.0).pose.rotation;
    let tick_ns = 1e9 / VR_RATE_HZ;
    let mut next_tick = 0u64;
    let (mut se_pred, mut se_delayed, mut n) = (0.0, 0.0, 0usize);
    for &(arrive_ns, sampled_s) in &arrivals {
        // Every VR tick up to the arrival: the operator sent that delta.
        while (next_tick as f64 * tick_ns) as u64 <= arrive_ns {
            let t_ns = (next_tick as f64 * tick_ns) as u64;
            let vr = task.sample(t_ns as f64 * 1e-9);
            let r = quat_to_rotvec(&(vr.pose.rotation * q_ref.inverse()));
            let p = vr.pose.translation.vector;
            pred.on_sent(t_ns, vr.engaged, [p.x, p.y, p.z], [r.x, r.y, r.z]);
            next_tick += 1;
        }
        let Some(m) = at(&series.measured, sampled_s) else {
            continue;
        };
        let measured = iso(m);
        let commanded = at(&series.commanded, sampled_s).map(iso);
        // The target exists only while engaged at the site.
        let target = at(&series.target, sampled_s)
            .filter(|s| (s.t_s - sampled_s).abs() < 0.01)
            .map(iso);
        pred.on_sample(SiteSample {
            at_ns: arrive_ns.saturating_sub(l_ns),
            measured,
            commanded,
            target,
        });
        let t_s = arrive_ns as f64 * 1e-9;
        if !task.sample(t_s).engaged || target.is_none() {
            continue;
        }
        let Some(future) = at(&series.measured, t_s + l_s) else {
            continue;
        };
        if t_s + l_s > end_s {
            continue;
        }
        let Some(p) = pred.predict(arrive_ns, l_ns) else {
            continue;
        };
        let truth = iso(future).translation.vector;
        se_pred += (p.pose.translation.vector - truth).norm_squared();
        se_delayed += (measured.translation.vector - truth).norm_squared();
        n += 1;
    }
    let rms = |se: f64| 1e3 * (se / n.max(1) as f64).sqrt();
    Ok(GhostScore {
        samples: n,
        rms_predicted_mm: rms(se_pred),
        rms_delayed_mm: rms(se_delayed),
    })
}
