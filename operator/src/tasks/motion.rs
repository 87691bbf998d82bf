//! Nominal (noise-free) motion of the virtual end-effector copy: minimum-jerk segments between
//! poses, and the [`Script`] builder the task designs use to lay them out.
//!
//! A segment moves the copy from one pose to the next with the minimum-jerk profile
//! `s(τ) = 10τ³ − 15τ⁴ + 6τ⁵` (Flash & Hogan): zero velocity and acceleration at both ends, so
//! chained segments are C² continuous. Position is interpolated linearly plus an optional bow
//! (a smooth sideways/upward arc, peak at mid-segment, as real reaches are slightly curved);
//! orientation rotates about one base-frame axis (`q(s) = exp(s·Δr) · q₀`). Holds, gripper
//! ramps and clutch-outs are segments whose pose does not move.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use teleop_protocol::pose::{quat_to_rotvec, rotvec_to_quat};

use super::layout::Fixture;

/// What a segment represents; used for time adjustment, glitch placement and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SegmentKind {
    /// Free-space reach or transfer (the large, fast moves).
    Reach,
    /// Guarded approach/retreat near contact (slower, no end-point error).
    Approach,
    /// Small corrective motion near contact (fine adjustment, wiggle, search).
    Fine,
    /// Hand held still (dwell, waiting, being watched).
    Hold,
    /// "Looking/thinking" pause whose length is adjusted to hit the task duration.
    Pause,
    /// Gripper trigger ramp; the pose is held.
    Grip,
    /// Clutch released (`engaged = false`): the copy stays where it was let go.
    ClutchOut,
}

/// What the copy's pose is while a segment is disengaged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Freeze {
    /// Engaged: the copy follows the hand (nominal + tremor + noise + glitches).
    Live,
    /// Disengaged before the first clutch-in: exactly the nominal pose (the copy spawned at the
    /// robot's EE).
    Nominal,
    /// Disengaged after a release: the copy stays at the full (noisy) pose it had at this time.
    At(f64),
}

/// One piece of the nominal trajectory (times in seconds since the task start).
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Start time, s.
    pub t0_s: f64,
    /// Duration, s (> 0).
    pub dur_s: f64,
    /// What this segment is.
    pub kind: SegmentKind,
    /// Whether the clutch is held during the segment.
    pub engaged: bool,
    pub(crate) p0_m: Vector3<f64>,
    pub(crate) p1_m: Vector3<f64>,
    pub(crate) bow_m: Vector3<f64>,
    pub(crate) q0: UnitQuaternion<f64>,
    pub(crate) dr_rad: Vector3<f64>,
    pub(crate) g0: f64,
    pub(crate) g1: f64,
    pub(crate) freeze: Freeze,
    pub(crate) flex: bool,
}

/// Minimum-jerk progress `s(τ)` for `τ ∈ [0, 1]` (clamped outside).
pub fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 + t * (-15.0 + 6.0 * t))
}

impl Segment {
    /// End time, s.
    pub fn t1_s(&self) -> f64 {
        self.t0_s + self.dur_s
    }

    /// Start position, m.
    pub fn start_m(&self) -> Vector3<f64> {
        self.p0_m
    }

    /// End position, m.
    pub fn end_m(&self) -> Vector3<f64> {
        self.p1_m
    }

    /// Rotation angle of the segment, rad.
    pub fn rotation_rad(&self) -> f64 {
        self.dr_rad.norm()
    }

    /// Nominal pose and gripper at `t_s` (clamped to the segment).
    pub(crate) fn eval(&self, t_s: f64) -> (Isometry3<f64>, f64) {
        let s = min_jerk((t_s - self.t0_s) / self.dur_s);
        let bump = 4.0 * s * (1.0 - s);
        let p = self.p0_m + (self.p1_m - self.p0_m) * s + self.bow_m * bump;
        let q = rotvec_to_quat(&(self.dr_rad * s)) * self.q0;
        let g = self.g0 + (self.g1 - self.g0) * s;
        (Isometry3::from_parts(Translation3::from(p), q), g)
    }
}

