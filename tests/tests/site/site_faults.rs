//! Controller faults through the live site: an alarm in the simulator becomes `fault` with an
//! event; a reset over Zenoh clears it, the arm re-seeds from its encoders, and a new clutch epoch
//! drives it again without a jump.
//!
//! Stopping the process is a hold (docs/CONTRACT.md §6.1): with the arm moving at 0.1 m/s, SIGTERM
//! to a `teleop-robot-site` process (against the simulator's core) and `RunningSite::shutdown`
//! (against a controller that only records packets) brake the joint command to rest before END,
//! asserted on every packet the controller received.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use teleop_protocol::decode;
use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_robot_site::config::{ControllerChoice, SiteConfig};
use teleop_robot_site::kinematics::Chain;
use teleop_robot_site::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet, Payload};
use teleop_robot_site::melfa::realtime::{RtPolicy, enter_realtime};
use teleop_robot_site::melfa::sim::server::SIM_CYCLE_PRIORITY;
use teleop_robot_site::melfa::sim::{SimConfig, SimCore};
use teleop_tests::{ChildGuard, ScriptedOperator, free_port, session_to, workspace_binary};

/// One test at a time: each runs a site, a controller and an operator in real time, and the
/// stop-at-speed tests judge the MOVEs' timing-free shape, which a starved (non-real-time)
/// control thread bends when four of them share two cores (seen in full runs: a step 1.5× the
/// step at speed right after the stop request).
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn alarm_faults_the_site_and_reset_resumes_without_a_jump() {
    let _serial = SERIAL.lock().await;
    let (site, ep) = teleop_tests::start_site().await.unwrap();
    let obs = session_to(&ep).await.unwrap();
    teleop_tests::wait_state(&obs, "cell1", SiteState::Idle)
        .await
        .unwrap();
    let events = obs
        .declare_subscriber("teleop/cell1/site/events")
        .await
        .unwrap();

    // The controller raises an alarm: its program stops answering.
    site.sim()
        .unwrap()
        .with_core(|c| c.inject_alarm(9999, "test alarm"));
    let st = teleop_tests::wait_state(&obs, "cell1", SiteState::Fault)
        .await
        .unwrap();
    assert!(st.fault.is_some(), "{st:?}");
    assert!(!st.controller.connected);
    let mut saw_fault_event = false;
    while let Ok(Some(e)) = events.try_recv() {
        let e: SiteEvent = decode(&e.payload().to_bytes()).unwrap();
        saw_fault_event |= e.kind == EventKind::Fault;
    }
    assert!(saw_fault_event, "a fault event was published");

    // Commands are ignored in fault.
    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renew = alice.spawn_renewer();
    let before = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();

    // Reset over Zenoh: R3 RSTALRM + restart, re-handshake, re-seed from the encoders.
    let r = obs
        .get("teleop/cell1/site/reset?source=test")
        .await
        .unwrap();
    let reply = r.recv_async().await.unwrap();
    let body: serde_json::Value =
        serde_json::from_slice(&reply.result().unwrap().payload().to_bytes()).unwrap();
    assert_eq!(body["accepted"], true);
    teleop_tests::wait_state(&obs, "cell1", SiteState::Idle)
        .await
        .unwrap();
    assert_eq!(site.sim().unwrap().alarm(), None, "alarm cleared");
    let at_reset = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();
    let d = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    assert!(d(before, at_reset) < 1e-3, "no motion across the reset");

    // A new epoch drives the arm again.
    for k in 0..=180 {
        let s = (k as f64 / 120.0).min(1.0);
        alice
            .send(
                1,
                true,
                Delta {
                    p: [0.0, 0.02 * s, 0.0],
                    r: [0.0; 3],
                },
                None,
            )
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    let after = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();
    assert!(
        (after[1] - at_reset[1] - 0.02).abs() < 0.004,
        "{at_reset:?} → {after:?}"
    );
    assert_eq!(site.sim().unwrap().alarm(), None);
    renew.abort();
    site.shutdown().await.unwrap();
}

/// How a [`FakeController`] answers.
enum Answer {
    /// The simulator's core: its Mxt filter, servo lag and alarms (speed / acceleration exceed).
    Sim(Box<SimCore>),
    /// Record only: a reply with FB_JOINT = the joints last commanded (NULL: the start pose).
    Echo([f64; 6]),
}

/// One packet the controller received.
#[derive(Debug, Clone, Copy)]
struct Received {
    command: Command,
    q_rad: [f64; 6],
    /// The driver's packet counter (one per packet it builds).
    c_count: u32,
    /// The controller cycle it arrived in (the fake controller's own count).
    cycle: u64,
}

/// A controller on loopback UDP that records every packet it receives and answers NULL and
/// MOVE as the protocol requires (END gets no reply), at its own 3.5 ms cycle, the newest
/// datagram of each cycle (the driver is paced by these replies).
struct FakeController {
    addr: SocketAddr,
    log: Arc<Mutex<Vec<Received>>>,
    alarm: Arc<Mutex<Option<String>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FakeController {
    fn start(mut answer: Answer) -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(5)))
            .unwrap();
        let addr = sock.local_addr().unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let alarm = Arc::new(Mutex::new(None));
        let stop = Arc::new(AtomicBool::new(false));
        let (l, a, st) = (log.clone(), alarm.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("fake-controller".into())
            .spawn(move || {
                // It stands for hardware, as the simulator's cycle thread does: real-time where
                // the test may (root), so a busy test machine does not make it skip cycles.
                let _ = enter_realtime("fake-controller", RtPolicy::Auto, SIM_CYCLE_PRIORITY);
                // A controller keeps its own cycle (docs/reference/melfa.md §1.2, docs/CONTRACT.md
                // §6.4): it answers the newest datagram received since its previous cycle, at the
                // cycle.
                const CYCLE: Duration = Duration::from_micros(3_500);
                let t0 = Instant::now();
                let mut next = t0 + CYCLE;
                let mut buf = [0u8; 512];
                let mut tx = [0u8; PACKET_LEN];
                let mut newest: Option<([u8; 512], usize, SocketAddr)> = None;
                let mut cycle = 0u64;
                while !st.load(Ordering::Relaxed) {
                    let now = Instant::now();
                    if now < next {
                        let wait = (next - now).max(Duration::from_micros(50));
                        let _ = sock.set_read_timeout(Some(wait));
                        if let Ok((n, from)) = sock.recv_from(&mut buf)
                            && let Ok(p) = packet::decode(&buf[..n])
                        {
                            l.lock().unwrap().push(Received {
                                command: p.command,
                                q_rad: p.dat.joint6_rad(),
                                c_count: p.c_count,
                                cycle,
                            });
                            if let Answer::Sim(core) = &mut answer {
                                core.receive(&buf[..n], t0.elapsed().as_nanos() as u64);
                            }
                            newest = Some((buf, n, from));
                        }
                        continue;
                    }
                    next += CYCLE;
                    cycle += 1;
                    let t_ns = t0.elapsed().as_nanos() as u64;
                    let reply = match &mut answer {
                        Answer::Sim(core) => {
                            let r = core.cycle(t_ns);
                            if let Some(al) = core.alarm() {
                                *a.lock().unwrap() = Some(al.to_string());
                            }
                            r.map(|r| (r, newest.take().map(|x| x.2)))
                        }
                        Answer::Echo(q) => newest.take().and_then(|(b, n, from)| {
                            let p = packet::decode(&b[..n]).ok()?;
                            if p.command == Command::Move {
                                *q = p.dat.joint6_rad();
                            }
                            (p.command != Command::End).then(|| {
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
                                (tx, Some(from))
                            })
                        }),
                    };
                    if let Some((r, Some(to))) = reply {
                        let _ = sock.send_to(&r, to);
                    }
                }
            })
            .unwrap();
        Self {
            addr,
            log,
            alarm,
            stop,
            thread: Some(thread),
        }
    }

    fn packets(&self) -> Vec<Received> {
        self.log.lock().unwrap().clone()
    }
}

