//! Golden JSON from docs/CONTRACT.md §5: outside tools rely on these exact field names.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use teleop_protocol::messages::*;
use teleop_protocol::{decode, decode_valid, encode};

fn keys_of(v: &serde_json::Value) -> Vec<String> {
    let mut k: Vec<_> = v.as_object().unwrap().keys().cloned().collect();
    k.sort();
    k
}

fn sorted(xs: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = xs.iter().map(|s| s.to_string()).collect();
    v.sort();
    v
}

/// Decodes `golden` as `T`, re-encodes it and checks that the top-level field names survive.
fn round_trip<T: serde::de::DeserializeOwned + serde::Serialize + PartialEq + std::fmt::Debug>(
    golden: &str,
) -> T {
    let msg: T = decode(golden.as_bytes()).expect("golden decodes");
    let back = encode(&msg).unwrap();
    let again: T = decode(&back).unwrap();
    assert_eq!(msg, again);
    let g: serde_json::Value = serde_json::from_str(golden).unwrap();
    let b: serde_json::Value = serde_json::from_slice(&back).unwrap();
    assert_eq!(keys_of(&g), keys_of(&b), "field names of {golden}");
    msg
}

#[test]
fn delta_command() {
    let c: DeltaCommand = round_trip(
        r#"{"op":"alice","seq":42,"t_ns":1765530000123456789,"epoch":3,"engaged":true,
            "delta":{"p":[0.010,0.0,0.0],"r":[0.0,0.0,0.05]},"gripper":0.0}"#,
    );
    assert_eq!(c.seq, 42);
    assert_eq!(c.t_ns, 1_765_530_000_123_456_789);
    assert_eq!(c.delta.r[2], 0.05);
    assert_eq!(c.gripper, Some(0.0));
    // gripper is optional; unknown fields are tolerated.
    let c = decode_valid::<DeltaCommand>(
        br#"{"op":"bob","seq":1,"t_ns":1,"epoch":0,"engaged":false,
             "delta":{"p":[0,0,0],"r":[0,0,0]},"future_field":{"x":1}}"#,
    )
    .unwrap();
    assert_eq!(c.gripper, None);
}

#[test]
fn joint_state() {
    let j: JointState = round_trip(
        r#"{"t_ns":1,"seq":2,"name":["j1","j2","j3","j4","j5","j6"],
            "position":[0,0.1,1.5,0,1.5,0],"velocity":[0,0,0,0,0,0]}"#,
    );
    assert_eq!(j.name[5], "j6");
}

#[test]
fn wrench() {
    let w: Wrench =
        round_trip(r#"{"t_ns":1,"frame":"tool","force":[1,2,3],"torque":[0.1,0.2,0.3]}"#);
    assert_eq!(w.force[2], 3.0);
}

#[test]
fn ee_pose_with_and_without_nulls() {
    let e: EePose = round_trip(
        r#"{"t_ns":1,"frame":"base","measured":{"p":[0.5,0,0.8],"q":[0,1,0,0]},
            "target":null,"commanded":{"p":[0.5,0,0.8],"q":[0,1,0,0]}}"#,
    );
    assert!(e.target.is_none());
    let v: serde_json::Value = serde_json::from_slice(&encode(&e).unwrap()).unwrap();
    assert!(
        v["target"].is_null(),
        "null fields are written, not omitted"
    );
}

