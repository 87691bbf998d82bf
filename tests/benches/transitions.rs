//! Safety transitions on the live site: how fast an e-stop stops an arm
//! moving at ~0.1 m/s, how far the tool travels meanwhile, and how long the controlled stop of
//! `RunningSite::shutdown` takes, against bare Zenoh one-way latency in the same run.
//!
//! `cargo bench -p teleop-tests --bench transitions [-- REPS [STOPS]]` (defaults 20 and 3).
//! Harness-free, `std::time::Instant`. Everything runs in one process on a 2-worker tokio
//! runtime: the real site (`site::start`, embedded simulator over UDP, 3.5 ms cycle, recording
//! on) listening on `tcp/127.0.0.1:<free port>`, multicast off, and two peer sessions connected
//! to it: **P** (publishes the e-stop, and also hosts the scripted operator's lease, clock and
//! commands) and **S** (the observer: subscribes to `site/status`).
//!
//! Per e-stop repetition: reset (if e-stopped) → idle → acquire the lease → clock synced → a
//! new clutch epoch streams `delta.x = ±0.1 m/s · t` at 100 Hz (sign alternates, so the arm
//! goes back and forth) → after 0.6 s of motion P `put`s an `EStop` on `teleop/{cell}/estop`
//! (RealTime, Block, as the operator agent does) → the stream goes on for 0.3 s (ignored by a
//! latched site) → 0.4 s settle. Figures, all from the e-stop `put`:
//! - **(a) status**: the first `SiteStatus` with `state: "estop"` in S's subscriber callback
//!   (Instant, same process clock as the put).
//! - **control loop in `estop`**: `RunningSite::status()` (the latest cycle's snapshot)
//!   polled every 200 µs from the bench thread after the put, while a task streams on.
//! - **(b) first reduced step**: from the recording (`/site/commanded`, one sample per control
//!   cycle, stamped on the site's wall clock): walking back from rest along the run of
//!   non-increasing commanded tool steps, the cycle after the run's first one (never before the
//!   put). The put's time is taken on a `WallClock` built the same way as the site's
//!   (monotonic + one wall offset) right after it starts, so both are on one clock; (b) agrees
//!   with the polled row to within the 200 µs poll in most repetitions.
//! - **(c) at rest**: the first of `STOP_REST_CYCLES` consecutive cycles with every commanded
//!   joint speed (`/site/joint_command` velocity) below `STOP_REST_SPEED_RAD_S`.
//! - **braking distance**: tool position at the last cycle before the put → 0.6 s after it,
//!   commanded and measured (FK of the simulator's encoders), mm.
//!
//! A repetition counts only if the site was `engaged` just before the put and the commanded
//! tool moved at >= 0.05 m/s over the 20 cycles before it; every repetition is printed with
//! its state before the put and the site's fault/missed-reply counters after it.
//!
//! Baseline (same run, same sessions, same publisher QoS), 500 samples after 50 warm-up:
//! P `put`s a small payload on a bench key; a subscriber on the site's own session stamps it
//! (P → site: the e-stop's hop) and re-puts it at once from its callback to a subscriber on S
//! (P → site → S: the e-stop's and its status's way, with no processing: the base). Peers do
//! not route between peers, so P → S direct is not a path in this topology.
//!
//! Controlled stop: `STOPS` fresh sites, each driven at 0.1 m/s for 0.6 s by a scripted
//! operator that keeps streaming; then `shutdown()`. Reported: time from the call to its return
//! (hold → brake to rest → END → recorder closed → simulator stopped), the time from the call
//! to the last recorded cycle (the driver's END follows it), and the cycles recorded after the
//! call (the control loop sends one MOVE per cycle, so this is the number of braking MOVEs).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench: a panic is a failure report

