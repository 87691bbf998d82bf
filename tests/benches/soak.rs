//! Soak over the WAN profile: the site and the operator as separate OS
//! processes, the operator a Zenoh client behind the fault proxy at 50 ± 20 ms one way,
//! driving the paper's eight synthetic tasks back to back (one operator process per task, so
//! every task is also a fresh session, lease and clutch epoch) for `MINUTES` (default 30).
//!
//! Every 10 s it samples the site process's RSS (`/proc/<pid>/status` VmRSS) and the site's
//! status counters (from a direct observer session). At the end it prints RSS after warm-up
//! (the first sample at ≥ 60 s) against the last and the largest, the counters, and the
//! anomalies that must be zero: faults, invalid and duplicate commands, controller alarms.
//!
//! `cargo bench -p teleop-tests --bench soak [-- MINUTES]`

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench: a panic is a failure report

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use teleop_operator::tasks::TaskName;
use teleop_protocol::decode;
use teleop_protocol::messages::{SiteState, SiteStatus};
use teleop_tests::proxy::FaultProxy;
use teleop_tests::{ChildGuard, free_port, session_to, workspace_binary};

fn rss_kib(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

async fn status(s: &zenoh::Session) -> Option<SiteStatus> {
    let sub = s.declare_subscriber("teleop/soak/site/status").await.ok()?;
    let x = tokio::time::timeout(Duration::from_secs(3), sub.recv_async())
        .await
        .ok()?
        .ok()?;
    decode(&x.payload().to_bytes()).ok()
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let minutes: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(30.0);
    let site_bin = workspace_binary("teleop-robot-site").unwrap();
    let op_bin = workspace_binary("teleop-operator").unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let site = ChildGuard(
        Command::new(&site_bin)
            .args(["run", "--sim", "--cell", "soak", "--listen", &ep])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap(),
    );
    let site_pid = site.0.id();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let proxy = FaultProxy::start(format!("127.0.0.1:{port}").parse().unwrap())
        .await
        .unwrap();
    proxy
        .ctl()
        .set_delay(Duration::from_millis(50), Duration::from_millis(20));
    let proxy_ep = proxy.endpoint();
    let obs = session_to(&ep).await.unwrap();
    println!(
        "soak: {minutes} min; site pid {site_pid}; operator via {} (50 ± 20 ms); machine: {} cores; {}",
        proxy_ep,
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );

    let t0 = Instant::now();
    let end = Duration::from_secs_f64(minutes * 60.0);
    let mut samples: Vec<(f64, u64)> = vec![];
    let mut tasks_run = 0u64;
    let mut operator: Option<ChildGuard> = None;
    let mut last_status: Option<SiteStatus> = None;
    let mut states_seen = std::collections::BTreeSet::new();
    let mut next_sample = Duration::ZERO;
    while t0.elapsed() < end {
        let done = match operator.as_mut() {
            None => true,
            Some(c) => c.0.try_wait().ok().flatten().is_some(),
        };
        if done {
            let task = TaskName::ALL[(tasks_run % 8) as usize];
            operator = Some(ChildGuard(
                Command::new(&op_bin)
                    .args([
                        "--cell",
                        "soak",
                        "--mode",
                        "client",
                        "--connect",
                        &proxy_ep,
                        "--rosbridge",
                        "off",
                        "--task",
                        task.as_str(),
                        "--seed",
                        &tasks_run.to_string(),
                    ])
                    .env("RUST_LOG", "warn")
                    .stdin(Stdio::null())
                    .stdout(Stdio::null())
                    .stderr(Stdio::inherit())
                    .spawn()
                    .unwrap(),
            ));
            tasks_run += 1;
        }
        if t0.elapsed() >= next_sample {
            next_sample += Duration::from_secs(10);
            let t = t0.elapsed().as_secs_f64();
            if let Some(r) = rss_kib(site_pid) {
                samples.push((t, r));
            }
            if let Some(st) = status(&obs).await {
                states_seen.insert(format!("{:?}", st.state));
                if st.state == SiteState::Fault {
                    println!("t={t:.0}s FAULT: {st:?}");
                }
                last_status = Some(st);
            }
            if let Some((_, r)) = samples.last() {
                println!(
                    "t={t:6.0}s rss {:.1} MiB tasks {tasks_run} {:?}",
                    *r as f64 / 1024.0,
                    last_status.as_ref().map(|s| s.counters)
                );
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    drop(operator);
    let warm = samples
        .iter()
        .find(|(t, _)| *t >= 60.0)
        .or(samples.first())
        .copied()
        .unwrap_or_default();
    let last = samples.last().copied().unwrap_or_default();
    let max = samples.iter().map(|s| s.1).max().unwrap_or_default();
    let c = last_status.as_ref().map(|s| s.counters).unwrap_or_default();
    println!(
        "RESULT soak {minutes} min: tasks {tasks_run}; site RSS after warm-up (t={:.0}s) {:.1} MiB → \
         end {:.1} MiB (growth {:+.2} MiB), max {:.1} MiB; states seen {states_seen:?}; counters {c:?}; \
         latency {:?}; speed_scale {:?}",
        warm.0,
        warm.1 as f64 / 1024.0,
        last.1 as f64 / 1024.0,
        (last.1 as f64 - warm.1 as f64) / 1024.0,
        max as f64 / 1024.0,
        last_status.as_ref().and_then(|s| s.latency_ms),
        last_status.as_ref().map(|s| s.speed_scale),
    );
    println!(
        "RESULT anomalies: faults {} invalid {} duplicate {} unauthorized {} (must be 0)",
        c.faults, c.invalid, c.duplicate, c.unauthorized
    );
    drop(site);
}
