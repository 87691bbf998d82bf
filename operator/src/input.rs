//! VR input → [`DeltaCommand`]: clutch, epochs, re-centre, frame calibration and motion scale.
//!
//! Pure, with the time ([`Now`]) injected. Forward on arrival (docs/CONTRACT.md §7): a pose
//! sample of the current mode, or an input that changes the clutch, becomes a command at once
//! ([`InputMapper::on_arrival`]); its `t_ns` is the sample's header stamp when that stamp is
//! usable on this machine's clock (not in the future, at most [`STAMP_MAX_AGE_NS`] old, later
//! than the previous command's), else the arrival time. When input stalls, the keep-alive timer
//! ([`InputMapper::keep_alive`]) re-sends the last delta with a new `seq` and `t_ns` = send time
//! once `keepalive_ns` has passed without a command, so the site's watchdog sees a steady
//! stream; once the pose is `stale_ns` (250 ms) old that stops and the mapper clutches out.
//! [`InputMapper::tick`] emits unconditionally (a synthetic source sampled on a timer: each tick
//! is an arrival). While the clutch is in and the pose stream is fresh, each command is an
//! engaged one whose `delta` is the pose since clutch-in,
//! `pose_error(current, at_clutch)`, mapped from the VR frame into the robot base frame and
//! scaled. A clutch-in starts a new `epoch`; so does a re-centre (the site re-anchors on the
//! measured pose, so the robot does not move) and the return of a pose stream that went stale.
//! Clutch-out, or a stale stream, yields `release_repeats` commands with `engaged=false` and
//! then nothing. [`InputMapper::interrupt`] (the lease was lost: the site has ended the epoch) is
//! a clutch-out that holds until the clutch is released: only a fresh clutch-in engages again.
//! Without the lease ([`InputMapper::set_lease_held`]) nothing engages; an epoch begins when
//! clutch and lease are both there, from the pose of that moment, so a hand that moved while
//! another operator drove never lands on the arm as one big first delta.
//!
//! Two input modes (docs/CONTRACT.md §7): `target_pose` (the paper's virtual end-effector copy,
//! published in the base frame, plus engage / gripper topics) and `controller` (the raw
//! controller pose plus a `sensor_msgs/Joy` with a button map: grip = clutch, trigger =
//! gripper, menu = re-centre).

use nalgebra::{Isometry3, Matrix3, Rotation3, Vector3};
use teleop_protocol::messages::{CmdStamps, Delta, DeltaCommand};
use teleop_protocol::pose::pose_error;
use teleop_protocol::validate::{MAX_DELTA_P_M, MAX_DELTA_R_RAD};

use crate::rosbridge::Inbound;

/// Where the pose comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputMode {
    /// `/teleop/target_pose` + `/teleop/engage` + `/teleop/gripper`.
    #[default]
    TargetPose,
    /// `/vr/controller_pose` + `/vr/joy`.
    Controller,
}

/// One signed axis of the VR frame (`x`, `-y`, …).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignedAxis {
    /// 0, 1 or 2.
    pub index: usize,
    /// +1 or −1.
    pub sign: f64,
}

/// Why an axis map is unusable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameMapError {
    /// An entry is not one of `x y z -x -y -z`.
    #[error("axis {0:?} is not one of x, y, z, -x, -y, -z")]
    BadAxis(String),
    /// The entries do not use each VR axis exactly once.
    #[error("axis map {0:?} must use each of x, y, z exactly once")]
    NotPermutation(Vec<String>),
}

impl std::str::FromStr for SignedAxis {
    type Err = FrameMapError;
    fn from_str(s: &str) -> Result<Self, FrameMapError> {
        let t = s.trim();
        let (sign, name) = match t.strip_prefix('-') {
            Some(rest) => (-1.0, rest),
            None => (1.0, t.strip_prefix('+').unwrap_or(t)),
        };
        let index = match name {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => return Err(FrameMapError::BadAxis(s.to_owned())),
        };
        Ok(Self { index, sign })
    }
}

/// The linear map from the VR frame to the robot base frame: a signed axis permutation
/// (possibly a reflection, for left-handed VR frames) followed by a rotation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMap {
    m: Matrix3<f64>,
    det: f64,
}

impl Default for FrameMap {
    fn default() -> Self {
        Self {
            m: Matrix3::identity(),
            det: 1.0,
        }
    }
}

impl FrameMap {
    /// `axes[i]` is the VR axis that feeds base axis i (e.g. `["z", "-x", "y"]` for raw Unity
    /// coordinates); `rpy_rad` is a further rotation (roll, pitch, yaw about the base axes),
    /// e.g. the operator's heading relative to the robot.
    pub fn new(axes: &[String; 3], rpy_rad: [f64; 3]) -> Result<Self, FrameMapError> {
        let parsed: Vec<SignedAxis> = axes.iter().map(|a| a.parse()).collect::<Result<_, _>>()?;
        let mut used = [false; 3];
        let mut p = Matrix3::zeros();
        for (row, a) in parsed.iter().enumerate() {
            if used[a.index] {
                return Err(FrameMapError::NotPermutation(axes.to_vec()));
            }
            used[a.index] = true;
            p[(row, a.index)] = a.sign;
        }
        let r = Rotation3::from_euler_angles(rpy_rad[0], rpy_rad[1], rpy_rad[2]);
        let m = r.matrix() * p;
        let det = if p.determinant() < 0.0 { -1.0 } else { 1.0 };
        Ok(Self { m, det })
    }

