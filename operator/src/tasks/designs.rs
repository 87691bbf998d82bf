//! The eight task scripts (the paper's §IV-A list) laid out in the cell of [`super::layout`].
//!
//! Every script starts with the clutch out (the operator reaching for the virtual copy), ends
//! back near the start pose with the clutch out, and contains at least two clutch re-grasps.
//! Object placements get a seeded jitter of ±1.5 cm and a random yaw, so seeds differ in their
//! waypoints as well as in their timing and noise. The target duration of each run is the
//! paper's mean completion time ±6 %, clamped to 41–89 s; [`Script::finish`] reaches it by
//! stretching the thinking pauses (or, rarely, speeding the motions up by at most 40 %).
//!
//! Fixtures ([`super::layout::Fixture`]): every placement lands on what is under it (the table or
//! the column built so far) [`PRESS_M`] above the script's release height, and every peg seat is
//! a hole (or holder) with a bottom [`PRESS_M`] above the seated height and a plate around an
//! opening of ±[`HOLE_OPENING_M`]. They are recorded from the same numbers the motion uses, for
//! the time from the reach towards them to the withdrawal, so pegs meet holes and blocks meet
//! blocks whatever the seed's jitter. A peg picked from a socket meets only its walls, from the
//! grasp on (the open fingers straddle the standing peg). The flipping bottle moves and the
//! handover's person takes the tool: a static world cannot push back there, so those two tasks
//! touch nothing.
//!
//! Near contact the operator aligns the object above its support (the corrections stay clear of
//! it), lowers it to [`GUARD_M`] above the touching point and then goes on down slowly (at most
//! [`TOUCH_SPEED_M_S`]) through the touch and the press of [`PRESS_M`]; a peg's insertion is
//! slow enough as it is (docs/CONTACT.md "The synthetic operator").

use std::f64::consts::PI;

use nalgebra::Vector3;
use rand::Rng;
use teleop_protocol::pose::{quat_to_rotvec, rotvec_to_quat};

use super::TaskName;
use super::layout::*;
use super::motion::Script;

/// The paper's mean completion time per task (Table I), s.
pub(crate) fn paper_time_s(name: TaskName) -> f64 {
    match name {
        TaskName::Bandu => 69.675,
        TaskName::BlockStacking => 71.92,
        TaskName::BlockDestacking => 83.07,
        TaskName::BlockStackingIrregular => 80.35,
        TaskName::Flipping => 61.02,
        TaskName::Handover => 41.27,
        TaskName::PegInHole => 49.67,
        TaskName::PegUnplugging => 85.62,
    }
}

/// Base-frame rotation (relative to the start orientation): first `tilt_rad` forward (the tool
/// axis swings from straight down towards +x), then `roll_rad` about base x, then `yaw_rad`
/// about the vertical.
fn rv(yaw_rad: f64, tilt_rad: f64, roll_rad: f64) -> Vector3<f64> {
    let q = rotvec_to_quat(&Vector3::new(0.0, 0.0, yaw_rad))
        * rotvec_to_quat(&Vector3::new(roll_rad, 0.0, 0.0))
        * rotvec_to_quat(&Vector3::new(0.0, -tilt_rad, 0.0));
    quat_to_rotvec(&q)
}

fn deg(d: f64) -> f64 {
    d * PI / 180.0
}

fn at(xy: [f64; 2], z: f64) -> Vector3<f64> {
    Vector3::new(xy[0], xy[1], z)
}

/// How carefully the operator works near contact.
#[derive(Clone, Copy)]
struct Care {
    /// Pace factor for the guarded approach (× the free-space reach time).
    slow: f64,
    /// Number of corrective motions (range).
    n: (usize, usize),
    /// Largest corrective translation, m.
    pos_m: f64,
    /// Largest corrective rotation, rad.
    rot_rad: f64,
}

impl Script {
    fn count(&mut self, n: (usize, usize)) -> usize {
        if n.1 > n.0 {
            self.rng.random_range(n.0..=n.1)
        } else {
            n.0
        }
    }

