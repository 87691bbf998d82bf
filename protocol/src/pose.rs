//! Pose math shared by both agents (docs/CONTRACT.md §3): rotation vector ↔ unit quaternion,
//! `anchor ∘ delta`, `target ⊖ current`, interpolation, and conversions to the wire [`Pose`].
//!
//! Convention: rotation deltas are applied in the base frame, on the left:
//! `target.p = anchor.p + delta.p`, `target.q = exp(delta.r) · anchor.q`.
//! Pure functions on f64; no allocation.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

use crate::messages::{Delta, Pose};

/// Below this angle (rad) the small-angle series is used.
const SMALL_ANGLE_RAD: f64 = 1e-9;

/// exp: rotation vector (axis × angle, rad) → unit quaternion.
pub fn rotvec_to_quat(r: &Vector3<f64>) -> UnitQuaternion<f64> {
    let angle = r.norm();
    if angle < SMALL_ANGLE_RAD {
        // q ≈ (r/2, 1), renormalised: exact to second order.
        let h = r * 0.5;
        return UnitQuaternion::from_quaternion(Quaternion::new(1.0, h.x, h.y, h.z));
    }
    let (s, c) = (angle * 0.5).sin_cos();
    let v = r * (s / angle);
    UnitQuaternion::new_unchecked(Quaternion::new(c, v.x, v.y, v.z))
}

/// log: unit quaternion → rotation vector with angle in [0, π] (the shorter way round).
pub fn quat_to_rotvec(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (mut w, mut v) = (q.w, q.imag());
    if w < 0.0 {
        w = -w;
        v = -v;
    }
    let s = v.norm();
    if s < SMALL_ANGLE_RAD {
        // angle ≈ 2 s / w and axis = v / s, so r ≈ 2 v / w.
        return v * (2.0 / w);
    }
    let angle = 2.0 * s.atan2(w);
    v * (angle / s)
}

/// `anchor ∘ delta`: the target pose of a delta since clutch-in (base frame).
pub fn apply_delta(anchor: &Isometry3<f64>, delta: &Delta) -> Isometry3<f64> {
    let p = anchor.translation.vector + Vector3::from(delta.p);
    let q = rotvec_to_quat(&Vector3::from(delta.r)) * anchor.rotation;
    Isometry3::from_parts(Translation3::from(p), q)
}

/// `target ⊖ current`: translation (m) and rotation vector (rad), both in the base frame, such
/// that `apply_delta(current, &pose_error(target, current)) == target`.
pub fn pose_error(target: &Isometry3<f64>, current: &Isometry3<f64>) -> Delta {
    let dp = target.translation.vector - current.translation.vector;
    let dr = quat_to_rotvec(&(target.rotation * current.rotation.inverse()));
    Delta {
        p: dp.into(),
        r: dr.into(),
    }
}

/// Interpolates from `a` (s = 0) to `b` (s = 1): linear in position, slerp in orientation.
pub fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let p = a.translation.vector.lerp(&b.translation.vector, s);
    // Rotate by a fraction of the base-frame error: shortest path, exact at both ends.
    let dr = quat_to_rotvec(&(b.rotation * a.rotation.inverse()));
    let q = rotvec_to_quat(&(dr * s)) * a.rotation;
    Isometry3::from_parts(Translation3::from(p), q)
}

/// Wire pose (`q` as `[x, y, z, w]`) → isometry. The quaternion is renormalised.
pub fn pose_to_iso(p: &Pose) -> Isometry3<f64> {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(p.q[3], p.q[0], p.q[1], p.q[2]));
    Isometry3::from_parts(Translation3::new(p.p[0], p.p[1], p.p[2]), q)
}

/// Isometry → wire pose (`q` as `[x, y, z, w]`, `w ≥ 0`).
pub fn iso_to_pose(iso: &Isometry3<f64>) -> Pose {
    let q = iso.rotation;
    let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
    Pose {
        p: iso.translation.vector.into(),
        q: [sign * q.i, sign * q.j, sign * q.k, sign * q.w],
    }
}