    /// Maps a VR-frame delta into the base frame. Positions map as vectors; rotation vectors are
    /// pseudovectors, so a reflection flips them.
    pub fn map(&self, d: &Delta) -> Delta {
        let p = self.m * Vector3::from(d.p);
        let r = self.m * Vector3::from(d.r) * self.det;
        Delta {
            p: p.into(),
            r: r.into(),
        }
    }
}

/// Controller button and axis assignments for `sensor_msgs/Joy`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ButtonMap {
    /// Button index of the clutch (grip).
    pub clutch: usize,
    /// `true`: each press toggles the clutch; `false` (default): hold to engage (dead-man).
    pub clutch_toggle: bool,
    /// Button index of re-centre (menu).
    pub recentre: usize,
    /// Axis index of the gripper (trigger).
    pub trigger_axis: usize,
    /// Trigger values mapped to gripper 0 and 1.
    pub trigger_range: [f64; 2],
}

impl Default for ButtonMap {
    fn default() -> Self {
        Self {
            clutch: 0,
            clutch_toggle: false,
            recentre: 1,
            trigger_axis: 0,
            trigger_range: [0.0, 1.0],
        }
    }
}

/// Settings of the mapper (validated; see `config`).
#[derive(Debug, Clone, PartialEq)]
pub struct InputSettings {
    /// Pose source.
    pub mode: InputMode,
    /// VR frame → base frame.
    pub frame: FrameMap,
    /// Translation scale (robot metres per hand metre).
    pub scale: f64,
    /// Rotation scale.
    pub rotation_scale: f64,
    /// Controller buttons.
    pub buttons: ButtonMap,
    /// A pose older than this (monotonic) counts as lost tracking, ns.
    pub stale_ns: u64,
    /// `engaged=false` commands sent after clutch-out.
    pub release_repeats: u32,
    /// Keep-alive: with no command for this long while engaged, re-send the last delta, ns.
    pub keepalive_ns: u64,
}

impl Default for InputSettings {
    fn default() -> Self {
        Self {
            mode: InputMode::TargetPose,
            frame: FrameMap::default(),
            scale: 1.0,
            rotation_scale: 1.0,
            buttons: ButtonMap::default(),
            stale_ns: 250_000_000,
            release_repeats: 5,
            keepalive_ns: 20_000_000,
        }
    }
}

/// A header stamp older than this at arrival is not on this machine's clock (or the sample
/// waited): the arrival time is used instead, ns.
pub const STAMP_MAX_AGE_NS: u64 = 100_000_000;
/// A header stamp up to this far in the future still counts (clock read order), ns.
pub const STAMP_MAX_FUTURE_NS: u64 = 1_000_000;

/// Injected time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Now {
    /// Monotonic time, ns (any origin); used for staleness.
    pub mono_ns: u64,
    /// Wall clock, ns since the Unix epoch; used for `t_ns`.
    pub unix_ns: u64,
}

/// The clutch state machine. See the module docs.
#[derive(Debug, Clone)]
pub struct InputMapper {
    op: String,
    cfg: InputSettings,
    seq: u64,
    epoch: u64,
    clutch_requested: bool,
    /// Clutched out by [`InputMapper::interrupt`]; cleared once the clutch is released.
    latched_out: bool,
    /// Whether the lease is held (true unless told otherwise).
    lease_held: bool,
    /// Pose at clutch-in of the current epoch, while engaged commands flow.
    at_clutch: Option<Isometry3<f64>>,
    recentre_pending: bool,
    pose: Option<(Isometry3<f64>, u64)>,
    gripper: Option<f64>,
    last_delta: Delta,
    release_left: u32,
    prev_buttons: Vec<bool>,
    bad_poses: u64,
    /// Monotonic time of the last command emitted (the keep-alive's reference).
    last_emit_mono_ns: Option<u64>,
    /// `t_ns` of the last command emitted (a usable stamp must be later).
    last_t_ns: u64,
    /// Header stamps that were not usable (the arrival time was used).
    unusable_stamps: u64,
    /// Keep-alive commands sent.
    keepalives: u64,
}

impl InputMapper {
    /// A mapper for operator `op`.
    pub fn new(op: impl Into<String>, cfg: InputSettings) -> Self {
        Self {
            op: op.into(),
            cfg,
            seq: 0,
            epoch: 0,
            clutch_requested: false,
            latched_out: false,
            lease_held: true,
            at_clutch: None,
            recentre_pending: false,
            pose: None,
            gripper: None,
            last_delta: Delta::default(),
            release_left: 0,
            prev_buttons: Vec::new(),
            bad_poses: 0,
            last_emit_mono_ns: None,
            last_t_ns: 0,
            unusable_stamps: 0,
            keepalives: 0,
        }
    }

    /// The current clutch epoch (0 before the first clutch-in).
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Whether engaged commands are flowing.
    pub fn engaged(&self) -> bool {
        self.at_clutch.is_some()
    }

    /// Whether the clutch is requested (it may not be engaged yet, e.g. without a pose).
    pub fn clutch_requested(&self) -> bool {
        self.clutch_requested
    }

    /// A new pose sample (VR frame), received at monotonic time `mono_ns`.
    pub fn set_pose(&mut self, pose: Isometry3<f64>, mono_ns: u64) {
        self.pose = Some((pose, mono_ns));
    }

