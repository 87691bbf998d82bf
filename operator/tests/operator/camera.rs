//! The operator's camera side against a camera publisher written here, two Zenoh sessions in
//! one process over `tcp/127.0.0.1:<free port>`: samples published as the contract says (the
//! access unit as payload, encoding `video/h264`, the JSON attachment) on
//! `teleop/{cell}/site/camera/{name}`, a keyframe queryable that counts its queries, and real
//! WebSocket viewers of the operator's page server. The payloads are opaque to the operator, so
//! they are bytes of a known pattern here (decoding is tested with the page and rosbridge).
//! - malformed samples are refused and counted by kind; good ones counted;
//! - a `seq` gap asks for a keyframe, rate-limited (counted by the queryable), and the stream
//!   waits for the IDR;
//! - a viewer that never reads does not hold back another one, and its queue stays bounded;
//! - the clock sync over the viewer's socket, draw reports published as `CameraDrawn` on the
//!   operator clock, and refused for frames not sent; the page server's camera routes and their
//!   Origin check.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::{Value, json};
use teleop_operator::camera::CameraStats;
use teleop_operator::camera::wire::parse_frame_message;
use teleop_operator::config::{Config, RawConfig};
use teleop_operator::run::{self, OperatorHandle};
use teleop_protocol::camera::{CameraDrawn, CameraName, VIDEO_H264};
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{CellId, Keys};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use zenoh::Session;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

const WAIT: Duration = Duration::from_secs(20);

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn session(listen: Option<&str>, connect: Option<&str>) -> Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5(
        "listen/endpoints",
        &json!(listen.map_or(vec![], |l| vec![l])).to_string(),
    )
    .unwrap();
    if let Some(ep) = connect {
        c.insert_json5("connect/endpoints", &json!([ep]).to_string())
            .unwrap();
    }
    zenoh::open(c).await.unwrap()
}

/// A fake site's camera side and an operator agent (rosbridge and page on free ports).
struct Rig {
    site: Session,
    keys: Keys,
    op: OperatorHandle,
    _assets: tempfile::TempDir,
    keyframe_queries: Arc<AtomicU64>,
    _keyframe: zenoh::query::Queryable<()>,
}

fn sim() -> CameraName {
    CameraName::new("sim").unwrap()
}