    fn jitter_xy(&mut self, xy: [f64; 2], a_m: f64) -> [f64; 2] {
        [xy[0] + self.uni(-a_m, a_m), xy[1] + self.uni(-a_m, a_m)]
    }

    fn maybe_regrasp(&mut self, p: f64) {
        if self.rng.random_bool(p) {
            self.regrasp();
        }
    }

    /// Reach above `grasp`, descend, adjust, close, lift.
    fn pick(&mut self, grasp: Vector3<f64>, r: Vector3<f64>, clear_m: f64, care: Care) {
        let above = grasp + Vector3::z() * clear_m;
        self.reach(above, r);
        self.pause(0.2, 0.8);
        self.approach(grasp + Vector3::z() * 0.004, r, care.slow);
        let n = self.count(care.n);
        self.fine(n, care.pos_m, care.rot_rad);
        let settle = self.uni(0.3, 0.6);
        self.nudge(grasp, r, settle);
        self.grip(1.0);
        let h = self.uni(0.15, 0.4);
        self.hold(h);
        self.approach(above, r, care.slow);
    }

    /// Reach above `release`, descend, adjust, open, withdraw; the object lands on a support
    /// [`PRESS_M`] above `release` (a block's footprint, [`CUBE_M`] wide).
    fn place(&mut self, release: Vector3<f64>, r: Vector3<f64>, clear_m: f64, care: Care) {
        let from = self.mark();
        let above = release + Vector3::z() * clear_m;
        self.reach(above, r);
        self.pause(0.2, 0.8);
        // The corrections align the object above its support (their vertical reach is
        // 0.6 × `pos_m`, so they start that far plus 2 mm above the touching point); the
        // object meets the support with the touch that follows, not with a correction.
        let align = PRESS_M + 0.002 + 0.6 * care.pos_m;
        self.approach(release + Vector3::z() * align, r, care.slow);
        let n = self.count(care.n);
        self.fine(n, care.pos_m, care.rot_rad);
        let settle = self.uni(0.3, 0.7);
        self.touch_and_press(release, r, settle);
        self.grip(0.0);
        let h = self.uni(0.2, 0.5);
        self.hold(h);
        self.approach(above, r, 1.2);
        let half = Vector3::new(CUBE_M / 2.0, CUBE_M / 2.0, 0.0);
        let top = Vector3::new(release.x, release.y, release.z + PRESS_M);
        let bottom = Vector3::new(release.x, release.y, TABLE_Z_M - 0.1);
        self.fixture("support", bottom - half, top + half, from);
    }

    /// A hole (or holder) seating a peg with the tool point at `seated`: its bottom
    /// [`PRESS_M`] above `seated`, and the plate around the ±[`HOLE_OPENING_M`] opening at the
    /// height the tool point has when the peg's tip reaches the plate.
    fn socket(&mut self, seated: Vector3<f64>, from: usize) {
        let (x, y, o) = (seated.x, seated.y, HOLE_OPENING_M);
        self.fixture(
            "hole_bottom",
            Vector3::new(x - o, y - o, TABLE_Z_M - 0.1),
            Vector3::new(x + o, y + o, seated.z + PRESS_M),
            from,
        );
        self.socket_walls(seated, from);
    }

    /// The plate of a socket alone: a peg drawn out of it meets its walls, never its bottom.
    fn socket_walls(&mut self, seated: Vector3<f64>, from: usize) {
        let (x, y) = (seated.x, seated.y);
        let (o, p) = (HOLE_OPENING_M, PLATE_HALF_M);
        let low = TABLE_Z_M - 0.1;
        let plate_z = seated.z + PEG_DEPTH_M;
        for (min, max) in [
            ([x - p, y - p], [x - o, y + p]),
            ([x + o, y - p], [x + p, y + p]),
            ([x - o, y - p], [x + o, y - o]),
            ([x - o, y + o], [x + o, y + p]),
        ] {
            self.fixture(
                "plate",
                Vector3::new(min[0], min[1], low),
                Vector3::new(max[0], max[1], plate_z),
                from,
            );
        }
    }

