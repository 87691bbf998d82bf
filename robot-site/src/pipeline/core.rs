//! The pipeline core: intake → supervisor → target → filter → safety → IK → joint command.
//!
//! Owns: the site state machine (docs/CONTRACT.md §6.1), the anchor, the last command sent and its
//! two previous increments, the counters, and the per-cycle flow. One [`Pipeline`] per arm.
//! Must never: allocate, log, lock, or read a clock in [`Pipeline::offer`] or [`Pipeline::step`]
//! (time is the `now_ns` argument, site monotonic clock), and never emit an increment larger
//! than one nominal cycle allows, whatever the time between calls.
//!
//! Per step:
//! 1. `(FK, J)` at the last command sent (`q_sent`) — "commanded pose" and Jacobian.
//! 2. An epoch registered since the last step (its first engaged command arrived, judged or
//!    not, and passed the origin rule of docs/CONTRACT.md §6.1) captures its anchor from the
//!    **measured** pose (`FK(measured_q)`). The newest accepted command (if any) drives the state
//!    machine: the first judged command of the registered epoch engages it, the filter continuing
//!    from the last command sent (pose and velocity), so resuming never jumps; clutch-out →
//!    holding.
//! 3. Watchdogs (engaged only): the operator clutched in anew (a newer epoch registered or
//!    refused) → hold; `|F| > max_force` → hold; `now − last_accept ≥ hold_after` → hold.
//! 4. Engaged: `target = anchor ∘ delta` (tool position clamped to the workspace box) → filter →
//!    desired tool pose → admittance yield (`[contact] mode = "stiffness"`, [`super::admittance`]:
//!    the filter works on the command without its yield, so the yield never winds it up) → box →
//!    IK: `q_raw = q_sent + J⁺_λ·(x_des ⊖ FK(q_sent))` (damped least
//!    squares, λ growing as `|det J|` falls; one step for `paper`/`smooth`, whose per-cycle moves
//!    are sub-millimetre, up to four for `none`; with safety on, `none` takes one step of at
//!    most 5 mm along the line to its target). With the safety layer on, the edge guard
//!    ([`super::edge`]) then scales that step toward zero where it would leave the commanded
//!    direction, approach a singularity, a joint limit or change IK branch, and says why
//!    (`StepOutput::limit`). Holding / e-stop / after a hold: the jerk-limited joint [`Brake`],
//!    then rest.
//! 5. Safety layer (joint clamps) relative to `q_sent`; if it or the edge guard changed anything
//!    the filter is re-synced to what was really sent.

use nalgebra::{Isometry3, Matrix6, Vector3, Vector6};
use teleop_protocol::Valid;
use teleop_protocol::messages::{Delta, DeltaCommand, FilterKind, SiteState};
use teleop_protocol::pose::apply_delta;

use super::admittance::{Admittance, ContactConfig, ContactConfigError};
use super::config::{ConfigError, PipelineConfig};
use super::edge;
use super::filter::{FilterCtx, MotionFilter, NoneFilter, apply_twist, twist_between};
use super::intake::{CmdAge, Intake, OpKey, Reject, s_to_ns};
use super::latency::MIN_SCALE;
use super::paper::PaperFilter;
use super::safety::{Clamps, clamp_joints, clamp_workspace, damping_law};
use super::smooth::SmoothFilter;
use super::supervisor::{Brake, EdgeLimit, EventCode, FaultReason, HoldReason, PipelineEvent};
use crate::kinematics::{Chain, DampingLaw, Joints, dls_solve, manipulability};

/// DLS iterations per cycle for the `none` filter (its target may be far away).
const NONE_IK_ITERATIONS: usize = 4;
/// With safety on, the `none` filter's Cartesian step per cycle is at most this (m) …
const NONE_SAFE_STEP_M: f64 = 0.005;
/// … and this (rad): the safety layer's joint speed cap binds before it does.
const NONE_SAFE_STEP_RAD: f64 = 0.03;

/// Why [`Pipeline::set_contact`] refused to switch the contact mode.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ContactSwitchError {
    /// The arm is not at rest: the mode changes only in `idle`, `stopped`, `fault` or `estop`
    /// with the brake done (docs/CONTRACT.md §6.3a).
    #[error("contact mode switched only at rest; the site is {0}")]
    NotAtRest(&'static str),
    /// The new `[contact]` values are invalid.
    #[error("{0}")]
    Invalid(#[from] ContactConfigError),
}

/// What [`Pipeline::offer`] accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Accepted {
    /// The command opens a clutch epoch the pipeline has not seen from this operator.
    pub new_epoch: bool,
    /// The command's clutch flag.
    pub engaged: bool,
}

/// Monotonic counters (never reset except by a new [`Pipeline`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PipelineCounters {
    /// Steps run.
    pub steps: u64,
    /// Commands accepted.
    pub accepted: u64,
    /// Rejected: duplicate or out-of-order seq.
    pub duplicate: u64,
    /// Rejected: stale.
    pub stale: u64,
    /// Rejected: stamped in the future.
    pub from_future: u64,
    /// Rejected: old or ended epoch.
    pub epoch: u64,
    /// Rejected: another operator driving, inhibited (fault/e-stop) or not seeded.
    pub inhibited: u64,
    /// Holds by a watchdog (timeout, force, latency, liveliness, lease).
    pub watchdog_holds: u64,
    /// Holds by clutch-out or an external request.
    pub other_holds: u64,
    /// Faults entered.
    pub faults: u64,
    /// E-stops entered.
    pub estops: u64,
    /// Cycles in which the workspace box clamped the target or the command.
    pub clamp_workspace: u64,
    /// Cycles in which a joint-limit margin slowed a joint.
    pub clamp_joint_limit: u64,
    /// Cycles in which the joint speed cap acted.
    pub clamp_velocity: u64,
    /// Cycles in which the joint acceleration cap acted.
    pub clamp_acceleration: u64,
    /// Cycles with singularity damping (`|det J|` below the threshold).
    pub damped: u64,
    /// Cycles in which the filter's own speed limit (Cartesian or configuration-aware) acted.
    pub filter_saturated: u64,
    /// Commands from the driving operator that could not act because its clock offset was
    /// unknown (docs/CONTRACT.md §6.2).
    pub unsynced: u64,
    /// Epochs refused because their first command was far from the origin (docs/CONTRACT.md §6.1).
    pub epoch_not_at_origin: u64,
    /// Cycles in which the workspace-edge guard slowed or stopped the arm.
    pub edge_limited: u64,
}