impl Rig {
    async fn start(edit: impl FnOnce(&mut RawConfig)) -> Self {
        let ep = format!("tcp/127.0.0.1:{}", free_port());
        let site = session(Some(&ep), None).await;
        let op_session = session(None, Some(&ep)).await;
        let keys = Keys::new(&CellId::default());
        let queries = Arc::new(AtomicU64::new(0));
        let q = queries.clone();
        let keyframe = site
            .declare_queryable(keys.camera_keyframe(&sim()))
            .callback(move |query| {
                use zenoh::Wait;
                q.fetch_add(1, Ordering::SeqCst);
                let _ = query
                    .reply(query.key_expr().clone(), r#"{"accepted":true}"#)
                    .wait();
            })
            .await
            .unwrap();
        let assets = tempfile::tempdir().unwrap();
        std::fs::write(assets.path().join("index.html"), "<!doctype html>").unwrap();
        std::fs::write(assets.path().join("app.js"), "").unwrap();
        let mut raw = RawConfig::default();
        raw.operator.id = "viewer".into();
        raw.rosbridge.bind = "127.0.0.1:0".into();
        raw.web.bind = Some(SocketAddr::from(([127, 0, 0, 1], 0)));
        raw.web.assets_dir = Some(assets.path().to_owned());
        edit(&mut raw);
        let config = Config::from_raw(raw).unwrap();
        let op = run::start(op_session, &config, None).await.unwrap();
        Self {
            site,
            keys,
            op,
            _assets: assets,
            keyframe_queries: queries,
            _keyframe: keyframe,
        }
    }

    fn stats(&self) -> CameraStats {
        self.op.cameras().unwrap().stats()
    }

    async fn wait_for(&self, what: &str, f: impl Fn(&CameraStats) -> bool) -> CameraStats {
        let t0 = Instant::now();
        loop {
            let s = self.stats();
            if f(&s) {
                return s;
            }
            assert!(t0.elapsed() < WAIT, "timed out waiting for {what}: {s:#?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// A publisher of camera `name` as the site declares it (Block here: the counts are exact).
    async fn camera(&self, name: &str) -> zenoh::pubsub::Publisher<'static> {
        let p = self
            .site
            .declare_publisher(format!("teleop/{}/site/camera/{name}", self.keys.cell()))
            .encoding(Encoding::from(VIDEO_H264))
            .congestion_control(CongestionControl::Block)
            .express(true)
            .await
            .unwrap();
        let t0 = Instant::now();
        while !p.matching_status().await.unwrap().matching() {
            assert!(t0.elapsed() < WAIT, "the operator never subscribed");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        p
    }

    fn ws_url(&self, path: &str) -> String {
        format!("ws://{}{path}", self.op.web_addr().unwrap())
    }
}

fn attachment(seq: u64, keyframe: bool) -> Value {
    json!({"seq": seq, "t_ns": unix_now_ns(), "keyframe": keyframe, "width": 640, "height": 480,
           "codec": "h264", "codec_string": "avc1.42E01F"})
}

/// An access unit stand-in: `len` bytes, the first eight the seq.
fn au(seq: u64, len: usize) -> Vec<u8> {
    let mut v = vec![(seq % 251) as u8; len.max(8)];
    v[..8].copy_from_slice(&seq.to_be_bytes());
    v
}

async fn put(p: &zenoh::pubsub::Publisher<'static>, seq: u64, keyframe: bool, len: usize) {
    p.put(au(seq, len))
        .attachment(attachment(seq, keyframe).to_string())
        .await
        .unwrap();
}

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

async fn next_text(ws: &mut Ws) -> Value {
    loop {
        let m = tokio::time::timeout(WAIT, ws.next())
            .await
            .expect("a message")
            .unwrap()
            .unwrap();
        if let Message::Text(t) = m {
            return serde_json::from_str(t.as_str()).unwrap();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn malformed_camera_samples_are_refused_and_counted() {
    let rig = Rig::start(|r| r.camera.max_frame_bytes = 4096).await;
    let good = rig.camera("sim").await;
    let upper = rig.camera("Sim").await;
    // No attachment; an attachment that is not JSON; one that is JSON of the wrong shape; a codec
    // we do not speak; an impossible size; a frame over max_frame_bytes; an empty frame; a key
    // whose name is not a camera name.
    good.put(au(0, 100)).await.unwrap();
    good.put(au(0, 100)).attachment("not json").await.unwrap();
    good.put(au(0, 100))
        .attachment(r#"{"seq":"zero"}"#)
        .await
        .unwrap();
    let mut a = attachment(0, true);
    a["codec"] = "vp9".into();
    good.put(au(0, 100))
        .attachment(a.to_string())
        .await
        .unwrap();
    let mut a = attachment(0, true);
    a["width"] = 0.into();
    good.put(au(0, 100))
        .attachment(a.to_string())
        .await
        .unwrap();
    put(&good, 0, true, 5000).await;
    good.put(Vec::<u8>::new())
        .attachment(attachment(0, true).to_string())
        .await
        .unwrap();
    put(&upper, 0, true, 100).await;
    for seq in 0..10 {
        put(&good, seq, seq == 0, 1000).await;
    }
    let s = rig
        .wait_for("every sample judged", |s| {
            s.refused.values().sum::<u64>() == 8
                && s.streams.get("sim").is_some_and(|c| c.frames == 10)
        })
        .await;
    let refused: Vec<(&str, u64)> = s.refused.iter().map(|(k, v)| (k.as_str(), *v)).collect();
    assert_eq!(
        refused,
        [
            ("bad_attachment", 4),
            ("bad_name", 1),
            ("empty", 1),
            ("no_attachment", 1),
            ("oversize", 1)
        ]
    );
    let sim = s.streams["sim"];
    assert_eq!((sim.forwarded, sim.gaps, sim.keyframe_requests), (10, 0, 0));
    assert_eq!(s.streams.len(), 1, "{s:#?}");
    rig.op.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_seq_gap_asks_for_a_keyframe_rate_limited() {
    let rig = Rig::start(|_| {}).await;
    let p = rig.camera("sim").await;
    for seq in 0..10 {
        put(&p, seq, seq == 0, 500).await;
    }
    rig.wait_for("the first GOP", |s| {
        s.streams.get("sim").is_some_and(|c| c.frames == 10)
    })
    .await;
    assert_eq!(rig.keyframe_queries.load(Ordering::SeqCst), 0);
    // seq 10 is lost; 60 P-frames follow at about 30 fps, then the IDR.
    let t0 = Instant::now();
    for seq in 11..71 {
        put(&p, seq, false, 500).await;
        tokio::time::sleep(Duration::from_millis(33)).await;
    }
    put(&p, 71, true, 500).await;
    for seq in 72..80 {
        put(&p, seq, false, 500).await;
    }
    let s = rig
        .wait_for("the stream after the gap", |s| {
            s.streams.get("sim").is_some_and(|c| c.frames == 79)
                && s.keyframe_queries
                    == s.keyframe_accepted + s.keyframe_unanswered + s.keyframe_refused
        })
        .await;
    let elapsed_s = t0.elapsed().as_secs_f64();
    let sim = s.streams["sim"];
    assert_eq!((sim.gaps, sim.lost), (1, 1));
    assert_eq!(
        sim.waited, 60,
        "the P-frames after the gap wait for the IDR"
    );
    assert_eq!(sim.forwarded, 10 + 9);
    let asked = rig.keyframe_queries.load(Ordering::SeqCst);
    // At least the one for the gap; while no IDR came, again at most twice a second.
    let bound = 1 + (2.0 * elapsed_s).floor() as u64;
    assert!(
        asked >= 1 && asked <= bound,
        "{asked} queries in {elapsed_s:.2} s"
    );
    assert_eq!(s.keyframe_queries, asked);
    assert_eq!(s.keyframe_accepted, asked);
    eprintln!("gap: {asked} keyframe queries over {elapsed_s:.2} s of P-frames");

    // A flood of gaps (every other frame lost), as fast as the publisher goes: still at most
    // twice a second, however many gaps.
    let before = asked;
    let t0 = Instant::now();
    for k in 0..300u64 {
        put(&p, 100 + 2 * k, false, 500).await;
    }
    let s = rig
        .wait_for("the flood", |s| {
            s.streams.get("sim").is_some_and(|c| c.frames == 79 + 300)
        })
        .await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let elapsed_s = t0.elapsed().as_secs_f64();
    let during = rig.keyframe_queries.load(Ordering::SeqCst) - before;
    assert_eq!(s.streams["sim"].gaps, 1 + 300);
    assert!(
        during <= 1 + (2.0 * elapsed_s).floor() as u64,
        "{during} queries for 300 gaps in {elapsed_s:.2} s"
    );
    eprintln!("flood: {during} keyframe queries for 300 gaps over {elapsed_s:.2} s");
    rig.op.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_viewer_that_never_reads_holds_back_nobody_and_stays_bounded() {
    let frames_cap = 30;
    let rig = Rig::start(|r| r.camera.viewer_queue_frames = frames_cap).await;
    let p = rig.camera("sim").await;
    let (mut fast, _) = tokio_tungstenite::connect_async(rig.ws_url("/camera/sim"))
        .await
        .unwrap();
    let (slow, _) = tokio_tungstenite::connect_async(rig.ws_url("/camera/sim"))
        .await
        .unwrap();
    let hello = next_text(&mut fast).await;
    assert_eq!(hello["type"], "hello");
    rig.wait_for("two viewers", |s| s.viewers.len() == 2).await;
    // New viewers asked for a keyframe (the first frame, a P-frame, finds the wish pending).
    put(&p, 0, false, 100).await;
    rig.wait_for("a keyframe query for the new viewers", |s| {
        s.keyframe_queries >= 1
    })
    .await;
    let reader = tokio::spawn(async move {
        let mut seqs: Vec<(u64, bool)> = Vec::new();
        while let Ok(Some(Ok(m))) = tokio::time::timeout(WAIT, fast.next()).await {
            if let Message::Binary(b) = m {
                let (h, payload) = parse_frame_message(&b).unwrap();
                assert_eq!(payload, au(h.seq, payload.len()).as_slice());
                seqs.push((h.seq, h.keyframe));
                if h.seq == 400 {
                    break;
                }
            }
        }
        (seqs, fast)
    });
    // 400 frames of 40 kB, an IDR every 30, about 300 fps: the slow viewer's socket buffers fill
    // and its queue overflows.
    for seq in 1..=400u64 {
        put(&p, seq, seq % 30 == 0, 40_000).await;
        if seq % 10 == 0 {
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
    }
    let (seqs, fast) = reader.await.unwrap();
    let s = rig
        .wait_for("every frame judged", |s| {
            s.streams.get("sim").is_some_and(|c| c.frames == 401)
        })
        .await;
    // The ingest never waited for a viewer: every frame from the first IDR was forwarded.
    assert_eq!(s.streams["sim"].forwarded, 400 - 29);
    // The fast viewer got the last frame, started on an IDR and never saw a hole before an IDR.
    assert_eq!(
        seqs.last(),
        Some(&(400, false)),
        "fast viewer got {} frames",
        seqs.len()
    );
    assert!(seqs[0].1, "first frame {:?} is not an IDR", seqs[0]);
    for w in seqs.windows(2) {
        assert!(
            w[1].1 || w[1].0 == w[0].0 + 1,
            "{:?} after {:?}",
            w[1],
            w[0]
        );
    }
    let mut viewers = s.viewers.clone();
    viewers.sort_by_key(|v| v.stats.dropped);
    let (quick, stuck) = (&viewers[0], &viewers[1]);
    let bytes_cap = 4 * (1 << 20);
    assert!(stuck.stats.dropped > 0, "{stuck:?}");
    assert!(
        stuck.queued_frames <= frames_cap && stuck.queued_bytes <= bytes_cap,
        "{stuck:?}"
    );
    assert!(quick.stats.dropped < stuck.stats.dropped, "{viewers:?}");
    assert_eq!(quick.stats.sent as usize, seqs.len(), "{quick:?}");
    eprintln!(
        "fast viewer: {} frames, {} dropped; stuck viewer: {} sent to its socket, {} dropped, {} queued ({} bytes)",
        seqs.len(),
        quick.stats.dropped,
        stuck.stats.sent,
        stuck.stats.dropped,
        stuck.queued_frames,
        stuck.queued_bytes
    );
    drop(slow);
    rig.wait_for("the stuck viewer gone", |s| s.viewers.len() == 1)
        .await;
    drop(fast);
    rig.wait_for("the viewers gone", |s| s.viewers.is_empty())
        .await;
    rig.op.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn clock_sync_and_draw_reports_over_the_viewer_socket() {
    let rig = Rig::start(|_| {}).await;
    let drawn_sub = rig
        .site
        .declare_subscriber(format!(
            "teleop/{}/operator/viewer/camera_drawn",
            rig.keys.cell()
        ))
        .await
        .unwrap();
    let p = rig.camera("sim").await;
    put(&p, 0, true, 100).await;
    rig.wait_for("a frame", |s| s.streams.contains_key("sim"))
        .await;

    // The page server's camera routes.
    let addr = rig.op.web_addr().unwrap();
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /cameras HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).await.unwrap();
    let text = String::from_utf8(buf).unwrap();
    let body: Value = serde_json::from_str(text.split_once("\r\n\r\n").unwrap().1).unwrap();
    assert_eq!(body["cameras"][0]["name"], "sim", "{body}");
    assert_eq!(body["cameras"][0]["width"], 640, "{body}");
    for (path, origin, status) in [
        ("/camera/sim", "http://evil.example", "403"),
        ("/camera/Sim", "", "404"),
    ] {
        let mut s = TcpStream::connect(addr).await.unwrap();
        let origin = if origin.is_empty() {
            String::new()
        } else {
            format!("Origin: {origin}\r\n")
        };
        s.write_all(format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\n{origin}Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n").as_bytes()).await.unwrap();
        let mut buf = Vec::new();
        s.read_to_end(&mut buf).await.unwrap();
        let reply = String::from_utf8_lossy(&buf);
        assert!(
            reply.starts_with(&format!("HTTP/1.1 {status}")),
            "{path}: {reply}"
        );
    }

    let (mut ws, _) = tokio_tungstenite::connect_async(rig.ws_url("/camera/sim"))
        .await
        .unwrap();
    let hello = next_text(&mut ws).await;
    assert_eq!(
        hello,
        json!({"type": "hello", "camera": "sim", "cameras": ["sim"]})
    );
    // This page's clock runs 5 s behind the operator's.
    let skew_ms = 5000.0;
    let page_now = || unix_now_ns() as f64 / 1e6 - skew_ms;
    let mut est = None;
    for _ in 0..4 {
        let t0 = page_now();
        ws.send(Message::text(
            json!({"type": "clock", "t0_ms": t0}).to_string(),
        ))
        .await
        .unwrap();
        let r = next_text(&mut ws).await;
        assert_eq!(r["type"], "clock", "{r}");
        assert_eq!(r["t0_ms"].as_f64(), Some(t0));
        let done = json!({"type": "clock_done", "id": r["id"], "t3_ms": page_now()});
        ws.send(Message::text(done.to_string())).await.unwrap();
        let o = next_text(&mut ws).await;
        assert_eq!(o["type"], "offset", "{o}");
        est = Some((
            o["offset_ms"].as_f64().unwrap(),
            o["rtt_ms"].as_f64().unwrap(),
        ));
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    let (offset_ms, rtt_ms) = est.unwrap();
    assert!(
        (offset_ms - skew_ms).abs() <= rtt_ms / 2.0 + 0.01,
        "{offset_ms} ± {rtt_ms}"
    );
    eprintln!("page clock offset {offset_ms:.3} ms (true {skew_ms}), rtt {rtt_ms:.3} ms");

    // A new viewer starts on an IDR: send one, then a P-frame.
    put(&p, 1, true, 100).await;
    put(&p, 2, false, 100).await;
    let mut got = Vec::new();
    while got.len() < 2 {
        let m = tokio::time::timeout(WAIT, ws.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        if let Message::Binary(b) = m {
            got.push(parse_frame_message(&b).unwrap().0);
        }
    }
    assert_eq!((got[0].seq, got[0].keyframe, got[1].seq), (1, true, 2));
    let drawn_at_page = page_now();
    for msg in [
        json!({"type": "drawn", "seq": 2, "t_drawn_page_ms": drawn_at_page}),
        // Twice, never sent, not a number, not JSON: refused.
        json!({"type": "drawn", "seq": 2, "t_drawn_page_ms": drawn_at_page}),
        json!({"type": "drawn", "seq": 77, "t_drawn_page_ms": drawn_at_page}),
        json!({"type": "drawn", "seq": 1, "t_drawn_page_ms": "soon"}),
    ] {
        ws.send(Message::text(msg.to_string())).await.unwrap();
    }
    ws.send(Message::text("{")).await.unwrap();
    let sample = tokio::time::timeout(WAIT, drawn_sub.recv_async())
        .await
        .unwrap()
        .unwrap();
    let d: CameraDrawn = serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
    assert_eq!((d.name.as_str(), d.seq), ("sim", 2));
    assert_eq!(d.t_received_ns, Some(got[1].t_received_ns));
    let err_ms = (d.t_drawn_ns as f64 / 1e6 - (drawn_at_page + skew_ms)).abs();
    assert!(
        err_ms <= rtt_ms / 2.0 + 0.01,
        "draw time off by {err_ms} ms"
    );
    let s = rig
        .wait_for("the refusals", |s| {
            s.viewers.first().is_some_and(|v| v.refused == 4)
        })
        .await;
    assert_eq!((s.viewers[0].drawn, s.drawn_published), (1, 1));
    assert!(drawn_sub.try_recv().unwrap().is_none(), "one report only");
    rig.op.shutdown().await.unwrap();
}
