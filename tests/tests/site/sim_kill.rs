//! The controller dies mid-motion: the simulator runs as its own OS process (`teleop-robot-site
//! sim`, real UDP and R3 ports), the site drives it as a real controller (`kind = "melfa"`), and
//! the test kills the simulator with SIGKILL while an operator is moving the arm.
//!
//! Each of three rounds asserts: the site reaches `fault` and publishes a fault event; commands
//! sent meanwhile move nothing; after the simulator is restarted and a reset is requested over
//! Zenoh, the site is `idle` again and a new clutch epoch moves the arm. The detection is
//! counted in controller cycles, not timed: each fault is `link_lost` after exactly the driver's
//! `link_lost_after` (20) consecutive cycles without a reply, and it comes after the kill. The
//! time from the kill to the fault event (on the site's clock) is printed, not asserted.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::net::SocketAddr;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use teleop_protocol::decode;
use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_protocol::time::unix_now_ns;
use teleop_robot_site::config::ControllerChoice;
use teleop_tests::{ChildGuard, ScriptedOperator, free_port, session_to, workspace_binary};

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn spawn_sim(bin: &std::path::Path, mxt: SocketAddr, r3: SocketAddr) -> ChildGuard {
    ChildGuard(
        Command::new(bin)
            .args([
                "sim",
                "--realtime",
                "off",
                "--bind",
                &mxt.to_string(),
                "--r3",
                &r3.to_string(),
            ])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn killing_the_controller_faults_the_site_and_a_restart_plus_reset_resumes() {
    let bin = workspace_binary("teleop-robot-site").unwrap();
    let mxt: SocketAddr = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
    let r3: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
    let mut sim = spawn_sim(&bin, mxt, r3);

    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![ep.clone()];
    cfg.controller.kind = ControllerChoice::Melfa;
    cfg.controller.robot = Some(mxt);
    cfg.controller.r3 = Some(r3);
    // The simulator process needs a moment to bind: the handshake (1 s of NULLs) is retried.
    let t0 = Instant::now();
    let site = loop {
        match teleop_robot_site::site::start(&cfg, Default::default()).await {
            Ok(s) => break s,
            Err(e) if t0.elapsed() < Duration::from_secs(20) => {
                eprintln!("site start: {e}; retrying");
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            Err(e) => panic!("site never started: {e}"),
        }
    };
    let obs = session_to(&ep).await.unwrap();
    teleop_tests::wait_state(&obs, "cell1", SiteState::Idle)
        .await
        .unwrap();
    let events = obs
        .declare_subscriber("teleop/cell1/site/events")
        .await
        .unwrap();
    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renew = alice.spawn_renewer();

    // The site's driver declares the link lost after this many cycles without a reply.
    let link_lost_after = teleop_robot_site::melfa::driver::DriverConfig::new(mxt).link_lost_after;
    assert_eq!(link_lost_after, 20, "the contract's link-loss count");
    let mut detections_ms = vec![];
    for round in 0..3u64 {
        let epoch = 2 * round + 1;
        // Moving: a 3 cm ramp in y, killed a third of the way in.
        let mut t_kill_ns = 0;
        for k in 0..=60 {
            let s = k as f64 / 90.0;
            alice
                .send(
                    epoch,
                    true,
                    Delta {
                        p: [0.0, 0.03 * s, 0.0],
                        r: [0.0; 3],
                    },
                    None,
                )
                .await
                .unwrap();
            if k == 30 {
                while events.try_recv().ok().flatten().is_some() {}
                t_kill_ns = unix_now_ns();
                sim.0.kill().unwrap();
                sim.0.wait().unwrap();
            }
            tokio::time::sleep(Duration::from_millis(11)).await;
        }
        let st = teleop_tests::wait_state(&obs, "cell1", SiteState::Fault)
            .await
            .unwrap();
        assert!(!st.controller.connected, "round {round}: {st:?}");
        assert!(st.fault.is_some(), "round {round}: {st:?}");
        let fault = loop {
            let e = tokio::time::timeout(Duration::from_secs(3), events.recv_async())
                .await
                .expect("a fault event")
                .unwrap();
            let e: SiteEvent = decode(&e.payload().to_bytes()).unwrap();
            if e.kind == EventKind::Fault {
                break e;
            }
        };
        let ms = (fault.t_ns as f64 - t_kill_ns as f64) * 1e-6;
        eprintln!(
            "round {round}: kill → fault event {ms:.1} ms ({})",
            fault.code
        );
        assert!(ms > 0.0, "round {round}: fault before the kill? {fault:?}");
        // Link loss within 20 cycles: the driver's own count of consecutive missed replies.
        assert_eq!(fault.code, "link_lost", "round {round}: {fault:?}");
        assert!(
            fault
                .message
                .contains(&format!("for {link_lost_after} consecutive cycles")),
            "round {round}: {fault:?}"
        );
        detections_ms.push(ms);

        // Restart the controller; until the reset, nothing moves.
        sim = spawn_sim(&bin, mxt, r3);
        tokio::time::sleep(Duration::from_millis(300)).await;
        let r = obs
            .get("teleop/cell1/site/reset?source=test")
            .timeout(Duration::from_secs(5))
            .await
            .unwrap();
        let reply = r.recv_async().await.unwrap();
        let body: serde_json::Value =
            serde_json::from_slice(&reply.result().unwrap().payload().to_bytes()).unwrap();
        assert_eq!(body["accepted"], true, "round {round}: {body}");
        let st = teleop_tests::wait_state(&obs, "cell1", SiteState::Idle)
            .await
            .unwrap();
        assert!(st.controller.connected, "round {round}: {st:?}");
        // The restarted simulator starts at its home pose: the site re-seeded there.
        let at_reset = teleop_tests::measured_position(&obs, "cell1")
            .await
            .unwrap();
        // The old epoch's commands move nothing.
        for k in 0..30 {
            alice
                .send(
                    epoch,
                    true,
                    Delta {
                        p: [0.0, 0.03 * (k as f64 / 30.0), 0.0],
                        r: [0.0; 3],
                    },
                    None,
                )
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(11)).await;
        }
        let still = teleop_tests::measured_position(&obs, "cell1")
            .await
            .unwrap();
        assert!(
            dist(at_reset, still) < 1e-3,
            "round {round}: the old epoch moved the arm after the reset: {at_reset:?} → {still:?}"
        );
        // A new clutch epoch drives it.
        for k in 0..=150 {
            let s = (k as f64 / 100.0).min(1.0);
            alice
                .send(
                    epoch + 1,
                    true,
                    Delta {
                        p: [0.0, 0.01 * s, 0.0],
                        r: [0.0; 3],
                    },
                    None,
                )
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(11)).await;
        }
        let t_arrive = Instant::now();
        loop {
            let p = teleop_tests::measured_position(&obs, "cell1")
                .await
                .unwrap();
            if (p[1] - at_reset[1] - 0.01).abs() < 0.002 {
                break;
            }
            assert!(
                t_arrive.elapsed() < Duration::from_secs(5),
                "round {round}: the new epoch did not move the arm: {at_reset:?} → {p:?}"
            );
            alice
                .send(
                    epoch + 1,
                    true,
                    Delta {
                        p: [0.0, 0.01, 0.0],
                        r: [0.0; 3],
                    },
                    None,
                )
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(11)).await;
        }
        // Clutch out before the next round.
        alice
            .send(
                epoch + 1,
                false,
                Delta {
                    p: [0.0, 0.01, 0.0],
                    r: [0.0; 3],
                },
                None,
            )
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    eprintln!("kill → fault event: {detections_ms:?} ms");
    renew.abort();
    site.shutdown().await.unwrap();
    drop(sim);
}