    /// Lowers the held object onto what is under it and presses it there: a move that ends
    /// [`GUARD_M`] above where the object touches ([`PRESS_M`] above `p`), then one slow descent
    /// through the touching point to `p`, never faster than [`TOUCH_SPEED_M_S`]. A person sets a
    /// block down and then pushes on it; where exactly it touches they cannot see to the
    /// millimetre (the hand's sway and tremor move it by up to ≈ 1.7 mm), so they go slowly over
    /// the last millimetres instead of ending a quicker stroke at the touching point they think
    /// it is (that met the support at 1–3 cm/s: docs/CONTACT.md "The synthetic operator").
    /// No draw of its own, so a seed's other draws stay what they were.
    fn touch_and_press(&mut self, p: Vector3<f64>, r: Vector3<f64>, touch_s: f64) {
        let d = PRESS_M + GUARD_M;
        self.nudge(p + Vector3::z() * d, r, touch_s);
        // A minimum-jerk move's peak speed is 1.875 × its mean.
        let slow_s = touch_s.max(1.875 * d / TOUCH_SPEED_M_S);
        self.descend(p, r, slow_s);
    }

    fn begin(&mut self) {
        self.clutch(0.6, 1.2);
        self.pause(0.5, 1.5);
    }

    fn end(&mut self, home: Vector3<f64>) {
        let back = home + self.jitter([0.01, 0.01, 0.01]);
        self.reach(back, Vector3::zeros());
        self.pause(0.3, 0.8);
        self.clutch(0.5, 0.8);
    }
}

/// Appends the nominal motion of `name` to `s` (which starts at `home`).
pub(crate) fn build(name: TaskName, s: &mut Script, home: Vector3<f64>) {
    s.begin();
    match name {
        TaskName::BlockStacking => block_stacking(s),
        TaskName::BlockDestacking => block_destacking(s),
        TaskName::BlockStackingIrregular => irregular(s),
        TaskName::Bandu => bandu(s),
        TaskName::Flipping => flipping(s),
        TaskName::Handover => handover(s),
        TaskName::PegInHole => peg_in_hole(s),
        TaskName::PegUnplugging => peg_unplugging(s),
    }
    s.end(home);
}

/// Three cubes from the source side into one column: mostly linear free-space moves.
fn block_stacking(s: &mut Script) {
    let care = Care {
        slow: 1.6,
        n: (1, 2),
        pos_m: 0.003,
        rot_rad: deg(2.0),
    };
    let build = s.jitter_xy(STACK_BUILD_M, 0.01);
    let build_yaw = s.uni(-deg(10.0), deg(10.0));
    for (i, src) in STACK_SOURCES_M.iter().enumerate() {
        let xy = s.jitter_xy(*src, 0.015);
        let yaw = s.uni(-deg(25.0), deg(25.0));
        s.pick(at(xy, 0.03), rv(yaw, 0.0, 0.0), 0.09, care);
        if i == 0 {
            s.regrasp();
        } else {
            s.maybe_regrasp(0.4);
        }
        let z = CUBE_M * i as f64 + 0.032;
        s.place(at(build, z), rv(build_yaw, 0.0, 0.0), 0.10, care);
        if i == 1 {
            s.regrasp();
        }
        s.pause(0.5, 2.0);
    }
}

