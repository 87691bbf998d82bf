//! Fan-out: the site's `JointState` at 286 Hz through the operator agent to 8 WebSocket
//! clients, against a minimal Zenoh → WebSocket forwarder in the same run.
//!
//! `cargo bench -p teleop-operator --bench fanout [-- SECONDS [JOINTS]]` (default 60 s and the
//! six joints of docs/CONTRACT.md §5; 12 joints make the frame ~750 B, above ROS#'s 457 B Nagle
//! cliff, docs/reference/anchors.md §3). Harness-free, `std::time::Instant`. One process: the bench
//! thread publishes, the operator agent runs on its own 2-worker tokio runtime (like the binary on
//! this machine), the WebSocket clients on a second 2-worker runtime. Zenoh sessions are peers over `tcp/127.0.0.1:<free port>`,
//! multicast scouting off.
//!
//! - **Publisher**: a bare Zenoh session puts a realistic `JointState` (docs/CONTRACT.md §5: six
//!   joints, full-precision positions and velocities) on `teleop/cell1/site/joint_states` every 3.5
//!   ms (absolute deadlines; a tick more than one period late is skipped, never bunched), with the
//!   site's QoS (InteractiveLow, express, Drop). `t_ns` is the send time on a bench clock (one
//!   `Instant` origin + the Unix time at that origin), taken just before encoding and `put`.
//! - **Clients** subscribe exactly as ROS# does (`throttle_rate` 0, `queue_length` 1, JSON in a
//!   binary frame). On each text frame the client takes the bench clock first, then reads the
//!   stamp out of the text (header `stamp.sec/nanosec` from the agent, `t_ns` from the baseline).
//!   Latency = receive − send. The publisher's log of stamps maps every stamp back to its
//!   sequence number, so lost, duplicated and reordered messages are counted exactly.
//! - **Baseline** (first, `min(SECONDS, 20)` s): a second bare session subscribes; its callback
//!   records the arrival (the *bare Zenoh* row) and hands the payload bytes unchanged to one
//!   unbounded channel per client, each drained by a writer task into its WebSocket
//!   (`TCP_NODELAY`). Same 8 client tasks. No conversion, no queue limit, no rate gate.
//! - **Agent, 8 clients** (`SECONDS`): the real agent built from `Config` as `run::start` builds
//!   it (the rosbridge `BridgeServer` plus `Link` with its forwarders, lease loop and clock
//!   queryable; `run::start` adds only the 90 Hz input loop, which is idle without a VR client,
//!   and does not expose the server's drop counter, which this bench reports).
//!   `feedback.joint_states_hz` is set to 1000, the largest value the config accepts; the
//!   forwarder's rate gate then passes any sample that arrives ≥ 0.9 ms after the previous one,
//!   so a 286 Hz stream is not throttled (samples bunched closer than 0.9 ms would be dropped
//!   and show up as "lost", not as "outbox drops").
//! - **Agent, 7 + 1 slow** (`min(SECONDS, 20)` s): one client sleeps 20 ms after each read
//!   (≤ 50 Hz); the other 7 must be unaffected.
//!
//! Every phase starts with 1 s of warm-up messages, excluded from all figures. Per-window
//! figures use 10 s windows of send time. Outbox drops are the server's newest-wins drops
//! (`BridgeStats::dropped`); "lost" is every measured message a client never received.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use teleop_operator::config::{Config, RawConfig};
use teleop_operator::link::{self, Link};
use teleop_operator::rosbridge::BridgeServer;
use teleop_protocol::messages::JointState;
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{CellId, Keys, encode};
use tokio::sync::{mpsc, watch};
use tokio_tungstenite::tungstenite::Message;
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};

type Res<T> = Result<T, Box<dyn std::error::Error + Send + Sync>>;

const PERIOD: Duration = Duration::from_micros(3500);
const WARM: Duration = Duration::from_secs(1);
const WINDOW_NS: u64 = 10_000_000_000;
const CLIENTS: usize = 8;
const SLOW_READ: Duration = Duration::from_millis(20);
/// What ROS# sends to subscribe (docs/reference/stack.md §4.3), as a binary frame like
/// `WebSocketNetProtocol`.
const SUBSCRIBE: &str = r#"{"op":"subscribe","id":"/joint_states:1","topic":"/joint_states","type":"sensor_msgs/msg/JointState","throttle_rate":0,"queue_length":1,"fragment_size":2147483647,"compression":"none"}"#;

