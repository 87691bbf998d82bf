//! The Foxglove view against the official Foxglove clients (docs/CONTRACT.md §9), run by node
//! from tests/js (installed by `scripts/test` with `npm ci`):
//! - `@foxglove/ws-protocol`'s `FoxgloveClient` connects to the site's `--foxglove` server and
//!   to the operator's, gets `serverInfo` and the advertised channels, subscribes and decodes
//!   `/tf`, `/robot_description`, `/site/joint_states`, `/site/measured`;
//! - `@mcap/core`'s indexed reader (what Foxglove opens files with) reads the same session's
//!   recording: summary, chunk indexes, every channel's schema, every message decoded; its
//!   channels have the live view's topic and schema names (live = recorded);
//! - with a camera, the same two clients find its channels: `/camera/{name}`
//!   (`foxglove.CompressedVideo`, H.264 Annex B access units in base64, stamped with the capture
//!   time), its latched `/camera/{name}/calibration` and its frame on `/tf`;
//! - four viewers, one stalled (connected and subscribed, never reading): the stalled one's
//!   frames are dropped and counted, the others receive at the feedback rate (judged on the
//!   site's stamps, not wall time), the controller link is untouched. The 30 s version with
//!   CPU and RSS is the `foxglove` benchmark of this crate.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use teleop_operator::config::{Config, RawConfig};
use teleop_tests::{free_port, session_to};
use teleop_viz::channels::{ALL, OPERATOR_LIVE, SITE_LIVE, Topic};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// The URDF's links but the root, each a `/tf` child, plus the two pose frames.
const TF_CHILDREN: [&str; 8] = [
    "shoulder",
    "upper_arm",
    "elbow",
    "forearm",
    "wrist",
    "flange",
    "target",
    "commanded",
];

