//! The driver's last line of defence against velocity steps: a per-joint step shaper.
//!
//! Owns: the rule that turns "the newest set-point, fresh this cycle or standing" into the
//! increment sent to the controller, bounded per joint in speed (`max_step_rad` per cycle) *and* in
//! acceleration (`max_dstep_rad` per cycle², relative to the increment sent the cycle before).
//!
//! Why it exists: the set-points come from a non-real-time thread. If that thread misses a cycle,
//! resending the last set-point turns velocity `v` into `0` for one cycle and `2v` the next;
//! through the controller's 10 ms filter that is an acceleration the arm alarms on. With the
//! shaper a missing set-point is a *coast*: the previous increment decays at the bounded
//! deceleration (never a stop in one cycle, never a return trip), and when set-points resume the
//! gap is closed with a braking-distance law (relative step `r` with `r²/2a + r/2 ≤ |gap|`) inside the acceleration
//! window, so catching up never overshoots by more than rounding.
//!
//! A standing set-point (no fresh one this cycle) is still approached if it lies ahead, under
//! the same law; once the coast has carried a joint past it, that joint stops where it is and
//! ignores it until a fresh set-point arrives.
//!
//! Transparent for a well-behaved producer: when set-points arrive every cycle and their second
//! difference is within `max_dstep_rad`, the output equals the input (to 1e-12 rad).
//!
//! Pure: no time, no I/O. Joint limits are the pipeline's job (its brake room assumes a smaller
//! deceleration than this shaper's, so a coast cannot carry a joint past its margin).

/// Per-cycle bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShaperLimits {
    /// Largest |increment| per cycle (rad).
    pub max_step_rad: [f64; 6],
    /// Largest |change of increment| per cycle (rad per cycle², i.e. `a_max · dt²`).
    pub max_dstep_rad: [f64; 6],
}

impl ShaperLimits {
    /// From speed (rad/s) and acceleration (rad/s²) limits and the cycle (s).
    pub fn new(max_step_rad: [f64; 6], max_acc_rad_s2: &[f64; 6], dt_s: f64) -> Self {
        ShaperLimits {
            max_step_rad,
            max_dstep_rad: max_acc_rad_s2.map(|a| a * dt_s * dt_s),
        }
    }
}

/// What the shaper did this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ShapeOutcome {
    /// A fresh set-point was passed through unchanged.
    pub passed: bool,
    /// The speed bound cut at least one joint.
    pub speed_limited: bool,
    /// The acceleration bound (or the braking law) cut at least one joint.
    pub accel_limited: bool,
    /// No fresh set-point while moving: the previous increment decayed.
    pub coasting: bool,
}

/// Shaper state: the last increment sent and the last fresh set-point.
#[derive(Debug, Clone, Default)]
pub struct StepShaper {
    last_step_rad: [f64; 6],
    prev_target_rad: Option<[f64; 6]>,
    cycles_since_target: u32,
    /// Per joint: the standing set-point was passed while coasting; ignore it until a fresh one.
    abandoned: [bool; 6],
}

impl StepShaper {
    /// At rest, no set-point known (after a handshake: the arm holds its encoder position).
    pub fn reset(&mut self) {
        *self = StepShaper::default();
    }

    /// The increment sent last cycle (rad).
    pub fn last_step_rad(&self) -> [f64; 6] {
        self.last_step_rad
    }

