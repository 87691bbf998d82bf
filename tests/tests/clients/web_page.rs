//! The operator's browser page in a real headless Chromium (Debian's `chromium`,
//! which `scripts/test` installs) driven by playwright-core from web/ (`npm ci`, built by
//! `npm run build`; both run by `scripts/test`), its WebXR emulated by Meta's iwer. A real site
//! (embedded simulator) and a real operator with `--web` run in-process; this test watches the
//! arm through its own Zenoh subscriber while web/test/page.mjs drives the page step by step:
//! - the page loads with no console errors and fetches nothing off the agent; the WebGL canvas
//!   is not blank (pixels); the joint values it shows are within 1e-3 rad of what Zenoh says;
//! - desktop: C held (clutch) and six presses of W (5 mm each) move the site's arm 30 ± 3 mm;
//!   releasing holds it;
//! - "Enter VR" starts an immersive-vr session; the emulated right controller, squeeze held,
//!   moves 30 mm and the arm moves 30 ± 3 mm; releasing squeeze holds it even as the controller
//!   moves back;
//! - the "E-stop" button puts the site in `estop`; after a reset, the space key does too.
//!
//! It also writes docs/img/web.png (desktop mode, clutched mid-move) when TELEOP_WEB_SCREENSHOT
//! names a file.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use serde_json::Value;
use teleop_operator::config::{Config, RawConfig};
use teleop_protocol::messages::{JointState, SiteState};
use teleop_tests::{free_port, measured_position, session_to, wait_state};

const CELL: &str = "cell1";

/// Site events that end a move for reasons of the test machine, not of the page or the agent:
/// the site's own feedback and wrench polls starved by the software-rendering browser beside it
/// (two cores), and the latency watchdog. A command timeout or an expired lease is not among
/// them: the agent re-sends the last delta while the page's stream stalls (up to `stale_ms`)
/// and renews its lease on its own, so those are what a regression of the page's path produces.
const STARVED: [&str; 3] = [
    "watchdog:wrench_stale",
    "watchdog:feedback_stale",
    "watchdog:latency_high",
];

/// Moves done again (both moves together) after a hold in [`STARVED`] spoiled one.
const MAX_RETRIES: usize = 2;

fn web_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("web")
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The measured position once the arm is at rest (two readings 300 ms apart within 0.2 mm).
async fn settled(s: &zenoh::Session) -> [f64; 3] {
    let mut last = measured_position(s, CELL).await.unwrap();
    for _ in 0..40 {
        tokio::time::sleep(Duration::from_millis(300)).await;
        let now = measured_position(s, CELL).await.unwrap();
        if dist(now, last) < 2e-4 {
            return now;
        }
        last = now;
    }
    panic!("the arm never came to rest (last {last:?})");
}

async fn joints(s: &zenoh::Session) -> Vec<f64> {
    let sub = s
        .declare_subscriber(format!("teleop/{CELL}/site/joint_states"))
        .await
        .unwrap();
    let x = sub.recv_async().await.unwrap();
    teleop_protocol::decode::<JointState>(&x.payload().to_bytes())
        .unwrap()
        .position
}

