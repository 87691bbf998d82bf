//! The latency ledger end to end: a WebSocket client (a VR headset's
//! rosbridge client) streams stamped poses into the real operator agent, which drives the real
//! site on its embedded simulator over Zenoh. The site's status carries the ledger's seven stages,
//! its recording has one `/site/ledger` entry per command, and `metrics` prints the ledger. Each
//! entry's stages are present, the ones measured on one clock are in order (non-negative), and
//! `filter` and `servo` come together. That the stages telescope to the whole (the time from the
//! headset's own stamp to the measured motion) is the ledger's own arithmetic, checked with
//! known stamps by its unit tests (robot-site `site::ledger`). No wall-clock thresholds: those
//! are the benchmark's (tests/benches/latency.rs).

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::net::SocketAddr;
use std::time::Duration;

use futures_util::SinkExt;
use serde_json::json;
use teleop_operator::config::{Config, RawConfig};
use teleop_protocol::messages::{SiteState, SiteStatus};
use teleop_protocol::time::unix_now_ns;
use teleop_robot_site::metrics::mcap_read::read_ledger_bytes;
use teleop_robot_site::site::ledger::STAGES;
use teleop_tests::{free_port, session_to, site_defaults};
use tokio_tungstenite::tungstenite::Message;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn publish(ws: &mut Ws, topic: &str, msg: serde_json::Value) {
    ws.send(Message::text(
        json!({"op": "publish", "topic": topic, "msg": msg}).to_string(),
    ))
    .await
    .unwrap();
}

/// A `PoseStamped` at `x` stamped now (ROS 2 header), as a headset would send it.
async fn pose(ws: &mut Ws, x: f64) -> u64 {
    let t = unix_now_ns();
    let stamp = json!({"sec": t / 1_000_000_000, "nanosec": t % 1_000_000_000});
    publish(
        ws,
        "/teleop/target_pose",
        json!({"header": {"stamp": stamp, "frame_id": "base"},
               "pose": {"position": {"x": x, "y": 0.0, "z": 0.5},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}),
    )
    .await;
    t
}

fn operator_config(endpoint: &str) -> Config {
    let mut raw = RawConfig::default();
    raw.operator.id = "alice".into();
    raw.zenoh.connect = vec![endpoint.to_owned()];
    raw.zenoh.multicast = false;
    raw.rosbridge.bind = "127.0.0.1:0".into();
    Config::from_raw(raw).unwrap()
}

async fn status_of(site: &teleop_robot_site::site::RunningSite) -> SiteStatus {
    site.status()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_ledger_has_every_stage_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("ledger.mcap");
    let port = free_port();
    let mut cfg = site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    cfg.record = Some(rec.clone());
    let site = teleop_robot_site::site::start(&cfg, Default::default())
        .await
        .unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let op_cfg = operator_config(&ep);
    let op = teleop_operator::run::start(session_to(&ep).await.unwrap(), &op_cfg, None)
        .await
        .unwrap();
    let addr: SocketAddr = op.rosbridge_addr().unwrap();
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}"))
        .await
        .unwrap();
    // The lease and the clock sync first.
    let t0 = std::time::Instant::now();
    while !(op.lease_held() && status_of(&site).await.clock_synced) {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no lease / clock sync"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Clutch in at rest, then a ramp of 30 mm at 0.1 m/s, then still: 90 Hz samples.
    publish(&mut ws, "/teleop/engage", json!({"data": true})).await;
    let mut engaged = false;
    for k in 0..240u32 {
        let t = f64::from(k) / 90.0;
        let x = 0.4 + (0.1 * (t - 0.3).max(0.0)).min(0.03);
        pose(&mut ws, x).await;
        tokio::time::sleep(Duration::from_micros(11_111)).await;
        engaged |= site.status().state == SiteState::Engaged;
    }
    assert!(engaged, "the site never engaged");
    // The status: every stage, servo included (the arm moved).
    let st = site.status();
    let l = st.ledger_ms.expect("a ledger in the status");
    let names: Vec<&str> = l.stages.iter().map(|s| s.stage.as_str()).collect();
    assert_eq!(names, STAGES, "every stage, in order");
    assert!(l.n > 0 && l.whole_p50 > 0.0 && l.whole_p99 >= l.whole_p50);
    publish(&mut ws, "/teleop/engage", json!({"data": false})).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    drop(ws);
    op.shutdown().await.unwrap();
    site.shutdown().await.unwrap();

    // The recording: one entry per ledgered command.
    let buf = std::fs::read(&rec).unwrap();
    let rows = read_ledger_bytes(&buf).unwrap();
    assert!(rows.len() > 50, "{} ledger entries", rows.len());
    let mut with_motion = 0;
    for r in &rows {
        let names: Vec<&str> = r.stages_ms.keys().map(String::as_str).collect();
        let mut want: Vec<&str> = STAGES.to_vec();
        want.sort_unstable();
        assert_eq!(names, want, "seq {}: every stage named", r.seq);
        let st = |n: &str| r.stages_ms[n];
        // Measured on one clock each (operator: the first two; site: the last three): in order.
        for n in ["vr_to_operator", "operator", "site_queue", "cycle_to_move"] {
            let v = st(n).unwrap_or_else(|| panic!("seq {}: no {n}", r.seq));
            assert!(v >= 0.0, "seq {}: {n} = {v} ms", r.seq);
        }
        assert!(st("network").is_some());
        // `filter` and `servo` come together (a set-point that moved) or not at all.
        assert_eq!(
            st("filter").is_some(),
            st("servo").is_some(),
            "seq {}",
            r.seq
        );
        if let (Some(f), Some(s)) = (st("filter"), st("servo")) {
            assert!(f >= 0.0, "seq {}: filter = {f} ms", r.seq);
            assert!(s >= 0.0, "seq {}: servo = {s} ms", r.seq);
            with_motion += 1;
        }
    }
    assert!(with_motion > 10, "{with_motion} entries saw the arm move");
    // `metrics` prints it.
    let mut out = Vec::new();
    teleop_robot_site::metrics::run_metrics(&rec, false, None, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert!(text.contains("Latency ledger"), "{text}");
    for s in STAGES {
        assert!(text.contains(&format!("| {s} |")), "no {s} row:\n{text}");
    }
}
