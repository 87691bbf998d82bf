//! Kinematics of the serial 6-axis arm (the MELFA RV-5AS by default).
//!
//! # What this module owns
//! - Turning URDF *text* into a validated [`Chain`]: exactly six revolute joints in one serial
//!   chain (fixed joints are folded into the neighbouring transforms), finite origins, unit axes,
//!   finite position / velocity / acceleration limits.
//! - The embedded robot description `assets/rv5as.urdf` ([`Chain::rv5as`], [`Chain::urdf_text`]).
//! - Forward kinematics ([`Chain::fk_flange`], [`Chain::fk_tool`]), the geometric Jacobian at the
//!   tool point ([`Chain::jacobian`], [`Chain::fk_and_jacobian`]), conditioning measures
//!   ([`manipulability`], [`condition_number`]), the damped-least-squares differential IK step
//!   ([`Chain::dls_step`]) and the iterative position IK ([`Chain::ik`]).
//! - The IK branch of a configuration ([`Chain::branch`]: shoulder front/back, elbow up/down,
//!   wrist flip, as signed distances to the three singularities of a spherical-wrist arm).
//!
//! # What it must never do
//! - No I/O of any kind: it parses only the text it is given (the embedded asset is compiled in).
//! - No heap allocation, locking or logging in `fk_*`, `jacobian`, `fk_and_jacobian`,
//!   `dls_step` or `ik`: they run on the 3.5 ms controller path. Everything is fixed-size
//!   `nalgebra` on the stack, in `f64`.
//! - No panics on outside input: URDF text and poses / joint vectors from the network are
//!   validated and rejected with typed errors.
//!
//! # Conventions
//! SI units everywhere (m, rad, s); names carry the unit (`_m`, `_rad`, `_rad_s`). Frames: `base`
//! (URDF root, z up), `flange` (URDF tip link) and `tool` = flange · TCP offset ([`Chain::tool`]).
//! Twists and Jacobian rows are ordered `[v_x, v_y, v_z, ω_x, ω_y, ω_z]`, both expressed in the
//! base frame, with `v` the velocity of the tool point.

mod fk;
mod ik;
#[cfg(test)]
mod tests;

use nalgebra::{Isometry3, Translation3, Unit, UnitQuaternion, Vector3};
use thiserror::Error;

pub use fk::{DampingLaw, condition_number, dls_solve, manipulability};
pub use ik::{IkError, IkOptions, LimitPolicy};

/// Joint vector, one entry per joint J1..J6, in radians.
pub type Joints = [f64; 6];

/// Number of joints of the chain (fixed: the arm is a 6-axis serial manipulator).
pub const DOF: usize = 6;

/// The embedded RV-5AS description (see the header comment of the file for its sources).
pub const RV5AS_URDF: &str = include_str!("../../assets/rv5as.urdf");

/// Per-joint limits, index 0 = J1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    /// Lower position limit (rad).
    pub lower_rad: Joints,
    /// Upper position limit (rad).
    pub upper_rad: Joints,
    /// Maximum joint speed magnitude (rad/s), from the URDF `velocity` attribute.
    pub max_vel_rad_s: Joints,
    /// Maximum joint acceleration magnitude (rad/s²), from the URDF 1.2 `acceleration` attribute
    /// (for the RV-5AS: the MoveIt `joint_limits.yaml` values, docs/reference/melfa.md §5.1).
    pub max_acc_rad_s2: Joints,
}

impl JointLimits {
    /// `Ok` iff every `q[i]` is finite and `lower_rad[i] + margin_rad <= q[i] <= upper_rad[i] - margin_rad`.
    /// The first offending joint is reported.
    pub fn check(&self, q: &Joints, margin_rad: f64) -> Result<(), KinematicsError> {
        for (i, &v) in q.iter().enumerate() {
            if !v.is_finite() {
                return Err(KinematicsError::NonFinite {
                    what: "joint position",
                });
            }
            if v < self.lower_rad[i] + margin_rad || v > self.upper_rad[i] - margin_rad {
                return Err(KinematicsError::OutOfLimits {
                    joint: i,
                    value_rad: v,
                    lower_rad: self.lower_rad[i],
                    upper_rad: self.upper_rad[i],
                });
            }
        }
        Ok(())
    }

    /// Clamps `q` into `[lower + margin, upper - margin]` joint by joint (NaN stays NaN).
    pub fn clamp(&self, q: &Joints, margin_rad: f64) -> Joints {
        let mut out = *q;
        for (i, v) in out.iter_mut().enumerate() {
            let lo = self.lower_rad[i] + margin_rad;
            let hi = self.upper_rad[i] - margin_rad;
            if lo <= hi {
                *v = v.clamp(lo, hi);
            } else {
                *v = 0.5 * (self.lower_rad[i] + self.upper_rad[i]);
            }
        }
        out
    }
}

