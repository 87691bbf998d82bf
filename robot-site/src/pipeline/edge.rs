//! The edge guard: at the boundary of what the arm can do, slow and stop — never wander, never
//! reverse.
//!
//! Owns: the decision, per engaged cycle, how much of the IK's joint step may be sent, and why
//! not all of it ([`EdgeLimit`]). Pure: a function of this cycle's inputs only.
//! Must never: allocate, log, read a clock, or bend the tool's path: it scales the increment
//! `d = q_raw − q_sent` by one factor in `[0, 1]`, or — to stop, or when the IK's step slows
//! down faster than the joints can — continues the last Cartesian step, decelerated within the
//! joint acceleration caps; the safety layer's caps after it still hold.
//!
//! # Why
//! A slow push toward a target the arm cannot reach made the damped-least-squares step do
//! whatever it could: slide along the reach sphere (hundreds of mm off the commanded line),
//! swing through the stretched-arm singularity onto the other elbow branch and come back down
//! (motion against the command), or — at a joint limit, where the safety layer clipped one joint
//! — turn a pure rotation into a 0.4 m translation. The IK has no notion of "the operator's
//! direction"; this stage adds it, after the IK and before the joint clamps.
//!
//! # What it checks, for the IK's step `d = q_raw − q_sent` (all factors scale `d` as a whole)
//! 1. **Braking room before every edge**, synchronised over the joints: the step may be at most
//!    `σ·d` with `σ = brake_room(room/|Δc|, A_σ)` (the safety layer's rule for joint limits,
//!    [`super::safety`] step 1) for each edge coordinate `c` the step moves toward, where `Δc` is
//!    its change over one step `d` and `A_σ = f_b·minᵢ A_i/|dᵢ|`: how fast the *whole* step can
//!    slow down within every joint's acceleration cap `A_i = f_a·q̈_max,i·T²`, planned at
//!    `f_b =` [`BRAKE_PLAN_FRAC`] of it (the rest is headroom for the step's own changes while
//!    the filter keeps steering). So the arm can always stop — along its path, all joints
//!    together — before the edge. The edges:
//!    each joint's limit margin ([`EdgeLimit::JointLimit`]); the stretched elbow `|q3| ≥`
//!    [`Q3_STOP_RAD`] ([`EdgeLimit::Reach`]); the aligned wrist `|q5| ≥` [`Q5_STOP_RAD`] and the
//!    wrist centre off the J1 axis by [`SHOULDER_STOP_M`] ([`EdgeLimit::Singularity`]).
//!    Scaling (not clipping one joint, as the safety layer does as a last resort) keeps the
//!    tool's direction: a clipped joint turns the motion sideways.
//! 2. **Singularity slow-down** (MoveIt Servo's scheme, `servo_calcs.cpp`
//!    `velocityScalingFactorForSingularity`: linear between a lower and a hard-stop threshold,
//!    only for motion *toward* the singularity; motion that increases manipulability is always
//!    allowed): with `w = |det J|`, if `w(q₁) < w(q_sent)` the step is scaled by
//!    `clamp((min(w(q_sent), w(q₁)) − W_STOP)/(W_SLOW − W_STOP), 0, 1)`.
//! 3. **Branch**: the shoulder / elbow / wrist indicators of [`crate::kinematics::Branch`] keep
//!    their signs from `q_sent` to `q₁` (a backstop: 1 already stops short of every crossing).
//!    → [`EdgeLimit::Branch`].
//! 4. **Direction**: the Cartesian motion the step really produces, `a = FK(q₁) ⊖ FK(q_sent)`,
//!    against the motion the filter asked for, `e = x_des ⊖ FK(q_sent)` (translation and
//!    rotation separately): the part of `a` across `e` plus the part against `e` (the
//!    *deviation*, rotation weighted by [`ROT_LENGTH_M`]) may be at most [`DEV_OK`] × the
//!    progress along `e` (+ [`DEV_ABS_M`]); up to [`DEV_STOP`] × the progress the step is scaled
//!    down linearly, beyond it the arm stops. A pure rotation command therefore cannot
//!    translate the tool, and a damped step that slides along the edge is stopped.
//! 5. **At the edge, the operator's direction**: near an edge (a check above acted,
//!    `w < W_SLOW`, or a joint within [`NEAR_LIMIT_RAD`] of its margin) the step is also held to
//!    the direction from `FK(q_sent)` to the operator's target `t` — the same deviation rule as
//!    in 4, with `t ⊖ FK(q_sent)` for `e` — and may never move back against it (in rotation:
//!    while the target orientation is more than [`TARGET_FAR_RAD`] away). Both matter:
//!    the filter may ask for a step back (when the guard slows it, the smooth filter's
//!    servo-lag lead `L·v` shrinks and its command falls behind the pose sent), and an exact
//!    step toward the filter's reference can still ratchet the arm along the edge (a step that
//!    moves away from the edge passes 1–3, and it need not point at the target).
//!
//! Here `q₁ = q_sent + min(σ_room, σ_acc)·d`: the step as it will be sent. The factor sent is
//! `σ_room · min(k_singular, k_direction)`, then bounded by `σ_acc`, the largest factor along `d`
//! that keeps every joint within its acceleration cap relative to `d_prev` — so the safety
//! layer's per-joint acceleration clamp, which would bend the path (near an edge a small
//! Cartesian change is a large joint one), has nothing left to do. The reason is the check with
//! the smallest factor. "Stop" (3–5, no feasible factor near an edge, or an IK step that slows
//! faster than the joints can) is the fastest synchronised deceleration *straight on*: the last
//! Cartesian step `FK(q_sent) ⊖ FK(q_sent − d_prev)` times `max(0, 1 − minᵢ A_i/|d_prev,i|)`,
//! mapped through `J(q_sent)` (braking along `d_prev` in joint space bends the tool's path
//! exactly where `J` changes fast: near an edge). The core re-syncs the filter to what was sent whenever the guard
//! acted, so the filter never winds up against the edge and resumes smoothly when the operator
//! comes back.
//!
//! # Thresholds (constants: they describe this arm's kinematics, not a site's preference)
//! - `W_STOP` = 0.01 = the safety layer's default damping threshold
//!   (`safety.manipulability_threshold`): the guard stops before the DLS damping starts, so
//!   everywhere the arm may go, the IK step is the exact one. For the RV-5AS, `|det J|` is ≈ 0.1
//!   at home; 0.01 is ~6° from a stretched elbow or an aligned wrist.
//! - `W_SLOW` = `W_STOP` × 30/17: MoveIt Servo's defaults are `lower_singularity_threshold` 17 and
//!   `hard_stop_singularity_threshold` 30 on the condition number `κ`; near one singularity
//!   `|det J| ∝ σ_min ∝ 1/κ`, so the same slow-down band is `W_SLOW/W_STOP = 30/17`.
//! - [`DEV_OK`] 2 %, [`DEV_STOP`] 10 %: an exact IK step deviates from `e` by the linearisation
//!   error only (≪ 1 % of a sub-millimetre cycle step); 10 % is ~6° of turn, far beyond any
//!   correct step and well short of the 10 mm off-line bound over a slowing approach.
//! - [`ROT_LENGTH_M`] 0.1 m: 1 rad of tool rotation counts like 100 mm of translation (the
//!   RV-5AS wrist-to-flange scale).
//! - [`Q3_STOP_RAD`], [`Q5_STOP_RAD`] 0.1 rad (≈ 6°) and [`SHOULDER_STOP_M`] 0.05 m: where that
//!   factor of `|det J|` is at ~10 % of its home value — the same place as `W_STOP`, one
//!   singularity at a time (the elbow costs < 0.2 % of the reach there).

