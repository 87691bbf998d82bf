//! The operator's camera views with independent clients, against a camera publisher written here
//! that does what the contract asks of the site's (docs/CONTRACT.md §4): teleop-camera's moving
//! pattern stamped with the capture-time code, H.264 from teleop-camera's encoder, each access
//! unit a sample of `teleop/{cell}/site/camera/sim` (encoding `video/h264`, congestion control
//! Drop, express, the JSON attachment), and the keyframe queryable (it forces an IDR).
//! - **Browser**: real headless Chromium (web/test/camera.mjs) decodes the stream with
//!   WebCodecs and draws it; the code read from the drawn canvas's pixels against the draw time
//!   (through the page's clock sync) is the glass-to-glass delay, reported. The camera makes one
//!   IDR only (its keyframe interval is an hour), so the page's picture comes from the keyframe
//!   its viewer asked for. Its draw reports arrive on Zenoh as `CameraDrawn`. Stopping the camera
//!   shows `#video-stale`.
//! - **rosbridge**: roslibpy (tests/interop/camera_roslibpy.py) receives
//!   `/camera/sim/image/compressed` JPEGs at about `jpeg_hz`; the operator decodes and encodes
//!   nothing while nobody subscribes, before and after.
//! - **Foxglove**: the official `@foxglove/ws-protocol` client (tests/js/foxglove_view.cjs)
//!   receives `/camera/sim` as `foxglove.CompressedVideo` from the operator's `--foxglove` view
//!   (the camera listed by the site's `site/config`), and its subscription asks for a keyframe.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use teleop_camera::h264::{EncoderSettings, H264Encoder, codec_string};
use teleop_camera::pattern::PatternSource;
use teleop_operator::config::{Config, RawConfig};
use teleop_protocol::camera::{CameraDrawn, VIDEO_H264};
use teleop_protocol::time::unix_now_ns;
use teleop_tests::{free_port, run_python, session_to};
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

const CELL: &str = "cell1";

/// A camera as the site publishes one, on its own thread.
struct FakeCamera {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Access units published.
    published: Arc<AtomicU64>,
    /// Keyframe queries answered.
    queries: Arc<AtomicU64>,
    /// Capture time of each seq.
    t_ns: Arc<Mutex<BTreeMap<u64, u64>>>,
    /// Capture → access unit out of the encoder, ms, per frame.
    encode_ms: Arc<Mutex<Vec<f64>>>,
    _keyframe: zenoh::query::Queryable<()>,
}

impl FakeCamera {
    fn start(session: &zenoh::Session, width: u32, height: u32, fps: u32, keyframe_s: f64) -> Self {
        let force = Arc::new(AtomicBool::new(false));
        let queries = Arc::new(AtomicU64::new(0));
        let (f, q) = (force.clone(), queries.clone());
        let keyframe = session
            .declare_queryable(format!("teleop/{CELL}/site/camera/sim/keyframe"))
            .callback(move |query| {
                f.store(true, Ordering::SeqCst);
                q.fetch_add(1, Ordering::SeqCst);
                let _ = query
                    .reply(query.key_expr().clone(), r#"{"accepted":true}"#)
                    .wait();
            })
            .wait()
            .unwrap();
        let publisher = session
            .declare_publisher(format!("teleop/{CELL}/site/camera/sim"))
            .encoding(Encoding::from(VIDEO_H264))
            .congestion_control(CongestionControl::Drop)
            .express(true)
            .wait()
            .unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let published = Arc::new(AtomicU64::new(0));
        let t_ns = Arc::new(Mutex::new(BTreeMap::new()));
        let encode_ms = Arc::new(Mutex::new(Vec::new()));
        let (st, pb, tn, em) = (
            stop.clone(),
            published.clone(),
            t_ns.clone(),
            encode_ms.clone(),
        );
        let thread = std::thread::Builder::new()
            .name("fake-camera".into())
            .spawn(move || {
                let pattern = PatternSource::new(width, height).unwrap();
                let mut enc = H264Encoder::new(EncoderSettings {
                    keyframe_s,
                    ..EncoderSettings::new(width, height, fps)
                })
                .unwrap();
                let period = Duration::from_secs_f64(1.0 / f64::from(fps));
                let mut next = Instant::now();
                let mut codec = None;
                let mut seq = 0u64;
                while !st.load(Ordering::SeqCst) {
                    let t = unix_now_ns();
                    let frame = pattern.frame(t);
                    let au = enc
                        .encode(&frame, force.swap(false, Ordering::SeqCst))
                        .unwrap();
                    if au.keyframe {
                        codec = codec_string(&au.data).or(codec);
                    }
                    em.lock().unwrap().push((unix_now_ns() - t) as f64 / 1e6);
                    let a = json!({"seq": seq, "t_ns": t, "keyframe": au.keyframe,
                        "width": width, "height": height, "codec": "h264",
                        "codec_string": codec.clone().unwrap_or_default(),
                        "t_published_ns": unix_now_ns()});
                    tn.lock().unwrap().insert(seq, t);
                    publisher
                        .put(au.data)
                        .attachment(a.to_string())
                        .wait()
                        .unwrap();
                    pb.fetch_add(1, Ordering::SeqCst);
                    seq += 1;
                    next += period;
                    let now = Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    } else {
                        next = now;
                    }
                }
            })
            .unwrap();
        Self {
            stop,
            thread: Some(thread),
            published,
            queries,
            t_ns,
            encode_ms,
            _keyframe: keyframe,
        }
    }