/// Errors from building a chain or checking joint vectors.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum KinematicsError {
    /// The URDF text could not be parsed.
    #[error("URDF parse error: {message}")]
    Parse {
        /// Parser message.
        message: String,
    },
    /// The URDF tree is not one serial chain (branches, several roots, cycles, dangling links).
    #[error("URDF is not a serial chain: {reason}")]
    NotSerial {
        /// What is wrong.
        reason: String,
    },
    /// A joint type other than `revolute` or `fixed`.
    #[error(
        "joint `{joint}` has unsupported type {joint_type} (only revolute and fixed are allowed)"
    )]
    UnsupportedJoint {
        /// Joint name.
        joint: String,
        /// Its URDF type.
        joint_type: String,
    },
    /// The chain does not have exactly six revolute joints.
    #[error("expected exactly {DOF} revolute joints, found {found}")]
    WrongDof {
        /// How many revolute joints the chain has.
        found: usize,
    },
    /// A joint's origin, axis or limits are invalid.
    #[error("joint `{joint}`: {reason}")]
    InvalidJoint {
        /// Joint name.
        joint: String,
        /// What is wrong.
        reason: String,
    },
    /// A value that must be finite is NaN or infinite.
    #[error("non-finite {what}")]
    NonFinite {
        /// What was non-finite.
        what: &'static str,
    },
    /// A joint position lies outside its limits (minus the requested margin).
    #[error(
        "joint {joint} at {value_rad} rad is outside [{lower_rad}, {upper_rad}] rad (with margin)"
    )]
    OutOfLimits {
        /// Joint index, 0 = J1.
        joint: usize,
        /// Offending value (rad).
        value_rad: f64,
        /// Lower limit (rad).
        lower_rad: f64,
        /// Upper limit (rad).
        upper_rad: f64,
    },
}

/// Geometry of an in-line arm with a spherical wrist (the RV-5AS): joint axes z, y, y, z, y, z,
/// all offsets along z, no rotations in the origins. Detected at construction; enables the
/// closed-form IK seed and the exact wrist-centre reach test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SphericalWrist {
    /// Height of the J2 axis above the base origin (m).
    pub d1_m: f64,
    /// J2 → J3 (upper arm) length (m).
    pub a2_m: f64,
    /// J3 → wrist centre (J5) length (m).
    pub d4_m: f64,
    /// Wrist centre → flange length (m).
    pub d6_m: f64,
}

/// Where a configuration sits relative to the three singularities of an in-line spherical-wrist
/// arm (the RV-5AS): each field is a signed indicator whose sign is the IK branch and whose
/// magnitude falls to zero at that singularity. Crossing zero = changing branch.
///
/// - `shoulder_m`: signed horizontal distance of the wrist centre from the J1 axis, in the arm
///   plane (`x·cos q1 + y·sin q1`): front (+) or over the back (−); 0 = shoulder singularity.
/// - `elbow`: `sin q3`: elbow up / down; 0 = arm stretched (the edge of the reach).
/// - `wrist`: `sin q5`: wrist flip; 0 = J4 and J6 aligned (wrist singularity).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Branch {
    /// Wrist centre in front of (+) or behind (−) the J1 axis, m.
    pub shoulder_m: f64,
    /// `sin q3`.
    pub elbow: f64,
    /// `sin q5`.
    pub wrist: f64,
}

impl Branch {
    /// True if some indicator changes sign (or leaves zero the other way) between `self` and
    /// `next`: the two configurations lie on different IK branches.
    pub fn differs(&self, next: &Branch) -> bool {
        let flip = |a: f64, b: f64| (a > 0.0 && b < 0.0) || (a < 0.0 && b > 0.0);
        flip(self.shoulder_m, next.shoulder_m)
            || flip(self.elbow, next.elbow)
            || flip(self.wrist, next.wrist)
    }

    /// The nearest singularity, normalised: `(shoulder_m / (a2 + d4), elbow, wrist)` in
    /// magnitude; returns which one is nearest (0 shoulder, 1 elbow, 2 wrist) and its value.
    pub fn nearest(&self, arm_length_m: f64) -> (usize, f64) {
        let s = if arm_length_m > 0.0 {
            (self.shoulder_m / arm_length_m).abs()
        } else {
            self.shoulder_m.abs()
        };
        let v = [s, self.elbow.abs(), self.wrist.abs()];
        let mut k = 0;
        for (i, &x) in v.iter().enumerate().skip(1) {
            if x < v[k] {
                k = i;
            }
        }
        (k, v[k])
    }
}

