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
    let mut cfg = teleop_tests::site_defaults().unwrap();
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
    let mut cfg = site_cfg(port, Some(rec.clone()));
    // A small pattern camera: the one binary payload among the site's keys, for the observer.
    cfg.cameras =
        teleop_robot_site::camera::config::check_all(&[teleop_robot_site::camera::CameraConfig {
            name: "tiny".into(),
            source: "pattern".into(),
            width: 160,
            height: 120,
            fps: 5,
            ..teleop_robot_site::camera::CameraConfig::sim_default()
        }])
        .unwrap();
    let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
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
    assert!(
        py["keys"]["teleop/cell1/site/camera/tiny"]
            .as_u64()
            .is_some_and(|n| n >= 5),
        "the camera's frames, checked as binary with a JSON attachment: {py}"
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
        stamps: None,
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
        stamps: None,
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
    // The recording opens and holds the docs/CONTRACT.md §9 channels.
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

// ---- Independent (Python eclipse-zenoh) operators at the transitions. Each runs
// tests/interop/rogue_operator.py against a site on the embedded simulator; the script
// measures the arm itself from `site/ee_pose`.

/// A site on the embedded simulator, recording to `record` if given; with its endpoint.
async fn e2e_site(
    record: Option<std::path::PathBuf>,
) -> (teleop_robot_site::site::RunningSite, String) {
    let port = free_port();
    let site = teleop_robot_site::site::start(&site_cfg(port, record), BTreeMap::new())
        .await
        .expect("site starts");
    (site, format!("tcp/127.0.0.1:{port}"))
}

/// Runs scenario `scenario` of rogue_operator.py against `ep`.
async fn rogue(ep: &str, scenario: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![ep.to_owned(), scenario.to_owned()];
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    tokio::task::spawn_blocking(move || {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        teleop_tests::run_python("rogue_operator.py", &a)
    })
    .await
    .unwrap()
    .unwrap_or_else(|e| panic!("rogue_operator.py {scenario}: {e}"))
}

fn f(v: &serde_json::Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// A leased operator that serves no clock queryable sends engaged commands
/// stamped 2 s in the past, a ramp to 30 mm. No judged age, no motion.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn python_operator_without_a_clock_moves_nothing() {
    let (site, ep) = e2e_site(None).await;
    let r = rogue(&ep, "unsynced", &[]).await;
    eprintln!("unsynced: moved {} m, states {}", r["moved_m"], r["states"]);
    assert_eq!(r["lease"]["granted"], true, "{r}");
    let st: SiteStatus = serde_json::from_value(r["status"].clone()).unwrap();
    assert!(
        !st.clock_synced,
        "the site claims a clock it never got: {st:?}"
    );
    assert!(
        f(&r["moved_m"]) < 1e-3,
        "2 s old commands of an unsynced operator moved the arm {} m",
        r["moved_m"]
    );
    assert!(
        st.counters.unsynced > 0,
        "unsynced commands not counted: {:?}",
        st.counters
    );
    let states = r["states"].as_array().unwrap();
    assert!(
        states.iter().all(|s| s != "engaged"),
        "engaged without a judged age: {states:?}"
    );
    site.shutdown().await.unwrap();
}

/// A synced operator whose epoch starts 200 mm from the origin moves nothing,
/// and the refusal is counted, announced (naming the operator) and recorded; an epoch from the
/// origin before it (the control) and after it moves the arm.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn python_operator_far_epoch_is_refused_and_a_proper_epoch_moves() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("far.mcap");
    let (site, ep) = e2e_site(Some(rec.clone())).await;
    let r = rogue(&ep, "far_epoch", &[]).await;
    eprintln!(
        "far_epoch: control moved {} m, far moved {} m, proper moved {} m, states {}, events {}",
        r["moved_control_m"], r["moved_far_m"], r["moved_proper_m"], r["states"], r["events"]
    );
    // The control first: an epoch from the origin moves the arm (~30 mm).
    assert!(
        f(&r["moved_control_m"]) > 0.02,
        "the control epoch did not move the arm: {r}"
    );
    assert!(
        f(&r["moved_far_m"]) < 1e-3,
        "an epoch starting 200 mm from its origin moved the arm {} m: {r}",
        r["moved_far_m"]
    );
    // The refusal ended only that epoch: the next one, from the origin, moves.
    assert!(
        f(&r["moved_proper_m"]) > 0.02,
        "the epoch after the refused one did not move the arm: {r}"
    );
    let st: SiteStatus = serde_json::from_value(r["status_end"].clone()).unwrap();
    assert!(
        st.counters.epoch_not_at_origin >= 1,
        "refusal not counted: {:?}",
        st.counters
    );
    let events: Vec<SiteEvent> = serde_json::from_value(r["events"].clone()).unwrap();
    assert!(
        events
            .iter()
            .any(|e| e.code == "epoch_not_at_origin" && e.op.as_deref() == Some("frank")),
        "no epoch_not_at_origin event naming frank: {events:?}"
    );
    site.shutdown().await.unwrap();
    let bytes = std::fs::read(&rec).unwrap();
    let rejects: Vec<serde_json::Value> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|m| m.channel.topic == "/site/rejects")
        .filter_map(|m| serde_json::from_slice(&m.data).ok())
        .collect();
    assert!(
        rejects
            .iter()
            .any(|j| j["code"] == "epoch_not_at_origin" && j["op"] == "frank"),
        "no epoch_not_at_origin in /site/rejects: {rejects:?}"
    );
}

