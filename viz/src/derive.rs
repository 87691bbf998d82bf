//! The messages of the channels, built from what the site knows: pure functions, the time
//! passed in. The recorder and both live servers call these and nothing else, so a message is
//! byte-for-byte the same recorded and live.
//!
//! Owns: the JSON of `foxglove.PoseInFrame`, `JointState`, `Wrench`, `foxglove.FrameTransforms`
//! and the robot description, and the URDF's transform tree ([`TfTree`]).
//! Must never: do I/O, panic on outside input (a URDF or a joint vector from the network), or
//! put a non-finite number on the wire (JSON has none; such a frame is left out).

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use serde_json::{Value, json};
use teleop_protocol::messages::Pose;

/// The frame every pose is in (the URDF root of the RV-5AS).
pub const BASE_FRAME: &str = "base";
/// `/tf` child frame of the operator's target pose.
pub const TARGET_FRAME: &str = "target";
/// `/tf` child frame of the commanded (filtered, sent) pose.
pub const COMMANDED_FRAME: &str = "commanded";

/// Why a URDF cannot give a transform tree.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TfError {
    /// The text is not a URDF.
    #[error("URDF parse error: {0}")]
    Parse(#[source] urdf_rs::UrdfError),
    /// A joint's origin or axis is not finite (or the axis is zero).
    #[error("joint `{joint}`: {reason}")]
    Joint {
        /// Joint name.
        joint: String,
        /// What is wrong.
        reason: &'static str,
    },
}

fn stamp(t_ns: u64) -> Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

/// A pose as `foxglove.PoseInFrame` JSON in the `base` frame.
pub fn pose_in_frame(t_ns: u64, p: &Pose) -> Vec<u8> {
    json!({
        "timestamp": stamp(t_ns),
        "frame_id": BASE_FRAME,
        "pose": {
            "position": {"x": p.p[0], "y": p.p[1], "z": p.p[2]},
            "orientation": {"x": p.q[0], "y": p.q[1], "z": p.q[2], "w": p.q[3]},
        }
    })
    .to_string()
    .into_bytes()
}

/// A `JointState` (docs/CONTRACT.md §5) as JSON.
pub fn joint_state<S: AsRef<str>>(
    t_ns: u64,
    seq: u64,
    names: &[S],
    position_rad: &[f64],
    velocity_rad_s: &[f64],
) -> Vec<u8> {
    let names: Vec<&str> = names.iter().map(AsRef::as_ref).collect();
    json!({"t_ns": t_ns, "seq": seq, "name": names,
           "position": position_rad, "velocity": velocity_rad_s})
    .to_string()
    .into_bytes()
}

/// The joint command sent (`/site/joint_command`): a `JointState` plus `hand_out`, the hand-output
/// bits sent with it (`null` when the site had no hand value: the controller keeps its outputs).
pub fn joint_command<S: AsRef<str>>(
    t_ns: u64,
    seq: u64,
    names: &[S],
    position_rad: &[f64],
    velocity_rad_s: &[f64],
    hand_out: Option<u16>,
) -> Vec<u8> {
    let names: Vec<&str> = names.iter().map(AsRef::as_ref).collect();
    json!({"t_ns": t_ns, "seq": seq, "name": names,
           "position": position_rad, "velocity": velocity_rad_s, "hand_out": hand_out})
    .to_string()
    .into_bytes()
}

/// A `Wrench` (N, N·m) in the tool frame as JSON; `w` is `[fx, fy, fz, tx, ty, tz]`.
pub fn wrench(t_ns: u64, w: &[f64; 6]) -> Vec<u8> {
    json!({"t_ns": t_ns, "frame": "tool",
           "force": [w[0], w[1], w[2]], "torque": [w[3], w[4], w[5]]})
    .to_string()
    .into_bytes()
}

