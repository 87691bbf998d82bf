//! End-to-end: a real site (embedded simulator over real UDP, real Zenoh) driven by scripted
//! operators in other Zenoh sessions. Multicast off, explicit loopback endpoints.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_protocol::{decode, encode};
use teleop_robot_site::config::SiteConfig;
use teleop_tests::{ScriptedOperator, free_port, session_to};

fn site_cfg(port: u16, record: Option<std::path::PathBuf>) -> SiteConfig {
    let mut cfg = SiteConfig::defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    cfg.record = record;
    cfg
}

/// Collects every status and event sample.
struct Watch {
    statuses: Arc<Mutex<Vec<SiteStatus>>>,
    events: Arc<Mutex<Vec<SiteEvent>>>,
    ee: Arc<Mutex<Option<EePose>>>,
    js: Arc<Mutex<Option<serde_json::Value>>>,
    wrench: Arc<Mutex<Option<serde_json::Value>>>,
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Watch {
    async fn start(s: &zenoh::Session, cell: &str) -> Watch {
        let statuses = Arc::new(Mutex::new(Vec::new()));
        let events = Arc::new(Mutex::new(Vec::new()));
        let ee = Arc::new(Mutex::new(None));
        let js = Arc::new(Mutex::new(None));
        let wrench = Arc::new(Mutex::new(None));
        let (a, b, c, d, e) = (
            statuses.clone(),
            events.clone(),
            ee.clone(),
            js.clone(),
            wrench.clone(),
        );
        let subs = vec![
            s.declare_subscriber(format!("teleop/{cell}/site/status"))
                .callback(move |x| {
                    a.lock()
                        .unwrap()
                        .push(decode(&x.payload().to_bytes()).unwrap())
                })
                .await
                .unwrap(),
            s.declare_subscriber(format!("teleop/{cell}/site/events"))
                .callback(move |x| {
                    b.lock()
                        .unwrap()
                        .push(decode(&x.payload().to_bytes()).unwrap())
                })
                .await
                .unwrap(),
            s.declare_subscriber(format!("teleop/{cell}/site/ee_pose"))
                .callback(move |x| {
                    *c.lock().unwrap() = Some(decode(&x.payload().to_bytes()).unwrap())
                })
                .await
                .unwrap(),
            s.declare_subscriber(format!("teleop/{cell}/site/joint_states"))
                .callback(move |x| {
                    *d.lock().unwrap() = Some(decode(&x.payload().to_bytes()).unwrap())
                })
                .await
                .unwrap(),
            s.declare_subscriber(format!("teleop/{cell}/site/wrench"))
                .callback(move |x| {
                    *e.lock().unwrap() = Some(decode(&x.payload().to_bytes()).unwrap())
                })
                .await
                .unwrap(),
        ];
        Watch {
            statuses,
            events,
            ee,
            js,
            wrench,
            _subs: subs,
        }
    }

    fn last_status(&self) -> Option<SiteStatus> {
        self.statuses.lock().unwrap().last().cloned()
    }

    fn states(&self) -> Vec<SiteState> {
        let mut v: Vec<SiteState> = Vec::new();
        for s in self.statuses.lock().unwrap().iter() {
            if v.last() != Some(&s.state) {
                v.push(s.state);
            }
        }
        v
    }

    fn measured(&self) -> [f64; 3] {
        self.ee.lock().unwrap().as_ref().unwrap().measured.p
    }

    async fn wait_for(&self, what: &str, mut f: impl FnMut(&Watch) -> bool) {
        for _ in 0..200 {
            if f(self) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("timed out waiting for {what}; states {:?}", self.states());
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn scripted_operator_moves_the_arm_and_the_site_reports_every_state() {
    let port = free_port();
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("e2e.mcap");
    let site = teleop_robot_site::site::start(&site_cfg(port, Some(rec.clone())), BTreeMap::new())
        .await
        .expect("site starts");
    let ep = format!("tcp/127.0.0.1:{port}");
    let observer = session_to(&ep).await.unwrap();
    let w = Watch::start(&observer, "cell1").await;
    w.wait_for("first status and pose", |w| {
        w.last_status().is_some() && w.ee.lock().unwrap().is_some()
    })
    .await;
    assert_eq!(w.last_status().unwrap().state, SiteState::Idle);
    let start = w.measured();

    // Contract fields of the feedback keys.
    let js = w.js.lock().unwrap().clone().unwrap();
    for f in ["t_ns", "seq", "name", "position", "velocity"] {
        assert!(js.get(f).is_some(), "joint_states lacks {f}");
    }
    assert_eq!(js["name"][0], "j1");
    let wr = w.wrench.lock().unwrap().clone().unwrap();
    assert_eq!(wr["frame"], "tool");
    assert!(wr["force"].as_array().unwrap().len() == 3);

    // An independent client (Python eclipse-zenoh) sees every site key with the contract fields.
    let ep2 = ep.clone();
    let py = tokio::task::spawn_blocking(move || {
        teleop_tests::run_python("zenoh_observer.py", &[&ep2, "2.0"])
    })
    .await
    .unwrap()
    .unwrap();
    assert!(py["errors"].as_array().unwrap().is_empty(), "{py}");
    assert!(
        py["keys"]["teleop/cell1/site/joint_states"]
            .as_u64()
            .unwrap()
            > 50,
        "{py}"
    );

    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    let r = alice.lease(LeaseAction::Acquire).await.unwrap();
    assert!(r.granted, "{r:?}");
    let renewer = alice.spawn_renewer();
    // Let the clock sync see the operator.
    tokio::time::sleep(Duration::from_millis(600)).await;

    // A second operator cannot take the lease, and its commands never move the arm.
    let mut bob = ScriptedOperator::connect(&ep, "cell1", "bob")
        .await
        .unwrap();
    let rb = bob.lease(LeaseAction::Acquire).await.unwrap();
    assert!(!rb.granted);
    assert_eq!(rb.holder.as_deref(), Some("alice"));
    for _ in 0..20 {
        bob.send(
            1,
            true,
            Delta {
                p: [0.1, 0.0, 0.0],
                r: [0.0; 3],
            },
            None,
        )
        .await
        .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    // Invalid payloads: bad JSON, overflow to infinity, oversize, wrong op in the body.
    alice.send_raw(b"{not json").await.unwrap();
    alice
        .send_raw(br#"{"op":"alice","seq":999999,"t_ns":1,"epoch":1,"engaged":true,"delta":{"p":[1e999,0,0],"r":[0,0,0]}}"#)
        .await
        .unwrap();
    alice.send_raw(&vec![b' '; 70 * 1024]).await.unwrap();
    let spoof = DeltaCommand {
        op: "mallory".into(),
        seq: 1,
        t_ns: 1,
        epoch: 1,
        engaged: true,
        delta: Delta::default(),
        gripper: None,
    };
    alice.send_raw(&encode(&spoof).unwrap()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(400)).await;
    let s = w.last_status().unwrap();
    assert_eq!(s.counters.unauthorized, 20, "{:?}", s.counters);
    assert_eq!(s.counters.invalid, 4, "{:?}", s.counters);
    assert_eq!(s.state, SiteState::Idle);
    assert!(
        dist(w.measured(), start) < 1e-4,
        "bob or invalid input moved the arm"
    );

    // Alice drives +5 cm in x over ~1.5 s, then holds still, then clutches out.
    let goal = [start[0] + 0.05, start[1], start[2]];
    for k in 0..=135 {
        let s = (k as f64 / 135.0).min(1.0);
        let sm = s * s * (3.0 - 2.0 * s);
        alice
            .send(
                1,
                true,
                Delta {
                    p: [0.05 * sm, 0.0, 0.0],
                    r: [0.0; 3],
                },
                Some(0.0),
            )
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    for _ in 0..120 {
        alice
            .send(
                1,
                true,
                Delta {
                    p: [0.05, 0.0, 0.0],
                    r: [0.0; 3],
                },
                Some(1.0),
            )
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    let reached = w.measured();
    assert!(
        dist(reached, goal) < 0.004,
        "arm at {reached:?}, goal {goal:?} (start {start:?})"
    );
    // A replayed (old) sequence number is dropped as a duplicate.
    let before = w.last_status().unwrap().counters.duplicate;
    let old = DeltaCommand {
        op: "alice".into(),
        seq: 3,
        t_ns: teleop_protocol::time::unix_now_ns(),
        epoch: 1,
        engaged: true,
        delta: Delta {
            p: [0.2, 0.0, 0.0],
            r: [0.0; 3],
        },
        gripper: None,
    };
    alice.send_raw(&encode(&old).unwrap()).await.unwrap();
    for _ in 0..5 {
        alice
            .send(
                1,
                false,
                Delta {
                    p: [0.05, 0.0, 0.0],
                    r: [0.0; 3],
                },
                Some(1.0),
            )
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    w.wait_for("stopped after clutch-out", |w| {
        w.last_status()
            .is_some_and(|s| s.state == SiteState::Stopped)
    })
    .await;
    let s = w.last_status().unwrap();
    assert!(s.counters.duplicate > before, "{:?}", s.counters);
    assert!(dist(w.measured(), goal) < 0.006, "moved after clutch-out");
    let states = w.states();
    let pos = |st| states.iter().position(|x| *x == st);
    let (i, e, h, st) = (
        pos(SiteState::Idle).unwrap(),
        pos(SiteState::Engaged).expect("engaged seen"),
        pos(SiteState::Holding).expect("holding seen"),
        pos(SiteState::Stopped).unwrap(),
    );
    assert!(i < e && e < h && h < st, "{states:?}");
    assert!(s.clock_synced, "clock sync with the operator");
    assert!(s.latency_ms.is_some());
    assert_eq!(
        site.sim().unwrap().alarm(),
        None,
        "the simulator never alarmed"
    );

    // An observer's e-stop stops the arm and revokes the lease.
    let estop = EStop {
        source: "observer".into(),
        reason: "test".into(),
        t_ns: teleop_protocol::time::unix_now_ns(),
    };
    observer
        .put("teleop/cell1/estop", encode(&estop).unwrap())
        .await
        .unwrap();
    w.wait_for("estop state", |w| {
        w.last_status()
            .is_some_and(|s| s.state == SiteState::Estop && s.lease.is_none())
    })
    .await;
    let r = alice.lease(LeaseAction::Renew).await.unwrap();
    assert!(!r.granted, "lease revoked by the e-stop");
    assert!(
        w.events
            .lock()
            .unwrap()
            .iter()
            .any(|e| e.kind == EventKind::Estop)
    );

    renewer.abort();
    let written = site.shutdown().await.unwrap();
    assert!(written > 1000, "recorded {written} messages");
    // The recording opens and holds the DESIGN §9 channels.
    let bytes = std::fs::read(&rec).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let topics: Vec<_> = summary.channels.values().map(|c| c.topic.clone()).collect();
    for t in [
        "/site/target",
        "/site/measured",
        "/site/commanded",
        "/operator/cmd",
        "/site/rejects",
    ] {
        assert!(topics.iter().any(|x| x == t), "missing {t}");
    }
}