use nalgebra::{Isometry3, Matrix6, Vector3};

use super::config::{SafetyConfig, WorkspaceBox};
use super::filter::twist_between;
use super::safety::brake_room;
use super::supervisor::EdgeLimit;
use crate::kinematics::{Chain, Joints, dls_solve, manipulability};

/// Manipulability `|det J|` at which motion toward a singularity stops (see module docs).
pub const W_STOP: f64 = 0.01;
/// Manipulability below which motion toward a singularity slows (MoveIt Servo's band).
pub const W_SLOW: f64 = W_STOP * 30.0 / 17.0;
/// Deviation (across + against the asked motion) allowed at full speed, fraction of progress.
pub const DEV_OK: f64 = 0.02;
/// Deviation at which the step is stopped, fraction of progress.
pub const DEV_STOP: f64 = 0.10;
/// Deviation always allowed per cycle (numerical floor), m.
pub const DEV_ABS_M: f64 = 1e-6;
/// Length that converts a rotation (rad) into a comparable translation (m).
pub const ROT_LENGTH_M: f64 = 0.1;
/// The elbow may not come closer to stretched (`q3 = 0`) than this, rad.
pub const Q3_STOP_RAD: f64 = 0.1;
/// The wrist may not come closer to aligned (`q5 = 0`) than this, rad.
pub const Q5_STOP_RAD: f64 = 0.1;
/// The wrist centre may not come closer to the J1 axis than this, m.
pub const SHOULDER_STOP_M: f64 = 0.05;
/// Check 5 holds the rotation to the target orientation only while it is this far, rad:
/// closer, the smooth filter's rotation lead (0.043 s × the angular speed) may pass it and
/// come back, and stopping that makes the guard chatter.
pub const TARGET_FAR_RAD: f64 = 0.05;
/// Fraction of the synchronised deceleration the braking before an edge is planned with.
pub const BRAKE_PLAN_FRAC: f64 = 0.5;
/// A joint this close to its limit margin counts as "at the edge" (no reversing), rad.
pub const NEAR_LIMIT_RAD: f64 = 0.05;
/// Asked translations below this have no direction (everything moved counts as deviation), m.
const EPS_P_M: f64 = 1e-7;
/// … rotations, rad.
const EPS_R_RAD: f64 = 1e-6;

