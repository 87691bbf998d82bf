//! Hand → first MOVE: a WebSocket client (the headset's rosbridge client)
//! steps the target pose by 20 mm with the arm at rest; measured is the time from the client's
//! send until an independent controller receives the first MOVE that differs from the resting
//! command by ≥ 1 µrad on some joint. Baseline in the same run: bare Zenoh one-way between the
//! operator's and the site's sessions (the same two peers, the command's QoS).
//!
//! `cargo bench -p teleop-tests --bench latency [-- STEPS]` (default 40). Harness-free,
//! `std::time::Instant` on one process clock. In one process on a 2-worker tokio runtime: the
//! real site (`site::start`, `controller.kind = "melfa"`) listening on `tcp/127.0.0.1:<port>`,
//! multicast off, driving a controller on loopback UDP that is not ours: a thread keeping its
//! own 3.5 ms cycle that answers the newest datagram of each cycle with FB_JOINT = the joints
//! last commanded (an arm that follows exactly: "at rest" is the command at rest) and stamps
//! every MOVE on receipt; the real operator agent (`run::start`, rosbridge on loopback) in a
//! second peer session; the WebSocket client on the runtime.
//!
//! Per step: the client streams the resting pose at 90 Hz (header stamped) until the commands
//! reaching the controller have not changed for 0.5 s; then, at a random phase of its 90 Hz
//! grid, it sends the pose 20 mm away (alternating +x / −x) and keeps streaming that. The
//! figure is from the send of the stepped sample to the first MOVE received after it that
//! differs from the last MOVE before it by ≥ 1 µrad. Also printed: the control thread's step
//! margin (time from its step's end to the send that takes its set-point) and
//! the site's latency ledger at the end (status `ledger_ms`).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench: a panic is a failure report

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::SinkExt;
use serde_json::json;
use teleop_operator::config::{Config, RawConfig};
use teleop_protocol::messages::SiteState;
use teleop_protocol::time::unix_now_ns;
use teleop_robot_site::config::{ControllerChoice, SiteConfig};
use teleop_robot_site::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet, Payload};
use teleop_robot_site::melfa::sim::{SimConfig, SimCore};
use teleop_robot_site::site::control::{MARGIN_BUCKET_NS, MARGIN_BUCKETS};
use teleop_tests::{free_port, session_to};
use tokio_tungstenite::tungstenite::Message;
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

const STEP_M: f64 = 0.02;
const VR_PERIOD: Duration = Duration::from_micros(11_111);
const CYCLE: Duration = Duration::from_micros(3_500);
const MOVE_MIN_RAD: f64 = 1e-6;

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Every MOVE received: when, and its joints (rad).
type MoveLog = Arc<Mutex<Vec<(Instant, [f64; 6])>>>;

