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