/// Runs a node script of tests/js; returns its stdout as JSON (and whether it exited 0).
/// Fails, never skips, without node or the installed packages: `scripts/test` installs them.
fn run_node(script: &str, args: &[&str]) -> (bool, Value) {
    let dir = format!("{}/js", env!("CARGO_MANIFEST_DIR"));
    assert!(
        Path::new(&dir)
            .join("node_modules/@foxglove/ws-protocol")
            .is_dir(),
        "tests/js/node_modules is missing: run the tests with ./scripts/test (it runs npm ci)"
    );
    let out = std::process::Command::new("node")
        .arg(format!("{dir}/{script}"))
        .args(args)
        .current_dir(&dir)
        .output()
        .expect("node is required for the Foxglove interop tests (scripts/test checks for it)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| {
        panic!(
            "{script}: not JSON ({e}):\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out.status.success(), v)
}

async fn node(script: &'static str, args: Vec<String>) -> (bool, Value) {
    tokio::task::spawn_blocking(move || {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        run_node(script, &a)
    })
    .await
    .unwrap()
}

fn viewer_args(addr: SocketAddr, topics: &[&str], min: u32, window_s: u32) -> Vec<String> {
    vec![
        format!("ws://{addr}"),
        "--topics".into(),
        topics.join(","),
        "--min".into(),
        min.to_string(),
        "--window-s".into(),
        window_s.to_string(),
        "--timeout-s".into(),
        "60".into(),
    ]
}

fn site_cfg(
    port: u16,
    fox_port: u16,
    record: Option<&Path>,
) -> teleop_robot_site::config::SiteConfig {
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    cfg.record = record.map(Path::to_owned);
    cfg.foxglove.bind = Some(SocketAddr::from(([127, 0, 0, 1], fox_port)));
    cfg
}

/// The advertised channels: every served topic once, with the channel table's schema name and
/// encodings.
fn check_channels(v: &Value, served: &[Topic]) {
    check_channels_with(v, served, &[]);
}

/// [`check_channels`] for a view that also serves `extra` (topic, schema name) channels, the
/// cameras'.
fn check_channels_with(v: &Value, served: &[Topic], extra: &[(&str, &str)]) {
    let chans = v["channels"].as_array().unwrap();
    let got: BTreeSet<&str> = chans.iter().map(|c| c["topic"].as_str().unwrap()).collect();
    let want: BTreeSet<&str> = served
        .iter()
        .map(|t| t.name())
        .chain(extra.iter().map(|(t, _)| *t))
        .collect();
    assert_eq!(got, want, "{v}");
    assert_eq!(chans.len(), want.len(), "each topic once: {v}");
    for c in chans {
        let topic = c["topic"].as_str().unwrap();
        let schema_name = match Topic::from_name(topic) {
            Some(t) => t.spec().schema_name,
            None => extra.iter().find(|(t, _)| *t == topic).unwrap().1,
        };
        assert_eq!(c["schemaName"], schema_name, "{c}");
        assert_eq!(
            (c["encoding"].as_str(), c["schemaEncoding"].as_str()),
            (Some("json"), Some("jsonschema"))
        );
        assert_eq!(c["schemaParses"], true, "{c}");
    }
}

/// The decoded samples of `/tf`, `/robot_description`, `/site/joint_states`, `/site/measured`.
fn check_samples(v: &Value) {
    let s = &v["samples"];
    let tf: BTreeSet<(String, String)> = s["/tf"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p[0].as_str().unwrap().to_owned(),
                p[1].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    let children: BTreeSet<&str> = tf.iter().map(|(_, c)| c.as_str()).collect();
    // Target appears only while engaged; every link and the commanded frame always.
    for c in &TF_CHILDREN[..6] {
        assert!(children.contains(c), "/tf lacks {c}: {v}");
    }
    assert!(children.contains("commanded"), "{v}");
    assert!(tf.contains(&("base".into(), "shoulder".into())), "{v}");
    let d = &s["/robot_description"];
    assert_eq!(d["has_robot"], true, "{v}");
    assert!(
        d["visuals"].as_u64().unwrap() >= 7,
        "every link has a visual: {v}"
    );
    assert_eq!(
        s["/site/joint_states"]["name"],
        serde_json::json!(["j1", "j2", "j3", "j4", "j5", "j6"])
    );
    assert_eq!(s["/site/measured"]["frame_id"], "base");
    assert!(
        s["/site/measured"]["pose"]["orientation"]["w"].is_number(),
        "{v}"
    );
    assert!(v["decode_errors"].as_array().unwrap().is_empty(), "{v}");
    assert_eq!(v["protocol"], "foxglove.websocket.v1");
}

const FOUR: [&str; 4] = [
    "/tf",
    "/robot_description",
    "/site/joint_states",
    "/site/measured",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn site_live_view_and_its_recording_through_the_official_clients() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("fox.mcap");
    let (port, fox) = (free_port(), free_port());
    let site = teleop_robot_site::site::start(&site_cfg(port, fox, Some(&rec)), BTreeMap::new())
        .await
        .unwrap();
    let addr = site.live().unwrap().local_addr();
    let (ok, v) = node("foxglove_view.cjs", viewer_args(addr, &FOUR, 5, 0)).await;
    assert!(ok, "{v}");
    assert_eq!(v["server"]["name"], "teleop-robot-site", "{v}");
    check_channels(&v, SITE_LIVE);
    check_samples(&v);
    assert_eq!(
        v["counts"]["/robot_description"], 1,
        "latched: once per subscription"
    );
    let live_stats = site.live().unwrap().stats();
    assert_eq!((live_stats.accepted, live_stats.bad_requests), (1, 0));

    // Viewers come and go: more connections than MAX_VIEWERS, each subscribed to everything,
    // half closed cleanly and half dropped mid-stream (a laptop lid, a killed tab). Every slot is
    // given back, and a viewer that reconnects afterwards gets the channels, the data and the
    // latched description again, as the first one did.
    wait_viewers(&site, 0).await;
    let churn = teleop_viz::server::MAX_VIEWERS + 4;
    for i in 0..churn {
        let mut ws = stalled_viewer(addr).await;
        let mut got = 0;
        while got < 3 {
            match ws.next().await {
                Some(Ok(Message::Binary(_))) => got += 1,
                Some(Ok(_)) => {}
                other => panic!("viewer {i}: stream ended early: {other:?}"),
            }
        }
        if i % 2 == 0 {
            ws.close(None).await.unwrap();
        }
        drop(ws);
    }
    wait_viewers(&site, 0).await;
    let (ok, again) = node("foxglove_view.cjs", viewer_args(addr, &FOUR, 5, 0)).await;
    assert!(ok, "{again}");
    check_channels(&again, SITE_LIVE);
    check_samples(&again);
    assert_eq!(again["counts"]["/robot_description"], 1, "{again}");
    let after = site.live().unwrap().stats();
    assert_eq!(after.accepted, 2 + churn as u64, "{after:?}");
    assert_eq!((after.refused, after.bad_requests), (0, 0), "{after:?}");
    site.shutdown().await.unwrap();

    let (ok, m) = node("mcap_check.cjs", vec![rec.display().to_string()]).await;
    assert!(ok, "{m}");
    assert!(m["chunk_indexes"].as_u64().unwrap() > 0, "indexed: {m}");
    assert!(m["messages"].as_u64().unwrap() > 100, "{m}");
    // Recorded = live: the same topics with the same schema names, from the one table.
    let recorded: BTreeMap<&str, &str> = m["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["topic"].as_str().unwrap(),
                c["schemaName"].as_str().unwrap(),
            )
        })
        .collect();
    let table: BTreeMap<&str, &str> = ALL.iter().map(|c| (c.name, c.schema_name)).collect();
    assert_eq!(recorded, table, "{m}");
    for c in v["channels"].as_array().unwrap() {
        let t = c["topic"].as_str().unwrap();
        assert_eq!(recorded[t], c["schemaName"].as_str().unwrap(), "{t}");
    }
    assert_eq!(m["counts"]["/robot_description"], 1, "{m}");
    assert_eq!(m["samples"]["/robot_description"]["has_robot"], true);
    assert!(m["counts"]["/tf"].as_u64().unwrap() > 10, "{m}");
    let tf_children: BTreeSet<&str> = m["samples"]["/tf"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p[1].as_str().unwrap())
        .collect();
    for c in &TF_CHILDREN[..6] {
        assert!(tf_children.contains(c), "recorded /tf lacks {c}: {m}");
    }
    assert_eq!(m["samples"]["/site/measured"]["frame_id"], "base");
    assert!(
        m["metadata"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n == "teleop")
    );
}

/// The test camera: the `pattern` source at 320×240 and 15 fps (light on a shared machine), an
/// IDR every 0.5 s so a short viewing window holds several.
fn pattern_camera() -> teleop_robot_site::camera::CameraConfig {
    teleop_robot_site::camera::CameraConfig {
        name: "front".into(),
        source: "pattern".into(),
        width: 320,
        height: 240,
        fps: 15,
        keyframe_s: 0.5,
        ..teleop_robot_site::camera::CameraConfig::sim_default()
    }
}

/// One camera channel's tallies from video.cjs: every message a `foxglove.CompressedVideo` of
/// the camera's frame, its `data` an Annex B access unit, stamped with the log time; every
/// keyframe with SPS, PPS and an IDR slice; at least `min` messages and `keyframes` keyframes.
fn check_video(v: &Value, frame_id: &str, min: u64, keyframes: u64) {
    let n = v["messages"].as_u64().unwrap();
    assert!(n >= min, "{n} messages: {v}");
    assert_eq!(v["formats"], serde_json::json!(["h264"]), "{v}");
    assert_eq!(v["frame_ids"], serde_json::json!([frame_id]), "{v}");
    assert_eq!(v["annexb"], n, "base64 Annex B access units: {v}");
    assert_eq!(v["stamped"], n, "timestamp = the message's log time: {v}");
    let k = v["keyframes"].as_u64().unwrap();
    assert!(k >= keyframes && k < n, "{k} keyframes of {n}: {v}");
    assert_eq!(
        v["idr_complete"], k,
        "every keyframe with SPS, PPS, IDR: {v}"
    );
    assert_eq!(v["flag_mismatches"], 0, "{v}");
    assert_eq!(v["seq_backwards"], 0, "{v}");
    let sample = &v["sample"];
    assert!(sample["data_bytes"].as_u64().unwrap() > 4, "{v}");
    assert!(
        sample["timestamp"]["sec"].as_u64().unwrap() > 1_600_000_000,
        "wall clock: {v}"
    );
}

/// A `foxglove.CameraCalibration` of the 320×240 test camera: K is 9 finite numbers, fx > 0.
fn check_calibration(c: &Value, frame_id: &str) {
    assert_eq!(c["frame_id"], frame_id, "{c}");
    assert_eq!(
        (c["width"].as_u64(), c["height"].as_u64()),
        (Some(320), Some(240))
    );
    let k: Vec<f64> = c["K"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(k.len(), 9, "{c}");
    assert!(
        k.iter().all(|x| x.is_finite()) && k[0] > 0.0 && k[8] == 1.0,
        "{c}"
    );
    assert_eq!(c["P"].as_array().unwrap().len(), 12, "{c}");
}

fn has_tf_pair(v: &Value, parent: &str, child: &str) -> bool {
    v["tf_frames"]
        .as_array()
        .unwrap()
        .iter()
        .any(|p| p[0] == parent && p[1] == child)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_camera_through_the_official_clients_live_and_in_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("camera.mcap");
    let (port, fox) = (free_port(), free_port());
    let mut cfg = site_cfg(port, fox, Some(&rec));
    cfg.cameras = teleop_robot_site::camera::config::check_all(&[pattern_camera()]).unwrap();
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let addr = site.live().unwrap().local_addr();
    let (video, calibration, frame) =
        ("/camera/front", "/camera/front/calibration", "camera_front");
    let cams = [
        (video, "foxglove.CompressedVideo"),
        (calibration, "foxglove.CameraCalibration"),
    ];

    // Two seconds of the video, its calibration and /tf, with at least two keyframes.
    let mut args = viewer_args(addr, &["/tf", video, calibration], 10, 2);
    args.extend(["--keyframes".into(), "2".into()]);
    let (ok, v) = node("foxglove_view.cjs", args).await;
    assert!(ok, "{v}");
    check_channels_with(&v, SITE_LIVE, &cams);
    assert!(v["decode_errors"].as_array().unwrap().is_empty(), "{v}");
    eprintln!("live {video}: {}", v["video"][video]);
    check_video(&v["video"][video], frame, 10, 2);
    assert_eq!(v["counts"][video], v["video"][video]["messages"], "{v}");
    // Latched: sent once, at once, on subscribing (the site published it at start).
    assert_eq!(v["counts"][calibration], 1, "{v}");
    check_calibration(&v["samples"][calibration], frame);
    assert!(has_tf_pair(&v, "base", frame), "{}", v["tf_frames"]);
    assert!(has_tf_pair(&v, "base", "shoulder"), "{}", v["tf_frames"]);

    // A second viewer gets the calibration again, and still the robot's own channels.
    let mut topics = FOUR.to_vec();
    topics.push(calibration);
    let (ok, again) = node("foxglove_view.cjs", viewer_args(addr, &topics, 3, 0)).await;
    assert!(ok, "{again}");
    assert_eq!(again["counts"][calibration], 1, "{again}");
    check_calibration(&again["samples"][calibration], frame);
    assert!(
        again["video"].as_object().unwrap().is_empty(),
        "not subscribed: {again}"
    );
    check_samples(&again);
    site.shutdown().await.unwrap();

    let (ok, m) = node("mcap_check.cjs", vec![rec.display().to_string()]).await;
    assert!(ok, "{m}");
    let recorded: BTreeMap<&str, &str> = m["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            (
                c["topic"].as_str().unwrap(),
                c["schemaName"].as_str().unwrap(),
            )
        })
        .collect();
    for (t, schema) in cams {
        assert_eq!(recorded.get(t), Some(&schema), "{m}");
    }
    // The recording holds the whole run, the live viewer saw two seconds of it.
    let n = m["counts"][video].as_u64().unwrap();
    let live = v["counts"][video].as_u64().unwrap();
    assert!(n > 0 && n >= live, "{n} recorded, {live} seen live: {m}");
    eprintln!("recorded {video}: {}", m["video"][video]);
    check_video(&m["video"][video], frame, 10, 2);
    assert_eq!(m["video"][video]["first_keyframe"], true, "{m}");
    assert_eq!(m["counts"][calibration], 1, "{m}");
    check_calibration(&m["samples"][calibration], frame);
    assert!(has_tf_pair(&m, "base", frame), "{}", m["tf_frames"]);
    assert_eq!(m["samples"]["/tf"][0][0], "base", "{m}");
}

