//! The rosbridge v2 protocol state machine of one client, as a pure function:
//! [`handle_frame`] turns one WebSocket frame (text or binary, JSON inside) into [`Action`]s.
//!
//! It never panics and never does I/O, so it can be fuzzed. Every refusal produces a `status`
//! reply (level `error` or `warning`, the op's `id` echoed) and bumps [`ClientState::errors`];
//! the connection stays open. Publishes are only turned into [`Inbound`] values when the topic
//! is one the operator consumes and the message has the right shape: a refused frame publishes
//! nothing.

use std::collections::HashMap;

use nalgebra::Isometry3;
use serde_json::{Map, Value, json};

use super::msgs::{self, HeaderStyle, MsgError, canonical_type};

/// Largest inbound frame parsed, bytes (the same bound as the Zenoh payload limit).
pub const MAX_FRAME_BYTES: usize = 64 * 1024;

/// The topics a client may publish to the operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InboundKind {
    /// `geometry_msgs/PoseStamped`: the virtual end-effector copy in the base frame.
    TargetPose,
    /// `std_msgs/Bool`: clutch.
    Engage,
    /// `std_msgs/Float32`: gripper 0 open … 1 closed.
    Gripper,
    /// `geometry_msgs/PoseStamped`: raw controller pose in the VR frame.
    ControllerPose,
    /// `sensor_msgs/Joy`: raw controller buttons and axes.
    Joy,
    /// `std_msgs/String` (reason) or `std_msgs/Bool` (true): emergency stop.
    Estop,
}

impl InboundKind {
    /// Canonical ROS type (`pkg/Type`).
    pub fn ros_type(self) -> &'static str {
        match self {
            Self::TargetPose | Self::ControllerPose => "geometry_msgs/PoseStamped",
            Self::Engage => "std_msgs/Bool",
            Self::Gripper => "std_msgs/Float32",
            Self::Joy => "sensor_msgs/Joy",
            Self::Estop => "std_msgs/String",
        }
    }

    fn accepts_type(self, canonical: &str) -> bool {
        match self {
            Self::Gripper => matches!(canonical, "std_msgs/Float32" | "std_msgs/Float64"),
            Self::Estop => matches!(canonical, "std_msgs/String" | "std_msgs/Bool"),
            _ => canonical == self.ros_type(),
        }
    }
}

/// The topics the operator publishes to clients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OutboundKind {
    /// `sensor_msgs/JointState`.
    JointStates,
    /// `geometry_msgs/WrenchStamped`.
    Wrench,
    /// `geometry_msgs/PoseStamped` (measured end-effector pose).
    EePose,
    /// `std_msgs/String` with the site status and link state as JSON.
    Status,
    /// `geometry_msgs/PoseStamped`: the site's target `anchor ∘ delta`.
    SiteTarget,
    /// `geometry_msgs/PoseStamped`: the filtered pose the site last sent.
    CommandedPose,
    /// `geometry_msgs/PoseStamped`: the predicted pose (`crate::predict`).
    PredictedPose,
    /// `sensor_msgs/CompressedImage`: a camera's JPEG pictures, `/camera/{name}/image/compressed`
    /// (`crate::camera::ros`).
    CameraImage,
    /// `std_msgs/Float64`: a camera picture's age, `/camera/{name}/age_ms`.
    CameraAgeMs,
}

impl OutboundKind {
    /// Canonical ROS type (`pkg/Type`).
    pub fn ros_type(self) -> &'static str {
        match self {
            Self::JointStates => "sensor_msgs/JointState",
            Self::Wrench => "geometry_msgs/WrenchStamped",
            Self::EePose | Self::SiteTarget | Self::CommandedPose | Self::PredictedPose => {
                "geometry_msgs/PoseStamped"
            }
            Self::Status => "std_msgs/String",
            Self::CameraImage => "sensor_msgs/CompressedImage",
            Self::CameraAgeMs => "std_msgs/Float64",
        }
    }
}

/// The camera topics every operator serves, whatever its topic table: `/camera/{name}/image/
/// compressed` and `/camera/{name}/age_ms` for any valid camera name (the site's cameras are
/// learnt at run time).
pub fn camera_topic(topic: &str) -> Option<OutboundKind> {
    let rest = topic.strip_prefix("/camera/")?;
    let (name, leaf) = rest.split_once('/')?;
    teleop_protocol::camera::CameraName::new(name).ok()?;
    match leaf {
        "image/compressed" => Some(OutboundKind::CameraImage),
        "age_ms" => Some(OutboundKind::CameraAgeMs),
        _ => None,
    }
}