    /// One cycle: the joints to send given the last joints *sent*, the newest set-point
    /// (`None` if none since the handshake) and whether it arrived this cycle (`fresh`).
    pub fn step(
        &mut self,
        last_sent_rad: &[f64; 6],
        target_rad: Option<&[f64; 6]>,
        fresh: bool,
        lim: &ShaperLimits,
    ) -> ([f64; 6], ShapeOutcome) {
        let mut out = ShapeOutcome::default();
        let mut step = [0.0; 6];
        self.cycles_since_target = self.cycles_since_target.saturating_add(1);
        let Some(target) = target_rad else {
            // Nothing ever commanded: coast (at rest this is a hold).
            let step = std::array::from_fn(|i| coast(self.last_step_rad[i], lim.max_dstep_rad[i]));
            out.coasting = self.last_step_rad.iter().any(|d| *d != 0.0);
            return self.finish(last_sent_rad, step, out);
        };
        if fresh {
            let mut exact = true;
            for i in 0..6 {
                let m = lim.max_step_rad[i];
                let a = lim.max_dstep_rad[i];
                // The set-point's own motion per cycle, over the cycles since the last one.
                let v_target = match self.prev_target_rad {
                    Some(p) => {
                        ((target[i] - p[i]) / f64::from(self.cycles_since_target)).clamp(-m, m)
                    }
                    None => 0.0,
                };
                let error = target[i] - last_sent_rad[i];
                let (close, braked) = braking_close(error - v_target, a);
                out.accel_limited |= braked;
                let wanted = v_target + close;
                let lo = (self.last_step_rad[i] - a).max(-m);
                let hi = (self.last_step_rad[i] + a).min(m);
                let d = wanted.clamp(lo, hi);
                if d != wanted {
                    if wanted.abs() > m && d.abs() == m {
                        out.speed_limited = true;
                    } else {
                        out.accel_limited = true;
                    }
                }
                if (d - error).abs() > 1e-12 {
                    exact = false;
                }
                step[i] = d;
            }
            self.prev_target_rad = Some(*target);
            self.cycles_since_target = 0;
            self.abandoned = [false; 6];
            out.passed = exact;
        } else {
            // A standing set-point: approach it if it lies ahead (never faster than we could
            // brake); once it is behind us, coast to a stop where we are — never a return trip.
            for i in 0..6 {
                let m = lim.max_step_rad[i];
                let a = lim.max_dstep_rad[i];
                let d_prev = self.last_step_rad[i];
                out.coasting |= d_prev != 0.0;
                let gap = target[i] - last_sent_rad[i];
                let (close, _) = braking_close(gap, a);
                if gap * d_prev < 0.0 || close * d_prev < 0.0 {
                    self.abandoned[i] = true;
                }
                step[i] = if self.abandoned[i] {
                    coast(d_prev, a)
                } else {
                    close.clamp((d_prev - a).max(-m), (d_prev + a).min(m))
                };
            }
        }
        self.finish(last_sent_rad, step, out)
    }

    fn finish(
        &mut self,
        last_sent_rad: &[f64; 6],
        step: [f64; 6],
        out: ShapeOutcome,
    ) -> ([f64; 6], ShapeOutcome) {
        let q = std::array::from_fn(|i| last_sent_rad[i] + step[i]);
        self.last_step_rad = step;
        (q, out)
    }

    /// Tell the shaper what was really sent (the wire is f32): keeps its increment honest.
    pub fn sent(&mut self, last_sent_before_rad: &[f64; 6], sent_rad: &[f64; 6]) {
        self.last_step_rad = std::array::from_fn(|i| sent_rad[i] - last_sent_before_rad[i]);
    }
}

/// The previous increment reduced by at most `a` towards zero.
fn coast(d_prev: f64, a: f64) -> f64 {
    if d_prev > a {
        d_prev - a
    } else if d_prev < -a {
        d_prev + a
    } else {
        0.0
    }
}

/// The relative step that closes `gap` no faster than braking by `a` per cycle allows: from a
/// relative step r, braking covers r²/2a + r/2, so the largest r is √(a²/4 + 2a|g|) − a/2
/// (exact in discrete time). Returns the step and whether the law cut it.
fn braking_close(gap: f64, a: f64) -> (f64, bool) {
    let brake = (0.25 * a * a + 2.0 * a * gap.abs()).sqrt() - 0.5 * a;
    if gap.abs() <= brake {
        (gap, false)
    } else {
        (brake.copysign(gap), true)
    }
}

#[cfg(test)]
mod tests {
    //! The shaper against the failure it exists for (a producer that misses cycles), a healthy
    //! producer (must be untouched), and set-point jumps.
    use super::*;

    const DT_S: f64 = 0.0035;

    fn limits() -> ShaperLimits {
        // J1-like: 2.16 rad/s, 12 rad/s² on every joint for simplicity.
        ShaperLimits::new([0.9 * 2.16421 * DT_S; 6], &[12.0; 6], DT_S)
    }

    /// Runs `targets` (None = missed cycle) and returns every sent J1 value.
    fn run(targets: &[Option<f64>]) -> (Vec<f64>, Vec<ShapeOutcome>) {
        let lim = limits();
        let mut s = StepShaper::default();
        let mut sent = [0.0; 6];
        let mut standing = None;
        let (mut qs, mut outs) = (vec![0.0], vec![]);
        for t in targets {
            if let Some(v) = t {
                standing = Some([*v; 6]);
            }
            let (q, o) = s.step(&sent, standing.as_ref(), t.is_some(), &lim);
            sent = q;
            qs.push(q[0]);
            outs.push(o);
        }
        (qs, outs)
    }

    fn max_second_difference(q: &[f64]) -> f64 {
        q.windows(3)
            .map(|w| (w[2] - 2.0 * w[1] + w[0]).abs())
            .fold(0.0, f64::max)
    }

    fn ramp(v_rad_s: f64, cycles: usize) -> Vec<Option<f64>> {
        // Accelerate within limits (5 rad/s²) to v, then cruise.
        let mut q = 0.0;
        let mut v = 0.0;
        (0..cycles)
            .map(|_| {
                v = (v + 5.0 * DT_S).min(v_rad_s);
                q += v * DT_S;
                Some(q)
            })
            .collect()
    }