/// The result of one control cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutput {
    /// Joint command to send this cycle, rad.
    pub q_cmd: Joints,
    /// State after this step.
    pub state: SiteState,
    /// The operator's target `anchor ∘ delta` (while engaged).
    pub target: Option<Isometry3<f64>>,
    /// Tool pose of `q_cmd`, `FK(q_cmd)`.
    pub commanded: Isometry3<f64>,
    /// Latest gripper command, 0 open … 1 closed (`None` until one arrives).
    pub gripper: Option<f64>,
    /// The transition or trip of this step, if any.
    pub event: Option<PipelineEvent>,
    /// Which safety clamps acted.
    pub clamps: Clamps,
    /// The filter's own speed limit acted.
    pub filter_saturated: bool,
    /// `|det J|` at the previous command (singularity indicator).
    pub manipulability: f64,
    /// Why the edge guard slowed or stopped the arm this cycle, if it did.
    pub limit: Option<EdgeLimit>,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    op: OpKey,
    epoch: u64,
    engaged: bool,
    delta: Delta,
    gripper: Option<f64>,
    t_ns: u64,
}

/// One per pipeline, built once and never moved per cycle: the size difference is harmless.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
enum Filter {
    Paper(PaperFilter),
    Smooth(SmoothFilter),
    None(NoneFilter),
}

impl Filter {
    fn get(&mut self) -> &mut dyn MotionFilter {
        match self {
            Filter::Paper(f) => f,
            Filter::Smooth(f) => f,
            Filter::None(f) => f,
        }
    }
}

/// The driving operator as it was when the site forgot it.
#[derive(Debug, Clone, Copy)]
struct Forgotten {
    op: OpKey,
    last_seq: u64,
}

impl Forgotten {
    /// A session that counts `seq` from the start again is a new session, not the old one.
    fn restarted(&self, seq: u64) -> bool {
        seq <= self.last_seq
    }
}

/// The pipeline. See the module documentation.
#[derive(Debug, Clone)]
pub struct Pipeline {
    cfg: PipelineConfig,
    chain: Chain,
    intake: Intake,
    filter: Filter,
    damping: DampingLaw,
    hold_after_ns: u64,
    state: SiteState,
    seeded: bool,
    reseed: bool,
    q_sent: Joints,
    d_prev: Joints,
    d_prev2: Joints,
    anchor: Option<Isometry3<f64>>,
    target: Option<Isometry3<f64>>,
    active_op: Option<OpKey>,
    /// Set when the site forgot the driving operator (liveliness lost, lease granted anew): the
    /// last `seq` it accepted from it. See [`Pipeline::forget_operator`].
    forgotten: Option<Forgotten>,
    /// The newest epoch registered from `active_op` (its first engaged command received).
    epoch: u64,
    /// That epoch can no longer move the arm (held, clutched out, refused, fault, e-stop).
    epoch_ended: bool,
    /// That epoch has engaged (its filter began); false while it waits for a judged command.
    begun: bool,
    /// Capture the anchor from the measured pose at the next step (an epoch was registered).
    anchor_due: bool,
    /// The controller stopped (fault) since the last seed: the last command is no set-point to
    /// send, and the reset re-seeds from the encoders. Survives an e-stop entered in `fault`.
    faulted: bool,
    last_accept_ns: u64,
    pending: Option<Pending>,
    /// A hold was asked for since the last step while not engaged (the condition behind it —
    /// lease gone, latency, wrench stale — is judged every cycle by the caller): no epoch may
    /// engage in this step. Cleared by every step.
    engage_inhibit: Option<HoldReason>,
    brake: Option<Brake>,
    gripper: Option<f64>,
    counters: PipelineCounters,
    /// The admittance stage (`[contact]`).
    admittance: Admittance,
    /// The wrench of the current step (the bias an epoch engaging in it takes).
    wrench_now: [f64; 6],
    /// Until when (site ns) the arm may go on yielding after the force limit's hold: set by that
    /// hold (`None` while its brake runs: then `Some(stop + FORCE_HOLD_SETTLE_NS)`), cleared by
    /// any other hold or hold request, a contact switch, a seed, a reset and a new epoch. Only
    /// the force hold's own brake and settle yield; every other stop brakes alone.
    force_hold: Option<ForceHold>,
}

/// After a force hold, how long a stopped arm may go on yielding to settle on the contact.
const FORCE_HOLD_SETTLE_NS: u64 = 1_000_000_000;

/// The force limit's hold in progress (see `Pipeline::force_hold`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ForceHold {
    /// Its brake is running.
    Braking,
    /// Stopped; yielding allowed until this site time, ns.
    SettlingUntil(u64),
}