/// Take a 3-cube stack apart from the top and rebuild it elsewhere (top cube becomes the base).
fn block_destacking(s: &mut Script) {
    let care = Care {
        slow: 1.9,
        n: (2, 3),
        pos_m: 0.003,
        rot_rad: deg(2.5),
    };
    let from = s.jitter_xy(DESTACK_FROM_M, 0.01);
    let to = s.jitter_xy(DESTACK_TO_M, 0.01);
    let to_yaw = s.uni(-deg(15.0), deg(15.0));
    for i in 0..3 {
        let level = (2 - i) as f64;
        let yaw = s.uni(-deg(12.0), deg(12.0));
        s.pick(
            at(from, CUBE_M * level + 0.03),
            rv(yaw, 0.0, 0.0),
            0.08,
            care,
        );
        if i == 0 {
            s.regrasp();
        }
        s.place(
            at(to, CUBE_M * i as f64 + 0.032),
            rv(to_yaw, 0.0, 0.0),
            0.09,
            care,
        );
        if i == 1 {
            s.regrasp();
        } else {
            s.maybe_regrasp(0.3);
        }
        s.pause(0.8, 2.5);
    }
}

/// Three irregular blocks into a column: tilted placements and many small corrections.
fn irregular(s: &mut Script) {
    let pick_care = Care {
        slow: 1.9,
        n: (2, 3),
        pos_m: 0.004,
        rot_rad: deg(3.0),
    };
    let place_care = Care {
        slow: 2.2,
        n: (4, 6),
        pos_m: 0.005,
        rot_rad: deg(4.0),
    };
    let build = s.jitter_xy(IRREGULAR_BUILD_M, 0.01);
    let mut top_z = TABLE_Z_M;
    for (i, (src, h)) in IRREGULAR_SOURCES_M
        .iter()
        .zip(IRREGULAR_HEIGHTS_M)
        .enumerate()
    {
        let xy = s.jitter_xy(*src, 0.015);
        let yaw = s.uni(-deg(35.0), deg(35.0));
        let tilt = s.uni(-deg(6.0), deg(6.0));
        let roll = s.uni(-deg(6.0), deg(6.0));
        s.pick(at(xy, h - 0.015), rv(yaw, tilt, roll), 0.09, pick_care);
        if i == 0 {
            s.regrasp();
        }
        let yaw = s.uni(-deg(20.0), deg(20.0));
        let tilt = s.uni(-deg(8.0), deg(8.0));
        let roll = s.uni(-deg(8.0), deg(8.0));
        s.place(
            at(build, top_z + h - 0.013),
            rv(yaw, tilt, roll),
            0.10,
            place_care,
        );
        top_z += h;
        if i == 1 {
            s.regrasp();
        } else {
            s.maybe_regrasp(0.3);
        }
        s.pause(0.6, 2.0);
    }
}

/// Four Bandu pieces into two columns of two: balancing needs small rotations and dwells.
fn bandu(s: &mut Script) {
    let pick_care = Care {
        slow: 1.5,
        n: (1, 1),
        pos_m: 0.004,
        rot_rad: deg(3.0),
    };
    let place_care = Care {
        slow: 1.7,
        n: (2, 4),
        pos_m: 0.005,
        rot_rad: deg(5.0),
    };
    let cols = [
        s.jitter_xy(BANDU_COLUMNS_M[0], 0.01),
        s.jitter_xy(BANDU_COLUMNS_M[1], 0.01),
    ];
    let mut col_top = [TABLE_Z_M; 2];
    for (i, (src, h)) in BANDU_SOURCES_M.iter().zip(BANDU_HEIGHTS_M).enumerate() {
        let c = i % 2;
        let xy = s.jitter_xy(*src, 0.015);
        let yaw = s.uni(-deg(40.0), deg(40.0));
        let tilt = s.uni(-deg(5.0), deg(5.0));
        s.pick(at(xy, h - 0.015), rv(yaw, tilt, 0.0), 0.08, pick_care);
        if i == 1 {
            s.regrasp();
        }
        let yaw = s.uni(-deg(30.0), deg(30.0));
        let tilt = s.uni(-deg(7.0), deg(7.0));
        let roll = s.uni(-deg(7.0), deg(7.0));
        s.place(
            at(cols[c], col_top[c] + h - 0.013),
            rv(yaw, tilt, roll),
            0.09,
            place_care,
        );
        col_top[c] += h;
        if i == 2 {
            s.regrasp();
        } else {
            s.maybe_regrasp(0.25);
        }
        s.pause(0.3, 1.0);
    }
}

