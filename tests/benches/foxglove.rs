//! The site's cost of live Foxglove viewers: the real `teleop-robot-site run --sim
//! --foxglove ADDR` process, idle at the default feedback rate (100 Hz), measured for SECONDS
//! with no viewer (the baseline, same run), then for SECONDS with four: three reading every
//! channel and one stalled (connected, subscribed to everything, never reading). Prints the
//! process's CPU (utime + stime from /proc, % of one core) and peak RSS for both phases and their
//! ratio, the readers' received `/site/joint_states` rate against the feedback rate (on the
//! site's stamps), and what the site's log says at SIGTERM (frames queued and dropped).
//!
//! Uses the binary of the profile it is built with and never builds one:
//! `cargo test -p teleop-tests --bench foxglove [-- SECONDS]` (default 30).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench: a panic is a failure report

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use teleop_tests::{free_port, spawn_site_process, vm_rss_kib, workspace_binary};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// utime + stime of `pid`, clock ticks (fields 14 and 15 of /proc/PID/stat).
fn cpu_ticks(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The command name (field 2) is in parentheses and may hold spaces: split after it.
    let rest = &s[s.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap()
}

fn ticks_per_s() -> f64 {
    let out = std::process::Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout)
        .trim()
        .parse()
        .unwrap_or(100.0)
}

/// CPU % of one core and peak RSS (KiB) of `pid` over `secs`, RSS sampled every 250 ms.
async fn measure(pid: u32, secs: f64) -> (f64, u64) {
    let (t0, c0) = (Instant::now(), cpu_ticks(pid));
    let mut peak = vm_rss_kib(pid).unwrap();
    while t0.elapsed().as_secs_f64() < secs {
        tokio::time::sleep(Duration::from_millis(250)).await;
        peak = peak.max(vm_rss_kib(pid).unwrap());
    }
    let cpu = (cpu_ticks(pid) - c0) as f64 / ticks_per_s() / t0.elapsed().as_secs_f64();
    (100.0 * cpu, peak)
}

type Ws = tokio_tungstenite::WebSocketStream<tokio::net::TcpStream>;

/// Connects and subscribes to every advertised channel.
async fn viewer(addr: SocketAddr, rcvbuf: Option<u32>) -> Ws {
    let sock = tokio::net::TcpSocket::new_v4().unwrap();
    if let Some(b) = rcvbuf {
        sock.set_recv_buffer_size(b).unwrap();
    }
    let stream = sock.connect(addr).await.unwrap();
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    req.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.websocket.v1".parse().unwrap(),
    );
    let (mut ws, _) = tokio_tungstenite::client_async(req, stream).await.unwrap();
    loop {
        if let Some(Ok(Message::Text(t))) = ws.next().await {
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["op"] == "advertise" {
                let subs: Vec<Value> = v["channels"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .enumerate()
                    .map(|(i, c)| serde_json::json!({"id": i, "channelId": c["id"]}))
                    .collect();
                let m = serde_json::json!({"op": "subscribe", "subscriptions": subs});
                ws.send(Message::text(m.to_string())).await.unwrap();
                return ws;
            }
        }
    }
}

/// What a reading viewer saw of `/site/joint_states` (subscription id of its channel).
#[derive(Default)]
struct Seen {
    n: AtomicU64,
    first_ns: AtomicU64,
    last_ns: AtomicU64,
    frames: AtomicU64,
}

async fn read_all(mut ws: Ws, js_sub: u32, seen: Arc<Seen>) {
    while let Some(Ok(m)) = ws.next().await {
        if let Message::Binary(b) = m {
            seen.frames.fetch_add(1, Ordering::Relaxed);
            if b.len() >= 13 && u32::from_le_bytes([b[1], b[2], b[3], b[4]]) == js_sub {
                let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
                if seen.n.fetch_add(1, Ordering::Relaxed) == 0 {
                    seen.first_ns.store(t, Ordering::Relaxed);
                }
                seen.last_ns.store(t, Ordering::Relaxed);
            }
        }
    }
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let secs: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(30.0);
    let bin = workspace_binary("teleop-robot-site").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("site.log");
    let fox = SocketAddr::from(([127, 0, 0, 1], free_port()));
    let fox_s = fox.to_string();
    let (mut site, _endpoint) = spawn_site_process(
        &bin,
        &[
            std::ffi::OsStr::new("--foxglove"),
            std::ffi::OsStr::new(&fox_s),
        ],
        &log,
    )
    .unwrap();
    let pid = site.0.id();
    tokio::time::sleep(Duration::from_secs(3)).await;

    let (cpu0, rss0) = measure(pid, secs).await;

    // The channel table's order: /site/joint_states is the 4th channel the site serves
    // (teleop_viz::channels::SITE_LIVE), so subscription id 3.
    let js_sub = teleop_viz::channels::SITE_LIVE
        .iter()
        .position(|t| *t == teleop_viz::Topic::JointStates)
        .unwrap() as u32;
    let stalled = viewer(fox, Some(4096)).await;
    let mut readers = Vec::new();
    let mut seen = Vec::new();
    for _ in 0..3 {
        let s = Arc::new(Seen::default());
        readers.push(tokio::spawn(read_all(
            viewer(fox, None).await,
            js_sub,
            s.clone(),
        )));
        seen.push(s);
    }
    let (cpu4, rss4) = measure(pid, secs).await;
    drop(stalled);
    for r in &readers {
        r.abort();
    }

    let _ = std::process::Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let deadline = Instant::now() + Duration::from_secs(10);
    while site.0.try_wait().unwrap().is_none() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let line = text
        .lines()
        .find(|l| l.contains("Foxglove view:") && l.contains("dropped"))
        .unwrap_or("(no Foxglove line in the site log)");

    println!("foxglove viewers, site process, {secs:.0} s per phase, feedback 100 Hz, idle arm");
    println!(
        "  0 viewers: CPU {cpu0:6.2} % of a core, peak RSS {:7.1} MiB",
        rss0 as f64 / 1024.0
    );
    println!(
        "  4 viewers: CPU {cpu4:6.2} % of a core, peak RSS {:7.1} MiB (3 reading, 1 stalled)",
        rss4 as f64 / 1024.0
    );
    println!(
        "  ratio 4/0: CPU {:.2}×, RSS {:.2}× (+{:.1} MiB)",
        cpu4 / cpu0.max(1e-9),
        rss4 as f64 / rss0.max(1) as f64,
        (rss4 as f64 - rss0 as f64) / 1024.0
    );
    for (i, s) in seen.iter().enumerate() {
        let n = s.n.load(Ordering::Relaxed) as f64;
        let span_s = s
            .last_ns
            .load(Ordering::Relaxed)
            .saturating_sub(s.first_ns.load(Ordering::Relaxed)) as f64
            * 1e-9;
        println!(
            "  reader {i}: {:.0} joint_states over {span_s:.1} s of site time = {:.3} of the feedback rate ({} frames in all)",
            n,
            n / (span_s * 100.0 + 1.0),
            s.frames.load(Ordering::Relaxed)
        );
    }
    println!("  site: {}", line.trim());
}