impl Pipeline {
    /// Validates `cfg` and builds an unseeded pipeline (call [`Pipeline::seed`] with the first
    /// encoder feedback before anything else).
    pub fn new(cfg: PipelineConfig, chain: Chain) -> Result<Pipeline, ConfigError> {
        cfg.validate()?;
        let filter = match cfg.filter {
            FilterKind::Paper => Filter::Paper(PaperFilter::new(&cfg.paper, cfg.cycle_s)),
            FilterKind::Smooth => Filter::Smooth(SmoothFilter::new(&cfg.smooth)),
            FilterKind::None => Filter::None(NoneFilter::default()),
        };
        Ok(Pipeline {
            intake: Intake::new(&cfg.intake),
            damping: damping_law(&cfg.safety),
            hold_after_ns: s_to_ns(cfg.watchdog.hold_after_s) as u64,
            filter,
            chain,
            cfg,
            state: SiteState::Idle,
            seeded: false,
            reseed: false,
            q_sent: [0.0; 6],
            d_prev: [0.0; 6],
            d_prev2: [0.0; 6],
            anchor: None,
            target: None,
            active_op: None,
            forgotten: None,
            epoch: 0,
            epoch_ended: true,
            begun: false,
            anchor_due: false,
            faulted: false,
            last_accept_ns: 0,
            pending: None,
            engage_inhibit: None,
            brake: None,
            gripper: None,
            counters: PipelineCounters::default(),
            admittance: Admittance::new(&ContactConfig::default()),
            wrench_now: [0.0; 6],
            force_hold: None,
        })
    }

    /// Sets the contact behaviour (`[contact]`, docs/CONTRACT.md §6.3a). Refused unless the arm is
    /// at rest (`idle`, `stopped`, `fault`, `estop`, no brake running), so the stiffness never
    /// changes under the operator's hand or in contact being driven.
    pub fn set_contact(&mut self, cfg: &ContactConfig) -> Result<(), ContactSwitchError> {
        cfg.validate()?;
        let at_rest = matches!(
            self.state,
            SiteState::Idle | SiteState::Stopped | SiteState::Fault | SiteState::Estop
        ) && self.brake.as_ref().is_none_or(Brake::at_rest);
        if !at_rest {
            return Err(ContactSwitchError::NotAtRest(self.state.as_str()));
        }
        self.admittance = Admittance::new(cfg);
        self.force_hold = None;
        Ok(())
    }

    /// The contact configuration in use.
    pub fn contact(&self) -> &ContactConfig {
        self.admittance.config()
    }

    /// The admittance yield of the last step (base frame `[Δp m; Δθ rad]`; zero with
    /// `mode = "off"`).
    pub fn contact_yield(&self) -> Vector6<f64> {
        *self.admittance.yield_twist()
    }

    /// Starts (or restarts) from encoder feedback: command = `measured_q`, at rest, `idle`
    /// (unless in `fault` / `estop`, which only [`Pipeline::reset`] leaves).
    pub fn seed(&mut self, measured_q: &Joints) {
        self.force_hold = None;
        self.q_sent = *measured_q;
        self.d_prev = [0.0; 6];
        self.d_prev2 = [0.0; 6];
        self.anchor = None;
        self.target = None;
        self.brake = None;
        self.pending = None;
        self.epoch_ended = true;
        self.begun = false;
        self.anchor_due = false;
        self.faulted = false;
        self.seeded = true;
        self.reseed = false;
        // The hand is as the controller has it now (the driver reads it back at the
        // handshake); a gripper value from before a fault is not re-sent.
        self.gripper = None;
        if !matches!(self.state, SiteState::Fault | SiteState::Estop) {
            self.state = SiteState::Idle;
        }
    }

    /// Intake of one validated command. `age` is its age as judged on arrival (site clock, after
    /// the clock offset), `now_ns` the site monotonic time. Newest accepted command wins at the
    /// next step.
    ///
    /// Every command past the sequence and age gates counts as received: its `seq` is recorded
    /// and the first engaged command of an epoch registers that epoch (docs/CONTRACT.md §6.1) —
    /// refused ([`Reject::EpochNotAtOrigin`], the epoch ended) if it is far from the origin, else
    /// its anchor is captured at the next step — even when the command itself cannot act: in
    /// `fault` / `estop` (the epoch is ended: a reset never resumes motion) or unsynced
    /// ([`Reject::Unsynced`]: motion starts with the epoch's first judged command). A command
    /// judged stale or from the future is dropped first and counts for nothing.
    pub fn offer(
        &mut self,
        cmd: &Valid<DeltaCommand>,
        age: CmdAge,
        now_ns: u64,
    ) -> Result<Accepted, Reject> {
        let r = self.intake_one(cmd, age, now_ns);
        if let Err(e) = &r {
            let c = &mut self.counters;
            match e {
                Reject::Duplicate { .. } => c.duplicate += 1,
                Reject::Stale { .. } => c.stale += 1,
                Reject::FromFuture { .. } => c.from_future += 1,
                Reject::OldEpoch { .. } | Reject::EpochEnded { .. } => c.epoch += 1,
                Reject::Unsynced => c.unsynced += 1,
                Reject::EpochNotAtOrigin { .. } => c.epoch_not_at_origin += 1,
                Reject::Busy | Reject::Inhibited | Reject::NotSeeded => c.inhibited += 1,
            }
        }
        r
    }

