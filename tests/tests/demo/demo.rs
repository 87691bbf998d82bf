//! A short one-command demo whose recording `metrics` and the independent Python `mcap` reader
//! both accept; and the demo on a busy machine (one process spinning on a core) keeping the
//! controller's cycle with `realtime = "auto"`. Its own test binary, so it does
//! not share the 2 cores with the CPU-heavy eval tests; its two tests run one at a time (the
//! second is a load test: a parallel demo would be a second, uncontrolled load).

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use teleop_operator::tasks::TaskName;
use teleop_tests::ChildGuard;

/// One demo at a time in this binary.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn short_demo_records_a_file_that_metrics_and_python_mcap_read() {
    let _one = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let spec = teleop_robot_site::demo::DemoSpec {
        tasks: vec![TaskName::PegInHole],
        seed: 1,
        site: crate::auto_realtime(),
        out_dir: dir.path().to_owned(),
        max_s: Some(6.0),
        export: None,
        fixtures: false,
    };
    let mut out = Vec::new();
    let mut progress = Vec::new();
    let runs = teleop_robot_site::demo::run_demo(&spec, &mut out, &mut progress)
        .await
        .unwrap();
    let text = String::from_utf8_lossy(&out);
    assert!(text.contains("Peg-in-hole"), "{text}");
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0].metrics.faults, 0, "{:?}", runs[0]);
    assert!(runs[0].metrics.rms_mm.is_some());
    // The link line is printed, and counts what the driver sent.
    let progress = String::from_utf8_lossy(&progress);
    assert!(
        progress.contains("link: faults 0, missed replies"),
        "{progress}"
    );
    assert!(progress.contains("realtime auto"), "{progress}");
    assert!(
        runs[0].link.is_some_and(|l| l.counters.sent > 1000),
        "{:?}",
        runs[0]
    );
    let rec = dir.path().join("peg-in-hole_smooth.mcap");
    // Our own metrics reader.
    let mut sink = Vec::new();
    let m = teleop_robot_site::metrics::run_metrics(&rec, true, None, &mut sink).unwrap();
    assert_eq!(m.metrics.task, "peg-in-hole");
    // The independent reader validates every message against its declared schema.
    let py = teleop_tests::run_python("check_mcap.py", &[rec.to_str().unwrap()]).unwrap();
    assert!(py["errors"].as_array().unwrap().is_empty(), "{py}");
    assert!(
        py["counts"]["/site/measured"].as_u64().unwrap() > 1000,
        "{py}"
    );
    assert_eq!(py["metadata"]["task"], "peg-in-hole");
    assert!(dir.path().join("plots").read_dir().unwrap().count() >= 2);
}

/// A process spinning on one of the two cores for as long as the guard lives (killed and reaped
/// on drop, whatever the test's outcome).
fn spinner() -> ChildGuard {
    ChildGuard(
        std::process::Command::new("sh")
            .args(["-c", "while :; do :; done"])
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// The README's first command on a busy machine: with the cycle threads on normal scheduling
/// the demo faults under load (link lost after 20 missed replies, then the acceleration alarm).
/// With `realtime = "auto"`
/// (root may here; elsewhere it warns and runs normally) an 8 s demo with one core spinning ends
/// with no fault and no link loss. Counts only, no timings (those are tests/benches/busy.rs).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_demo_keeps_the_controller_link_with_a_core_spinning() {
    let _one = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let spec = teleop_robot_site::demo::DemoSpec {
        tasks: vec![TaskName::PegInHole],
        seed: 2,
        site: crate::auto_realtime(),
        out_dir: dir.path().to_owned(),
        max_s: Some(8.0),
        export: None,
        fixtures: false,
    };
    let _busy = spinner();
    let mut out = Vec::new();
    let mut progress = Vec::new();
    let runs = teleop_robot_site::demo::run_demo(&spec, &mut out, &mut progress)
        .await
        .unwrap();
    let progress = String::from_utf8_lossy(&progress);
    assert_eq!(runs.len(), 1);
    let run = &runs[0];
    let link = run.link.expect("the driver was handed back");
    assert_eq!(run.site_faults, 0, "{progress}");
    assert_eq!(run.metrics.faults, 0, "{progress}");
    assert_eq!(link.counters.link_losses, 0, "{progress}");
    assert!(link.counters.sent > 1000, "{progress}");
}
