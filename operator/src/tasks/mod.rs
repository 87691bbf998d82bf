//! Synthetic operator for the paper's eight tasks: a seeded, deterministic, human-like VR
//! trajectory of the virtual end-effector copy (the paper's target-pose mode) in the robot base
//! frame.
//!
//! A [`Task`] is built once (all randomness is drawn at construction from a portable ChaCha8
//! stream seeded by `(task, seed)`) and then sampled at any time with [`Task::sample`], which is a
//! pure function of `t_s`: a binary search over the precomputed segments, a few sines and a hash
//! for the tracker noise, no allocation. The pose is
//!
//! ```text
//! pose(t) = nominal(t) ⊕ tremor(t) ⊕ sway(t) ⊕ noise(t) ⊕ glitch(t)      while engaged
//! pose(t) = pose(t_release)                                             while the clutch is out
//! ```
//!
//! - **Nominal**: minimum-jerk reaches between task waypoints, guarded approaches, contact-rich
//!   fine adjustments, dwells, gripper ramps and thinking pauses ([`motion`], [`designs`]); the
//!   cell is described in [`layout`].
//! - **Clutch re-grasps** (0.3–1 s): target-pose semantics — the operator lets go of the virtual
//!   copy, which *stays where it was let go* (the full noisy pose at that instant) while the hand
//!   moves back; the nominal motion pauses meanwhile and resumes from there after clutch-in.
//!   Because the site restarts the delta at every clutch-in (new epoch, new anchor), the ≈1 mm
//!   step between the frozen pose and the first re-engaged sample never reaches the arm.
//!   Before the first clutch-in the copy sits exactly at `start`.
//! - **Human/tracker imperfections**: see [`human`].
//! - **Re-clutch** ([`Reclutch`]): when the site ends an epoch the hand did not end (the agent
//!   is told by an `epoch_not_at_origin` event), the synthetic hand lets go and grabs again, as
//!   a person would, so the task goes on in a new epoch.
//!
//! ```
//! use teleop_operator::tasks::{Task, TaskName, VrSource, layout};
//! let task = Task::new("peg-in-hole".parse().unwrap(), 3, layout::nominal_home());
//! let s = task.sample(10.0);
//! assert!(task.duration_s() > 40.0 && (0.0..=1.0).contains(&s.gripper));
//! ```

pub mod designs;
pub mod human;
pub mod layout;
pub mod motion;

use std::fmt;
use std::str::FromStr;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use teleop_protocol::pose::rotvec_to_quat;

pub use human::{GLITCH_RATE_HZ, Glitch, TrackerNoise, Tremor};
pub use motion::{Segment, SegmentKind, min_jerk};

use human::Sway;
use motion::{Freeze, Script};

/// One VR input sample: the virtual end-effector copy in the base frame, the clutch and the
/// gripper trigger.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VrSample {
    /// Pose of the virtual end-effector copy in the robot base frame (m, unit quaternion).
    pub pose: Isometry3<f64>,
    /// Clutch (grip button) held.
    pub engaged: bool,
    /// Gripper trigger, 0 open … 1 closed.
    pub gripper: f64,
}

/// A [`VrSample`] with its time stamp (s since the start of the task or recording).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedVrSample {
    /// Time, s.
    pub t_s: f64,
    /// The sample.
    pub sample: VrSample,
}

/// Anything that yields VR input as a function of time: a synthetic [`Task`] or a
/// [`crate::replay::Replay`].
pub trait VrSource {
    /// Length of the input, s; after it, `sample` keeps returning the last state.
    fn duration_s(&self) -> f64;
    /// The input at `t_s` seconds since its start (clamped to `[0, duration_s]`).
    fn sample(&self, t_s: f64) -> VrSample;

    /// All samples at `rate_hz` from 0 to `duration_s` inclusive (`t_k = k / rate_hz`).
    fn generate(&self, rate_hz: f64) -> Vec<TimedVrSample> {
        if !(rate_hz.is_finite() && rate_hz > 0.0) {
            return Vec::new();
        }
        let n = (self.duration_s() * rate_hz).floor() as usize;
        (0..=n)
            .map(|k| {
                let t_s = k as f64 / rate_hz;
                TimedVrSample {
                    t_s,
                    sample: self.sample(t_s),
                }
            })
            .collect()
    }
}

