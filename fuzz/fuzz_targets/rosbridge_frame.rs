//! Fuzz target `rosbridge_frame`: the operator's rosbridge v2 handling of one client, end to end
//! as far as it is pure — `rosbridge::frame::handle_frame` (the per-connection state machine) and
//! the `InputMapper` that turns the resulting inputs into `DeltaCommand`s.
//!
//! The input is a sequence of WebSocket frames separated by NUL bytes (NUL never occurs in a
//! JSON text, so any frame the server could receive is expressible). The first byte picks the
//! input mode (`target_pose` or `controller`); the topic table is the operator's default one.
//!
//! Properties:
//! - `handle_frame` never panics; `frames` counts every frame; `errors` never decreases;
//! - every reply is a JSON object whose `op` is `status` or `service_response`;
//! - a frame that produced a typed input produced no refusal (a refused frame publishes nothing);
//! - subscriptions are only ever configured for the operator's outbound topics, and only topics
//!   previously subscribed are unsubscribed;
//! - every input handed to the operator is finite (poses with a unit quaternion);
//! - every `DeltaCommand` the mapper emits from those inputs passes the site's validation.

#![no_main]

use std::collections::BTreeSet;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use serde_json::Value;
use teleop_operator::config::{Config, RawConfig};
use teleop_operator::input::{InputMapper, InputMode, InputSettings, Now};
use teleop_operator::rosbridge::frame::{Action, ClientState, handle_frame, param_response};
use teleop_operator::rosbridge::{Inbound, TopicTable};
use teleop_protocol::Validate;

struct Fixture {
    table: TopicTable,
    input: InputSettings,
}

fn fixture() -> Option<&'static Fixture> {
    static F: OnceLock<Option<Fixture>> = OnceLock::new();
    F.get_or_init(|| {
        let cfg = Config::from_raw(RawConfig::default()).ok()?;
        Some(Fixture {
            table: cfg.rosbridge?.topics,
            input: cfg.input,
        })
    })
    .as_ref()
}

fn check_inbound(i: &Inbound) {
    match i {
        Inbound::TargetPose { pose, .. } | Inbound::ControllerPose { pose, .. } => {
            assert!(
                pose.translation.vector.iter().all(|x| x.is_finite()),
                "{i:?}"
            );
            let n = pose.rotation.quaternion().norm();
            assert!((n - 1.0).abs() < 1e-9, "quaternion norm {n}");
        }
        Inbound::Gripper(g) => assert!(g.is_finite()),
        Inbound::Joy { axes, .. } => assert!(axes.iter().all(|x| x.is_finite())),
        Inbound::Engage(_) | Inbound::Estop(_) => {}
    }
}

fn check_reply(text: &str) {
    let v: Value = serde_json::from_str(text).expect("a reply is JSON");
    let op = v.get("op").and_then(Value::as_str);
    assert!(
        matches!(op, Some("status" | "service_response")),
        "reply op {op:?}"
    );
}

fuzz_target!(|data: &[u8]| {
    let Some(fx) = fixture() else {
        return;
    };
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let mut input = fx.input.clone();
    input.mode = if mode & 1 == 0 {
        InputMode::TargetPose
    } else {
        InputMode::Controller
    };
    let mut mapper = InputMapper::new("fuzz", input);
    let mut state = ClientState::new();
    let mut subscribed: BTreeSet<String> = BTreeSet::new();
    let outbound: BTreeSet<&str> = fx.table.outbound.iter().map(|(t, _)| t.as_str()).collect();
    for (k, frame) in rest.split(|b| *b == 0).enumerate() {
        let (frames, errors) = (state.frames, state.errors);
        let actions = handle_frame(&mut state, &fx.table, frame);
        assert_eq!(state.frames, frames + 1);
        assert!(state.errors >= errors);
        let mono_ns = 1_000_000_000 + k as u64 * 11_000_000;
        for a in &actions {
            match a {
                Action::Reply(text) => check_reply(text),
                Action::Inbound(i) => {
                    assert_eq!(state.errors, errors, "a frame both refused and published");
                    check_inbound(i);
                    mapper.on_inbound(i, mono_ns);
                }
                Action::Subscribe { topic, .. } => {
                    assert!(outbound.contains(topic.as_str()), "subscribed {topic}");
                    subscribed.insert(topic.clone());
                }
                Action::Unsubscribe { topic } => {
                    assert!(
                        subscribed.remove(topic),
                        "unsubscribed {topic} never subscribed"
                    );
                }
                Action::GetParam { id, service } => {
                    check_reply(&param_response(service, id.as_ref(), Ok("<robot/>")));
                    check_reply(&param_response(service, id.as_ref(), Err("no site")));
                }
            }
        }
        let now = Now {
            mono_ns: mono_ns + 1_000_000,
            unix_ns: 1_700_000_000_000_000_000 + mono_ns,
        };
        if let Some(cmd) = mapper.tick(now) {
            if let Err(e) = cmd.check() {
                panic!("the operator would send an invalid command ({e}): {cmd:?}");
            }
        }
    }
});