    /// The gates in order, with the bookkeeping each one that passes implies.
    fn intake_one(
        &mut self,
        cmd: &DeltaCommand,
        age: CmdAge,
        now_ns: u64,
    ) -> Result<Accepted, Reject> {
        if !self.seeded {
            return Err(Reject::NotSeeded);
        }
        self.intake.check_seq(&cmd.op, cmd.seq)?;
        // Too old or from the future: dropped before it counts for anything (a burst after a
        // partition must not register or end epochs).
        if let CmdAge::Judged { age_ns, link_ns } = age {
            self.intake.check_age(age_ns, link_ns)?;
        }
        let key = OpKey::new(&cmd.op);
        let restarted = self
            .forgotten
            .is_some_and(|f| f.op == key && f.restarted(cmd.seq));
        let same_op = self.active_op == Some(key) && !restarted;
        if !same_op
            && self.active_op.is_some()
            && matches!(self.state, SiteState::Engaged | SiteState::Holding)
        {
            return Err(Reject::Busy);
        }
        // Received. The first command since the site forgot the driving operator decides: a
        // restarted session starts afresh; the same session keeps its epoch.
        if self.forgotten.is_some_and(|f| f.op == key) {
            if restarted {
                self.active_op = None;
            }
            self.forgotten = None;
        }
        self.intake.record(&cmd.op, cmd.seq, now_ns);
        let new_epoch = !same_op || cmd.epoch > self.epoch;
        let opens = cmd.engaged && new_epoch;
        if matches!(self.state, SiteState::Fault | SiteState::Estop) {
            if opens {
                // Begun while nothing may move: ended, so the reset cannot resume it.
                self.register_epoch(key, cmd.epoch, false);
            }
            return Err(Reject::Inhibited);
        }
        if same_op {
            if cmd.epoch < self.epoch {
                return Err(Reject::OldEpoch {
                    epoch: cmd.epoch,
                    current: self.epoch,
                });
            }
            if cmd.epoch == self.epoch && self.epoch_ended && cmd.engaged {
                return Err(Reject::EpochEnded { epoch: cmd.epoch });
            }
        }
        if opens {
            let origin = self.intake.check_origin(cmd.epoch, &cmd.delta);
            self.register_epoch(key, cmd.epoch, origin.is_ok());
            origin?;
        } else if same_op && !cmd.engaged && cmd.epoch == self.epoch && !self.begun {
            // Clutch released before the epoch could engage: it is over.
            self.epoch_ended = true;
            self.anchor_due = false;
        }
        if age == CmdAge::Unsynced {
            return Err(Reject::Unsynced);
        }
        if same_op && cmd.engaged && cmd.epoch == self.epoch && !self.begun && !self.epoch_ended {
            // The first judged command of an epoch registered while unsynced: the hand may have
            // moved on meanwhile, and engaging would drive that whole delta at once with no new
            // input. The origin rule applies to the delta the epoch begins with (docs/CONTRACT.md
            // §6.1).
            if let Err(e) = self.intake.check_origin(cmd.epoch, &cmd.delta) {
                self.epoch_ended = true;
                self.anchor_due = false;
                return Err(e);
            }
        }
        self.counters.accepted += 1;
        self.last_accept_ns = now_ns;
        self.pending = Some(Pending {
            op: key,
            epoch: cmd.epoch,
            engaged: cmd.engaged,
            delta: cmd.delta,
            gripper: cmd.gripper,
            t_ns: cmd.t_ns,
        });
        Ok(Accepted {
            new_epoch,
            engaged: cmd.engaged,
        })
    }

    /// Makes `epoch` of `op` the registered epoch: live (anchor captured at the next step,
    /// engaged by its first judged command) or ended (refused, or begun while inhibited).
    fn register_epoch(&mut self, op: OpKey, epoch: u64, live: bool) {
        self.active_op = Some(op);
        self.epoch = epoch;
        self.epoch_ended = !live;
        self.begun = false;
        self.anchor_due = live;
    }

    /// The event that announces a refusal, if it is one that must be announced (the control
    /// loop emits it next to the reject): [`Reject::EpochNotAtOrigin`] → a `SiteEvent`.
    pub fn announcement(&self, reject: &Reject, now_ns: u64) -> Option<PipelineEvent> {
        match reject {
            Reject::EpochNotAtOrigin { .. } => {
                Some(self.event(EventCode::EpochNotAtOrigin, now_ns))
            }
            _ => None,
        }
    }

    /// Forgets an operator's sequence counter (its session ended or restarted: liveliness lost,
    /// lease freshly acquired). A restarted operator counts `seq` and `epoch` from 1 again, so
    /// its next clutch-in is a new epoch whatever its number.
    ///
    /// The driving operator's epoch is *not* forgotten with it: the same session, back after a
    /// lease lapse, continues its `seq` and still holds the clutch of the epoch the site ended
    /// with a hold. Treating that as a new epoch would anchor at the measured pose and apply the
    /// whole old delta: motion without a clutch-in. So the first command after the forget
    /// decides: `seq` above the last one accepted → the same session, bound by its old epoch
    /// (resuming needs a clutch-out and a new epoch); `seq` at or below it → a restarted session.
    pub fn forget_operator(&mut self, op: &str) {
        let key = OpKey::new(op);
        if let Some(last_seq) = self.intake.last_seq(op)
            && self.active_op == Some(key)
        {
            self.forgotten = Some(Forgotten { op: key, last_seq });
        }
        self.intake.forget(op);
    }

    /// External hold (liveliness lost, latency too high, lease lost, …). Acts while engaged and
    /// returns the event; otherwise it forbids engaging in the next step (so a new epoch cannot
    /// engage for one cycle in the very cycle the condition appears: the caller judges it every
    /// cycle, before the step).
    pub fn hold(&mut self, reason: HoldReason, now_ns: u64) -> Option<PipelineEvent> {
        if self.state != SiteState::Engaged {
            // Any later hold condition (shutdown, stale wrench or feedback, lease lost) ends a
            // force hold's settling yield: from then on the arm brakes / stays alone.
            self.force_hold = None;
            self.engage_inhibit = Some(reason);
            return None;
        }
        self.enter_hold(reason, now_ns)
    }