/// Topic names (configurable) and their meaning.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicTable {
    /// Topics clients publish.
    pub inbound: Vec<(String, InboundKind)>,
    /// Topics clients subscribe to.
    pub outbound: Vec<(String, OutboundKind)>,
    /// Style of type names reported by `/rosapi/topics`.
    pub style: HeaderStyle,
}

impl TopicTable {
    fn inbound(&self, topic: &str) -> Option<InboundKind> {
        self.inbound
            .iter()
            .find(|(t, _)| t == topic)
            .map(|(_, k)| *k)
    }
    fn outbound(&self, topic: &str) -> Option<OutboundKind> {
        self.outbound
            .iter()
            .find(|(t, _)| t == topic)
            .map(|(_, k)| *k)
            .or_else(|| camera_topic(topic))
    }
    /// The topic name of an outbound kind, if configured.
    pub fn outbound_topic(&self, kind: OutboundKind) -> Option<&str> {
        self.outbound
            .iter()
            .find(|(_, k)| *k == kind)
            .map(|(t, _)| t.as_str())
    }
}

/// A typed input from a client.
#[derive(Debug, Clone, PartialEq)]
pub enum Inbound {
    /// The virtual end-effector copy, base frame; `stamp_ns` from the header if given.
    TargetPose {
        /// Pose.
        pose: Isometry3<f64>,
        /// Header stamp, ns since the Unix epoch.
        stamp_ns: Option<u64>,
    },
    /// Clutch in (`true`) or out.
    Engage(bool),
    /// Gripper command (not yet clamped).
    Gripper(f64),
    /// Raw controller pose in the VR frame.
    ControllerPose {
        /// Pose.
        pose: Isometry3<f64>,
        /// Header stamp, ns since the Unix epoch.
        stamp_ns: Option<u64>,
    },
    /// Raw controller state.
    Joy {
        /// Axes.
        axes: Vec<f64>,
        /// Buttons (0 released, non-zero pressed).
        buttons: Vec<i64>,
    },
    /// Emergency stop requested, with the client's reason.
    Estop(String),
}

/// Verbosity of `status` messages the client asked for with `set_level`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// Everything.
    Info,
    /// Warnings and errors.
    Warning,
    /// Errors only.
    Error,
    /// Nothing.
    None,
}

impl Level {
    fn parse(s: &str) -> Option<Self> {
        match s {
            "info" => Some(Self::Info),
            "warning" | "warn" => Some(Self::Warning),
            "error" => Some(Self::Error),
            "none" => Some(Self::None),
            _ => None,
        }
    }
    fn as_str(self) -> &'static str {
        match self {
            Self::Info => "info",
            Self::Warning => "warning",
            Self::Error => "error",
            Self::None => "none",
        }
    }
}

/// Subscription options of one `subscribe` op.
#[derive(Debug, Clone, PartialEq, Eq)]
struct SubEntry {
    id: Option<String>,
    throttle_ms: u64,
    queue_length: usize,
}

/// Per-connection protocol state.
#[derive(Debug, Clone)]
pub struct ClientState {
    advertised: HashMap<String, String>,
    subscriptions: HashMap<String, Vec<SubEntry>>,
    level: Level,
    /// Frames handled.
    pub frames: u64,
    /// Frames or ops refused (each one got, or would have got, a `status` reply).
    pub errors: u64,
}

impl Default for ClientState {
    fn default() -> Self {
        Self::new()
    }
}

impl ClientState {
    /// A fresh connection. The status level starts at `warning` (rosbridge uses `error`; we
    /// also report unknown topics, which are warnings). `set_level` changes it.
    pub fn new() -> Self {
        Self {
            advertised: HashMap::new(),
            subscriptions: HashMap::new(),
            level: Level::Warning,
            frames: 0,
            errors: 0,
        }
    }

    /// Topics this client is subscribed to.
    pub fn subscribed_topics(&self) -> impl Iterator<Item = &str> {
        self.subscriptions.keys().map(String::as_str)
    }
}