/// Flip a lying bottle upright by pushing its top end round its base, which rests against a
/// stop: large tool rotations (yaw to lay the closed fingers across the bottle, then a forward
/// tilt growing to ~60°), slow arcs, one failed first attempt, then steadying from above.
fn flipping(s: &mut Script) {
    let y = BOTTLE_M[1] + s.uni(-0.01, 0.01);
    let pivot_x = BOTTLE_M[0] + BOTTLE_LENGTH_M / 2.0;
    let yaw = s.uni(deg(55.0), deg(80.0)) * if s.rng.random_bool(0.5) { 1.0 } else { -1.0 };
    // EE on the arc of the bottle's top end for a bottle angle φ (0 lying, π/2 upright).
    let arc = |phi: f64| {
        Vector3::new(
            pivot_x - BOTTLE_LENGTH_M * phi.cos() - 0.015,
            y,
            BOTTLE_LENGTH_M * phi.sin() + BOTTLE_RADIUS_M * phi.cos() + 0.008,
        )
    };
    let tilt_at = |phi: f64| deg(25.0) + 0.45 * phi;
    // Close the fingers into a paddle on the way over; non-prehensile from here on.
    s.grip(1.0);
    for attempt in 0..2 {
        let start = arc(0.0);
        s.reach(
            start + Vector3::new(-0.03, 0.0, 0.10),
            rv(yaw, tilt_at(0.0), 0.0),
        );
        s.pause(0.3, 1.0);
        s.approach(start, rv(yaw, tilt_at(0.0), 0.0), 2.2);
        s.fine(2, 0.003, deg(3.0));
        let phi_end = if attempt == 0 {
            deg(s.uni(25.0, 40.0))
        } else {
            deg(80.0)
        };
        let steps = if attempt == 0 { 3 } else { 6 };
        for k in 1..=steps {
            let phi = phi_end * k as f64 / steps as f64;
            let wob = s.uni(-deg(3.0), deg(3.0));
            s.approach(arc(phi), rv(yaw + wob, tilt_at(phi), 0.0), 3.0);
            let h = s.uni(0.1, 0.4);
            s.hold(h);
        }
        if attempt == 0 {
            // The bottle slips back; back off and think.
            let here = s.pos();
            s.approach(here + Vector3::new(-0.04, 0.0, 0.05), s.rot(), 1.3);
            s.regrasp();
            s.pause(1.0, 2.5);
        }
    }
    // Let it settle upright, withdraw and turn the tool back to vertical (a large rotation).
    let top = Vector3::new(pivot_x, y, BOTTLE_LENGTH_M);
    let here = s.pos();
    s.approach(here + Vector3::new(-0.05, 0.0, 0.04), s.rot(), 1.5);
    s.regrasp();
    s.reach(top + Vector3::new(0.0, 0.0, 0.10), rv(0.0, 0.0, 0.0));
    s.grip(0.0);
    s.approach(top + Vector3::new(0.0, 0.0, 0.03), rv(0.0, 0.0, 0.0), 2.0);
    s.fine(3, 0.004, deg(4.0));
    let h = s.uni(0.5, 1.2);
    s.hold(h);
    s.approach(top + Vector3::new(0.0, 0.0, 0.12), rv(0.0, 0.0, 0.0), 1.2);
}

