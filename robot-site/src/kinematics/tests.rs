//! Tests of the kinematics module. Random cases use a seeded generator (reproducible) or
//! proptest; every test compares against an independent reference (hand geometry, the `k`
//! crate, finite differences) or a typed error.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};
use proptest::prelude::*;

use super::*;

const ASSET_PATH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/rv5as.urdf");

/// SplitMix64: tiny deterministic generator for the seeded random tests.
struct Rng(u64);
impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * u
    }
    fn joints_in(&mut self, l: &JointLimits) -> Joints {
        let mut q = [0.0; 6];
        for (v, (lo, hi)) in q.iter_mut().zip(l.lower_rad.iter().zip(&l.upper_rad)) {
            *v = self.uniform(*lo, *hi);
        }
        q
    }
}

fn rv5as() -> Chain {
    Chain::rv5as().expect("embedded asset must parse")
}

fn k_chain_from_file(path: &str) -> k::Chain<f64> {
    k::Chain::<f64>::from_urdf_file(path).expect("k parses the URDF")
}

/// FK of the `k` crate for the node whose link is `end_link`, as plain arrays
/// (translation, row-major rotation matrix): k uses nalgebra 0.30, so no types are shared.
fn k_fk(chain: &k::Chain<f64>, end_link: &str, q: &Joints) -> ([f64; 3], [[f64; 3]; 3]) {
    chain.set_joint_positions_unchecked(q);
    chain.update_transforms();
    let node = chain
        .find_link(end_link)
        .expect("end link exists in k chain");
    let t = node.world_transform().expect("transform updated");
    let p = t.translation.vector;
    let r = t.rotation.to_rotation_matrix();
    let m = r.matrix();
    let mut rot = [[0.0; 3]; 3];
    for (i, row) in rot.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    ([p.x, p.y, p.z], rot)
}

fn our_arrays(t: &Isometry3<f64>) -> ([f64; 3], [[f64; 3]; 3]) {
    let p = t.translation.vector;
    let r = t.rotation.to_rotation_matrix();
    let m = r.matrix();
    let mut rot = [[0.0; 3]; 3];
    for (i, row) in rot.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    ([p.x, p.y, p.z], rot)
}

fn max_abs_diff(a: &([f64; 3], [[f64; 3]; 3]), b: &([f64; 3], [[f64; 3]; 3])) -> (f64, f64) {
    let dp = (0..3).map(|i| (a.0[i] - b.0[i]).abs()).fold(0.0, f64::max);
    let dr = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| (a.1[i][j] - b.1[i][j]).abs())
        .fold(0.0, f64::max);
    (dp, dr)
}

fn pose_dist(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let dp = (a.translation.vector - b.translation.vector).norm();
    let dr = a.rotation.angle_to(&b.rotation);
    (dp, dr)
}

/// A tool offset with translation and rotation, to exercise the TCP everywhere.
fn some_tool() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.03, -0.02, 0.15),
        UnitQuaternion::from_euler_angles(0.2, -0.1, 0.4),
    )
}

/// Well-conditioned configurations: elbow bent, wrist not aligned, wrist centre off the J1
/// axis (RV-5AS singularities: sin q3 = 0, sin q5 = 0, wrist centre on the J1 axis).
fn is_regular(chain: &Chain, q: &Joints) -> bool {
    let pw = {
        let mut qq = *q;
        qq[5] = 0.0;
        let f = chain.fk_flange(&qq);
        f.translation.vector - f.rotation * Vector3::z() * 0.125
    };
    q[2].sin().abs() > 0.2 && q[4].sin().abs() > 0.2 && pw.xy().norm() > 0.15
}

// ---------------------------------------------------------------------------------------------
// Description and construction