/// Builder for a task's nominal trajectory. Keeps the current pose and gripper, appends segments,
/// and draws the human variability (durations, end-point errors, correction sizes) from the
/// task's seeded RNG. Positions are absolute base-frame positions; orientations are given as
/// base-frame rotation vectors applied to the start orientation (`q = exp(r) · q_start`).
pub(crate) struct Script {
    pub rng: ChaCha8Rng,
    q_start: UnitQuaternion<f64>,
    p_m: Vector3<f64>,
    q: UnitQuaternion<f64>,
    gripper: f64,
    segs: Vec<Segment>,
    engaged_once: bool,
    /// Fixtures with their segment span `[first, end)`, timed by [`Script::finish`].
    fixtures: Vec<(Fixture, usize, usize)>,
}

impl Script {
    pub fn new(rng: ChaCha8Rng, start: &Isometry3<f64>) -> Self {
        Self {
            rng,
            q_start: start.rotation,
            p_m: start.translation.vector,
            q: start.rotation,
            gripper: 0.0,
            segs: Vec::with_capacity(256),
            engaged_once: false,
            fixtures: Vec::new(),
        }
    }

    /// The index of the next segment (to mark where a fixture appears).
    pub fn mark(&self) -> usize {
        self.segs.len()
    }

    /// A box present from the segment at `from_mark` to the last one appended so far.
    pub fn fixture(
        &mut self,
        name: &'static str,
        min_m: Vector3<f64>,
        max_m: Vector3<f64>,
        from_mark: usize,
    ) {
        let f = Fixture {
            name,
            min_m: min_m.into(),
            max_m: max_m.into(),
            from_s: 0.0,
            until_s: 0.0,
        };
        self.fixtures.push((f, from_mark, self.segs.len()));
    }

    /// Current nominal position, m.
    pub fn pos(&self) -> Vector3<f64> {
        self.p_m
    }

    /// Current orientation as a base-frame rotation vector relative to the start orientation.
    pub fn rot(&self) -> Vector3<f64> {
        quat_to_rotvec(&(self.q * self.q_start.inverse()))
    }

    /// Uniform draw in `[lo, hi)` (or `lo` if the range is empty).
    pub fn uni(&mut self, lo: f64, hi: f64) -> f64 {
        if hi > lo {
            self.rng.random_range(lo..hi)
        } else {
            lo
        }
    }

    /// A random vector with each component uniform in `[-a, a]`.
    pub fn jitter(&mut self, a: [f64; 3]) -> Vector3<f64> {
        Vector3::new(
            self.uni(-a[0], a[0]),
            self.uni(-a[1], a[1]),
            self.uni(-a[2], a[2]),
        )
    }

    fn push(&mut self, kind: SegmentKind, dur_s: f64, p1: Vector3<f64>, r1: Vector3<f64>) {
        self.push_full(kind, dur_s, p1, r1, Vector3::zeros(), self.gripper, false);
    }

    #[allow(clippy::too_many_arguments)]
    fn push_full(
        &mut self,
        kind: SegmentKind,
        dur_s: f64,
        p1: Vector3<f64>,
        r1: Vector3<f64>,
        bow_m: Vector3<f64>,
        g1: f64,
        flex: bool,
    ) {
        let q1 = rotvec_to_quat(&r1) * self.q_start;
        let dr = quat_to_rotvec(&(q1 * self.q.inverse()));
        let engaged = kind != SegmentKind::ClutchOut;
        let freeze = match (engaged, self.engaged_once) {
            (true, _) => Freeze::Live,
            (false, false) => Freeze::Nominal,
            // Resolved to the absolute release time once the timeline is laid out.
            (false, true) => Freeze::At(0.0),
        };
        self.engaged_once |= engaged;
        self.segs.push(Segment {
            t0_s: 0.0,
            dur_s: dur_s.max(0.05),
            kind,
            engaged,
            p0_m: self.p_m,
            p1_m: p1,
            bow_m,
            q0: self.q,
            dr_rad: dr,
            g0: self.gripper,
            g1,
            freeze,
            flex,
        });
        self.p_m = p1;
        self.q = q1;
        self.gripper = g1;
    }

    /// Human reach time for a move of `d_m` metres and `a_rad` radians (Fitts-like, teleop pace).
    fn reach_time_s(&mut self, d_m: f64, a_rad: f64, slow: f64) -> f64 {
        let base = 0.6 + 4.2 * d_m + 0.9 * a_rad;
        base * slow * self.uni(0.85, 1.15)
    }

