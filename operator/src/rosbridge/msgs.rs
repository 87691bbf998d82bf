//! ROS message JSON shapes used on the rosbridge side: parsing what Unity sends (either header
//! style, missing fields tolerated where ROS# and roslibpy omit them) and building what Unity
//! receives (in the configured [`HeaderStyle`]).
//!
//! Pure functions over `serde_json::Value`; no I/O. Parsing never panics: every shape error is a
//! [`MsgError`] naming the field.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde_json::{Map, Value, json};
use teleop_protocol::messages::{EePose, JointState, Wrench};

/// Header stamp style of outbound messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HeaderStyle {
    /// `{"seq", "stamp": {"secs", "nsecs"}, "frame_id"}`, type names `pkg/Type`.
    Ros1,
    /// `{"stamp": {"sec", "nanosec"}, "frame_id"}`, type names `pkg/msg/Type`.
    #[default]
    Ros2,
}

impl HeaderStyle {
    /// The config spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ros1 => "ros1",
            Self::Ros2 => "ros2",
        }
    }

    /// The type name of `pkg/Type` in this style (`pkg/Type` or `pkg/msg/Type`).
    pub fn type_name(self, canonical: &str) -> String {
        match (self, canonical.split_once('/')) {
            (Self::Ros2, Some((pkg, ty))) => format!("{pkg}/msg/{ty}"),
            _ => canonical.to_owned(),
        }
    }
}

/// Why a ROS message JSON does not have the expected shape.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MsgError {
    /// A required field is absent.
    #[error("field {0} is missing")]
    Missing(String),
    /// A field has the wrong JSON type or a non-finite value.
    #[error("field {field} must be {expected}")]
    Type {
        /// Path of the field.
        field: String,
        /// What was expected.
        expected: &'static str,
    },
    /// The orientation quaternion is zero or far from unit norm.
    #[error("orientation has norm {0:.4}; expected a unit quaternion")]
    BadQuaternion(f64),
}

/// Canonical `pkg/Type` form of a type name given as `pkg/Type` or `pkg/msg/Type`.
pub fn canonical_type(name: &str) -> String {
    let mut parts = name.trim().split('/');
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(pkg), Some("msg" | "srv"), Some(ty), None) => format!("{pkg}/{ty}"),
        _ => name.trim().to_owned(),
    }
}

fn field<'a>(v: &'a Value, path: &str, key: &str) -> Result<&'a Value, MsgError> {
    match v.get(key) {
        Some(Value::Null) | None => Err(MsgError::Missing(join(path, key))),
        Some(x) => Ok(x),
    }
}

fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_owned()
    } else {
        format!("{path}.{key}")
    }
}

fn num(v: &Value, path: &str, key: &str) -> Result<f64, MsgError> {
    let x = field(v, path, key)?;
    match x.as_f64() {
        Some(f) if f.is_finite() => Ok(f),
        _ => Err(MsgError::Type {
            field: join(path, key),
            expected: "a finite number",
        }),
    }
}

/// Numeric field with a default when absent (ROS# may drop zero fields; nulls are tolerated).
fn num_or(v: &Value, path: &str, key: &str, default: f64) -> Result<f64, MsgError> {
    match v.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(_) => num(v, path, key),
    }
}

/// A header stamp in either style (`sec|secs`, `nanosec|nsecs`), as ns since the Unix epoch.
/// `None` if the message has no header or no stamp (rosbridge then means "now").
pub fn parse_stamp(msg: &Value) -> Result<Option<u64>, MsgError> {
    let Some(stamp) = msg.get("header").and_then(|h| h.get("stamp")) else {
        return Ok(None);
    };
    if stamp.is_null() {
        return Ok(None);
    }
    let int = |keys: [&str; 2]| -> Result<u64, MsgError> {
        for k in keys {
            match stamp.get(k) {
                None | Some(Value::Null) => continue,
                Some(x) => {
                    return x.as_u64().ok_or_else(|| MsgError::Type {
                        field: format!("header.stamp.{k}"),
                        expected: "a non-negative integer",
                    });
                }
            }
        }
        Ok(0)
    };
    let secs = int(["sec", "secs"])?;
    let nsecs = int(["nanosec", "nsecs"])?;
    Ok(Some(
        secs.saturating_mul(1_000_000_000).saturating_add(nsecs),
    ))
}

