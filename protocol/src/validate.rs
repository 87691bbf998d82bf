//! Inbound validation (docs/CONTRACT.md §5): every float finite, |delta.p| ≤ 2 m, |delta.r| ≤ π,
//! gripper in [0, 1], ids match the pattern. [`Valid<T>`] can only be built by [`Validate`], so
//! code that takes a `Valid<T>` cannot receive an unchecked message.

use std::ops::Deref;

use crate::codec::CodecError;
use crate::ids::{IdError, check_id};
use crate::messages::*;

/// Largest accepted translation delta, m.
pub const MAX_DELTA_P_M: f64 = 2.0;
/// Largest accepted rotation delta, rad.
pub const MAX_DELTA_R_RAD: f64 = std::f64::consts::PI;
/// Tolerance on a quaternion's norm.
pub const QUAT_NORM_TOL: f64 = 1e-3;

/// Why a decoded message is not acceptable. Each rule has its own variant.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ValidationError {
    /// A float is NaN or infinite.
    #[error("{field} is not finite")]
    NonFinite {
        /// Path of the field.
        field: &'static str,
    },
    /// |delta.p| above [`MAX_DELTA_P_M`].
    #[error("|delta.p| = {norm_m:.3} m exceeds {MAX_DELTA_P_M} m")]
    DeltaTooLarge {
        /// The norm, m.
        norm_m: f64,
    },
    /// |delta.r| above π.
    #[error("|delta.r| = {angle_rad:.3} rad exceeds pi")]
    RotationTooLarge {
        /// The angle, rad.
        angle_rad: f64,
    },
    /// Gripper outside [0, 1].
    #[error("gripper {value} is outside [0, 1]")]
    GripperOutOfRange {
        /// The value.
        value: f64,
    },
    /// A bad id field.
    #[error("{field}: {source}")]
    BadId {
        /// Path of the field.
        field: &'static str,
        /// What is wrong with it.
        source: IdError,
    },
    /// A camera name outside `[a-z0-9_]{1,32}`.
    #[error("name: {source}")]
    BadCameraName {
        /// What is wrong with it.
        source: crate::camera::CameraNameError,
    },
    /// Arrays that must have equal (or fixed) lengths do not.
    #[error("{field} has length {len}, expected {expected}")]
    BadLength {
        /// Path of the field.
        field: &'static str,
        /// Actual length.
        len: usize,
        /// Expected length.
        expected: usize,
    },
    /// A quaternion is far from unit norm.
    #[error("{field} has norm {norm:.4}, expected 1")]
    NotUnitQuaternion {
        /// Path of the field.
        field: &'static str,
        /// Its norm.
        norm: f64,
    },
    /// A value outside its documented range.
    #[error("{field} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// Path of the field.
        field: &'static str,
        /// The value.
        value: f64,
        /// Lower bound.
        min: f64,
        /// Upper bound.
        max: f64,
    },
}

impl ValidationError {
    /// A short stable code for counters and reject records.
    pub fn code(&self) -> &'static str {
        match self {
            Self::NonFinite { .. } => "non_finite",
            Self::DeltaTooLarge { .. } => "delta_too_large",
            Self::RotationTooLarge { .. } => "rotation_too_large",
            Self::GripperOutOfRange { .. } => "gripper_out_of_range",
            Self::BadId { .. } => "bad_id",
            Self::BadCameraName { .. } => "bad_camera_name",
            Self::BadLength { .. } => "bad_length",
            Self::NotUnitQuaternion { .. } => "not_unit_quaternion",
            Self::OutOfRange { .. } => "out_of_range",
        }
    }
}

/// Decoding or validation failure of an inbound payload.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InboundError {
    /// Not decodable.
    #[error(transparent)]
    Codec(#[from] CodecError),
    /// Decodable but not acceptable.
    #[error(transparent)]
    Invalid(#[from] ValidationError),
}

impl InboundError {
    /// A short stable code for counters and reject records.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Codec(CodecError::TooLarge { .. }) => "too_large",
            Self::Codec(_) => "bad_json",
            Self::Invalid(v) => v.code(),
        }
    }
}

/// A message that passed [`Validate::validate`]. Read-only; no other constructor exists.
#[derive(Debug, Clone, PartialEq)]
pub struct Valid<T>(T);

impl<T> Valid<T> {
    /// The message, giving up the proof of validity.
    pub fn into_inner(self) -> T {
        self.0
    }
}

impl<T> Deref for Valid<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