/// Upper bound on reach: every tool position lies within `reach_m` of `shoulder_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Reach {
    pub shoulder_m: Vector3<f64>,
    pub reach_m: f64,
}

/// A validated 6-revolute-joint serial chain with a configurable tool (TCP) offset.
///
/// Joint `i` has a fixed origin `O_i` (pose of the joint frame in the previous joint frame at
/// `q_i = 0`, including any folded fixed joints) and a unit axis `a_i` in its own frame:
///
/// `T_flange(q) = O_1·R(a_1,q_1) · O_2·R(a_2,q_2) · … · O_6·R(a_6,q_6) · T_tip`,
/// `T_tool(q) = T_flange(q) · T_tool_offset`.
#[derive(Debug, Clone)]
pub struct Chain {
    name: String,
    urdf_text: String,
    joint_names: [String; DOF],
    base_link: String,
    flange_link: String,
    origins: [Isometry3<f64>; DOF],
    axes: [Unit<Vector3<f64>>; DOF],
    tip: Isometry3<f64>,
    tool: Isometry3<f64>,
    limits: JointLimits,
    reach: Reach,
    wrist: Option<SphericalWrist>,
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn pose_to_iso(joint: &str, pose: &urdf_rs::Pose) -> Result<Isometry3<f64>, KinematicsError> {
    if !finite3(&pose.xyz) || !finite3(&pose.rpy) {
        return Err(KinematicsError::InvalidJoint {
            joint: joint.to_owned(),
            reason: "non-finite origin".to_owned(),
        });
    }
    let [x, y, z] = pose.xyz.0;
    let [roll, pitch, yaw] = pose.rpy.0;
    // URDF rpy: fixed-axis roll about x, then pitch about y, then yaw about z: R = Rz·Ry·Rx.
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(roll, pitch, yaw),
    ))
}

impl Chain {
    /// The RV-5AS chain from the embedded `assets/rv5as.urdf` (tool = flange).
    ///
    /// Returns `Result` for uniformity; the embedded asset is validated by the tests, so this
    /// does not fail in a tested build.
    pub fn rv5as() -> Result<Chain, KinematicsError> {
        Chain::from_urdf_str(RV5AS_URDF)
    }