/// `geometry_msgs/Pose` JSON → isometry (quaternion renormalised; zero or far-off norm refused).
pub fn parse_pose(pose: &Value, path: &str) -> Result<Isometry3<f64>, MsgError> {
    let pos = field(pose, path, "position")?;
    let ori = field(pose, path, "orientation")?;
    let pp = join(path, "position");
    let op = join(path, "orientation");
    let (x, y, z) = (
        num_or(pos, &pp, "x", 0.0)?,
        num_or(pos, &pp, "y", 0.0)?,
        num_or(pos, &pp, "z", 0.0)?,
    );
    let q = Quaternion::new(
        num_or(ori, &op, "w", 0.0)?,
        num_or(ori, &op, "x", 0.0)?,
        num_or(ori, &op, "y", 0.0)?,
        num_or(ori, &op, "z", 0.0)?,
    );
    let n = q.norm();
    if !(0.9..=1.1).contains(&n) {
        return Err(MsgError::BadQuaternion(n));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_quaternion(q),
    ))
}

/// `geometry_msgs/PoseStamped` → (pose, stamp).
pub fn parse_pose_stamped(msg: &Value) -> Result<(Isometry3<f64>, Option<u64>), MsgError> {
    let stamp = parse_stamp(msg)?;
    Ok((parse_pose(field(msg, "", "pose")?, "pose")?, stamp))
}

/// `std_msgs/Bool` → bool.
pub fn parse_bool(msg: &Value) -> Result<bool, MsgError> {
    field(msg, "", "data")?.as_bool().ok_or(MsgError::Type {
        field: "data".into(),
        expected: "a boolean",
    })
}

/// `std_msgs/Float32` (or Float64) → f64.
pub fn parse_float(msg: &Value) -> Result<f64, MsgError> {
    num(msg, "", "data")
}

/// `std_msgs/String` → text.
pub fn parse_string(msg: &Value) -> Result<String, MsgError> {
    match msg.get("data") {
        None | Some(Value::Null) => Ok(String::new()),
        Some(Value::String(s)) => Ok(s.clone()),
        Some(_) => Err(MsgError::Type {
            field: "data".into(),
            expected: "a string",
        }),
    }
}

