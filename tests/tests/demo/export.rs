//! Demonstrations become datasets: two short demo recordings exported by
//! `demo --export lerobot`, then read back by an independent reader (Python pyarrow, pandas and
//! `mcap`, tests/interop/check_lerobot.py): schema and dtypes, contiguous frame_index per episode
//! and global index, timestamps = frame_index / fps, info.json totals, episode ranges, stats
//! recomputed from the rows, and the values against the recordings (measured joints
//! interpolated within 1e-4 rad, action = the commanded joints held). The same recordings as
//! LeRobot v2.1, split per clutch epoch, and truncated.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::path::{Path, PathBuf};

use teleop_operator::tasks::TaskName;
use teleop_robot_site::export::{ExportOptions, Format, Split, run_export};

fn check(dir: &Path, mcaps: &[&Path]) -> serde_json::Value {
    let mut args = vec![dir.to_str().unwrap()];
    if !mcaps.is_empty() {
        args.push("--mcap");
        args.extend(mcaps.iter().map(|p| p.to_str().unwrap()));
    }
    let py = teleop_tests::run_python("check_lerobot.py", &args).unwrap();
    assert!(py["errors"].as_array().unwrap().is_empty(), "{py}");
    py
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dest = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dest);
        } else {
            std::fs::copy(e.path(), dest).unwrap();
        }
    }
}

fn opts(out: PathBuf, format: Format, split: Split, files: Vec<PathBuf>) -> ExportOptions {
    ExportOptions {
        format,
        out,
        fps: 50,
        task: None,
        split,
        files,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_demo_recordings_become_a_dataset_an_independent_reader_accepts() {
    let dir = tempfile::tempdir().unwrap();
    let spec = teleop_robot_site::demo::DemoSpec {
        tasks: vec![TaskName::PegInHole, TaskName::Handover],
        seed: 2,
        site: crate::auto_realtime(),
        out_dir: dir.path().to_owned(),
        max_s: Some(5.0),
        export: Some(Format::LeRobot),
        fixtures: false,
    };
    let (mut out, mut progress) = (Vec::new(), Vec::new());
    teleop_robot_site::demo::run_demo(&spec, &mut out, &mut progress)
        .await
        .unwrap();
    let progress = String::from_utf8_lossy(&progress);
    assert!(progress.contains("export [1/2]"), "{progress}");
    assert!(progress.contains("export [2/2]"), "{progress}");
    let out = String::from_utf8_lossy(&out);
    let dataset = dir.path().join("lerobot");
    assert!(out.contains(dataset.to_str().unwrap()), "{out}");
    let a = dir.path().join("peg-in-hole_smooth.mcap");
    let b = dir.path().join("handover_smooth.mcap");

    // v3.0, one episode per recording, checked against the recordings.
    let py = check(&dataset, &[&a, &b]);
    assert_eq!(py["version"], "v3.0");
    assert_eq!(py["episodes"], 2);
    assert_eq!(py["tasks"], serde_json::json!(["peg-in-hole", "handover"]));
    // ≥ 5 s of input at 50 fps each; the arm was engaged for part of it, and the idle frames
    // at the start and end are kept.
    let lengths = py["episode_lengths"].as_array().unwrap();
    assert!(lengths.iter().all(|l| l.as_u64().unwrap() >= 250), "{py}");
    let frames = py["frames"].as_u64().unwrap();
    let not_engaged = py["not_engaged"].as_u64().unwrap();
    assert!(not_engaged > 0 && not_engaged < frames, "{py}");
    assert!(py["max_state_err"].as_f64().unwrap() <= 1e-4, "{py}");
    // The checker can fail: recordings swapped against their episodes, and a tampered mean.
    let swapped = teleop_tests::run_python(
        "check_lerobot.py",
        &[
            dataset.to_str().unwrap(),
            "--mcap",
            b.to_str().unwrap(),
            a.to_str().unwrap(),
        ],
    )
    .unwrap_err()
    .to_string();
    assert!(swapped.contains("differ from the MCAP"), "{swapped}");
    let tampered = dir.path().join("tampered");
    copy_dir(&dataset, &tampered);
    let stats_path = tampered.join("meta/stats.json");
    let mut stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats_path).unwrap()).unwrap();
    stats["action"]["mean"][0] =
        serde_json::json!(stats["action"]["mean"][0].as_f64().unwrap() + 1e-3);
    std::fs::write(&stats_path, stats.to_string()).unwrap();
    let err = teleop_tests::run_python("check_lerobot.py", &[tampered.to_str().unwrap()])
        .unwrap_err()
        .to_string();
    assert!(err.contains("stats.json/action/mean"), "{err}");

    // v2.1 of the same recordings.
    let v21 = dir.path().join("v21");
    let s = run_export(
        &opts(
            v21.clone(),
            Format::LeRobotV21,
            Split::Recording,
            vec![a.clone(), b.clone()],
        ),
        &mut Vec::new(),
    )
    .unwrap();
    let py = check(&v21, &[&a, &b]);
    assert_eq!(py["version"], "v2.1");
    assert_eq!(py["frames"].as_u64(), Some(s.frames));
    assert_eq!(s.frames, frames);

    // One episode per clutch epoch: at least one per recording, every frame kept.
    let epochs = dir.path().join("epochs");
    let s = run_export(
        &opts(
            epochs.clone(),
            Format::LeRobot,
            Split::Epochs,
            vec![a.clone(), b.clone()],
        ),
        &mut Vec::new(),
    )
    .unwrap();
    let py = check(&epochs, &[]);
    assert_eq!(py["frames"].as_u64(), Some(frames));
    assert_eq!(py["episodes"].as_u64(), Some(s.episodes));
    assert!(s.episodes >= 2, "{py}");

    // The command line, as the README gives it.
    let bin = teleop_tests::workspace_binary("teleop-robot-site").unwrap();
    let cli = dir.path().join("cli");
    let run = std::process::Command::new(&bin)
        .args([
            "export",
            "--format",
            "lerobot-v2.1",
            "--split",
            "epochs",
            "--task",
        ])
        .args([
            "insert the peg",
            "--fps",
            "25",
            "--out",
            cli.to_str().unwrap(),
        ])
        .arg(&a)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    assert!(
        stderr.contains("export [1/1]") && stderr.contains("at 25 fps"),
        "{stderr}"
    );
    let py = check(&cli, &[]);
    assert_eq!(py["fps"], 25);
    assert_eq!(py["tasks"], serde_json::json!(["insert the peg"]));
    let run = std::process::Command::new(&bin)
        .args(["export", "--fps", "1000", "--out"])
        .arg(dir.path().join("too_fast"))
        .arg(&a)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        !run.status.success() && stderr.contains("feedback rate"),
        "{stderr}"
    );

    // A recording cut mid-file (a killed recorder): what is readable, said, and still correct
    // against the independent reader's view of the same torn file.
    let bytes = std::fs::read(&a).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let cut_out = dir.path().join("cut");
    let mut progress = Vec::new();
    let s = run_export(
        &opts(
            cut_out.clone(),
            Format::LeRobot,
            Split::Recording,
            vec![cut.clone()],
        ),
        &mut progress,
    )
    .unwrap();
    let progress = String::from_utf8_lossy(&progress);
    assert!(
        progress.contains("skipped: unreadable after byte"),
        "{progress}"
    );
    assert!(
        s.frames > 0 && s.frames < lengths[0].as_u64().unwrap(),
        "{progress}"
    );
    check(&cut_out, &[&cut]);
}