use std::collections::BTreeMap;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::{Delta, EStop, SiteState, SiteStatus};
use teleop_protocol::{decode, encode};
use teleop_robot_site::config::SiteConfig;
use teleop_robot_site::melfa::mono_now_ns;
use teleop_robot_site::site::RunningSite;
use teleop_robot_site::site::control::{STOP_REST_CYCLES, STOP_REST_SPEED_RAD_S, WallClock};
use teleop_tests::{ScriptedOperator, free_port, session_to};
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

const CELL: &str = "cell1";
const SPEED_M_S: f64 = 0.1;
const MOVE_S: f64 = 0.6;
const AFTER_S: f64 = 0.3;
const SETTLE_S: f64 = 0.4;
const RATE_HZ: f64 = 100.0;
const CYCLE_MS: f64 = 3.5;

fn site_cfg(port: u16, record: &std::path::Path) -> SiteConfig {
    let mut cfg = SiteConfig::defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.connect = vec![];
    cfg.zenoh.multicast = false;
    cfg.record = Some(record.to_path_buf());
    cfg
}

/// p50 / p99 / max of `v` (any unit), `n`.
fn pct(v: &[f64]) -> (usize, f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return (0, f64::NAN, f64::NAN, f64::NAN);
    }
    let at = |p: f64| s[((p * s.len() as f64) as usize).min(s.len() - 1)];
    (s.len(), at(0.5), at(0.99), s[s.len() - 1])
}

fn row(name: &str, unit: &str, v: &[f64], base_p50: Option<f64>) {
    let (n, p50, p99, max) = pct(v);
    let ratio = base_p50.map_or(String::new(), |b| format!("{:>9.1}", p50 / b));
    println!("{name:<58} {unit:>4} {n:>4} {p50:>10.2} {p99:>10.2} {max:>10.2} {ratio}");
}