/// The paper's eight tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum TaskName {
    /// Stack four Bandu pieces into two columns.
    Bandu,
    /// Stack three cubes into a column.
    BlockStacking,
    /// Destack three cubes and rebuild the column elsewhere.
    BlockDestacking,
    /// Stack three irregular blocks into a column.
    BlockStackingIrregular,
    /// Flip a lying bottle upright, non-prehensile.
    Flipping,
    /// Take a screwdriver from a slot and hand it to a person.
    Handover,
    /// Lift a peg from a holder and insert it into a fitted hole.
    PegInHole,
    /// Unplug a peg from a tight hole and put it back in its holder.
    PegUnplugging,
}

impl TaskName {
    /// All tasks, in the paper's order of §IV-A.
    pub const ALL: [TaskName; 8] = [
        TaskName::Bandu,
        TaskName::BlockStacking,
        TaskName::BlockDestacking,
        TaskName::BlockStackingIrregular,
        TaskName::Flipping,
        TaskName::Handover,
        TaskName::PegInHole,
        TaskName::PegUnplugging,
    ];

    /// The CLI / recording name (docs/CONTRACT.md §8).
    pub fn as_str(self) -> &'static str {
        match self {
            TaskName::Bandu => "bandu",
            TaskName::BlockStacking => "block-stacking",
            TaskName::BlockDestacking => "block-destacking",
            TaskName::BlockStackingIrregular => "block-stacking-irregular",
            TaskName::Flipping => "flipping",
            TaskName::Handover => "handover",
            TaskName::PegInHole => "peg-in-hole",
            TaskName::PegUnplugging => "peg-unplugging",
        }
    }

    /// The paper's mean completion time for this task (Table I), s.
    pub fn paper_time_s(self) -> f64 {
        designs::paper_time_s(self)
    }

    fn salt(self) -> u64 {
        self as u64 + 1
    }
}