    fn enter_hold(&mut self, reason: HoldReason, now_ns: u64) -> Option<PipelineEvent> {
        self.state = SiteState::Holding;
        // The engaged epoch ends; a newer one registered but not begun yet stays live.
        if self.begun {
            self.epoch_ended = true;
        }
        self.target = None;
        self.force_hold = (reason == HoldReason::ForceLimit).then_some(ForceHold::Braking);
        self.start_brake();
        self.count_hold(reason);
        Some(self.event(EventCode::Hold(reason), now_ns))
    }

    fn count_hold(&mut self, reason: HoldReason) {
        match reason {
            HoldReason::ClutchOut | HoldReason::External => self.counters.other_holds += 1,
            _ => self.counters.watchdog_holds += 1,
        }
    }

    fn start_brake(&mut self) {
        let w = &self.cfg.watchdog;
        self.brake = Some(Brake::start(
            &self.d_prev,
            &self.d_prev2,
            self.chain.limits(),
            w.brake_acc_frac,
            w.brake_ramp_s,
            self.cfg.cycle_s,
        ));
    }

    /// Controller alarm, link loss, bad feedback: `fault` until [`Pipeline::reset`]. No motion is
    /// commanded in `fault` (the controller has stopped); the reset re-seeds from the encoders.
    /// In `estop` the state stays `estop` (e-stop wins, docs/CONTRACT.md §6.1), the command stops
    /// where it is and the reset re-seeds all the same.
    pub fn fault(&mut self, reason: FaultReason, now_ns: u64) -> Option<PipelineEvent> {
        if self.state == SiteState::Fault || (self.state == SiteState::Estop && self.faulted) {
            return None;
        }
        if self.state != SiteState::Estop {
            self.state = SiteState::Fault;
        }
        self.faulted = true;
        self.epoch_ended = true;
        self.anchor_due = false;
        self.target = None;
        self.brake = None;
        self.counters.faults += 1;
        Some(self.event(EventCode::Fault(reason), now_ns))
    }

    /// Emergency stop, from every state (docs/CONTRACT.md §6.1): brake to rest within the joint
    /// limits, then stay until reset. In `fault` there is nothing to brake (the controller has
    /// stopped): the command stays at the last one sent and is not sent
    /// ([`Pipeline::command_is_live`]).
    pub fn estop(&mut self, now_ns: u64) -> Option<PipelineEvent> {
        match self.state {
            SiteState::Estop => return None,
            SiteState::Fault => self.brake = None,
            SiteState::Engaged => self.start_brake(),
            _ if self.brake.is_none() => self.start_brake(),
            _ => {}
        }
        self.state = SiteState::Estop;
        self.epoch_ended = true;
        self.anchor_due = false;
        self.target = None;
        self.counters.estops += 1;
        Some(self.event(EventCode::Estop, now_ns))
    }

    /// Clears `fault` / `estop` → `idle`: never motion. After a fault (also one inside an
    /// e-stop) the next step re-seeds the command from the measured joints (the controller
    /// braked where it was); after an e-stop alone the command continues from the last one
    /// sent. A new clutch epoch is needed to drive again. Whether a reset may clear an e-stop
    /// is the caller's latch (`site::control`).
    pub fn reset(&mut self, now_ns: u64) -> Option<PipelineEvent> {
        if !matches!(self.state, SiteState::Fault | SiteState::Estop) {
            return None;
        }
        if self.faulted {
            self.reseed = true;
        }
        self.force_hold = None;
        self.state = SiteState::Idle;
        Some(self.event(EventCode::Reset, now_ns))
    }

    /// False from a fault until the reset re-seeds: the last command predates the controller's
    /// stop and must not be sent (after a re-handshake the driver holds the encoder position).
    pub fn command_is_live(&self) -> bool {
        !self.faulted
    }

    fn event(&self, code: EventCode, t_ns: u64) -> PipelineEvent {
        PipelineEvent {
            code,
            state: self.state,
            t_ns,
        }
    }

    /// Current state.
    pub fn state(&self) -> SiteState {
        self.state
    }

    /// Counters.
    pub fn counters(&self) -> &PipelineCounters {
        &self.counters
    }

    /// The configuration in use.
    pub fn config(&self) -> &PipelineConfig {
        &self.cfg
    }

    /// The kinematic chain in use.
    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    /// The last joint command produced, rad.
    pub fn q_sent(&self) -> &Joints {
        &self.q_sent
    }

    /// The anchor of the current epoch (measured tool pose at clutch-in).
    pub fn anchor(&self) -> Option<&Isometry3<f64>> {
        self.anchor.as_ref()
    }

    /// Samples held back by the `smooth` filter's glitch gate.
    pub fn glitches(&self) -> u64 {
        match &self.filter {
            Filter::Smooth(f) => f.glitches(),
            _ => 0,
        }
    }

