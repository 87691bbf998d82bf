//! The predictive ghost through the eval's WAN profile (50 ± 20 ms one way): the
//! predicted pose at operator time t against the measured pose at t + L has well under the
//! error of the plain delayed measured pose. The benchmark (`benches/ghost.rs`, all eight tasks,
//! BENCHMARKS.md) holds the target of 40 %; this test is looser (60 %) on two tasks, one of them
//! (flipping) the hardest of the eight, and also checks the baseline is a real motion, so a
//! ghost that does nothing cannot pass.

#![allow(clippy::unwrap_used)]

use teleop_operator::predict::PredictorSettings;
use teleop_operator::tasks::TaskName;
use teleop_protocol::messages::FilterKind;
use teleop_robot_site::eval::ghost::score_ghost;
use teleop_robot_site::eval::link::Profile;
use teleop_robot_site::eval::{RunSpec, Variant};
use teleop_robot_site::pipeline::ContactConfig;

fn spec(task: TaskName) -> RunSpec {
    RunSpec {
        task,
        seed: 1,
        variant: Variant::new(FilterKind::Smooth, true),
        max_s: None,
        latency_ns: 0,
        contact: ContactConfig::default(),
        fixtures: false,
    }
}

#[test]
fn predicted_pose_beats_the_delayed_pose_over_wan() {
    for task in [TaskName::PegInHole, TaskName::Flipping] {
        let s = score_ghost(&spec(task), Profile::Wan, PredictorSettings::default()).unwrap();
        assert!(s.samples > 500, "{task:?}: {s:?}");
        assert!(s.rms_delayed_mm > 3.0, "{task:?}: the arm must move: {s:?}");
        assert!(s.ratio() <= 0.6, "{task:?}: {s:?} ratio {}", s.ratio());
    }
}

#[test]
fn without_prediction_horizon_the_ghost_is_the_delayed_pose() {
    // A predictor whose model cannot move (infinite lags) is the baseline: ratio ≈ 1. This
    // checks the scoring itself compares like with like.
    let frozen = PredictorSettings {
        filter_tau_s: 1e9,
        servo_tau_s: 1e9,
        ..PredictorSettings::default()
    };
    let s = score_ghost(&spec(TaskName::PegInHole), Profile::Wan, frozen).unwrap();
    assert!((s.ratio() - 1.0).abs() < 1e-6, "{s:?}");
}
