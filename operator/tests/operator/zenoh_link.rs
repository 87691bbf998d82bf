//! The operator against a tiny fake robot site, two Zenoh sessions in one process over
//! `tcp/127.0.0.1:<free port>` with multicast off: clock queryable, lease acquire / renew /
//! release, command key and JSON, feedback forwarded to a WebSocket client, status link state.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use serde_json::{Value, json};
use teleop_operator::config::{Config, RawConfig};
use teleop_operator::run::{self, VrSample, VrSource};
use teleop_protocol::messages::{ClockReply, DeltaCommand, JointState, LeaseReply};
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{CellId, Keys, OperatorId, decode_valid, encode};
use tokio_tungstenite::tungstenite::Message;
use zenoh::Session;
use zenoh::bytes::Encoding;

const WAIT: Duration = Duration::from_secs(10);

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

async fn session(listen: Option<&str>, connect: Option<&str>) -> Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"peer\"").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5(
        "listen/endpoints",
        &json!(listen.map_or(vec![], |l| vec![l])).to_string(),
    )
    .unwrap();
    if let Some(ep) = connect {
        c.insert_json5("connect/endpoints", &json!([ep]).to_string())
            .unwrap();
    }
    zenoh::open(c).await.unwrap()
}

/// The hand moves 1 mm per second along x, clutch held throughout.
struct Slide;
impl VrSource for Slide {
    fn duration_s(&self) -> f64 {
        3600.0
    }
    fn sample(&self, t_s: f64) -> VrSample {
        VrSample {
            pose: Isometry3::from_parts(
                Translation3::new(0.5 + 0.001 * t_s, 0.0, 0.4),
                UnitQuaternion::identity(),
            ),
            engaged: true,
            gripper: 0.25,
        }
    }
}

/// The operator agent as `alice` on `session`, rosbridge on a free port, driven by [`Slide`].
async fn start_alice(session: &Session) -> run::OperatorHandle {
    let mut raw = RawConfig::default();
    raw.operator.id = "alice".into();
    raw.rosbridge.bind = "127.0.0.1:0".into();
    let config = Config::from_raw(raw).unwrap();
    run::start(session.clone(), &config, Some(Box::new(Slide)))
        .await
        .unwrap()
}