    /// One control cycle at site time `now_ns` with the freshest encoder joints `measured_q`,
    /// the tool wrench `[Fx, Fy, Fz, Tx, Ty, Tz]` (N, N·m) and the latency speed scale
    /// (`[0, 1]`; non-finite → 0.25).
    pub fn step(
        &mut self,
        now_ns: u64,
        measured_q: &Joints,
        wrench_tool: &[f64; 6],
        speed_scale: f64,
    ) -> StepOutput {
        self.counters.steps += 1;
        self.wrench_now = *wrench_tool;
        let mut event = None;
        if !measured_q.iter().all(|v| v.is_finite()) {
            event = self.fault(FaultReason::BadFeedback, now_ns);
        } else if !self.seeded || self.reseed {
            self.seed(measured_q);
        }
        let speed_scale = if speed_scale.is_finite() {
            speed_scale.clamp(0.0, 1.0)
        } else {
            MIN_SCALE
        };
        let dt = self.cfg.cycle_s;
        let (fk_cmd, jac) = self.chain.fk_and_jacobian(&self.q_sent);
        let w = manipulability(&jac);
        let lambda = self.damping.lambda(w);
        if w < self.damping.manipulability_threshold {
            self.counters.damped += 1;
        }

        // 2. A newly registered epoch anchors at the measured pose; the newest command drives
        //    the state machine.
        if self.anchor_due && event.is_none() {
            self.anchor = Some(self.chain.fk_tool(measured_q));
            self.anchor_due = false;
        }
        // A hold asked for this cycle, or a force above the limit, forbids engaging now (the
        // watchdogs below only judge an epoch already engaged).
        let f_engage = Vector3::new(wrench_tool[0], wrench_tool[1], wrench_tool[2]).norm();
        let inhibit = self.engage_inhibit.take().or((f_engage.is_nan()
            || f_engage > self.cfg.watchdog.max_force_n)
            .then_some(HoldReason::ForceLimit));
        let mut new_target = None;
        if let Some(c) = self.pending.take()
            && event.is_none()
        {
            self.engage_inhibit = inhibit;
            let (ev, tgt) = self.process(&c, &fk_cmd, &jac, now_ns);
            self.engage_inhibit = None;
            event = ev;
            new_target = tgt;
        }

        // 3. Watchdogs.
        if self.state == SiteState::Engaged && event.is_none() {
            let f = Vector3::new(wrench_tool[0], wrench_tool[1], wrench_tool[2]).norm();
            if self.epoch_ended || !self.begun {
                // The operator clutched in anew (so it released the engaged epoch): the newer
                // epoch was refused, or waits for its first judged command.
                event = self.enter_hold(HoldReason::ClutchOut, now_ns);
            } else if f.is_nan() || f > self.cfg.watchdog.max_force_n {
                event = self.enter_hold(HoldReason::ForceLimit, now_ns);
            } else if now_ns.saturating_sub(self.last_accept_ns) >= self.hold_after_ns {
                event = self.enter_hold(HoldReason::CommandTimeout, now_ns);
            }
        }

        // 4. Desired joints.
        let yield_before = *self.admittance.yield_twist();
        let mut clamps = Clamps::default();
        let mut saturated = false;
        let mut limit = None;
        let mut guarded = false;
        // The pose this cycle asked for, when it included a yield (checked against what the
        // safety layer lets through: an unrealised yield stays in the stage, not the filter).
        let mut asked: Option<Isometry3<f64>> = None;
        let q_raw = match self.state {
            SiteState::Engaged => {
                // The filter continues from the command without its yield.
                let fk_filter = apply_twist(&fk_cmd, &(-self.admittance.yield_twist()));
                let ctx = FilterCtx {
                    dt_s: dt,
                    commanded: &fk_filter,
                    jacobian: &jac,
                    max_vel_rad_s: &self.chain.limits().max_vel_rad_s,
                    measured_q,
                    chain: &self.chain,
                    speed_scale,
                    damping: lambda,
                };
                let f = self.filter.get();
                if let Some((t, t_ns)) = new_target {
                    f.on_target(&t, t_ns, now_ns, &ctx);
                }
                let mut x_des = f.update(&ctx);
                saturated = f.saturated();
                if self.admittance.active() {
                    let measured = self.chain.fk_tool(measured_q);
                    let y = self.admittance.step(wrench_tool, &x_des, &measured, dt);
                    x_des = apply_twist(&x_des, &y);
                    asked = Some(x_des);
                }
                if self.cfg.safety.enabled
                    && let Some(b) = &self.cfg.safety.workspace
                {
                    let mut p = x_des.translation.vector;
                    if clamp_workspace(&mut p, &fk_cmd.translation.vector, b) {
                        x_des.translation.vector = p;
                        clamps.workspace = true;
                    }
                }
                let q_ik = self.ik(&x_des, &fk_cmd, &jac, lambda);
                if self.cfg.safety.enabled {
                    // The edge guard (part of the safety layer: off with it, as in `eval`'s
                    // `none` / `paper` rows): slow and stop at the edge, never wander.
                    let v = edge::guard(&edge::EdgeStep {
                        chain: &self.chain,
                        cfg: &self.cfg.safety,
                        dt_s: dt,
                        q_sent: &self.q_sent,
                        d_prev: &self.d_prev,
                        fk_sent: &fk_cmd,
                        manipulability: w,
                        jacobian: &jac,
                        damping: lambda,
                        x_des: &x_des,
                        target: self.target.as_ref(),
                        q_raw: &q_ik,
                    });
                    let at_box = clamps.workspace
                        || self
                            .cfg
                            .safety
                            .workspace
                            .as_ref()
                            .zip(self.target.as_ref())
                            .is_some_and(|(b, t)| {
                                edge::held_at_box(b, &fk_cmd.translation.vector, t)
                            });
                    limit = v.limit.or(at_box.then_some(EdgeLimit::Workspace));
                    guarded = v.q != q_ik;
                    v.q
                } else {
                    q_ik
                }
            }
            SiteState::Fault => self.q_sent,
            _ => {
                let d = self.brake.as_mut().map_or([0.0; 6], Brake::next_increment);
                let braking_hold = self.state == SiteState::Holding;
                if braking_hold && event.is_none() && self.brake.as_ref().is_none_or(Brake::at_rest)
                {
                    self.state = SiteState::Stopped;
                    event = Some(self.event(EventCode::Stopped, now_ns));
                    if self.force_hold == Some(ForceHold::Braking) {
                        self.force_hold = Some(ForceHold::SettlingUntil(
                            now_ns.saturating_add(FORCE_HOLD_SETTLE_NS),
                        ));
                    }
                }
                let q_brake = std::array::from_fn(|i| self.q_sent[i] + d[i]);
                // Only the force limit's hold yields (`force_hold`): its brake keeps the stage
                // acting on the braked pose, so a hold never pushes further into a contact; once
                // stopped, the arm goes on yielding for at most FORCE_HOLD_SETTLE_NS while the
                // force is above the deadband (the brake came to rest before the yield had caught
                // up with the force), so it settles where the stage puts it instead of resting
                // pressed in at the force the brake left. Every other hold (shutdown, clutch-out,
                // stale wrench or feedback, lease) brakes alone, and the e-stop wins over all.
                let yielding = self.admittance.active()
                    && match self.force_hold {
                        Some(ForceHold::Braking) => braking_hold,
                        Some(ForceHold::SettlingUntil(until)) => {
                            self.state == SiteState::Stopped
                                && now_ns <= until
                                && self.admittance.pressed(wrench_tool)
                        }
                        None => false,
                    };
                if yielding {
                    let (q, x_asked) = self.yield_on(&q_brake, measured_q, wrench_tool, dt);
                    asked = Some(x_asked);
                    q
                } else {
                    q_brake
                }
            }
        };

        // 5. Safety.
        let q_cmd = if self.cfg.safety.enabled && !self.faulted {
            clamp_joints(
                &self.q_sent,
                &self.d_prev,
                &q_raw,
                self.chain.limits(),
                &self.cfg.safety,
                dt,
                &mut clamps,
            )
        } else {
            q_raw
        };
        let commanded = self.chain.fk_tool(&q_cmd);
        let d: Joints = std::array::from_fn(|i| q_cmd[i] - self.q_sent[i]);
        // Whatever cut the step (the box, the edge guard, the caps), the part of the shortfall
        // along this cycle's change of the yield stays unrealised in the stage. A release (the
        // yield shrinking) that the caps slow is slowed the same way: the arm then stays off
        // the surface a little longer, never closer.
        // (On a holding arm the box inside `yield_on` may cut it with no clamp flagged: always.)
        let cut = q_cmd != q_raw || guarded || clamps.any() || self.state != SiteState::Engaged;
        if let Some(a) = asked.filter(|_| cut) {
            self.admittance
                .keep_realised(&yield_before, &twist_between(&a, &commanded));
        }
        if self.state == SiteState::Engaged
            && (clamps.any() || q_cmd != q_raw || guarded || limit.is_some())
        {
            // Also after the edge guard scaled the step: the filter continues from what was
            // really sent, so it cannot wind up against the edge and jump on the way back.
            // The filter's own motion: what was sent minus the yield's change this cycle (a
            // yield moving the command is not the operator's velocity, and resyncing to it
            // would wind the filter's reference up along the contact normal).
            let y = *self.admittance.yield_twist();
            let twist = jac * Vector6::from(d) / dt - (y - yield_before) / dt;
            let unyielded = apply_twist(&commanded, &(-y));
            self.filter.get().resync(&unyielded, &twist);
        }
        if limit.is_some() {
            self.counters.edge_limited += 1;
        }
        self.count(&clamps, saturated);
        self.d_prev2 = self.d_prev;
        self.d_prev = d;
        self.q_sent = q_cmd;
        StepOutput {
            q_cmd,
            state: self.state,
            target: if self.state == SiteState::Engaged {
                self.target
            } else {
                None
            },
            commanded,
            gripper: self.gripper,
            event,
            clamps,
            filter_saturated: saturated,
            manipulability: w,
            limit,
        }
    }