/// Mallory floods her cmd key with 60 KiB payloads for 10 s while alice
/// drives. The site (a child process, so its RSS is its own) stays bounded in memory, counts
/// every flood message, and alice's driving is unaffected.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn python_flood_of_large_payloads_leaves_rss_bounded_and_the_driver_unaffected() {
    /// RSS growth allowed over the flood. A recorder queue bounded by entries alone would hold
    /// 4096 entries of any size (240 MiB of 60 KiB payloads) whenever the disk fell behind.
    /// `TELEOP_FLOOD_HZ` (default 500: 30 MB/s of incompressible payloads) sets the rate.
    const MAX_GROWTH_KIB: u64 = 48 * 1024;
    let bin = teleop_tests::workspace_binary("teleop-robot-site").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("flood.mcap");
    let log = dir.path().join("site.log");
    // The hold watchdog is not under test here: a slower one (300 ms, not 100) keeps a
    // scheduling pause of this test on a loaded machine from reading as the site's doing.
    let cfg = dir.path().join("cell.toml");
    std::fs::write(&cfg, "[pipeline.watchdog]\nhold_after_s = 0.3\n").unwrap();
    let (site, ep) = teleop_tests::spawn_site_process(
        &bin,
        &[
            "--config".as_ref(),
            cfg.as_os_str(),
            "--record".as_ref(),
            rec.as_os_str(),
        ],
        &log,
    )
    .unwrap();
    let pid = site.0.id();
    let obs = session_to(&ep).await.unwrap();
    let mut alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    let t0 = std::time::Instant::now();
    while !alice.lease(LeaseAction::Acquire).await.unwrap().granted {
        assert!(t0.elapsed() < Duration::from_secs(10), "no lease");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let renewer = alice.spawn_renewer();
    for _ in 0..100 {
        if teleop_tests::site_status(&obs, "cell1")
            .await
            .unwrap()
            .clock_synced
        {
            break;
        }
    }
    // Alice drives a slow 20 mm back-and-forth in y from her origin (period 4 s), in the
    // background, through the warm-up, the flood and the reading of the counters.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sent_count = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (stop2, count2) = (stop.clone(), sent_count.clone());
    let driver = tokio::spawn(async move {
        use std::sync::atomic::Ordering;
        let mut k = 0u64;
        // The longest pause between two of alice's sends (this test's own scheduling).
        let mut max_gap = Duration::ZERO;
        let mut last = std::time::Instant::now();
        while !stop2.load(Ordering::Relaxed) {
            max_gap = max_gap.max(last.elapsed());
            last = std::time::Instant::now();
            let t = k as f64 * 0.011;
            let y = 0.02 * (1.0 - (std::f64::consts::TAU * t / 4.0).cos()) / 2.0;
            let d = Delta {
                p: [0.0, y, 0.0],
                r: [0.0; 3],
            };
            alice.send(1, true, d, None).await.unwrap();
            k += 1;
            count2.store(k, Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(11)).await;
        }
        (alice, max_gap)
    });
    let sent_now = || sent_count.load(std::sync::atomic::Ordering::Relaxed);
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let before = teleop_tests::site_status(&obs, "cell1").await.unwrap();
    let alice_before = sent_now();
    assert_eq!(before.state, SiteState::Engaged, "{before:?}");
    let rss_before = teleop_tests::vm_rss_kib(pid).unwrap();

    let ep2 = ep.clone();
    let flood_hz = std::env::var("TELEOP_FLOOD_HZ").unwrap_or_else(|_| "500".into());
    let flood = tokio::task::spawn_blocking(move || {
        teleop_tests::run_python("rogue_operator.py", &[&ep2, "flood", "10", &flood_hz])
    });
    let mut rss_max = rss_before;
    while !flood.is_finished() {
        rss_max = rss_max.max(teleop_tests::vm_rss_kib(pid).unwrap());
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    let r = flood.await.unwrap().unwrap();
    // The counters once the last flood message has surely been handled, alice still driving.
    tokio::time::sleep(Duration::from_millis(500)).await;
    rss_max = rss_max.max(teleop_tests::vm_rss_kib(pid).unwrap());
    let alice_sent_by = sent_now();
    let after = teleop_tests::site_status(&obs, "cell1").await.unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (_alice, max_gap) = driver.await.unwrap();
    let sent = r["sent"].as_u64().unwrap();
    let growth = rss_max.saturating_sub(rss_before);
    // Commands sent between the two status samples (each status is at most 200 ms old).
    let alice_sent = alice_sent_by - alice_before;
    let accepted = after.counters.accepted - before.counters.accepted;
    eprintln!(
        "flood: {sent} × 60 KiB; site RSS {rss_before} KiB → max {rss_max} KiB (+{growth} KiB); \
         invalid +{}, unauthorized +{}, recorder_dropped {}; alice sent {alice_sent}, accepted +{accepted}, \
         longest pause between her sends {max_gap:?}; state {:?}, watchdog holds {}; recording {} MiB",
        after.counters.invalid - before.counters.invalid,
        after.counters.unauthorized - before.counters.unauthorized,
        after.counters.recorder_dropped,
        after.state,
        after.counters.watchdog_holds,
        std::fs::metadata(&rec).map_or(0, |m| m.len()) >> 20,
    );
    assert!(sent > 1000, "{r}");
    // Every flood message is counted: the JSON ones as unauthorized, the junk as invalid.
    assert_eq!(
        after.counters.unauthorized - before.counters.unauthorized,
        r["sent_json"].as_u64().unwrap(),
        "{:?}",
        after.counters
    );
    assert_eq!(
        after.counters.invalid - before.counters.invalid,
        r["sent_junk"].as_u64().unwrap(),
        "{:?}",
        after.counters
    );
    assert!(
        growth < MAX_GROWTH_KIB,
        "site RSS grew {growth} KiB under the flood ({rss_before} → {rss_max} KiB)"
    );
    // Alice is unaffected: still engaged, her commands accepted all along (no watchdog hold:
    // never `hold_after` without one of them). How many of hers the stale gate took is
    // printed above, not asserted: that share depends on the machine's load.
    assert_eq!(after.state, SiteState::Engaged, "{after:?}");
    assert_eq!(after.counters.faults, 0, "{:?}", after.counters);
    assert_eq!(after.counters.watchdog_holds, 0, "{:?}", after.counters);
    assert!(accepted > 0, "alice sent {alice_sent}, accepted {accepted}");
    renewer.abort();
    drop(site);
}

/// An e-stop while moving at 0.1 m/s: `estop` in status, the arm stops
/// within its braking distance, and nothing moves again — same epoch, new epoch, re-acquired
/// lease — until a reset requested after the e-stop (one requested just before it does not
/// count); after that reset the site is idle and a new lease and epoch move (the control).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn python_estop_while_moving_latches_until_a_reset_after_it() {
    /// Travel allowed between the e-stop's publication and rest: 0.1 m/s over the e-stop's
    /// way to the control thread, the simulator's servo lag (tens of ms) and the braking ramp.
    const MAX_BRAKING_M: f64 = 0.020;
    let (site, ep) = e2e_site(None).await;
    let r = rogue(&ep, "estop", &[]).await;
    eprintln!(
        "estop: braking {} m, moved while e-stopped {} m, control {} m, states {}",
        r["braking_m"], r["moved_while_estopped_m"], r["moved_control_m"], r["states"]
    );
    let st: SiteStatus = serde_json::from_value(r["status_estop"].clone()).unwrap();
    assert_eq!(st.state, SiteState::Estop);
    assert!(
        f(&r["braking_m"]) < MAX_BRAKING_M,
        "the arm travelled {} m after the e-stop",
        r["braking_m"]
    );
    assert!(
        f(&r["moved_while_estopped_m"]) < 1e-3,
        "the arm moved {} m while e-stopped (same epoch, new epoch or re-acquired lease)",
        r["moved_while_estopped_m"]
    );
    let st: SiteStatus = serde_json::from_value(r["status_before_reset"].clone()).unwrap();
    assert_eq!(
        st.state,
        SiteState::Estop,
        "the e-stop was cleared without a reset after it: {st:?}"
    );
    assert!(
        dist(
            serde_json::from_value(r["stopped"].clone()).unwrap(),
            serde_json::from_value(r["after_reset"].clone()).unwrap()
        ) < 1e-3,
        "the reset moved the arm"
    );
    assert!(
        f(&r["moved_control_m"]) > 0.02,
        "after the reset a new epoch does not move: {r}"
    );
    // Order: moving, e-stop, idle after the reset, engaged again.
    let states: Vec<String> = serde_json::from_value(r["states"].clone()).unwrap();
    let pos = |s: &str| states.iter().position(|x| x == s);
    let (e, x) = (pos("engaged").unwrap(), pos("estop").unwrap());
    let i = states[x..].iter().position(|s| s == "idle").unwrap() + x;
    let e2 = states[i..].iter().position(|s| s == "engaged").unwrap() + i;
    assert!(e < x && x < i && i < e2, "{states:?}");
    site.shutdown().await.unwrap();
}