/// What the server must do after a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Send this JSON text to the client (status, service_response).
    Reply(String),
    /// Hand this input to the operator.
    Inbound(Inbound),
    /// (Re)configure the client's queue of `topic` with the merged subscription options.
    Subscribe {
        /// Topic.
        topic: String,
        /// Minimum interval between messages, ms (0 = none).
        throttle_ms: u64,
        /// Messages kept while the client is busy (0 = server default).
        queue_length: usize,
    },
    /// Stop sending `topic`.
    Unsubscribe {
        /// Topic.
        topic: String,
    },
    /// Fetch a parameter (only `robot_description` is served) and answer with a
    /// `service_response` built by [`param_response`].
    GetParam {
        /// The call's id, echoed.
        id: Option<Value>,
        /// The service name as called.
        service: String,
    },
}

/// Handles one frame. Never panics; see the module docs.
pub fn handle_frame(state: &mut ClientState, table: &TopicTable, frame: &[u8]) -> Vec<Action> {
    state.frames += 1;
    let mut out = Vec::new();
    let mut ctx = Ctx {
        state,
        out: &mut out,
    };
    ctx.frame(table, frame);
    out
}

struct Ctx<'a> {
    state: &'a mut ClientState,
    out: &'a mut Vec<Action>,
}

impl Ctx<'_> {
    fn status(&mut self, level: Level, id: Option<&Value>, op: &str, msg: String) {
        if level >= Level::Warning {
            self.state.errors += 1;
        }
        if level < self.state.level {
            return;
        }
        self.out
            .push(Action::Reply(status_text(level, id, op, &msg)));
    }

    fn frame(&mut self, table: &TopicTable, frame: &[u8]) {
        if frame.len() > MAX_FRAME_BYTES {
            let msg = format!(
                "frame of {} bytes refused; the limit is {MAX_FRAME_BYTES}",
                frame.len()
            );
            return self.status(Level::Error, None, "", msg);
        }
        let text = match std::str::from_utf8(frame) {
            Ok(t) => t,
            Err(e) => {
                let msg = format!("frame is not UTF-8 JSON: {e}");
                return self.status(Level::Error, None, "", msg);
            }
        };
        let v: Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => {
                let msg = format!("frame is not valid JSON: {e}");
                return self.status(Level::Error, None, "", msg);
            }
        };
        let Value::Object(obj) = v else {
            let msg = "frame must be a JSON object with an \"op\" field".to_owned();
            return self.status(Level::Error, None, "", msg);
        };
        let id = obj.get("id").filter(|v| !v.is_null()).cloned();
        let id = id.as_ref();
        let Some(op) = obj.get("op").and_then(Value::as_str) else {
            let msg = "frame has no string \"op\" field".to_owned();
            return self.status(Level::Error, id, "", msg);
        };
        let op = op.to_owned();
        match op.as_str() {
            "advertise" => self.advertise(table, &obj, id),
            "unadvertise" => {
                if let Some(topic) = self.topic(&obj, id, &op) {
                    self.state.advertised.remove(&topic);
                }
            }
            "publish" => self.publish(table, &obj, id),
            "subscribe" => self.subscribe(table, &obj, id),
            "unsubscribe" => self.unsubscribe(&obj, id),
            "call_service" => self.call_service(table, &obj, id),
            "set_level" => match obj
                .get("level")
                .and_then(Value::as_str)
                .and_then(Level::parse)
            {
                Some(l) => self.state.level = l,
                None => self.status(
                    Level::Error,
                    id,
                    &op,
                    "set_level needs level: info, warning, error or none".into(),
                ),
            },
            // Replies to services we never call, and client-side status reports: nothing to do.
            "service_response" | "status" => {}
            "advertise_service"
            | "unadvertise_service"
            | "fragment"
            | "auth"
            | "send_action_goal"
            | "cancel_action_goal"
            | "advertise_action"
            | "unadvertise_action" => self.status(
                Level::Error,
                id,
                &op,
                format!("op {op:?} is not supported by teleop-operator"),
            ),
            other => self.status(Level::Error, id, &op, format!("unknown op {other:?}")),
        }
    }

    fn topic(&mut self, obj: &Map<String, Value>, id: Option<&Value>, op: &str) -> Option<String> {
        match obj.get("topic").and_then(Value::as_str) {
            Some(t) if !t.is_empty() => Some(t.to_owned()),
            _ => {
                self.status(
                    Level::Error,
                    id,
                    op,
                    format!("{op} needs a string \"topic\""),
                );
                None
            }
        }
    }

    fn advertise(&mut self, table: &TopicTable, obj: &Map<String, Value>, id: Option<&Value>) {
        let Some(topic) = self.topic(obj, id, "advertise") else {
            return;
        };
        let Some(ty) = obj.get("type").and_then(Value::as_str) else {
            return self.status(
                Level::Error,
                id,
                "advertise",
                format!("advertise of {topic} needs a string \"type\""),
            );
        };
        let ty = canonical_type(ty);
        match table.inbound(&topic) {
            Some(kind) if !kind.accepts_type(&ty) => self.status(
                Level::Error,
                id,
                "advertise",
                format!("{topic} takes {}, not {ty}", kind.ros_type()),
            ),
            Some(_) => {
                self.state.advertised.insert(topic, ty);
            }
            None => self.status(
                Level::Warning,
                id,
                "advertise",
                format!(
                    "topic {topic} is not consumed by teleop-operator; its messages will be refused"
                ),
            ),
        }
    }

    fn publish(&mut self, table: &TopicTable, obj: &Map<String, Value>, id: Option<&Value>) {
        let Some(topic) = self.topic(obj, id, "publish") else {
            return;
        };
        let Some(kind) = table.inbound(&topic) else {
            let why = if table.outbound(&topic).is_some() {
                "is published by teleop-operator, not by clients"
            } else {
                "is not a topic teleop-operator consumes"
            };
            return self.status(
                Level::Error,
                id,
                "publish",
                format!("topic {topic} {why}; nothing published"),
            );
        };
        let Some(msg) = obj.get("msg").filter(|m| m.is_object()) else {
            return self.status(
                Level::Error,
                id,
                "publish",
                format!("publish to {topic} needs an object \"msg\"; nothing published"),
            );
        };
        let advertised = self.state.advertised.get(&topic).map(String::as_str);
        match parse_inbound(kind, msg, advertised) {
            Ok(inbound) => self.out.push(Action::Inbound(inbound)),
            Err(e) => self.status(
                Level::Error,
                id,
                "publish",
                format!("bad {} on {topic}: {e}; nothing published", kind.ros_type()),
            ),
        }
    }

    fn subscribe(&mut self, table: &TopicTable, obj: &Map<String, Value>, id: Option<&Value>) {
        let Some(topic) = self.topic(obj, id, "subscribe") else {
            return;
        };
        let Some(kind) = table.outbound(&topic) else {
            return self.status(
                Level::Warning,
                id,
                "subscribe",
                format!("topic {topic} is not published by teleop-operator; not subscribed"),
            );
        };
        if let Some(ty) = obj.get("type").and_then(Value::as_str) {
            let ty = canonical_type(ty);
            if !ty.is_empty() && ty != kind.ros_type() {
                return self.status(
                    Level::Error,
                    id,
                    "subscribe",
                    format!(
                        "{topic} carries {}, not {ty}; not subscribed",
                        kind.ros_type()
                    ),
                );
            }
        }
        match obj.get("compression").and_then(Value::as_str) {
            None | Some("none") | Some("") => {}
            Some(c) => {
                return self.status(
                    Level::Error,
                    id,
                    "subscribe",
                    format!("compression {c:?} is not supported (only \"none\"); not subscribed"),
                );
            }
        }
        let Some(throttle_ms) = non_negative_int(obj, "throttle_rate") else {
            return self.status(
                Level::Error,
                id,
                "subscribe",
                "throttle_rate must be a non-negative integer (ms)".into(),
            );
        };
        let Some(queue_length) = non_negative_int(obj, "queue_length") else {
            return self.status(
                Level::Error,
                id,
                "subscribe",
                "queue_length must be a non-negative integer".into(),
            );
        };
        let entry = SubEntry {
            id: id.map(id_string),
            throttle_ms,
            queue_length: usize::try_from(queue_length).unwrap_or(usize::MAX),
        };
        let entries = self.state.subscriptions.entry(topic.clone()).or_default();
        entries.retain(|e| entry.id.is_none() || e.id != entry.id);
        entries.push(entry);
        let action = merged(&topic, entries);
        self.out.push(action);
    }

    fn unsubscribe(&mut self, obj: &Map<String, Value>, id: Option<&Value>) {
        let Some(topic) = self.topic(obj, id, "unsubscribe") else {
            return;
        };
        let Some(entries) = self.state.subscriptions.get_mut(&topic) else {
            return self.status(
                Level::Warning,
                id,
                "unsubscribe",
                format!("not subscribed to {topic}"),
            );
        };
        match id.map(id_string) {
            Some(sid) if entries.iter().any(|e| e.id.as_deref() == Some(&sid)) => {
                entries.retain(|e| e.id.as_deref() != Some(&sid));
            }
            // No id, or an id we do not know (roslibpy's unsubscribe id differs from its
            // subscribe id): drop every subscription of this client to the topic.
            _ => entries.clear(),
        }
        if entries.is_empty() {
            self.state.subscriptions.remove(&topic);
            self.out.push(Action::Unsubscribe { topic });
        } else {
            let action = merged(&topic, entries);
            self.out.push(action);
        }
    }

    fn call_service(&mut self, table: &TopicTable, obj: &Map<String, Value>, id: Option<&Value>) {
        let Some(service) = obj.get("service").and_then(Value::as_str) else {
            return self.status(
                Level::Error,
                id,
                "call_service",
                "call_service needs a string \"service\"".into(),
            );
        };
        let service = service.to_owned();
        let args = obj.get("args").cloned().unwrap_or(Value::Null);
        match service.trim_start_matches('/') {
            "rosapi/topics" => {
                let (topics, types): (Vec<&str>, Vec<String>) = table
                    .inbound
                    .iter()
                    .map(|(t, k)| (t.as_str(), table.style.type_name(k.ros_type())))
                    .chain(
                        table
                            .outbound
                            .iter()
                            .map(|(t, k)| (t.as_str(), table.style.type_name(k.ros_type()))),
                    )
                    .unzip();
                let values = json!({"topics": topics, "types": types});
                self.out
                    .push(Action::Reply(service_response(&service, id, true, values)));
            }
            "rosapi/get_param" => {
                let name = args.get("name").and_then(Value::as_str).unwrap_or("");
                if is_robot_description(name) {
                    self.out.push(Action::GetParam {
                        id: id.cloned(),
                        service,
                    });
                } else {
                    let default = args.get("default").and_then(Value::as_str).unwrap_or("");
                    if default.is_empty() {
                        self.status(
                            Level::Warning,
                            id,
                            "call_service",
                            format!("parameter {name:?} is not served; only robot_description is"),
                        );
                        let values = Value::String(format!("parameter {name:?} is not set"));
                        self.out
                            .push(Action::Reply(service_response(&service, id, false, values)));
                    } else {
                        let values = json!({"value": default});
                        self.out
                            .push(Action::Reply(service_response(&service, id, true, values)));
                    }
                }
            }
            _ => {
                self.status(
                    Level::Error,
                    id,
                    "call_service",
                    format!("service {service:?} is not provided; try /rosapi/topics or /rosapi/get_param"),
                );
                let values = Value::String(format!("service {service:?} is not provided"));
                self.out
                    .push(Action::Reply(service_response(&service, id, false, values)));
            }
        }
    }
}