    /// Clutch in or out.
    pub fn set_clutch(&mut self, on: bool) {
        self.clutch_requested = on;
        self.latched_out &= on;
    }

    /// Whether the site's lease is held. Without it no epoch engages (the site would refuse the
    /// commands anyway); with it, a requested clutch engages a new epoch from the current pose.
    pub fn set_lease_held(&mut self, held: bool) {
        self.lease_held = held;
    }

    /// Ends the current epoch from outside (the lease was lost, so the site has held): clutch
    /// out now, and stay out while the clutch stays requested. A toggle clutch is toggled off.
    pub fn interrupt(&mut self) {
        self.latched_out = self.clutch_requested && !self.cfg.buttons.clutch_toggle;
        if self.cfg.buttons.clutch_toggle {
            self.clutch_requested = false;
        }
        // Out now, not at the next command: with forward on arrival the keep-alive may emit
        // nothing for a while, and `engaged()` must not report the ended epoch meanwhile (the
        // run loop clears the status's `clutch_out` while engaged).
        self.at_clutch = None;
        self.recentre_pending = false;
    }

    /// Gripper 0 open … 1 closed (clamped; non-finite ignored).
    pub fn set_gripper(&mut self, g: f64) {
        if g.is_finite() {
            self.gripper = Some(g.clamp(0.0, 1.0));
        }
    }

    /// Re-centre: while engaged, start a new epoch from the current pose (the robot stays).
    pub fn recentre(&mut self) {
        if self.at_clutch.is_some() {
            self.recentre_pending = true;
        }
    }

    /// A controller state: clutch, re-centre and trigger through the button map.
    pub fn set_joy(&mut self, axes: &[f64], buttons: &[i64]) {
        let b = self.cfg.buttons;
        let pressed: Vec<bool> = buttons.iter().map(|&x| x != 0).collect();
        let was = |i: usize| self.prev_buttons.get(i).copied().unwrap_or(false);
        let is = |i: usize| pressed.get(i).copied().unwrap_or(false);
        if b.clutch_toggle {
            if is(b.clutch) && !was(b.clutch) {
                self.clutch_requested = !self.clutch_requested;
            }
        } else {
            self.clutch_requested = is(b.clutch);
        }
        self.latched_out &= self.clutch_requested;
        if is(b.recentre) && !was(b.recentre) {
            self.recentre();
        }
        if let Some(&t) = axes.get(b.trigger_axis) {
            let [lo, hi] = b.trigger_range;
            let span = hi - lo;
            if span.abs() > f64::EPSILON {
                self.set_gripper((t - lo) / span);
            }
        }
        self.prev_buttons = pressed;
    }

    /// Feeds a rosbridge input; the pose topic of the other mode is ignored.
    pub fn on_inbound(&mut self, input: &Inbound, mono_ns: u64) {
        match (input, self.cfg.mode) {
            (Inbound::TargetPose { pose, .. }, InputMode::TargetPose)
            | (Inbound::ControllerPose { pose, .. }, InputMode::Controller) => {
                self.set_pose(*pose, mono_ns);
            }
            (Inbound::Engage(on), _) => self.set_clutch(*on),
            (Inbound::Gripper(g), _) => self.set_gripper(*g),
            (Inbound::Joy { axes, buttons }, InputMode::Controller) => self.set_joy(axes, buttons),
            _ => {}
        }
    }

    /// A client input arriving at `now`: applied (as [`InputMapper::on_inbound`]), and
    /// forwarded at once when it is a pose sample of the current mode or changes the clutch.
    /// A pose's `t_ns` is its header stamp when usable (module docs), else `now.unix_ns`.
    pub fn on_arrival(&mut self, input: &Inbound, now: Now) -> Option<DeltaCommand> {
        let clutch_before = (
            self.clutch_requested,
            self.latched_out,
            self.recentre_pending,
        );
        self.on_inbound(input, now.mono_ns);
        let stamp = match (input, self.cfg.mode) {
            (Inbound::TargetPose { stamp_ns, .. }, InputMode::TargetPose)
            | (Inbound::ControllerPose { stamp_ns, .. }, InputMode::Controller) => Some(*stamp_ns),
            _ => None,
        };
        match stamp {
            Some(s) => {
                let t_ns = self.sample_time_ns(s, now.unix_ns);
                self.emit(now, t_ns)
            }
            None if clutch_before
                != (
                    self.clutch_requested,
                    self.latched_out,
                    self.recentre_pending,
                ) =>
            {
                self.emit(now, now.unix_ns)
            }
            None => None,
        }
    }

    /// The keep-alive timer (call it at least every `keepalive_ns`): while engaged, the last
    /// delta again once `keepalive_ns` passed without a command (`t_ns` = send time), until the
    /// pose is `stale_ns` old (then clutch-out); otherwise whatever is due (release repeats, an
    /// epoch that may begin now the lease is held).
    pub fn keep_alive(&mut self, now: Now) -> Option<DeltaCommand> {
        let due = self
            .last_emit_mono_ns
            .is_none_or(|t| now.mono_ns.saturating_sub(t) >= self.cfg.keepalive_ns);
        // A stale pose clutches out at once, due or not.
        let stale = self
            .pose
            .is_none_or(|(_, t)| now.mono_ns.saturating_sub(t) > self.cfg.stale_ns);
        if self.at_clutch.is_some() && !due && !stale {
            return None;
        }
        let was_engaged = self.at_clutch.is_some();
        let c = self.emit(now, now.unix_ns);
        if was_engaged && c.as_ref().is_some_and(|c| c.engaged) {
            self.keepalives += 1;
        }
        c
    }

