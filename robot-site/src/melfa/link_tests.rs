//! Driver ↔ simulator over real UDP on 127.0.0.1 (ephemeral ports): handshake, streaming, END,
//! alarms reported with code and message, link loss, malformed datagrams, reset and resume, and
//! the no-catch-up invariant after a driver-side stall. No wall-clock timing is asserted; waits
//! are bounded polls that fail the test only if the condition never happens.

use super::driver::{Driver, DriverConfig, DriverEvent, DriverHandle, JointCommand, LinkState};
use super::packet::{self, PACKET_LEN};
use super::sim::{
    NetFaults, ProgramState, SimConfig, SimCore, SimHandle, SimServer, SimServerConfig, codes,
};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

/// Poll `f` every millisecond until it returns `Some`, or panic after `limit`.
fn wait_for<T>(what: &str, limit: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(t0.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn start_pair(
    sim_cfg: impl FnOnce(&mut SimServerConfig),
    drv_cfg: impl FnOnce(&mut DriverConfig),
) -> (SimHandle, DriverHandle) {
    let mut sc = SimServerConfig::loopback_ephemeral();
    sim_cfg(&mut sc);
    let sim = SimServer::spawn(sc).unwrap();
    let mut dc = DriverConfig::new(sim.local_addr());
    dc.r3_addr = sim.r3_addr();
    dc.ft_addr = sim.ft_addr();
    drv_cfg(&mut dc);
    let drv = Driver::start(dc).unwrap();
    (sim, drv)
}

fn wait_event(drv: &DriverHandle, want: impl Fn(&DriverEvent) -> bool) -> DriverEvent {
    wait_for("driver event", Duration::from_secs(5), || {
        while let Some(e) = drv.pop_event() {
            if want(&e) {
                return Some(e);
            }
        }
        None
    })
}

#[test]
fn handshake_stream_2000_cycles_and_end() {
    // Generous link-loss threshold and no acceleration check: this test is about streaming,
    // and must not fail because a loaded machine paused the test's producer thread (its
    // set-point then jumps, the driver clamps the step, and the velocity step would trip the
    // simulator's acceleration limit — correctly, but that is another test's subject).
    let (sim, drv) = start_pair(
        |s| s.sim.acc_limit_rad_s2 = None,
        |d| d.link_lost_after = 400,
    );
    let q0 = drv.initial_q_rad();
    let sim_q0 = sim.joints();
    for i in 0..6 {
        assert!(
            (q0[i] - sim_q0[i]).abs() < 1e-5,
            "seeded from encoder feedback"
        );
    }
    let start_sent = drv.counters().sent;
    let mut seq = 0;
    // A slow sine on every joint, published from "outside" at ~1 kHz.
    let t0 = Instant::now();
    while drv.counters().sent < start_sent + 2000 {
        let t = t0.elapsed().as_secs_f64();
        seq += 1;
        let q = std::array::from_fn(|i| q0[i] + 0.05 * (std::f64::consts::PI * t).sin());
        drv.set_command(JointCommand {
            q_rad: q,
            hand_out: Some(0x02),
            seq,
        });
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "streaming stalled: {:?} {:?} alarm {:?}",
            drv.link_state(),
            drv.counters(),
            sim.alarm()
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(sim.alarm(), None);
    assert_eq!(drv.link_state(), LinkState::Streaming);
    let c = drv.counters();
    assert!(c.received >= c.sent * 9 / 10, "{c:?}");
    assert_eq!(c.malformed, 0);
    let fb = wait_for("feedback", Duration::from_secs(2), || drv.latest_feedback());
    assert!(fb.pose.is_some() && fb.q_filtered_rad.is_some() && fb.current_pct.is_some());
    // Encoder tracks the command within the servo lag (0.05 rad amplitude).
    for i in 0..6 {
        assert!(
            (fb.q_rad[i] - fb.q_sent_rad[i]).abs() < 0.03,
            "J{} {fb:?}",
            i + 1
        );
    }
    assert_eq!(fb.io_window, 0x02, "hand output read back");
    assert_eq!(sim.with_core(|c| c.outputs(900)), 0x02);
    let wrench = wait_for("wrench", Duration::from_secs(2), || {
        drv.latest_feedback()?.wrench_tool
    });
    assert!(
        wrench.iter().all(|v| v.is_finite() && v.abs() < 1.0),
        "free space: noise only"
    );
    let period = drv.period_stats();
    assert!(period.count >= 1999, "{period:?}");
    assert!(period.p50_ns <= period.p99_ns && period.p99_ns <= period.max_ns.max(1));
    let stats = sim.stats();
    assert!(stats.moves >= 1900, "{stats:?}");
    drv.shutdown().unwrap();
    assert_eq!(sim.stats().ends, 1, "END sent on shutdown");
    assert_eq!(sim.state(), ProgramState::Ended);
}

#[test]
fn speed_exceed_is_reported_with_code_and_message_then_reset_and_resume() {
    let (sim, drv) = start_pair(|_| {}, |d| d.clamp_steps = false);
    let q0 = drv.initial_q_rad();
    let mut q = q0;
    q[0] += 1.2 * 2.16421 * 0.0035; // 20 % above J1's limit in one cycle
    drv.set_command(JointCommand {
        q_rad: q,
        hand_out: Some(0),
        seq: 1,
    });
    let ev = wait_event(&drv, |e| matches!(e, DriverEvent::Alarm(_)));
    let DriverEvent::Alarm(alarm) = ev else {
        unreachable!()
    };
    assert_eq!(alarm.code, codes::JOINT_SPEED_EXCEEDED);
    assert!(
        alarm.message.contains("J1") && alarm.message.contains("speed"),
        "{alarm:?}"
    );
    assert_eq!(drv.link_state(), LinkState::Lost);
    assert_eq!(sim.state(), ProgramState::Alarm);
    // The alarm stopped the arm where it was.
    let held = sim.joints();
    assert!((held[0] - q0[0]).abs() < 1e-3);

    // Reset over R3, repeat the handshake, resume with a fresh command.
    drv.reset_controller().unwrap();
    assert_eq!(sim.state(), ProgramState::Running);
    drv.reconnect();
    wait_event(&drv, |e| *e == DriverEvent::LinkRestored);
    assert_eq!(drv.link_state(), LinkState::Streaming);
    // The stale seq 1 is not resumed; a new small step is (unclamped: 10 µrad in one cycle is
    // 0.3 rad/s² through the 10 ms filter, far below the simulator's acceleration alarm).
    let mut q = sim.joints();
    q[0] += 1e-5;
    drv.set_command(JointCommand {
        q_rad: q,
        hand_out: Some(0),
        seq: 2,
    });
    wait_for("resumed motion", Duration::from_secs(5), || {
        ((sim.with_core(|c| c.commanded())[0] - q[0]).abs() < 1e-6).then_some(())
    });
    assert_eq!(sim.alarm(), None);
    let before = drv.counters().received;
    wait_for("replies after resume", Duration::from_secs(5), || {
        (drv.counters().received > before + 20).then_some(())
    });
}

#[test]
fn link_loss_is_detected_and_the_handshake_recovers_it() {
    let (sim, drv) = start_pair(|_| {}, |_| {});
    wait_for("streaming", Duration::from_secs(5), || {
        (drv.counters().received > 10).then_some(())
    });
    sim.set_faults(NetFaults {
        silent: true,
        ..NetFaults::default()
    });
    let ev = wait_event(&drv, |e| matches!(e, DriverEvent::LinkLost { .. }));
    assert_eq!(ev, DriverEvent::LinkLost { missed_cycles: 20 });
    assert_eq!(drv.link_state(), LinkState::Lost);
    // No controller alarm: the R3 query finds none, so no Alarm event follows.
    assert!(std::iter::from_fn(|| drv.pop_event()).all(|e| !matches!(e, DriverEvent::Alarm(_))));
    // While lost, nothing is streamed.
    let sent = drv.counters().sent;
    std::thread::sleep(Duration::from_millis(30));
    assert_eq!(drv.counters().sent, sent);

    // Reconnect while still silent fails; after the link is back it succeeds.
    drv.reconnect();
    wait_event(&drv, |e| matches!(e, DriverEvent::ReconnectFailed { .. }));
    sim.set_faults(NetFaults::default());
    drv.reconnect();
    wait_event(&drv, |e| *e == DriverEvent::LinkRestored);
    let received = drv.counters().received;
    wait_for("replies after recovery", Duration::from_secs(5), || {
        (drv.counters().received > received + 20).then_some(())
    });
    assert_eq!(drv.counters().link_losses, 1);
}

#[test]
fn malformed_datagrams_are_ignored_on_both_sides() {
    // Simulator side: garbage from a second socket gets no reply and changes nothing.
    let (sim, drv) = start_pair(|s| s.allowed_peer_ip = None, |_| {});
    let junk = UdpSocket::bind("127.0.0.1:0").unwrap();
    junk.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    for len in [0usize, 10, 195, 197, 1000] {
        junk.send_to(&vec![0x5Au8; len], sim.local_addr()).unwrap();
    }
    let mut bad = [0u8; PACKET_LEN];
    packet::encode(&packet::Packet::null(), &mut bad);
    bad[0] = 9; // unknown Command
    junk.send_to(&bad, sim.local_addr()).unwrap();
    wait_for("malformed counted", Duration::from_secs(5), || {
        (sim.stats().malformed >= 5).then_some(())
    });
    let mut buf = [0u8; 512];
    assert!(junk.recv_from(&mut buf).is_err(), "no reply to garbage");
    assert_eq!(sim.alarm(), None);
    let r = drv.counters().received;
    wait_for("driver unaffected", Duration::from_secs(5), || {
        (drv.counters().received > r + 10).then_some(())
    });
    drop(drv);

    // Driver side: a fake controller that answers every other datagram with garbage.
    let fake = UdpSocket::bind("127.0.0.1:0").unwrap();
    fake.set_read_timeout(Some(Duration::from_millis(5)))
        .unwrap();
    let fake_addr = fake.local_addr().unwrap();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let peer = std::thread::Builder::new()
        .name("fake-controller".into())
        .spawn(move || {
            let mut core = SimCore::new(SimConfig::default()).unwrap();
            let t0 = Instant::now();
            let mut buf = [0u8; 512];
            let mut k = 0u64;
            while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
                let Ok((n, from)) = fake.recv_from(&mut buf) else {
                    continue;
                };
                let now = t0.elapsed().as_nanos() as u64;
                let Some(reply) = core.handle(&buf[..n], now) else {
                    continue;
                };
                k += 1;
                // The handshake (first datagram) gets a valid reply; then alternate.
                if k == 1 || k.is_multiple_of(2) {
                    fake.send_to(&reply, from).unwrap();
                } else {
                    let mut garbage = reply;
                    garbage[0] = 0x77;
                    fake.send_to(&garbage, from).unwrap();
                    fake.send_to(&reply[..100], from).unwrap();
                }
            }
        })
        .unwrap();
    let mut dc = DriverConfig::new(fake_addr);
    dc.r3_addr = None;
    dc.link_lost_after = 400;
    let drv = Driver::start(dc).unwrap();
    wait_for("garbage counted", Duration::from_secs(5), || {
        let c = drv.counters();
        (c.malformed >= 20 && c.received >= 20).then_some(())
    });
    assert_eq!(drv.link_state(), LinkState::Streaming);
    drv.shutdown().unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    peer.join().unwrap();
}

#[test]
fn a_driver_stall_never_becomes_a_catch_up_jump() {
    // Acceleration check off: this test drives J1 at the clamp speed from rest on purpose.
    let (sim, drv) = start_pair(
        |s| s.sim.acc_limit_rad_s2 = None,
        |d| d.link_lost_after = 400,
    );
    let max_step = drv.config().max_step_rad;
    let q0 = drv.initial_q_rad();
    let mut target = q0;
    target[0] += 2.0; // far away: every cycle is clamped
    drv.set_command(JointCommand {
        q_rad: target,
        hand_out: Some(0),
        seq: 1,
    });
    wait_for("motion", Duration::from_secs(5), || {
        (sim.with_core(|c| c.commanded())[0] > q0[0] + 20.0 * max_step[0]).then_some(())
    });
    let overruns = drv.counters().overruns;
    drv.inject_stall(Duration::from_millis(50));
    wait_for("stall seen", Duration::from_secs(5), || {
        (drv.counters().overruns > overruns).then_some(())
    });
    let moved_at_stall = sim.with_core(|c| c.commanded())[0];
    wait_for("motion after the stall", Duration::from_secs(5), || {
        (sim.with_core(|c| c.commanded())[0] > moved_at_stall + 20.0 * max_step[0]).then_some(())
    });
    let stats = sim.stats();
    assert!(
        stats.max_move_gap_ns >= 40_000_000,
        "the simulator saw the 50 ms gap: {stats:?}"
    );
    // f32 wire rounding of two values near 1.5 rad is below 2.5e-7 rad.
    assert!(
        stats.max_increment_rad[0] <= max_step[0] + 1e-6,
        "increment {} > clamp {}",
        stats.max_increment_rad[0],
        max_step[0]
    );
    assert_eq!(sim.alarm(), None);
    drop(drv);
}

#[test]
fn replies_are_only_sent_to_the_allowed_pc() {
    let mut sc = SimServerConfig::loopback_ephemeral();
    sc.allowed_peer_ip = Some("10.255.255.1".parse().unwrap());
    let sim = SimServer::spawn(sc).unwrap();
    let mut dc = DriverConfig::new(sim.local_addr());
    dc.r3_addr = None;
    dc.handshake_retries = 3;
    dc.handshake_timeout = Duration::from_millis(5);
    assert!(Driver::start(dc).is_err());
    assert!(sim.counters().rejected_peer >= 3);
    assert_eq!(sim.counters().replies_sent, 0);
}

#[test]
fn mxt_timeout_alarm_reaches_the_driver() {
    let (sim, drv) = start_pair(|s| s.sim.mxttout_ms = 40, |_| {});
    wait_for("streaming", Duration::from_secs(5), || {
        (drv.counters().received > 5).then_some(())
    });
    // The driver stalls for longer than MXTTOUT: the controller times out and stops.
    drv.inject_stall(Duration::from_millis(80));
    let ev = wait_event(&drv, |e| matches!(e, DriverEvent::Alarm(_)));
    assert_eq!(ev, DriverEvent::Alarm(sim.alarm().unwrap()));
    assert_eq!(sim.alarm().map(|a| a.code), Some(codes::MXT_TIMEOUT));
}

#[test]
fn reordered_and_dropped_replies_are_survived() {
    let (sim, drv) = start_pair(
        |s| {
            s.faults = NetFaults {
                drop_probability: 0.2,
                reorder: true,
                jitter: Duration::from_micros(500),
                seed: 3,
                ..NetFaults::default()
            }
        },
        |d| d.link_lost_after = 400,
    );
    let r = drv.counters().received;
    wait_for("replies", Duration::from_secs(10), || {
        (drv.counters().received > r + 100).then_some(())
    });
    let c = drv.counters();
    assert!(c.missed > 0, "drops are visible as missed cycles: {c:?}");
    assert!(sim.counters().dropped_by_fault > 0);
    assert_eq!(drv.link_state(), LinkState::Streaming);
}

#[test]
fn the_gripper_state_survives_connecting() {
    // A hand closed before the PC connects stays closed while the driver holds.
    let mut sc = SimServerConfig::loopback_ephemeral();
    sc.sim.mxttout_ms = -1;
    let sim = SimServer::spawn(sc).unwrap();
    sim.with_core(|c| {
        let mut p = packet::Packet::null();
        p.send_io_type = packet::IoType::Out;
        p.bit_top = 900;
        p.bit_mask = 0xFFFF;
        p.io_data = 0x0002;
        let mut buf = [0u8; PACKET_LEN];
        packet::encode(&p, &mut buf);
        c.handle(&buf, c.time_ns().unwrap_or(0));
    });
    assert_eq!(sim.with_core(|c| c.outputs(900)), 0x0002);
    let mut dc = DriverConfig::new(sim.local_addr());
    dc.r3_addr = None;
    let drv = Driver::start(dc).unwrap();
    let r = drv.counters().received;
    wait_for("streaming", Duration::from_secs(5), || {
        (drv.counters().received > r + 20).then_some(())
    });
    assert_eq!(sim.with_core(|c| c.outputs(900)), 0x0002);
    assert!(sim.stats().moves > 10);
}

// A producer (the site's control thread) missing cycles mid-motion is coasted through by the
// shaper without an alarm: `driver::cycle_tests::a_producer_gap_mid_motion_is_coasted_through_and_
// unshaped_it_alarms`, on an injected clock. Its real-UDP twin here could only be told apart from
// a starved test machine by retrying, and failed CI runs for three sessions.

/// One datagram a [`RecordingController`] received.
#[derive(Debug, Clone, Copy)]
struct Recorded {
    command: packet::Command,
    q_rad: [f64; 6],
    answered: bool,
}

/// A controller that only answers as the protocol requires and records every packet: it runs
/// its own 3.5 ms cycle (docs/reference/melfa.md §1.2) and, at each cycle, answers the newest NULL
/// or MOVE received since the previous one with FB_JOINT (the joints last commanded, as a
/// perfect servo would report them) and the request's `CCount`, until `silent` is set; END gets
/// no reply.
struct RecordingController {
    addr: std::net::SocketAddr,
    log: std::sync::Arc<std::sync::Mutex<Vec<Recorded>>>,
    silent: std::sync::Arc<std::sync::atomic::AtomicBool>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl RecordingController {
    fn start(q0: [f64; 6]) -> Self {
        use std::sync::atomic::{AtomicBool, Ordering};
        use std::sync::{Arc, Mutex};
        const CYCLE: Duration = Duration::from_micros(3_500);
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = sock.local_addr().unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let silent = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let (l, si, st) = (log.clone(), silent.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("recording-controller".into())
            .spawn(move || {
                let mut q = q0;
                let mut buf = [0u8; 512];
                let mut tx = [0u8; PACKET_LEN];
                let mut newest: Option<(packet::Packet, std::net::SocketAddr)> = None;
                let t0 = Instant::now();
                let mut k = 1u32;
                while !st.load(Ordering::Relaxed) {
                    let tick = t0 + CYCLE * k;
                    let now = Instant::now();
                    if now < tick {
                        let wait = (tick - now).max(Duration::from_micros(50));
                        sock.set_read_timeout(Some(wait)).unwrap();
                        if let Ok((n, from)) = sock.recv_from(&mut buf)
                            && let Ok(p) = packet::decode(&buf[..n])
                        {
                            if p.command == packet::Command::Move {
                                q = p.dat.joint6_rad();
                            }
                            let answered =
                                p.command != packet::Command::End && !si.load(Ordering::Relaxed);
                            l.lock().unwrap().push(Recorded {
                                command: p.command,
                                q_rad: q,
                                answered,
                            });
                            newest = Some((p, from));
                        }
                        continue;
                    }
                    k += 1;
                    // The cycle: answer the newest datagram of the window, if any.
                    let Some((p, from)) = newest.take() else {
                        continue;
                    };
                    if p.command == packet::Command::End || si.load(Ordering::Relaxed) {
                        continue;
                    }
                    let j: [f32; 8] =
                        std::array::from_fn(|i| if i < 6 { q[i] as f32 } else { 0.0 });
                    let reply = packet::Packet {
                        command: p.command,
                        recv_type: packet::DataType::FbJoint,
                        dat: packet::Payload::from_joint(&j),
                        c_count: p.c_count,
                        ..packet::Packet::null()
                    };
                    packet::encode(&reply, &mut tx);
                    let _ = sock.send_to(&tx, from);
                }
            })
            .unwrap();
        Self {
            addr,
            log,
            silent,
            stop,
            thread: Some(thread),
        }
    }

    fn packets(&self) -> Vec<Recorded> {
        self.log.lock().unwrap().clone()
    }
}

impl Drop for RecordingController {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[test]
fn when_replies_stop_the_driver_sends_a_decaying_ramp_not_the_set_point_at_speed() {
    // J1 cruising at 1.2 rad/s: its coast at the driver's 12 rad/s² takes ~29 cycles, longer
    // than the 20-cycle link-loss window, so the coast must also outlast the LinkLost event.
    let q0 = [0.3, 0.2, 1.4, 0.0, 1.0, 0.0];
    let ctl = RecordingController::start(q0);
    let mut dc = DriverConfig::new(ctl.addr);
    dc.r3_addr = None;
    let drv = Driver::start(dc).unwrap();
    let dt_s = drv.config().cycle.as_secs_f64();
    let limits = drv.config().max_acc_rad_s2;
    let a_dstep = limits[0] * dt_s * dt_s;
    let v_rad_s = 1.2;
    let cruise_step = v_rad_s * dt_s;
    // The producer keeps publishing at speed after the silence, as a control loop running on
    // stale feedback would: the driver must stop following it.
    let mut seen = 0;
    let mut k: u64 = 0;
    let mut silenced_at = None;
    let t0 = Instant::now();
    loop {
        assert!(t0.elapsed() < Duration::from_secs(30), "never finished");
        if silenced_at.is_some() && drv.link_state() == LinkState::Lost {
            break;
        }
        let last = drv.last_send_mono_ns();
        if last == seen {
            std::thread::sleep(Duration::from_micros(200));
            continue;
        }
        seen = last;
        k += 1;
        let t = k as f64 * dt_s;
        let t_acc = v_rad_s / 5.0;
        let s = if t < t_acc {
            0.5 * 5.0 * t * t
        } else {
            0.5 * 5.0 * t_acc * t_acc + v_rad_s * (t - t_acc)
        };
        let mut q = q0;
        q[0] += s;
        drv.set_command(JointCommand {
            q_rad: q,
            hand_out: Some(0),
            seq: k,
        });
        if k == 200 {
            ctl.silent.store(true, std::sync::atomic::Ordering::Relaxed);
            silenced_at = Some(k);
        }
    }
    wait_event(&drv, |e| matches!(e, DriverEvent::LinkLost { .. }));
    // The coast may still be finishing after the event: wait until nothing more is sent.
    let mut n = 0;
    wait_for("streaming to end", Duration::from_secs(5), || {
        std::thread::sleep(Duration::from_millis(50));
        let m = ctl.packets().len();
        let done = m == n;
        n = m;
        done.then_some(())
    });
    let pk = ctl.packets();
    let moves: Vec<&Recorded> = pk
        .iter()
        .filter(|p| p.command == packet::Command::Move)
        .collect();
    let first_silent = moves.iter().position(|p| !p.answered).unwrap();
    let steps: Vec<f64> = moves
        .windows(2)
        .map(|w| w[1].q_rad[0] - w[0].q_rad[0])
        .collect();
    let after = &steps[first_silent - 1..];
    eprintln!(
        "link loss: steps from the first unanswered MOVE on (J1, rad): {:?}",
        after.iter().map(|s| format!("{s:.2e}")).collect::<Vec<_>>()
    );
    // At speed when the replies stopped (the cruise, unless a loaded machine delayed the
    // producer: then the shaper was catching up, still well above half the cruise).
    let coast_from = drv.config().coast_after_missed as usize;
    let at_speed = after[..=coast_from].iter().copied().fold(0.0, f64::max);
    assert!(
        at_speed > 0.5 * cruise_step,
        "at speed when the replies stopped: {at_speed} vs {cruise_step}"
    );
    // Until the coast begins the set-point is still followed (within the acceleration bound);
    // from then on: monotone non-increasing, never by more than the bound, down to rest.
    for (k, w) in after.windows(2).enumerate() {
        let grow = if k < coast_from { a_dstep } else { 0.0 };
        assert!(w[1] <= w[0] + grow + 1e-6, "step {k} grew: {after:?}");
        assert!(
            w[0] - w[1] <= a_dstep + 1e-6,
            "faster than the bound: {after:?}"
        );
        assert!(w[1] >= -1e-6, "a return trip: {after:?}");
    }
    let last = *after.last().unwrap();
    assert!(
        last.abs() < 0.01 * at_speed,
        "the last MOVE is still at {:.0} % of the step at speed: {after:?}",
        100.0 * last / at_speed
    );
    // The ramp was really sent (not silence): at least the cycles the decay needs.
    let decay_cycles = (at_speed / a_dstep).floor() as usize;
    assert!(
        after.len() >= decay_cycles,
        "{} MOVEs after the silence, the decay needs {decay_cycles}",
        after.len()
    );
    // Bounded: the coast ends, then the driver stops streaming.
    assert!(
        after.len() <= 20 + decay_cycles + 4,
        "{} MOVEs after the silence",
        after.len()
    );
    drop(drv);
}

#[test]
fn the_driver_measures_the_simulators_period_and_flags_a_mismatch() {
    // 32/9 ms (docs/reference/melfa.md §1.2: possibly the real CR800 value) against the configured
    // 3.5 ms: measured, no mismatch. 3.7 ms (our choice: 5.7 % off, a controller whose period
    // was misconfigured) against 3.5 ms: flagged. The estimator's accuracy is checked on the
    // injected clock, where the reply times are known (`driver::cycle_tests`: gaps, bursts and
    // jitter, and the 64/9 ms controller); over real UDP it is printed.
    for (sim_cycle_ns, mismatch) in [(3_555_556u64, false), (3_700_000, true)] {
        let (_sim, drv) = start_pair(
            |s| s.sim.cycle = Duration::from_nanos(sim_cycle_ns),
            |d| d.link_lost_after = 400,
        );
        let ms = wait_for("a period estimate", Duration::from_secs(10), || {
            drv.cycle_ms_measured()
        });
        eprintln!("measured {ms} ms for a {sim_cycle_ns} ns simulator");
        assert_eq!(drv.cycle_mismatch(), mismatch, "{ms} ms");
    }
}
