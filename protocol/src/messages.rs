//! The messages of docs/CONTRACT.md §5. Field names are the external contract: add fields, never
//! rename.
//!
//! Units are SI (m, rad, s, N, N·m); quaternions are `[x, y, z, w]`; rotation deltas are rotation
//! vectors (axis × angle, rad) in the base frame; `t_ns` is nanoseconds since the Unix epoch on
//! the *sender's* clock. Unknown fields are tolerated on input (no `deny_unknown_fields`).
//! These types carry no behaviour beyond serde; checking lives in [`crate::validate`].

use serde::{Deserialize, Serialize};

/// Joint names of the RV-5AS, in order.
pub const JOINT_NAMES: [&str; 6] = ["j1", "j2", "j3", "j4", "j5", "j6"];

/// A displacement since clutch-in: `p` translation (m), `r` rotation vector (rad), base frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Delta {
    /// Translation in the base frame, m.
    pub p: [f64; 3],
    /// Rotation vector (axis × angle) in the base frame, rad.
    pub r: [f64; 3],
}

/// Operator → site, `teleop/{cell}/operator/{op}/cmd`, at the VR rate while engaged.
///
/// The target is `anchor ∘ delta`, where the anchor is the arm's measured pose when `epoch`
/// began. A new `epoch` means a new clutch-in (new anchor); `engaged=false` is clutch-out.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeltaCommand {
    /// Sending operator's id; must match the key's `{op}`.
    pub op: String,
    /// Strictly increasing per operator session; duplicates and reorders are dropped.
    pub seq: u64,
    /// Send time, ns since the Unix epoch on the operator's clock.
    pub t_ns: u64,
    /// Clutch epoch: increments at every clutch-in.
    pub epoch: u64,
    /// Clutch state.
    pub engaged: bool,
    /// Displacement since the clutch-in of `epoch`.
    pub delta: Delta,
    /// Gripper command, 0 open … 1 closed; absent means unchanged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gripper: Option<f64>,
    /// The operator's latency-ledger stamps (extension; absent from older operators).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stamps: Option<CmdStamps>,
}

/// Where a [`DeltaCommand`] was on the operator's clock (ns since the Unix epoch), for the
/// latency ledger: `t_ns` is the VR sample's time (its header stamp when usable), `rx_ns` when
/// the operator received the sample (for a keep-alive: when it re-sent), `pub_ns` when it
/// handed the command to Zenoh. `t_ns ≤ rx_ns ≤ pub_ns` for a well-behaved operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CmdStamps {
    /// Sample received by the operator, ns (operator clock).
    pub rx_ns: u64,
    /// Command published, ns (operator clock).
    pub pub_ns: u64,
}

/// Site → all, `teleop/{cell}/site/joint_states` (and `/site/joint_command` in recordings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointState {
    /// Sample time, ns since the Unix epoch (site clock).
    pub t_ns: u64,
    /// Sample counter.
    pub seq: u64,
    /// Joint names (`j1`..`j6`).
    pub name: Vec<String>,
    /// Joint positions, rad.
    pub position: Vec<f64>,
    /// Joint velocities, rad/s.
    pub velocity: Vec<f64>,
}

/// Site → all, `teleop/{cell}/site/wrench`: force (N) and torque (N·m) in `frame` (`tool`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Wrench {
    /// Sample time, ns since the Unix epoch (site clock).
    pub t_ns: u64,
    /// Frame of the vectors, `tool`.
    pub frame: String,
    /// Force, N.
    pub force: [f64; 3],
    /// Torque, N·m.
    pub torque: [f64; 3],
}

/// A pose: position `p` (m) and unit quaternion `q` (`[x, y, z, w]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position, m.
    pub p: [f64; 3],
    /// Orientation quaternion `[x, y, z, w]`.
    pub q: [f64; 4],
}

/// Site → all, `teleop/{cell}/site/ee_pose`: end-effector poses in `frame` (`base`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EePose {
    /// Sample time, ns since the Unix epoch (site clock).
    pub t_ns: u64,
    /// Frame, `base`.
    pub frame: String,
    /// Measured tool pose (FK of encoder feedback).
    pub measured: Pose,
    /// The operator's target `anchor ∘ delta`, if engaged.
    pub target: Option<Pose>,
    /// The filtered pose last sent to the controller, if any.
    pub commanded: Option<Pose>,
}