#[test]
#[allow(clippy::approx_constant)] // 6.28318 is the published J6 speed, not a stand-in for τ.
fn embedded_asset_parses_with_the_published_table() {
    let c = rv5as();
    assert_eq!(c.name(), "rv5as");
    assert_eq!(c.base_link(), "base");
    assert_eq!(c.flange_link(), "flange");
    assert_eq!(c.urdf_text(), RV5AS_URDF);
    let want_hi = [4.18879, 2.58309, 2.61799, 3.49066, 2.0944, 3.49066];
    let want_vel = [2.16421, 2.16421, 2.16421, 3.4383, 6.21337, 6.28318];
    let want_acc = [6.0, 6.0, 6.0, 9.0, 18.0, 18.0];
    let l = c.limits();
    for i in 0..6 {
        assert_eq!(l.upper_rad[i], want_hi[i], "upper J{}", i + 1);
        assert_eq!(l.lower_rad[i], -want_hi[i], "lower J{}", i + 1);
        assert_eq!(l.max_vel_rad_s[i], want_vel[i], "vel J{}", i + 1);
        assert_eq!(l.max_acc_rad_s2[i], want_acc[i], "acc J{}", i + 1);
    }
    assert_eq!(
        c.joint_names().clone(),
        ["j1", "j2", "j3", "j4", "j5", "j6"].map(String::from)
    );
    assert!(
        c.wrist.is_some(),
        "RV-5AS must be recognised as a spherical wrist"
    );
    assert!((c.reach_m() - 1.035).abs() < 1e-12, "reach {}", c.reach_m());
}

#[test]
fn zero_pose_points_straight_up_to_1289_mm() {
    let c = rv5as();
    let f = c.fk_flange(&[0.0; 6]);
    let p = f.translation.vector;
    assert!(p.x.abs() < 1e-12 && p.y.abs() < 1e-12, "{p:?}");
    assert!((p.z - 1.289).abs() < 1e-12, "z = {}", p.z);
    assert!(f.rotation.angle() < 1e-12);
    // Default tool = flange.
    assert_eq!(c.fk_tool(&[0.0; 6]), f);
}

#[test]
fn home_pose_matches_hand_geometry() {
    // (0, 0, π/2, 0, π/2, 0): forearm horizontal along +x at the elbow height 0.664 m, the
    // flange pointing down 0.125 m below the wrist centre (0.5, 0, 0.664).
    let c = rv5as();
    let f = c.fk_flange(&[0.0, 0.0, FRAC_PI_2, 0.0, FRAC_PI_2, 0.0]);
    let p = f.translation.vector;
    assert!((p - Vector3::new(0.5, 0.0, 0.539)).norm() < 1e-12, "{p:?}");
    let z = f.rotation * Vector3::z();
    assert!((z + Vector3::z()).norm() < 1e-12, "flange z {z:?}");
    // J1 = π/2 turns it to +y.
    let f = c.fk_flange(&[FRAC_PI_2, 0.0, FRAC_PI_2, 0.0, FRAC_PI_2, 0.0]);
    assert!((f.translation.vector - Vector3::new(0.0, 0.5, 0.539)).norm() < 1e-12);
}

#[test]
fn fk_matches_k_crate_on_random_configurations() {
    let ours = rv5as();
    let theirs = k_chain_from_file(ASSET_PATH);
    assert_eq!(theirs.dof(), 6);
    let mut rng = Rng(0x5EED_0001);
    let mut worst = (0.0f64, 0.0f64);
    for _ in 0..500 {
        let q = rng.joints_in(ours.limits());
        let d = max_abs_diff(
            &our_arrays(&ours.fk_flange(&q)),
            &k_fk(&theirs, "flange", &q),
        );
        worst = (worst.0.max(d.0), worst.1.max(d.1));
    }
    assert!(worst.0 < 1e-9 && worst.1 < 1e-9, "worst diff {worst:?}");
}

/// `/tf` is the FK: the per-joint transforms the recorder and the live views send
/// (`teleop_viz::TfTree`), composed the way a viewer composes them, land every link where the
/// chain's FK puts it, by the `JointState` names `j1`..`j6` (docs/CONTRACT.md §5).
#[test]
fn tf_tree_composes_to_the_chain_fk_by_joint_state_names() {
    let ours = rv5as();
    let tree = teleop_viz::TfTree::from_urdf(RV5AS_URDF).unwrap();
    assert_eq!(tree.root(), ours.base_link());
    let names = teleop_protocol::messages::JOINT_NAMES;
    assert_eq!(ours.joint_names().clone(), names.map(String::from));
    assert!(tree.joint_names().eq(names.iter().copied()));
    let mut rng = Rng(0x5EED_0007);
    for _ in 0..200 {
        let q = rng.joints_in(ours.limits());
        let viewer = tree.pose_of(ours.flange_link(), &names, &q).unwrap();
        let d = max_abs_diff(&our_arrays(&ours.fk_flange(&q)), &our_arrays(&viewer));
        assert!(d.0 < 1e-12 && d.1 < 1e-12, "q {q:?}: diff {d:?}");
    }
}

