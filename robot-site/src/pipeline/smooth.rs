//! `smooth` (the default): noise filter, glitch gate, deadband with hysteresis, feed-forward plus
//! proportional-then-saturated velocity law, configuration-aware speed limit and jerk-limited
//! online trajectory generation at the controller rate.
//!
//! Owns: [`OneEuro3`] / [`OneEuroRot`], [`TremorNotch`], the glitch gate, and the internal
//! Cartesian reference `(p, v, a)` / `(q, ω, α)` that is commanded every cycle.
//! Must never: feed the measured pose back into the velocity law, allocate, log or read a clock.
//!
//! # What "current" is
//! The error is `e = target ⊖ reference`, where the **reference is the filter's own commanded
//! state** (the OTG position), not the measured pose. The RV-5AS servo follows with tens of ms of
//! lag (sim: 2/ωn ≈ 57 ms at J1–J3 plus the 10 ms Mxt filter); closing a gain-8 s⁻¹ law around
//! that lag, as Algorithm 1 does with its bang-bang law, makes the command overshoot and hunt.
//! Against the internal reference the loop is purely numerical and cannot oscillate; the servo's
//! lag is then a plain delay of the executed path behind the commanded one. The measured pose is
//! used once per clutch epoch (the anchor, in the core) and the reference is re-synced to the
//! command actually sent whenever the safety layer changed it, so it cannot wind up.
//!
//! # Where the lag was, and what was cut
//! The slower parameter set (`smooth~slow`) trailed the operator's target by 154 ms best-fit lag
//! (eval, 8 tasks × 5 seeds, LAN) against 85 ms for `none` (servo and shaper alone). Each stage's
//! share was measured by taking it out in one `eval` run on the same loop and simulator (`--filters
//! smooth,smooth~no-euro,smooth~no-deadband,smooth~no-gate,smooth~no-tracker,smooth~no-otg`,
//! 8 tasks × 1 seed: 167 ms with everything; −5 ms without One Euro, −10 ms without the
//! deadband, 0 without the glitch gate, +1 ms with a stiff tracker, +70 ms without the OTG's
//! limits): none of the conditioning stages holds the lag. It sat in the velocity law's
//! saturation, `v_max` = 0.25 m/s clipping ordinary hand motions, and in the gain. The defaults,
//! with `smooth~slow` beside them in the same 8 × 5 run:
//! - `v_max` 0.25 → **0.35 m/s**: the lowest limit that no longer clips the eval's hands
//!   (measured with k 6: 0.4 and 0.5 m/s give the same lag within 0.5 ms, 0.3 leaves 78 ms
//!   against 62). A limit above what the hand needs buys no lag and costs stopping distance:
//!   after a link loss the arm covers at most `v_max·(hold_after + T)` before the watchdog's
//!   hold, then the joint brake's `v·(t_ramp + t_b/2)`, `t_b = maxᵢ q̇ᵢ/(f_a·q̈_max,i)` (the
//!   partition test checks exactly this against the recording; docs/SAFETY.md §3 has numbers).
//!   0.25 m/s is ISO 10218-1's reduced speed for *manual* mode, a person inside the safeguarded
//!   space with a pendant; the teleoperator is outside it, so the cell's safeguarding and its
//!   stopping-distance budget decide. A cell where a person may stand inside sets
//!   `v_max_m_s = 0.25`.
//! - `k` 5 → **5.5 /s** (position): the proportional law's time constant 200 → 182 ms. 6 /s
//!   gave 62 ms, but the edge property test (`random_ramps_never_wander`, 400 fixed-seed ramps)
//!   then found a ramp into the reach limit that ends 81 mm off the commanded line (k 6 with
//!   j_max 15 or 17; k 5.5 and k 5 pass): why a stiffer law wanders at that edge is not
//!   understood yet, so the gain stays where the property holds.
//! - `j_max` 20 → **15 m/s³**: the faster motion raised executed jerk by 3 % (v 0.5, k 5:
//!   8.97e-6 against 8.72e-6); the lower jerk limit takes it below the slower set's.
//!
//! Result (LAN, both without the tremor notch of stage 1a, which takes the defaults to 62 ms:
//! docs/EVAL.md): lag 154 → 77 ms, RMS 17.7 → 10.7 mm, lag-compensated 10.9 → 7.7 mm, executed
//! jerk 8.72e-6 → 7.63e-6, 0 faults (WAN 186 → 106 ms, Wi-Fi 172 → 106 ms). Rejected in
//! the same kind of runs: k 7 /s (44 ms, peak joint speed 0.44 of the limit), k 6 (the edge
//! wander above), j_max 12 with k 6 (70 ms, jerk 6.6e-6), v 0.5 with k 5 and j_max 20 (88 ms,
//! jerk +3 %), v 0.3 with k 6 (78 ms against 62 at 0.35). A stiffer k 8 /s with j_max 15
//! overshoots a 20 mm step by 8.6 mm (`smooth_tracks_a_step_without_overshoot`). The One
//! Euro's own ramp lag can also be led out (`euro_lag_comp`, stage 4; exact for the discrete
//! filter, `Tₑ(1 − α)/α = 1/(2π f_c)`): 157 → 136 ms alone, with 10 % more executed jerk, so it
//! is off by default.
//!
//! # Stages, per operator sample (rate f)
//! 1. Glitch gate: a sample more than `glitch_jump_m + 1 m/s·Tₑ` (or `glitch_jump_rad + π rad/s·Tₑ`)
//!    from the previous accepted sample (`Tₑ` here: the spacing from the previous sample
//!    received, held back or not; so after a lost frame the allowance doubles, and a glitch
//!    right after a gap can still pass) is held back; if the new place persists for
//!    `glitch_confirm_s` (site clock) it is accepted as a real move, if the stream returns it was
//!    a tracking glitch and never reaches the arm.
//!    *1a. Tremor notch*, after the gate: `x − G(ẋ)`, a second-order
//!    band-stop at `tremor_notch_hz` (10 Hz, Q 0.8: −3 dB from ≈ 5.5 to 18 Hz; 3 Hz passes
//!    at 0.92) on the position and, as a small rotation, on the orientation; see
//!    [`TremorNotch`]. Without it the 9–11 Hz tremor
//!    that the One Euro lets through while the hand moves (its cut-off rises with speed) rode
//!    on the reference, where the servo-lag lead (stage 8) multiplies it by `|1 + jωL|` ≈ 4 at
//!    10 Hz, and on the feed-forward, flipping its still-speed fade: a 6 mm/s placement went
//!    down in bursts and met the support at 13–15 mm/s. Measured (eval, 8 tasks × 5 seeds,
//!    LAN, `smooth~no-notch` beside `smooth`): docs/CONTACT.md §5 "The tremor notch".
//! 2. One Euro (Casiez 2012) on position (one cutoff from the speed norm) and on orientation in
//!    the tangent space: `α(f_c) = 1/(1 + 1/(2π f_c Tₑ))`, `d̂ ← α(d_c)·(x − x̂)/Tₑ + (1−α(d_c))·d̂`,
//!    `f_c = f_min + β‖d̂‖`, `x̂ ← x̂ + α(f_c)·(x − x̂)`. `Tₑ` is the spacing of the sender's stamps
//!    (clamped to [1, 100] ms): only a spacing, never compared with site time.
//! 3. Feed-forward velocity `v_ff`: finite difference of `x̂`, low-passed at `ff_cutoff_hz`
//!    (6 Hz; 4 Hz without the notch: with the tremor out ahead of it the low-pass no
//!    longer has to reject it, and its delay is most of the filter's lag).
//!
//! # Stages, per controller cycle (rate f′, T = cycle)
//! 4. Target extrapolated along `v_ff` by the time since the sample (≤ `extrapolate_max_s`), so
//!    the 90 Hz staircase never reaches the velocity law, plus `euro_lag_comp` × the One Euro's
//!    ramp lag `1/(2π f_c)` at the last sample's cut-off (≤ `euro_lag_comp_max_s`), so the
//!    noise filter's lag does not either.
//! 5. Deadband with hysteresis on `e`: radius `on` while idle, `off` while moving; idle again
//!    once `‖e‖ ≤ off` and the target is still. Velocity law
//!    `v* = g·v_ff + ê · min(K‖e‖₋, √(a_max‖e‖₋))`, `‖e‖₋ = max(0, ‖e‖ − radius)`,
//!    `g = smoothstep(‖v_ff‖/v_still − 1)`: proportional for small errors, saturated (and never
//!    faster than it can brake at a_max/2) for large ones; `‖v*‖ ≤ v_max·scale`.
//! 6. Configuration-aware limit: `q̇* = J⁺[v*; ω*]` (DLS) and
//!    `k = min(1, minᵢ f_j·q̇_max,i / |q̇*ᵢ|)`, `[v*; ω*] ← k·[v*; ω*]`: the largest twist along the
//!    commanded direction that keeps every joint under `f_j` of its speed limit *at this
//!    configuration* — the problem the paper describes and leaves open.
//! 7. Jerk-limited OTG tracking `v*` (own code; a velocity-target tracker is all this needs and
//!    is O(1) with no failure modes, unlike a full state-to-state solver):
//!    `a* = (Δv/‖Δv‖)·min(a_max, √(2 j_max‖Δv‖), ‖Δv‖/(2T))`, `a ← a + clamp(a* − a, j_max T)`,
//!    `v ← v + aT`, `p ← p + vT` (same for `ω`, `α`, `q ← exp(ωT)·q`). The `√` term starts
//!    easing the acceleration out early enough that the velocity does not overshoot `v*`.
//!    Defaults: `v_max` 0.35 m/s, `a_max` 1.5 m/s², `j_max` 15 m/s³; 1 rad/s, 4 rad/s², 60 rad/s³.
//! 8. Servo-lag lead: the pose sent is `(p + L·v, exp(L_r·ω)·q)`. A critically damped position
//!    servo follows a ramp `L = 2/ωn` (+ the Mxt filter time) behind; leading the command by
//!    `L·v` cancels that lag to first order, so the *executed* path tracks the reference instead
//!    of trailing it by `v·L` (≈ 10 mm at 0.15 m/s). Because `v` comes from the jerk-limited OTG,
//!    the lead adds at most `L·j_max` (≈ 1.3 m/s²) of commanded acceleration. Defaults match the
//!    simulator (67 ms / 43 ms); 0 disables it. The feed-forward of stage 5 is weighted down
//!    when the error is large (steps: the proportional law alone cannot overshoot) and when the
//!    reference is already past the target along `v_ff`.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};
use teleop_protocol::pose::{quat_to_rotvec, rotvec_to_quat};