/// One cycle's inputs (borrowed from the core, never stored).
pub struct EdgeStep<'a> {
    /// The kinematic chain.
    pub chain: &'a Chain,
    /// Safety configuration (joint margin, acceleration fraction).
    pub cfg: &'a SafetyConfig,
    /// Nominal cycle, s.
    pub dt_s: f64,
    /// Last command sent.
    pub q_sent: &'a Joints,
    /// The increment sent last cycle (the current joint velocity × T).
    pub d_prev: &'a Joints,
    /// `FK(q_sent)`.
    pub fk_sent: &'a Isometry3<f64>,
    /// `|det J(q_sent)|`.
    pub manipulability: f64,
    /// `J(q_sent)` (rows `v`, `ω`; base frame; tool point).
    pub jacobian: &'a Matrix6<f64>,
    /// DLS damping at `q_sent`.
    pub damping: f64,
    /// The tool pose the filter asked for this cycle (after the workspace box).
    pub x_des: &'a Isometry3<f64>,
    /// The operator's target `anchor ∘ delta` (after the box), if any.
    pub target: Option<&'a Isometry3<f64>>,
    /// The IK's joint command.
    pub q_raw: &'a Joints,
}

/// The guard's decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeVerdict {
    /// Joints to pass on to the safety layer: `q_sent + scale·(q_raw − q_sent)` (a stop: the
    /// decelerated continuation of the last Cartesian step).
    pub q: Joints,
    /// The factor applied to the IK's step, `[0, 1]` (0 for a stop).
    pub scale: f64,
    /// Why the edge slowed or stopped the step (`None` if only the acceleration caps shaped it).
    pub limit: Option<EdgeLimit>,
}

/// `(along, across)`: the component of `a` along `e` and the size of the rest; with no
/// direction in `e`, all of `a` is across.
#[inline]
fn split(a: &Vector3<f64>, e: &Vector3<f64>, eps: f64) -> (f64, f64) {
    let n = e.norm();
    if n <= eps {
        return (0.0, a.norm());
    }
    let u = e / n;
    let along = a.dot(&u);
    (along, (a - u * along).norm())
}

/// Reason for a singularity limit at `q`: the stretched elbow is the reach.
fn singular_reason(chain: &Chain, q: &Joints) -> EdgeLimit {
    match chain.branch(q).map(|b| b.nearest(chain.arm_length_m()).0) {
        Some(1) => EdgeLimit::Reach,
        _ => EdgeLimit::Singularity,
    }
}

/// True if some joint is within [`NEAR_LIMIT_RAD`] of its limit margin.
fn near_joint_limit(s: &EdgeStep<'_>) -> bool {
    let l = s.chain.limits();
    (0..6).any(|i| {
        let hi = l.upper_rad[i] - s.cfg.joint_margin_rad;
        let lo = l.lower_rad[i] + s.cfg.joint_margin_rad;
        s.q_sent[i] > hi - NEAR_LIMIT_RAD || s.q_sent[i] < lo + NEAR_LIMIT_RAD
    })
}

/// True if the tool (`p_sent`) sits on a face of the workspace box and the operator's target
/// lies on the same face: the box clamped the target and holds the arm there
/// ([`EdgeLimit::Workspace`]). Tolerances: 1 mm for the arm, 1 µm for the clamped target.
pub fn held_at_box(b: &WorkspaceBox, p_sent: &Vector3<f64>, target: &Isometry3<f64>) -> bool {
    let t = &target.translation.vector;
    (0..3).any(|i| {
        [b.min_m[i], b.max_m[i]]
            .iter()
            .any(|f| (t[i] - f).abs() < 1e-6 && (p_sent[i] - f).abs() < 1e-3)
    })
}

/// Per-joint acceleration cap per cycle², `A_i = f_a·q̈_max,i·T²`.
fn acc_caps(s: &EdgeStep<'_>) -> Joints {
    let l = s.chain.limits();
    std::array::from_fn(|i| s.cfg.acc_frac * l.max_acc_rad_s2[i] * s.dt_s * s.dt_s)
}