/// A chain with fixed joints before, between and after the revolute joints, rpy offsets and
/// non-unit axes: our folding must match k on it too.
const TWISTED_URDF: &str = r#"<?xml version="1.0"?>
<robot name="twisted" version="1.2">
  <link name="world"/><link name="b"/><link name="l1"/><link name="l2"/><link name="l2b"/>
  <link name="l3"/><link name="l4"/><link name="l5"/><link name="l6"/><link name="tool0"/>
  <joint name="mount" type="fixed"><parent link="world"/><child link="b"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.1 0.2 0.3"/></joint>
  <joint name="a1" type="revolute"><parent link="b"/><child link="l1"/>
    <origin xyz="0 0 0.2" rpy="0 0 0.5"/><axis xyz="0 0 2"/>
    <limit lower="-3" upper="3" effort="1" velocity="1" acceleration="2"/></joint>
  <joint name="a2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.05 0.02 0.3" rpy="0.3 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1" acceleration="2"/></joint>
  <joint name="mid" type="fixed"><parent link="l2"/><child link="l2b"/>
    <origin xyz="0 0 0.1" rpy="0 0.2 0"/></joint>
  <joint name="a3" type="revolute"><parent link="l2b"/><child link="l3"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="1 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1" acceleration="2"/></joint>
  <joint name="a4" type="revolute"><parent link="l3"/><child link="l4"/>
    <origin xyz="0.1 0 0.2" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1" acceleration="2"/></joint>
  <joint name="a5" type="revolute"><parent link="l4"/><child link="l5"/>
    <origin xyz="0 0 0.2" rpy="0.1 -0.4 0.2"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1" acceleration="2"/></joint>
  <joint name="a6" type="revolute"><parent link="l5"/><child link="l6"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1" acceleration="2"/></joint>
  <joint name="tcp" type="fixed"><parent link="l6"/><child link="tool0"/>
    <origin xyz="0 0.01 0.05" rpy="0 0 1.0"/></joint>
</robot>"#;

#[test]
fn fixed_joints_and_offsets_are_folded_like_k_does() {
    let ours = Chain::from_urdf_str(TWISTED_URDF).expect("valid chain");
    assert!(ours.wrist.is_none());
    assert_eq!(ours.flange_link(), "tool0");
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("twisted.urdf");
    std::fs::write(&path, TWISTED_URDF).expect("write");
    let theirs = k_chain_from_file(path.to_str().expect("utf8 path"));
    let mut rng = Rng(0x5EED_0002);
    for _ in 0..200 {
        let q = rng.joints_in(ours.limits());
        let d = max_abs_diff(
            &our_arrays(&ours.fk_flange(&q)),
            &k_fk(&theirs, "tool0", &q),
        );
        assert!(d.0 < 1e-9 && d.1 < 1e-9, "q {q:?}: diff {d:?}");
    }
}

fn replace_once(s: &str, from: &str, to: &str) -> String {
    assert!(s.contains(from), "test fixture must contain {from:?}");
    s.replacen(from, to, 1)
}