use super::config::SmoothConfig;
use super::filter::{FilterCtx, MotionFilter};
use crate::kinematics::dls_solve;

/// One Euro smoothing factor `α = 1 / (1 + τ/Tₑ)`, `τ = 1/(2π f_c)`.
#[inline]
pub fn euro_alpha(cutoff_hz: f64, te_s: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * cutoff_hz);
    1.0 / (1.0 + tau / te_s)
}

/// One Euro filter on a 3-vector with one cutoff driven by the speed norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneEuro3 {
    x_hat: Vector3<f64>,
    dx_hat: Vector3<f64>,
    init: bool,
    cutoff_hz: f64,
}

impl Default for OneEuro3 {
    fn default() -> Self {
        OneEuro3 {
            x_hat: Vector3::zeros(),
            dx_hat: Vector3::zeros(),
            init: false,
            cutoff_hz: f64::INFINITY,
        }
    }
}

/// The ramp lag of a first-order low-pass at `cutoff_hz`, `1/(2π f_c)`, s (0 for an infinite
/// cut-off). The One Euro's discrete update `x̂ ← x̂ + α(x − x̂)` trails a ramp by exactly
/// `Tₑ(1 − α)/α = τ`.
#[inline]
fn euro_lag(cutoff_hz: f64) -> f64 {
    if cutoff_hz.is_finite() && cutoff_hz > 0.0 {
        1.0 / (2.0 * std::f64::consts::PI * cutoff_hz)
    } else {
        0.0
    }
}

