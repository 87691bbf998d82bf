//! The synthetic cell: where the table and the task objects are, in the robot base frame
//! (m; x forward, y left, z up; docs/CONTRACT.md §3).
//!
//! The RV-5AS stands on the table top, so the table plane is `z = 0`. The end-effector frame the
//! tasks move is the tool centre point between the gripper fingertips (tool z pointing down at
//! home). With the default TCP (= flange, docs/CONTRACT.md §3) the numbers are the same; a real
//! gripper needs its TCP configured at the site so the fingertips, not the flange, reach these
//! points.
//!
//! ```text
//!            +y (left)
//!             ^
//!   source    |   [P] peg holder (0.40, 0.24)    [S] screwdriver slot (0.52, 0.22)
//!   side      |   blocks / Bandu pieces at x 0.38–0.62, y 0.10–0.30
//!   ----------R-------------------------------------------------> +x (forward)
//!   build     |   bottle lying at (0.48, −0.02), stop edge at x = 0.62
//!   side      |   build columns at y −0.14…−0.20;  [H] hole (0.55, −0.16)
//!             |   human for the handover at (0.28, −0.58, 0.36)
//! ```
//! Every target stays ≥ 0.25 m forward of the base (so ≥ 0.15 m from the base axis), below
//! 0.65 m from the shoulder point (well inside the 0.91 m reach) and ≥ 1.5 cm above the table.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// Table plane, m (base frame).
pub const TABLE_Z_M: f64 = 0.0;
/// Shoulder (J2) point, m: reach is measured from here.
pub const SHOULDER_M: [f64; 3] = [0.0, 0.0, 0.254];
/// Largest distance of a target from the shoulder point the tasks may use, m.
pub const MAX_REACH_M: f64 = 0.85;
/// Smallest distance of a target from the base (z) axis, m.
pub const MIN_RADIUS_M: f64 = 0.15;

/// Edge of a cube block, m.
pub const CUBE_M: f64 = 0.05;
/// Block-stacking: the three cubes' starting centres on the table (x, y), m.
pub const STACK_SOURCES_M: [[f64; 2]; 3] = [[0.40, 0.22], [0.52, 0.27], [0.60, 0.14]];
/// Block-stacking: where the column is built (x, y), m.
pub const STACK_BUILD_M: [f64; 2] = [0.50, -0.16];
/// Block-destacking: the existing 3-cube stack (x, y), m.
pub const DESTACK_FROM_M: [f64; 2] = [0.42, 0.18];
/// Block-destacking: the new column (x, y), m.
pub const DESTACK_TO_M: [f64; 2] = [0.53, -0.18];
/// Irregular blocks: starting positions (x, y), m.
pub const IRREGULAR_SOURCES_M: [[f64; 2]; 3] = [[0.40, 0.24], [0.52, 0.28], [0.60, 0.16]];
/// Irregular blocks: their heights, m (the grasp is 1.5 cm below each top).
pub const IRREGULAR_HEIGHTS_M: [f64; 3] = [0.045, 0.06, 0.035];
/// Irregular blocks: the column (x, y), m.
pub const IRREGULAR_BUILD_M: [f64; 2] = [0.48, -0.18];
/// Bandu: the four pieces (x, y), m.
pub const BANDU_SOURCES_M: [[f64; 2]; 4] = [[0.38, 0.26], [0.50, 0.30], [0.60, 0.22], [0.62, 0.10]];
/// Bandu: piece heights, m.
pub const BANDU_HEIGHTS_M: [f64; 4] = [0.06, 0.05, 0.07, 0.055];
/// Bandu: the two columns (x, y), m.
pub const BANDU_COLUMNS_M: [[f64; 2]; 2] = [[0.44, -0.14], [0.58, -0.20]];
/// Flipping: the bottle's centre (x, y), lying along x; radius and length, m.
pub const BOTTLE_M: [f64; 2] = [0.48, -0.02];
/// Flipping: bottle radius and length, m.
pub const BOTTLE_RADIUS_M: f64 = 0.035;
/// Flipping: bottle length, m.
pub const BOTTLE_LENGTH_M: f64 = 0.20;
/// Handover: the screwdriver slot (x, y) and the grasp height on its handle, m.
pub const SCREWDRIVER_M: [f64; 3] = [0.52, 0.22, 0.14];
/// Handover: where the co-located human takes the tool, m.
pub const HANDOVER_M: [f64; 3] = [0.28, -0.58, 0.36];
/// Peg holder (x, y) and the grasp height of a peg standing in it, m.
pub const PEG_HOLDER_M: [f64; 3] = [0.40, 0.24, 0.09];
/// Hole (x, y) and the grasp height with the peg fully inserted, m.
pub const HOLE_M: [f64; 3] = [0.55, -0.16, 0.08];
/// Insertion depth of the peg in the hole and in the holder, m.
pub const PEG_DEPTH_M: f64 = 0.04;

/// How far the operator presses a placed object onto what it lands on, m: the scripts' release
/// (and seating) heights are this far below where the object touches, so a placement ends in
/// contact, as a person presses a block onto a stack or a peg into the bottom of its hole.
pub const PRESS_M: f64 = 0.004;

/// How far above the touching point a placement's slow final descent starts, m: more than the
/// hand's sway and tremor move it (≈ 1.7 mm at most), so the touch always falls within it.
pub const GUARD_M: f64 = 0.0025;

/// The slow final descent's peak speed, m/s (an assumption: the careful last millimetres of a
/// teleoperated placement, not a measured human figure).
pub const TOUCH_SPEED_M_S: f64 = 0.006;
/// Half the opening of the hole and of the peg holder in their plates, m: the entry is chamfered
/// to 8 mm either side of the axis (the peg itself is not modelled, only the tool point).
pub const HOLE_OPENING_M: f64 = 0.008;
/// Half the side of a plate around a hole or holder, m.
pub const PLATE_HALF_M: f64 = 0.05;

/// A piece of the task's world the tool point can touch, in the base frame, and when it is
/// there (a stack grows as blocks land on it): an axis-aligned box in *tool-point space* — the
/// surfaces are where the tool point is when the held object (or the fingers) touches them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fixture {
    /// What it stands for (`column`, `hole_bottom`, `plate`, …).
    pub name: &'static str,
    /// Minimum corner, m.
    pub min_m: [f64; 3],
    /// Maximum corner, m.
    pub max_m: [f64; 3],
    /// Present from this task time, s.
    pub from_s: f64,
    /// Present until this task time, s.
    pub until_s: f64,
}

impl Fixture {
    /// Whether it is present at task time `t_s`.
    pub fn present_at(&self, t_s: f64) -> bool {
        t_s >= self.from_s && t_s < self.until_s
    }
}

/// The RV-5AS end-effector pose at home joints (0, 0, π/2, 0, π/2, 0) with TCP = flange:
/// (0.500, 0, 0.539) m, tool z pointing down (a half turn about base y).
pub fn nominal_home() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.5, 0.0, 0.254 + 0.410 - 0.125),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI),
    )
}

/// Whether a target position is inside the task workspace (with `margin_m` to spare on the
/// reach and radius limits): at most [`MAX_REACH_M`] from the shoulder, at least
/// [`MIN_RADIUS_M`] from the base axis, and not below the table.
pub fn in_workspace(p_m: &Vector3<f64>, margin_m: f64) -> bool {
    let shoulder = Vector3::from(SHOULDER_M);
    (p_m - shoulder).norm() <= MAX_REACH_M - margin_m
        && p_m.xy().norm() >= MIN_RADIUS_M + margin_m
        && p_m.z >= TABLE_Z_M
}