/// The robot site's state (docs/CONTRACT.md §6.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SiteState {
    /// No lease or not engaged.
    Idle,
    /// Lease held, clutch in, fresh commands.
    Engaged,
    /// Watchdog or clutch-out: decelerating to rest, servoing the last pose.
    Holding,
    /// At rest after a hold; resuming needs a new clutch epoch.
    Stopped,
    /// Controller alarm or link loss; needs an explicit reset.
    Fault,
    /// Emergency stop; needs an explicit reset.
    Estop,
}

impl SiteState {
    /// The contract spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Idle => "idle",
            Self::Engaged => "engaged",
            Self::Holding => "holding",
            Self::Stopped => "stopped",
            Self::Fault => "fault",
            Self::Estop => "estop",
        }
    }
}

/// The motion filter selected at the site (docs/CONTRACT.md §6.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FilterKind {
    /// Algorithm 1 of the paper, as published.
    Paper,
    /// Our filter: noise filter, deadband, velocity law, configuration-aware limit, jerk limit.
    #[default]
    Smooth,
    /// Pass-through; evaluation only, refused with a real controller.
    None,
}

impl FilterKind {
    /// The contract spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Smooth => "smooth",
            Self::None => "none",
        }
    }
}

impl std::str::FromStr for FilterKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Self::Paper),
            "smooth" => Ok(Self::Smooth),
            "none" => Ok(Self::None),
            other => Err(format!(
                "unknown filter {other:?}; expected paper, smooth or none"
            )),
        }
    }
}

/// Who holds the lease, and until when (site clock, ns since the Unix epoch).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaseInfo {
    /// Holder's operator id.
    pub holder: String,
    /// Expiry, ns since the Unix epoch, site clock.
    pub expires_ns: u64,
}

/// A fault or hold reason: a stable `code` and a human `message`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FaultInfo {
    /// Stable machine-readable code, e.g. `controller_alarm`, `link_lost`.
    pub code: String,
    /// Human-readable text.
    pub message: String,
}

/// One-way operator → site latency, ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatencyMs {
    /// Latest command's latency.
    pub last: f64,
    /// Median over the window.
    pub p50: f64,
    /// 99th percentile over the window.
    pub p99: f64,
}

/// Which controller the site talks to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// The built-in controller simulator.
    Sim,
    /// A real MELFA controller.
    Melfa,
}

/// Controller link summary.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ControllerInfo {
    /// `sim` or `melfa`.
    pub kind: ControllerKind,
    /// Control cycle, ms (3.5 on a CR800-D).
    pub cycle_ms: f64,
    /// Whether replies are arriving.
    pub connected: bool,
    /// The controller's real cycle, ms, measured from its reply times (extension; `null` until
    /// enough replies were seen). The site warns when it differs from `cycle_ms` by more than 2 %.
    #[serde(default)]
    pub cycle_ms_measured: Option<f64>,
}

/// Monotonic counters since the site started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Counters {
    /// Commands accepted into the pipeline.
    pub accepted: u64,
    /// Commands dropped by the stale gate.
    pub stale: u64,
    /// Messages that failed decoding or validation.
    pub invalid: u64,
    /// Commands from an operator that does not hold the lease.
    pub unauthorized: u64,
    /// Commands with `seq` not above the last accepted one.
    pub duplicate: u64,
    /// Watchdog holds entered.
    pub watchdog_holds: u64,
    /// Controller replies missed.
    pub missed_replies: u64,
    /// Faults entered.
    pub faults: u64,
    /// Commands from the lease holder that could not move the arm because its clock offset was
    /// unknown (extension, docs/CONTRACT.md §6.2; absent from older sites).
    #[serde(default)]
    pub unsynced: u64,
    /// Epochs refused because their first command was far from the origin (`epoch_not_at_origin`,
    /// extension, docs/CONTRACT.md §6.1).
    #[serde(default)]
    pub epoch_not_at_origin: u64,
    /// Recorder entries dropped because its byte budget was full (extension).
    #[serde(default)]
    pub recorder_dropped: u64,
}