#[test]
fn invalid_urdf_is_rejected_with_typed_errors() {
    use KinematicsError as E;
    let r = |text: &str| Chain::from_urdf_str(text);

    assert!(matches!(r("not xml at all <"), Err(E::Parse { .. })));

    // Five revolute joints: drop J6 and the flange link.
    let fl = RV5AS_URDF
        .find("<link name=\"flange\">")
        .expect("flange link");
    let fl_end = RV5AS_URDF[fl..].find("</link>").expect("flange end") + fl + "</link>".len();
    let five = format!("{}{}", &RV5AS_URDF[..fl], &RV5AS_URDF[fl_end..]);
    let start = five.find("<!-- J6").expect("J6 comment");
    let end = five[start..].find("</joint>").expect("J6 end") + start + "</joint>".len();
    let five = format!("{}{}", &five[..start], &five[end..]);
    assert_eq!(r(&five).err(), Some(E::WrongDof { found: 5 }));

    // A prismatic joint.
    let pris = replace_once(RV5AS_URDF, "j3\" type=\"revolute", "j3\" type=\"prismatic");
    assert!(matches!(r(&pris), Err(E::UnsupportedJoint { joint, .. }) if joint == "j3"));

    // A branch: a second child hanging off the elbow.
    let branch = replace_once(
        RV5AS_URDF,
        "</robot>",
        r#"<link name="extra"/><joint name="j_extra" type="fixed"><parent link="elbow"/><child link="extra"/></joint></robot>"#,
    );
    assert!(
        matches!(r(&branch), Err(E::NotSerial { .. })),
        "{:?}",
        r(&branch)
    );

    // A joint referring to a missing link.
    let dangling = replace_once(
        RV5AS_URDF,
        "<child link=\"wrist\"/>",
        "<child link=\"nowhere\"/>",
    );
    assert!(matches!(r(&dangling), Err(E::NotSerial { .. })));

    // Two joints with the same name.
    let dup = replace_once(RV5AS_URDF, "name=\"j4\"", "name=\"j3\"");
    assert!(matches!(r(&dup), Err(E::NotSerial { .. })), "{:?}", r(&dup));

    // NaN origin.
    let nan = replace_once(RV5AS_URDF, "0 0 0.410", "0 NaN 0.410");
    assert!(matches!(r(&nan), Err(E::InvalidJoint { joint, .. }) if joint == "j3"));

    // Empty position range (inverted ranges are already refused by the parser).
    let inv = replace_once(
        RV5AS_URDF,
        "lower=\"-2.0944\" upper=\"2.0944\"",
        "lower=\"1\" upper=\"1\"",
    );
    assert!(matches!(r(&inv), Err(E::InvalidJoint { joint, .. }) if joint == "j5"));

    // Missing acceleration limit.
    let noacc = replace_once(
        RV5AS_URDF,
        "velocity=\"3.4383\" acceleration=\"9\"",
        "velocity=\"3.4383\"",
    );
    assert!(matches!(r(&noacc), Err(E::InvalidJoint { joint, .. }) if joint == "j4"));

    // Zero axis.
    let zero_axis = replace_once(RV5AS_URDF, "<axis xyz=\"0 1 0\"/>", "<axis xyz=\"0 0 0\"/>");
    assert!(matches!(r(&zero_axis), Err(E::InvalidJoint { joint, .. }) if joint == "j2"));

    // Seven revolute joints.
    let seven = replace_once(
        RV5AS_URDF,
        "</robot>",
        r#"<link name="extra"/><joint name="j7" type="revolute"><parent link="flange"/><child link="extra"/>
           <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1" acceleration="1"/></joint></robot>"#,
    );
    assert_eq!(r(&seven).err(), Some(E::WrongDof { found: 7 }));
}

#[test]
fn within_limits_reports_the_offending_joint() {
    let c = rv5as();
    let mut q = [0.0; 6];
    assert_eq!(c.within_limits(&q, 0.0), Ok(()));
    q[4] = 2.0;
    assert_eq!(c.within_limits(&q, 0.0), Ok(()));
    match c.within_limits(&q, 0.1) {
        Err(KinematicsError::OutOfLimits {
            joint: 4,
            value_rad,
            ..
        }) => assert_eq!(value_rad, 2.0),
        other => panic!("expected J5 out of limits, got {other:?}"),
    }
    q[4] = 0.0;
    q[0] = -4.2;
    assert!(matches!(
        c.within_limits(&q, 0.0),
        Err(KinematicsError::OutOfLimits { joint: 0, .. })
    ));
    q[0] = f64::NAN;
    assert!(matches!(
        c.within_limits(&q, 0.0),
        Err(KinematicsError::NonFinite { .. })
    ));
    let clamped = c.limits().clamp(&[9.0, -9.0, 0.0, 0.0, 0.0, 0.0], 0.1);
    assert!((clamped[0] - (4.18879 - 0.1)).abs() < 1e-12);
    assert!((clamped[1] - (-2.58309 + 0.1)).abs() < 1e-12);
}