impl OneEuro3 {
    /// The cut-off of the last update, Hz (infinite before the second sample).
    pub fn cutoff_hz(&self) -> f64 {
        self.cutoff_hz
    }

    /// Filters sample `x` taken `te_s` after the previous one; the first sample passes through.
    pub fn update(
        &mut self,
        x: &Vector3<f64>,
        te_s: f64,
        mincutoff_hz: f64,
        beta: f64,
        dcutoff_hz: f64,
    ) -> Vector3<f64> {
        if !self.init {
            self.x_hat = *x;
            self.dx_hat = Vector3::zeros();
            self.init = true;
            return *x;
        }
        let d = (x - self.x_hat) / te_s;
        let ad = euro_alpha(dcutoff_hz, te_s);
        self.dx_hat = d * ad + self.dx_hat * (1.0 - ad);
        self.cutoff_hz = mincutoff_hz + beta * self.dx_hat.norm();
        let a = euro_alpha(self.cutoff_hz, te_s);
        self.x_hat += (x - self.x_hat) * a;
        self.x_hat
    }
}

/// One Euro filter on an orientation, in the tangent space at the estimate:
/// `r = log(q·q̂⁻¹)`, `d = r/Tₑ`, `q̂ ← exp(α·r)·q̂`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OneEuroRot {
    q_hat: UnitQuaternion<f64>,
    dr_hat: Vector3<f64>,
    init: bool,
    cutoff_hz: f64,
}

impl Default for OneEuroRot {
    fn default() -> Self {
        OneEuroRot {
            q_hat: UnitQuaternion::identity(),
            dr_hat: Vector3::zeros(),
            init: false,
            cutoff_hz: f64::INFINITY,
        }
    }
}