#[test]
fn site_status() {
    let s: SiteStatus = round_trip(
        r#"{"t_ns":1,"state":"holding","filter":"smooth",
            "lease":{"holder":"alice","expires_ns":99},"fault":null,
            "latency_ms":{"last":1.0,"p50":0.8,"p99":2.5},"speed_scale":1.0,
            "controller":{"kind":"sim","cycle_ms":3.5,"connected":true,"cycle_ms_measured":3.51},
            "counters":{"accepted":1,"stale":2,"invalid":3,"unauthorized":4,"duplicate":5,
                        "watchdog_holds":6,"missed_replies":7,"faults":8,
                        "unsynced":9,"epoch_not_at_origin":10,"recorder_dropped":11},
            "clock_synced":true,"force_monitoring":true,"limit":"reach",
            "cameras":[{"name":"sim","fps":30.0,"kbps":1480.5,"drops":2,"frame_age_ms":12.5,
                        "error":null}],
            "camera_ms":{"sim":{"n":3,"stages":[{"stage":"operator_to_drawn","p50":9.5,"p99":12.0}],
                                "whole_p50":null,"whole_p99":null}}}"#,
    );
    assert_eq!(s.cameras[0].name, "sim");
    assert_eq!(s.cameras[0].drops, 2);
    // A viewer whose clock offset is unknown: the stages it can be judged on, no whole.
    let m = &s.camera_ms.as_ref().unwrap()["sim"];
    assert_eq!((m.n, m.whole_p50), (3, None));
    assert_eq!(s.state, SiteState::Holding);
    assert_eq!(s.filter, FilterKind::Smooth);
    assert_eq!(s.counters.faults, 8);
    assert_eq!(s.counters.unsynced, 9);
    assert_eq!(s.limit.as_deref(), Some("reach"));
    assert_eq!(s.controller.cycle_ms_measured, Some(3.51));
    // A status from an older site (no extension fields) still decodes, extensions defaulted.
    let old: SiteStatus = decode(
        br#"{"t_ns":1,"state":"idle","filter":"smooth","lease":null,"fault":null,
            "latency_ms":null,"speed_scale":1.0,
            "controller":{"kind":"sim","cycle_ms":3.5,"connected":true},
            "counters":{"accepted":0,"stale":0,"invalid":0,"unauthorized":0,"duplicate":0,
                        "watchdog_holds":0,"missed_replies":0,"faults":0}}"#,
    )
    .unwrap();
    assert!(!old.clock_synced && !old.force_monitoring && old.limit.is_none());
    assert!(old.controller.cycle_ms_measured.is_none());
    assert!(old.cameras.is_empty() && old.camera_ms.is_none());
    let v: serde_json::Value = serde_json::from_slice(&encode(&s).unwrap()).unwrap();
    assert_eq!(
        keys_of(&v["counters"]),
        sorted(&[
            "accepted",
            "stale",
            "invalid",
            "unauthorized",
            "duplicate",
            "watchdog_holds",
            "missed_replies",
            "faults",
            "unsynced",
            "epoch_not_at_origin",
            "recorder_dropped"
        ])
    );
    for st in ["idle", "engaged", "holding", "stopped", "fault", "estop"] {
        let j = format!("\"{st}\"");
        let parsed: SiteState = serde_json::from_str(&j).unwrap();
        assert_eq!(parsed.as_str(), st);
    }
}

#[test]
fn estop_and_lease_reply() {
    let e: EStop = round_trip(r#"{"source":"alice","reason":"hand slipped","t_ns":5}"#);
    assert_eq!(e.source, "alice");
    let l: LeaseReply =
        round_trip(r#"{"granted":true,"holder":"alice","expires_ns":7,"reason":null}"#);
    assert!(l.granted);
    let l: LeaseReply =
        round_trip(r#"{"granted":false,"holder":"bob","expires_ns":7,"reason":"held by bob"}"#);
    assert_eq!(l.reason.as_deref(), Some("held by bob"));
}

#[test]
fn site_event_and_clock() {
    let e: SiteEvent = round_trip(
        r#"{"t_ns":1,"kind":"watchdog","code":"command_timeout","message":"no command for 100 ms","state":"holding","op":null}"#,
    );
    assert_eq!(e.kind, EventKind::Watchdog);
    let e: SiteEvent = round_trip(
        r#"{"t_ns":2,"kind":"watchdog","code":"epoch_not_at_origin","message":"…","state":"idle","op":"alice"}"#,
    );
    assert_eq!(e.op.as_deref(), Some("alice"));
    let c: ClockReply = round_trip(r#"{"t_ns":123}"#);
    assert_eq!(c.t_ns, 123);
}
