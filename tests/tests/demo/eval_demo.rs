//! The offline evaluator: determinism, the docs/CONTRACT.md §9 JSON fields, and a fault model that
//! bites.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use teleop_operator::tasks::TaskName;
use teleop_protocol::messages::FilterKind;
use teleop_robot_site::eval::{
    Profile, RunSpec, Variant, eval_driver_config, parse_profile, parse_variants, run_eval,
    run_eval_threads, run_one, run_one_profile, run_with,
};
use teleop_robot_site::pipeline::PipelineConfig;

fn spec(filter: FilterKind, safety: bool, seed: u64) -> RunSpec {
    RunSpec {
        task: TaskName::PegInHole,
        seed,
        variant: Variant::new(filter, safety),
        max_s: Some(8.0),
        latency_ns: 5_000_000,
        contact: Default::default(),
        // The motion's faults, in the empty world (no fixtures): contact faults are judged
        // by the contact tests and reported in docs/CONTACT.md.
        fixtures: false,
    }
}

#[test]
fn eval_is_deterministic_per_seed() {
    let base = PipelineConfig::default();
    let (a, _) = run_one(&spec(FilterKind::Smooth, true, 3), &base).unwrap();
    let (b, _) = run_one(&spec(FilterKind::Smooth, true, 3), &base).unwrap();
    assert_eq!(
        serde_json::to_string(&a).unwrap(),
        serde_json::to_string(&b).unwrap()
    );
    let (c, _) = run_one(&spec(FilterKind::Smooth, true, 4), &base).unwrap();
    assert_ne!(a.rms_mm, c.rms_mm, "another seed is another operator");
}

#[test]
fn eval_output_is_the_same_on_one_thread_and_on_two() {
    let variants = parse_variants("paper,smooth").unwrap();
    let tasks = [TaskName::PegInHole, TaskName::Handover];
    let eval = |threads| {
        let (mut out, mut progress) = (Vec::new(), Vec::new());
        let runs = run_eval_threads(
            &tasks,
            2,
            &variants,
            Some(2.0),
            true,
            threads,
            Profile::Wifi,
            &mut out,
            &mut progress,
        )
        .unwrap();
        (runs, out, progress)
    };
    let (one, one_json, one_progress) = eval(1);
    let (two, two_json, two_progress) = eval(2);
    assert_eq!(one.len(), 8, "2 filters x 2 tasks x 2 seeds");
    // Collected in (filter, task, seed) order, whichever worker finished first.
    let order: Vec<(String, String, Option<u64>)> = two
        .iter()
        .map(|m| (m.filter.clone(), m.task.clone(), m.seed))
        .collect();
    assert_eq!(
        order[1],
        ("paper".into(), TaskName::PegInHole.as_str().into(), Some(1))
    );
    assert_eq!(
        order[2],
        ("paper".into(), TaskName::Handover.as_str().into(), Some(0))
    );
    assert_eq!(
        order[7],
        ("smooth".into(), TaskName::Handover.as_str().into(), Some(1))
    );
    assert_eq!(
        String::from_utf8(one_json).unwrap(),
        String::from_utf8(two_json).unwrap(),
        "the JSON (every metric, bit for bit) does not depend on the thread count"
    );
    assert_eq!(one_progress, two_progress);
}

#[test]
fn eval_json_has_the_contract_fields() {
    let mut out = Vec::new();
    let mut progress = Vec::new();
    let variants = parse_variants("paper,smooth").unwrap();
    assert_eq!(
        variants,
        vec![
            Variant::new(FilterKind::Paper, false),
            Variant::new(FilterKind::Smooth, true)
        ]
    );
    run_eval(
        &[TaskName::Handover],
        1,
        &variants,
        Some(5.0),
        true,
        &mut out,
        &mut progress,
    )
    .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2);
    for f in [
        "task",
        "seed",
        "filter",
        "safety",
        "time_s",
        "rms_mm",
        "rms_lagcomp_mm",
        "lag_ms",
        "rms_rot_deg",
        "jerk_cmd",
        "jerk_exe",
        "f_ref_hz",
        "ldlj_exe",
        "sparc_exe",
        "faults",
        "fault_codes",
        "peak_joint_speed_frac",
    ] {
        assert!(runs[0].get(f).is_some(), "run lacks {f}: {}", runs[0]);
    }
    assert_eq!(runs[0]["task"], "handover");
    assert!(v.get("summary").is_some());
    assert_eq!(
        v["profile"], "lan",
        "the link profile is recorded in the output"
    );
}

#[test]
fn the_fault_model_is_real_and_the_drivers_shaper_is_in_the_loop() {
    // Unfiltered deltas with tracker glitches step the joints beyond the controller's limits:
    // without the driver's step shaper the simulator alarms; with it (what ships, and what the
    // eval now runs) the unfiltered stream is shaped and does not fault; smooth never does.
    let base = PipelineConfig::default();
    let mut unshaped = eval_driver_config();
    unshaped.clamp_steps = false;
    let (mut none_raw, mut none_shaped, mut smooth_faults) = (0, 0, 0);
    for seed in 0..2 {
        let mut s = spec(FilterKind::None, false, seed);
        s.max_s = Some(25.0);
        none_raw += run_with(&s, Profile::Fixed(s.latency_ns), &base, &unshaped)
            .unwrap()
            .0
            .faults;
        none_shaped += run_one(&s, &base).unwrap().0.faults;
        let mut s = spec(FilterKind::Smooth, true, seed);
        s.max_s = Some(25.0);
        smooth_faults += run_one(&s, &base).unwrap().0.faults;
    }
    assert!(
        none_raw > 0,
        "the unfiltered, unshaped stream never faulted the simulator"
    );
    assert_eq!(
        none_shaped, 0,
        "the driver's shaper is not in the eval's loop"
    );
    assert_eq!(smooth_faults, 0);
}

#[test]
fn every_link_profile_runs_deterministically_and_smooth_does_not_fault() {
    let base = PipelineConfig::default();
    for name in ["lan", "wan", "wifi"] {
        let profile = parse_profile(name).unwrap();
        let s = spec(FilterKind::Smooth, true, 1);
        let (a, _) = run_one_profile(&s, profile, &base).unwrap();
        let (b, _) = run_one_profile(&s, profile, &base).unwrap();
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            serde_json::to_string(&b).unwrap(),
            "{name}"
        );
        assert_eq!(a.faults, 0, "{name}: {:?}", a.fault_codes);
        assert!(a.rms_mm.is_some_and(|r| r > 0.0), "{name}");
    }
    assert!(parse_profile("dialup").is_err());
}