    #[test]
    fn a_healthy_producer_passes_through_exactly() {
        let targets = ramp(1.0, 400);
        let (qs, outs) = run(&targets);
        for (k, t) in targets.iter().enumerate() {
            assert!(
                (qs[k + 1] - t.unwrap_or_default()).abs() < 1e-12,
                "cycle {k}"
            );
            assert!(outs[k].passed && !outs[k].accel_limited && !outs[k].coasting);
        }
    }

    #[test]
    fn missed_cycles_coast_then_catch_up_within_the_acceleration_bound() {
        let lim = limits();
        let a = lim.max_dstep_rad[0];
        let mut targets = ramp(1.0, 200);
        // The producer stalls for 6 cycles, then resumes on schedule (its set-points jumped on).
        for t in &mut targets[120..126] {
            *t = None;
        }
        let (qs, outs) = run(&targets);
        assert!(outs[120..126].iter().all(|o| o.coasting));
        assert!(
            max_second_difference(&qs) <= a * (1.0 + 1e-9),
            "{} > {a}",
            max_second_difference(&qs)
        );
        // Catches up, and never passes the set-point on the way.
        let final_err = (qs[200] - targets[199].unwrap_or_default()).abs();
        assert!(final_err < 1e-9, "still {final_err} rad behind");
        for k in 126..200 {
            assert!(
                qs[k + 1] <= targets[k].unwrap_or_default() + a,
                "overshoot at {k}"
            );
        }
    }

    #[test]
    fn resending_without_the_shaper_would_be_a_velocity_step() {
        // The failure the shaper removes: hold for one cycle at 1 rad/s means Δv = 1 rad/s in
        // 3.5 ms, far beyond the bound; with the shaper the worst change of increment is `a`.
        let lim = limits();
        let v_step = 1.0 * DT_S;
        assert!(v_step > 10.0 * lim.max_dstep_rad[0]);
        let mut targets = ramp(1.0, 150);
        targets[100] = None;
        let (qs, _) = run(&targets);
        assert!(max_second_difference(&qs) <= lim.max_dstep_rad[0] * (1.0 + 1e-9));
    }

    #[test]
    fn a_set_point_jump_is_approached_without_overshoot_and_a_lasting_silence_stops() {
        let lim = limits();
        let mut targets = vec![Some(0.0); 5];
        targets.extend(std::iter::repeat_n(Some(0.2), 300));
        let (qs, outs) = run(&targets);
        assert!(outs[5].accel_limited);
        assert!(max_second_difference(&qs) <= lim.max_dstep_rad[0] * (1.0 + 1e-9));
        let steps: Vec<f64> = qs.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(
            steps
                .iter()
                .all(|d| d.abs() <= lim.max_step_rad[0] * (1.0 + 1e-9))
        );
        let a = lim.max_dstep_rad[0];
        assert!(
            qs.iter().all(|q| *q <= 0.2 + a),
            "overshoot below one a·dt²"
        );
        assert!((qs[qs.len() - 1] - 0.2).abs() < 1e-9, "arrives");

        // Moving, then the producer goes silent for good: decelerates and stops, no return.
        let mut targets = ramp(1.0, 100);
        targets.extend(std::iter::repeat_n(None, 200));
        let (qs, _) = run(&targets);
        let stop = qs[qs.len() - 1];
        assert!((qs[qs.len() - 2] - stop).abs() < 1e-12, "at rest");
        let last_set = targets[99].unwrap_or_default();
        let coast = stop - last_set;
        // v²/(2a) = 1/(24) m… rad, plus one cycle of discretisation.
        assert!(coast > 0.0 && coast < 1.0 / 24.0 + DT_S, "coast {coast}");
        assert!(qs.windows(2).all(|w| w[1] >= w[0] - 1e-12), "never returns");
    }

    #[test]
    fn a_standing_set_point_is_approached_from_rest() {
        // One set-point, published once, far away: reached at the bounds, without overshoot.
        let lim = limits();
        let mut targets = vec![Some(0.5)];
        targets.extend(std::iter::repeat_n(None, 400));
        let (qs, _) = run(&targets);
        // Ends within one a·dt² of it (the last braking step cannot be a fraction of a).
        let end = qs[qs.len() - 1];
        assert!((end - 0.5).abs() <= lim.max_dstep_rad[0], "{end}");
        assert!(qs.iter().all(|q| *q <= 0.5 + lim.max_dstep_rad[0]));
        assert!(max_second_difference(&qs) <= lim.max_dstep_rad[0] * (1.0 + 1e-9));
    }

    #[test]
    fn at_rest_without_set_points_nothing_moves() {
        let (qs, outs) = run(&[None; 50]);
        assert!(qs.iter().all(|q| *q == 0.0));
        assert!(outs.iter().all(|o| !o.coasting));
    }
}
