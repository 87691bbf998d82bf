//! The `sim` camera as any Zenoh tool sees it, and as the recording keeps it.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::time::Duration;

use teleop_robot_site::camera::CameraConfig;
use teleop_tests::{free_port, run_python};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_zenoh_tool_decodes_the_sim_camera_and_the_recording_holds_the_same_frames() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("camera.mcap");
    let port = free_port();
    let mut cfg = super::site_with(port, vec![CameraConfig::sim_default()]);
    cfg.record = Some(rec.clone());
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");

    // An independent subscriber for 4 s; it asks for a keyframe halfway.
    let live = tokio::task::spawn_blocking(move || {
        run_python(
            "camera_client.py",
            &[&ep, "cell1", "sim", "4", "--keyframe"],
        )
    })
    .await
    .unwrap()
    .unwrap();
    let status = site.status();
    let cam = site.cameras().unwrap().get("sim").unwrap().clone();
    site.shutdown().await.unwrap();
    let published = cam.published.load(std::sync::atomic::Ordering::Relaxed);
    let drops = cam.drops.load(std::sync::atomic::Ordering::Relaxed);
    eprintln!(
        "sim camera: {published} access units published, {drops} raw frames dropped, \
         {} received by the Python subscriber at {:.1} fps",
        live["frames"], live["fps"]
    );

    // The camera threads run at nice 10 behind everything else on a shared 2-core machine, so
    // the rate received is at most the configured 30 fps, and what was not sent is counted as
    // dropped (below), never delayed into a burst.
    let n = live["frames"].as_u64().unwrap();
    let fps = live["fps"].as_f64().unwrap();
    assert!(n >= 20, "4 s at 30 fps gave {n} frames: {live}");
    assert!(fps <= 31.0, "fps {fps}: {live}");
    assert_eq!(
        live["encodings"],
        serde_json::json!(["video/h264"]),
        "{live}"
    );
    assert_eq!(live["codec"], "h264");
    assert!(
        live["codec_string"]
            .as_str()
            .is_some_and(|c| c.starts_with("avc1.42")),
        "{live}"
    );
    assert_eq!(live["keyframe_reply"]["accepted"], true, "{live}");
    assert!(live["keyframes"].as_u64().unwrap() >= 1, "{live}");
    // Loopback at 1.5 Mbit/s loses nothing, and PyAV decodes every frame from the first IDR;
    // each decoded picture carries its own capture time.
    assert_eq!(live["seq_gaps"], 0, "{live}");
    let decoded = live["decoded"].as_u64().unwrap();
    assert!(decoded >= n / 2, "{live}");
    assert_eq!(live["code_matches"].as_u64().unwrap(), decoded, "{live}");
    assert_eq!(live["sizes"], serde_json::json!([[640, 480]]));
    eprintln!(
        "capture -> received by a Python subscriber: p50 {} ms, max {} ms",
        live["capture_to_received_ms_p50"], live["capture_to_received_ms_max"]
    );

    // The status names the camera with its rates.
    let st = &status.cameras[0];
    assert_eq!(st.name, "sim");
    assert!(st.fps > 2.0 && st.kbps > 1.0, "{st:?}");
    assert!(st.error.is_none(), "{st:?}");
    assert!(st.frame_age_ms.is_some(), "{st:?}");
    assert_eq!(st.drops, drops.min(st.drops), "drops only grow");

    // The recording: foxglove.CompressedVideo with the capture stamps, decodable from its first
    // access unit (an IDR: the recorder starts the stream), and a superset of what the live
    // subscriber saw.
    let recorded = tokio::task::spawn_blocking(move || {
        run_python(
            "camera_client.py",
            &["-", "-", "sim", "0", "--mcap", rec.to_str().unwrap()],
        )
    })
    .await
    .unwrap()
    .unwrap();
    let rn = recorded["frames"].as_u64().unwrap();
    assert!(rn >= n, "recorded {rn} < live {n}");
    assert_eq!(
        recorded["first_seq"], 0,
        "the recording starts at the first frame"
    );
    assert_eq!(recorded["seq_gaps"], 0);
    assert_eq!(
        recorded["decoded"].as_u64().unwrap(),
        rn,
        "{}",
        recorded["errors"]
    );
    assert_eq!(recorded["code_matches"].as_u64().unwrap(), rn);
    assert_eq!(
        recorded["calibration"]["schema"],
        "foxglove.CameraCalibration"
    );
    assert_eq!(recorded["calibration"]["width"], 640);
    let stamps: std::collections::BTreeSet<u64> = recorded["stamps_ns"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_u64())
        .collect();
    let live_stamps: Vec<u64> = live["stamps_ns"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_u64())
        .collect();
    assert_eq!(live_stamps.len() as u64, n);
    let missing = live_stamps.iter().filter(|t| !stamps.contains(t)).count();
    assert_eq!(missing, 0, "{missing} live frames are not in the recording");
    tokio::time::sleep(Duration::from_millis(10)).await;
}