impl OneEuroRot {
    /// The cut-off of the last update, Hz (infinite before the second sample).
    pub fn cutoff_hz(&self) -> f64 {
        self.cutoff_hz
    }

    /// Filters orientation sample `q`; the first sample passes through.
    pub fn update(
        &mut self,
        q: &UnitQuaternion<f64>,
        te_s: f64,
        mincutoff_hz: f64,
        beta: f64,
        dcutoff_hz: f64,
    ) -> UnitQuaternion<f64> {
        if !self.init {
            self.q_hat = *q;
            self.dr_hat = Vector3::zeros();
            self.init = true;
            return *q;
        }
        let r = quat_to_rotvec(&(q * self.q_hat.inverse()));
        let ad = euro_alpha(dcutoff_hz, te_s);
        self.dr_hat = (r / te_s) * ad + self.dr_hat * (1.0 - ad);
        self.cutoff_hz = mincutoff_hz + beta * self.dr_hat.norm();
        let a = euro_alpha(self.cutoff_hz, te_s);
        self.q_hat = rotvec_to_quat(&(r * a)) * self.q_hat;
        self.q_hat
    }
}

/// The tremor notch (band-stop, second order) in the form `y = x − G(ẋ)`: `x − G(ẋ)` is the
/// notch `(s² + ω₀²)/(s² + (ω₀/Q)s + ω₀²)` when `G = (ω₀/Q)/(s² + (ω₀/Q)s + ω₀²)`, the
/// band-pass divided by `s`. `G` is driven by the samples' rate of change `(xₖ − xₖ₋₁)/Tₑ`,
/// which is exactly `ẋ` of the straight line between them, and discretised exactly for that
/// held input over each spacing, so irregular stamps are handled without approximation and its
/// state stays of the order of the hand's speed × 1/(Q ω₀) (the correction is a small offset:
/// for orientations, a small rotation). Unity gain at DC, zero at the centre, group delay
/// `1/(Q ω₀)` (20 ms at 10 Hz, Q 0.8) at low frequencies. Needs `Q > 0.5` (underdamped). The
/// zero at the centre is the continuous filter's: on 90 Hz samples about 4–6 % of a 10 Hz
/// tremor remains (the straight line between samples is not the sine).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TremorNotch {
    /// `G`'s output and its rate of change.
    u: Vector3<f64>,
    du: Vector3<f64>,
}

impl TremorNotch {
    /// `G(ẋ)` at a sample whose rate of change since the previous one is `rate` (per s), taken
    /// `te_s` after it: subtract it from the sample. Zero (and the state forgotten) with a
    /// centre of 0.
    pub fn band(&mut self, rate: &Vector3<f64>, te_s: f64, centre_hz: f64, q: f64) -> Vector3<f64> {
        let w0 = std::f64::consts::TAU * centre_hz;
        let c = w0 / q;
        let sigma = 0.5 * c;
        let wd = (w0 * w0 - sigma * sigma).sqrt();
        // Written so that NaN parameters also land here (config validation refuses them).
        if !(centre_hz > 0.0 && q > 0.5 && wd > 0.0 && te_s.is_finite()) {
            *self = TremorNotch::default();
            return Vector3::zeros();
        }
        let (sn, cs) = (wd * te_s).sin_cos();
        let e = (-sigma * te_s).exp();
        // Φ = e^{A Tₑ} of u'' + c u' + ω₀² u = c·r, and the response to the held input r.
        let (p11, p12) = (e * (cs + sigma / wd * sn), e * sn / wd);
        let (p21, p22) = (-e * w0 * w0 * sn / wd, e * (cs - sigma / wd * sn));
        let (g1, g2) = (c / (w0 * w0) * (1.0 - p11), c * p12);
        let u = self.u * p11 + self.du * p12 + rate * g1;
        self.du = self.u * p21 + self.du * p22 + rate * g2;
        self.u = u;
        u
    }
}

/// Jerk-limited tracking of a velocity target by a `(v, a)` state (one 3-D channel); returns
/// the new velocity. See stage 7 of the module docs.
#[inline]
fn track_velocity(
    v: &mut Vector3<f64>,
    a: &mut Vector3<f64>,
    v_target: &Vector3<f64>,
    a_max: f64,
    j_max: f64,
    dt_s: f64,
) {
    let dv = v_target - *v;
    let n = dv.norm();
    let a_want = if n > 0.0 {
        dv * (a_max.min((2.0 * j_max * n).sqrt()).min(n / (2.0 * dt_s)) / n)
    } else {
        Vector3::zeros()
    };
    let mut da = a_want - *a;
    let dn = da.norm();
    let dj = j_max * dt_s;
    if dn > dj {
        da *= dj / dn;
    }
    *a += da;
    let an = a.norm();
    if an > a_max {
        *a *= a_max / an;
    }
    *v += *a * dt_s;
}