    /// Free-space reach to `(p, r)` with a slight arc; sometimes ends off target and corrects.
    pub fn reach(&mut self, p: Vector3<f64>, r: Vector3<f64>) {
        let d = (p - self.p_m).norm();
        let a = quat_to_rotvec(&(rotvec_to_quat(&r) * self.q_start * self.q.inverse())).norm();
        let dur = self.reach_time_s(d, a, 1.0);
        // Arc: mostly upward (hands lift over the table), a little sideways.
        let bow = Vector3::new(
            self.uni(-0.004, 0.004),
            self.uni(-0.004, 0.004),
            self.uni(0.0, 0.05 * d),
        );
        if d > 0.08 && self.rng.random_bool(0.45) {
            // Primary submovement lands short/aside by 1–2 % of the distance, then corrects.
            let dir = (p - self.p_m) / d;
            let err = -dir * d * self.uni(0.005, 0.02) + self.jitter([0.003, 0.003, 0.0]);
            let err = Vector3::new(err.x, err.y, err.z.max(0.0));
            self.push_full(
                SegmentKind::Reach,
                dur,
                p + err,
                r,
                bow,
                self.gripper,
                false,
            );
            // The corrective (secondary) submovement is part of the reach.
            let c = self.uni(0.3, 0.55);
            self.push(SegmentKind::Reach, c, p, r);
        } else {
            self.push_full(SegmentKind::Reach, dur, p, r, bow, self.gripper, false);
        }
    }

    /// Guarded straight move near contact, `slow` × the free-space pace, no end-point error.
    pub fn approach(&mut self, p: Vector3<f64>, r: Vector3<f64>, slow: f64) {
        let d = (p - self.p_m).norm();
        let a = quat_to_rotvec(&(rotvec_to_quat(&r) * self.q_start * self.q.inverse())).norm();
        let dur = self.reach_time_s(d, a, slow);
        self.push(SegmentKind::Approach, dur, p, r);
    }

    /// A slow guarded descent of the given duration (an approach: the last millimetres onto a
    /// support, through the touch and the press).
    pub fn descend(&mut self, p: Vector3<f64>, r: Vector3<f64>, dur_s: f64) {
        self.push(SegmentKind::Approach, dur_s, p, r);
    }

    /// A single small move (fine adjustment step) of the given duration.
    pub fn nudge(&mut self, p: Vector3<f64>, r: Vector3<f64>, dur_s: f64) {
        self.push(SegmentKind::Fine, dur_s, p, r);
    }

    /// Contact-rich fine adjustment around the current pose: `n` slow corrective motions of up
    /// to `pos_m` metres and `rot_rad` radians, shrinking as the operator converges, with short
    /// dwells, ending back exactly on the current pose.
    pub fn fine(&mut self, n: usize, pos_m: f64, rot_rad: f64) {
        let (c_p, c_r) = (self.p_m, self.rot());
        for i in 0..n {
            let k = 1.0 - i as f64 / (n as f64 + 1.0);
            let dp = self.jitter([pos_m * k, pos_m * k, 0.6 * pos_m * k]);
            let dr = self.jitter([rot_rad * k, rot_rad * k, rot_rad * k]);
            let dur = self.uni(0.45, 1.1);
            self.push(SegmentKind::Fine, dur, c_p + dp, c_r + dr);
            let dwell = self.uni(0.1, 0.45);
            self.hold(dwell);
        }
        let dur = self.uni(0.4, 0.8);
        self.push(SegmentKind::Fine, dur, c_p, c_r);
    }

    /// Hold still for `dur_s`.
    pub fn hold(&mut self, dur_s: f64) {
        let (p, r) = (self.p_m, self.rot());
        self.push(SegmentKind::Hold, dur_s, p, r);
    }

    /// A looking/thinking pause, `lo..hi` seconds; stretched or shrunk to hit the task duration.
    pub fn pause(&mut self, lo: f64, hi: f64) {
        let dur = self.uni(lo, hi);
        let (p, r) = (self.p_m, self.rot());
        self.push_full(
            SegmentKind::Pause,
            dur,
            p,
            r,
            Vector3::zeros(),
            self.gripper,
            true,
        );
    }