    /// One unconditional tick (a source sampled on a timer): the command to publish now, if any.
    pub fn tick(&mut self, now: Now) -> Option<DeltaCommand> {
        self.emit(now, now.unix_ns)
    }

    /// `t_ns` of a sample with header `stamp` arriving at wall time `rx_ns`.
    fn sample_time_ns(&mut self, stamp: Option<u64>, rx_ns: u64) -> u64 {
        match stamp {
            Some(s)
                if s <= rx_ns.saturating_add(STAMP_MAX_FUTURE_NS)
                    && rx_ns.saturating_sub(s) <= STAMP_MAX_AGE_NS
                    && s > self.last_t_ns =>
            {
                s
            }
            Some(_) => {
                self.unusable_stamps += 1;
                rx_ns
            }
            None => rx_ns,
        }
    }

    /// Header stamps that could not be used (the arrival time was sent instead).
    pub fn unusable_stamps(&self) -> u64 {
        self.unusable_stamps
    }

    /// Keep-alive commands sent (engaged re-sends of the last delta).
    pub fn keepalives(&self) -> u64 {
        self.keepalives
    }

    /// The command to publish now (`t_ns` the sample time), if any.
    fn emit(&mut self, now: Now, t_ns: u64) -> Option<DeltaCommand> {
        let c = self.decide(now, t_ns);
        if let Some(c) = &c {
            self.last_emit_mono_ns = Some(now.mono_ns);
            self.last_t_ns = c.t_ns;
        }
        c
    }

    fn decide(&mut self, now: Now, t_ns: u64) -> Option<DeltaCommand> {
        let fresh = self
            .pose
            .filter(|(_, t)| now.mono_ns.saturating_sub(*t) <= self.cfg.stale_ns)
            .map(|(p, _)| p);
        self.latched_out &= self.clutch_requested;
        let may_engage = self.clutch_requested && !self.latched_out && self.lease_held;
        if let (true, Some(pose)) = (may_engage, fresh) {
            if self.at_clutch.is_none() || self.recentre_pending {
                self.epoch += 1;
                self.at_clutch = Some(pose);
                self.recentre_pending = false;
            }
            let at = self.at_clutch.unwrap_or(pose);
            // A pose so far out that the delta is not a number is lost tracking for this tick:
            // keep the last valid delta (the arm stays; zero would send it back to the anchor).
            let delta = match self.scaled(&pose_error(&pose, &at)) {
                Some(d) => d,
                None => {
                    self.bad_poses += 1;
                    self.last_delta
                }
            };
            self.last_delta = delta;
            self.release_left = self.cfg.release_repeats;
            return Some(self.command(now, t_ns, true, delta));
        }
        self.at_clutch = None;
        self.recentre_pending = false;
        if self.release_left > 0 {
            self.release_left -= 1;
            let d = self.last_delta;
            return Some(self.command(now, now.unix_ns, false, d));
        }
        None
    }

    /// Ends the session: clutch out; the next `release_repeats` ticks send `engaged=false`.
    pub fn release(&mut self) {
        self.clutch_requested = false;
    }

    /// The delta in the base frame, scaled and capped; `None` if it is not finite (then
    /// neither the delta nor its norm can be trusted: capping an infinite norm gives zero).
    fn scaled(&self, d: &Delta) -> Option<Delta> {
        let m = self.cfg.frame.map(d);
        let mut p = Vector3::from(m.p) * self.cfg.scale;
        let mut r = Vector3::from(m.r) * self.cfg.rotation_scale;
        let (np, nr) = (p.norm(), r.norm());
        if !(np.is_finite() && nr.is_finite()) {
            return None;
        }
        // Keep the command valid (docs/CONTRACT.md §5): the site refuses larger deltas outright.
        if np > MAX_DELTA_P_M {
            p *= MAX_DELTA_P_M / np;
        }
        if nr > MAX_DELTA_R_RAD {
            r *= MAX_DELTA_R_RAD / nr;
        }
        Some(Delta {
            p: p.into(),
            r: r.into(),
        })
    }

    /// Engaged ticks whose pose gave no finite delta (each kept the last valid delta).
    pub fn bad_poses(&self) -> u64 {
        self.bad_poses
    }

