//! The channels of a session (docs/CONTRACT.md §9): topic, schema name and JSON schema of each, one
//! table for the recorder and both live servers, so a Foxglove layout made on a recording works
//! live and the other way round.
//!
//! Owns: the topic names, schema names and schemas, and which channels each producer serves.
//! Must never: differ between the recording and a live view (there is one table, [`ALL`]).

use crate::schemas;

/// Every channel a session has. The discriminant is the channel's index in [`ALL`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[non_exhaustive]
pub enum Topic {
    /// `/site/target`: the operator's target `anchor ∘ delta` (PoseInFrame), while engaged.
    Target,
    /// `/site/commanded`: the filtered pose sent (PoseInFrame).
    Commanded,
    /// `/site/measured`: FK of encoder feedback (PoseInFrame).
    Measured,
    /// `/site/joint_command`: the joints sent.
    JointCommand,
    /// `/site/joint_states`: the joints measured.
    JointStates,
    /// `/site/wrench`: the tool-frame wrench, with a live wrench source only.
    Wrench,
    /// `/operator/cmd`: every `DeltaCommand` received.
    OperatorCmd,
    /// `/site/rejects`: why a command was refused.
    Rejects,
    /// `/site/status`.
    Status,
    /// `/site/events`.
    Events,
    /// `/tf`: `foxglove.FrameTransforms` from the measured joints, plus target and commanded.
    Tf,
    /// `/robot_description`: the URDF text, latched.
    RobotDescription,
    /// `/site/ledger`: one latency-ledger entry per command (recorded only).
    Ledger,
    /// `/site/camera_ledger`: one camera draw report judged on the site clock (recorded only).
    CameraLedger,
}

/// One channel: what Foxglove is told about it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelSpec {
    /// Which.
    pub topic: Topic,
    /// Topic name.
    pub name: &'static str,
    /// Schema name (Foxglove picks its panels by it).
    pub schema_name: &'static str,
    /// JSON schema text.
    pub schema: &'static [u8],
    /// Latched: a new subscriber is sent the last message at once (the recording has it once,
    /// at its start).
    pub latched: bool,
}

const fn ch(
    topic: Topic,
    name: &'static str,
    schema_name: &'static str,
    schema: &'static [u8],
) -> ChannelSpec {
    ChannelSpec {
        topic,
        name,
        schema_name,
        schema,
        latched: false,
    }
}

/// Every channel, in [`Topic`] order. Message encoding `json`, schema encoding `jsonschema`.
pub static ALL: [ChannelSpec; 14] = [
    ch(
        Topic::Target,
        "/site/target",
        "foxglove.PoseInFrame",
        schemas::POSE_IN_FRAME,
    ),
    ch(
        Topic::Commanded,
        "/site/commanded",
        "foxglove.PoseInFrame",
        schemas::POSE_IN_FRAME,
    ),
    ch(
        Topic::Measured,
        "/site/measured",
        "foxglove.PoseInFrame",
        schemas::POSE_IN_FRAME,
    ),
    ch(
        Topic::JointCommand,
        "/site/joint_command",
        "teleop.JointState",
        schemas::JOINT_STATE,
    ),
    ch(
        Topic::JointStates,
        "/site/joint_states",
        "teleop.JointState",
        schemas::JOINT_STATE,
    ),
    ch(
        Topic::Wrench,
        "/site/wrench",
        "teleop.Wrench",
        schemas::WRENCH,
    ),
    ch(
        Topic::OperatorCmd,
        "/operator/cmd",
        "teleop.DeltaCommand",
        schemas::DELTA_COMMAND,
    ),
    ch(
        Topic::Rejects,
        "/site/rejects",
        "teleop.Reject",
        schemas::REJECT,
    ),
    ch(
        Topic::Status,
        "/site/status",
        "teleop.SiteStatus",
        schemas::SITE_STATUS,
    ),
    ch(
        Topic::Events,
        "/site/events",
        "teleop.SiteEvent",
        schemas::SITE_EVENT,
    ),
    ch(
        Topic::Tf,
        "/tf",
        "foxglove.FrameTransforms",
        schemas::FRAME_TRANSFORMS,
    ),
    ChannelSpec {
        latched: true,
        ..ch(
            Topic::RobotDescription,
            "/robot_description",
            "std_msgs/String",
            schemas::ROBOT_DESCRIPTION,
        )
    },
    ch(
        Topic::Ledger,
        "/site/ledger",
        "teleop.LedgerEntry",
        schemas::LEDGER_ENTRY,
    ),
    ch(
        Topic::CameraLedger,
        "/site/camera_ledger",
        "teleop.CameraLedgerEntry",
        crate::camera::CAMERA_LEDGER_ENTRY,
    ),
];

/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// Schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";