/// Translation distance (m) and rotation angle (rad) between two poses.
pub fn distance(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = pose_error(b, a);
    (Vector3::from(d.p).norm(), Vector3::from(d.r).norm())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::PI;

    fn iso(p: [f64; 3], r: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(p[0], p[1], p[2]),
            rotvec_to_quat(&Vector3::from(r)),
        )
    }

    fn close(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64) -> bool {
        let (dp, dr) = distance(a, b);
        dp < tol && dr < tol
    }

    #[test]
    fn exp_matches_nalgebra() {
        let r = Vector3::new(0.3, -0.2, 0.9);
        let a = rotvec_to_quat(&r);
        let b = UnitQuaternion::from_scaled_axis(r);
        assert!(a.angle_to(&b) < 1e-12);
    }

    #[test]
    fn delta_applied_in_base_frame() {
        // Anchor rotated 90° about z; a delta rotation about base x must rotate about base x.
        let anchor = iso([0.5, 0.0, 1.0], [0.0, 0.0, PI / 2.0]);
        let d = Delta {
            p: [0.01, 0.02, -0.03],
            r: [PI / 2.0, 0.0, 0.0],
        };
        let t = apply_delta(&anchor, &d);
        assert!((t.translation.vector - Vector3::new(0.51, 0.02, 0.97)).norm() < 1e-12);
        let expected = UnitQuaternion::from_scaled_axis(Vector3::new(PI / 2.0, 0.0, 0.0))
            * UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, PI / 2.0));
        assert!(t.rotation.angle_to(&expected) < 1e-12);
    }

    #[test]
    fn interpolate_ends_and_middle() {
        let a = iso([0.0; 3], [0.0; 3]);
        let b = iso([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        assert!(close(&interpolate(&a, &b, 0.0), &a, 1e-12));
        assert!(close(&interpolate(&a, &b, 1.0), &b, 1e-12));
        let m = interpolate(&a, &b, 0.5);
        assert!((m.translation.x - 0.5).abs() < 1e-12);
        assert!((m.rotation.angle() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn wire_pose_round_trip_and_sign() {
        let a = iso([0.1, 0.2, 0.3], [0.0, 3.0, 0.0]);
        let p = iso_to_pose(&a);
        assert!(p.q[3] >= 0.0);
        assert!(close(&pose_to_iso(&p), &a, 1e-12));
    }

    fn rotvec_strategy(max: f64) -> impl Strategy<Value = [f64; 3]> {
        (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0, 0.0f64..max)
            .prop_filter("axis", |(x, y, z, _)| x * x + y * y + z * z > 1e-6)
            .prop_map(|(x, y, z, a)| {
                let n = (x * x + y * y + z * z).sqrt();
                [x / n * a, y / n * a, z / n * a]
            })
    }

    proptest! {
        #[test]
        fn anchor_compose_error_is_target(
            pa in proptest::array::uniform3(-1.0f64..1.0), ra in rotvec_strategy(PI),
            pt in proptest::array::uniform3(-1.0f64..1.0), rt in rotvec_strategy(PI),
        ) {
            let anchor = iso(pa, ra);
            let target = iso(pt, rt);
            let back = apply_delta(&anchor, &pose_error(&target, &anchor));
            prop_assert!(close(&back, &target, 1e-9));
        }

        #[test]
        fn rotvec_round_trip_near_zero(r in rotvec_strategy(1e-6)) {
            let back = quat_to_rotvec(&rotvec_to_quat(&Vector3::from(r)));
            prop_assert!((back - Vector3::from(r)).norm() < 1e-15);
        }

        #[test]
        fn rotvec_round_trip_general(r in rotvec_strategy(PI - 1e-6)) {
            let back = quat_to_rotvec(&rotvec_to_quat(&Vector3::from(r)));
            prop_assert!((back - Vector3::from(r)).norm() < 1e-9);
        }

        #[test]
        fn rotvec_near_pi_same_rotation(r in rotvec_strategy(1e-7).prop_map(|e| e), axis in rotvec_strategy(1.0)) {
            // Angles within ~1e-7 of π: the vector may flip to the other side (both are π
            // rotations about the same axis), but it must encode the same rotation.
            let n = Vector3::from(axis).normalize();
            let v = n * (PI - Vector3::from(r).norm());
            let q = rotvec_to_quat(&v);
            let back = quat_to_rotvec(&q);
            prop_assert!(back.norm() <= PI + 1e-12);
            prop_assert!(rotvec_to_quat(&back).angle_to(&q) < 1e-9);
            let same = (back - v).norm() < 1e-9 || (back + v).norm() < 1e-6;
            prop_assert!(same);
        }
    }
}