/// The robot description message, `{"data": "<robot …"}`.
pub fn robot_description(urdf: &str) -> Vec<u8> {
    json!({ "data": urdf }).to_string().into_bytes()
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Motion {
    Fixed,
    Rotate(Unit<Vector3<f64>>),
    Slide(Unit<Vector3<f64>>),
}

#[derive(Debug, Clone, PartialEq)]
struct TfJoint {
    name: String,
    parent: String,
    child: String,
    origin: Isometry3<f64>,
    motion: Motion,
}

/// The URDF's joints as parent → child transforms: `/tf` carries one per joint (so one per
/// link but the root) at the measured joint values, and Foxglove composes them, as it would
/// `robot_state_publisher`'s.
#[derive(Debug, Clone, PartialEq)]
pub struct TfTree {
    root: String,
    joints: Vec<TfJoint>,
}

fn finite(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl TfTree {
    /// The tree of `urdf` (outside input: every problem is a typed error). Revolute and
    /// continuous joints rotate about their axis, prismatic ones slide along it, the rest are
    /// fixed. The root is the link that is no joint's child (the first such, if several).
    pub fn from_urdf(urdf: &str) -> Result<TfTree, TfError> {
        let robot = urdf_rs::read_from_string(urdf).map_err(TfError::Parse)?;
        let mut joints = Vec::with_capacity(robot.joints.len());
        for j in &robot.joints {
            let bad = |reason| TfError::Joint {
                joint: j.name.clone(),
                reason,
            };
            if !finite(&j.origin.xyz) || !finite(&j.origin.rpy) {
                return Err(bad("non-finite origin"));
            }
            let [x, y, z] = j.origin.xyz.0;
            let [r, p, yaw] = j.origin.rpy.0;
            let origin = Isometry3::from_parts(
                Translation3::new(x, y, z),
                UnitQuaternion::from_euler_angles(r, p, yaw),
            );
            let axis = || {
                let a = Vector3::from(j.axis.xyz.0);
                if finite(&j.axis.xyz) && a.norm() > 1e-9 {
                    Ok(Unit::new_normalize(a))
                } else {
                    Err(bad("axis must be a finite non-zero vector"))
                }
            };
            let motion = match j.joint_type {
                urdf_rs::JointType::Revolute | urdf_rs::JointType::Continuous => {
                    Motion::Rotate(axis()?)
                }
                urdf_rs::JointType::Prismatic => Motion::Slide(axis()?),
                _ => Motion::Fixed,
            };
            joints.push(TfJoint {
                name: j.name.clone(),
                parent: j.parent.link.clone(),
                child: j.child.link.clone(),
                origin,
                motion,
            });
        }
        let root = robot
            .links
            .iter()
            .map(|l| l.name.as_str())
            .find(|l| !joints.iter().any(|j| j.child == *l))
            .unwrap_or(BASE_FRAME)
            .to_owned();
        Ok(TfTree { root, joints })
    }

    /// The root link (the frame the poses are in).
    pub fn root(&self) -> &str {
        &self.root
    }

    /// The joints' names, in URDF order.
    pub fn joint_names(&self) -> impl Iterator<Item = &str> {
        self.joints.iter().map(|j| j.name.as_str())
    }

    /// The parent → child transform of every joint at the joint values `position` (by `names`;
    /// a joint not named stays at zero), in URDF order, as `(parent, child, transform)`.
    pub fn transforms<S: AsRef<str>>(
        &self,
        names: &[S],
        position: &[f64],
    ) -> Vec<(&str, &str, Isometry3<f64>)> {
        let value = |joint: &str| {
            names
                .iter()
                .position(|n| n.as_ref() == joint)
                .and_then(|i| position.get(i).copied())
                .unwrap_or(0.0)
        };
        self.joints
            .iter()
            .map(|j| {
                let moved = match j.motion {
                    Motion::Fixed => Isometry3::identity(),
                    Motion::Rotate(a) => Isometry3::from_parts(Translation3::identity(), {
                        UnitQuaternion::from_axis_angle(&a, value(&j.name))
                    }),
                    Motion::Slide(a) => Isometry3::from_parts(
                        Translation3::from(a.into_inner() * value(&j.name)),
                        UnitQuaternion::identity(),
                    ),
                };
                (j.parent.as_str(), j.child.as_str(), j.origin * moved)
            })
            .collect()
    }

    /// `/tf` at `t_ns`: every joint's transform at the measured joints, then the target and
    /// commanded frames under the root when given. A transform with a non-finite number
    /// (a NaN joint value from a broken source) is left out, never sent.
    pub fn frame_transforms<S: AsRef<str>>(
        &self,
        t_ns: u64,
        names: &[S],
        position_rad: &[f64],
        target: Option<&Pose>,
        commanded: Option<&Pose>,
    ) -> Vec<u8> {
        let ts = stamp(t_ns);
        let mut out: Vec<Value> = Vec::with_capacity(self.joints.len() + 2);
        let mut push = |parent: &str, child: &str, p: [f64; 3], q: [f64; 4]| {
            if p.iter().chain(q.iter()).all(|x| x.is_finite()) {
                out.push(json!({
                    "timestamp": ts,
                    "parent_frame_id": parent,
                    "child_frame_id": child,
                    "translation": {"x": p[0], "y": p[1], "z": p[2]},
                    "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
                }));
            }
        };
        for (parent, child, t) in self.transforms(names, position_rad) {
            let v = t.translation.vector;
            let q = t.rotation.coords;
            push(parent, child, [v.x, v.y, v.z], [q.x, q.y, q.z, q.w]);
        }
        for (child, pose) in [(TARGET_FRAME, target), (COMMANDED_FRAME, commanded)] {
            if let Some(p) = pose {
                push(&self.root, child, p.p, p.q);
            }
        }
        json!({ "transforms": out }).to_string().into_bytes()
    }

    /// Composes the transforms from the root to `link` at `position` (what a viewer does with
    /// `/tf`): `None` if `link` is not in the tree.
    pub fn pose_of<S: AsRef<str>>(
        &self,
        link: &str,
        names: &[S],
        position: &[f64],
    ) -> Option<Isometry3<f64>> {
        let tf = self.transforms(names, position);
        let by_child: BTreeMap<&str, (&str, Isometry3<f64>)> =
            tf.iter().map(|(p, c, t)| (*c, (*p, *t))).collect();
        let mut at = link;
        let mut pose = Isometry3::identity();
        for _ in 0..=tf.len() {
            if at == self.root {
                return Some(pose);
            }
            let (parent, t) = by_child.get(at)?;
            pose = t * pose;
            at = *parent;
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TWO: &str = r#"<robot name="r">
      <link name="a"/><link name="b"/><link name="c"/>
      <joint name="j1" type="revolute"><parent link="a"/><child link="b"/>
        <origin xyz="0 0 1" rpy="0 0 0"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      <joint name="j2" type="fixed"><parent link="b"/><child link="c"/>
        <origin xyz="1 0 0" rpy="0 0 0"/></joint>
    </robot>"#;

    #[test]
    fn transforms_rotate_about_the_axis_and_compose_to_the_link_pose() {
        let t = TfTree::from_urdf(TWO).unwrap();
        assert_eq!(t.root(), "a");
        let half_pi = std::f64::consts::FRAC_PI_2;
        let c = t.pose_of("c", &["j1"], &[half_pi]).unwrap();
        let p = c.translation.vector;
        assert!((p - Vector3::new(0.0, 1.0, 1.0)).norm() < 1e-12, "{p}");
        assert!(t.pose_of("nowhere", &["j1"], &[0.0]).is_none());
    }

    #[test]
    fn frame_transforms_have_every_joint_and_the_pose_frames() {
        let t = TfTree::from_urdf(TWO).unwrap();
        let pose = Pose {
            p: [0.1, 0.2, 0.3],
            q: [0.0, 0.0, 0.0, 1.0],
        };
        let v: Value = serde_json::from_slice(&t.frame_transforms(
            1_500_000_000,
            &["j1"],
            &[0.5],
            Some(&pose),
            None,
        ))
        .unwrap();
        let tf = v["transforms"].as_array().unwrap();
        let children: Vec<&str> = tf
            .iter()
            .map(|x| x["child_frame_id"].as_str().unwrap())
            .collect();
        assert_eq!(children, ["b", "c", TARGET_FRAME]);
        assert_eq!(tf[2]["parent_frame_id"], "a");
        assert_eq!(tf[0]["timestamp"]["sec"], 1);
        assert_eq!(tf[0]["timestamp"]["nsec"], 500_000_000);
    }

    #[test]
    fn a_nan_joint_leaves_its_transform_out_and_bad_urdf_is_an_error() {
        let t = TfTree::from_urdf(TWO).unwrap();
        let v: Value =
            serde_json::from_slice(&t.frame_transforms(0, &["j1"], &[f64::NAN], None, None))
                .unwrap();
        let tf = v["transforms"].as_array().unwrap();
        assert_eq!(tf.len(), 1, "only the fixed joint is left: {v}");
        assert!(matches!(
            TfTree::from_urdf("<robot"),
            Err(TfError::Parse(_))
        ));
        let zero = TWO.replace(r#"<axis xyz="0 0 1"/>"#, r#"<axis xyz="0 0 0"/>"#);
        assert!(matches!(
            TfTree::from_urdf(&zero),
            Err(TfError::Joint { joint, .. }) if joint == "j1"
        ));
    }
}