    fn count(&mut self, c: &Clamps, saturated: bool) {
        let k = &mut self.counters;
        k.clamp_workspace += u64::from(c.workspace);
        k.clamp_joint_limit += u64::from(c.joint_limit);
        k.clamp_velocity += u64::from(c.velocity);
        k.clamp_acceleration += u64::from(c.acceleration);
        k.filter_saturated += u64::from(saturated);
    }

    /// `q` moved by this cycle's change of the admittance yield: the yield is stepped with the
    /// pose of `q` without the yield it already has as the desired pose (one DLS step). Also
    /// returns the pose asked for before the workspace box (as on the engaged path: what the
    /// box or the caps cut of the yield stays unrealised in the stage).
    fn yield_on(
        &mut self,
        q: &Joints,
        measured_q: &Joints,
        wrench_tool: &[f64; 6],
        dt: f64,
    ) -> (Joints, Isometry3<f64>) {
        let (fk, jac) = self.chain.fk_and_jacobian(q);
        let base = apply_twist(&fk, &(-self.admittance.yield_twist()));
        let measured = self.chain.fk_tool(measured_q);
        let y = self.admittance.step(wrench_tool, &base, &measured, dt);
        let mut x_des = apply_twist(&base, &y);
        let asked = x_des;
        // A push on a holding arm never carries it out of the workspace box either.
        if self.cfg.safety.enabled
            && let Some(b) = &self.cfg.safety.workspace
        {
            let mut p = x_des.translation.vector;
            if clamp_workspace(&mut p, &fk.translation.vector, b) {
                x_des.translation.vector = p;
            }
        }
        let lambda = self.damping.lambda(manipulability(&jac));
        let dq = dls_solve(&jac, &twist_between(&x_des, &fk), lambda);
        let q_out = std::array::from_fn(|i| q[i] + if dq[i].is_finite() { dq[i] } else { 0.0 });
        (q_out, asked)
    }