fn is_robot_description(name: &str) -> bool {
    let n = name.trim_start_matches('/');
    n == "robot_description"
        || n.ends_with("/robot_description")
        || n.ends_with(":robot_description")
}

fn non_negative_int(obj: &Map<String, Value>, key: &str) -> Option<u64> {
    match obj.get(key) {
        None | Some(Value::Null) => Some(0),
        Some(v) => v.as_u64().or_else(|| {
            v.as_f64()
                .filter(|f| f.is_finite() && *f >= 0.0)
                .map(|f| f as u64)
        }),
    }
}

fn id_string(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Merges one client's subscriptions to a topic: lowest throttle, highest queue length.
fn merged(topic: &str, entries: &[SubEntry]) -> Action {
    Action::Subscribe {
        topic: topic.to_owned(),
        throttle_ms: entries.iter().map(|e| e.throttle_ms).min().unwrap_or(0),
        queue_length: entries.iter().map(|e| e.queue_length).max().unwrap_or(0),
    }
}

fn parse_inbound(
    kind: InboundKind,
    msg: &Value,
    advertised: Option<&str>,
) -> Result<Inbound, MsgError> {
    Ok(match kind {
        InboundKind::TargetPose => {
            let (pose, stamp_ns) = msgs::parse_pose_stamped(msg)?;
            Inbound::TargetPose { pose, stamp_ns }
        }
        InboundKind::ControllerPose => {
            let (pose, stamp_ns) = msgs::parse_pose_stamped(msg)?;
            Inbound::ControllerPose { pose, stamp_ns }
        }
        InboundKind::Engage => Inbound::Engage(msgs::parse_bool(msg)?),
        InboundKind::Gripper => Inbound::Gripper(msgs::parse_float(msg)?),
        InboundKind::Joy => {
            let (axes, buttons) = msgs::parse_joy(msg)?;
            Inbound::Joy { axes, buttons }
        }
        InboundKind::Estop => {
            let as_bool = advertised == Some("std_msgs/Bool")
                || msg.get("data").is_some_and(Value::is_boolean);
            if as_bool {
                if !msgs::parse_bool(msg)? {
                    return Err(MsgError::Type {
                        field: "data".into(),
                        expected: "true (false does not release an e-stop; reset it at the site)",
                    });
                }
                Inbound::Estop("estop from VR client".into())
            } else {
                Inbound::Estop(msgs::parse_string(msg)?)
            }
        }
    })
}

/// A `status` message.
pub fn status_text(level: Level, id: Option<&Value>, op: &str, msg: &str) -> String {
    let mut m = Map::new();
    m.insert("op".into(), "status".into());
    m.insert("level".into(), level.as_str().into());
    let text = if op.is_empty() {
        msg.to_owned()
    } else {
        format!("{op}: {msg}")
    };
    m.insert("msg".into(), text.into());
    if let Some(id) = id {
        m.insert("id".into(), id.clone());
    }
    Value::Object(m).to_string()
}

/// A `service_response` message.
pub fn service_response(service: &str, id: Option<&Value>, result: bool, values: Value) -> String {
    let mut m = Map::new();
    m.insert("op".into(), "service_response".into());
    m.insert("service".into(), service.into());
    m.insert("values".into(), values);
    m.insert("result".into(), result.into());
    if let Some(id) = id {
        m.insert("id".into(), id.clone());
    }
    Value::Object(m).to_string()
}

/// The `service_response` of a [`Action::GetParam`]: rosapi's `GetParam` returns the parameter
/// JSON-encoded in `value` (so a URDF arrives as a quoted JSON string, as ROS# and roslibpy expect).
pub fn param_response(service: &str, id: Option<&Value>, fetched: Result<&str, &str>) -> String {
    match fetched {
        Ok(text) => {
            let value = Value::String(text.to_owned()).to_string();
            service_response(service, id, true, json!({ "value": value }))
        }
        Err(e) => service_response(service, id, false, Value::String(e.to_owned())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table() -> TopicTable {
        TopicTable {
            inbound: vec![
                ("/teleop/target_pose".into(), InboundKind::TargetPose),
                ("/teleop/engage".into(), InboundKind::Engage),
                ("/teleop/estop".into(), InboundKind::Estop),
            ],
            outbound: vec![("/joint_states".into(), OutboundKind::JointStates)],
            style: HeaderStyle::Ros2,
        }
    }

    fn replies(actions: &[Action]) -> Vec<Value> {
        actions
            .iter()
            .filter_map(|a| match a {
                Action::Reply(t) => serde_json::from_str(t).ok(),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn garbage_gets_status_and_counts() {
        let t = table();
        let mut s = ClientState::new();
        for f in [
            &b"\xff\xfe"[..],
            b"{",
            b"[1]",
            b"{\"id\":7}",
            b"{\"op\":\"bogus\",\"id\":\"x\"}",
        ] {
            let a = handle_frame(&mut s, &t, f);
            let r = replies(&a);
            assert_eq!(r.len(), 1, "{:?}", String::from_utf8_lossy(f));
            assert_eq!(r[0]["op"], "status");
            assert_eq!(r[0]["level"], "error");
        }
        assert_eq!(s.errors, 5);
        let a = handle_frame(&mut s, &t, br#"{"op":"bogus","id":"x"}"#);
        assert_eq!(replies(&a)[0]["id"], "x");
    }

    #[test]
    fn publish_engage_and_bad_shapes() {
        let t = table();
        let mut s = ClientState::new();
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"publish","topic":"/teleop/engage","msg":{"data":true}}"#,
        );
        assert_eq!(a, vec![Action::Inbound(Inbound::Engage(true))]);
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"publish","id":3,"topic":"/teleop/engage","msg":{"data":1}}"#,
        );
        assert!(matches!(a.as_slice(), [Action::Reply(_)]));
        assert_eq!(replies(&a)[0]["id"], 3);
        let a = handle_frame(&mut s, &t, br#"{"op":"publish","topic":"/nope","msg":{}}"#);
        assert!(matches!(a.as_slice(), [Action::Reply(_)]));
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"publish","topic":"/joint_states","msg":{}}"#,
        );
        assert!(
            replies(&a)[0]["msg"]
                .as_str()
                .unwrap()
                .contains("not by clients")
        );
    }

    #[test]
    fn advertise_type_checked_both_spellings() {
        let t = table();
        let mut s = ClientState::new();
        let ok = br#"{"op":"advertise","topic":"/teleop/target_pose","type":"geometry_msgs/msg/PoseStamped"}"#;
        assert!(handle_frame(&mut s, &t, ok).is_empty());
        let ok1 = br#"{"op":"advertise","topic":"/teleop/engage","type":"std_msgs/Bool"}"#;
        assert!(handle_frame(&mut s, &t, ok1).is_empty());
        let bad = br#"{"op":"advertise","topic":"/teleop/engage","type":"std_msgs/String"}"#;
        assert_eq!(replies(&handle_frame(&mut s, &t, bad))[0]["level"], "error");
    }

    #[test]
    fn camera_topics_are_served_for_valid_names_only() {
        let t = table();
        let mut s = ClientState::new();
        let a = handle_frame(&mut s, &t, br#"{"op":"subscribe","topic":"/camera/sim/image/compressed","type":"sensor_msgs/msg/CompressedImage"}"#);
        assert_eq!(
            a,
            vec![Action::Subscribe {
                topic: "/camera/sim/image/compressed".into(),
                throttle_ms: 0,
                queue_length: 0
            }]
        );
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"subscribe","topic":"/camera/sim/age_ms"}"#,
        );
        assert!(matches!(a[..], [Action::Subscribe { .. }]), "{a:?}");
        for bad in [
            br#"{"op":"subscribe","topic":"/camera/Sim/image/compressed"}"#.as_slice(),
            br#"{"op":"subscribe","topic":"/camera/sim/image/raw"}"#,
            br#"{"op":"subscribe","topic":"/camera/sim/image/compressed","type":"sensor_msgs/Image"}"#,
        ] {
            let a = handle_frame(&mut s, &t, bad);
            assert!(matches!(a[..], [Action::Reply(_)]), "{a:?}");
        }
        assert_eq!(s.errors, 3);
    }

    #[test]
    fn subscriptions_merge_and_unsubscribe() {
        let t = table();
        let mut s = ClientState::new();
        let a = handle_frame(&mut s, &t, br#"{"op":"subscribe","id":"a","topic":"/joint_states","throttle_rate":100,"queue_length":1}"#);
        assert_eq!(
            a,
            vec![Action::Subscribe {
                topic: "/joint_states".into(),
                throttle_ms: 100,
                queue_length: 1
            }]
        );
        let a = handle_frame(&mut s, &t, br#"{"op":"subscribe","id":"b","topic":"/joint_states","throttle_rate":20,"queue_length":0}"#);
        assert_eq!(
            a,
            vec![Action::Subscribe {
                topic: "/joint_states".into(),
                throttle_ms: 20,
                queue_length: 1
            }]
        );
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"unsubscribe","id":"b","topic":"/joint_states"}"#,
        );
        assert_eq!(
            a,
            vec![Action::Subscribe {
                topic: "/joint_states".into(),
                throttle_ms: 100,
                queue_length: 1
            }]
        );
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"unsubscribe","topic":"/joint_states"}"#,
        );
        assert_eq!(
            a,
            vec![Action::Unsubscribe {
                topic: "/joint_states".into()
            }]
        );
        let a = handle_frame(&mut s, &t, br#"{"op":"subscribe","topic":"/tf"}"#);
        assert_eq!(replies(&a)[0]["level"], "warning");
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"subscribe","topic":"/joint_states","compression":"png"}"#,
        );
        assert_eq!(replies(&a)[0]["level"], "error");
    }

    #[test]
    fn set_level_suppresses_warnings_but_counts() {
        let t = table();
        let mut s = ClientState::new();
        handle_frame(&mut s, &t, br#"{"op":"set_level","level":"error"}"#);
        let a = handle_frame(&mut s, &t, br#"{"op":"subscribe","topic":"/tf"}"#);
        assert!(a.is_empty());
        assert_eq!(s.errors, 1);
    }

    #[test]
    fn services() {
        let t = table();
        let mut s = ClientState::new();
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"call_service","id":"c:1","service":"/rosapi/topics","args":{}}"#,
        );
        let r = &replies(&a)[0];
        assert_eq!(r["op"], "service_response");
        assert_eq!(r["result"], true);
        assert_eq!(r["id"], "c:1");
        assert!(
            r["values"]["topics"]
                .as_array()
                .unwrap()
                .contains(&json!("/joint_states"))
        );
        assert!(
            r["values"]["types"]
                .as_array()
                .unwrap()
                .contains(&json!("sensor_msgs/msg/JointState"))
        );
        let a = handle_frame(&mut s, &t, br#"{"op":"call_service","id":"g","service":"/rosapi/get_param","args":{"name":"/robot_description"}}"#);
        assert_eq!(
            a,
            vec![Action::GetParam {
                id: Some(json!("g")),
                service: "/rosapi/get_param".into()
            }]
        );
        let p: Value = serde_json::from_str(&param_response(
            "/rosapi/get_param",
            Some(&json!("g")),
            Ok("<robot/>"),
        ))
        .unwrap();
        assert_eq!(p["values"]["value"], "\"<robot/>\"");
        let a = handle_frame(&mut s, &t, br#"{"op":"call_service","service":"/x"}"#);
        let r = replies(&a);
        assert_eq!(r.len(), 2);
        assert_eq!(r[1]["result"], false);
    }

    #[test]
    fn estop_as_bool_or_string() {
        let t = table();
        let mut s = ClientState::new();
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"publish","topic":"/teleop/estop","msg":{"data":"hand slipped"}}"#,
        );
        assert_eq!(
            a,
            vec![Action::Inbound(Inbound::Estop("hand slipped".into()))]
        );
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"publish","topic":"/teleop/estop","msg":{"data":true}}"#,
        );
        assert!(matches!(a.as_slice(), [Action::Inbound(Inbound::Estop(_))]));
        let a = handle_frame(
            &mut s,
            &t,
            br#"{"op":"publish","topic":"/teleop/estop","msg":{"data":false}}"#,
        );
        assert!(matches!(a.as_slice(), [Action::Reply(_)]));
    }

    #[test]
    fn arbitrary_bytes_never_panic() {
        use proptest::prelude::*;
        let t = table();
        proptest!(|(bytes in proptest::collection::vec(any::<u8>(), 0..256))| {
            let mut s = ClientState::new();
            let _ = handle_frame(&mut s, &t, &bytes);
        });
        let ops = [
            "advertise",
            "publish",
            "subscribe",
            "unsubscribe",
            "call_service",
            "set_level",
            "x",
        ];
        let vals = [
            json!(null),
            json!(1),
            json!(-1.5),
            json!("s"),
            json!([]),
            json!({}),
            json!({"data": [1]}),
            json!({"pose": {"position": {"x": 1e308}, "orientation": {"w": 1e308}}}),
        ];
        let mut s = ClientState::new();
        for op in ops {
            for topic in [
                "/teleop/target_pose",
                "/teleop/engage",
                "/joint_states",
                "/teleop/estop",
            ] {
                for v in &vals {
                    for key in [
                        "msg",
                        "type",
                        "throttle_rate",
                        "queue_length",
                        "args",
                        "level",
                    ] {
                        let f = json!({"op": op, "topic": topic, key: v, "service": "/rosapi/get_param"});
                        let _ = handle_frame(&mut s, &t, f.to_string().as_bytes());
                    }
                }
            }
        }
    }
}