/// `sensor_msgs/Joy` → (axes, buttons).
pub fn parse_joy(msg: &Value) -> Result<(Vec<f64>, Vec<i64>), MsgError> {
    let list = |key: &'static str| -> Result<&[Value], MsgError> {
        match msg.get(key) {
            None | Some(Value::Null) => Ok(&[]),
            Some(Value::Array(a)) => Ok(a.as_slice()),
            Some(_) => Err(MsgError::Type {
                field: key.into(),
                expected: "an array",
            }),
        }
    };
    let axes = list("axes")?
        .iter()
        .enumerate()
        .map(|(i, a)| {
            a.as_f64()
                .filter(|f| f.is_finite())
                .ok_or_else(|| MsgError::Type {
                    field: format!("axes[{i}]"),
                    expected: "a finite number",
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let buttons = list("buttons")?
        .iter()
        .enumerate()
        .map(|(i, b)| {
            b.as_i64()
                .or_else(|| b.as_bool().map(i64::from))
                .ok_or_else(|| MsgError::Type {
                    field: format!("buttons[{i}]"),
                    expected: "an integer",
                })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((axes, buttons))
}

/// An outbound header in `style`, stamped `t_ns`, with `seq` for ROS 1.
pub fn header(style: HeaderStyle, t_ns: u64, seq: u64, frame_id: &str) -> Value {
    let sec = t_ns / 1_000_000_000;
    let nsec = t_ns % 1_000_000_000;
    match style {
        HeaderStyle::Ros1 => json!({
            "seq": seq, "stamp": {"secs": sec, "nsecs": nsec}, "frame_id": frame_id
        }),
        HeaderStyle::Ros2 => json!({
            "stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id
        }),
    }
}

fn xyz(v: &[f64; 3]) -> Value {
    json!({"x": v[0], "y": v[1], "z": v[2]})
}

/// `sensor_msgs/JointState` from the site's [`JointState`] (effort left empty).
pub fn joint_state_msg(style: HeaderStyle, js: &JointState) -> Value {
    json!({
        "header": header(style, js.t_ns, js.seq, ""),
        "name": js.name,
        "position": js.position,
        "velocity": js.velocity,
        "effort": [],
    })
}

/// `geometry_msgs/WrenchStamped` from the site's [`Wrench`].
pub fn wrench_msg(style: HeaderStyle, w: &Wrench, seq: u64) -> Value {
    json!({
        "header": header(style, w.t_ns, seq, &w.frame),
        "wrench": {"force": xyz(&w.force), "torque": xyz(&w.torque)},
    })
}

/// `geometry_msgs/PoseStamped` of the measured pose in an [`EePose`].
pub fn ee_pose_msg(style: HeaderStyle, e: &EePose, seq: u64) -> Value {
    pose_stamped_msg(style, e.t_ns, seq, &e.frame, &e.measured)
}

/// `geometry_msgs/PoseStamped` of `pose` in `frame`, stamped `t_ns`.
pub fn pose_stamped_msg(
    style: HeaderStyle,
    t_ns: u64,
    seq: u64,
    frame: &str,
    pose: &teleop_protocol::messages::Pose,
) -> Value {
    let q = &pose.q;
    json!({
        "header": header(style, t_ns, seq, frame),
        "pose": {
            "position": xyz(&pose.p),
            "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
        },
    })
}

/// `std_msgs/String`.
pub fn string_msg(text: &str) -> Value {
    let mut m = Map::new();
    m.insert("data".into(), Value::String(text.to_owned()));
    Value::Object(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_header_styles_parse() {
        let r1 = json!({"header": {"seq": 3, "stamp": {"secs": 2, "nsecs": 5}, "frame_id": "b"}});
        let r2 = json!({"header": {"stamp": {"sec": 2, "nanosec": 5}, "frame_id": "b"}});
        assert_eq!(parse_stamp(&r1).unwrap(), Some(2_000_000_005));
        assert_eq!(parse_stamp(&r2).unwrap(), Some(2_000_000_005));
        assert_eq!(parse_stamp(&json!({})).unwrap(), None);
        assert!(parse_stamp(&json!({"header": {"stamp": {"sec": -1}}})).is_err());
    }

    #[test]
    fn header_out_styles() {
        let h1 = header(HeaderStyle::Ros1, 3_000_000_007, 9, "base");
        assert_eq!(h1["stamp"]["secs"], 3);
        assert_eq!(h1["stamp"]["nsecs"], 7);
        assert_eq!(h1["seq"], 9);
        let h2 = header(HeaderStyle::Ros2, 3_000_000_007, 9, "base");
        assert_eq!(h2["stamp"]["sec"], 3);
        assert_eq!(h2["stamp"]["nanosec"], 7);
        assert!(h2.get("seq").is_none());
    }

    #[test]
    fn type_names() {
        assert_eq!(
            canonical_type("geometry_msgs/msg/PoseStamped"),
            "geometry_msgs/PoseStamped"
        );
        assert_eq!(
            canonical_type("geometry_msgs/PoseStamped"),
            "geometry_msgs/PoseStamped"
        );
        assert_eq!(canonical_type("rosapi/srv/Topics"), "rosapi/Topics");
        assert_eq!(
            HeaderStyle::Ros2.type_name("std_msgs/String"),
            "std_msgs/msg/String"
        );
        assert_eq!(
            HeaderStyle::Ros1.type_name("std_msgs/String"),
            "std_msgs/String"
        );
    }

    #[test]
    fn pose_parse_and_errors() {
        let m = json!({"pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0},
                                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}});
        let (p, s) = parse_pose_stamped(&m).unwrap();
        assert_eq!(s, None);
        assert!((p.translation.vector.y - 2.0).abs() < 1e-12);
        let zero_q = json!({"pose": {"position": {}, "orientation": {}}});
        assert!(matches!(
            parse_pose_stamped(&zero_q),
            Err(MsgError::BadQuaternion(_))
        ));
        let bad = json!({"pose": {"position": {"x": "a"}, "orientation": {"w": 1}}});
        assert!(matches!(
            parse_pose_stamped(&bad),
            Err(MsgError::Type { .. })
        ));
        assert!(matches!(
            parse_pose_stamped(&json!({})),
            Err(MsgError::Missing(_))
        ));
    }

    #[test]
    fn joy_accepts_bool_buttons_rejects_strings() {
        let (a, b) = parse_joy(&json!({"axes": [0.5], "buttons": [1, true, 0]})).unwrap();
        assert_eq!(a, vec![0.5]);
        assert_eq!(b, vec![1, 1, 0]);
        assert!(parse_joy(&json!({"axes": ["x"]})).is_err());
    }
}