    /// Builds a chain from URDF text (outside input: every problem is a typed error).
    ///
    /// Requirements: one root link; every link is the parent of at most one joint and the child
    /// of at most one joint; every joint lies on the path from the root to the single leaf link
    /// (the flange); exactly six `revolute` joints (any number of `fixed` joints, which are folded
    /// into the adjacent transforms); finite origins; non-zero finite axes; finite limits with
    /// `lower < upper`, `velocity > 0`, `acceleration > 0` (the URDF 1.2 `acceleration`
    /// attribute is required: the pipeline needs acceleration limits).
    pub fn from_urdf_str(text: &str) -> Result<Chain, KinematicsError> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| KinematicsError::Parse {
            message: e.to_string(),
        })?;
        let not_serial = |reason: String| KinematicsError::NotSerial { reason };

        // Link names must be unique and every joint must reference known links.
        let links: Vec<&str> = robot.links.iter().map(|l| l.name.as_str()).collect();
        for (i, a) in links.iter().enumerate() {
            if links[..i].contains(a) {
                return Err(not_serial(format!("duplicate link `{a}`")));
            }
        }
        for (i, j) in robot.joints.iter().enumerate() {
            if robot.joints[..i].iter().any(|k| k.name == j.name) {
                return Err(not_serial(format!("duplicate joint name `{}`", j.name)));
            }
            for l in [&j.parent.link, &j.child.link] {
                if !links.contains(&l.as_str()) {
                    return Err(not_serial(format!(
                        "joint `{}` references unknown link `{l}`",
                        j.name
                    )));
                }
            }
            let n_child = robot
                .joints
                .iter()
                .filter(|k| k.child.link == j.child.link)
                .count();
            if n_child > 1 {
                return Err(not_serial(format!(
                    "link `{}` is the child of {n_child} joints",
                    j.child.link
                )));
            }
            let n_parent = robot
                .joints
                .iter()
                .filter(|k| k.parent.link == j.parent.link)
                .count();
            if n_parent > 1 {
                return Err(not_serial(format!(
                    "link `{}` branches into {n_parent} joints",
                    j.parent.link
                )));
            }
        }
        let roots: Vec<&str> = links
            .iter()
            .copied()
            .filter(|l| !robot.joints.iter().any(|j| j.child.link == *l))
            .collect();
        let root = match roots.as_slice() {
            [r] => *r,
            [] => return Err(not_serial("no root link (cycle?)".to_owned())),
            many => return Err(not_serial(format!("several root links: {many:?}"))),
        };

        // Walk root → leaf.
        let mut walk: Vec<&urdf_rs::Joint> = Vec::with_capacity(robot.joints.len());
        let mut current = root;
        while let Some(j) = robot.joints.iter().find(|j| j.parent.link == current) {
            if walk.len() >= robot.joints.len() {
                return Err(not_serial("cycle in the joint graph".to_owned()));
            }
            walk.push(j);
            current = j.child.link.as_str();
        }
        if walk.len() != robot.joints.len() {
            return Err(not_serial(format!(
                "{} of {} joints are not on the root-to-tip path",
                robot.joints.len() - walk.len(),
                robot.joints.len()
            )));
        }
        if links.len() != walk.len() + 1 {
            return Err(not_serial(format!(
                "{} links are not connected to the chain",
                links.len() - walk.len() - 1
            )));
        }
        let flange_link = current.to_owned();

        let mut origins = [Isometry3::identity(); DOF];
        let mut axes = [Vector3::z_axis(); DOF];
        let mut names: [String; DOF] = Default::default();
        let mut limits = JointLimits {
            lower_rad: [0.0; DOF],
            upper_rad: [0.0; DOF],
            max_vel_rad_s: [0.0; DOF],
            max_acc_rad_s2: [0.0; DOF],
        };
        let mut pending = Isometry3::identity();
        let mut n = 0usize;
        for j in walk {
            let origin = pose_to_iso(&j.name, &j.origin)?;
            match j.joint_type {
                urdf_rs::JointType::Fixed => pending *= origin,
                urdf_rs::JointType::Revolute => {
                    if n >= DOF {
                        n += 1;
                        continue;
                    }
                    let bad = |reason: &str| KinematicsError::InvalidJoint {
                        joint: j.name.clone(),
                        reason: reason.to_owned(),
                    };
                    let axis = Vector3::from(j.axis.xyz.0);
                    if !finite3(&j.axis.xyz) || axis.norm() < 1e-9 {
                        return Err(bad("axis must be a finite non-zero vector"));
                    }
                    let l = &j.limit;
                    if !(l.lower.is_finite() && l.upper.is_finite() && l.lower < l.upper) {
                        return Err(bad("position limits must be finite with lower < upper"));
                    }
                    if !(l.velocity.is_finite() && l.velocity > 0.0) {
                        return Err(bad("velocity limit must be finite and > 0"));
                    }
                    if !(l.acceleration.is_finite() && l.acceleration > 0.0) {
                        return Err(bad(
                            "acceleration limit (URDF 1.2 `acceleration` attribute) must be finite and > 0",
                        ));
                    }
                    origins[n] = pending * origin;
                    pending = Isometry3::identity();
                    axes[n] = Unit::new_normalize(axis);
                    names[n] = j.name.clone();
                    limits.lower_rad[n] = l.lower;
                    limits.upper_rad[n] = l.upper;
                    limits.max_vel_rad_s[n] = l.velocity;
                    limits.max_acc_rad_s2[n] = l.acceleration;
                    n += 1;
                }
                ref other => {
                    return Err(KinematicsError::UnsupportedJoint {
                        joint: j.name.clone(),
                        joint_type: format!("{other:?}").to_lowercase(),
                    });
                }
            }
        }
        if n != DOF {
            return Err(KinematicsError::WrongDof { found: n });
        }

        let mut chain = Chain {
            name: robot.name.clone(),
            urdf_text: text.to_owned(),
            joint_names: names,
            base_link: root.to_owned(),
            flange_link,
            origins,
            axes,
            tip: pending,
            tool: Isometry3::identity(),
            limits,
            reach: Reach {
                shoulder_m: Vector3::zeros(),
                reach_m: 0.0,
            },
            wrist: None,
        };
        chain.wrist = chain.detect_spherical_wrist();
        chain.reach = chain.compute_reach();
        Ok(chain)
    }

    /// Recognises the in-line spherical-wrist geometry (see [`SphericalWrist`]).
    fn detect_spherical_wrist(&self) -> Option<SphericalWrist> {
        const EPS: f64 = 1e-12;
        let want = [
            Vector3::z(),
            Vector3::y(),
            Vector3::y(),
            Vector3::z(),
            Vector3::y(),
            Vector3::z(),
        ];
        for ((o, axis), want) in self.origins.iter().zip(&self.axes).zip(&want) {
            if o.rotation.angle() > EPS
                || o.translation.x.abs() > EPS
                || o.translation.y.abs() > EPS
                || (axis.into_inner() - want).norm() > EPS
            {
                return None;
            }
        }
        let t = &self.tip;
        if t.rotation.angle() > EPS || t.translation.x.abs() > EPS || t.translation.y.abs() > EPS {
            return None;
        }
        let z = |i: usize| self.origins[i].translation.z;
        let w = SphericalWrist {
            d1_m: z(0) + z(1),
            a2_m: z(2),
            d4_m: z(3) + z(4),
            d6_m: z(5) + t.translation.z,
        };
        (w.a2_m > EPS && w.d4_m > EPS).then_some(w)
    }

    /// Reach bound from the shoulder (J2 origin, if it lies on the J1 axis; else the J1 origin).
    fn compute_reach(&self) -> Reach {
        let j1 = self.origins[0];
        let j1_axis_w = j1.rotation * self.axes[0].into_inner();
        let j2 = j1 * self.origins[1];
        let p2 = j2.translation.vector;
        let rel = p2 - j1.translation.vector;
        let off_axis = (rel - j1_axis_w * rel.dot(&j1_axis_w)).norm();
        let tail: f64 = self.origins[2..]
            .iter()
            .map(|o| o.translation.vector.norm())
            .sum::<f64>()
            + self.tip.translation.vector.norm()
            + self.tool.translation.vector.norm();
        if off_axis < 1e-12 {
            Reach {
                shoulder_m: p2,
                reach_m: tail,
            }
        } else {
            Reach {
                shoulder_m: j1.translation.vector,
                reach_m: tail + self.origins[1].translation.vector.norm(),
            }
        }
    }

    /// The URDF text this chain was built from (served verbatim to clients).
    pub fn urdf_text(&self) -> &str {
        &self.urdf_text
    }

    /// Robot name from the URDF.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Revolute joint names, J1..J6.
    pub fn joint_names(&self) -> &[String; DOF] {
        &self.joint_names
    }

    /// Root (base) link name.
    pub fn base_link(&self) -> &str {
        &self.base_link
    }

    /// Tip (flange) link name.
    pub fn flange_link(&self) -> &str {
        &self.flange_link
    }

    /// Joint limits.
    pub fn limits(&self) -> &JointLimits {
        &self.limits
    }

    /// TCP offset: pose of the tool frame in the flange frame (identity = tool at the flange).
    pub fn tool(&self) -> &Isometry3<f64> {
        &self.tool
    }

    /// Sets the TCP offset (pose of the tool frame in the flange frame). Rejects non-finite poses.
    pub fn set_tool(&mut self, tool: Isometry3<f64>) -> Result<(), KinematicsError> {
        let finite = tool.translation.vector.iter().all(|v| v.is_finite())
            && tool.rotation.coords.iter().all(|v| v.is_finite());
        if !finite {
            return Err(KinematicsError::NonFinite { what: "tool pose" });
        }
        let mut t = tool;
        t.rotation = UnitQuaternion::new_normalize(t.rotation.into_inner());
        self.tool = t;
        self.reach = self.compute_reach();
        Ok(())
    }

    /// The IK branch of `q` (see [`Branch`]); `None` unless the chain has the in-line
    /// spherical-wrist geometry. Allocation-free.
    pub fn branch(&self, q: &Joints) -> Option<Branch> {
        self.wrist?;
        let f = self.frames(q);
        // The wrist centre is the J5 frame origin (J4, J5, J6 axes meet there).
        let wc = f.points_w[4];
        let (s1, c1) = q[0].sin_cos();
        Some(Branch {
            shoulder_m: wc.x * c1 + wc.y * s1,
            elbow: q[2].sin(),
            wrist: q[4].sin(),
        })
    }

    /// Upper arm plus forearm length `a2 + d4` (m) for a spherical-wrist chain, else the reach.
    pub fn arm_length_m(&self) -> f64 {
        self.wrist.map_or(self.reach.reach_m, |w| w.a2_m + w.d4_m)
    }

    /// Upper bound on the distance from the shoulder point to the tool point (m).
    pub fn reach_m(&self) -> f64 {
        self.reach.reach_m
    }

    /// `Ok` iff `q` is finite and inside the limits shrunk by `margin_rad` on each side.
    pub fn within_limits(&self, q: &Joints, margin_rad: f64) -> Result<(), KinematicsError> {
        self.limits.check(q, margin_rad)
    }
}