    fn stop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            t.join().unwrap();
        }
    }
}

impl Drop for FakeCamera {
    fn drop(&mut self) {
        self.stop();
    }
}

/// p50 and p99 of `v` (sorted here).
fn quantiles(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((p * v.len() as f64) as usize).min(v.len() - 1)];
    (q(0.5), q(0.99))
}

/// An operator agent and a camera publisher sharing one loopback Zenoh link.
async fn rig(
    edit: impl FnOnce(&mut RawConfig),
) -> (zenoh::Session, teleop_operator::run::OperatorHandle) {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("listen/endpoints", &json!([endpoint]).to_string())
        .unwrap();
    let site = zenoh::open(c).await.unwrap();
    let session = session_to(&endpoint).await.unwrap();
    let mut raw = RawConfig::default();
    raw.operator.cell = CELL.into();
    raw.operator.id = "viewer".into();
    raw.rosbridge.bind = format!("127.0.0.1:{}", free_port());
    edit(&mut raw);
    let op = teleop_operator::run::start(session, &Config::from_raw(raw).unwrap(), None)
        .await
        .unwrap();
    (site, op)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn chromium_draws_the_camera_and_measures_glass_to_glass() {
    let web = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("web");
    assert!(
        web.join("node_modules/playwright-core").is_dir() && web.join("dist/app.js").is_file(),
        "web/ is not installed and built: run the tests with ./scripts/test (it runs `npm ci` and \
         `npm run build` in web/)"
    );
    assert!(
        Path::new("/usr/bin/chromium").is_file(),
        "Chromium is missing: `apt-get update && apt-get install -y chromium`"
    );
    let (site, op) = rig(|raw| {
        raw.web.bind = Some(SocketAddr::from(([127, 0, 0, 1], free_port())));
    })
    .await;
    // One IDR, at the start, before any viewer: every later one is asked for.
    let mut camera = FakeCamera::start(&site, 640, 480, 30, 3600.0);
    let drawn: Arc<Mutex<Vec<CameraDrawn>>> = Arc::default();
    // The keyframe queries the camera had answered when the first draw report came.
    let queries_at_first_picture = Arc::new(AtomicU64::new(u64::MAX));
    let (d, q, at_first) = (
        drawn.clone(),
        camera.queries.clone(),
        queries_at_first_picture.clone(),
    );
    let _drawn_sub = site
        .declare_subscriber(format!("teleop/{CELL}/operator/viewer/camera_drawn"))
        .callback(move |s| {
            if let Ok(r) = serde_json::from_slice::<CameraDrawn>(&s.payload().to_bytes()) {
                let mut d = d.lock().unwrap();
                if d.is_empty() {
                    at_first.store(q.load(Ordering::SeqCst), Ordering::SeqCst);
                }
                d.push(r);
            }
        })
        .await
        .unwrap();
    let url = format!("http://{}", op.web_addr().unwrap());

    // At normal priority: no site's control loop shares the machine here (the page test of the
    // arm runs the browser at nice 10 for that), and the delay measured is the page's.
    let mut child = Command::new("node")
        .arg(web.join("test/camera.mjs"))
        .arg(&url)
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
        .name("camera-mjs-stdout".into())
        .spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    return;
                }
            }
        })
        .unwrap();
    let mut result = None;
    let mut steps = Vec::new();
    while let Some(line) = tokio::time::timeout(Duration::from_secs(180), rx.recv())
        .await
        .expect("camera.mjs stopped talking for 180 s")
    {
        let v: Value = serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("camera.mjs printed a non-JSON line ({e}): {line}"));
        if v.get("result").is_some() {
            result = Some(v);
            break;
        }
        eprintln!("camera.mjs: {line}");
        let step = v["step"].as_str().unwrap().to_owned();
        match step.as_str() {
            "drawn" => {}
            "stop_camera" => camera.stop(),
            other => panic!("unknown step {other}"),
        }
        steps.push(step);
        stdin.write_all(b"ok\n").unwrap();
        stdin.flush().unwrap();
    }
    drop(stdin);
    let status = child.wait().unwrap();
    let result = result.expect("camera.mjs ended without a result");
    let r = &result["result"];
    eprintln!("camera page checks: {}", r["checks"]);
    assert!(
        r["console_errors"].as_array().unwrap().is_empty(),
        "console errors: {result}"
    );
    assert!(r["ok"].as_bool().unwrap() && status.success(), "{result}");
    assert_eq!(steps, ["drawn", "stop_camera"]);
    let g = &r["checks"]["glass_to_glass"];
    assert!(g["n"].as_u64().unwrap() >= 30, "{g}");
    assert_eq!(g["mismatched"], 0, "{g}");
    assert!(
        r["checks"]["stale_text"]
            .as_str()
            .unwrap()
            .contains("stale")
    );
    // The page's first picture came from a keyframe its viewer asked for (the camera makes none
    // by itself after its first frame).
    let queries_at_first_picture = queries_at_first_picture.load(Ordering::SeqCst);
    assert!(
        (1..u64::MAX).contains(&queries_at_first_picture),
        "no keyframe query before the first picture"
    );

    // The draw reports reached Zenoh on the operator clock, each for a frame published.
    let reports = drawn.lock().unwrap().clone();
    let captured = camera.t_ns.lock().unwrap().clone();
    assert!(reports.len() >= 30, "{} draw reports", reports.len());
    let mut capture_to_drawn = Vec::new();
    let mut operator_to_drawn = Vec::new();
    for d in &reports {
        assert_eq!(d.name, "sim");
        let t = captured[&d.seq];
        let rx = d.t_received_ns.unwrap();
        assert!(rx >= t, "received before captured: {d:?}");
        capture_to_drawn.push((d.t_drawn_ns as f64 - t as f64) / 1e6);
        operator_to_drawn.push((d.t_drawn_ns as f64 - rx as f64) / 1e6);
    }
    let (c50, c99) = quantiles(capture_to_drawn);
    let (o50, o99) = quantiles(operator_to_drawn);
    let (e50, e99) = quantiles(camera.encode_ms.lock().unwrap().clone());
    eprintln!(
        "glass to glass (canvas pixels vs draw time, {} samples): p50 {:.1} ms, p99 {:.1} ms; \
         from the {} draw reports: capture → drawn p50 {c50:.1} / p99 {c99:.1} ms, operator → drawn \
         p50 {o50:.1} / p99 {o99:.1} ms; this test's camera capture → encoded p50 {e50:.1} / p99 \
         {e99:.1} ms; {} access units published, {} keyframe queries ({} before the first picture)",
        g["n"],
        g["p50_ms"].as_f64().unwrap(),
        g["p99_ms"].as_f64().unwrap(),
        reports.len(),
        camera.published.load(Ordering::SeqCst),
        camera.queries.load(Ordering::SeqCst),
        queries_at_first_picture,
    );
    let stats = op.cameras().unwrap().stats();
    assert!(stats.refused.is_empty(), "{stats:?}");
    op.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roslibpy_gets_jpeg_at_jpeg_hz_and_nothing_is_encoded_unsubscribed() {
    let jpeg_hz = 10.0;
    let (site, op) = rig(|raw| raw.camera.jpeg_hz = jpeg_hz).await;
    let camera = FakeCamera::start(&site, 640, 480, 30, 2.0);
    let cams = op.cameras().unwrap();
    // Frames flow to the operator, nobody subscribes: nothing is decoded or encoded.
    let t0 = Instant::now();
    while cams
        .stats()
        .streams
        .get("sim")
        .is_none_or(|s| s.forwarded < 30)
    {
        assert!(t0.elapsed() < Duration::from_secs(30), "{:?}", cams.stats());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let idle = cams.stats().jpeg.unwrap();
    assert_eq!(
        (idle.fed, idle.decoded, idle.encoded),
        (0, 0, 0),
        "{idle:?}"
    );

    let port = op.rosbridge_addr().unwrap().port().to_string();
    let duration_s = 4.0;
    let py = tokio::task::spawn_blocking(move || {
        run_python(
            "camera_roslibpy.py",
            &[
                "--port",
                &port,
                "--camera",
                "sim",
                "--duration",
                &duration_s.to_string(),
                "--linger",
                "1",
            ],
        )
    })
    .await
    .unwrap()
    .unwrap();
    eprintln!(
        "roslibpy: images {}, rate {} Hz, bad {}, ages {}",
        py["images"], py["rate_hz"], py["bad"], py["ages"]
    );
    assert!(py["errors"].as_array().unwrap().is_empty(), "{py}");
    assert_eq!(py["bad"], 0, "{py}");
    let images = py["images"].as_u64().unwrap();
    // About jpeg_hz over the subscription (the first picture waits for an IDR): counted, with a
    // wide margin for a loaded machine, and never more than the gate lets through.
    assert!(images >= 5, "{py}");
    assert!(images as f64 <= jpeg_hz * (duration_s + 1.0) + 2.0, "{py}");
    assert!(py["ages"].as_u64().unwrap() >= 1, "{py}");
    let stamps: Vec<u64> = py["stamps_ns"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    let captured = camera.t_ns.lock().unwrap().clone();
    assert!(
        stamps.iter().all(|s| captured.values().any(|t| t == s)),
        "every header.stamp is a capture time"
    );
    assert!(stamps.windows(2).all(|w| w[0] < w[1]), "stamps in order");
    assert_eq!(py["first_header"]["frame_id"], "camera_sim");
    // Unsubscribed again: the encodes stop (one in flight at most).
    let after = cams.stats().jpeg.unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let later = cams.stats().jpeg.unwrap();
    assert!(later.encoded <= after.encoded + 1, "{after:?} → {later:?}");
    assert!(later.decoded <= after.decoded + 1, "{after:?} → {later:?}");
    assert!(after.encoded >= images, "{after:?}");
    let ages: Vec<f64> = py["age_ms"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    let (a50, a99) = quantiles(ages);
    eprintln!(
        "jpeg path: {after:?}; roslibpy {images} images over {duration_s} s ({} Hz measured); capture → JPEG published p50 {a50:.1} / p99 {a99:.1} ms",
        py["rate_hz"]
    );
    drop(camera);
    op.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foxglove_client_gets_the_camera_from_the_operator_view() {
    let js = Path::new(env!("CARGO_MANIFEST_DIR")).join("js");
    assert!(
        js.join("node_modules/@foxglove/ws-protocol").is_dir(),
        "tests/js/node_modules is missing: run the tests with ./scripts/test (it runs npm ci)"
    );
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("listen/endpoints", &json!([endpoint]).to_string())
        .unwrap();
    let site = zenoh::open(c).await.unwrap();
    // The site's configuration lists its camera (what the operator's view builds channels from).
    let _config = site
        .declare_queryable(format!("teleop/{CELL}/site/config"))
        .callback(|q| {
            let _ = q
                .reply(
                    q.key_expr().clone(),
                    r#"{"cell":"cell1","camera":[{"name":"sim","width":320,"height":240}]}"#,
                )
                .wait();
        })
        .await
        .unwrap();
    let session = session_to(&endpoint).await.unwrap();
    let mut raw = RawConfig::default();
    raw.operator.cell = CELL.into();
    raw.operator.id = "viewer".into();
    raw.rosbridge.bind = format!("127.0.0.1:{}", free_port());
    raw.foxglove.bind = Some(SocketAddr::from(([127, 0, 0, 1], free_port())));
    let op = teleop_operator::run::start(session, &Config::from_raw(raw).unwrap(), None)
        .await
        .unwrap();
    let live = op.foxglove().unwrap();
    assert_eq!(live.cameras().len(), 1, "the camera of site/config");
    let camera = FakeCamera::start(&site, 320, 240, 30, 3600.0);
    let addr = live.local_addr();
    let queries_before = camera.queries.load(Ordering::SeqCst);
    let out = tokio::task::spawn_blocking(move || {
        Command::new("node")
            .arg(js.join("foxglove_view.cjs"))
            .args([
                &format!("ws://{addr}"),
                "--topics",
                "/camera/sim",
                "--min",
                "20",
                "--keyframes",
                "1",
                "--timeout-s",
                "60",
            ])
            .current_dir(&js)
            .output()
            .expect("node is required (scripts/test checks for it)")
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v: Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert!(out.status.success(), "{v}");
    let ch = v["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["topic"] == "/camera/sim")
        .unwrap();
    assert_eq!(ch["schemaName"], "foxglove.CompressedVideo", "{ch}");
    assert_eq!(ch["schemaParses"], true, "{ch}");
    assert!(v["counts"]["/camera/sim"].as_u64().unwrap() >= 20, "{v}");
    assert!(v["decode_errors"].as_array().unwrap().is_empty(), "{v}");
    // The client's per-message checks (tests/js/video.cjs): Annex B in base64, the format and
    // frame, stamped with the log time, keyframe flags true to the NAL units, seq increasing.
    let st = &v["video"]["/camera/sim"];
    let n = st["messages"].as_u64().unwrap();
    assert!(n >= 20, "{st}");
    assert_eq!(st["annexb"], n, "{st}");
    assert_eq!(st["stamped"], n, "{st}");
    assert_eq!(st["formats"], json!(["h264"]), "{st}");
    assert_eq!(st["frame_ids"], json!(["camera_sim"]), "{st}");
    assert_eq!(
        (st["flag_mismatches"].as_u64(), st["seq_backwards"].as_u64()),
        (Some(0), Some(0)),
        "{st}"
    );
    // The camera makes no IDR after its first frame: this one came because the subscription
    // asked for it.
    assert!(st["keyframes"].as_u64().unwrap() >= 1, "{st}");
    assert_eq!(st["idr_complete"], st["keyframes"], "{st}");
    let m = &st["sample"];
    let t = m["timestamp"]["sec"].as_u64().unwrap() * 1_000_000_000
        + m["timestamp"]["nsec"].as_u64().unwrap();
    let seq = m["seq"].as_u64().unwrap();
    assert_eq!(
        camera.t_ns.lock().unwrap()[&seq],
        t,
        "stamped with the capture time"
    );
    let asked = camera.queries.load(Ordering::SeqCst) - queries_before;
    assert!(
        asked >= 1,
        "the Foxglove subscription asked for no keyframe"
    );
    eprintln!("foxglove /camera/sim: {n} messages, {asked} keyframe queries, {st}");
    drop(camera);
    op.shutdown().await.unwrap();
}