    /// Squeeze or release the trigger to `g` (0 open … 1 closed) while holding still.
    pub fn grip(&mut self, g: f64) {
        let dur = self.uni(0.3, 0.6);
        let (p, r) = (self.p_m, self.rot());
        self.push_full(SegmentKind::Grip, dur, p, r, Vector3::zeros(), g, false);
    }

    /// Clutch out for `lo..hi` seconds (the copy stays put while the hand moves back), then in.
    pub fn clutch(&mut self, lo: f64, hi: f64) {
        let dur = self.uni(lo, hi);
        let (p, r) = (self.p_m, self.rot());
        self.push(SegmentKind::ClutchOut, dur, p, r);
    }

    /// A re-grasp of the clutch (0.3–1 s out).
    pub fn regrasp(&mut self) {
        self.clutch(0.3, 1.0);
    }

    /// Lays the segments out in time so the total is `target_s` (as far as the flexible pauses
    /// and a bounded speed-up of the motions allow) and resolves the clutch-out freeze times.
    /// Returns the segments and the fixtures timed on them.
    pub fn finish(mut self, target_s: f64) -> (Vec<Segment>, Vec<Fixture>) {
        const PAUSE_MIN_S: f64 = 0.2;
        let total: f64 = self.segs.iter().map(|s| s.dur_s).sum();
        let flex: f64 = self.segs.iter().filter(|s| s.flex).map(|s| s.dur_s).sum();
        let diff = target_s - total;
        if diff >= 0.0 || flex + diff >= PAUSE_MIN_S * self.flex_count() as f64 {
            // Stretch or shrink the pauses proportionally.
            if flex > 0.0 {
                let k = (flex + diff) / flex;
                for s in self.segs.iter_mut().filter(|s| s.flex) {
                    s.dur_s *= k;
                }
            }
        } else {
            // Pauses to their minimum, then speed up the motions (never below 0.6×).
            for s in self.segs.iter_mut().filter(|s| s.flex) {
                s.dur_s = PAUSE_MIN_S;
            }
            let fixed: f64 = self
                .segs
                .iter()
                .filter(|s| !Self::scalable(s))
                .map(|s| s.dur_s)
                .sum();
            let moving: f64 = self
                .segs
                .iter()
                .filter(|s| Self::scalable(s))
                .map(|s| s.dur_s)
                .sum();
            if moving > 0.0 {
                let k = ((target_s - fixed) / moving).clamp(0.6, 1.0);
                for s in self.segs.iter_mut().filter(|s| Self::scalable(s)) {
                    s.dur_s *= k;
                }
            }
        }
        let mut t = 0.0;
        for s in &mut self.segs {
            s.t0_s = t;
            if let Freeze::At(_) = s.freeze {
                s.freeze = Freeze::At(t);
            }
            t += s.dur_s;
        }
        let segs = self.segs;
        let fixtures = self
            .fixtures
            .into_iter()
            .filter_map(|(mut f, first, end)| {
                let a = segs.get(first)?;
                let b = segs.get(end.checked_sub(1)?)?;
                f.from_s = a.t0_s;
                f.until_s = b.t1_s();
                Some(f)
            })
            .collect();
        (segs, fixtures)
    }

    fn flex_count(&self) -> usize {
        self.segs.iter().filter(|s| s.flex).count()
    }

    fn scalable(s: &Segment) -> bool {
        matches!(
            s.kind,
            SegmentKind::Reach | SegmentKind::Approach | SegmentKind::Fine | SegmentKind::Hold
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_jerk_profile_endpoints_and_symmetry() {
        assert_eq!(min_jerk(0.0), 0.0);
        assert_eq!(min_jerk(1.0), 1.0);
        assert!((min_jerk(0.5) - 0.5).abs() < 1e-15);
        assert_eq!(min_jerk(-1.0), 0.0);
        assert_eq!(min_jerk(2.0), 1.0);
        for i in 0..=100 {
            let t = i as f64 / 100.0;
            assert!((min_jerk(t) + min_jerk(1.0 - t) - 1.0).abs() < 1e-12);
        }
        // Zero slope at the ends (numerically).
        assert!(min_jerk(1e-4) < 1e-10);
    }
}