/// How fast the whole increment `d` can shrink per cycle, in units of `d`: `minᵢ A_i/|dᵢ|`.
fn sync_decel(d: &Joints, a_cap: &Joints) -> f64 {
    let mut a = f64::INFINITY;
    for (di, ai) in d.iter().zip(a_cap) {
        if di.abs() > 1e-15 {
            a = a.min(ai / di.abs());
        }
    }
    a
}

/// Tracks the smallest factor and its reason.
struct Least {
    k: f64,
    why: Option<EdgeLimit>,
}

impl Least {
    fn offer(&mut self, k: f64, why: EdgeLimit) {
        if k < self.k {
            self.k = k.max(0.0);
            self.why = Some(why);
        }
    }
}

/// The braking-room factor for an edge coordinate `room` away that one step `d` moves `delta`
/// toward (both in the coordinate's unit), with the synchronised deceleration `a_sigma`.
#[inline]
fn room_factor(room: f64, delta: f64, a_sigma: f64) -> f64 {
    if delta <= 0.0 {
        return 1.0;
    }
    if room <= 0.0 {
        return 0.0;
    }
    if !a_sigma.is_finite() {
        return (room / delta).min(1.0);
    }
    brake_room(room / delta, a_sigma).min(1.0)
}

/// The guard. See the module documentation.
pub fn guard(s: &EdgeStep<'_>) -> EdgeVerdict {
    let d: Joints = std::array::from_fn(|i| {
        let v = s.q_raw[i] - s.q_sent[i];
        if v.is_finite() { v } else { 0.0 }
    });
    if d.iter().all(|v| *v == 0.0) {
        return EdgeVerdict {
            q: *s.q_sent,
            scale: 1.0,
            limit: None,
        };
    }
    let a_cap = acc_caps(s);
    // The fastest synchronised stop, straight on in Cartesian space: the last Cartesian step
    // (`FK(q_sent) ⊖ FK(q_sent − d_prev)`), shortened by the deceleration the joints allow,
    // mapped back through `J(q_sent)`. (Braking along `d_prev` in joint space bends the tool's
    // path where `J` changes fast — exactly near an edge.)
    let stop = |limit| {
        let k = (1.0 - sync_decel(s.d_prev, &a_cap)).max(0.0);
        EdgeVerdict {
            q: straight_on(s, k),
            scale: 0.0,
            limit: Some(limit),
        }
    };
    let a_sigma = BRAKE_PLAN_FRAC * sync_decel(&d, &a_cap);
    let l = s.chain.limits();
    let b0 = s.chain.branch(s.q_sent);

    // 1. Braking room before every edge.
    let mut room = Least { k: 1.0, why: None };
    for (i, &di) in d.iter().enumerate() {
        let hi = l.upper_rad[i] - s.cfg.joint_margin_rad;
        let lo = l.lower_rad[i] + s.cfg.joint_margin_rad;
        let k = if di > 0.0 {
            room_factor(hi - s.q_sent[i], di, a_sigma)
        } else {
            room_factor(s.q_sent[i] - lo, -di, a_sigma)
        };
        room.offer(k, EdgeLimit::JointLimit);
    }
    if b0.is_some() {
        for (j, stop_rad, why) in [
            (2, Q3_STOP_RAD, EdgeLimit::Reach),
            (4, Q5_STOP_RAD, EdgeLimit::Singularity),
        ] {
            let q = s.q_sent[j];
            let toward = if q >= 0.0 { -d[j] } else { d[j] };
            room.offer(room_factor(q.abs() - stop_rad, toward, a_sigma), why);
        }
    }
    let q_full: Joints = std::array::from_fn(|i| s.q_sent[i] + d[i]);
    if let (Some(b0), Some(b1)) = (b0, s.chain.branch(&q_full)) {
        let toward = b0.shoulder_m.abs() - b1.shoulder_m.abs();
        room.offer(
            room_factor(b0.shoulder_m.abs() - SHOULDER_STOP_M, toward, a_sigma),
            EdgeLimit::Singularity,
        );
    }
    if room.k <= 0.0 {
        return stop(room.why.unwrap_or(EdgeLimit::JointLimit));
    }
    // Judge the step that will really be sent: the acceleration caps may shorten it a lot (a
    // `none` filter's far target gives a huge, non-linear `d`).
    let feas = feasible(&d, s.d_prev, &a_cap);
    let k_probe = feas.map_or(room.k, |(_, hi)| room.k.min(hi));
    let q1: Joints = std::array::from_fn(|i| s.q_sent[i] + k_probe * d[i]);
    let (fk1, j1) = s.chain.fk_and_jacobian(&q1);
    let mut edge = room.k < 1.0;

    // 3. Branch (backstop).
    if let (Some(b0), Some(b1)) = (b0, s.chain.branch(&q1))
        && b0.differs(&b1)
    {
        return stop(EdgeLimit::Branch);
    }

    // 2. Singularity slow-down, toward it only.
    let mut rest = Least { k: 1.0, why: None };
    let w0 = s.manipulability;
    let w1 = manipulability(&j1);
    edge |= w0 < W_SLOW;
    if w1 < w0 {
        let k = ((w0.min(w1) - W_STOP) / (W_SLOW - W_STOP)).clamp(0.0, 1.0);
        rest.offer(k, singular_reason(s.chain, s.q_sent));
    }

    // 4. Direction.
    let e = twist_between(s.x_des, s.fk_sent);
    let a = twist_between(&fk1, s.fk_sent);
    let (ep, er) = (
        e.fixed_rows::<3>(0).into_owned(),
        e.fixed_rows::<3>(3).into_owned(),
    );
    let (ap, ar) = (
        a.fixed_rows::<3>(0).into_owned(),
        a.fixed_rows::<3>(3).into_owned(),
    );
    let (along_p, across_p) = split(&ap, &ep, EPS_P_M);
    let (along_r, across_r) = split(&ar, &er, EPS_R_RAD);
    let progress = along_p.max(0.0) + ROT_LENGTH_M * along_r.max(0.0);
    let deviation =
        across_p + (-along_p).max(0.0) + ROT_LENGTH_M * (across_r + (-along_r).max(0.0));
    let ok = DEV_OK * progress + DEV_ABS_M;
    let hard = DEV_STOP * progress + 2.0 * DEV_ABS_M;
    let dir_why = room
        .why
        .unwrap_or_else(|| singular_reason(s.chain, s.q_sent));
    if deviation >= hard {
        return stop(dir_why);
    }
    if deviation > ok {
        rest.offer((hard - deviation) / (hard - ok), dir_why);
    }
    edge |= rest.k < 1.0;

    // 5. At the edge, follow the operator's direction, never back against it.
    if (edge || near_joint_limit(s))
        && let Some(t) = s.target
    {
        let to = twist_between(t, s.fk_sent);
        let tp = to.fixed_rows::<3>(0).into_owned();
        let tr = to.fixed_rows::<3>(3).into_owned();
        let back_p = tp.norm() > EPS_P_M && ap.dot(&tp) < -DEV_ABS_M * tp.norm();
        let back_r = tr.norm() > TARGET_FAR_RAD && ar.dot(&tr) < -DEV_ABS_M * tr.norm();
        let why = rest
            .why
            .or(room.why)
            .unwrap_or_else(|| singular_reason(s.chain, s.q_sent));
        if back_p || back_r {
            return stop(why);
        }
        let (along_p, across_p) = split(&ap, &tp, EPS_P_M);
        let (along_r, across_r) = if tr.norm() > TARGET_FAR_RAD {
            split(&ar, &tr, EPS_R_RAD)
        } else {
            (0.0, 0.0)
        };
        let progress = along_p.max(0.0) + ROT_LENGTH_M * along_r.max(0.0);
        let deviation = across_p + ROT_LENGTH_M * across_r;
        let ok = DEV_OK * progress + DEV_ABS_M;
        let hard = DEV_STOP * progress + 2.0 * DEV_ABS_M;
        if deviation >= hard {
            return stop(why);
        }
        if deviation > ok {
            rest.offer((hard - deviation) / (hard - ok), why);
        }
    }

    let scale = (room.k * rest.k).clamp(0.0, 1.0);
    let limit = if rest.k < 1.0 && (rest.k < room.k || room.why.is_none()) {
        rest.why
    } else {
        room.why
    };
    // Keep the step within every joint's acceleration cap *along its direction* (the largest
    // feasible factor up to `scale`), so the safety layer's per-joint clamp does not bend the
    // path — near an edge a small Cartesian change is a large joint one. If no factor along `d`
    // is feasible: at the edge the synchronised stop, elsewhere the safety layer decides.
    let why = limit.unwrap_or_else(|| singular_reason(s.chain, s.q_sent));
    match feas {
        Some((lo, _)) if lo > 1.0 => {
            // The IK's step slows down faster than the joints can: the fastest synchronised
            // deceleration straight on instead, rather than the safety layer's per-joint
            // clamp, which bends the path.
            let k = (1.0 - sync_decel(s.d_prev, &a_cap)).max(0.0);
            EdgeVerdict {
                q: straight_on(s, k),
                scale: 1.0,
                limit: (scale < 1.0).then_some(why),
            }
        }
        Some((lo, hi)) => {
            let k = scale.min(hi).max(lo).min(1.0);
            EdgeVerdict {
                q: std::array::from_fn(|i| s.q_sent[i] + k * d[i]),
                scale: k,
                limit: (scale < 1.0).then_some(why),
            }
        }
        None if edge || scale < 1.0 || near_joint_limit(s) => stop(why),
        // No factor along `d` fits the caps: the step turns back against the joints' motion
        // (the admittance yield reversing an approach at first contact, an operator reversing).
        // Blend the increment from the last one toward `d`, every joint by the same fraction of
        // its change, so the tool's velocity moves along the straight line from the old one to
        // the new one. The safety layer's per-joint clamp instead reversed the joints with the
        // most acceleration headroom first and swung the tool sideways (13 mm along x while a
        // block-stacking contact yielded upward).
        // The blended step keeps part of the last one, which the checks above did not judge:
        // it is sent only if it keeps the branch and stays out of the singularity slow band
        // (the safety layer after it still enforces the joint margins); otherwise the stop.
        None => {
            // Toward the step as the safety layer's speed scaling would leave it (uniform, so
            // the direction is kept): the blend of two steps within the speed caps stays within
            // them, and the per-joint clamps after it have nothing to do.
            let v_cap = vel_caps(s);
            let k_v = (0..6)
                .filter(|&i| d[i].abs() > v_cap[i])
                .map(|i| v_cap[i] / d[i].abs())
                .fold(1.0f64, f64::min);
            let d_v: Joints = std::array::from_fn(|i| d[i] * k_v);
            let lam = blend_factor(&d_v, s.d_prev, &a_cap);
            let q: Joints =
                std::array::from_fn(|i| s.q_sent[i] + s.d_prev[i] + lam * (d_v[i] - s.d_prev[i]));
            // (Here `w(q_sent) ≥ W_SLOW`: a step that starts in the slow band is at the edge.)
            let w = manipulability(&s.chain.jacobian(&q));
            match (b0, s.chain.branch(&q)) {
                (Some(b0), Some(b1)) if b0.differs(&b1) => stop(EdgeLimit::Branch),
                _ if w < W_SLOW => stop(singular_reason(s.chain, s.q_sent)),
                _ => EdgeVerdict {
                    q,
                    scale: 1.0,
                    limit: None,
                },
            }
        }
    }
}