/// What the site's live view serves: everything it records but `/site/joint_command` (its
/// velocities exist only on the control thread, which the live view never touches).
pub const SITE_LIVE: &[Topic] = &[
    Topic::Target,
    Topic::Commanded,
    Topic::Measured,
    Topic::JointStates,
    Topic::Wrench,
    Topic::OperatorCmd,
    Topic::Rejects,
    Topic::Status,
    Topic::Events,
    Topic::Tf,
    Topic::RobotDescription,
];

/// What the operator's live view serves: what it can derive from the site's Zenoh feedback
/// (`joint_states`, `ee_pose`, `wrench`, `status`, `events`, the `robot_description`
/// queryable). The joint command, commands and rejects never leave the site.
pub const OPERATOR_LIVE: &[Topic] = &[
    Topic::Target,
    Topic::Commanded,
    Topic::Measured,
    Topic::JointStates,
    Topic::Wrench,
    Topic::Status,
    Topic::Events,
    Topic::Tf,
    Topic::RobotDescription,
];

impl Topic {
    /// Its channel.
    pub fn spec(self) -> &'static ChannelSpec {
        &ALL[self as usize]
    }

    /// Its topic name.
    pub fn name(self) -> &'static str {
        self.spec().name
    }

    /// The topic called `name`, if any.
    pub fn from_name(name: &str) -> Option<Topic> {
        ALL.iter().find(|c| c.name == name).map(|c| c.topic)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_is_in_topic_order_and_every_schema_is_json_with_its_title() {
        for (i, c) in ALL.iter().enumerate() {
            assert_eq!(c.topic as usize, i, "{}", c.name);
            assert_eq!(Topic::from_name(c.name), Some(c.topic));
            let v: serde_json::Value = serde_json::from_slice(c.schema).unwrap();
            assert_eq!(v["title"], c.schema_name, "{}", c.name);
        }
        assert_eq!(Topic::from_name("/nope"), None);
        assert!(OPERATOR_LIVE.iter().all(|t| SITE_LIVE.contains(t)));
    }
}

#[cfg(test)]
mod layout_tests {
    use super::*;

    /// A camera's channel (`/camera/{name}`, `/camera/{name}/calibration`, docs/CONTRACT.md §9)
    /// with a valid camera name.
    fn is_camera_topic(topic: &str) -> bool {
        let Some(rest) = topic.strip_prefix("/camera/") else {
            return false;
        };
        let name = rest.strip_suffix("/calibration").unwrap_or(rest);
        let t = crate::camera::CameraTopics::of(name);
        teleop_protocol::camera::CameraName::new(name).is_ok()
            && (topic == t.video || topic == t.calibration)
    }

    #[test]
    fn camera_topics_are_told_from_others() {
        assert!(is_camera_topic("/camera/sim"));
        assert!(is_camera_topic("/camera/front_2/calibration"));
        for t in [
            "/camera/",
            "/camera/Sim",
            "/camera/a/b",
            "/camera/sim/calib",
            "/site/camera",
        ] {
            assert!(!is_camera_topic(t), "{t}");
        }
    }

    /// Every channel the shipped layout (docs/foxglove/teleop-layout.json) reads is one of ours
    /// (a camera's for the default `sim` camera), or an output of its own user script.
    #[test]
    fn the_layout_reads_only_our_channels() {
        let text = include_str!("../../docs/foxglove/teleop-layout.json");
        let v: serde_json::Value = serde_json::from_str(text).unwrap();
        let mut paths = Vec::new();
        fn walk(v: &serde_json::Value, out: &mut Vec<String>) {
            match v {
                serde_json::Value::Object(m) => {
                    for (k, x) in m {
                        if matches!(
                            k.as_str(),
                            "value" | "topicPath" | "topic" | "imageTopic" | "calibrationTopic"
                        ) {
                            if let Some(s) = x.as_str() {
                                out.push(s.to_owned());
                            }
                        }
                        walk(x, out);
                    }
                }
                serde_json::Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
                _ => {}
            }
        }
        walk(&v["configById"], &mut paths);
        for (k, _) in v["configById"]["3D!arm"]["topics"].as_object().unwrap() {
            paths.push(k.clone());
        }
        assert!(paths.len() > 10);
        for p in paths {
            let topic = p.split('.').next().unwrap();
            assert!(
                Topic::from_name(topic).is_some()
                    || is_camera_topic(topic)
                    || topic.starts_with("/studio_script/"),
                "the layout reads {p}, not a channel of ours"
            );
        }
        // The Image panel shows the default `sim` camera with its calibration, and is placed.
        let sim = crate::camera::CameraTopics::of("sim");
        let image = &v["configById"]["Image!camera"]["imageMode"];
        assert_eq!(image["imageTopic"], sim.video.as_str(), "{image}");
        assert_eq!(image["calibrationTopic"], sim.calibration.as_str());
        assert!(
            text.contains("\"first\": \"Image!camera\""),
            "in the layout tree"
        );
    }
}