/// Feed-forward fades out between these position errors, m.
const FF_FADE_M: (f64, f64) = (0.004, 0.012);
/// … and orientation errors, rad.
const FF_FADE_RAD: (f64, f64) = (0.05, 0.15);
/// Feed-forward is gone once the reference is this far ahead of the target along it, m.
const FF_AHEAD_M: f64 = 0.002;
/// … rad.
const FF_AHEAD_RAD: f64 = 0.02;

/// Weight of the feed-forward `v_ff` given the error `e` to the (unextrapolated) filtered
/// target: `(1 − smoothstep((‖e‖ − lo)/(hi − lo))) · clamp(1 − ahead/ahead_max, 0, 1)` with
/// `ahead = −e·v̂_ff` (how far the reference already is past the target along `v_ff`).
#[inline]
fn ff_weight(e: &Vector3<f64>, v_ff: &Vector3<f64>, fade: (f64, f64), ahead_max: f64) -> f64 {
    let g_err = 1.0 - smoothstep((e.norm() - fade.0) / (fade.1 - fade.0));
    let vn = v_ff.norm();
    let g_ahead = if vn > 0.0 {
        (1.0 + e.dot(v_ff) / (vn * ahead_max)).clamp(0.0, 1.0)
    } else {
        1.0
    };
    g_err * g_ahead
}