    /// Damped-least-squares IK from the last command toward `x_des`.
    fn ik(
        &self,
        x_des: &Isometry3<f64>,
        fk_cmd: &Isometry3<f64>,
        jac: &Matrix6<f64>,
        lambda: f64,
    ) -> Joints {
        let step = |q: &Joints, fk: &Isometry3<f64>, j: &Matrix6<f64>, l: f64| -> Joints {
            let dq = dls_solve(j, &twist_between(x_des, fk), l);
            std::array::from_fn(|i| q[i] + if dq[i].is_finite() { dq[i] } else { 0.0 })
        };
        if matches!(self.filter, Filter::None(_)) && self.cfg.safety.enabled {
            // With the safety layer (and so the edge guard) on, `none` moves straight at its
            // far target: one exact step along the line, at most a few mm, instead of
            // iterating to the target through joint space (a curve the guard would stop as
            // leaving the commanded direction).
            let e = twist_between(x_des, fk_cmd);
            let n_p = e.fixed_rows::<3>(0).norm() / NONE_SAFE_STEP_M;
            let n_r = e.fixed_rows::<3>(3).norm() / NONE_SAFE_STEP_RAD;
            let k = 1.0 / n_p.max(n_r).max(1.0);
            let dq = dls_solve(jac, &(e * k), lambda);
            return std::array::from_fn(|i| {
                self.q_sent[i] + if dq[i].is_finite() { dq[i] } else { 0.0 }
            });
        }
        let mut q = step(&self.q_sent, fk_cmd, jac, lambda);
        if matches!(self.filter, Filter::None(_)) {
            for _ in 1..NONE_IK_ITERATIONS {
                let (fk, j) = self.chain.fk_and_jacobian(&q);
                q = step(&q, &fk, &j, self.damping.lambda(manipulability(&j)));
            }
        }
        q
    }

    /// Applies one accepted command to the state machine; returns the event and, if the command
    /// carries a target for this epoch, `(target, sender stamp)`.
    fn process(
        &mut self,
        c: &Pending,
        fk_cmd: &Isometry3<f64>,
        jac: &Matrix6<f64>,
        now_ns: u64,
    ) -> (Option<PipelineEvent>, Option<(Isometry3<f64>, u64)>) {
        if self.active_op != Some(c.op) {
            return (None, None);
        }
        // A released clutch ends the engaged epoch whatever epoch number it carries (a client
        // may number its clutch changes): never keep driving on an operator's released clutch.
        if self.state == SiteState::Engaged && !c.engaged && c.epoch >= self.epoch {
            return (self.enter_hold(HoldReason::ClutchOut, now_ns), None);
        }
        // Only the registered epoch's commands act (older ones were accepted before it).
        if c.epoch != self.epoch {
            return (None, None);
        }
        let event;
        match self.state {
            SiteState::Engaged => {
                if !c.engaged {
                    return (self.enter_hold(HoldReason::ClutchOut, now_ns), None);
                }
                if self.begun {
                    event = None;
                } else {
                    self.begin_epoch(fk_cmd, jac);
                    event = Some(self.event(EventCode::Reanchored, now_ns));
                }
            }
            SiteState::Idle | SiteState::Stopped | SiteState::Holding => {
                // Outside `engaged` a live registered epoch has not begun (leaving `engaged`
                // ends the begun one).
                if !c.engaged || self.epoch_ended {
                    return (None, None);
                }
                if let Some(reason) = self.engage_inhibit {
                    // The epoch would engage into a hold condition: it ends unbegun, as if it had
                    // engaged and been held at once, but without the cycle of motion.
                    self.epoch_ended = true;
                    self.count_hold(reason);
                    return (Some(self.event(EventCode::Hold(reason), now_ns)), None);
                }
                self.begin_epoch(fk_cmd, jac);
                self.state = SiteState::Engaged;
                event = Some(self.event(EventCode::Engaged, now_ns));
            }
            SiteState::Fault | SiteState::Estop => return (None, None),
        }
        if let Some(g) = c.gripper {
            self.gripper = Some(g);
        }
        let Some(anchor) = self.anchor else {
            return (event, None);
        };
        let mut t = apply_delta(&anchor, &c.delta);
        if self.cfg.safety.enabled
            && let Some(b) = &self.cfg.safety.workspace
        {
            let mut p = t.translation.vector;
            if clamp_workspace(&mut p, &fk_cmd.translation.vector, b) {
                t.translation.vector = p;
                self.counters.clamp_workspace += 1;
            }
        }
        self.target = Some(t);
        (event, Some((t, c.t_ns)))
    }

    /// Engages the registered epoch: its anchor was captured when it registered; the filter
    /// continues from the last command sent (pose and velocity), so nothing jumps.
    fn begin_epoch(&mut self, fk_cmd: &Isometry3<f64>, jac: &Matrix6<f64>) {
        self.begun = true;
        self.brake = None;
        // The F/T bias is the wrench at clutch-in; the yield restarts (the last command, with
        // the yield it had, is where the filter starts).
        self.admittance.begin(&self.wrench_now);
        self.force_hold = None;
        let twist = jac * Vector6::from(self.d_prev) / self.cfg.cycle_s;
        self.filter.get().begin(fk_cmd, &twist);
    }
}