#[test]
fn tool_offset_is_applied_and_validated() {
    let mut c = rv5as();
    assert!(
        c.set_tool(Isometry3::translation(f64::NAN, 0.0, 0.0))
            .is_err()
    );
    assert_eq!(
        *c.tool(),
        Isometry3::identity(),
        "rejected tool must not be stored"
    );
    c.set_tool(some_tool()).expect("finite tool");
    let q = [0.3, -0.4, 1.2, 0.5, -0.8, 1.1];
    let (dp, dr) = pose_dist(&c.fk_tool(&q), &(c.fk_flange(&q) * some_tool()));
    assert!(dp < 1e-15 && dr < 1e-12);
    // Zero pose: tool point = flange + tool translation (flange frame = base frame rotation).
    let p = c.fk_tool(&[0.0; 6]).translation.vector;
    assert!((p - Vector3::new(0.03, -0.02, 1.289 + 0.15)).norm() < 1e-12);
    assert!((c.reach_m() - (1.035 + some_tool().translation.vector.norm())).abs() < 1e-12);
}

// ---------------------------------------------------------------------------------------------
// Jacobian and conditioning

#[test]
fn jacobian_matches_finite_differences_of_fk() {
    let mut c = rv5as();
    c.set_tool(some_tool()).expect("tool");
    let mut rng = Rng(0x5EED_0003);
    let h = 1e-6;
    for _ in 0..200 {
        let q = rng.joints_in(c.limits());
        let j = c.jacobian(&q);
        for i in 0..6 {
            let mut qp = q;
            let mut qm = q;
            qp[i] += h;
            qm[i] -= h;
            let tp = c.fk_tool(&qp);
            let tm = c.fk_tool(&qm);
            let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
            let w = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
            for r in 0..3 {
                assert!(
                    (j[(r, i)] - v[r]).abs() < 1e-7,
                    "lin q {q:?} col {i} row {r}"
                );
                assert!(
                    (j[(r + 3, i)] - w[r]).abs() < 1e-7,
                    "ang q {q:?} col {i} row {r}"
                );
            }
        }
    }
}

#[test]
fn fk_and_jacobian_agrees_with_the_separate_calls() {
    let mut c = rv5as();
    c.set_tool(some_tool()).expect("tool");
    let mut rng = Rng(0x5EED_0004);
    for _ in 0..50 {
        let q = rng.joints_in(c.limits());
        let (t, j) = c.fk_and_jacobian(&q);
        let (dp, dr) = pose_dist(&t, &c.fk_tool(&q));
        assert!(dp < 1e-14 && dr < 1e-12);
        assert_eq!(j, c.jacobian(&q));
    }
}

#[test]
fn manipulability_and_condition_number_flag_singularities() {
    let c = rv5as();
    let home = [0.0, 0.0, FRAC_PI_2, 0.0, FRAC_PI_2, 0.0];
    let jh = c.jacobian(&home);
    let w_home = manipulability(&jh);
    // Closed form for this geometry: |det J| = a2·d4·|sin q3|·|x'|·|sin q5|, x' = 0.5 m here.
    assert!(
        (w_home - 0.410 * 0.500 * 0.5).abs() < 1e-12,
        "w_home {w_home}"
    );
    let jjt = jh * jh.transpose();
    assert!((w_home - jjt.determinant().sqrt()).abs() < 1e-12);
    assert!(condition_number(&jh).is_finite() && condition_number(&jh) > 1.0);

    // Wrist singularity q5 = 0, elbow stretched q3 = 0, wrist centre on the J1 axis.
    for q in [
        [0.0, 0.0, FRAC_PI_2, 0.0, 0.0, 0.0],
        [0.0, 0.3, 0.0, 0.0, FRAC_PI_2, 0.0],
        [0.0, 0.0, 0.0, 0.0, FRAC_PI_2, 0.0],
    ] {
        let j = c.jacobian(&q);
        assert!(
            manipulability(&j) < 1e-12,
            "q {q:?}: w {}",
            manipulability(&j)
        );
        assert!(
            condition_number(&j) > 1e10,
            "q {q:?}: cond {}",
            condition_number(&j)
        );
    }
    let mut bad = jh;
    bad[(0, 0)] = f64::NAN;
    assert_eq!(condition_number(&bad), f64::INFINITY);
}