/// Checks a decoded message against the rules of docs/CONTRACT.md §5.
pub trait Validate: Sized {
    /// Checks only; [`Validate::validate`] wraps.
    fn check(&self) -> Result<(), ValidationError>;
    /// Checks and wraps into [`Valid`].
    fn validate(self) -> Result<Valid<Self>, ValidationError> {
        self.check()?;
        Ok(Valid(self))
    }
}

fn finite(field: &'static str, xs: &[f64]) -> Result<(), ValidationError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(ValidationError::NonFinite { field })
    }
}

fn id(field: &'static str, s: &str) -> Result<(), ValidationError> {
    check_id(s).map_err(|source| ValidationError::BadId { field, source })
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn pose(field: &'static str, p: &Pose) -> Result<(), ValidationError> {
    finite(field, &p.p)?;
    finite(field, &p.q)?;
    let n = norm(&p.q);
    if (n - 1.0).abs() > QUAT_NORM_TOL {
        return Err(ValidationError::NotUnitQuaternion { field, norm: n });
    }
    Ok(())
}

impl Validate for DeltaCommand {
    fn check(&self) -> Result<(), ValidationError> {
        id("op", &self.op)?;
        finite("delta.p", &self.delta.p)?;
        finite("delta.r", &self.delta.r)?;
        let norm_m = norm(&self.delta.p);
        if norm_m > MAX_DELTA_P_M {
            return Err(ValidationError::DeltaTooLarge { norm_m });
        }
        let angle_rad = norm(&self.delta.r);
        if angle_rad > MAX_DELTA_R_RAD {
            return Err(ValidationError::RotationTooLarge { angle_rad });
        }
        if let Some(g) = self.gripper {
            if !g.is_finite() {
                return Err(ValidationError::NonFinite { field: "gripper" });
            }
            if !(0.0..=1.0).contains(&g) {
                return Err(ValidationError::GripperOutOfRange { value: g });
            }
        }
        Ok(())
    }
}

impl Validate for EStop {
    fn check(&self) -> Result<(), ValidationError> {
        // `source` is free text from any tool; it is bounded by the payload limit and logged
        // escaped, but it need not be an id.
        Ok(())
    }
}

impl Validate for LeaseReply {
    fn check(&self) -> Result<(), ValidationError> {
        if let Some(h) = &self.holder {
            id("holder", h)?;
        }
        Ok(())
    }
}

impl Validate for crate::camera::CameraDrawn {
    fn check(&self) -> Result<(), ValidationError> {
        crate::camera::CameraName::new(self.name.clone())
            .map(|_| ())
            .map_err(|source| ValidationError::BadCameraName { source })
    }
}

impl Validate for ClockReply {
    fn check(&self) -> Result<(), ValidationError> {
        Ok(())
    }
}

impl Validate for JointState {
    fn check(&self) -> Result<(), ValidationError> {
        let n = self.name.len();
        for (field, len) in [
            ("position", self.position.len()),
            ("velocity", self.velocity.len()),
        ] {
            if len != n {
                return Err(ValidationError::BadLength {
                    field,
                    len,
                    expected: n,
                });
            }
        }
        finite("position", &self.position)?;
        finite("velocity", &self.velocity)
    }
}

impl Validate for Wrench {
    fn check(&self) -> Result<(), ValidationError> {
        finite("force", &self.force)?;
        finite("torque", &self.torque)
    }
}

impl Validate for EePose {
    fn check(&self) -> Result<(), ValidationError> {
        pose("measured", &self.measured)?;
        if let Some(t) = &self.target {
            pose("target", t)?;
        }
        if let Some(c) = &self.commanded {
            pose("commanded", c)?;
        }
        Ok(())
    }
}

impl Validate for SiteStatus {
    fn check(&self) -> Result<(), ValidationError> {
        let s = self.speed_scale;
        if !s.is_finite() {
            return Err(ValidationError::NonFinite {
                field: "speed_scale",
            });
        }
        if !(0.0..=1.0).contains(&s) {
            return Err(ValidationError::OutOfRange {
                field: "speed_scale",
                value: s,
                min: 0.0,
                max: 1.0,
            });
        }
        finite("controller.cycle_ms", &[self.controller.cycle_ms])?;
        if let Some(m) = self.controller.cycle_ms_measured {
            finite("controller.cycle_ms_measured", &[m])?;
        }
        if let Some(l) = &self.latency_ms {
            finite("latency_ms", &[l.last, l.p50, l.p99])?;
        }
        if let Some(l) = &self.lease {
            id("lease.holder", &l.holder)?;
        }
        Ok(())
    }
}

impl Validate for SiteEvent {
    fn check(&self) -> Result<(), ValidationError> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd() -> DeltaCommand {
        DeltaCommand {
            op: "alice".into(),
            seq: 1,
            t_ns: 1,
            epoch: 1,
            engaged: true,
            delta: Delta {
                p: [0.01, 0.0, 0.0],
                r: [0.0, 0.0, 0.05],
            },
            gripper: Some(0.5),
            stamps: None,
        }
    }

    #[test]
    fn good_command_passes() {
        assert!(cmd().validate().is_ok());
    }

    #[test]
    fn each_rule_has_its_own_error() {
        let mut c = cmd();
        c.delta.p[1] = f64::NAN;
        assert_eq!(
            c.check(),
            Err(ValidationError::NonFinite { field: "delta.p" })
        );
        let mut c = cmd();
        c.delta.r[2] = f64::INFINITY;
        assert_eq!(
            c.check(),
            Err(ValidationError::NonFinite { field: "delta.r" })
        );
        let mut c = cmd();
        c.delta.r[0] = f64::NEG_INFINITY;
        assert_eq!(
            c.check(),
            Err(ValidationError::NonFinite { field: "delta.r" })
        );
        let mut c = cmd();
        c.gripper = Some(f64::NAN);
        assert_eq!(
            c.check(),
            Err(ValidationError::NonFinite { field: "gripper" })
        );
        let mut c = cmd();
        c.delta.p = [1.5, 1.5, 0.0];
        assert!(matches!(
            c.check(),
            Err(ValidationError::DeltaTooLarge { .. })
        ));
        let mut c = cmd();
        c.delta.p = [2.0, 0.0, 0.0];
        assert!(c.check().is_ok(), "exactly 2 m is allowed");
        let mut c = cmd();
        c.delta.r = [0.0, 3.2, 0.0];
        assert!(matches!(
            c.check(),
            Err(ValidationError::RotationTooLarge { .. })
        ));
        let mut c = cmd();
        c.gripper = Some(1.01);
        assert_eq!(
            c.check(),
            Err(ValidationError::GripperOutOfRange { value: 1.01 })
        );
        let mut c = cmd();
        c.gripper = Some(-0.1);
        assert!(matches!(
            c.check(),
            Err(ValidationError::GripperOutOfRange { .. })
        ));
        let mut c = cmd();
        c.op = "al ice".into();
        assert!(matches!(
            c.check(),
            Err(ValidationError::BadId { field: "op", .. })
        ));
        let codes: std::collections::HashSet<_> = [
            ValidationError::NonFinite { field: "x" }.code(),
            ValidationError::DeltaTooLarge { norm_m: 3.0 }.code(),
            ValidationError::RotationTooLarge { angle_rad: 4.0 }.code(),
            ValidationError::GripperOutOfRange { value: 2.0 }.code(),
            ValidationError::BadId {
                field: "op",
                source: IdError::Empty,
            }
            .code(),
        ]
        .into_iter()
        .collect();
        assert_eq!(codes.len(), 5);
    }

    #[test]
    fn inbound_codes_distinguish_codec_errors() {
        let big = vec![b'x'; crate::MAX_PAYLOAD_BYTES + 10];
        assert_eq!(
            crate::decode_valid::<DeltaCommand>(&big)
                .unwrap_err()
                .code(),
            "too_large"
        );
        assert_eq!(
            crate::decode_valid::<DeltaCommand>(b"nope")
                .unwrap_err()
                .code(),
            "bad_json"
        );
        // NaN cannot be written in JSON; a huge number overflows to an error or infinity.
        let overflow = br#"{"op":"a","seq":1,"t_ns":1,"epoch":1,"engaged":true,"delta":{"p":[1e999,0,0],"r":[0,0,0]}}"#;
        assert!(crate::decode_valid::<DeltaCommand>(overflow).is_err());
    }

    #[test]
    fn joint_state_lengths_checked() {
        let js = JointState {
            t_ns: 0,
            seq: 0,
            name: vec!["j1".into(), "j2".into()],
            position: vec![0.0],
            velocity: vec![0.0, 0.0],
        };
        assert!(matches!(
            js.check(),
            Err(ValidationError::BadLength {
                field: "position",
                ..
            })
        ));
    }

    #[test]
    fn ee_pose_quaternion_checked() {
        let p = Pose {
            p: [0.0; 3],
            q: [0.0, 0.0, 0.0, 2.0],
        };
        let e = EePose {
            t_ns: 0,
            frame: "base".into(),
            measured: p,
            target: None,
            commanded: None,
        };
        assert!(matches!(
            e.check(),
            Err(ValidationError::NotUnitQuaternion { .. })
        ));
    }
}