async fn within<T>(what: &str, f: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(WAIT, f)
        .await
        .unwrap_or_else(|_| panic!("timed out waiting for {what}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn operator_against_fake_site() {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let site = session(Some(&ep), None).await;
    let op_session = session(None, Some(&ep)).await;
    let cell = CellId::default();
    let keys = Keys::new(&cell);
    let op = OperatorId::new("alice").unwrap();

    // Fake site: liveliness, lease queryable (records the parameters), URDF queryable.
    let _alive = site
        .liveliness()
        .declare_token(keys.alive_site())
        .await
        .unwrap();
    let lease_log: Arc<Mutex<Vec<String>>> = Arc::default();
    let log = lease_log.clone();
    let _lease = site
        .declare_queryable(keys.lease())
        .callback(move |q| {
            use zenoh::Wait;
            let params = q.parameters().as_str().to_owned();
            let granted = !params.contains("action=release");
            log.lock().unwrap().push(params);
            let reply = LeaseReply {
                granted,
                holder: granted.then(|| "alice".to_owned()),
                expires_ns: Some(unix_now_ns() + 1_000_000_000),
                reason: None,
            };
            let _ = q
                .reply(q.key_expr().clone(), encode(&reply).unwrap())
                .wait();
        })
        .await
        .unwrap();
    let _urdf = site
        .declare_queryable(keys.robot_description())
        .callback(|q| {
            use zenoh::Wait;
            let _ = q
                .reply(q.key_expr().clone(), "<robot name=\"fake\"/>")
                .wait();
        })
        .await
        .unwrap();
    let cmds = site.declare_subscriber(keys.cmd_all()).await.unwrap();

    let handle = start_alice(&op_session).await;
    let ws_addr = handle.rosbridge_addr().unwrap();

    // Commands: right key, valid JSON, our id, engaged, epoch 1, increasing seq.
    let mut last_seq = 0;
    for _ in 0..5 {
        let s = within("a command", cmds.recv_async()).await.unwrap();
        assert_eq!(s.key_expr().as_str(), "teleop/cell1/operator/alice/cmd");
        assert_eq!(s.encoding(), &Encoding::APPLICATION_JSON);
        let c: DeltaCommand = decode_valid::<DeltaCommand>(&s.payload().to_bytes())
            .unwrap()
            .into_inner();
        assert_eq!(c.op, "alice");
        assert!(c.engaged);
        assert_eq!(c.epoch, 1);
        assert_eq!(c.gripper, Some(0.25));
        assert!(c.seq > last_seq);
        assert!(c.delta.p[0] >= 0.0 && c.delta.p[1] == 0.0);
        last_seq = c.seq;
    }

    // Clock queryable answers with the operator's clock (same machine: between our stamps).
    let t0 = unix_now_ns();
    let replies = op_session_clock(&site, &keys, &op).await;
    let t2 = unix_now_ns();
    assert!(
        t0 <= replies.t_ns && replies.t_ns <= t2,
        "{t0} {} {t2}",
        replies.t_ns
    );

    // Lease: acquired, then renewed.
    within("lease renewals", async {
        loop {
            let n = lease_log
                .lock()
                .unwrap()
                .iter()
                .filter(|p| p.contains("action=renew"))
                .count();
            if n >= 2 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    assert_eq!(lease_log.lock().unwrap()[0], "op=alice;action=acquire");
    assert!(handle.lease_held());

    // Feedback: a WebSocket client subscribes; the site publishes joint states and status.
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{ws_addr}"))
        .await
        .unwrap();
    for topic in ["/joint_states", "/teleop/status"] {
        ws.send(Message::text(
            json!({"op":"subscribe","topic":topic,"queue_length":1}).to_string(),
        ))
        .await
        .unwrap();
    }
    ws.send(Message::text(json!({"op":"call_service","id":"sync","service":"/rosapi/get_param","args":{"name":"robot_description"}}).to_string())).await.unwrap();
    let js = JointState {
        t_ns: 1_700_000_001_500_000_000,
        seq: 3,
        name: ["j1", "j2", "j3", "j4", "j5", "j6"]
            .map(String::from)
            .to_vec(),
        position: vec![0.0, 0.1, 0.2, 0.3, 0.4, 0.5],
        velocity: vec![0.0; 6],
    };
    let status = json!({"t_ns": 1, "state": "engaged", "filter": "smooth", "lease": {"holder": "alice", "expires_ns": 2},
        "fault": null, "latency_ms": null, "speed_scale": 1.0,
        "controller": {"kind": "sim", "cycle_ms": 3.5, "connected": true},
        "counters": {"accepted": 1, "stale": 0, "invalid": 0, "unauthorized": 0, "duplicate": 0,
                     "watchdog_holds": 0, "missed_replies": 0, "faults": 0}, "future_field": 7});
    let (mut got_js, mut got_status, mut got_urdf) = (None, None, None);
    within("forwarded feedback", async {
        while got_js.is_none() || got_status.is_none() || got_urdf.is_none() {
            // Keep publishing until the subscription has propagated.
            site.put(keys.joint_states(), encode(&js).unwrap())
                .await
                .unwrap();
            site.put(keys.status(), status.to_string()).await.unwrap();
            let Ok(Some(Ok(Message::Text(t)))) =
                tokio::time::timeout(Duration::from_millis(100), ws.next()).await
            else {
                continue;
            };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            match (v["op"].as_str(), v["topic"].as_str()) {
                (Some("publish"), Some("/joint_states")) => got_js = Some(v),
                (Some("publish"), Some("/teleop/status")) => {
                    let inner: Value =
                        serde_json::from_str(v["msg"]["data"].as_str().unwrap()).unwrap();
                    if inner["state"] == "engaged" {
                        got_status = Some(inner);
                    }
                }
                (Some("service_response"), _) => got_urdf = Some(v),
                _ => {}
            }
        }
    })
    .await;
    let m = &got_js.unwrap()["msg"];
    assert_eq!(
        m["header"]["stamp"],
        json!({"sec": 1_700_000_001u64, "nanosec": 500_000_000u64})
    );
    assert_eq!(m["name"][5], "j6");
    assert_eq!(m["position"][2], 0.2);
    let st = got_status.unwrap();
    assert_eq!(st["link"], "engaged");
    assert_eq!(st["future_field"], 7, "site fields pass through");
    let urdf = got_urdf.unwrap();
    assert_eq!(urdf["result"], true);
    assert_eq!(urdf["values"]["value"], "\"<robot name=\\\"fake\\\"/>\"");

    // A malformed site sample is dropped without disturbing the link.
    site.put(keys.joint_states(), "{\"broken\":").await.unwrap();

    // Shutdown: clutch-out commands, then a lease release.
    handle.shutdown().await.unwrap();
    let mut saw_release_cmd = false;
    while let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(500), cmds.recv_async()).await
    {
        let c = decode_valid::<DeltaCommand>(&s.payload().to_bytes()).unwrap();
        if !c.engaged {
            saw_release_cmd = true;
        }
    }
    assert!(saw_release_cmd, "no engaged=false command at shutdown");
    assert!(
        lease_log
            .lock()
            .unwrap()
            .iter()
            .any(|p| p == "op=alice;action=release")
    );
    op_session.close().await.unwrap();
    site.close().await.unwrap();
}

async fn op_session_clock(site: &Session, keys: &Keys, op: &OperatorId) -> ClockReply {
    let replies = site.get(keys.clock(op)).timeout(WAIT).await.unwrap();
    let r = within("clock reply", replies.recv_async()).await.unwrap();
    decode_valid::<ClockReply>(&r.result().unwrap().payload().to_bytes())
        .unwrap()
        .into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn estop_subcommand_path_reaches_the_site() {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let site = session(Some(&ep), None).await;
    let cell = CellId::default();
    let keys = Keys::new(&cell);
    let sub = site.declare_subscriber(keys.estop()).await.unwrap();
    let op_session = session(None, Some(&ep)).await;
    let matched = teleop_operator::link::send_estop(&op_session, &cell, "alice", "test", WAIT)
        .await
        .unwrap();
    assert!(matched);
    let s = within("e-stop", sub.recv_async()).await.unwrap();
    let e = decode_valid::<teleop_protocol::messages::EStop>(&s.payload().to_bytes()).unwrap();
    assert_eq!((e.source.as_str(), e.reason.as_str()), ("alice", "test"));
    op_session.close().await.unwrap();
    site.close().await.unwrap();
}

/// The lease lost while the clutch is held (the site refused a renewal, as after a lapse):
/// the operator clutches out at once and stays out, even after it acquires the lease again,
/// until the clutch is released — the site has ended that epoch, and the hand never let go.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_lost_lease_clutches_out_until_the_clutch_is_released() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let site = session(Some(&ep), None).await;
    let op_session = session(None, Some(&ep)).await;
    let keys = Keys::new(&CellId::default());
    let _alive = site
        .liveliness()
        .declare_token(keys.alive_site())
        .await
        .unwrap();
    let grant = Arc::new(AtomicBool::new(true));
    let g = grant.clone();
    let _lease = site
        .declare_queryable(keys.lease())
        .callback(move |q| {
            use zenoh::Wait;
            let granted = g.load(Ordering::Relaxed);
            let reply = LeaseReply {
                granted,
                holder: granted.then(|| "alice".to_owned()),
                expires_ns: granted.then(|| unix_now_ns() + 1_000_000_000),
                reason: (!granted).then(|| "lease expired".to_owned()),
            };
            let _ = q
                .reply(q.key_expr().clone(), encode(&reply).unwrap())
                .wait();
        })
        .await
        .unwrap();
    let cmds = site.declare_subscriber(keys.cmd_all()).await.unwrap();
    let handle = start_alice(&op_session).await;
    let next = || async {
        let s = within("a command", cmds.recv_async()).await.unwrap();
        decode_valid::<DeltaCommand>(&s.payload().to_bytes())
            .unwrap()
            .into_inner()
    };
    within("the lease", async {
        while !handle.lease_held() {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    let c = next().await;
    assert!(c.engaged && c.epoch == 1, "{c:?}");

    // The site refuses the next renewal: the operator lets go of the epoch.
    grant.store(false, Ordering::Relaxed);
    let t_refused = tokio::time::Instant::now();
    let released = loop {
        let c = next().await;
        if !c.engaged {
            break c;
        }
        assert_eq!(c.epoch, 1);
        assert!(
            t_refused.elapsed() < Duration::from_secs(3),
            "still engaged 3 s after the lease was refused"
        );
    };
    assert_eq!(released.epoch, 1);
    grant.store(true, Ordering::Relaxed);
    within("the lease again", async {
        while !handle.lease_held() {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    // Lease held again, the source still holds the clutch: nothing engaged for 1.5 s.
    let mut after = Vec::new();
    let t0 = tokio::time::Instant::now();
    while let Ok(Ok(s)) =
        tokio::time::timeout_at(t0 + Duration::from_millis(1500), cmds.recv_async()).await
    {
        after.push(
            decode_valid::<DeltaCommand>(&s.payload().to_bytes())
                .unwrap()
                .into_inner(),
        );
    }
    assert!(
        after.iter().all(|c| !c.engaged),
        "engaged again without a clutch-in: {:?}",
        after.iter().find(|c| c.engaged)
    );
    assert!(handle.lease_held());
    handle.shutdown().await.unwrap();
    op_session.close().await.unwrap();
    site.close().await.unwrap();
}

/// A fake site that grants every lease request, with its liveliness token; the returned
/// values must be kept alive.
async fn granting_site(
    site: &Session,
    keys: &Keys,
) -> (
    zenoh::liveliness::LivelinessToken,
    zenoh::query::Queryable<()>,
) {
    let alive = site
        .liveliness()
        .declare_token(keys.alive_site())
        .await
        .unwrap();
    let lease = site
        .declare_queryable(keys.lease())
        .callback(|q| {
            use zenoh::Wait;
            let granted = !q.parameters().as_str().contains("action=release");
            let reply = LeaseReply {
                granted,
                holder: granted.then(|| "alice".to_owned()),
                expires_ns: Some(unix_now_ns() + 1_000_000_000),
                reason: None,
            };
            let _ = q
                .reply(q.key_expr().clone(), encode(&reply).unwrap())
                .wait();
        })
        .await
        .unwrap();
    (alive, lease)
}

/// The site's `SiteEvent` refusing `op`'s epoch (docs/CONTRACT.md §6.1), or another `code`.
async fn site_event(site: &Session, keys: &Keys, code: &str, op: Option<&str>) {
    let ev = teleop_protocol::messages::SiteEvent {
        t_ns: unix_now_ns(),
        kind: teleop_protocol::messages::EventKind::Watchdog,
        code: code.into(),
        message: "first command of epoch 1 is 0.200 m from the origin (limit 0.020 m)".into(),
        state: teleop_protocol::messages::SiteState::Idle,
        op: op.map(str::to_owned),
    };
    site.put(keys.events(), encode(&ev).unwrap()).await.unwrap();
}

/// Commands received on `cmds` for `window`.
async fn commands_for(
    cmds: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    window: Duration,
) -> Vec<DeltaCommand> {
    let until = tokio::time::Instant::now() + window;
    let mut out = Vec::new();
    while let Ok(Ok(s)) = tokio::time::timeout_at(until, cmds.recv_async()).await {
        out.push(
            decode_valid::<DeltaCommand>(&s.payload().to_bytes())
                .unwrap()
                .into_inner(),
        );
    }
    out
}

/// Waits for a command matching `f`, returning it.
async fn command_where(
    cmds: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    what: &str,
    mut f: impl FnMut(&DeltaCommand) -> bool,
) -> DeltaCommand {
    within(what, async {
        loop {
            let s = cmds.recv_async().await.unwrap();
            let c = decode_valid::<DeltaCommand>(&s.payload().to_bytes())
                .unwrap()
                .into_inner();
            if f(&c) {
                return c;
            }
        }
    })
    .await
}

/// A person's hand on the VR client (rosbridge): the site refuses alice's epoch
/// (`epoch_not_at_origin`). The agent clutches out at once, stays out while the clutch is
/// held, says why in `/teleop/status`, and engages a new epoch only after a release; an event
/// naming another operator, or another code, changes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_refused_epoch_clutches_out_until_the_clutch_is_released() {
    use std::sync::atomic::{AtomicBool, Ordering};
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let site = session(Some(&ep), None).await;
    let op_session = session(None, Some(&ep)).await;
    let keys = Keys::new(&CellId::default());
    let _site = granting_site(&site, &keys).await;
    let cmds = site.declare_subscriber(keys.cmd_all()).await.unwrap();

    let mut raw = RawConfig::default();
    raw.operator.id = "alice".into();
    raw.rosbridge.bind = "127.0.0.1:0".into();
    let config = Config::from_raw(raw).unwrap();
    let handle = run::start(op_session.clone(), &config, None).await.unwrap();
    let (ws, _) =
        tokio_tungstenite::connect_async(format!("ws://{}", handle.rosbridge_addr().unwrap()))
            .await
            .unwrap();
    let (mut tx, mut rx) = ws.split();
    tx.send(Message::text(
        json!({"op":"subscribe","topic":"/teleop/status"}).to_string(),
    ))
    .await
    .unwrap();
    // The status messages the VR client sees (the inner JSON).
    let statuses: Arc<Mutex<Vec<Value>>> = Arc::default();
    let st = statuses.clone();
    let reader = tokio::spawn(async move {
        while let Some(Ok(m)) = rx.next().await {
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["topic"] == "/teleop/status" {
                let inner = serde_json::from_str(v["msg"]["data"].as_str().unwrap()).unwrap();
                st.lock().unwrap().push(inner);
            }
        }
    });
    // The hand: a pose every 20 ms, sliding 1 mm/s in x, and the clutch as `clutch` says.
    let clutch = Arc::new(AtomicBool::new(true));
    let c = clutch.clone();
    let hand = tokio::spawn(async move {
        let t0 = tokio::time::Instant::now();
        loop {
            let x = 0.5 + 0.001 * t0.elapsed().as_secs_f64();
            let pose = json!({"op":"publish","topic":"/teleop/target_pose","msg":{
                "pose":{"position":{"x":x,"y":0.0,"z":0.4},"orientation":{"x":0.0,"y":0.0,"z":0.0,"w":1.0}}}});
            let engage = json!({"op":"publish","topic":"/teleop/engage","msg":{"data":c.load(Ordering::Relaxed)}});
            if tx.send(Message::text(pose.to_string())).await.is_err()
                || tx.send(Message::text(engage.to_string())).await.is_err()
            {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });

    let first = command_where(&cmds, "an engaged command", |c| c.engaged).await;
    assert_eq!(first.epoch, 1, "{first:?}");

    // Another operator's refusal, and another code for alice: ignored.
    site_event(&site, &keys, "epoch_not_at_origin", Some("bob")).await;
    site_event(&site, &keys, "epoch_not_at_origin", None).await;
    site_event(&site, &keys, "command_timeout", Some("alice")).await;
    let after = commands_for(&cmds, Duration::from_millis(600)).await;
    assert!(after.len() > 5, "{after:?}");
    assert!(
        after.iter().all(|c| c.engaged && c.epoch == 1),
        "an event not refusing alice's epoch clutched out: {:?}",
        after.iter().find(|c| !c.engaged || c.epoch != 1)
    );

    // Alice's refusal: clutch out at once, the hand still holding the clutch.
    site_event(&site, &keys, "epoch_not_at_origin", Some("alice")).await;
    let out = command_where(&cmds, "a clutch-out", |c| !c.engaged).await;
    assert_eq!(out.epoch, 1);
    let held = commands_for(&cmds, Duration::from_millis(1000)).await;
    assert!(
        held.iter().all(|c| !c.engaged),
        "engaged again while the clutch was never released: {:?}",
        held.iter().find(|c| c.engaged)
    );
    within("clutch_out in /teleop/status", async {
        loop {
            let found = statuses.lock().unwrap().iter().any(|s| {
                s["clutch_out"]["code"] == "epoch_not_at_origin"
                    && s["clutch_out"]["message"]
                        .as_str()
                        .is_some_and(|m| m.contains("0.200 m") && m.contains("release"))
                    && s["link"] == "ready"
            });
            if found {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;

    // Release, then engage again: a new epoch, from the pose of that moment.
    clutch.store(false, Ordering::Relaxed);
    tokio::time::sleep(Duration::from_millis(200)).await;
    let n_status = statuses.lock().unwrap().len();
    clutch.store(true, Ordering::Relaxed);
    let again = command_where(&cmds, "a new engaged epoch", |c| c.engaged).await;
    assert_eq!(again.epoch, 2, "{again:?}");
    assert!(
        again.delta.p.iter().all(|v| v.abs() < 1e-3),
        "a new epoch starts at its origin: {again:?}"
    );
    within("clutch_out cleared in /teleop/status", async {
        loop {
            let cleared = statuses.lock().unwrap()[n_status..]
                .iter()
                .any(|s| s["link"] == "engaged" && s.get("clutch_out").is_none());
            if cleared {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    assert_eq!(
        handle.link_state(),
        teleop_operator::link::LinkState::Engaged
    );

    hand.abort();
    reader.abort();
    handle.shutdown().await.unwrap();
    op_session.close().await.unwrap();
    site.close().await.unwrap();
}

/// The synthetic operator (a source that never lets go of the clutch by itself) re-clutches
/// after a refused epoch: a few released commands, then a new epoch, so a demo goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_synthetic_operator_reclutches_after_a_refused_epoch() {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let site = session(Some(&ep), None).await;
    let op_session = session(None, Some(&ep)).await;
    let keys = Keys::new(&CellId::default());
    let _site = granting_site(&site, &keys).await;
    let cmds = site.declare_subscriber(keys.cmd_all()).await.unwrap();
    let handle = start_alice(&op_session).await;
    let first = command_where(&cmds, "an engaged command", |c| c.engaged).await;
    assert_eq!(first.epoch, 1);
    site_event(&site, &keys, "epoch_not_at_origin", Some("alice")).await;
    let out = command_where(&cmds, "a clutch-out", |c| !c.engaged).await;
    assert_eq!(out.epoch, 1);
    let again = command_where(&cmds, "the re-clutch", |c| c.engaged).await;
    assert_eq!(again.epoch, 2, "{again:?}");
    assert!(
        again.delta.p.iter().all(|v| v.abs() < 1e-3),
        "the new epoch starts at its origin: {again:?}"
    );
    // And it goes on: engaged commands keep flowing in the new epoch.
    let more = commands_for(&cmds, Duration::from_millis(300)).await;
    assert!(
        more.iter().filter(|c| c.engaged && c.epoch == 2).count() > 5,
        "{more:?}"
    );
    handle.shutdown().await.unwrap();
    op_session.close().await.unwrap();
    site.close().await.unwrap();
}