#[test]
fn damping_law_grows_below_the_threshold() {
    let law = DampingLaw {
        lambda_min: 0.001,
        lambda_max: 0.1,
        manipulability_threshold: 0.02,
    };
    assert_eq!(law.lambda(0.5), 0.001);
    assert_eq!(law.lambda(0.02), 0.001);
    let mid = law.lambda(0.01);
    assert!((mid - (0.001f64.powi(2) + 0.1f64.powi(2) * 0.25).sqrt()).abs() < 1e-15);
    assert!((law.lambda(0.0) - (0.001f64.powi(2) + 0.01).sqrt()).abs() < 1e-15);
    assert_eq!(law.lambda(f64::NAN), law.lambda(0.0));
}

#[test]
fn dls_step_tracks_small_twists_and_stays_bounded_at_singularities() {
    let c = rv5as();
    let q = [0.2, -0.3, 1.4, 0.4, 1.0, -0.5];
    let twist = Vector6::new(1e-3, -2e-3, 0.5e-3, 2e-3, 1e-3, -1e-3);
    let dq = c.dls_step(&q, &twist, 0.05);
    let achieved = c.jacobian(&q) * Vector6::from_column_slice(&dq);
    assert!((achieved - twist).norm() < 1e-9, "{achieved:?}");
    // Applying it moves the tool by ≈ the twist (first order).
    let mut q2 = q;
    for i in 0..6 {
        q2[i] += dq[i];
    }
    let moved = c.fk_tool(&q2).translation.vector - c.fk_tool(&q).translation.vector;
    assert!((moved - twist.fixed_rows::<3>(0)).norm() < 1e-5);

    // Next to the wrist singularity (q5 → 0, J4 ∥ J6) a pure rotation about the base z axis
    // needs J1 plus a huge J4/J6 counter-motion; damping must keep the step bounded by
    // ‖e‖/(2λ_max).
    let sing = [0.0, 0.0, FRAC_PI_2, 0.0, 1e-4, 0.0];
    let big = Vector6::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.01);
    let dq = c.dls_step(&sing, &big, 0.05);
    let n = dq.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(n.is_finite() && n < 0.01 / (2.0 * 0.05) + 1e-9, "|dq| {n}");
    // Without damping the same step is huge.
    let undamped = dls_solve(&c.jacobian(&sing), &big, 0.0);
    assert!(undamped.norm() > 10.0, "{undamped:?}");

    let nan = Vector6::new(f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0);
    assert_eq!(c.dls_step(&q, &nan, 0.05), [0.0; 6]);
}

// ---------------------------------------------------------------------------------------------
// Inverse kinematics