/// Pull a screwdriver out of its slot and hand it to a person at the robot's right: one large
/// transfer with the tool turned to present the handle, a wait while the person takes it.
fn handover(s: &mut Script) {
    let care = Care {
        slow: 1.8,
        n: (1, 2),
        pos_m: 0.003,
        rot_rad: deg(2.0),
    };
    let xy = s.jitter_xy([SCREWDRIVER_M[0], SCREWDRIVER_M[1]], 0.01);
    let yaw = s.uni(-deg(20.0), deg(20.0));
    let r0 = rv(yaw, 0.0, 0.0);
    let grasp = at(xy, SCREWDRIVER_M[2]);
    s.reach(grasp + Vector3::z() * 0.08, r0);
    s.approach(grasp + Vector3::z() * 0.004, r0, care.slow);
    s.fine(2, care.pos_m, care.rot_rad);
    s.nudge(grasp, r0, 0.4);
    s.grip(1.0);
    // Out of the slot: the first few centimetres slow, against friction.
    s.approach(grasp + Vector3::z() * 0.03, r0, 3.0);
    s.approach(grasp + Vector3::z() * 0.14, r0, 1.2);
    s.regrasp();
    // The big transfer, with a clutch re-grasp half-way (the arm runs out of comfortable reach).
    let hand = Vector3::from(HANDOVER_M) + s.jitter([0.02, 0.02, 0.02]);
    let present = rv(-deg(s.uni(50.0, 75.0)), 0.0, -deg(s.uni(20.0, 35.0)));
    let mid = (grasp + Vector3::z() * 0.14 + hand) * 0.5 + Vector3::z() * 0.05;
    let half = (r0 + present) * 0.5;
    s.reach(mid, half);
    s.regrasp();
    s.reach(hand, present);
    // The person takes it: holding still, small corrections towards their hand, then open.
    s.pause(0.8, 2.0);
    s.fine(3, 0.006, deg(3.0));
    s.grip(0.0);
    let h = s.uni(0.4, 0.9);
    s.hold(h);
    s.approach(hand + Vector3::new(0.06, 0.08, 0.05), present, 1.2);
    s.maybe_regrasp(0.5);
}

/// Lift a peg from its holder and insert it into a fitted hole: spiral search at the entry,
/// stick-slip insertion in steps with small wiggles.
fn peg_in_hole(s: &mut Script) {
    let holder = s.jitter_xy([PEG_HOLDER_M[0], PEG_HOLDER_M[1]], 0.01);
    let hole = s.jitter_xy([HOLE_M[0], HOLE_M[1]], 0.01);
    let yaw = s.uni(-deg(20.0), deg(20.0));
    let r0 = rv(yaw, 0.0, 0.0);
    let grasp = at(holder, PEG_HOLDER_M[2]);
    s.reach(grasp + Vector3::z() * 0.08, r0);
    s.pause(0.2, 0.6);
    s.approach(grasp + Vector3::z() * 0.004, r0, 1.8);
    s.fine(2, 0.003, deg(2.0));
    s.nudge(grasp, r0, 0.4);
    // The open fingers straddle the standing peg, so the empty hand touches nothing; once the
    // peg is in it, the holder's walls guide it out (its bottom is behind it).
    let from = s.mark();
    s.grip(1.0);
    s.approach(grasp + Vector3::z() * PEG_DEPTH_M, r0, 3.0);
    s.approach(grasp + Vector3::z() * 0.12, r0, 1.2);
    s.socket_walls(grasp, from);
    s.regrasp();
    let yaw_h = s.uni(-deg(15.0), deg(15.0));
    let rh = rv(yaw_h, 0.0, 0.0);
    let seated = at(hole, HOLE_M[2]);
    let entry = seated + Vector3::z() * (PEG_DEPTH_M + 0.004);
    let from = s.mark();
    s.reach(entry + Vector3::z() * 0.07, rh);
    s.pause(0.3, 1.0);
    s.approach(entry, rh, 2.2);
    // Search: small circle round the hole axis, slightly tilted.
    let r_m = s.uni(0.0015, 0.003);
    let turns = s.count((5, 7));
    let phase = s.uni(0.0, 2.0 * PI);
    for k in 0..turns {
        let a = phase + k as f64 * 2.0 * PI / 5.0;
        let d = Vector3::new(r_m * a.cos(), r_m * a.sin(), s.uni(-0.001, 0.0));
        let tilt = s.uni(-deg(2.0), deg(2.0));
        let dur = s.uni(0.5, 0.9);
        s.nudge(entry + d, rv(yaw_h, tilt, 0.0), dur);
    }
    s.nudge(entry, rh, 0.6);
    s.regrasp();
    // Insertion in stick-slip steps.
    let steps = 3;
    for k in 1..=steps {
        let z = PEG_DEPTH_M * (1.0 - k as f64 / steps as f64);
        s.approach(seated + Vector3::z() * z, rh, 4.0);
        if k < steps {
            s.fine(2, 0.0012, deg(1.5));
        }
    }
    let h = s.uni(0.3, 0.8);
    s.hold(h);
    s.grip(0.0);
    s.approach(seated + Vector3::z() * 0.12, rh, 1.3);
    s.socket(seated, from);
}