impl Drop for FakeController {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The largest per-joint step between consecutive MOVEs (rad) and the tool speed (m/s) they
/// imply at the 3.5 ms cycle.
fn steps(moves: &[Received], chain: &Chain) -> Vec<(f64, f64)> {
    moves
        .windows(2)
        .map(|w| {
            let joint = (0..6)
                .map(|i| (w[1].q_rad[i] - w[0].q_rad[i]).abs())
                .fold(0.0, f64::max);
            let a = chain.fk_tool(&w[0].q_rad).translation.vector;
            let b = chain.fk_tool(&w[1].q_rad).translation.vector;
            (joint, (b - a).norm() / 0.0035)
        })
        .collect()
}

/// Drives the arm along +y until the tool moves at 0.1 m/s (judged from the MOVEs the
/// controller received), then `stop`s the site while the operator is still commanding; asserts
/// on every packet: the joint steps decay to rest before END, END is last, the stop is bounded.
async fn stop_at_speed_brakes_before_end<F, Fut>(
    ctl: &FakeController,
    ep: &str,
    site_tasks: &str,
    stop: F,
) where
    F: FnOnce() -> Fut,
    Fut: std::future::Future<Output = Option<bool>>,
{
    let chain = Chain::rv5as().unwrap();
    let mut alice = ScriptedOperator::connect(ep, "cell1", "alice")
        .await
        .unwrap();
    let t0 = Instant::now();
    loop {
        if alice
            .lease(LeaseAction::Acquire)
            .await
            .is_ok_and(|r| r.granted)
        {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(20), "no lease");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let renew = alice.spawn_renewer();
    // Let the site sync the operator's clock before the epoch starts.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let v_m_s = 0.1;
    let sender = tokio::spawn(async move {
        let t0 = Instant::now();
        loop {
            let y = v_m_s * t0.elapsed().as_secs_f64();
            let d = Delta {
                p: [0.0, y.min(0.3), 0.0],
                r: [0.0; 3],
            };
            if alice.send(1, true, d, None).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
    // At a steady speed: the last 40 MOVEs all at 0.1 m/s ± 20 % and within 0.025 m/s of each
    // other (the smooth filter has finished accelerating; it ripples ± 0.008 m/s following
    // 100 Hz targets).
    let t0 = Instant::now();
    let at_stop = loop {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "never reached 0.1 m/s; alarm {:?}",
            ctl.alarm.lock().unwrap()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
        let moves: Vec<Received> = ctl
            .packets()
            .into_iter()
            .filter(|p| p.command == Command::Move)
            .collect();
        if moves.len() < 40 {
            continue;
        }
        let s = steps(&moves[moves.len() - 41..], &chain);
        let (lo, hi) = s.iter().fold((f64::MAX, 0.0f64), |(lo, hi), (_, v)| {
            (lo.min(*v), hi.max(*v))
        });
        if (lo - v_m_s).abs() < 0.2 * v_m_s && (hi - v_m_s).abs() < 0.2 * v_m_s && hi - lo < 0.025 {
            break ctl.packets().len();
        }
    };
    // Whether the site's control thread runs real-time (SCHED_FIFO), read before the stop.
    let control_realtime =
        thread_sched(site_tasks, "site-control").is_some_and(|(policy, _)| policy == SCHED_FIFO);
    eprintln!("stop at speed: control thread real-time: {control_realtime}");
    // `Some(true)`: the site counted every step of the stop on time and every send on its
    // cycle, so each set-point reached the controller once; `None`: it cannot tell.
    let on_time = stop().await;
    sender.abort();
    renew.abort();

    let pk = ctl.packets();
    assert_eq!(
        pk.last().map(|p| p.command),
        Some(Command::End),
        "END comes last"
    );
    assert_eq!(
        pk.iter().filter(|p| p.command == Command::End).count(),
        1,
        "one END"
    );
    let moves: Vec<Received> = pk
        .iter()
        .copied()
        .filter(|p| p.command == Command::Move)
        .collect();
    let before = pk[..at_stop]
        .iter()
        .filter(|p| p.command == Command::Move)
        .count();
    let s = steps(&moves, &chain);
    let at_speed = s[before - 21..before - 1]
        .iter()
        .map(|(j, _)| *j)
        .fold(0.0, f64::max);
    let after: Vec<f64> = s[before - 1..].iter().map(|(j, _)| *j).collect();
    // Packets the driver built per recorded step (1 unless one never reached the controller).
    let counts: Vec<u32> = moves[before - 1..]
        .windows(2)
        .map(|w| w[1].c_count.wrapping_sub(w[0].c_count))
        .collect();
    let last = *after.last().unwrap();
    eprintln!(
        "stop at speed: step at speed {at_speed:.3e} rad ({:.3} m/s); {} MOVEs after the stop \
         request, the last {last:.3e} rad ({:.2} % of the step at speed); steps: {:?}",
        s[before - 2].1,
        after.len(),
        100.0 * last / at_speed,
        after.iter().map(|v| format!("{v:.2e}")).collect::<Vec<_>>()
    );
    assert!(
        last < 0.01 * at_speed,
        "END at {:.0} % of the step at speed",
        100.0 * last / at_speed
    );
    // Monotone non-increasing: within 1 % of the step at speed (f32 rounding) once the
    // pipeline's jerk-limited brake has ramped in (`brake_ramp_s`, plus the cycles until the
    // request is seen), never above the speed at the request.
    //
    // While it ramps in, a control thread with normal scheduling may miss a cycle on a busy
    // machine: the driver's shaper then coasts one cycle and catches the next set-point up
    // within its own per-joint acceleration bound, which makes one or two steps up to ≈ 1.7 ×
    // the step at speed (seen in CI and in 5 of 6 runs beside two busy loops; 0 of 12 alone).
    // Where the control thread runs real-time (SCHED_FIFO, `controller.realtime = "auto"` where
    // the process may) and the site counted no late step and no late send over the run (on a
    // machine shared with other real-time work either can still happen), the controller
    // receives the pipeline's set-points one per cycle, as the safety layer let them out: each
    // joint's step changes by at most its acceleration cap (`acc_frac` of the URDF's, far below
    // the shaper's 2 ×) from one MOVE to the next, in that window too. A catch-up step (the
    // set-point of a late cycle) fails here.
    let ramp_s = SiteConfig::defaults()
        .unwrap()
        .pipeline
        .watchdog
        .brake_ramp_s;
    let onset = (ramp_s / 0.0035).ceil() as usize + 3;
    // One MOVE in each controller cycle of that window (counted on the controller's cycle): a
    // send that came a cycle late shows as a cycle without one and a cycle with two.
    let window_cycles: Vec<u64> = moves[before - 2..]
        .iter()
        .take(onset + 3)
        .map(|m| m.cycle)
        .collect();
    let one_per_cycle = window_cycles.windows(2).all(|w| w[1] == w[0] + 1);
    eprintln!(
        "stop at speed: control steps on time (as the site counted them): {on_time:?}; one MOVE \
         per controller cycle in the onset: {one_per_cycle} ({window_cycles:?})"
    );
    if control_realtime && on_time == Some(true) && one_per_cycle {
        let acc_frac = SiteConfig::defaults().unwrap().pipeline.safety.acc_frac;
        let cap_rad = chain
            .limits()
            .max_acc_rad_s2
            .map(|a| acc_frac * a * 0.0035 * 0.0035);
        let q: Vec<[f64; 6]> = moves[before - 2..].iter().map(|m| m.q_rad).collect();
        for (k, w) in q.windows(3).take(onset).enumerate() {
            for i in 0..6 {
                let change = (w[2][i] - w[1][i]) - (w[1][i] - w[0][i]);
                assert!(
                    change.abs() <= 1.02 * cap_rad[i] + 1e-6,
                    "J{} step changed by {change:.2e} rad at step {k} of the brake's onset, \
                     beyond the safety layer's {:.2e}, with a real-time control thread: \
                     {after:?}, packets per step {counts:?}",
                    i + 1,
                    cap_rad[i]
                );
            }
        }
    }
    // … and in that window the arm goes no farther than it would have at the speed it had, plus
    // the two steps a catch-up may bring (a brake that went on accelerating fails here).
    let window = &after[..after.len().min(onset)];
    let travel: f64 = window.iter().sum();
    assert!(
        travel <= (window.len() as f64 + 2.0) * at_speed,
        "{travel:.2e} rad in the first {} steps, at speed {at_speed:.2e} per step: {after:?}",
        window.len()
    );
    // Judged against the larger of the two previous steps: when the control thread is late the
    // shaper may also stop for one cycle at the standing set-point rather than pass it (a held
    // step), and the next set-point resumes the decay; re-accelerating past the speed before the
    // held step still fails.
    for (k, w) in after.windows(3).enumerate().skip(onset) {
        assert!(
            w[2] <= w[0].max(w[1]) + 0.01 * at_speed,
            "step {} grew {:.2e}, {:.2e} → {:.2e}: {after:?}, packets per step {counts:?}",
            k + 2,
            w[0],
            w[1],
            w[2]
        );
    }
    assert!(
        after.iter().skip(onset).all(|v| *v <= 1.1 * at_speed),
        "accelerated while stopping: {after:?}"
    );
    // Bounded: 2 s at 3.5 ms is 572 cycles; a jerk-limited brake from 0.1 m/s needs far fewer.
    assert!(after.len() <= 600, "{} MOVEs after the stop", after.len());
    assert!(after.len() >= 5, "braked, not stopped dead");
    assert_eq!(*ctl.alarm.lock().unwrap(), None, "no controller alarm");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sigterm_at_speed_brakes_to_rest_before_end_against_the_simulator() {
    let _serial = SERIAL.lock().await;
    let bin = workspace_binary("teleop-robot-site").unwrap();
    let ctl = FakeController::start(Answer::Sim(Box::new(
        SimCore::new(SimConfig::default()).unwrap(),
    )));
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let child = std::process::Command::new(&bin)
        .args(["--robot", &ctl.addr.to_string(), "--listen", &ep])
        .env("RUST_LOG", "info")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .unwrap();
    let mut child = ChildGuard(child);
    let pid = child.0.id().to_string();
    let tasks = format!("/proc/{pid}/task");
    stop_at_speed_brakes_before_end(&ctl, &ep, &tasks, move || async move {
        let st = std::process::Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap();
        assert!(st.success());
        let t0 = Instant::now();
        loop {
            if let Some(code) = child.0.try_wait().unwrap() {
                assert!(code.success(), "exit {code:?}");
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(15),
                "no exit after SIGTERM"
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        // Another process: its late steps are not counted here.
        None
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn shutdown_at_speed_brakes_to_rest_before_end_against_a_recording_controller() {
    let _serial = SERIAL.lock().await;
    // The start pose of the simulator (home), reported by a controller that only records.
    let home = SimCore::new(SimConfig::default()).unwrap().joints();
    let ctl = FakeController::start(Answer::Echo(home));
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![ep.clone()];
    cfg.zenoh.multicast = false;
    cfg.controller.kind = ControllerChoice::Melfa;
    cfg.controller.robot = Some(ctl.addr);
    let site = teleop_robot_site::site::start(&cfg, Default::default())
        .await
        .unwrap();
    // No F/T monitor configured: force monitoring is off, and says so.
    let obs = session_to(&ep).await.unwrap();
    let st = teleop_tests::site_status(&obs, "cell1").await.unwrap();
    assert!(!st.force_monitoring, "{st:?}");
    stop_at_speed_brakes_before_end(&ctl, &ep, "/proc/self/task", move || async move {
        let late_before = site.step_margins().0;
        let report = site.shutdown_report().await.unwrap();
        Some(report.late_steps == late_before)
    })
    .await;
}

/// An F/T monitor on loopback UDP: answers each request with one 24-byte sample (six f32, N
/// and N·m, all zero: free space) until `silent` is set.
struct FtMonitor {
    addr: SocketAddr,
    silent: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl FtMonitor {
    fn start() -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(5)))
            .unwrap();
        let addr = sock.local_addr().unwrap();
        let silent = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let (si, st) = (silent.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("ft-monitor".into())
            .spawn(move || {
                let mut buf = [0u8; 64];
                while !st.load(Ordering::Relaxed) {
                    if let Ok((_, from)) = sock.recv_from(&mut buf)
                        && !si.load(Ordering::Relaxed)
                    {
                        let _ = sock.send_to(&[0u8; 24], from);
                    }
                }
            })
            .unwrap();
        Self {
            addr,
            silent,
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for FtMonitor {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_stale_wrench_while_engaged_holds_with_wrench_stale() {
    let _serial = SERIAL.lock().await;
    let home = SimCore::new(SimConfig::default()).unwrap().joints();
    let ctl = FakeController::start(Answer::Echo(home));
    let ft = FtMonitor::start();
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![ep.clone()];
    cfg.zenoh.multicast = false;
    cfg.controller.kind = ControllerChoice::Melfa;
    cfg.controller.robot = Some(ctl.addr);
    cfg.controller.ft_monitor = Some(ft.addr);
    let site = teleop_robot_site::site::start(&cfg, Default::default())
        .await
        .unwrap();
    let obs = session_to(&ep).await.unwrap();
    let mut st = teleop_tests::site_status(&obs, "cell1").await.unwrap();
    for _ in 0..20 {
        if st.force_monitoring {
            break;
        }
        st = teleop_tests::site_status(&obs, "cell1").await.unwrap();
    }
    assert!(st.force_monitoring, "a live F/T monitor: {st:?}");
    let events = obs
        .declare_subscriber("teleop/cell1/site/events")
        .await
        .unwrap();

    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renew = alice.spawn_renewer();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let silent = ft.silent.clone();
    let sender = tokio::spawn(async move {
        for k in 0..2000u64 {
            let d = Delta {
                p: [0.0, 0.00001 * k as f64, 0.0],
                r: [0.0; 3],
            };
            if alice.send(1, true, d, None).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    });
    teleop_tests::wait_state(&obs, "cell1", SiteState::Engaged)
        .await
        .unwrap();
    // The F/T monitor goes quiet while the operator keeps driving.
    silent.store(true, Ordering::Relaxed);
    let hold = loop {
        let e = tokio::time::timeout(Duration::from_secs(5), events.recv_async())
            .await
            .expect("a wrench_stale hold within 5 s")
            .unwrap();
        let e: SiteEvent = decode(&e.payload().to_bytes()).unwrap();
        if e.code == "wrench_stale" {
            break e;
        }
        assert_ne!(e.state, SiteState::Fault, "{e:?}");
    };
    assert_eq!(hold.kind, EventKind::Watchdog, "{hold:?}");
    assert_eq!(hold.state, SiteState::Holding, "{hold:?}");
    let st = teleop_tests::site_status(&obs, "cell1").await.unwrap();
    assert!(!st.force_monitoring, "blind: {st:?}");
    assert_ne!(st.state, SiteState::Engaged, "{st:?}");
    sender.abort();
    renew.abort();
    site.shutdown().await.unwrap();
}

/// `sched_setscheduler`'s policy number of SCHED_FIFO.
const SCHED_FIFO: u32 = 1;

/// `(policy, rt_priority)` of the thread named `name` among `tasks` (a process's task
/// directory, `/proc/self/task` or `/proc/PID/task`), from its `stat` (fields 40 and 41; the
/// name field, in parentheses, may hold spaces).
fn thread_sched(tasks: &str, name: &str) -> Option<(u32, u32)> {
    // A thread may exit while this walks the list: skip what can no longer be read.
    for task in std::fs::read_dir(tasks).ok()?.flatten() {
        let dir = task.path();
        let Ok(comm) = std::fs::read_to_string(dir.join("comm")) else {
            continue;
        };
        if comm.trim() != name {
            continue;
        }
        let Ok(stat) = std::fs::read_to_string(dir.join("stat")) else {
            continue;
        };
        let rest = &stat[stat.rfind(')')? + 2..];
        // `rest` starts at field 3 (state): field n is index n − 3.
        let f: Vec<&str> = rest.split_whitespace().collect();
        return Some((f.get(38)?.parse().ok()?, f.get(37)?.parse().ok()?));
    }
    None
}

/// The control thread asks for SCHED_FIFO one priority below the driver's under
/// `controller.realtime = "auto"` (with normal scheduling, a shutdown's own work makes the step
/// late right at the brake's start). Where this process may not have SCHED_FIFO (a
/// probe thread is refused), it runs normally instead.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_control_thread_runs_real_time_one_below_the_driver_where_allowed() {
    let _serial = SERIAL.lock().await;
    let allowed = std::thread::Builder::new()
        .name("rt-probe".into())
        .spawn(|| enter_realtime("rt-probe", RtPolicy::Auto, 1).fifo)
        .unwrap()
        .join()
        .unwrap();
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![ep];
    cfg.zenoh.multicast = false;
    let site = teleop_robot_site::site::start(&cfg, Default::default())
        .await
        .unwrap();
    // The thread asks as its first step: give it a moment to have started.
    let t0 = Instant::now();
    let control = loop {
        let found = thread_sched("/proc/self/task", "site-control");
        if let Some(c) = found
            && (!allowed || c.0 != 0)
        {
            break c;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "site-control: {found:?}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    site.shutdown().await.unwrap();
    // The site's driver runs at the driver config's default priority (80).
    let driver_priority =
        teleop_robot_site::melfa::driver::DriverConfig::new("127.0.0.1:10000".parse().unwrap())
            .rt_priority as u32;
    if allowed {
        assert_eq!(control, (SCHED_FIFO, driver_priority - 1));
    } else {
        assert_eq!(control.0, 0, "normal scheduling when refused: {control:?}");
    }
}