/// Per-joint speed caps per cycle, `V_i = f_v·q̇_max,i·T` (the safety layer's).
fn vel_caps(s: &EdgeStep<'_>) -> Joints {
    let l = s.chain.limits();
    std::array::from_fn(|i| s.cfg.vel_frac * l.max_vel_rad_s[i] * s.dt_s)
}

/// The largest `λ ∈ [0, 1]` with `|λ·(dᵢ − d_prev,i)| ≤ A_i` on every joint.
fn blend_factor(d: &Joints, d_prev: &Joints, a_cap: &Joints) -> f64 {
    let mut lam: f64 = 1.0;
    for ((&di, &pi), &ai) in d.iter().zip(d_prev).zip(a_cap) {
        let change = (di - pi).abs();
        if change > 1e-15 {
            lam = lam.min(ai / change);
        }
    }
    lam.max(0.0)
}

/// `q_sent + J⁺·(k · (FK(q_sent) ⊖ FK(q_sent − d_prev)))`: continue the last Cartesian step,
/// scaled by `k`, from where the arm is.
fn straight_on(s: &EdgeStep<'_>, k: f64) -> Joints {
    if k <= 0.0 {
        return *s.q_sent;
    }
    let q_before: Joints = std::array::from_fn(|i| s.q_sent[i] - s.d_prev[i]);
    let last = twist_between(s.fk_sent, &s.chain.fk_tool(&q_before));
    let dq = dls_solve(s.jacobian, &(last * k), s.damping);
    std::array::from_fn(|i| s.q_sent[i] + if dq[i].is_finite() { dq[i] } else { 0.0 })
}