/// Unplug a tightly fitted peg by wiggling it out, then put it back in its holder.
fn peg_unplugging(s: &mut Script) {
    let hole = s.jitter_xy([HOLE_M[0], HOLE_M[1]], 0.01);
    let holder = s.jitter_xy([PEG_HOLDER_M[0], PEG_HOLDER_M[1]], 0.01);
    let yaw = s.uni(-deg(20.0), deg(20.0));
    let r0 = rv(yaw, 0.0, 0.0);
    let grasp = at(hole, HOLE_M[2]);
    s.reach(grasp + Vector3::z() * 0.08, r0);
    s.pause(0.3, 0.8);
    s.approach(grasp + Vector3::z() * 0.004, r0, 1.9);
    s.fine(2, 0.003, deg(2.0));
    s.nudge(grasp, r0, 0.4);
    // As at the holder: the empty hand touches nothing, the drawn peg the hole's walls.
    let from = s.mark();
    s.grip(1.0);
    s.hold(0.4);
    // Wiggle out: alternating tilts about x and y with a little upward progress each time.
    let wiggles = s.count((16, 22));
    let mut lift_m = 0.0;
    for k in 0..wiggles {
        let amp = deg(s.uni(3.0, 5.5));
        let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
        let (tilt, roll) = if (k / 2) % 2 == 0 {
            (sign * amp, 0.0)
        } else {
            (0.0, sign * amp)
        };
        lift_m += PEG_DEPTH_M / wiggles as f64 * s.uni(0.6, 1.4);
        let z = lift_m.min(PEG_DEPTH_M);
        let dur = s.uni(0.8, 1.6);
        s.nudge(grasp + Vector3::z() * z, rv(yaw, tilt, roll), dur);
        let h = s.uni(0.15, 0.6);
        s.hold(h);
        if k % 6 == 5 {
            // Stuck: stop and look before trying again.
            s.pause(0.5, 1.5);
        }
        if k == wiggles / 2 {
            s.regrasp();
        }
    }
    s.nudge(grasp + Vector3::z() * PEG_DEPTH_M, r0, 0.6);
    s.approach(grasp + Vector3::z() * 0.13, r0, 1.3);
    s.socket_walls(grasp, from);
    s.regrasp();
    // Back into the holder (looser fit).
    let yaw_h = s.uni(-deg(15.0), deg(15.0));
    let rh = rv(yaw_h, 0.0, 0.0);
    let seated = at(holder, PEG_HOLDER_M[2]);
    let entry = seated + Vector3::z() * (PEG_DEPTH_M + 0.004);
    let from = s.mark();
    s.reach(entry + Vector3::z() * 0.07, rh);
    s.pause(0.3, 1.0);
    s.approach(entry, rh, 2.0);
    s.fine(4, 0.002, deg(2.0));
    s.approach(seated + Vector3::z() * (PEG_DEPTH_M / 2.0), rh, 3.5);
    s.fine(1, 0.001, deg(1.0));
    s.approach(seated, rh, 3.5);
    s.grip(0.0);
    let h = s.uni(0.3, 0.7);
    s.hold(h);
    s.approach(seated + Vector3::z() * 0.12, rh, 1.3);
    s.socket(seated, from);
}
