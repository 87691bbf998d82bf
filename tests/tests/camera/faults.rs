//! A camera that fails, a flood of keyframe requests: the site reports and limits them, and
//! keeps driving.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use teleop_protocol::camera::KeyframeReply;
use teleop_protocol::decode;
use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::{Delta, SiteEvent};
use teleop_robot_site::camera::CameraConfig;
use teleop_tests::{ScriptedOperator, free_port, measured_position, session_to};

fn pattern(name: &str) -> CameraConfig {
    CameraConfig {
        name: name.into(),
        source: "pattern".into(),
        width: 320,
        height: 240,
        fps: 15,
        ..CameraConfig::sim_default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_camera_is_reported_and_retried_while_the_other_streams_and_the_arm_moves() {
    let port = free_port();
    let gone = CameraConfig {
        source: "v4l2:/dev/video97".into(),
        ..pattern("gone")
    };
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("faults.mcap");
    let mut cfg = super::site_with(port, vec![gone, pattern("ok")]);
    cfg.record = Some(rec.clone());
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let watcher = session_to(&ep).await.unwrap();
    let events: Arc<Mutex<Vec<SiteEvent>>> = Arc::default();
    let e = events.clone();
    let _sub = watcher
        .declare_subscriber("teleop/cell1/site/events")
        .callback(move |s| {
            if let Ok(ev) = decode::<SiteEvent>(&s.payload().to_bytes()) {
                e.lock().unwrap().push(ev);
            }
        })
        .await
        .unwrap();
    let frames = Arc::new(Mutex::new(0u64));
    let f = frames.clone();
    let _video = watcher
        .declare_subscriber("teleop/cell1/site/camera/ok")
        .callback(move |_| *f.lock().unwrap() += 1)
        .await
        .unwrap();

    // The arm still answers its operator: 2 cm in x.
    let start = measured_position(&watcher, "cell1").await.unwrap();
    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renewer = alice.spawn_renewer();
    tokio::time::sleep(Duration::from_millis(600)).await;
    for k in 0..=120 {
        let s = (f64::from(k) / 100.0).min(1.0);
        let d = Delta {
            p: [0.02 * s * s * (3.0 - 2.0 * s), 0.0, 0.0],
            r: [0.0; 3],
        };
        alice.send(1, true, d, None).await.unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let end = measured_position(&watcher, "cell1").await.unwrap();
    renewer.abort();

    let status = site.status();
    let gone = status.cameras.iter().find(|c| c.name == "gone").unwrap();
    let ok = status.cameras.iter().find(|c| c.name == "ok").unwrap();
    let failures = site
        .cameras()
        .unwrap()
        .get("gone")
        .unwrap()
        .failures
        .load(std::sync::atomic::Ordering::Relaxed);
    site.shutdown().await.unwrap();

    assert!(
        (end[0] - start[0] - 0.02).abs() < 0.003,
        "{start:?} -> {end:?}"
    );
    let err = gone.error.as_deref().unwrap_or_default();
    assert!(err.contains("/dev/video97"), "{gone:?}");
    assert!(gone.frame_age_ms.is_none() && gone.fps == 0.0, "{gone:?}");
    // Retried with a back-off (0.5 s, 1 s, 2 s, …) over the ~2.5 s the site ran: more than once,
    // far fewer than a busy loop would.
    assert!((2..=6).contains(&failures), "{failures} attempts");
    assert!(ok.error.is_none() && ok.fps > 5.0, "{ok:?}");
    assert!(*frames.lock().unwrap() > 20, "the healthy camera streamed");
    // The failure is announced once per streak, at the start, before this test's subscriber
    // could hear it: the recording has every event.
    let bytes = std::fs::read(&rec).unwrap();
    let mut failed = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.topic == "/site/events" {
            let e: SiteEvent = decode(&m.data).unwrap();
            if e.code == "camera_failed" {
                failed.push(e);
            }
        }
    }
    assert_eq!(
        failed.len(),
        1,
        "announced once per failure streak: {failed:?}"
    );
    assert!(failed[0].message.contains("gone"), "{:?}", failed[0]);
    assert!(
        events
            .lock()
            .unwrap()
            .iter()
            .all(|e| e.code != "camera_recovered")
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_keyframe_requests_is_rate_limited_and_counted() {
    let port = free_port();
    let cfg = super::site_with(port, vec![pattern("ok")]);
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let s = session_to(&format!("tcp/127.0.0.1:{port}")).await.unwrap();
    let t0 = Instant::now();
    let mut accepted = 0u64;
    for _ in 0..60 {
        let replies = s
            .get("teleop/cell1/site/camera/ok/keyframe")
            .timeout(Duration::from_secs(2))
            .await
            .unwrap();
        let r = replies.recv_async().await.unwrap();
        let reply: KeyframeReply = decode(&r.result().unwrap().payload().to_bytes()).unwrap();
        accepted += u64::from(reply.accepted);
    }
    let elapsed = t0.elapsed();
    // One request is honoured per 250 ms at most, whatever the rate asked.
    let bound = 1 + (elapsed.as_millis() / 250) as u64;
    let (honoured, limited) = site
        .cameras()
        .unwrap()
        .get("ok")
        .unwrap()
        .keyframe_requests();
    site.shutdown().await.unwrap();
    assert!(
        accepted >= 1 && accepted <= bound,
        "{accepted} honoured in {elapsed:?}"
    );
    assert_eq!((honoured, limited), (accepted, 60 - accepted));
}