impl fmt::Display for TaskName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A task name that is not one of [`TaskName::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown task {0:?}; expected one of: bandu, block-stacking, block-destacking, block-stacking-irregular, flipping, handover, peg-in-hole, peg-unplugging"
)]
pub struct UnknownTask(pub String);

impl FromStr for TaskName {
    type Err = UnknownTask;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        TaskName::ALL
            .into_iter()
            .find(|t| t.as_str() == s)
            .ok_or_else(|| UnknownTask(s.to_owned()))
    }
}

/// The additive parts of a sample, for tests and plots (all in the base frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleParts {
    /// Noise-free pose.
    pub nominal: Isometry3<f64>,
    /// Physiological tremor, m.
    pub tremor_m: Vector3<f64>,
    /// Slow postural sway, m.
    pub sway_m: Vector3<f64>,
    /// Tracker noise, m.
    pub noise_m: Vector3<f64>,
    /// Active glitch jump (zero when none), m.
    pub glitch_m: Vector3<f64>,
    /// Clutch state.
    pub engaged: bool,
    /// Gripper trigger.
    pub gripper: f64,
}

/// One synthetic operator run: `(name, seed, start)` → a deterministic VR input stream.
#[derive(Debug, Clone)]
pub struct Task {
    name: TaskName,
    seed: u64,
    segs: Vec<Segment>,
    glitches: Vec<Glitch>,
    tremor: Tremor,
    sway: Sway,
    noise: TrackerNoise,
    duration_s: f64,
    fixtures: Vec<layout::Fixture>,
}

/// Domain-separated seed for one purpose of one task run.
fn sub_seed(name: TaskName, seed: u64, purpose: u64) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ name.salt().wrapping_mul(0xD1B5_4A32_D192_ED03)
        ^ purpose.wrapping_mul(0xA24B_AED4_963E_E407)
}

impl Task {
    /// Builds the run. `start` is the robot's end-effector pose at home (the virtual copy spawns
    /// there); the task's objects are at fixed places in the cell ([`layout`]) and orientations
    /// are relative to `start`'s, so the trajectory begins and ends at `start`.
    pub fn new(name: TaskName, seed: u64, start: Isometry3<f64>) -> Task {
        let mut script = Script::new(ChaCha8Rng::seed_from_u64(sub_seed(name, seed, 1)), &start);
        designs::build(name, &mut script, start.translation.vector);
        let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(name, seed, 2));
        let target_s = (name.paper_time_s() * rng.random_range(0.94..1.06)).clamp(41.0, 89.0);
        let (segs, fixtures) = script.finish(target_s);
        let duration_s = segs.last().map_or(0.0, Segment::t1_s);
        let tremor = Tremor::draw(&mut rng);
        let sway = Sway::draw(&mut rng);
        let noise = TrackerNoise::draw(&mut rng);
        let glitches = place_glitches(&segs, duration_s, &mut rng);
        Task {
            name,
            seed,
            segs,
            glitches,
            tremor,
            sway,
            noise,
            duration_s,
            fixtures,
        }
    }

    /// The objects the task's contacts meet (stacks, hole bottoms, plates), placed from its
    /// layout and timed with its script; the table plane is [`layout::TABLE_Z_M`] throughout.
    pub fn fixtures(&self) -> &[layout::Fixture] {
        &self.fixtures
    }

    /// The fixtures present at task time `t_s`.
    pub fn fixtures_at(&self, t_s: f64) -> impl Iterator<Item = &layout::Fixture> + '_ {
        self.fixtures.iter().filter(move |f| f.present_at(t_s))
    }

    /// The task.
    pub fn name(&self) -> TaskName {
        self.name
    }

    /// The seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The nominal segments, in time order (contiguous from 0 to [`Task::duration_s`]).
    pub fn segments(&self) -> &[Segment] {
        &self.segs
    }

    /// The tracking glitches, in time order.
    pub fn glitches(&self) -> &[Glitch] {
        &self.glitches
    }

    /// The tremor parameters of this run.
    pub fn tremor(&self) -> &Tremor {
        &self.tremor
    }

    /// The tracker-noise parameters of this run.
    pub fn noise(&self) -> &TrackerNoise {
        &self.noise
    }

    /// Clutch re-grasps: `(release_s, re-engage_s)` for every clutch-out followed by a clutch-in
    /// (the initial reach for the copy and the final release are not re-grasps).
    pub fn regrasps(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.segs.windows(2).filter_map(|w| {
            let (a, b) = (&w[0], &w[1]);
            (a.kind == SegmentKind::ClutchOut && a.freeze != Freeze::Nominal && b.engaged)
                .then(|| (a.t0_s, a.t1_s()))
        })
    }

    fn segment_at(&self, t_s: f64) -> Option<&Segment> {
        let i = self.segs.partition_point(|s| s.t0_s <= t_s);
        self.segs.get(i.saturating_sub(1))
    }

    /// The additive parts of the live (engaged) pose at `t_s`.
    pub fn components(&self, t_s: f64) -> SampleParts {
        let t = t_s.clamp(0.0, self.duration_s);
        let (nominal, gripper, engaged) = match self.segment_at(t) {
            Some(seg) => {
                let (pose, g) = seg.eval(t);
                (pose, g, seg.engaged)
            }
            None => (Isometry3::identity(), 0.0, false),
        };
        let glitch_m = self
            .glitch_at(t)
            .map_or_else(Vector3::zeros, |g| g.offset_m);
        SampleParts {
            nominal,
            tremor_m: self.tremor.position_m(t),
            sway_m: self.sway.position_m(t),
            noise_m: self.noise.at(t).0,
            glitch_m,
            engaged,
            gripper,
        }
    }

    fn glitch_at(&self, t_s: f64) -> Option<&Glitch> {
        let i = self.glitches.partition_point(|g| g.t0_s <= t_s);
        self.glitches
            .get(i.saturating_sub(1))
            .filter(|g| g.active(t_s))
    }

    /// The full (engaged) pose at `t_s`: nominal plus tremor, sway, noise and glitch.
    fn live_pose(&self, seg: &Segment, t_s: f64) -> (Isometry3<f64>, f64) {
        let (nominal, g) = seg.eval(t_s);
        let (noise_p, noise_r) = self.noise.at(t_s);
        let mut p = nominal.translation.vector
            + self.tremor.position_m(t_s)
            + self.sway.position_m(t_s)
            + noise_p;
        if let Some(gl) = self.glitch_at(t_s) {
            p += gl.offset_m;
        }
        let dq: UnitQuaternion<f64> = rotvec_to_quat(&(self.tremor.rotation_rad(t_s) + noise_r));
        (
            Isometry3::from_parts(Translation3::from(p), dq * nominal.rotation),
            g,
        )
    }
}

impl VrSource for Task {
    fn duration_s(&self) -> f64 {
        self.duration_s
    }

    fn sample(&self, t_s: f64) -> VrSample {
        // NaN maps to the start.
        let t = if t_s.is_nan() {
            0.0
        } else {
            t_s.clamp(0.0, self.duration_s)
        };
        let Some(seg) = self.segment_at(t) else {
            return VrSample {
                pose: Isometry3::identity(),
                engaged: false,
                gripper: 0.0,
            };
        };
        let (pose, gripper) = match seg.freeze {
            Freeze::Live => self.live_pose(seg, t),
            Freeze::Nominal => seg.eval(t),
            Freeze::At(t_release) => {
                // The copy stays at the full pose it had when let go; the trigger is still live.
                let (pose, _) = self.live_pose(seg, t_release);
                (pose, seg.eval(t).1)
            }
        };
        VrSample {
            pose,
            engaged: seg.engaged,
            gripper: gripper.clamp(0.0, 1.0),
        }
    }
}

/// The synthetic hand's answer to an epoch the site ended (docs/CONTRACT.md §6.1, e.g.
/// `epoch_not_at_origin`): a human would let go of the clutch and grab it again, so the source's
/// clutch is overridden to released for a few ticks after [`Reclutch::start`], then follows the
/// source again. The next clutch-in is a new epoch from the pose of that moment (its first
/// delta is zero), so a demo continues. Pure: counts ticks, no clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reclutch {
    release_ticks: u32,
    left: u32,
}

impl Reclutch {
    /// Lets go for `release_ticks` ticks (at least 1) after each [`Reclutch::start`].
    pub fn new(release_ticks: u32) -> Self {
        Self {
            release_ticks: release_ticks.max(1),
            left: 0,
        }
    }

    /// The epoch was ended from outside: let go now.
    pub fn start(&mut self) {
        self.left = self.release_ticks;
    }

    /// Whether a re-clutch is under way (the clutch is being held released).
    pub fn releasing(&self) -> bool {
        self.left > 0
    }

    /// One tick: the clutch to apply, given the one the source wants.
    pub fn clutch(&mut self, wanted: bool) -> bool {
        if self.left > 0 {
            self.left -= 1;
            false
        } else {
            wanted
        }
    }
}

/// Places 1 glitch per ~18 s (at least 2) inside engaged stretches, ≥ 0.3 s away from clutch
/// changes and from each other, each 1–3 frames at [`GLITCH_RATE_HZ`].
fn place_glitches(segs: &[Segment], duration_s: f64, rng: &mut ChaCha8Rng) -> Vec<Glitch> {
    const GUARD_S: f64 = 0.3;
    let count = ((duration_s / 18.0).round() as usize).max(2) + rng.random_range(0..=1);
    let ok = |t0: f64, t1: f64, placed: &[Glitch]| {
        let engaged_throughout = segs
            .iter()
            .filter(|s| s.t1_s() > t0 - GUARD_S && s.t0_s < t1 + GUARD_S)
            .all(|s| s.engaged);
        let apart = placed
            .iter()
            .all(|g| t1 + GUARD_S < g.t0_s || g.t1_s + GUARD_S < t0);
        engaged_throughout && apart && t0 > 1.0 && t1 < duration_s - 1.0
    };
    let mut out: Vec<Glitch> = Vec::with_capacity(count);
    let last_frame = (duration_s * GLITCH_RATE_HZ) as u64;
    let mut tries = 0;
    while out.len() < count && tries < 10_000 && last_frame > 1 {
        tries += 1;
        let frame = rng.random_range(0..last_frame);
        let frames = rng.random_range(1..=3);
        let g = Glitch::draw(rng, frame, frames);
        if ok(g.t0_s, g.t1_s, &out) {
            out.push(g);
        }
    }
    out.sort_by(|a, b| a.t0_s.total_cmp(&b.t0_s));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Depth of `p` inside the box of `f` (negative outside), m.
    fn depth_in(f: &layout::Fixture, p: &Vector3<f64>) -> f64 {
        (0..3)
            .map(|i| (p[i] - f.min_m[i]).min(f.max_m[i] - p[i]))
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn placements_meet_their_supports_and_pegs_their_hole_bottoms() {
        let home = layout::nominal_home();
        for name in TaskName::ALL {
            for seed in 0..4 {
                let task = Task::new(name, seed, home);
                let f = task.fixtures();
                let contact = !matches!(name, TaskName::Flipping | TaskName::Handover);
                assert_eq!(!f.is_empty(), contact, "{name} seed {seed}: {f:?}");
                // Sample the nominal path at 100 Hz: deepest reach into each fixture.
                let mut deepest = vec![f64::NEG_INFINITY; f.len()];
                let n = (task.duration_s() * 100.0) as usize;
                for k in 0..=n {
                    let t = k as f64 / 100.0;
                    let p = task.components(t).nominal.translation.vector;
                    for (i, fx) in f.iter().enumerate() {
                        if fx.present_at(t) {
                            deepest[i] = deepest[i].max(depth_in(fx, &p));
                        }
                    }
                }
                for (fx, d) in f.iter().zip(&deepest) {
                    match fx.name {
                        // Every landing presses: the release/seat point is PRESS_M inside.
                        "support" | "hole_bottom" => assert!(
                            (*d - layout::PRESS_M).abs() < 0.0035,
                            "{name} seed {seed}: {} reached {d} m deep, want ≈ {}",
                            fx.name,
                            layout::PRESS_M
                        ),
                        // The nominal path stays in the opening: it never meets the plate.
                        "plate" => assert!(*d < 0.0, "{name} seed {seed}: plate hit by {d} m"),
                        other => panic!("unknown fixture {other}"),
                    }
                    assert!(fx.from_s < fx.until_s && fx.until_s <= task.duration_s() + 1e-9);
                }
            }
        }
        // A column grows: the support of the second cube is not there while the first lands.
        let t = Task::new(TaskName::BlockStacking, 1, home);
        let s: Vec<_> = t
            .fixtures()
            .iter()
            .filter(|f| f.name == "support")
            .collect();
        assert_eq!(s.len(), 3);
        assert!(s[0].until_s <= s[1].from_s && s[1].max_m[2] > s[0].max_m[2] + 0.04);
    }

    #[test]
    fn names_round_trip_and_unknown_is_an_error() {
        for t in TaskName::ALL {
            assert_eq!(t.as_str().parse::<TaskName>(), Ok(t));
            assert_eq!(t.to_string(), t.as_str());
        }
        let e = "peg".parse::<TaskName>().unwrap_err();
        assert!(e.to_string().contains("\"peg\""));
    }

    #[test]
    fn segments_are_contiguous_and_start_at_home() {
        let home = layout::nominal_home();
        for name in TaskName::ALL {
            let task = Task::new(name, 11, home);
            let segs = task.segments();
            assert_eq!(segs[0].t0_s, 0.0);
            for w in segs.windows(2) {
                assert!((w[0].t1_s() - w[1].t0_s).abs() < 1e-9);
                assert!((w[0].end_m() - w[1].start_m()).norm() < 1e-12);
            }
            // Before the first clutch-in the copy is exactly at the start pose.
            let s0 = task.sample(0.0);
            assert!(!s0.engaged);
            assert_eq!(s0.pose.translation.vector, home.translation.vector);
        }
    }

    #[test]
    fn copy_stays_put_during_a_clutch_out() {
        let task = Task::new(TaskName::Handover, 2, layout::nominal_home());
        let (t0, t1) = task.regrasps().next().expect("a re-grasp");
        let a = task.sample(t0 + 0.01);
        let b = task.sample(t1 - 0.01);
        assert!(!a.engaged && !b.engaged);
        assert_eq!(a.pose, b.pose);
        let before = task.sample(t0 - 1e-3);
        assert!((before.pose.translation.vector - a.pose.translation.vector).norm() < 2e-3);
    }

    #[test]
    fn reclutch_lets_go_for_its_ticks_then_follows_the_source() {
        let mut r = Reclutch::new(3);
        assert!(r.clutch(true), "follows the source until started");
        r.start();
        assert!(r.releasing());
        let ticks: Vec<bool> = (0..5).map(|_| r.clutch(true)).collect();
        assert_eq!(ticks, [false, false, false, true, true]);
        assert!(!r.releasing());
        // A source that lets go by itself meanwhile stays released.
        r.start();
        assert!(!r.clutch(false));
        assert_eq!(Reclutch::new(0).release_ticks, 1);
    }

    #[test]
    fn out_of_range_times_clamp() {
        let task = Task::new(TaskName::Flipping, 0, layout::nominal_home());
        assert_eq!(task.sample(-5.0), task.sample(0.0));
        assert_eq!(task.sample(f64::NAN), task.sample(0.0));
        assert_eq!(task.sample(1e9), task.sample(task.duration_s()));
        assert!(task.generate(0.0).is_empty());
    }
}