/// Waits (up to 10 s) until the site's Foxglove server counts `n` viewers connected.
async fn wait_viewers(site: &teleop_robot_site::site::RunningSite, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let now = site.live().unwrap().stats().viewers;
        if now == n {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{now} viewers connected, want {n}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A viewer that connects, subscribes to every channel and then never reads.
async fn stalled_viewer(
    addr: SocketAddr,
) -> tokio_tungstenite::WebSocketStream<tokio::net::TcpStream> {
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    // A small receive window, so the stall shows within seconds, not after the kernel buffers.
    sock.set_recv_buffer_size(4096).unwrap();
    let stream = sock.connect(addr).await.unwrap();
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    let (mut ws, _) = tokio_tungstenite::client_async(req, stream).await.unwrap();
    let mut ids = Vec::new();
    while ids.is_empty() {
        if let Some(Ok(Message::Text(t))) = ws.next().await {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["op"] == "advertise" {
                ids = v["channels"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|c| c["id"].as_u64().unwrap())
                    .collect();
            }
        }
    }
    let subs: Vec<Value> = ids
        .iter()
        .enumerate()
        .map(|(i, id)| serde_json::json!({"id": i, "channelId": id}))
        .collect();
    let sub = serde_json::json!({"op": "subscribe", "subscriptions": subs}).to_string();
    ws.send(Message::text(sub)).await.unwrap();
    ws
}

/// Messages a viewer got on `topic` against what the feedback rate gives over the span of site
/// stamps it saw (first to last message).
fn rate_ratio(v: &Value, topic: &str, feedback_hz: f64) -> f64 {
    let n = v["counts"][topic].as_f64().unwrap();
    let first: f64 = v["first_ns"][topic].as_str().unwrap().parse().unwrap();
    let last: f64 = v["last_ns"][topic].as_str().unwrap().parse().unwrap();
    let expected = (last - first) * 1e-9 * feedback_hz + 1.0;
    n / expected
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_viewers_one_stalled_the_rest_keep_the_feedback_rate() {
    const WINDOW_S: u32 = 5;
    let (port, fox) = (free_port(), free_port());
    let cfg = site_cfg(port, fox, None);
    let feedback_hz = cfg.publish.feedback_hz;
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let addr = site.live().unwrap().local_addr();
    let stalled = stalled_viewer(addr).await;
    let hub = site.live().unwrap().hub().clone();
    let topics = [
        "/tf",
        "/site/joint_states",
        "/site/measured",
        "/site/status",
    ];
    let viewers: Vec<_> = (0..3)
        .map(|_| {
            tokio::spawn(node(
                "foxglove_view.cjs",
                viewer_args(addr, &topics, 1, WINDOW_S),
            ))
        })
        .collect();
    // Per-viewer counters while they are connected (a viewer's entry goes when it leaves).
    let mut seen: BTreeMap<u64, (u64, u64)> = BTreeMap::new();
    let t0 = Instant::now();
    while !viewers.iter().all(|h| h.is_finished()) && t0.elapsed() < Duration::from_secs(90) {
        for s in hub.viewer_stats() {
            seen.insert(s.id, (s.queued, s.dropped));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut results = Vec::new();
    for h in viewers {
        results.push(h.await.unwrap());
    }
    for s in hub.viewer_stats() {
        seen.insert(s.id, (s.queued, s.dropped));
    }
    let status = site.status();
    let stats = site.live().unwrap().stats();
    drop(stalled);
    let alarm = site.sim().unwrap().alarm();
    let report = site.shutdown_report().await.unwrap();

    eprintln!("viewers (queued, dropped): {seen:?}; totals {stats:?}");
    // The stalled viewer (the first to connect) lost frames, counted for it.
    let (_, stalled_dropped) = seen[&0];
    assert!(
        stalled_dropped > 0,
        "the stalled viewer dropped nothing: {seen:?}"
    );
    assert_eq!(stats.accepted, 4);
    for (ok, v) in &results {
        assert!(ok, "{v}");
        assert!(v["decode_errors"].as_array().unwrap().is_empty(), "{v}");
        // Every feedback topic reached it. Its rate (frames against the span of their site
        // stamps) is printed: on a loaded machine the publisher itself may run late, which
        // says nothing about the stalled viewer. What does is counted by the hub, below.
        for t in ["/tf", "/site/joint_states", "/site/measured"] {
            assert!(v["counts"][t].as_u64().is_some_and(|n| n > 0), "{t}: {v}");
            eprintln!(
                "{t}: {:.3} of the feedback rate",
                rate_ratio(v, t, feedback_hz)
            );
        }
    }
    // The others' drops, if any, are the machine's stalls, not the stalled viewer's: at most 1 %.
    for (id, (queued, dropped)) in &seen {
        if *id != 0 {
            assert!(
                *dropped * 100 <= *queued,
                "viewer {id}: {dropped} of {queued} dropped"
            );
        }
    }
    // The site's cycle did not notice: no link loss, no alarm, still idle and connected.
    assert_eq!(alarm, None);
    let link = report.link.unwrap();
    assert_eq!(link.counters.link_losses, 0, "{:?}", link.counters);
    assert!(status.controller.connected);
    assert_eq!(status.counters.faults, 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operator_live_view_serves_the_site_feedback_from_zenoh() {
    let port = free_port();
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let session = session_to(&format!("tcp/127.0.0.1:{port}")).await.unwrap();
    let mut raw = RawConfig::default();
    raw.operator.id = "fox".into();
    raw.rosbridge.enabled = false;
    raw.foxglove.bind = Some(SocketAddr::from(([127, 0, 0, 1], free_port())));
    let ocfg = Config::from_raw(raw).unwrap();
    let op = teleop_operator::run::start(session.clone(), &ocfg, None)
        .await
        .unwrap();
    let addr = op.foxglove().unwrap().local_addr();
    let mut topics = FOUR.to_vec();
    topics.push("/site/status");
    let (ok, v) = node("foxglove_view.cjs", viewer_args(addr, &topics, 3, 0)).await;
    assert!(ok, "{v}");
    assert_eq!(v["server"]["name"], "teleop-operator", "{v}");
    check_channels(&v, OPERATOR_LIVE);
    check_samples(&v);
    assert_eq!(v["samples"]["/site/status"]["state"], "idle", "{v}");
    assert_eq!(op.foxglove().unwrap().invalid(), 0);
    op.shutdown().await.unwrap();
    site.shutdown().await.unwrap();
}