    fn command(&mut self, now: Now, t_ns: u64, engaged: bool, delta: Delta) -> DeltaCommand {
        self.seq += 1;
        DeltaCommand {
            op: self.op.clone(),
            seq: self.seq,
            // Never before the previous command's (a stamp is only used when later).
            t_ns: t_ns.max(self.last_t_ns),
            epoch: self.epoch,
            engaged,
            delta,
            gripper: self.gripper,
            stamps: Some(CmdStamps {
                rx_ns: now.unix_ns,
                pub_ns: now.unix_ns,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use std::f64::consts::FRAC_PI_2;

    const MS: u64 = 1_000_000;

    fn at(ms: u64) -> Now {
        Now {
            mono_ns: ms * MS,
            unix_ns: 1_700_000_000_000_000_000 + ms * MS,
        }
    }

    fn at_us(us: u64) -> Now {
        Now {
            mono_ns: us * 1_000,
            unix_ns: 1_700_000_000_000_000_000 + us * 1_000,
        }
    }

    fn pose(p: [f64; 3], r: [f64; 3]) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(p[0], p[1], p[2]),
            UnitQuaternion::from_scaled_axis(Vector3::from(r)),
        )
    }

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        (Vector3::from(a) - Vector3::from(b)).norm() < 1e-9
    }

    fn target(p: [f64; 3], stamp_ns: Option<u64>) -> Inbound {
        Inbound::TargetPose {
            pose: pose(p, [0.0; 3]),
            stamp_ns,
        }
    }

    /// Forward on arrival: every pose sample becomes a command in the same call, at
    /// the arrival's injected time — with no timer tick in between — stamped with the header
    /// when usable, else with the arrival time; a clutch change goes out at once too.
    #[test]
    fn a_sample_is_published_on_arrival_with_its_usable_header_stamp() {
        let mut m = InputMapper::new("alice", InputSettings::default());
        // Arrivals at uneven times, 0.3 ms .. 7 ms apart: no 90 Hz grid.
        let mut t_us = 5_000u64;
        assert_eq!(
            m.on_arrival(&Inbound::Engage(true), at_us(t_us)),
            None,
            "no pose yet"
        );
        let mut seq = 0;
        for (k, gap_us) in [300u64, 7_000, 1_200, 4_500, 650].into_iter().enumerate() {
            t_us += gap_us;
            let now = at_us(t_us);
            // Stamped 2.5 ms before arrival on this machine's clock: usable.
            let stamp = now.unix_ns - 2_500_000;
            let c = m
                .on_arrival(
                    &target([0.1 + 0.001 * k as f64, 0.2, 0.3], Some(stamp)),
                    now,
                )
                .expect("a command for every sample");
            seq += 1;
            assert!(c.engaged);
            assert_eq!(c.seq, seq);
            assert_eq!(c.t_ns, stamp, "t_ns is the sample's header stamp");
            let st = c.stamps.expect("ledger stamps");
            assert_eq!(st.rx_ns, now.unix_ns, "received at the arrival instant");
            // The publish stamp is the mapper's time; the link re-stamps it at the put. Either
            // way the command exists at the arrival instant: 0 ≤ 1 ms after it.
            assert!(st.pub_ns >= st.rx_ns && st.pub_ns - st.rx_ns <= 1_000_000);
            assert!(close(c.delta.p, [0.001 * k as f64, 0.0, 0.0]));
        }
        // Unusable stamps fall back to the arrival time: a stamp on another clock (an hour
        // off), one in the future, none at all, and one not after the previous command's.
        let bad = [
            Some(1_000),
            Some(at_us(t_us + 10_000).unix_ns),
            None,
            Some(at_us(t_us).unix_ns - 2_500_000),
        ];
        for (k, stamp) in bad.into_iter().enumerate() {
            t_us += 1_000;
            let now = at_us(t_us);
            let c = m.on_arrival(&target([0.2, 0.2, 0.3], stamp), now).unwrap();
            assert_eq!(c.t_ns, now.unix_ns, "case {k}: arrival time");
        }
        assert_eq!(m.unusable_stamps(), 3, "None is not counted as unusable");
        // The clutch released: the first engaged=false goes out with the input itself.
        let c = m
            .on_arrival(&Inbound::Engage(false), at_us(t_us + 10))
            .unwrap();
        assert!(!c.engaged);
        // A gripper change alone is not a sample: it rides with the next command.
        assert_eq!(m.on_arrival(&Inbound::Gripper(1.0), at_us(t_us + 20)), None);
    }

    /// The keep-alive (docs/CONTRACT.md §7): through a stalled input the last delta is re-sent with
    /// a new `seq` and `t_ns` = send time at the keep-alive period; after 250 ms without a sample
    /// the mapper clutches out.
    #[test]
    fn keep_alive_resends_the_last_delta_then_clutches_out_after_250_ms() {
        let mut m = InputMapper::new("alice", InputSettings::default());
        m.on_arrival(&Inbound::Engage(true), at(0));
        let mut last = None;
        for k in 0..10u64 {
            last = m.on_arrival(
                &target([0.1 + 0.002 * k as f64, 0.2, 0.3], None),
                at(11 * k),
            );
            // The timer between samples sends nothing: a sample went out less than 20 ms ago.
            assert_eq!(m.keep_alive(at(11 * k + 5)), None);
        }
        let last = last.unwrap();
        let stall_from = 99; // the last sample arrived at 99 ms
        let mut prev = (last.seq, last.t_ns, stall_from);
        let mut sent = Vec::new();
        // The 90 Hz timer keeps ticking while the hand's stream is stalled.
        for tick in 1..40u64 {
            let t = stall_from + tick * 11;
            if let Some(c) = m.keep_alive(at(t)) {
                sent.push((t, c));
            }
        }
        let engaged: Vec<_> = sent.iter().filter(|(_, c)| c.engaged).collect();
        assert!(!engaged.is_empty());
        for (t, c) in &engaged {
            assert!(
                *t - stall_from <= 250,
                "keep-alive at {t} ms, past 250 ms of stall"
            );
            assert!(c.seq > prev.0, "new seq");
            assert_eq!(c.t_ns, at(*t).unix_ns, "t_ns is the send time");
            assert!(c.t_ns > prev.1);
            assert!(*t - prev.2 <= 20 + 11, "gap {} ms", *t - prev.2);
            assert_eq!(
                (c.delta, c.epoch),
                (last.delta, last.epoch),
                "the last delta"
            );
            prev = (c.seq, c.t_ns, *t);
        }
        assert_eq!(m.keepalives(), engaged.len() as u64);
        // Engaged through a 200 ms stall …
        assert!(engaged.iter().any(|(t, _)| *t - stall_from >= 200));
        // … and out after 250 ms: engaged=false commands follow, then nothing.
        let first_out = sent.iter().find(|(_, c)| !c.engaged).expect("clutch-out");
        assert!(
            first_out.0 - stall_from > 250 && first_out.0 - stall_from <= 250 + 11,
            "clutch-out at {} ms: {:?}",
            first_out.0 - stall_from,
            sent.iter()
                .map(|(t, c)| (t - stall_from, c.engaged))
                .collect::<Vec<_>>()
        );
        assert!(!m.engaged());
        assert!(sent.last().is_some_and(|(_, c)| !c.engaged));
        assert_eq!(m.keep_alive(at(2_000)), None);
    }

    #[test]
    fn clutch_in_out_epochs_and_release_repeats() {
        let mut m = InputMapper::new("alice", InputSettings::default());
        m.set_pose(pose([0.1, 0.2, 0.3], [0.0; 3]), 0);
        assert_eq!(m.tick(at(0)), None, "nothing while disengaged");
        m.set_clutch(true);
        let c = m.tick(at(1)).unwrap();
        assert!(c.engaged);
        assert_eq!((c.epoch, c.seq, c.op.as_str()), (1, 1, "alice"));
        assert_eq!(c.delta, Delta::default());
        m.set_pose(pose([0.15, 0.2, 0.3], [0.0, 0.0, 0.1]), 10);
        let c = m.tick(at(11)).unwrap();
        assert!(close(c.delta.p, [0.05, 0.0, 0.0]));
        assert!(close(c.delta.r, [0.0, 0.0, 0.1]));
        assert_eq!(c.t_ns, at(11).unix_ns);
        m.set_clutch(false);
        for i in 0..5 {
            let c = m.tick(at(20 + i)).unwrap();
            assert!(!c.engaged);
            assert_eq!(c.epoch, 1);
            assert!(
                close(c.delta.p, [0.05, 0.0, 0.0]),
                "release keeps the last delta"
            );
        }
        assert_eq!(m.tick(at(30)), None);
        m.set_clutch(true);
        let c = m.tick(at(31)).unwrap();
        assert_eq!(c.epoch, 2);
        assert_eq!(
            c.delta,
            Delta::default(),
            "delta restarts at the new clutch-in"
        );
        assert_eq!(c.seq, 8, "seq is strictly increasing across epochs");
    }

    #[test]
    fn interrupt_clutches_out_until_the_clutch_is_released() {
        let mut m = InputMapper::new("alice", InputSettings::default());
        m.set_pose(pose([0.1, 0.2, 0.3], [0.0; 3]), 0);
        m.set_clutch(true);
        assert!(m.tick(at(1)).unwrap().engaged);
        m.set_pose(pose([0.2, 0.2, 0.3], [0.0; 3]), 5);
        m.interrupt();
        assert!(!m.engaged(), "out at once, before the next command");
        assert!(
            m.keep_alive(at(6)).is_some_and(|c| !c.engaged),
            "the release goes out at once"
        );
        // The rest of the release repeats (5 by default, one sent above).
        for i in 0..4 {
            let c = m.tick(at(10 + i)).unwrap();
            assert!(!c.engaged, "tick {i} after the interrupt is engaged");
            assert_eq!(c.epoch, 1);
        }
        // The clutch is still held (and re-asserted): nothing engages.
        m.set_clutch(true);
        m.set_pose(pose([0.3, 0.2, 0.3], [0.0; 3]), 20);
        assert_eq!(m.tick(at(20)), None);
        assert!(!m.engaged());
        // Released and engaged again: a new epoch from the current pose.
        m.set_clutch(false);
        m.set_clutch(true);
        let c = m.tick(at(30)).unwrap();
        assert!(c.engaged);
        assert_eq!(c.epoch, 2);
        assert_eq!(c.delta, Delta::default());
    }

    #[test]
    fn an_epoch_begins_with_the_lease_from_the_pose_of_that_moment() {
        let mut m = InputMapper::new("alice", InputSettings::default());
        m.set_lease_held(false);
        m.set_clutch(true);
        for k in 0..10 {
            // The hand moves while another operator holds the lease.
            m.set_pose(pose([0.1 + 0.01 * k as f64, 0.2, 0.3], [0.0; 3]), k);
            assert_eq!(m.tick(at(k)), None, "engaged without the lease");
        }
        m.set_lease_held(true);
        let c = m.tick(at(10)).unwrap();
        assert!(c.engaged);
        assert_eq!(c.epoch, 1);
        assert_eq!(
            c.delta,
            Delta::default(),
            "the old hand motion is not a delta"
        );
        m.set_pose(pose([0.2, 0.2, 0.3], [0.0; 3]), 11);
        assert!(close(m.tick(at(11)).unwrap().delta.p, [0.01, 0.0, 0.0]));
    }

    #[test]
    fn interrupt_with_a_toggle_clutch_toggles_it_off() {
        let cfg = InputSettings {
            mode: InputMode::Controller,
            buttons: ButtonMap {
                clutch_toggle: true,
                ..ButtonMap::default()
            },
            ..InputSettings::default()
        };
        let clutch = cfg.buttons.clutch;
        let mut buttons = vec![0; clutch + 1];
        let mut m = InputMapper::new("alice", cfg);
        m.set_pose(pose([0.1, 0.2, 0.3], [0.0; 3]), 0);
        buttons[clutch] = 1;
        m.set_joy(&[], &buttons);
        assert!(m.tick(at(1)).unwrap().engaged);
        m.interrupt();
        assert!(!m.clutch_requested());
        assert!(!m.tick(at(2)).unwrap().engaged);
        // Holding the button is not a new press.
        m.set_joy(&[], &buttons);
        assert!(!m.tick(at(3)).unwrap().engaged);
        buttons[clutch] = 0;
        m.set_joy(&[], &buttons);
        buttons[clutch] = 1;
        m.set_joy(&[], &buttons);
        let c = m.tick(at(4)).unwrap();
        assert!(c.engaged);
        assert_eq!(c.epoch, 2);
    }

    #[test]
    fn a_pose_too_far_out_for_a_finite_delta_keeps_the_last_delta() {
        use teleop_protocol::Validate;
        // The fuzzer's case (fuzz/regressions/rosbridge_frame/nonfinite_delta.bin): a finite
        // tracker pose near f64::MAX; the difference overflows to ±inf, its norm to inf, and
        // capping by that norm gave [-inf, NaN, NaN].
        let mut m = InputMapper::new("alice", InputSettings::default());
        m.set_pose(pose([0.1, 0.2, 0.3], [0.0; 3]), 0);
        m.set_clutch(true);
        m.tick(at(1)).unwrap();
        m.set_pose(pose([0.12, 0.2, 0.3], [0.0; 3]), 2);
        let good = m.tick(at(2)).unwrap().delta;
        for (i, p) in [[-1e308, 1e308, 0.0], [1.7e308, -1.7e308, 1.7e308]]
            .into_iter()
            .enumerate()
        {
            m.set_pose(pose(p, [0.0; 3]), 3 + i as u64);
            let c = m.tick(at(3 + i as u64)).unwrap();
            assert!(c.engaged);
            assert_eq!(c.delta, good, "kept the last valid delta");
            assert!(c.validate().is_ok());
        }
        assert_eq!(m.bad_poses(), 2);
        // Tracking back: the delta follows again, same epoch.
        m.set_pose(pose([0.13, 0.2, 0.3], [0.0; 3]), 10);
        let c = m.tick(at(10)).unwrap();
        assert!(close(c.delta.p, [0.03, 0.0, 0.0]));
        assert_eq!(c.epoch, 1);
    }

    #[test]
    fn recentre_starts_new_epoch_at_current_pose() {
        let mut m = InputMapper::new("a", InputSettings::default());
        m.set_pose(pose([0.0; 3], [0.0; 3]), 0);
        m.set_clutch(true);
        assert_eq!(m.tick(at(0)).unwrap().epoch, 1);
        m.set_pose(pose([0.2, 0.0, 0.0], [0.0; 3]), 5);
        assert!(close(m.tick(at(5)).unwrap().delta.p, [0.2, 0.0, 0.0]));
        m.recentre();
        let c = m.tick(at(6)).unwrap();
        assert!(c.engaged);
        assert_eq!(c.epoch, 2);
        assert_eq!(c.delta, Delta::default());
        m.set_pose(pose([0.25, 0.0, 0.0], [0.0; 3]), 7);
        assert!(close(m.tick(at(7)).unwrap().delta.p, [0.05, 0.0, 0.0]));
        // Re-centre while disengaged is a no-op.
        m.set_clutch(false);
        while m.tick(at(8)).is_some() {}
        m.recentre();
        assert_eq!(m.tick(at(9)), None);
    }

    #[test]
    fn axis_map_and_scale_on_known_poses() {
        // Raw Unity coordinates (left-handed, y up): base x = unity z, base y = -unity x,
        // base z = unity y.
        let axes = ["z".to_string(), "-x".to_string(), "y".to_string()];
        let cfg = InputSettings {
            frame: FrameMap::new(&axes, [0.0; 3]).unwrap(),
            scale: 0.5,
            rotation_scale: 2.0,
            ..InputSettings::default()
        };
        let mut m = InputMapper::new("a", cfg);
        m.set_pose(pose([0.0; 3], [0.0; 3]), 0);
        m.set_clutch(true);
        m.tick(at(0));
        // Hand moves 0.2 m along Unity z (forward) and 0.1 along Unity x (right).
        m.set_pose(pose([0.1, 0.0, 0.2], [0.0; 3]), 1);
        let c = m.tick(at(1)).unwrap();
        assert!(close(c.delta.p, [0.1, -0.05, 0.0]), "{:?}", c.delta.p);
        // A rotation about Unity y (up) by +0.1: left-handed, so it is -0.1 about base z.
        m.set_pose(pose([0.0; 3], [0.0, 0.1, 0.0]), 2);
        let c = m.tick(at(2)).unwrap();
        assert!(close(c.delta.r, [0.0, 0.0, -0.2]), "{:?}", c.delta.r);
    }

    #[test]
    fn yaw_calibration_rotates_translation_and_rotation() {
        let axes = ["x".to_string(), "y".to_string(), "z".to_string()];
        let cfg = InputSettings {
            frame: FrameMap::new(&axes, [0.0, 0.0, FRAC_PI_2]).unwrap(),
            ..InputSettings::default()
        };
        let mut m = InputMapper::new("a", cfg);
        m.set_pose(pose([0.0; 3], [0.0; 3]), 0);
        m.set_clutch(true);
        m.tick(at(0));
        m.set_pose(pose([0.1, 0.0, 0.0], [0.3, 0.0, 0.0]), 1);
        let c = m.tick(at(1)).unwrap();
        assert!(close(c.delta.p, [0.0, 0.1, 0.0]), "{:?}", c.delta.p);
        assert!(close(c.delta.r, [0.0, 0.3, 0.0]), "{:?}", c.delta.r);
    }

    #[test]
    fn bad_axis_maps_refused() {
        let s = |a: [&str; 3]| a.map(String::from);
        assert!(matches!(
            FrameMap::new(&s(["x", "x", "z"]), [0.0; 3]),
            Err(FrameMapError::NotPermutation(_))
        ));
        assert!(matches!(
            FrameMap::new(&s(["x", "w", "z"]), [0.0; 3]),
            Err(FrameMapError::BadAxis(_))
        ));
    }

    #[test]
    fn stale_pose_releases_and_return_starts_new_epoch() {
        let mut m = InputMapper::new("a", InputSettings::default());
        m.set_pose(pose([0.0; 3], [0.0; 3]), 0);
        m.set_clutch(true);
        assert!(m.tick(at(100)).unwrap().engaged);
        let c = m.tick(at(400)).unwrap();
        assert!(!c.engaged, "tracking lost for 400 ms → clutch-out");
        m.set_pose(pose([0.3, 0.0, 0.0], [0.0; 3]), 450 * MS);
        let c = m.tick(at(450)).unwrap();
        assert!(c.engaged);
        assert_eq!(c.epoch, 2);
        assert_eq!(c.delta, Delta::default(), "no jump when tracking returns");
    }

    #[test]
    fn no_engaged_command_without_a_pose() {
        let mut m = InputMapper::new("a", InputSettings::default());
        m.set_clutch(true);
        assert_eq!(m.tick(at(0)), None);
        assert_eq!(m.epoch(), 0);
    }

    #[test]
    fn joy_button_map_hold_toggle_trigger_and_menu() {
        let cfg = InputSettings {
            mode: InputMode::Controller,
            buttons: ButtonMap {
                clutch: 2,
                recentre: 0,
                trigger_axis: 1,
                trigger_range: [-1.0, 1.0],
                clutch_toggle: false,
            },
            ..InputSettings::default()
        };
        let mut m = InputMapper::new("a", cfg);
        m.on_inbound(
            &Inbound::ControllerPose {
                pose: pose([0.0; 3], [0.0; 3]),
                stamp_ns: None,
            },
            0,
        );
        m.on_inbound(
            &Inbound::TargetPose {
                pose: pose([9.0; 3], [0.0; 3]),
                stamp_ns: None,
            },
            0,
        );
        m.on_inbound(
            &Inbound::Joy {
                axes: vec![0.0, 0.0],
                buttons: vec![0, 0, 1],
            },
            0,
        );
        let c = m.tick(at(0)).unwrap();
        assert!(c.engaged);
        assert_eq!(
            c.delta,
            Delta::default(),
            "target_pose ignored in controller mode"
        );
        assert_eq!(c.gripper, Some(0.5));
        m.on_inbound(
            &Inbound::Joy {
                axes: vec![0.0, 1.0],
                buttons: vec![1, 0, 1],
            },
            0,
        );
        let c = m.tick(at(1)).unwrap();
        assert_eq!(
            (c.epoch, c.gripper),
            (2, Some(1.0)),
            "menu press re-centres"
        );
        m.on_inbound(
            &Inbound::Joy {
                axes: vec![],
                buttons: vec![1, 0, 1],
            },
            0,
        );
        assert_eq!(m.tick(at(2)).unwrap().epoch, 2, "held menu does not repeat");
        m.on_inbound(
            &Inbound::Joy {
                axes: vec![],
                buttons: vec![0, 0, 0],
            },
            0,
        );
        assert!(
            !m.tick(at(3)).unwrap().engaged,
            "grip released → clutch-out"
        );

        let mut t = InputMapper::new(
            "a",
            InputSettings {
                mode: InputMode::Controller,
                buttons: ButtonMap {
                    clutch_toggle: true,
                    ..ButtonMap::default()
                },
                ..InputSettings::default()
            },
        );
        t.set_pose(pose([0.0; 3], [0.0; 3]), 0);
        t.set_joy(&[], &[1]);
        t.set_joy(&[], &[0]);
        assert!(
            t.clutch_requested(),
            "toggle: press and release keeps it in"
        );
        t.set_joy(&[], &[1]);
        assert!(!t.clutch_requested());
    }

    #[test]
    fn deltas_are_clamped_to_valid_range() {
        let cfg = InputSettings {
            scale: 10.0,
            rotation_scale: 3.0,
            ..InputSettings::default()
        };
        let mut m = InputMapper::new("a", cfg);
        m.set_pose(pose([0.0; 3], [0.0; 3]), 0);
        m.set_clutch(true);
        m.tick(at(0));
        m.set_pose(pose([0.5, 0.0, 0.0], [0.0, 0.0, 2.0]), 1);
        let c = m.tick(at(1)).unwrap();
        assert!(close(c.delta.p, [2.0, 0.0, 0.0]));
        assert!((Vector3::from(c.delta.r).norm() - std::f64::consts::PI).abs() < 1e-9);
        use teleop_protocol::Validate;
        assert!(c.validate().is_ok());
    }
}