/// A controller on loopback UDP with its own cycle; logs every MOVE with its receive time.
struct Controller {
    addr: SocketAddr,
    moves: MoveLog,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Controller {
    fn start(home: [f64; 6]) -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = sock.local_addr().unwrap();
        let moves: MoveLog = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (m, st) = (moves.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("bench-controller".into())
            .spawn(move || {
                let mut q = home;
                let mut next = Instant::now() + CYCLE;
                let mut buf = [0u8; 512];
                let mut tx = [0u8; PACKET_LEN];
                let mut newest: Option<(Packet, SocketAddr)> = None;
                while !st.load(Ordering::Relaxed) {
                    let now = Instant::now();
                    if now < next {
                        let wait = (next - now).max(Duration::from_micros(50));
                        let _ = sock.set_read_timeout(Some(wait));
                        if let Ok((n, from)) = sock.recv_from(&mut buf) {
                            let at = Instant::now();
                            if let Ok(p) = packet::decode(&buf[..n]) {
                                if p.command == Command::Move {
                                    m.lock().unwrap().push((at, p.dat.joint6_rad()));
                                }
                                newest = Some((p, from));
                            }
                        }
                        continue;
                    }
                    next += CYCLE;
                    if let Some((p, from)) = newest.take() {
                        if p.command == Command::Move {
                            q = p.dat.joint6_rad();
                        }
                        if p.command != Command::End {
                            let j: [f32; 8] =
                                std::array::from_fn(|i| if i < 6 { q[i] as f32 } else { 0.0 });
                            let r = Packet {
                                command: p.command,
                                recv_type: DataType::FbJoint,
                                dat: Payload::from_joint(&j),
                                c_count: p.c_count,
                                ..Packet::null()
                            };
                            packet::encode(&r, &mut tx);
                            let _ = sock.send_to(&tx, from);
                        }
                    }
                }
            })
            .unwrap();
        Self {
            addr,
            moves,
            stop,
            thread: Some(thread),
        }
    }

    fn moves(&self) -> Vec<(Instant, [f64; 6])> {
        self.moves.lock().unwrap().clone()
    }
}

impl Drop for Controller {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

async fn publish(ws: &mut Ws, topic: &str, msg: serde_json::Value) {
    ws.send(Message::text(
        json!({"op": "publish", "topic": topic, "msg": msg}).to_string(),
    ))
    .await
    .unwrap();
}

async fn pose(ws: &mut Ws, x: f64) -> Instant {
    let t = unix_now_ns();
    let stamp = json!({"sec": t / 1_000_000_000, "nanosec": t % 1_000_000_000});
    let msg = json!({"header": {"stamp": stamp, "frame_id": "base"},
                     "pose": {"position": {"x": x, "y": 0.0, "z": 0.5},
                              "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}});
    let frame = json!({"op": "publish", "topic": "/teleop/target_pose", "msg": msg}).to_string();
    let at = Instant::now();
    ws.send(Message::text(frame)).await.unwrap();
    at
}

fn differs(a: &[f64; 6], b: &[f64; 6]) -> bool {
    (0..6).any(|i| (a[i] - b[i]).abs() >= MOVE_MIN_RAD)
}

/// p50 / p99 / max of `v`, ms.
fn pct(v: &[f64]) -> (usize, f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let at = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
    (s.len(), at(0.5), at(0.99), s[s.len() - 1])
}

fn row(name: &str, v: &[f64]) {
    let (n, p50, p99, max) = pct(v);
    println!("| {name} | {n} | {p50:.3} | {p99:.3} | {max:.3} |");
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

fn main() -> anyhow::Result<()> {
    let steps = std::env::args()
        .skip(1)
        .find_map(|a| a.parse::<usize>().ok())
        .unwrap_or(40);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    println!(
        "latency: {steps} steps of {} mm; cycle {} ms; load {} at start; profile {}",
        STEP_M * 1e3,
        CYCLE.as_secs_f64() * 1e3,
        load(),
        if cfg!(debug_assertions) {
            "dev (debug assertions on)"
        } else {
            "release"
        }
    );
    rt.block_on(bench(steps))?;
    println!("load {} at end", load());
    Ok(())
}

async fn bench(steps: usize) -> anyhow::Result<()> {
    let home = SimCore::new(SimConfig::default())?.joints();
    let ctl = Controller::start(home);
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut cfg = SiteConfig::defaults()?;
    cfg.controller.kind = ControllerChoice::Melfa;
    cfg.controller.robot = Some(ctl.addr);
    cfg.controller.realtime = teleop_robot_site::melfa::realtime::RtPolicy::Auto;
    cfg.zenoh.listen = vec![ep.clone()];
    cfg.zenoh.connect = vec![];
    cfg.zenoh.multicast = false;
    let site = teleop_robot_site::site::start(&cfg, Default::default()).await?;

    // Baseline: bare Zenoh one-way, operator-side peer → the site's session, command QoS.
    let op_session = session_to(&ep).await?;
    let (tx, rx) = std::sync::mpsc::channel::<Instant>();
    let sub = site
        .session()
        .declare_subscriber("bench/latency/oneway")
        .callback(move |_| {
            let _ = tx.send(Instant::now());
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let bare_pub = op_session
        .declare_publisher("bench/latency/oneway")
        .priority(Priority::InteractiveHigh)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut bare = Vec::new();
    for k in 0..550 {
        let t0 = Instant::now();
        bare_pub
            .put(vec![0u8; 160])
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Ok(t1) = rx.recv_timeout(Duration::from_millis(200))
            && k >= 50
        {
            bare.push((t1 - t0).as_secs_f64() * 1e3);
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    drop(sub);

    let mut raw = RawConfig::default();
    raw.operator.id = "alice".into();
    raw.zenoh.connect = vec![ep.clone()];
    raw.zenoh.multicast = false;
    raw.rosbridge.bind = "127.0.0.1:0".into();
    let op_cfg = Config::from_raw(raw)?;
    let op = teleop_operator::run::start(op_session.clone(), &op_cfg, None).await?;
    let addr = op.rosbridge_addr().expect("rosbridge");
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}")).await?;
    let t0 = Instant::now();
    while !(op.lease_held() && site.status().clock_synced) {
        anyhow::ensure!(t0.elapsed() < Duration::from_secs(10), "no lease / sync");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    publish(&mut ws, "/teleop/engage", json!({"data": true})).await;
    let mut x = 0.4;
    let mut tick = tokio::time::interval(VR_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut hand_to_move = Vec::new();
    let mut skipped = 0;
    for k in 0..steps {
        // At rest: the commands have not changed for 0.5 s.
        let rest_since = Instant::now();
        loop {
            tick.tick().await;
            pose(&mut ws, x).await;
            let m = ctl.moves();
            let Some(last) = m.last() else { continue };
            let still_since = m
                .iter()
                .rev()
                .find(|(_, q)| differs(q, &last.1))
                .map_or(rest_since, |(t, _)| *t);
            if last.0.duration_since(still_since) >= Duration::from_millis(500)
                && site.status().state == SiteState::Engaged
            {
                break;
            }
            if rest_since.elapsed() > Duration::from_secs(10) {
                let m = ctl.moves();
                let n = m.len();
                let tail: Vec<f64> = m[n.saturating_sub(5)..]
                    .windows(2)
                    .map(|w| {
                        (0..6)
                            .map(|i| (w[1].1[i] - w[0].1[i]).abs())
                            .fold(0.0, f64::max)
                    })
                    .collect();
                anyhow::bail!(
                    "never at rest: state {:?}, {n} MOVEs, last steps {tail:?} rad",
                    site.status().state
                );
            }
        }
        // A random phase of the 90 Hz grid (a headset's samples are not synchronised to us).
        let phase_us = (k as u64 * 7_919) % 11_111;
        tick.tick().await;
        tokio::time::sleep(Duration::from_micros(phase_us)).await;
        let rest = ctl.moves().last().map(|m| m.1).unwrap_or(home);
        x += if k % 2 == 0 { STEP_M } else { -STEP_M };
        let sent = pose(&mut ws, x).await;
        let first = loop {
            let m = ctl.moves();
            if let Some((t, _)) = m.iter().find(|(t, q)| *t > sent && differs(q, &rest)) {
                break Some(*t);
            }
            if sent.elapsed() > Duration::from_millis(300) {
                break None;
            }
            // The operator's keep-alive covers the wait (≤ 300 ms).
            tokio::time::sleep(Duration::from_micros(200)).await;
        };
        match first {
            Some(t) => hand_to_move.push((t - sent).as_secs_f64() * 1e3),
            None => skipped += 1,
        }
    }
    let status = site.status();
    let (late, hist) = site.step_margins();
    publish(&mut ws, "/teleop/engage", json!({"data": false})).await;
    tokio::time::sleep(Duration::from_millis(100)).await;
    drop(ws);
    op.shutdown().await?;
    let report = site.shutdown_report().await?;
    op_session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;

    println!("\n| figure (ms) | n | p50 | p99 | max |");
    println!("|---|---|---|---|---|");
    row("bare Zenoh one-way (baseline)", &bare);
    row("hand → first MOVE", &hand_to_move);
    let (_, b50, b99, _) = pct(&bare);
    let (_, h50, h99, _) = pct(&hand_to_move);
    let c = CYCLE.as_secs_f64() * 1e3;
    println!(
        "\nhand → first MOVE − bare: p50 {:.3} ms ({:.2} cycles), p99 {:.3} ms ({:.2} cycles); \
         targets p50 ≤ bare + 1.5 cycles + 1 ms = {:.3}, p99 ≤ bare + 3 cycles + 2 ms = {:.3}; \
         {skipped} steps without a MOVE within 300 ms",
        h50 - b50,
        (h50 - b50) / c,
        h99 - b99,
        (h99 - b99) / c,
        b50 + 1.5 * c + 1.0,
        b99 + 3.0 * c + 2.0,
    );
    let total: u64 = hist.iter().sum::<u64>() + late;
    let mut acc = 0u64;
    let mut p = |q: f64| -> f64 {
        acc = 0;
        for (i, n) in hist.iter().enumerate() {
            acc += n;
            if acc as f64 >= q * total as f64 {
                return (i as u64 * MARGIN_BUCKET_NS) as f64 * 1e-6;
            }
        }
        (MARGIN_BUCKETS as u64 * MARGIN_BUCKET_NS) as f64 * 1e-6
    };
    println!(
        "control step margin (step end → the send that takes it, {total} steps): late {late} \
         ({:.3} %), 1st percentile ≥ {:.1} ms, median ≥ {:.1} ms",
        100.0 * late as f64 / total.max(1) as f64,
        p(0.01),
        p(0.5),
    );
    if let Some(l) = status.ledger_ms {
        println!(
            "\nsite ledger (status, last 5 s, {} commands): whole p50 {:.2} ms, p99 {:.2} ms",
            l.n, l.whole_p50, l.whole_p99
        );
        for s in l.stages {
            println!(
                "  {:<15} p50 {:>7.3} ms  p99 {:>7.3} ms",
                s.stage, s.p50, s.p99
            );
        }
    }
    if let Some(link) = report.link {
        println!(
            "driver: {:?}; controller cycle measured {:?} ms",
            link.counters, link.cycle_ms_measured
        );
    }
    Ok(())
}