async fn reset(s: &zenoh::Session) {
    let replies = s
        .get(format!("teleop/{CELL}/site/reset"))
        .timeout(Duration::from_secs(2))
        .await
        .unwrap();
    let r = replies.recv_async().await.unwrap();
    let ok = r.result().unwrap();
    let v: Value = serde_json::from_slice(&ok.payload().to_bytes()).unwrap();
    assert_eq!(v["accepted"], true, "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_page_drives_the_site_in_desktop_and_webxr_modes() {
    let web = web_dir();
    assert!(
        web.join("node_modules/playwright-core").is_dir() && web.join("dist/app.js").is_file(),
        "web/ is not installed and built: run the tests with ./scripts/test (it runs `npm ci` and \
         `npm run build` in web/)"
    );
    assert!(
        Path::new("/usr/bin/chromium").is_file(),
        "Chromium is missing: `apt-get update && apt-get install -y chromium` (scripts/test does \
         this when it can)"
    );
    let port = free_port();
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let watch = session_to(&endpoint).await.unwrap();
    // The site's events (holds, faults, e-stops), for the failure messages.
    let events = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let ev = events.clone();
    let _events = watch
        .declare_subscriber(format!("teleop/{CELL}/site/events"))
        .callback(move |s| {
            let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap_or_default();
            ev.lock()
                .unwrap()
                .push(format!("{}:{}", v["kind"], v["code"]).replace('"', ""));
        })
        .await
        .unwrap();
    let session = session_to(&endpoint).await.unwrap();
    let mut raw = RawConfig::default();
    raw.operator.id = "browser".into();
    raw.rosbridge.bind = format!("127.0.0.1:{}", free_port());
    raw.web.bind = Some(SocketAddr::from(([127, 0, 0, 1], free_port())));
    // Headless Chromium renders WebGL in software (SwiftShader); on the shared 2-core test
    // machine at load 8–10 the page's 60 Hz pose stream was measured with gaps of 0.4–0.9 s
    // (`timing.maxGapMs` in the log). The default `stale_ms` (250 ms) would clutch out and start
    // a new epoch mid-move; meanwhile the agent's keep-alive re-sends the last delta, so a longer
    // tolerance changes nothing else. A headset's browser renders on its GPU.
    raw.input.stale_ms = 2000;
    let ocfg = Config::from_raw(raw).unwrap();
    let op = teleop_operator::run::start(session.clone(), &ocfg, None)
        .await
        .unwrap();
    let url = format!("http://{}", op.web_addr().unwrap());
    for _ in 0..100 {
        if op.lease_held() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(op.lease_held(), "the operator never got the lease");

    let mut args = vec![web.join("test/page.mjs").display().to_string(), url.clone()];
    if let Ok(shot) = std::env::var("TELEOP_WEB_SCREENSHOT") {
        args.extend(["--screenshot".into(), shot]);
    }
    // The browser runs at nice 10: on the test machine it shares two cores with the site, and
    // software WebGL (SwiftShader) at full priority starved the site's wrench poll past its 50 ms
    // watchdog (`wrench_stale` holds, seen in this test at load 10). On a real cell the page
    // runs on another machine.
    let mut child = Command::new("nice")
        .args(["-n", "10", "node"])
        .args(&args)
        .current_dir(&web)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("node is required (scripts/test checks for it)");
    let mut stdin = child.stdin.take().unwrap();
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<String>();
    let stdout = child.stdout.take().unwrap();
    std::thread::Builder::new()
        .name("page-mjs-stdout".into())
        .spawn(move || {
            for line in BufReader::new(stdout).lines() {
                match line {
                    Ok(l) => {
                        if tx.send(l).is_err() {
                            return;
                        }
                    }
                    Err(_) => return,
                }
            }
        })
        .unwrap();

    let mut before = [0.0; 3];
    let mut events_at_before = 0;
    let mut retries: Vec<String> = Vec::new();
    let mut moved = [0.0; 3];
    let mut result = None;
    let mut steps = Vec::new();
    while let Some(line) = tokio::time::timeout(Duration::from_secs(120), rx.recv())
        .await
        .expect("page.mjs stopped talking for 120 s")
    {
        let v: Value = serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("page.mjs printed a non-JSON line ({e}): {line}"));
        if v.get("result").is_some() {
            result = Some(v);
            break;
        }
        let step = v["step"].as_str().unwrap().to_owned();
        eprintln!("page.mjs: {}", line.chars().take(600).collect::<String>());
        steps.push(step.clone());
        match step.as_str() {
            "joints" => {
                let zenoh = joints(&watch).await;
                let shown: Vec<f64> = v["shown"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                assert_eq!(shown.len(), 6, "{v}");
                for (i, (a, b)) in shown.iter().zip(&zenoh).enumerate() {
                    assert!((a - b).abs() <= 1e-3, "j{}: page {a}, Zenoh {b}", i + 1);
                }
            }
            "desktop_before" | "vr_before" => {
                events_at_before = events.lock().unwrap().len();
                before = settled(&watch).await;
            }
            "desktop_moved" | "vr_moved" => {
                moved = settled(&watch).await;
                let d = dist(moved, before) * 1e3;
                // A hold the page did not cause (a watchdog of the site starved by the loaded
                // test machine) spoils the attempt, not the page: the move is done again from
                // where the arm is, MAX_RETRIES times at most (both moves together), each one
                // reported.
                let during: Vec<String> = events.lock().unwrap()[events_at_before..].to_vec();
                let spoiled_by: Vec<&String> = during
                    .iter()
                    .filter(|e| STARVED.contains(&e.as_str()))
                    .collect();
                if !spoiled_by.is_empty() && (d - 30.0).abs() > 3.0 && retries.len() < MAX_RETRIES {
                    let why = format!("{step}: moved {d:.2} mm, spoiled by {spoiled_by:?}");
                    eprintln!(
                        "{why}; again (retry {} of {MAX_RETRIES})",
                        retries.len() + 1
                    );
                    retries.push(why);
                    stdin.write_all(b"retry\n").unwrap();
                    stdin.flush().unwrap();
                    continue;
                }
                assert!(
                    (d - 30.0).abs() <= 3.0,
                    "{step}: the arm moved {d:.2} mm ({before:?} → {moved:?}); page: {v}; site \
                     events during the move: {during:?}; retries before: {retries:?}"
                );
                if step == "desktop_moved" {
                    // W is base +x.
                    assert!(moved[0] - before[0] > 0.027, "{before:?} → {moved:?}");
                }
            }
            "desktop_released" | "vr_released" => {
                let held = settled(&watch).await;
                let d = dist(held, moved) * 1e3;
                assert!(d < 1.5, "{step}: released, yet the arm moved {d:.2} mm");
            }
            "estop_button" | "estop_key" => {
                wait_state(&watch, CELL, SiteState::Estop).await.unwrap();
                if step == "estop_button" {
                    reset(&watch).await;
                    wait_state(&watch, CELL, SiteState::Idle).await.unwrap();
                }
            }
            other => panic!("unknown step {other}"),
        }
        stdin.write_all(b"ok\n").unwrap();
        stdin.flush().unwrap();
    }
    drop(stdin);
    let status = child.wait().unwrap();
    let result = result.expect("page.mjs ended without a result");
    let r = &result["result"];
    assert!(
        r["console_errors"].as_array().unwrap().is_empty(),
        "console errors: {result}"
    );
    assert!(r["ok"].as_bool().unwrap() && status.success(), "{result}");
    assert_eq!(steps.len(), 9 + 2 * retries.len(), "{steps:?}");
    let attempts = |k: &str| r["checks"][k].as_u64().unwrap() as usize;
    assert_eq!(
        attempts("desktop_attempts") + attempts("vr_attempts"),
        2 + retries.len(),
        "{result}"
    );
    eprintln!("web page: {} retries {retries:?}", retries.len());
    // Whatever the moves measured: the agent never let the site's command watchdog or the
    // lease run out.
    let all = events.lock().unwrap().clone();
    for bad in ["watchdog:command_timeout", "lease:lease_expired"] {
        assert!(!all.iter().any(|e| e == bad), "{bad} in {all:?}");
    }
    let mut firsts: Vec<&str> = Vec::new();
    for s in &steps {
        if !firsts.contains(&s.as_str()) {
            firsts.push(s);
        }
    }
    assert_eq!(
        firsts,
        [
            "joints",
            "desktop_before",
            "desktop_moved",
            "desktop_released",
            "vr_before",
            "vr_moved",
            "vr_released",
            "estop_button",
            "estop_key"
        ]
    );
    assert_eq!(r["checks"]["vr_session"]["active"], true, "{result}");
    assert!(
        r["checks"]["vr_poses_sent"].as_u64().unwrap() > 30,
        "{result}"
    );
    eprintln!("web page checks: {}", r["checks"]);
    op.shutdown().await.unwrap();
    site.shutdown().await.unwrap();
}

/// The page's stream through the agent's `/rosbridge` (the page's own WebSocket, driven here
/// as the page drives it, without a browser) with the default `input.stale_ms` (250 ms): the
/// agent keeps the site's command watchdog fed while poses flow; a stream that stalls well past
/// `stale_ms` (1 s here) clutches out once (the site holds with `clutch_out`, never a command
/// timeout), and the stream coming back with the clutch still held starts a new epoch that
/// drives again. Counts and order only: a slower machine makes the stall longer, never shorter.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_page_stream_stalled_past_the_default_stale_ms_clutches_out_once() {
    use futures_util::SinkExt;
    use serde_json::json;

    let port = free_port();
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let watch = session_to(&endpoint).await.unwrap();
    let events = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let ev = events.clone();
    let _events = watch
        .declare_subscriber(format!("teleop/{CELL}/site/events"))
        .callback(move |s| {
            let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap_or_default();
            ev.lock()
                .unwrap()
                .push(format!("{}:{}", v["kind"], v["code"]).replace('"', ""));
        })
        .await
        .unwrap();
    let mut raw = RawConfig::default();
    raw.operator.id = "page".into();
    raw.rosbridge.bind = format!("127.0.0.1:{}", free_port());
    raw.web.bind = Some(SocketAddr::from(([127, 0, 0, 1], free_port())));
    let ocfg = Config::from_raw(raw).unwrap();
    assert_eq!(ocfg.input.stale_ns, 250_000_000, "the default stale_ms");
    let op = teleop_operator::run::start(session_to(&endpoint).await.unwrap(), &ocfg, None)
        .await
        .unwrap();
    for _ in 0..200 {
        if op.lease_held() && site.status().clock_synced {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(op.lease_held(), "the operator never got the lease");
    let (mut ws, _) =
        tokio_tungstenite::connect_async(format!("ws://{}/rosbridge", op.web_addr().unwrap()))
            .await
            .unwrap();
    type Ws = tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >;
    async fn publish(ws: &mut Ws, topic: &str, msg: Value) {
        let text = json!({"op": "publish", "topic": topic, "msg": msg}).to_string();
        ws.send(tokio_tungstenite::tungstenite::Message::text(text))
            .await
            .unwrap();
    }
    let pose = |x: f64| {
        json!({"header": {"frame_id": "base"},
               "pose": {"position": {"x": x, "y": 0.0, "z": 0.5},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}})
    };
    // Clutch in and stream 60 Hz poses, 10 mm along x over a second.
    publish(&mut ws, "/teleop/engage", json!({"data": true})).await;
    for k in 0..60u32 {
        publish(
            &mut ws,
            "/teleop/target_pose",
            pose(0.4 + 0.01 * f64::from(k) / 60.0),
        )
        .await;
        tokio::time::sleep(Duration::from_millis(16)).await;
    }
    wait_state(&watch, CELL, SiteState::Engaged).await.unwrap();
    let before_stall = events.lock().unwrap().len();
    // The stream stalls (the clutch still held), far past stale_ms.
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let st = site.status();
    assert!(
        matches!(st.state, SiteState::Holding | SiteState::Stopped),
        "{st:?}; events {:?}",
        events.lock().unwrap()
    );
    let during: Vec<String> = events.lock().unwrap()[before_stall..].to_vec();
    assert_eq!(
        during.iter().filter(|e| e.ends_with(":clutch_out")).count(),
        1,
        "{during:?}"
    );
    // The stream comes back: a new epoch engages and drives.
    let at_rest = settled(&watch).await;
    for k in 0..90u32 {
        publish(
            &mut ws,
            "/teleop/target_pose",
            pose(0.41 + 0.01 * f64::from(k) / 90.0),
        )
        .await;
        tokio::time::sleep(Duration::from_millis(16)).await;
    }
    wait_state(&watch, CELL, SiteState::Engaged).await.unwrap();
    // Once this second stream ends the page's stale path clutches out again, as it should:
    // the count below covers the stall and the new epoch only.
    let at_second_engage = events.lock().unwrap().len();
    let moved = settled(&watch).await;
    assert!(
        moved[0] - at_rest[0] > 0.005,
        "the new epoch did not drive: {at_rest:?} → {moved:?}"
    );
    let all = events.lock().unwrap().clone();
    for bad in ["watchdog:command_timeout", "lease:lease_expired"] {
        assert!(!all.iter().any(|e| e == bad), "{bad} in {all:?}");
    }
    assert_eq!(
        all[..at_second_engage]
            .iter()
            .filter(|e| e.ends_with(":clutch_out"))
            .count(),
        1,
        "{all:?}"
    );
    op.shutdown().await.unwrap();
    site.shutdown().await.unwrap();
}
