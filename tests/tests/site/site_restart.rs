//! An operator that restarts (new session, seq and epoch from 1 again) can drive the arm again:
//! the site forgets a session's counters when its liveliness token goes or it re-acquires the
//! lease.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::time::Duration;

use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_tests::{ScriptedOperator, session_to};

async fn drive(op: &mut ScriptedOperator, dy_m: f64) {
    for k in 0..=160 {
        let s = (k as f64 / 110.0).min(1.0);
        op.send(
            1,
            true,
            Delta {
                p: [0.0, dy_m * s, 0.0],
                r: [0.0; 3],
            },
            None,
        )
        .await
        .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    for _ in 0..5 {
        op.send(
            1,
            false,
            Delta {
                p: [0.0, dy_m, 0.0],
                r: [0.0; 3],
            },
            None,
        )
        .await
        .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_restarted_operator_drives_again() {
    let (site, ep) = teleop_tests::start_site().await.unwrap();
    let obs = session_to(&ep).await.unwrap();
    let p0 = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();

    let mut a1 = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(a1.lease(LeaseAction::Acquire).await.unwrap().granted);
    let r1 = a1.spawn_renewer();
    drive(&mut a1, 0.02).await;
    let p1 = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();
    assert!((p1[1] - p0[1] - 0.02).abs() < 0.004, "{p0:?} → {p1:?}");
    // The operator process dies: its session (and liveliness token) goes away.
    r1.abort();
    a1.session.close().await.unwrap();
    drop(a1);
    tokio::time::sleep(Duration::from_millis(500)).await;

    // It comes back with seq and epoch counting from 1.
    let mut a2 = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(a2.lease(LeaseAction::Acquire).await.unwrap().granted);
    let r2 = a2.spawn_renewer();
    drive(&mut a2, 0.02).await;
    let p2 = teleop_tests::measured_position(&obs, "cell1")
        .await
        .unwrap();
    assert!((p2[1] - p1[1] - 0.02).abs() < 0.004, "{p1:?} → {p2:?}");
    let st = site.status();
    assert_eq!(site.sim().unwrap().alarm(), None);
    // Until the site has synced each session's clock its commands move nothing (docs/CONTRACT.md
    // §6.2): they are counted `unsynced`, the rest `accepted`.
    assert!(
        st.counters.accepted + st.counters.unsynced > 300,
        "{:?}",
        st.counters
    );
    assert!(st.counters.accepted > 200, "{:?}", st.counters);
    r2.abort();
    site.shutdown().await.unwrap();
}