#[test]
fn ik_roundtrip_from_nearby_and_far_seeds() {
    let mut c = rv5as();
    c.set_tool(some_tool()).expect("tool");
    let opts = IkOptions::default();
    let mut rng = Rng(0x5EED_0005);
    let mut tested = 0;
    while tested < 300 {
        let q = rng.joints_in(c.limits());
        if !is_regular(&c, &q) {
            continue;
        }
        tested += 1;
        let target = c.fk_tool(&q);
        // Nearby seed (teleop): a few hundredths of a radian away.
        let mut near = q;
        for v in near.iter_mut() {
            *v += rng.uniform(-0.05, 0.05);
        }
        let near = c.limits().clamp(&near, 0.0);
        // Far seed: anywhere.
        let far = rng.joints_in(c.limits());
        for seed in [near, far] {
            let sol = c
                .ik(&target, &seed, &opts)
                .unwrap_or_else(|e| panic!("q {q:?} seed {seed:?}: {e}"));
            let (dp, dr) = pose_dist(&c.fk_tool(&sol), &target);
            assert!(dp < 1e-6 && dr < 1e-6, "q {q:?}: residual {dp} m {dr} rad");
            assert_eq!(c.within_limits(&sol, 0.0), Ok(()));
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 512,
        // Do not write regression files into the source tree (shared by several engineers).
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    /// FK(IK(FK(q))) = FK(q) for regular q, with both limit policies and the fallback off
    /// for nearby seeds (the pure iteration must converge on its own).
    #[test]
    fn prop_fk_ik_fk_roundtrip(
        q in prop::array::uniform6(-1.0f64..1.0),
        d in prop::array::uniform6(-0.03f64..0.03),
        reject in any::<bool>(),
    ) {
        let c = rv5as();
        let l = c.limits();
        let mut qq = [0.0; 6];
        for i in 0..6 {
            qq[i] = 0.5 * (l.lower_rad[i] + l.upper_rad[i]) + q[i] * 0.95 * l.upper_rad[i];
        }
        prop_assume!(is_regular(&c, &qq));
        let target = c.fk_tool(&qq);
        let mut seed = qq;
        for i in 0..6 { seed[i] += d[i]; }
        let opts = IkOptions {
            limits: if reject { LimitPolicy::Reject } else { LimitPolicy::Clamp },
            analytic_fallback: false,
            ..IkOptions::default()
        };
        let sol = c.ik(&target, &c.limits().clamp(&seed, 0.0), &opts);
        prop_assert!(sol.is_ok(), "{:?}", sol);
        let sol = sol.unwrap_or([0.0; 6]);
        let (dp, dr) = pose_dist(&c.fk_tool(&sol), &target);
        prop_assert!(dp < 1e-6 && dr < 1e-6, "residual {} m {} rad", dp, dr);
        // From a nearby seed the solution is the nearby one, not another branch.
        let jd = (0..6).map(|i| (sol[i] - qq[i]).abs()).fold(0.0, f64::max);
        prop_assert!(jd < 1e-5, "moved to another branch: {:?} vs {:?}", sol, qq);
    }
}

#[test]
fn ik_analytic_candidates_are_exact_for_the_rv5as() {
    // Every closed-form candidate must reproduce the flange pose exactly (before polishing).
    let c = rv5as();
    let w = c.wrist.expect("spherical wrist");
    let mut rng = Rng(0x5EED_0006);
    let mut cands = [[0.0; 6]; 8];
    for _ in 0..200 {
        let q = rng.joints_in(c.limits());
        if !is_regular(&c, &q) {
            continue;
        }
        let target = c.fk_flange(&q);
        let n = Chain::analytic_candidates(&w, &target, &q, &mut cands);
        assert_eq!(n, 8);
        let mut found_original = false;
        for cand in cands.iter().take(n) {
            let (dp, dr) = pose_dist(&c.fk_flange(cand), &target);
            assert!(dp < 1e-9 && dr < 1e-9, "cand {cand:?} for {q:?}: {dp} {dr}");
            let wrapped = c.wrap_into_limits(cand, &q, 0.0);
            if (0..6).all(|i| (wrapped[i] - q[i]).abs() < 1e-9) {
                found_original = true;
            }
        }
        assert!(
            found_original,
            "the generating configuration {q:?} is one of the candidates"
        );
    }
}

#[test]
fn ik_rejects_out_of_reach_targets() {
    let c = rv5as();
    let opts = IkOptions::default();
    let seed = [0.0, 0.0, FRAC_PI_2, 0.0, FRAC_PI_2, 0.0];
    // 2 m away horizontally.
    let far = Isometry3::translation(2.0, 0.0, 0.5);
    match c.ik(&far, &seed, &opts) {
        Err(IkError::OutOfReach {
            distance_m, max_m, ..
        }) => {
            assert!(distance_m > max_m);
            assert!((max_m - 0.910).abs() < 1e-12);
        }
        other => panic!("expected OutOfReach, got {other:?}"),
    }
    // Just beyond the stretched arm straight up (flange at 1.289 m is the limit).
    let up = Isometry3::translation(0.0, 0.0, 1.289 + 1e-3);
    assert!(matches!(
        c.ik(&up, &seed, &opts),
        Err(IkError::OutOfReach { .. })
    ));
    // The stretched pose itself is reachable.
    let up_ok = Isometry3::translation(0.0, 0.0, 1.289);
    let q = c
        .ik(&up_ok, &seed, &opts)
        .expect("stretched pose reachable");
    assert!(pose_dist(&c.fk_tool(&q), &up_ok).0 < 1e-6);
    // Wrist centre too close to the shoulder (inside |a2 − d4| = 0.09 m).
    let inner = Isometry3::translation(0.0, 0.0, 0.254 + 0.125);
    assert!(matches!(
        c.ik(&inner, &seed, &opts),
        Err(IkError::OutOfReach { min_m, .. }) if (min_m - 0.09).abs() < 1e-12
    ));
    // Generic (non-spherical-wrist) chains use the summed-link-length bound.
    let t = Chain::from_urdf_str(TWISTED_URDF).expect("valid");
    let far = Isometry3::translation(0.0, 0.0, 10.0);
    assert!(matches!(
        t.ik(&far, &[0.0; 6], &opts),
        Err(IkError::OutOfReach { .. })
    ));
    // Non-finite input.
    let nan = Isometry3::translation(f64::NAN, 0.0, 0.0);
    assert!(matches!(
        c.ik(&nan, &seed, &opts),
        Err(IkError::InvalidInput { .. })
    ));
    let bad_seed = [f64::INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert!(matches!(
        c.ik(&up_ok, &bad_seed, &opts),
        Err(IkError::InvalidInput { .. })
    ));
}

#[test]
fn ik_reports_out_of_limit_solutions_under_reject() {
    let c = rv5as();
    // J5 at 2.3 rad is beyond its ±2.0944 limit; the flipped wrist needs −2.3: both out.
    let q_bad = [0.3, -0.2, 1.3, 0.4, 2.3, 0.2];
    let target = c.fk_tool(&q_bad);
    let opts = IkOptions {
        limits: LimitPolicy::Reject,
        analytic_fallback: false,
        ..IkOptions::default()
    };
    match c.ik(&target, &q_bad, &opts) {
        Err(IkError::OutOfLimits {
            joint,
            value_rad,
            upper_rad,
            ..
        }) => {
            assert_eq!(joint, 4);
            assert!((value_rad - 2.3).abs() < 1e-6 && value_rad > upper_rad);
        }
        other => panic!("expected OutOfLimits on J5, got {other:?}"),
    }
    // A margin counts too: a solution 0.05 rad inside the J2 limit fails a 0.1 rad margin.
    let q_edge = [0.0, 2.58309 - 0.05, 1.0, 0.3, 1.0, 0.0];
    let t_edge = c.fk_tool(&q_edge);
    let opts_m = IkOptions {
        limit_margin_rad: 0.1,
        ..opts
    };
    assert!(matches!(
        c.ik(&t_edge, &q_edge, &opts_m),
        Err(IkError::OutOfLimits { joint: 1, .. })
    ));
    // Without margin it is accepted.
    assert!(c.ik(&t_edge, &q_edge, &opts).is_ok());
}

#[test]
fn ik_solutions_always_respect_limits_under_clamp() {
    // Targets generated from configurations partly OUTSIDE the limits: whatever IK returns must
    // be inside the limits (with margin) and must really reach the target.
    let c = rv5as();
    let opts = IkOptions {
        limit_margin_rad: 0.05,
        ..IkOptions::default()
    };
    let mut rng = Rng(0x5EED_0007);
    let (mut ok, mut refused) = (0, 0);
    for _ in 0..300 {
        let mut q = rng.joints_in(c.limits());
        q[4] = rng.uniform(-PI, PI); // often beyond ±2.0944
        q[1] = rng.uniform(-PI, PI); // often beyond ±2.58309
        let target = c.fk_tool(&q);
        let seed = c.limits().clamp(&q, 0.05);
        match c.ik(&target, &seed, &opts) {
            Ok(sol) => {
                ok += 1;
                assert_eq!(c.within_limits(&sol, 0.05 - 1e-12), Ok(()), "sol {sol:?}");
                let (dp, dr) = pose_dist(&c.fk_tool(&sol), &target);
                assert!(dp < 1e-6 && dr < 1e-6, "{dp} {dr}");
            }
            Err(IkError::OutOfLimits { .. } | IkError::Unreachable { .. }) => refused += 1,
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert!(
        ok > 100,
        "most targets have an in-limit branch: ok {ok}, refused {refused}"
    );
}
