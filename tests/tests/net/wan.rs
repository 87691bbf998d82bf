//! WAN profile (50 ± 20 ms one way, through the fault proxy's delay): teleoperation still works,
//! the site measures the latency with its own clock sync, reports `speed_scale` < 1, and the
//! simulator never alarms.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::time::Duration;

use teleop_protocol::decode;
use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_tests::proxy::FaultProxy;
use teleop_tests::{ScriptedOperator, client_session_to, free_port, session_to};

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn teleop_over_a_50ms_link_is_slower_but_safe() {
    let port = free_port();
    let mut cfg = teleop_tests::site_defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
        .await
        .unwrap();
    let proxy = FaultProxy::start(format!("127.0.0.1:{port}").parse().unwrap())
        .await
        .unwrap();
    proxy
        .ctl()
        .set_delay(Duration::from_millis(50), Duration::from_millis(20));
    let obs = session_to(&format!("tcp/127.0.0.1:{port}")).await.unwrap();
    let ee = obs
        .declare_subscriber("teleop/cell1/site/ee_pose")
        .await
        .unwrap();
    let p0 = decode::<EePose>(&ee.recv_async().await.unwrap().payload().to_bytes())
        .unwrap()
        .measured
        .p;

    let s = client_session_to(&proxy.endpoint()).await.unwrap();
    let mut op = ScriptedOperator::with_session(s, "cell1", "wan")
        .await
        .unwrap();
    assert!(op.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renew = op.spawn_renewer();
    tokio::time::sleep(Duration::from_millis(1500)).await; // clock sync samples

    for k in 0..=180 {
        let s = (k as f64 / 180.0).min(1.0);
        op.send(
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
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    // Keep holding the goal (as a hand would) until the arm arrives; slower over a WAN, but it
    // must arrive. Up to 6 s.
    drop(ee);
    let ee = obs
        .declare_subscriber("teleop/cell1/site/ee_pose")
        .await
        .unwrap();
    let mut p1 = p0;
    let mut arrived_after_s = None;
    for k in 0..540 {
        op.send(
            1,
            true,
            Delta {
                p: [0.0, 0.03, 0.0],
                r: [0.0; 3],
            },
            None,
        )
        .await
        .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
        while let Ok(Some(x)) = ee.try_recv() {
            p1 = decode::<EePose>(&x.payload().to_bytes())
                .unwrap()
                .measured
                .p;
        }
        if (p1[1] - p0[1] - 0.03).abs() < 0.003 {
            arrived_after_s = Some(k as f64 * 0.011);
            break;
        }
    }
    let st = site.status();
    assert!(arrived_after_s.is_some(), "{p0:?} → {p1:?} {st:?}");
    eprintln!(
        "WAN: arrived {:.2} s after the end of the ramp",
        arrived_after_s.unwrap_or(0.0)
    );
    assert!(st.clock_synced, "{st:?}");
    let lat = st.latency_ms.expect("latency measured");
    // At least the proxy's shortest delay (30 ms), less the clock sync's error: a floor that
    // a slow machine cannot break (it only adds delay), so no upper bound is asserted.
    assert!(lat.p50 > 25.0, "one-way latency {lat:?}");
    assert!(st.speed_scale < 1.0 && st.speed_scale >= 0.25, "{st:?}");
    assert_eq!(st.counters.stale, 0, "{:?}", st.counters);
    assert_eq!(site.sim().unwrap().alarm(), None);
    renew.abort();
    site.shutdown().await.unwrap();
}
