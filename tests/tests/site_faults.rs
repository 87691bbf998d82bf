//! Controller faults through the live site: an alarm in the simulator becomes `fault` with an
//! event; a reset over Zenoh clears it, the arm re-seeds from its encoders, and a new clutch epoch
//! drives it again without a jump.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::time::Duration;

use teleop_protocol::decode;
use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_tests::{ScriptedOperator, session_to};

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn alarm_faults_the_site_and_reset_resumes_without_a_jump() {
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
