//! A hostile client floods the site at 10 kHz while the lease holder drives the arm.
//!
//! Mallory (no lease, her own Zenoh session) publishes 30 000 messages, paced at 10 000 per
//! second, on her command key, in equal thirds: valid `DeltaCommand`s (→ `unauthorized`), garbage bytes
//! (→ `invalid`), and commands that claim to be Alice's (`op` ≠ key → `invalid`). Both publishers
//! use blocking congestion control so nothing is dropped on the way and every count is exact.
//!
//! Asserts: the site's counters equal what was sent, exactly; nothing of Mallory's is accepted
//! (`accepted` only grows by Alice's commands); Alice's motion arrives; the controller never
//! alarms and the site never faults. The flood's rate, Alice's commands lost to the stale gate
//! and the controller-side timing during the flood (largest gap between MOVE packets, MOVE count
//! vs cycles) are printed, not asserted: tests do not assert wall-clock timings.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::time::{Duration, Instant};

use teleop_protocol::encode;
use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_protocol::time::unix_now_ns;
use teleop_tests::{ScriptedOperator, session_to};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

/// Mallory's three kinds of message, by index.
fn hostile(i: u64) -> Vec<u8> {
    match i % 3 {
        0 => encode(&DeltaCommand {
            op: "mallory".into(),
            seq: i + 1,
            t_ns: unix_now_ns(),
            epoch: 1,
            engaged: true,
            delta: Delta {
                p: [0.0, 0.0, 0.2],
                r: [0.0; 3],
            },
            gripper: None,
            stamps: None,
        })
        .unwrap(),
        1 => format!("{{\"op\":\"mallory\",\"seq\":{i},\"junk").into_bytes(),
        _ => encode(&DeltaCommand {
            op: "alice".into(),
            seq: 1_000_000 + i,
            t_ns: unix_now_ns(),
            epoch: 99,
            engaged: true,
            delta: Delta {
                p: [0.0, 0.0, -0.2],
                r: [0.0; 3],
            },
            gripper: None,
            stamps: None,
        })
        .unwrap(),
    }
}

/// Mallory's messages: 3 s at 10 kHz where the machine keeps up.
const FLOOD_MESSAGES: u64 = 30_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_10_khz_flood_is_counted_exactly_and_never_reaches_the_driver() {
    let (site, ep) = teleop_tests::start_site().await.unwrap();
    let obs = session_to(&ep).await.unwrap();
    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renew = alice.spawn_renewer();
    let start = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();
    let before = teleop_tests::site_status(&obs, "cell1")
        .await
        .unwrap()
        .counters;
    let sim = site.sim().unwrap();
    let moves_before = sim.stats().moves;

    // Mallory: her own session and a reliable, blocking publisher.
    let mallory = session_to(&ep).await.unwrap();
    let publisher = mallory
        .declare_publisher("teleop/cell1/operator/mallory/cmd")
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    let flood = std::thread::Builder::new()
        .name("mallory".into())
        .spawn(move || {
            let t0 = Instant::now();
            let mut sent = 0u64;
            // 10 kHz: every 200 µs, catch up to one message per elapsed 100 µs.
            while sent < FLOOD_MESSAGES {
                let due = ((t0.elapsed().as_micros() / 100) as u64).min(FLOOD_MESSAGES);
                while sent < due {
                    publisher.put(hostile(sent)).wait().unwrap();
                    sent += 1;
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            (sent, t0.elapsed())
        })
        .unwrap();

    // Alice, meanwhile, moves 3 cm in y at 90 Hz, then holds the goal until the arm is there.
    let t_flood = Instant::now();
    let mut alice_sent = 0u64;
    let mut k = 0u64;
    while !flood.is_finished() || k < 200 {
        let s = (k as f64 / 180.0).min(1.0);
        alice
            .send(
                1,
                true,
                Delta {
                    p: [0.0, 0.03 * s, 0.0],
                    r: [0.0; 3],
                },
                None,
            )
            .await
            .unwrap();
        alice_sent += 1;
        k += 1;
        tokio::time::sleep(Duration::from_millis(11)).await;
        assert!(
            t_flood.elapsed() < Duration::from_secs(30),
            "flood never ended"
        );
    }
    let (mallory_sent, flood_time) = flood.join().unwrap();
    let moves_during = sim.stats().moves - moves_before;
    let elapsed = t_flood.elapsed();
    let st = loop {
        // Settle: all of Mallory's messages counted (reliable, so they all arrive).
        let st = teleop_tests::site_status(&obs, "cell1").await.unwrap();
        let got = (st.counters.unauthorized - before.unauthorized)
            + (st.counters.invalid - before.invalid);
        if got >= mallory_sent || t_flood.elapsed() > Duration::from_secs(20) {
            break st;
        }
    };
    let after = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();
    let c = st.counters;
    let stats = sim.stats();
    eprintln!(
        "mallory sent {mallory_sent} in {flood_time:?} ({:.0} Hz); alice sent {alice_sent}; \
         counters {c:?}; simulator: {moves_during} MOVEs in {elapsed:?} ({:.0} % of cycles), \
         largest MOVE gap {:.2} ms, alarms {}",
        mallory_sent as f64 / flood_time.as_secs_f64(),
        100.0 * moves_during as f64 / (elapsed.as_secs_f64() / 0.0035),
        stats.max_move_gap_ns as f64 * 1e-6,
        stats.alarms
    );
    assert_eq!(mallory_sent, FLOOD_MESSAGES);

    // Exact accounting.
    let third = |r: u64| (0..mallory_sent).filter(|i| i % 3 == r).count() as u64;
    assert_eq!(
        c.unauthorized - before.unauthorized,
        third(0),
        "valid but unauthorized"
    );
    assert_eq!(
        c.invalid - before.invalid,
        third(1) + third(2),
        "garbage + op mismatch"
    );
    // Only Alice's commands were accepted (at most one per command she sent; those the flood
    // delayed past the stale gate are counted there, not accepted). Her motion arriving, below,
    // is what says the flood did not starve her.
    let accepted = c.accepted - before.accepted;
    assert!(
        accepted <= alice_sent,
        "accepted {accepted} of alice's {alice_sent}"
    );
    eprintln!(
        "alice: {accepted} of {alice_sent} accepted, {} stale",
        c.stale - before.stale
    );

    // Alice's motion arrived; Mallory's (±20 cm in z) did not.
    assert!(
        (after[1] - start[1] - 0.03).abs() < 0.004,
        "{start:?} → {after:?}"
    );
    assert!(
        (after[2] - start[2]).abs() < 0.004,
        "z moved: {start:?} → {after:?}"
    );
    // Alice stopped sending before the status was read: engaged or (watchdog) holding, never
    // a fault.
    assert!(
        matches!(st.state, SiteState::Engaged | SiteState::Holding),
        "{st:?}"
    );
    assert_eq!(c.faults, before.faults, "{st:?}");
    assert_eq!(stats.alarms, 0, "controller alarm during the flood");
    assert_eq!(sim.alarm(), None);
    renew.abort();
    site.shutdown().await.unwrap();
}