fn wait_until(site: &RunningSite, what: &str, f: impl Fn(&SiteStatus) -> bool) {
    let t0 = Instant::now();
    loop {
        let st = site.status();
        if f(&st) {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "timed out waiting for {what}; status {st:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Streams `x = sign · v · t` engaged at 100 Hz (absolute deadlines) for `secs`, continuing
/// from `t0_s` into the ramp.
async fn stream(
    op: &mut ScriptedOperator,
    epoch: u64,
    sign: f64,
    t0_s: f64,
    secs: f64,
) -> anyhow::Result<()> {
    let start = tokio::time::Instant::now();
    let n = (secs * RATE_HZ) as u32;
    for k in 0..n {
        let t = t0_s + k as f64 / RATE_HZ;
        op.send(
            epoch,
            true,
            Delta {
                p: [sign * SPEED_M_S * t, 0.0, 0.0],
                r: [0.0; 3],
            },
            None,
        )
        .await?;
        tokio::time::sleep_until(start + Duration::from_secs_f64((k + 1) as f64 / RATE_HZ)).await;
    }
    Ok(())
}

/// One recorded control cycle.
#[derive(Clone, Copy, Default)]
struct Cycle {
    t_ns: u64,
    commanded: [f64; 3],
    measured: [f64; 3],
    qd_cmd_max: f64,
}

fn read_cycles(path: &std::path::Path) -> Vec<Cycle> {
    let buf = std::fs::read(path).unwrap();
    let mut by_t: BTreeMap<u64, Cycle> = BTreeMap::new();
    let p3 = |v: &serde_json::Value| {
        let p = &v["pose"]["position"];
        [
            p["x"].as_f64().unwrap(),
            p["y"].as_f64().unwrap(),
            p["z"].as_f64().unwrap(),
        ]
    };
    for m in mcap::MessageStream::new(&buf).unwrap() {
        let m = m.unwrap();
        let topic = m.channel.topic.as_str();
        if !matches!(
            topic,
            "/site/commanded" | "/site/measured" | "/site/joint_command"
        ) {
            continue;
        }
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let c = by_t.entry(m.log_time).or_default();
        c.t_ns = m.log_time;
        match topic {
            "/site/commanded" => c.commanded = p3(&v),
            "/site/measured" => c.measured = p3(&v),
            _ => {
                c.qd_cmd_max = v["velocity"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap().abs())
                    .fold(0.0, f64::max)
            }
        }
    }
    by_t.into_values().collect()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// What the recording says about one e-stop at wall time `t_put_ns`.
struct Braking {
    speed_m_s: f64,
    step_jitter: f64,
    reduced_ms: f64,
    rest_ms: f64,
    commanded_mm: f64,
    measured_mm: f64,
}

fn analyse(cycles: &[Cycle], t_put_ns: u64) -> Option<Braking> {
    let i_put = cycles.iter().rposition(|c| c.t_ns <= t_put_ns)?;
    let steps: Vec<f64> = (i_put.checked_sub(19)?..=i_put)
        .map(|i| dist(cycles[i].commanded, cycles[i - 1].commanded))
        .collect();
    let mean = steps.iter().sum::<f64>() / steps.len() as f64;
    let min = steps.iter().copied().fold(f64::INFINITY, f64::min);
    let span_ns = cycles[i_put].t_ns - cycles[i_put - 20].t_ns;
    let speed_m_s =
        dist(cycles[i_put].commanded, cycles[i_put - 20].commanded) / (span_ns as f64 / 1e9);
    let ms = |c: &Cycle| (c.t_ns as f64 - t_put_ns as f64) / 1e6;
    let after = &cycles[i_put + 1..];
    let rest = (0..after.len().saturating_sub(STOP_REST_CYCLES as usize)).find(|&k| {
        after[k..k + STOP_REST_CYCLES as usize]
            .iter()
            .all(|c| c.qd_cmd_max < STOP_REST_SPEED_RAD_S)
    })?;
    // The brake: the run of non-increasing steps that ends at rest. Walk back from rest to the
    // run's first cycle (a step larger than the one before it); the first reduced step is the
    // one after it, never before the put.
    let step = |i: usize| dist(cycles[i].commanded, cycles[i - 1].commanded);
    let i_rest = i_put + 1 + rest;
    let mut j = i_rest;
    while j > i_put - 19 && step(j - 1) + 1e-9 >= step(j) {
        j -= 1;
    }
    let reduced = ms(&cycles[(j + 1).max(i_put + 1)]);
    let t_end = t_put_ns + 600_000_000;
    let i_end = cycles.iter().rposition(|c| c.t_ns <= t_end)?;
    Some(Braking {
        speed_m_s,
        step_jitter: min / mean,
        reduced_ms: reduced,
        rest_ms: ms(&cycles[i_rest]),
        commanded_mm: dist(cycles[i_put].commanded, cycles[i_end].commanded) * 1e3,
        measured_mm: dist(cycles[i_put].measured, cycles[i_end].measured) * 1e3,
    })
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse::<usize>().ok());
    let reps = args.next().unwrap_or(20);
    let stops = args.next().unwrap_or(3);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    println!(
        "transitions: {reps} e-stops, {stops} controlled stops; cycle {CYCLE_MS} ms; load {} at start; profile {}",
        load(),
        if cfg!(debug_assertions) {
            "dev (debug assertions on)"
        } else {
            "release"
        }
    );
    rt.block_on(estops(reps))?;
    rt.block_on(shutdowns(stops))?;
    println!("load {} at end", load());
    Ok(())
}

async fn estops(reps: usize) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let rec = dir.path().join("estops.mcap");
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let site = teleop_robot_site::site::start(&site_cfg(port, &rec), BTreeMap::new()).await?;
    // The put's clock: the site's mapping (monotonic + one wall offset), taken moments later.
    let wall = WallClock::now_offset();
    let mut op = ScriptedOperator::connect(&ep, CELL, "bench").await?;
    let p = op.session.clone();
    let s = session_to(&ep).await?;
    let estop_pub = p
        .declare_publisher(format!("teleop/{CELL}/estop"))
        .priority(Priority::RealTime)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let (tx, rx) = mpsc::channel::<Instant>();
    let _status_sub = s
        .declare_subscriber(format!("teleop/{CELL}/site/status"))
        .callback(move |x| {
            if let Ok(st) = decode::<SiteStatus>(&x.payload().to_bytes())
                && st.state == SiteState::Estop
            {
                let _ = tx.send(Instant::now());
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;

    // Baseline: P → site session (the e-stop's hop), and P → site session → S, where a
    // subscriber on the site's session re-puts every sample at once (the e-stop's whole way
    // there and back, with no processing). Peers do not route between peers, so P → S direct
    // is not a path here: both reach each other only through the site.
    let ping = format!("teleop/{CELL}/bench/ping");
    let pong = format!("teleop/{CELL}/bench/pong");
    let ping_pub = p
        .declare_publisher(ping.clone())
        .priority(Priority::RealTime)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let pong_pub = std::sync::Arc::new(
        site.session()
            .declare_publisher(pong.clone())
            .priority(Priority::RealTime)
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?,
    );
    let (btx, brx) = mpsc::channel::<Instant>();
    let _base_s = s
        .declare_subscriber(pong.clone())
        .callback(move |_| {
            let _ = btx.send(Instant::now());
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let (ctx, crx) = mpsc::channel::<Instant>();
    let _base_site = site
        .session()
        .declare_subscriber(ping.clone())
        .callback(move |x| {
            let _ = ctx.send(Instant::now());
            let _ = pong_pub.put(x.payload().clone()).wait();
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let (mut base_relay, mut base_psite) = (Vec::new(), Vec::new());
    for k in 0..550 {
        while brx.try_recv().is_ok() {}
        while crx.try_recv().is_ok() {}
        let body = encode(&EStop {
            source: "bench".into(),
            reason: "baseline".into(),
            t_ns: 0,
        })?;
        let t0 = Instant::now();
        ping_pub
            .put(body)
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let b = crx.recv_timeout(Duration::from_millis(500))?;
        let a = brx.recv_timeout(Duration::from_millis(500))?;
        if k >= 50 {
            base_relay.push((a - t0).as_secs_f64() * 1e3);
            base_psite.push((b - t0).as_secs_f64() * 1e3);
        }
        tokio::time::sleep(Duration::from_micros(6_000 + (k * 7919 % 8_000) as u64)).await;
    }

    let renewer = op.spawn_renewer();
    let (mut to_status, mut to_control, mut t_puts, mut notes, mut engaged) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for rep in 0..reps {
        if site.status().state == SiteState::Estop {
            let r = p
                .get(format!("teleop/{CELL}/site/reset?by=bench"))
                .timeout(Duration::from_secs(3))
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            while r.recv_async().await.is_ok() {}
            wait_until(&site, "idle after reset", |s| s.state == SiteState::Idle);
        }
        let reply = op.lease(LeaseAction::Acquire).await?;
        anyhow::ensure!(reply.granted, "lease refused: {reply:?}");
        wait_until(&site, "lease + clock sync", |s| {
            s.clock_synced && s.lease.as_ref().is_some_and(|l| l.holder == "bench")
        });
        let epoch = rep as u64 + 1;
        let sign = if rep % 2 == 0 { 1.0 } else { -1.0 };
        stream(&mut op, epoch, sign, 0.0, MOVE_S).await?;
        while rx.try_recv().is_ok() {}
        let body = encode(&EStop {
            source: "bench".into(),
            reason: "transitions bench".into(),
            t_ns: teleop_protocol::time::unix_now_ns(),
        })?;
        let before_put = site.status().state;
        let t_put_wall = wall.wall_ns(mono_now_ns());
        let t0 = Instant::now();
        estop_pub
            .put(body)
            .wait()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        // The stream goes on in a task; this thread polls the control loop's state (the
        // latest cycle's snapshot, via `status()`) every 200 us.
        let post = tokio::spawn(async move {
            stream(&mut op, epoch, sign, MOVE_S, AFTER_S)
                .await
                .map(|()| op)
        });
        let seen = loop {
            if site.status().state == SiteState::Estop {
                break Instant::now();
            }
            anyhow::ensure!(t0.elapsed() < Duration::from_secs(2), "never e-stopped");
            std::thread::sleep(Duration::from_micros(200));
        };
        to_control.push((seen - t0).as_secs_f64() * 1e3);
        op = post.await??;
        let t1 = rx.recv_timeout(Duration::from_secs(3))?;
        to_status.push((t1 - t0).as_secs_f64() * 1e3);
        t_puts.push(t_put_wall);
        tokio::time::sleep(Duration::from_secs_f64(SETTLE_S)).await;
        let st = site.status();
        engaged.push(before_put == SiteState::Engaged);
        notes.push(format!(
            "before the put {before_put:?}; after: state {:?}, fault {:?}, faults {}, missed replies {}",
            st.state,
            st.fault.map(|f| f.code),
            st.counters.faults,
            st.counters.missed_replies
        ));
    }
    renewer.abort();
    let end = site.status();
    let alarm = site.sim().and_then(|s| s.alarm());
    drop(op);
    let _ = p.close().await;
    let _ = s.close().await;
    site.shutdown().await?;

    let cycles = read_cycles(&rec);
    let per_rep: Vec<Option<Braking>> = t_puts.iter().map(|&t| analyse(&cycles, t)).collect();
    for (k, (r, note)) in per_rep.iter().zip(&notes).enumerate() {
        match r {
            Some(x) => println!(
                "  rep {k:>2}: {:.3} m/s, (a) {:.2} ms, control {:.2} ms, (b) {:.2} ms, (c) {:.2} ms, braking {:.2} / {:.2} mm; {note}",
                x.speed_m_s,
                to_status[k],
                to_control[k],
                x.reduced_ms,
                x.rest_ms,
                x.commanded_mm,
                x.measured_mm
            ),
            None => println!(
                "  rep {k:>2}: (a) {:.2} ms, not analysed (no reduced step or no rest in the recording); {note}",
                to_status[k]
            ),
        }
    }
    // A repetition counts only if the arm was moving when the e-stop went out (engaged, at
    // >= 0.05 m/s): under load a debug build can fault on missed replies before the put.
    let keep: Vec<bool> = per_rep
        .iter()
        .zip(&engaged)
        .map(|(r, &e)| e && r.as_ref().is_some_and(|x| x.speed_m_s >= 0.05))
        .collect();
    let kept = |v: &[f64]| -> Vec<f64> {
        v.iter()
            .zip(&keep)
            .filter(|(_, k)| **k)
            .map(|(x, _)| *x)
            .collect()
    };
    let (to_status, to_control) = (kept(&to_status), kept(&to_control));
    let b: Vec<Braking> = per_rep
        .into_iter()
        .zip(&keep)
        .filter_map(|(r, k)| r.filter(|_| *k))
        .collect();
    println!(
        "e-stop: {reps} reps, {} counted (moving at the put, analysed) from {} recorded cycles; site state at end {:?}, faults {}, simulator alarm {alarm:?}",
        b.len(),
        cycles.len(),
        end.state,
        end.counters.faults,
    );
    let col = |f: fn(&Braking) -> f64| b.iter().map(f).collect::<Vec<_>>();
    let bp50 = pct(&base_relay).1;
    println!(
        "{:<58} {:>4} {:>4} {:>10} {:>10} {:>10} {:>9}",
        "measure", "unit", "n", "p50", "p99", "max", "x base p50"
    );
    row(
        "bare zenoh put P -> subscriber on site session (1 hop)",
        "ms",
        &base_psite,
        Some(bp50),
    );
    row(
        "bare zenoh P -> site session -> S, relayed (base)",
        "ms",
        &base_relay,
        Some(bp50),
    );
    row(
        "(a) e-stop put -> first status `estop` on S",
        "ms",
        &to_status,
        Some(bp50),
    );
    row(
        "e-stop put -> control loop in `estop` (status() polled)",
        "ms",
        &to_control,
        Some(bp50),
    );
    row(
        "(b) e-stop put -> first cycle with reduced step",
        "ms",
        &col(|x| x.reduced_ms),
        Some(bp50),
    );
    row(
        "(c) e-stop put -> commanded joints at rest",
        "ms",
        &col(|x| x.rest_ms),
        Some(bp50),
    );
    row(
        "braking distance, commanded tool",
        "mm",
        &col(|x| x.commanded_mm),
        None,
    );
    row(
        "braking distance, measured tool",
        "mm",
        &col(|x| x.measured_mm),
        None,
    );
    row(
        "commanded tool speed before the e-stop",
        "m/s",
        &col(|x| x.speed_m_s),
        None,
    );
    row(
        "largest dip of a pre-put step below its mean (20 steps)",
        "%",
        &col(|x| (1.0 - x.step_jitter) * 100.0),
        None,
    );
    let (_, a50, a99, _) = pct(&to_status);
    println!(
        "(a) = base {bp50:.2} ms + overhead {:.2} ms at p50; target <= 100 ms at p99 ({a99:.2} ms): {}",
        a50 - bp50,
        if a99 <= 100.0 { "met" } else { "NOT met" }
    );
    Ok(())
}

async fn shutdowns(stops: usize) -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let (mut to_return, mut to_last, mut moves, mut mm) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for r in 0..stops {
        let rec = dir.path().join(format!("stop{r}.mcap"));
        let port = free_port();
        let ep = format!("tcp/127.0.0.1:{port}");
        let site = teleop_robot_site::site::start(&site_cfg(port, &rec), BTreeMap::new()).await?;
        let wall = WallClock::now_offset();
        let mut op = ScriptedOperator::connect(&ep, CELL, "bench").await?;
        let reply = op.lease(LeaseAction::Acquire).await?;
        anyhow::ensure!(reply.granted, "lease refused: {reply:?}");
        let renewer = op.spawn_renewer();
        wait_until(&site, "lease + clock sync", |s| {
            s.clock_synced && s.lease.as_ref().is_some_and(|l| l.holder == "bench")
        });
        stream(&mut op, 1, 1.0, 0.0, MOVE_S).await?;
        // Keep streaming while the site stops.
        let streamer = tokio::spawn(async move {
            let _ = stream(&mut op, 1, 1.0, MOVE_S, 3.0).await;
            op
        });
        let moving = site.status().state;
        let t_req_wall = wall.wall_ns(mono_now_ns());
        let t0 = Instant::now();
        site.shutdown().await?;
        to_return.push(t0.elapsed().as_secs_f64() * 1e3);
        streamer.abort();
        renewer.abort();
        let cycles = read_cycles(&rec);
        let after: Vec<&Cycle> = cycles.iter().filter(|c| c.t_ns > t_req_wall).collect();
        let before = cycles.iter().rev().find(|c| c.t_ns <= t_req_wall);
        if let (Some(first), Some(last)) = (before, after.last()) {
            to_last.push((last.t_ns as f64 - t_req_wall as f64) / 1e6);
            mm.push(dist(first.commanded, last.commanded) * 1e3);
            println!(
                "stop {r}: state at the request {moving:?}; last cycle's largest commanded joint speed {:.2e} rad/s",
                last.qd_cmd_max
            );
        }
        moves.push(after.len() as f64);
    }
    println!(
        "{:<58} {:>4} {:>4} {:>10} {:>10} {:>10}",
        "controlled stop (shutdown while moving at 0.1 m/s)", "unit", "n", "p50", "p99", "max"
    );
    row(
        "shutdown() call -> return (END sent, recorder closed)",
        "ms",
        &to_return,
        None,
    );
    row(
        "shutdown() call -> last recorded cycle (END follows)",
        "ms",
        &to_last,
        None,
    );
    row("cycles (= MOVEs) after the call", "", &moves, None);
    row("braking distance, commanded tool", "mm", &mm, None);
    Ok(())
}