/// `smoothstep` on `[0, 1]`.
#[inline]
fn smoothstep(x: f64) -> f64 {
    let t = x.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// `ê · max(0, ‖e‖ − radius)`.
#[inline]
fn shrink(e: &Vector3<f64>, radius: f64) -> (Vector3<f64>, f64) {
    let n = e.norm();
    if n <= radius || n == 0.0 {
        (Vector3::zeros(), 0.0)
    } else {
        (e * ((n - radius) / n), n - radius)
    }
}

/// The smooth filter. See the module documentation.
#[derive(Debug, Clone)]
pub struct SmoothFilter {
    cfg: SmoothConfig,
    // Target conditioning.
    euro_p: OneEuro3,
    euro_r: OneEuroRot,
    raw_last: Option<Isometry3<f64>>,
    glitch_pose: Option<(Isometry3<f64>, u64)>,
    last_sample_t_ns: Option<u64>,
    /// The stamp of the last sample received, gated or not (the gate's spacing).
    gate_t_ns: Option<u64>,
    target: Option<Isometry3<f64>>,
    v_ff: Vector3<f64>,
    w_ff: Vector3<f64>,
    /// The tremor notches on the position and orientation samples (before the One Euro).
    notch_p: TremorNotch,
    notch_r: TremorNotch,
    /// The One Euro's ramp lag `1/(2π f_c)` at the last sample's cut-off (position, rotation), s.
    euro_lag_s: (f64, f64),
    cycles_since_sample: u32,
    active: bool,
    // Reference (OTG) state.
    p: Vector3<f64>,
    v: Vector3<f64>,
    a: Vector3<f64>,
    q: UnitQuaternion<f64>,
    w: Vector3<f64>,
    alpha: Vector3<f64>,
    saturated: bool,
    glitches: u64,
}

impl SmoothFilter {
    /// A filter at rest at the identity (call [`MotionFilter::begin`] before use).
    pub fn new(cfg: &SmoothConfig) -> SmoothFilter {
        SmoothFilter {
            cfg: cfg.clone(),
            euro_p: OneEuro3::default(),
            euro_r: OneEuroRot::default(),
            raw_last: None,
            glitch_pose: None,
            last_sample_t_ns: None,
            gate_t_ns: None,
            target: None,
            v_ff: Vector3::zeros(),
            w_ff: Vector3::zeros(),
            notch_p: TremorNotch::default(),
            notch_r: TremorNotch::default(),
            euro_lag_s: (0.0, 0.0),
            cycles_since_sample: 0,
            active: false,
            p: Vector3::zeros(),
            v: Vector3::zeros(),
            a: Vector3::zeros(),
            q: UnitQuaternion::identity(),
            w: Vector3::zeros(),
            alpha: Vector3::zeros(),
            saturated: false,
            glitches: 0,
        }
    }

    /// Samples held back by the glitch gate since construction.
    pub fn glitches(&self) -> u64 {
        self.glitches
    }

    /// The filtered (One Euro) target, if any.
    pub fn filtered_target(&self) -> Option<Isometry3<f64>> {
        self.target
    }

    /// The glitch gate: `true` if `raw` may pass.
    fn gate(&mut self, raw: &Isometry3<f64>, te_s: f64, now_ns: u64) -> bool {
        let Some(last) = self.raw_last else {
            return true;
        };
        let far = |a: &Isometry3<f64>, b: &Isometry3<f64>| {
            let dp = (a.translation.vector - b.translation.vector).norm();
            let dr = a.rotation.angle_to(&b.rotation);
            dp > self.cfg.glitch_jump_m + 1.0 * te_s
                || dr > self.cfg.glitch_jump_rad + std::f64::consts::PI * te_s
        };
        if !far(raw, &last) {
            self.glitch_pose = None;
            return true;
        }
        let confirm_ns = (self.cfg.glitch_confirm_s * 1e9) as u64;
        match self.glitch_pose {
            Some((g, since)) if !far(raw, &g) => {
                if now_ns.saturating_sub(since) >= confirm_ns {
                    self.glitch_pose = None;
                    true
                } else {
                    self.glitch_pose = Some((*raw, since));
                    self.glitches += 1;
                    false
                }
            }
            _ => {
                self.glitch_pose = Some((*raw, now_ns));
                self.glitches += 1;
                confirm_ns == 0
            }
        }
    }
}

impl MotionFilter for SmoothFilter {
    fn begin(&mut self, commanded: &Isometry3<f64>, twist_per_s: &Vector6<f64>) {
        let cfg = self.cfg.clone();
        *self = SmoothFilter::new(&cfg);
        self.resync(commanded, twist_per_s);
    }

    fn on_target(
        &mut self,
        target: &Isometry3<f64>,
        sample_t_ns: u64,
        now_ns: u64,
        ctx: &FilterCtx<'_>,
    ) {
        let fallback_s = (f64::from(self.cycles_since_sample.max(1)) * ctx.dt_s).clamp(1e-3, 0.1);
        let te_s = match self.last_sample_t_ns {
            Some(prev) if sample_t_ns > prev => {
                ((sample_t_ns - prev) as f64 * 1e-9).clamp(1e-3, 0.1)
            }
            _ => fallback_s,
        };
        // The gate allows the hand's motion over one sample spacing, from the previous sample
        // received: measured from the last *accepted* one, its allowance grew with every
        // glitch sample it held back, so a glitch's second frame passed (a 25 mm, two-frame
        // glitch reached the arm in a fixtures eval).
        let gate_te_s = match self.gate_t_ns {
            Some(prev) if sample_t_ns > prev => {
                ((sample_t_ns - prev) as f64 * 1e-9).clamp(1e-3, 0.1)
            }
            _ => te_s,
        };
        self.gate_t_ns = Some(sample_t_ns);
        if !self.gate(target, gate_te_s, now_ns) {
            return;
        }
        let prev_raw = self.raw_last.replace(*target);
        self.last_sample_t_ns = Some(sample_t_ns);
        let c = &self.cfg;
        // Tremor notch (stage 1a), on the samples' rates of change since the previous one.
        let (v_raw, w_raw) = match prev_raw {
            Some(prev) => (
                (target.translation.vector - prev.translation.vector) / te_s,
                quat_to_rotvec(&(target.rotation * prev.rotation.inverse())) / te_s,
            ),
            None => (Vector3::zeros(), Vector3::zeros()),
        };
        let (hz, qf) = (c.tremor_notch_hz, c.tremor_notch_q);
        let p_in = target.translation.vector - self.notch_p.band(&v_raw, te_s, hz, qf);
        let q_in = rotvec_to_quat(&-self.notch_r.band(&w_raw, te_s, hz, qf)) * target.rotation;
        let p = self.euro_p.update(
            &p_in,
            te_s,
            c.euro_mincutoff_pos_hz,
            c.euro_beta_pos_s_per_m,
            c.euro_dcutoff_hz,
        );
        let q = self.euro_r.update(
            &q_in,
            te_s,
            c.euro_mincutoff_rot_hz,
            c.euro_beta_rot_s_per_rad,
            c.euro_dcutoff_hz,
        );
        if let Some(prev) = self.target {
            let a = euro_alpha(c.ff_cutoff_hz, te_s);
            let v = (p - prev.translation.vector) / te_s;
            let w = quat_to_rotvec(&(q * prev.rotation.inverse())) / te_s;
            self.v_ff += (v - self.v_ff) * a;
            self.w_ff += (w - self.w_ff) * a;
        }
        self.target = Some(Isometry3::from_parts(Translation3::from(p), q));
        self.euro_lag_s = (
            euro_lag(self.euro_p.cutoff_hz()),
            euro_lag(self.euro_r.cutoff_hz()),
        );
        self.cycles_since_sample = 0;
    }

    fn update(&mut self, ctx: &FilterCtx<'_>) -> Isometry3<f64> {
        let c = &self.cfg;
        let dt = ctx.dt_s;
        self.cycles_since_sample = self.cycles_since_sample.saturating_add(1);
        let (mut v_des, mut w_des) = (Vector3::zeros(), Vector3::zeros());
        if let Some(t) = &self.target {
            let t_ex = (f64::from(self.cycles_since_sample) * dt).min(c.extrapolate_max_s);
            let lead = |lag_s: f64| (c.euro_lag_comp * lag_s).min(c.euro_lag_comp_max_s);
            let tgt_p = t.translation.vector + self.v_ff * (t_ex + lead(self.euro_lag_s.0));
            let tgt_q =
                rotvec_to_quat(&(self.w_ff * (t_ex + lead(self.euro_lag_s.1)))) * t.rotation;
            let e_p = tgt_p - self.p;
            let e_r = quat_to_rotvec(&(tgt_q * self.q.inverse()));
            let still =
                self.v_ff.norm() < c.still_speed_m_s && self.w_ff.norm() < c.still_speed_rad_s;
            if !self.active && (e_p.norm() > c.deadband_on_m || e_r.norm() > c.deadband_on_rad) {
                self.active = true;
            } else if self.active
                && still
                && e_p.norm() <= c.deadband_off_m
                && e_r.norm() <= c.deadband_off_rad
            {
                self.active = false;
            }
            let (rp, rr) = if self.active {
                (c.deadband_off_m, c.deadband_off_rad)
            } else {
                (c.deadband_on_m, c.deadband_on_rad)
            };
            let (sp, np) = shrink(&e_p, rp);
            let (sr, nr) = shrink(&e_r, rr);
            let gain = |k: f64, acc: f64, n: f64| {
                if n > 0.0 {
                    (k * n).min((acc * n).sqrt()) / n
                } else {
                    0.0
                }
            };
            // Feed-forward weight: fades in above the still speed, fades out when the error is
            // large (a step or a catch-up: the proportional law alone cannot overshoot) and when
            // the reference is already ahead of the filtered target along the feed-forward.
            let e_p0 = t.translation.vector - self.p;
            let e_r0 = quat_to_rotvec(&(t.rotation * self.q.inverse()));
            let gp = smoothstep(self.v_ff.norm() / c.still_speed_m_s - 1.0)
                * ff_weight(&e_p0, &self.v_ff, FF_FADE_M, FF_AHEAD_M);
            let gr = smoothstep(self.w_ff.norm() / c.still_speed_rad_s - 1.0)
                * ff_weight(&e_r0, &self.w_ff, FF_FADE_RAD, FF_AHEAD_RAD);
            v_des = self.v_ff * gp + sp * gain(c.k_pos_per_s, c.a_max_m_s2, np);
            w_des = self.w_ff * gr + sr * gain(c.k_rot_per_s, c.alpha_max_rad_s2, nr);
        }
        // Saturate to the (latency-scaled) Cartesian limits.
        let scale = ctx.speed_scale.clamp(0.0, 1.0);
        let vmax = c.v_max_m_s * scale;
        let wmax = c.w_max_rad_s * scale;
        let mut sat = false;
        if v_des.norm() > vmax {
            v_des *= vmax / v_des.norm();
            sat = true;
        }
        if w_des.norm() > wmax {
            w_des *= wmax / w_des.norm();
            sat = true;
        }
        // Configuration-aware limit along the commanded direction.
        let twist = Vector6::new(v_des.x, v_des.y, v_des.z, w_des.x, w_des.y, w_des.z);
        if twist.norm() > 0.0 {
            let qd = dls_solve(ctx.jacobian, &twist, ctx.damping);
            let mut k: f64 = 1.0;
            for i in 0..6 {
                let lim = c.joint_speed_frac * ctx.max_vel_rad_s[i];
                if qd[i].abs() > lim {
                    k = k.min(lim / qd[i].abs());
                }
            }
            if k < 1.0 {
                v_des *= k;
                w_des *= k;
                sat = true;
            }
        }
        self.saturated = sat;
        // Jerk-limited OTG.
        track_velocity(
            &mut self.v,
            &mut self.a,
            &v_des,
            c.a_max_m_s2,
            c.j_max_m_s3,
            dt,
        );
        track_velocity(
            &mut self.w,
            &mut self.alpha,
            &w_des,
            c.alpha_max_rad_s2,
            c.j_rot_max_rad_s3,
            dt,
        );
        self.p += self.v * dt;
        self.q = rotvec_to_quat(&(self.w * dt)) * self.q;
        // Servo-lag lead (stage 8): send `p + L·v`, `exp(L_r·ω)·q`.
        Isometry3::from_parts(
            Translation3::from(self.p + self.v * c.servo_lag_pos_s),
            rotvec_to_quat(&(self.w * c.servo_lag_rot_s)) * self.q,
        )
    }

    fn resync(&mut self, sent: &Isometry3<f64>, twist_per_s: &Vector6<f64>) {
        let v = Vector3::new(twist_per_s[0], twist_per_s[1], twist_per_s[2]);
        let w = Vector3::new(twist_per_s[3], twist_per_s[4], twist_per_s[5]);
        // The pose sent includes the lead; the reference is behind it by `L·v`.
        self.p = sent.translation.vector - v * self.cfg.servo_lag_pos_s;
        self.q = rotvec_to_quat(&(-w * self.cfg.servo_lag_rot_s)) * sent.rotation;
        // Keep the acceleration only if the velocity is continuous (a clamp that barely changed
        // the command); otherwise restart the acceleration from zero.
        if (v - self.v).norm() > 1e-3 {
            self.a = Vector3::zeros();
        }
        if (w - self.w).norm() > 1e-2 {
            self.alpha = Vector3::zeros();
        }
        self.v = v;
        self.w = w;
    }

    fn saturated(&self) -> bool {
        self.saturated
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `x(t)` through the notch with the sample spacing alternating 10.5 / 14 ms (≈ 82 Hz,
    /// as irregular as stamps get); returns `(t, x, y)`.
    fn run(
        seconds: f64,
        x: impl Fn(f64) -> Vector3<f64>,
    ) -> Vec<(f64, Vector3<f64>, Vector3<f64>)> {
        let mut n = TremorNotch::default();
        let (mut t, mut prev, mut out) = (0.0, x(0.0), Vec::new());
        let mut k = 0;
        while t < seconds {
            let te = if k % 2 == 0 { 0.0105 } else { 0.014 };
            t += te;
            k += 1;
            let xi = x(t);
            let y = xi - n.band(&((xi - prev) / te), te, 10.0, 0.8);
            prev = xi;
            out.push((t, xi, y));
        }
        out
    }

    #[test]
    fn the_notch_takes_out_tremor_and_keeps_slow_motion() {
        let sine = |f: f64| {
            move |t: f64| {
                Vector3::new(0.5, -0.2, 0.3)
                    + Vector3::x() * (0.001 * (std::f64::consts::TAU * f * t).sin())
            }
        };
        let amplitude = |f: f64| {
            run(4.0, sine(f))
                .iter()
                .filter(|(t, ..)| *t > 2.0)
                .map(|(_, _, y)| (y.x - 0.5).abs())
                .fold(0.0, f64::max)
        };
        // 9–11 Hz (the tremor band of the eval's hands) at most a quarter, 10 Hz a tenth.
        assert!(amplitude(10.0) < 0.1e-3, "{}", amplitude(10.0));
        for f in [9.0, 11.0] {
            assert!(amplitude(f) < 0.25e-3, "{f} Hz: {}", amplitude(f));
        }
        // Voluntary motion (1 Hz) passes within 5 %.
        assert!(
            (amplitude(1.0) - 1e-3).abs() < 0.05e-3,
            "{}",
            amplitude(1.0)
        );
    }

    #[test]
    fn the_notch_never_offsets_a_pose_far_from_the_origin_when_the_spacing_changes() {
        // A pose half a metre out, still, then a 6 mm/s ramp: a notch run on the position
        // itself with per-sample coefficients was off by ≈ 10 mm here (the state carries the
        // position); on the rate it is off by the ramp's delay `v/(Q ω₀)` and nothing else.
        let x0 = Vector3::new(0.5, -0.2, 0.3);
        let still = run(1.0, |_| x0);
        assert!(still.iter().all(|(_, x, y)| (x - y).norm() < 1e-12));
        let v = 0.006;
        let ramp = run(3.0, |t| x0 + Vector3::z() * (v * t));
        let delay_s = 1.0 / (0.8 * std::f64::consts::TAU * 10.0);
        for (t, x, y) in ramp.iter().filter(|(t, ..)| *t > 1.0) {
            let lag = x.z - y.z;
            assert!((lag - v * delay_s).abs() < 0.02e-3, "t {t}: lag {lag} m");
            assert!((x.xy() - y.xy()).norm() < 1e-12);
        }
    }

    #[test]
    fn the_notch_is_off_at_a_centre_of_zero() {
        let mut n = TremorNotch::default();
        let r = Vector3::new(0.1, 0.0, 0.0);
        assert!(n.band(&r, 0.011, 10.0, 0.8).norm() > 0.0);
        assert_eq!(n.band(&r, 0.011, 0.0, 0.8), Vector3::zeros());
        assert_eq!(n, TremorNotch::default());
    }
}