/// The factors `σ ∈ [lo, hi] ⊂ [0, ∞)` for which `|σ·dᵢ − d_prev,i| ≤ A_i` on every joint, if any.
fn feasible(d: &Joints, d_prev: &Joints, a_cap: &Joints) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (0.0f64, f64::INFINITY);
    for ((&di, &pi), &ai) in d.iter().zip(d_prev).zip(a_cap) {
        let (a, b) = (pi - ai, pi + ai);
        if di.abs() <= 1e-15 {
            if a > 0.0 || b < 0.0 {
                return None;
            }
            continue;
        }
        let (x, y) = if di > 0.0 {
            (a / di, b / di)
        } else {
            (b / di, a / di)
        };
        lo = lo.max(x);
        hi = hi.min(y);
    }
    (lo <= hi).then_some((lo, hi))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::Chain;

    const HOME: Joints = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];

    fn step<'a>(
        chain: &'a Chain,
        cfg: &'a SafetyConfig,
        q_sent: &'a Joints,
        fk_sent: &'a Isometry3<f64>,
        x_des: &'a Isometry3<f64>,
        q_raw: &'a Joints,
    ) -> EdgeStep<'a> {
        EdgeStep {
            chain,
            cfg,
            dt_s: 0.0035,
            q_sent,
            d_prev: &[0.0; 6],
            fk_sent,
            manipulability: manipulability(&chain.jacobian(q_sent)),
            // Tests only: a leaked Jacobian keeps this function's signature short.
            jacobian: Box::leak(Box::new(chain.jacobian(q_sent))),
            damping: 0.0,
            x_des,
            target: Some(x_des),
            q_raw,
        }
    }

    #[test]
    fn an_exact_step_passes_untouched() {
        let c = Chain::rv5as().unwrap();
        let cfg = SafetyConfig::default();
        let fk = c.fk_tool(&HOME);
        let mut x = fk;
        x.translation.vector.x += 0.0005;
        let dq = c.dls_step(&HOME, &twist_between(&x, &fk), 0.0);
        let q_raw: Joints = std::array::from_fn(|i| HOME[i] + dq[i]);
        // Cruising: the same step as the last one.
        let v = guard(&EdgeStep {
            d_prev: &dq,
            ..step(&c, &cfg, &HOME, &fk, &x, &q_raw)
        });
        assert_eq!(v.limit, None);
        assert_eq!(v.q, q_raw);
    }

    #[test]
    fn a_reversal_blends_the_velocity_within_the_caps_and_stays_on_its_line() {
        // Moving down at 20 mm/s; the next step asks for 130 mm/s up (a yield at first
        // contact). No factor along the asked step fits the acceleration caps; the guard
        // blends every joint by the same fraction, so the tool stays on the vertical.
        let c = Chain::rv5as().unwrap();
        let cfg = SafetyConfig::default();
        let q0: Joints = [0.3, 0.4, 1.2, 0.1, 1.3, -0.2];
        let fk = c.fk_tool(&q0);
        let dt = 0.0035;
        let along_z = |v_m_s: f64| {
            let mut x = fk;
            x.translation.vector.z += v_m_s * dt;
            c.dls_step(&q0, &twist_between(&x, &fk), 0.0)
        };
        let d_prev: Joints = along_z(-0.02);
        let up = along_z(0.13);
        let q_raw: Joints = std::array::from_fn(|i| q0[i] + up[i]);
        let mut x_des = fk;
        x_des.translation.vector.z += 0.13 * dt;
        let v = guard(&EdgeStep {
            d_prev: &d_prev,
            ..step(&c, &cfg, &q0, &fk, &x_des, &q_raw)
        });
        let caps = acc_caps(&step(&c, &cfg, &q0, &fk, &x_des, &q_raw));
        let mut used = 0.0f64;
        for i in 0..6 {
            let change = v.q[i] - q0[i] - d_prev[i];
            assert!(
                change.abs() <= caps[i] * (1.0 + 1e-9),
                "J{}: {change} > {}",
                i + 1,
                caps[i]
            );
            used = used.max(change.abs() / caps[i]);
        }
        // As fast as the caps allow: the binding joint uses all of its cap.
        assert!(used > 1.0 - 1e-9, "{used}");
        let moved = twist_between(&c.fk_tool(&v.q), &fk);
        let sideways = (moved[0].powi(2) + moved[1].powi(2)).sqrt();
        // The tool's velocity turned measurably toward the asked one (from −20 mm/s; one cycle
        // of the caps is a few mm/s here), along the vertical, with no sideways swing.
        assert!(moved[2] / dt > -0.017, "{} m/s", moved[2] / dt);
        assert!(sideways < 0.02 * moved[2].abs().max(1e-7), "{moved:?}");
    }

    #[test]
    fn a_blend_at_a_joints_speed_cap_still_turns() {
        // J1 at its speed cap wants more while the others reverse: the blend goes toward the
        // speed-scaled step (as the safety layer would scale it), so it turns instead of
        // repeating the last step forever, and stays within every cap.
        let c = Chain::rv5as().unwrap();
        let cfg = SafetyConfig::default();
        let q0: Joints = [0.0, 0.4, 1.2, 0.1, 1.3, -0.2];
        let fk = c.fk_tool(&q0);
        let dt = 0.0035;
        let l = c.limits();
        let v_cap: Joints = std::array::from_fn(|i| cfg.vel_frac * l.max_vel_rad_s[i] * dt);
        let a_cap: Joints = std::array::from_fn(|i| cfg.acc_frac * l.max_acc_rad_s2[i] * dt * dt);
        let mut d_prev: Joints = std::array::from_fn(|i| 0.2 * v_cap[i]);
        d_prev[0] = v_cap[0];
        let d: Joints = std::array::from_fn(|i| if i == 0 { 2.0 * v_cap[0] } else { -d_prev[i] });
        let q_raw: Joints = std::array::from_fn(|i| q0[i] + d[i]);
        let x_des = c.fk_tool(&q_raw);
        let v = guard(&EdgeStep {
            d_prev: &d_prev,
            ..step(&c, &cfg, &q0, &fk, &x_des, &q_raw)
        });
        let sent: Joints = std::array::from_fn(|i| v.q[i] - q0[i]);
        assert_eq!((v.scale, v.limit), (1.0, None), "not the blend: {v:?}");
        for i in 0..6 {
            assert!(
                sent[i].abs() <= v_cap[i] * (1.0 + 1e-9),
                "J{} speed {}",
                i + 1,
                sent[i]
            );
            assert!(
                (sent[i] - d_prev[i]).abs() <= a_cap[i] * (1.0 + 1e-9),
                "J{} acceleration",
                i + 1
            );
        }
        let turned = (0..6)
            .map(|i| (sent[i] - d_prev[i]).abs())
            .fold(0.0, f64::max);
        assert!(turned > 0.5 * a_cap[0], "frozen at the last step: {sent:?}");
    }

    #[test]
    fn a_step_that_translates_a_pure_rotation_is_stopped() {
        let c = Chain::rv5as().unwrap();
        let cfg = SafetyConfig::default();
        let fk = c.fk_tool(&HOME);
        let x = Isometry3::from_parts(
            fk.translation,
            nalgebra::UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.002, 0.0)) * fk.rotation,
        );
        // Only J2 moves: the tool translates ~0.7 mm and rotates 2 mrad: mostly sideways.
        let mut q_raw = HOME;
        q_raw[1] += 0.002;
        let v = guard(&step(&c, &cfg, &HOME, &fk, &x, &q_raw));
        assert_eq!(v.scale, 0.0, "{v:?}");
        assert!(v.limit.is_some());
    }

    #[test]
    fn held_at_box_needs_the_arm_and_the_target_on_the_same_face() {
        let b = WorkspaceBox {
            min_m: [-1.0, -1.0, -0.1],
            max_m: [1.0, 1.0, 1.3],
        };
        let on_floor = |z| Isometry3::translation(0.4, 0.0, z);
        let arm = Vector3::new(0.4, 0.0, -0.0995);
        assert!(held_at_box(&b, &arm, &on_floor(-0.1)));
        assert!(!held_at_box(&b, &arm, &on_floor(-0.05)));
        assert!(!held_at_box(
            &b,
            &Vector3::new(0.4, 0.0, 0.2),
            &on_floor(-0.1)
        ));
    }

    #[test]
    fn crossing_the_stretched_elbow_is_a_branch_change() {
        let c = Chain::rv5as().unwrap();
        let cfg = SafetyConfig::default();
        let q0 = [0.0, 0.3, 0.001, 0.0, 1.0, 0.0];
        let fk = c.fk_tool(&q0);
        let mut q_raw = q0;
        q_raw[2] = -0.001;
        let x = c.fk_tool(&q_raw);
        let v = guard(&step(&c, &cfg, &q0, &fk, &x, &q_raw));
        assert!(
            matches!(v.limit, Some(EdgeLimit::Branch | EdgeLimit::Reach)),
            "{v:?}"
        );
        assert_eq!(v.q, q0);
    }

    #[test]
    fn toward_a_singularity_slows_but_away_from_it_is_free() {
        let c = Chain::rv5as().unwrap();
        let cfg = SafetyConfig::default();
        // Elbow nearly stretched: w in the slow-down band.
        let mut q0 = [0.0, 0.3, 0.0, 0.0, 1.2, 0.0];
        let mut lo: f64 = 0.0;
        let mut hi: f64 = 1.0;
        for _ in 0..60 {
            q0[2] = 0.5 * (lo + hi);
            let w = manipulability(&c.jacobian(&q0));
            if w > 0.5 * (W_SLOW + W_STOP) {
                hi = q0[2];
            } else {
                lo = q0[2];
            }
        }
        let fk = c.fk_tool(&q0);
        for (dq3, slowed) in [(-1e-4, true), (1e-4, false)] {
            let mut q_raw = q0;
            q_raw[2] += dq3;
            let x = c.fk_tool(&q_raw);
            let v = guard(&step(&c, &cfg, &q0, &fk, &x, &q_raw));
            if slowed {
                assert!(v.scale < 0.9, "{v:?}");
                assert_eq!(v.limit, Some(EdgeLimit::Reach));
            } else {
                assert_eq!(v.limit, None, "{v:?}");
            }
        }
    }
}