fn free_port() -> Res<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

fn zcfg(listen: &[String], connect: &[String]) -> Res<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let e = |e: zenoh::Error| e.to_string();
    c.insert_json5("mode", r#""peer""#).map_err(e)?;
    c.insert_json5("scouting/multicast/enabled", "false")
        .map_err(e)?;
    c.insert_json5("listen/endpoints", &serde_json::json!(listen).to_string())
        .map_err(e)?;
    c.insert_json5("connect/endpoints", &serde_json::json!(connect).to_string())
        .map_err(e)?;
    Ok(c)
}

/// One time base for sender and receivers: an `Instant` origin plus the Unix time there.
#[derive(Clone, Copy)]
struct Clock {
    origin: Instant,
    unix0_ns: u64,
}

impl Clock {
    fn new() -> Self {
        Self {
            origin: Instant::now(),
            unix0_ns: unix_now_ns(),
        }
    }
    fn now_ns(&self) -> u64 {
        self.unix0_ns + self.origin.elapsed().as_nanos() as u64
    }
}

/// The first run of digits after `key` in `text`.
fn num_after(text: &str, key: &str) -> Option<u64> {
    let i = text.find(key)? + key.len();
    text[i..]
        .split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

/// The send stamp of a forwarded message: ROS 2 header from the agent, `t_ns` from the baseline.
fn stamp_of(text: &str) -> Option<u64> {
    match num_after(text, r#""nanosec":"#) {
        Some(ns) => Some(num_after(text, r#""sec":"#)? * 1_000_000_000 + ns),
        None => num_after(text, r#""t_ns":"#),
    }
}

/// What the publisher sent in one phase: stamps indexed by sequence number.
struct Sent {
    stamps: Vec<u64>,
    /// First measured sequence number (after the warm-up).
    warm: usize,
    skipped: u64,
    payload_bytes: usize,
    wall_s: f64,
}

impl Sent {
    fn measured(&self) -> usize {
        self.stamps.len() - self.warm
    }
    fn rate_hz(&self) -> f64 {
        self.measured() as f64 / (self.wall_s - WARM.as_secs_f64())
    }
    fn t0(&self) -> u64 {
        self.stamps.get(self.warm).copied().unwrap_or(0)
    }
    fn windows(&self) -> usize {
        let span = self.stamps.last().copied().unwrap_or(0) - self.t0();
        (span / WINDOW_NS) as usize + 1
    }
}

fn publish(
    publisher: &zenoh::pubsub::Publisher<'_>,
    clock: Clock,
    run: Duration,
    joints: u32,
) -> Res<Sent> {
    let names: Vec<String> = (1..=joints).map(|i| format!("j{i}")).collect();
    let total = WARM + run;
    let mut stamps = Vec::with_capacity((total.as_secs_f64() / PERIOD.as_secs_f64()) as usize + 8);
    let mut warm = None;
    let (mut k, mut skipped, mut payload_bytes) = (0u32, 0u64, 0usize);
    let start = Instant::now();
    loop {
        let due = start + PERIOD * k;
        if due - start >= total {
            break;
        }
        let now = Instant::now();
        if now < due {
            std::thread::sleep(due - now);
        } else if now - due > PERIOD {
            let behind = ((now - due).as_nanos() / PERIOD.as_nanos()) as u32;
            k += behind;
            skipped += u64::from(behind);
            continue;
        }
        if warm.is_none() && due - start >= WARM {
            warm = Some(stamps.len());
        }
        let stamp = clock.now_ns();
        let t_s = (stamp - clock.unix0_ns) as f64 * 1e-9;
        let js = JointState {
            t_ns: stamp,
            seq: stamps.len() as u64,
            name: names.clone(),
            position: (0..joints)
                .map(|i| 0.8 * (0.7 * t_s + f64::from(i)).sin())
                .collect(),
            velocity: (0..joints)
                .map(|i| 0.56 * (0.7 * t_s + f64::from(i)).cos())
                .collect(),
        };
        let payload = encode(&js)?;
        payload_bytes = payload.len();
        publisher.put(payload).wait()?;
        stamps.push(stamp);
        k += 1;
    }
    let warm = warm.unwrap_or(stamps.len());
    Ok(Sent {
        stamps,
        warm,
        skipped,
        payload_bytes,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// What one receiver saw: (receive, send stamp) pairs, in arrival order.
#[derive(Default)]
struct Rx {
    samples: Vec<(u64, u64)>,
    frame_bytes: usize,
    unparsed: u64,
}

async fn ws_client(
    url: String,
    clock: Clock,
    slow: Option<Duration>,
    mut stop: watch::Receiver<bool>,
) -> Res<Rx> {
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await?;
    ws.send(Message::binary(SUBSCRIBE.as_bytes().to_vec()))
        .await?;
    let mut rx = Rx {
        samples: Vec::with_capacity(32 * 1024),
        ..Rx::default()
    };
    loop {
        let msg = tokio::select! {
            _ = stop.changed() => break,
            m = ws.next() => m,
        };
        let t = clock.now_ns();
        match msg {
            Some(Ok(Message::Text(text))) => match stamp_of(text.as_str()) {
                Some(s) => {
                    rx.frame_bytes = text.len();
                    rx.samples.push((t, s));
                }
                None => rx.unparsed += 1,
            },
            Some(Ok(_)) => {}
            Some(Err(e)) => return Err(e.into()),
            None => break,
        }
        if let Some(d) = slow {
            tokio::time::sleep(d).await;
        }
    }
    let _ = ws.close(None).await;
    Ok(rx)
}

struct Lat {
    n: usize,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

fn lat(samples: &mut [u64]) -> Lat {
    if samples.is_empty() {
        return Lat {
            n: 0,
            p50_us: f64::NAN,
            p99_us: f64::NAN,
            max_us: f64::NAN,
        };
    }
    samples.sort_unstable();
    let at = |p: f64| samples[((p * samples.len() as f64) as usize).min(samples.len() - 1)] as f64;
    Lat {
        n: samples.len(),
        p50_us: at(0.50) / 1e3,
        p99_us: at(0.99) / 1e3,
        max_us: samples[samples.len() - 1] as f64 / 1e3,
    }
}

/// One receiver's measured messages, per 10 s window.
struct Seen {
    lat_ns: Vec<u64>,
    win_lat_ns: Vec<Vec<u64>>,
    win_recv: Vec<usize>,
    lost: usize,
    dup: usize,
    reordered: usize,
    unknown: usize,
}

fn analyse(sent: &Sent, index: &HashMap<u64, usize>, rx: &Rx) -> Seen {
    let nw = sent.windows();
    let mut seen = vec![false; sent.stamps.len()];
    let mut s = Seen {
        lat_ns: Vec::with_capacity(rx.samples.len()),
        win_lat_ns: vec![Vec::new(); nw],
        win_recv: vec![0; nw],
        lost: 0,
        dup: 0,
        reordered: 0,
        unknown: rx.unparsed as usize,
    };
    let t0 = sent.t0();
    let mut last = None;
    for &(recv, stamp) in &rx.samples {
        let Some(&seq) = index.get(&stamp) else {
            s.unknown += 1;
            continue;
        };
        if seq < sent.warm {
            continue;
        }
        if seen[seq] {
            s.dup += 1;
            continue;
        }
        if last.is_some_and(|l| seq < l) {
            s.reordered += 1;
        }
        last = Some(seq);
        seen[seq] = true;
        let w = (((stamp - t0) / WINDOW_NS) as usize).min(nw - 1);
        let d = recv.saturating_sub(stamp);
        s.lat_ns.push(d);
        s.win_lat_ns[w].push(d);
        s.win_recv[w] += 1;
    }
    s.lost = seen[sent.warm..].iter().filter(|x| !**x).count();
    s
}

/// Sent messages per window.
fn win_sent(sent: &Sent) -> Vec<usize> {
    let nw = sent.windows();
    let mut v = vec![0; nw];
    let t0 = sent.t0();
    for &st in &sent.stamps[sent.warm..] {
        v[(((st - t0) / WINDOW_NS) as usize).min(nw - 1)] += 1;
    }
    v
}

/// Process CPU time (utime + stime), seconds.
fn cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return f64::NAN;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        f.get(i)
            .and_then(|x| x.parse::<f64>().ok())
            .unwrap_or(f64::NAN)
    };
    (ticks(11) + ticks(12)) / 100.0 // USER_HZ is 100 on Linux
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_default()
}

/// Consecutive arrivals closer than `ns` (the forwarder's 1000 Hz gate drops such samples).
fn close_gaps(rx: &Rx, ns: u64) -> usize {
    rx.samples
        .windows(2)
        .filter(|w| w[1].0.saturating_sub(w[0].0) < ns)
        .count()
}

struct PhaseResult {
    /// Pooled latency over the normal (not slow) clients.
    pooled: Lat,
    /// Arrival at the agent's Zenoh session → WebSocket client, normal clients pooled.
    fwd: Option<Lat>,
    first_p99_us: f64,
    last_p99_us: f64,
    min_rate_ratio: f64,
    lost: usize,
}

/// Prints one phase; `slow` is the index of the slow client, if any.
fn report(
    title: &str,
    sent: &Sent,
    rxs: &[Rx],
    slow: Option<usize>,
    outbox_drops: Option<u64>,
    tap: Option<&Rx>,
    cpu_pct: f64,
) -> PhaseResult {
    let index: HashMap<u64, usize> = sent
        .stamps
        .iter()
        .enumerate()
        .map(|(i, s)| (*s, i))
        .collect();
    let seen: Vec<Seen> = rxs.iter().map(|r| analyse(sent, &index, r)).collect();
    let ws = win_sent(sent);
    let run_s = sent.wall_s - WARM.as_secs_f64();
    let win_len = |w: usize| (run_s - w as f64 * 10.0).clamp(0.0, 10.0);
    println!(
        "-- {title}: sent {} in {run_s:.1} s ({:.1} Hz), skipped ticks {}, payload {} B, frame {} B, process CPU {cpu_pct:.0} % of one core{}",
        sent.measured(),
        sent.rate_hz(),
        sent.skipped,
        sent.payload_bytes,
        rxs.iter().map(|r| r.frame_bytes).max().unwrap_or(0),
        outbox_drops.map_or(String::new(), |d| format!(", outbox drops {d}"))
    );
    println!(
        "   {:<10} {:>7} {:>6} {:>5} {:>5} {:>9} {:>9} {:>9} {:>9}  rate per 10 s window, Hz",
        "client", "recv", "lost", "dup", "reord", "p50 us", "p99 us", "max us", "p99 last"
    );
    let tap_at: HashMap<u64, u64> = tap
        .map(|t| t.samples.iter().map(|(r, s)| (*s, *r)).collect())
        .unwrap_or_default();
    let mut fwd = Vec::new();
    let mut pooled = Vec::new();
    let mut win_pooled: Vec<Vec<u64>> = vec![Vec::new(); ws.len()];
    let mut min_ratio = f64::INFINITY;
    let mut lost = 0;
    for (i, s) in seen.iter().enumerate() {
        let is_slow = slow == Some(i);
        let mut l = s.lat_ns.clone();
        let st = lat(&mut l);
        let mut last_w = s.win_lat_ns.last().cloned().unwrap_or_default();
        let last_p99 = lat(&mut last_w).p99_us;
        let rates: Vec<String> = s
            .win_recv
            .iter()
            .enumerate()
            .map(|(w, n)| format!("{:.1}", *n as f64 / win_len(w).max(1e-9)))
            .collect();
        println!(
            "   {:<10} {:>7} {:>6} {:>5} {:>5} {:>9.1} {:>9.1} {:>9.1} {:>9.1}  {}{}",
            if is_slow {
                format!("{i} (slow)")
            } else {
                i.to_string()
            },
            st.n,
            s.lost,
            s.dup,
            s.reordered,
            st.p50_us,
            st.p99_us,
            st.max_us,
            last_p99,
            rates.join(" "),
            if s.unknown > 0 {
                format!("  unknown {}", s.unknown)
            } else {
                String::new()
            }
        );
        if !is_slow {
            if tap.is_some() {
                fwd.extend(rxs[i].samples.iter().filter_map(|(recv, stamp)| {
                    let at = tap_at.get(stamp)?;
                    (index.get(stamp)? >= &sent.warm).then(|| recv.saturating_sub(*at))
                }));
            }
            pooled.extend_from_slice(&s.lat_ns);
            for (w, v) in s.win_lat_ns.iter().enumerate() {
                win_pooled[w].extend_from_slice(v);
            }
            lost += s.lost;
            for (w, n) in s.win_recv.iter().enumerate() {
                if ws[w] > 0 {
                    min_ratio = min_ratio.min(*n as f64 / ws[w] as f64);
                }
            }
        }
    }
    let pooled = lat(&mut pooled);
    if let Some(r) = slow.and_then(|i| rxs.get(i)) {
        // By read time: how fast it reads, and how old what it reads is early and late on.
        let n = r.samples.len();
        let span_s = match (r.samples.first(), r.samples.last()) {
            (Some(a), Some(b)) if n > 1 => (b.0 - a.0) as f64 * 1e-9,
            _ => f64::NAN,
        };
        let age = |v: &[(u64, u64)]| {
            let mut d: Vec<u64> = v.iter().map(|(r, s)| r.saturating_sub(*s)).collect();
            lat(&mut d).p50_us / 1e6
        };
        let k = n.min(50);
        println!(
            "   slow client: read {n} messages at {:.1} Hz; median age of the first {k} read {:.2} s, of the last {k} {:.2} s",
            (n.max(1) - 1) as f64 / span_s,
            age(&r.samples[..k]),
            age(&r.samples[n - k..])
        );
    }
    if rxs.len() == 1 {
        println!("   arrival gaps < 0.9 ms: {}", close_gaps(&rxs[0], 900_000));
    }
    let fwd = tap.map(|t| {
        let mut tl: Vec<u64> = t
            .samples
            .iter()
            .filter(|(_, s)| index.get(s).is_some_and(|i| *i >= sent.warm))
            .map(|(r, s)| r.saturating_sub(*s))
            .collect();
        let tl = lat(&mut tl);
        let f = lat(&mut fwd);
        println!(
            "   tap on the agent's session: n {} (lost {}), arrival p50 {:.1} us p99 {:.1} us; arrival gaps < 0.9 ms: {}",
            tl.n,
            sent.measured() - tl.n,
            tl.p50_us,
            tl.p99_us,
            close_gaps(t, 900_000)
        );
        println!(
            "   forwarding only (arrival in the agent's session -> client): p50 {:.1} us p99 {:.1} us max {:.1} us",
            f.p50_us, f.p99_us, f.max_us
        );
        f
    });
    let wl: Vec<Lat> = win_pooled.iter_mut().map(|v| lat(v)).collect();
    println!(
        "   windows (normal clients pooled): p99 us {}",
        wl.iter()
            .map(|l| format!("{:.0}", l.p99_us))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!(
        "   normal clients pooled: n {} p50 {:.1} us p99 {:.1} us max {:.1} us; lost {lost}; min received/sent in a window {:.4}",
        pooled.n, pooled.p50_us, pooled.p99_us, pooled.max_us, min_ratio
    );
    PhaseResult {
        first_p99_us: wl.first().map_or(f64::NAN, |l| l.p99_us),
        last_p99_us: wl.last().map_or(f64::NAN, |l| l.p99_us),
        pooled,
        fwd,
        min_rate_ratio: min_ratio,
        lost,
    }
}

/// Connects `n` clients (`slow` at index `slow_at`) to `url` on `rt`.
fn spawn_clients(
    rt: &tokio::runtime::Runtime,
    url: &str,
    clock: Clock,
    n: usize,
    slow_at: Option<usize>,
    stop: &watch::Receiver<bool>,
) -> Vec<tokio::task::JoinHandle<Res<Rx>>> {
    (0..n)
        .map(|i| {
            let slow = (slow_at == Some(i)).then_some(SLOW_READ);
            rt.spawn(ws_client(url.to_owned(), clock, slow, stop.clone()))
        })
        .collect()
}

fn join_clients(
    rt: &tokio::runtime::Runtime,
    handles: Vec<tokio::task::JoinHandle<Res<Rx>>>,
) -> Res<Vec<Rx>> {
    let mut out = Vec::new();
    for h in handles {
        out.push(rt.block_on(h)??);
    }
    Ok(out)
}

fn wait_for(what: &str, mut f: impl FnMut() -> bool) -> Res<()> {
    let t0 = Instant::now();
    while !f() {
        if t0.elapsed() > Duration::from_secs(10) {
            return Err(format!("timed out waiting for {what}").into());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    // Let subscriptions settle; the 1 s warm-up follows anyway.
    std::thread::sleep(Duration::from_millis(300));
    Ok(())
}

/// The minimal forwarder: a WebSocket server whose clients get every payload unchanged.
type Senders = Arc<Mutex<Vec<mpsc::UnboundedSender<Arc<str>>>>>;

async fn mini_server(listener: tokio::net::TcpListener, senders: Senders) {
    while let Ok((stream, _)) = listener.accept().await {
        let senders = senders.clone();
        tokio::spawn(async move {
            let _ = stream.set_nodelay(true);
            let Ok(ws) = tokio_tungstenite::accept_async(stream).await else {
                return;
            };
            let (mut sink, _source) = ws.split();
            let (tx, mut rx) = mpsc::unbounded_channel::<Arc<str>>();
            senders.lock().unwrap_or_else(|p| p.into_inner()).push(tx);
            while let Some(t) = rx.recv().await {
                if sink.send(Message::text(t.as_ref())).await.is_err() {
                    return;
                }
            }
        });
    }
}

fn main() -> Res<()> {
    let nums: Vec<f64> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let secs = nums.first().copied().unwrap_or(60.0);
    let joints = nums.get(1).map_or(6, |j| j.clamp(1.0, 64.0) as u32);
    let run = Duration::from_secs_f64(secs.max(1.0));
    let short = run.min(Duration::from_secs(20));
    let agent_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("agent")
        .enable_all()
        .build()?;
    let client_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("clients")
        .enable_all()
        .build()?;
    let clock = Clock::new();
    let cell = CellId::new("cell1")?;
    let key = Keys::new(&cell).joint_states();
    println!(
        "fanout: {} cores, load {}; JointState ({joints} joints) every {} us on {key}; {} s per agent phase, {} s baseline and slow-client phases, 1 s warm-up each",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        load(),
        PERIOD.as_micros(),
        run.as_secs_f64(),
        short.as_secs_f64()
    );

    // The "site": a bare session that only publishes.
    let pub_ep = format!("tcp/127.0.0.1:{}", free_port()?);
    let pub_s = agent_rt
        .block_on(async { zenoh::open(zcfg(std::slice::from_ref(&pub_ep), &[])?).await })?;
    let publisher = pub_s
        .declare_publisher(key.clone())
        .priority(Priority::InteractiveLow)
        .express(true)
        .congestion_control(CongestionControl::Drop)
        .encoding(Encoding::APPLICATION_JSON)
        .wait()?;

    // ---- Baseline: bare subscriber + minimal WebSocket forward.
    let base_s = agent_rt
        .block_on(async { zenoh::open(zcfg(&[], std::slice::from_ref(&pub_ep))?).await })?;
    let senders: Senders = Arc::new(Mutex::new(Vec::new()));
    let bare: Arc<Mutex<Rx>> = Arc::new(Mutex::new(Rx::default()));
    let (fwd, bare_rec) = (senders.clone(), bare.clone());
    let base_sub = base_s
        .declare_subscriber(key.clone())
        .callback(move |s| {
            let t = clock.now_ns();
            let bytes = s.payload().to_bytes();
            let Ok(text) = std::str::from_utf8(&bytes) else {
                return;
            };
            if let Some(stamp) = num_after(text, r#""t_ns":"#) {
                bare_rec
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .samples
                    .push((t, stamp));
            }
            let text: Arc<str> = Arc::from(text);
            for tx in fwd.lock().unwrap_or_else(|p| p.into_inner()).iter() {
                let _ = tx.send(text.clone());
            }
        })
        .wait()?;
    let listener = agent_rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let mini_url = format!("ws://{}", listener.local_addr()?);
    let mini = agent_rt.spawn(mini_server(listener, senders.clone()));
    let (stop_tx, stop_rx) = watch::channel(false);
    let clients = spawn_clients(&client_rt, &mini_url, clock, CLIENTS, None, &stop_rx);
    wait_for("baseline clients", || {
        senders.lock().map_or(0, |v| v.len()) == CLIENTS
    })?;
    let c0 = cpu_s();
    let sent = publish(&publisher, clock, short, joints)?;
    let cpu = (cpu_s() - c0) / sent.wall_s * 100.0;
    std::thread::sleep(Duration::from_millis(300));
    stop_tx.send(true)?;
    let rxs = join_clients(&client_rt, clients)?;
    drop(base_sub);
    mini.abort();
    let bare_rx = std::mem::take(&mut *bare.lock().unwrap_or_else(|p| p.into_inner()));
    let bare_r = report(
        "bare Zenoh subscriber (callback arrival)",
        &sent,
        std::slice::from_ref(&bare_rx),
        None,
        None,
        None,
        cpu,
    );
    let mini_r = report(
        "minimal forward: bare subscriber -> unbounded channel -> WebSocket, 8 clients",
        &sent,
        &rxs,
        None,
        None,
        None,
        cpu,
    );
    agent_rt.block_on(async { base_s.close().await })?;

    // ---- The real agent, as `run::start` assembles it (see the module docs).
    let op_ep = format!("tcp/127.0.0.1:{}", free_port()?);
    let mut raw = RawConfig::default();
    raw.zenoh.connect = vec![pub_ep.clone()];
    raw.zenoh.listen = vec![op_ep];
    raw.zenoh.multicast = false;
    raw.rosbridge.bind = "127.0.0.1:0".into();
    raw.rosbridge.max_clients = CLIENTS;
    raw.feedback.joint_states_hz = 1000.0; // the config's maximum: no throttling at 286 Hz
    let config = Config::from_raw(raw)?;
    let settings = config
        .rosbridge
        .clone()
        .ok_or("rosbridge disabled in the config")?;
    let (server, agent_link, op_s) = agent_rt.block_on(async {
        let session = link::open_session(&config.zenoh).await?;
        let (tx, mut events) = mpsc::channel(1024);
        tokio::spawn(async move { while events.recv().await.is_some() {} });
        let fetch = link::robot_description_fetcher(session.clone(), &config.cell);
        let server = BridgeServer::start(settings, Arc::new(fetch), tx).await?;
        let l = Link::start(
            session.clone(),
            &config.cell,
            &config.operator,
            &config.link,
            Some(server.bridge()),
        )
        .await?;
        Ok::<_, Box<dyn std::error::Error + Send + Sync>>((server, l, session))
    })?;
    let bridge = server.bridge();
    let url = format!("ws://{}", server.local_addr());

    let agent_phase = |title: &str, dur: Duration, slow_at: Option<usize>| -> Res<PhaseResult> {
        let (stop_tx, stop_rx) = watch::channel(false);
        let tap: Arc<Mutex<Rx>> = Arc::new(Mutex::new(Rx::default()));
        let tap_rec = tap.clone();
        let tap_sub = op_s
            .declare_subscriber(key.clone())
            .callback(move |s| {
                let t = clock.now_ns();
                let bytes = s.payload().to_bytes();
                if let Some(stamp) = std::str::from_utf8(&bytes)
                    .ok()
                    .and_then(|text| num_after(text, r#""t_ns":"#))
                {
                    tap_rec
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .samples
                        .push((t, stamp));
                }
            })
            .wait()?;
        let clients = spawn_clients(&client_rt, &url, clock, CLIENTS, slow_at, &stop_rx);
        wait_for("agent clients", || bridge.stats().clients == CLIENTS)?;
        let d0 = bridge.stats().dropped;
        let c0 = cpu_s();
        let sent = publish(&publisher, clock, dur, joints)?;
        let cpu = (cpu_s() - c0) / sent.wall_s * 100.0;
        std::thread::sleep(Duration::from_millis(300));
        let drops = bridge.stats().dropped - d0;
        stop_tx.send(true)?;
        let rxs = join_clients(&client_rt, clients)?;
        wait_for("clients to leave", || bridge.stats().clients == 0)?;
        drop(tap_sub);
        let tap_rx = std::mem::take(&mut *tap.lock().unwrap_or_else(|p| p.into_inner()));
        Ok(report(
            title,
            &sent,
            &rxs,
            slow_at,
            Some(drops),
            Some(&tap_rx),
            cpu,
        ))
    };
    let a = agent_phase("operator agent, 8 clients", run, None)?;
    let s = agent_phase(
        "operator agent, 7 clients + 1 slow (20 ms sleep per read)",
        short,
        Some(CLIENTS - 1),
    )?;

    println!();
    println!(
        "{:<52} {:>7} {:>9} {:>9} {:>9} {:>7} {:>7}",
        "path (publish -> receive)", "n", "p50 us", "p99 us", "max us", "x p50", "x p99"
    );
    let row = |name: &str, l: &Lat| {
        println!(
            "{:<52} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>7.2} {:>7.2}",
            name,
            l.n,
            l.p50_us,
            l.p99_us,
            l.max_us,
            l.p50_us / mini_r.pooled.p50_us,
            l.p99_us / mini_r.pooled.p99_us
        );
    };
    row("bare Zenoh subscriber", &bare_r.pooled);
    row("minimal WS forward, 8 clients (base)", &mini_r.pooled);
    row("operator agent, 8 clients", &a.pooled);
    if let Some(f) = &a.fwd {
        row("  of which forwarding (agent session -> client)", f);
    }
    row("operator agent, the 7 beside a slow client", &s.pooled);
    if let Some(f) = &s.fwd {
        row("  of which forwarding (agent session -> client)", f);
    }
    let fwd_p99_ms = a.fwd.as_ref().map_or(f64::NAN, |f| f.p99_us / 1e3);
    println!(
        "target: added latency p99 <= 2 ms: forwarding only (agent session -> client) p99 {fwd_p99_ms:.3} ms; whole path publish -> client p99 {:.3} ms (bare Zenoh alone {:.3} ms): {}",
        a.pooled.p99_us / 1e3,
        bare_r.pooled.p99_us / 1e3,
        if a.pooled.p99_us <= 2000.0 {
            "met, even for the whole path"
        } else if fwd_p99_ms <= 2.0 {
            "met for what the agent adds, not for the whole path"
        } else {
            "NOT met"
        }
    );
    let growth = a.last_p99_us > (1.5 * a.first_p99_us).max(a.first_p99_us + 500.0);
    println!(
        "target: no backlog growth over {:.0} s: every client received >= {:.2} % of each window's messages, lost {}, p99 first window {:.0} us, last {:.0} us: {}",
        run.as_secs_f64(),
        a.min_rate_ratio * 100.0,
        a.lost,
        a.first_p99_us,
        a.last_p99_us,
        if a.min_rate_ratio >= 0.99 && !growth {
            "met"
        } else {
            "NOT met"
        }
    );
    let fwd_p99 = |r: &PhaseResult| r.fwd.as_ref().map_or(f64::NAN, |f| f.p99_us);
    println!(
        "slow client: the other 7 forwarding p99 {:.1} us (8 normal clients: {:.1} us), whole path p99 {:.1} us ({:.1} us), lost {}, min received/sent per window {:.4}",
        fwd_p99(&s),
        fwd_p99(&a),
        s.pooled.p99_us,
        a.pooled.p99_us,
        s.lost,
        s.min_rate_ratio
    );

    agent_rt.block_on(async {
        agent_link.close().await;
        server.shutdown();
        let _ = op_s.close().await;
        let _ = pub_s.close().await;
    });
    println!("load at end {}", load());
    Ok(())
}