/// Site → all, `teleop/{cell}/site/status`, at ≥ 5 Hz and on every state change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteStatus {
    /// Sample time, ns since the Unix epoch (site clock).
    pub t_ns: u64,
    /// Current state.
    pub state: SiteState,
    /// Selected filter.
    pub filter: FilterKind,
    /// Current lease, if any.
    pub lease: Option<LeaseInfo>,
    /// Active fault (state `fault`/`estop`) or hold reason, if any.
    pub fault: Option<FaultInfo>,
    /// Lease holder's one-way latency, if measured.
    pub latency_ms: Option<LatencyMs>,
    /// Latency-aware speed scale in [0, 1].
    pub speed_scale: f64,
    /// Controller link.
    pub controller: ControllerInfo,
    /// Counters.
    pub counters: Counters,
    /// Whether the lease holder's clock offset is known (extension; absent from older sites).
    #[serde(default)]
    pub clock_synced: bool,
    /// Whether the force watchdog has a live wrench source (extension): `false` means force
    /// monitoring is off (no F/T monitor) or blind (its samples stopped), and `Wrench` is not
    /// published.
    #[serde(default)]
    pub force_monitoring: bool,
    /// Why the arm is being slowed or stopped at the edge of what it can do, if it is
    /// (extension): `singularity`, `reach`, `joint_limit`, `workspace`, `branch`; `null` when not.
    #[serde(default)]
    pub limit: Option<String>,
    /// The latency ledger over the last seconds (extension): p50/p99 per stage from the
    /// VR sample to the measured motion; `null` when no command went through.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ledger_ms: Option<LedgerMs>,
    /// The contact mode (extension, docs/CONTRACT.md §6.3a): `off` or `stiffness`; absent from
    /// older sites.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub contact: Option<String>,
    /// One entry per configured camera (extension; empty when the site has none).
    #[serde(default)]
    pub cameras: Vec<crate::camera::CameraStatus>,
    /// The camera delay ledger per camera name: p50/p99 of each stage from capture to a
    /// viewer's draw, over the last seconds of draw reports (extension); absent when no viewer
    /// reported a draw.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_ms: Option<std::collections::BTreeMap<String, crate::camera::CameraLedgerMs>>,
}

/// The latency ledger in [`SiteStatus`]: per stage, in order from the hand to the arm
/// (`vr_to_operator`, `operator`, `network`, `site_queue`, `cycle_to_move`, `filter`, `servo`), ms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LedgerMs {
    /// Commands in the window.
    pub n: u64,
    /// Stages that happened in the window, in order.
    pub stages: Vec<StageMs>,
    /// Median of the whole (sample → motion, the sum of the stages), ms.
    pub whole_p50: f64,
    /// 99th percentile of the whole, ms.
    pub whole_p99: f64,
}

/// One ledger stage's percentiles, ms.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageMs {
    /// Stage name.
    pub stage: String,
    /// Median, ms.
    pub p50: f64,
    /// 99th percentile, ms.
    pub p99: f64,
}

/// Anyone → site, `teleop/{cell}/estop`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EStop {
    /// Who pressed it (operator id or tool name).
    pub source: String,
    /// Free text.
    pub reason: String,
    /// Sender's clock, ns since the Unix epoch.
    pub t_ns: u64,
}

/// Reply of the `teleop/{cell}/site/lease` queryable.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LeaseReply {
    /// Whether the requested action succeeded.
    pub granted: bool,
    /// Holder after the action, if any.
    pub holder: Option<String>,
    /// Expiry, ns since the Unix epoch, site clock.
    pub expires_ns: Option<u64>,
    /// Why not granted.
    pub reason: Option<String>,
}

/// Kind of a [`SiteEvent`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// Controller alarm or link loss.
    Fault,
    /// A watchdog tripped (stale stream, latency, force, liveliness).
    Watchdog,
    /// Lease granted, released or revoked.
    Lease,
    /// Emergency stop.
    Estop,
    /// State change.
    State,
    /// Fault or e-stop cleared.
    Reset,
    /// A camera failed or came back (extension; the site keeps driving either way).
    Camera,
}

/// Site → all, `teleop/{cell}/site/events`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteEvent {
    /// Time, ns since the Unix epoch (site clock).
    pub t_ns: u64,
    /// Event kind.
    pub kind: EventKind,
    /// Stable machine-readable code, e.g. `command_timeout`, `lease_granted`.
    pub code: String,
    /// Human-readable text.
    pub message: String,
    /// State after the event.
    pub state: SiteState,
    /// The operator the event concerns, if one (extension; e.g. whose epoch was refused with
    /// `epoch_not_at_origin`, so its agent can clutch out); `null` when none.
    #[serde(default)]
    pub op: Option<String>,
}

/// Reply of the operator's `…/operator/{op}/clock` queryable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClockReply {
    /// The operator's clock when it answered, ns since the Unix epoch.
    pub t_ns: u64,
}
