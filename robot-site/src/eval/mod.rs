//! Offline lockstep evaluation (docs/CONTRACT.md §8 `eval`) of the stack that ships: the synthetic
//! operator, the site's intake, the control cycle and the driver's shaper against the
//! controller-simulator core, all on one injected clock with no sockets and no threads, so a run
//! is deterministic for its seed and runs far faster than real time.
//!
//! Per controller cycle (3.5 ms), in the live order: the operator's world ([`world`]) up to now
//! — VR ticks (90 Hz with jitter) mapped to `DeltaCommand`s, sent as JSON over a seeded
//! [`Profile`] link (delay, jitter, loss, so reordering), received by the site's `Desk` (lease,
//! clock sync, stale gate, latency window) whose signals reach the control cycle's atomics; then
//! the very [`ControlCycle::step`] the live control thread runs (`site::cycle`); then, 3/5 of a
//! cycle later as the live driver does, the in-process driver side ([`plant`]): the step shaper,
//! the 196-byte MOVE, the simulator's reply whose FB_JOINT is the next cycle's feedback.
//! A simulator alarm stops the replies: after 20 missed the link is lost and the site faults, as
//! live; the operator asks for a reset (R3 reset + handshake), the run continues, and the
//! operator must clutch in again.
//!
//! The simulator's world is the task's: the table plane and the fixtures present at the task
//! time of each cycle ([`Task::fixtures`]: stacks, hole bottoms, plates), so contact tasks make
//! contact; `RunSpec::contact` is the site's `[contact]` for the run.
//!
//! `run_eval` spreads the independent runs over a rayon pool (`--threads`): each run builds its
//! own pipeline, simulator and seeded operator from its `RunSpec` alone and shares nothing
//! mutable, and results are collected in (variant, task, seed) order, so the output is
//! bit-identical whatever the thread count.
//!
//! Must never read a clock or touch the network.

pub mod ghost;
pub mod ledger_check;
pub mod link;
pub mod plant;
pub mod world;

#[cfg(test)]
mod equivalence;

use std::io::Write;
use std::net::SocketAddr;

use teleop_operator::tasks::layout::{Fixture, TABLE_Z_M};
use teleop_operator::tasks::{Task, TaskName, VrSource};
use teleop_protocol::messages::FilterKind;

pub use link::{Profile, VR_RATE_HZ};
use plant::EvalPlant;
use world::World;

use crate::kinematics::Chain;
use crate::melfa::driver::DriverConfig;
use crate::melfa::sim::{Aabb, SimConfig, SimCore};
use crate::metrics::report::{
    EventSample, JointSample, PoseSample, RunInfo, Series, TaskMetrics, WrenchSample, compute,
};
use crate::pipeline::{
    ContactConfig, EventCode, HoldReason, Pipeline, PipelineConfig, PipelineEvent, SmoothConfig,
};
use crate::site::control::{ControlEvent, ControlShared, WallClock};
use crate::site::cycle::{ControlCycle, ControllerPort};

/// Evaluation failures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// A filter variant name is unknown.
    #[error(
        "unknown filter variant {0:?}; expected none, paper, paper+safety, smooth, smooth-safety, \
         or smooth~TUNE with TUNE one of slow, no-notch-4hz, no-notch, no-euro, no-deadband, \
         no-gate, no-tracker, no-otg"
    )]
    Variant(String),
    /// A link profile name is unknown.
    #[error("unknown link profile {0:?}; expected lan, wan or wifi")]
    Profile(String),
    /// A task name is unknown.
    #[error("unknown task {0:?}")]
    Task(String),
    /// A contact mode name is unknown.
    #[error("unknown contact mode {0:?}; expected off or stiffness")]
    ContactMode(String),
    /// Model construction.
    #[error("robot model: {0}")]
    Kinematics(#[from] crate::kinematics::KinematicsError),
    /// Simulator construction.
    #[error("simulator: {0}")]
    Sim(#[from] crate::melfa::sim::SimError),
    /// Pipeline construction.
    #[error("pipeline: {0}")]
    Pipeline(#[from] crate::pipeline::ConfigError),
    /// The `[contact]` of the run.
    #[error("contact: {0}")]
    Contact(#[from] crate::pipeline::ContactSwitchError),
    /// Output.
    #[error("output: {0}")]
    Io(#[from] std::io::Error),
    /// The in-process driver side.
    #[error("driver: {0}")]
    Driver(#[from] crate::melfa::driver::DriverError),
    /// The operator's ids.
    #[error("operator id: {0}")]
    Id(#[from] teleop_protocol::IdError),
    /// The worker pool could not be started.
    #[error("eval worker pool: {0}")]
    Pool(#[from] rayon::ThreadPoolBuildError),
    /// The `--config` file, or a key of it eval cannot use.
    #[error("{0}")]
    Config(#[from] crate::config::ConfigError),
}

/// A filter with the safety layer on or off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Variant {
    /// Filter.
    pub filter: FilterKind,
    /// Safety layer.
    pub safety: bool,
    /// The `smooth` parameters the run uses (ignored by the other filters).
    pub tune: SmoothTune,
}

/// `smooth` parameter sets for comparisons in one run: `smooth~slow` is a slower set
/// ([`SmoothConfig::slow`]), `smooth~no-notch-4hz` the filter without its tremor notch and with
/// the feed-forward low-passed at 4 Hz; the other `no-*` sets take one stage of today's filter
/// out (`no-notch`: the tremor notch alone; its share of the lag or of the contact force is what
/// they change).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SmoothTune {
    /// Today's defaults ([`SmoothConfig::default`]).
    #[default]
    Current,
    /// The slower set, [`SmoothConfig::slow`]: gain 5 /s, `v_max` 0.25 m/s, jerk 20 m/s³, a
    /// 30 mm glitch gate, no tremor notch, 4 Hz feed-forward.
    Slow,
    /// One Euro off (cut-offs far above the sample rate: the filter passes the samples).
    NoEuro,
    /// Deadband off (zero radius, no hysteresis).
    NoDeadband,
    /// Glitch gate off (no jump counts as a glitch).
    NoGate,
    /// The P tracker made stiff (gain 100 /s on both channels).
    NoTracker,
    /// The OTG's jerk and acceleration limits lifted (1e6).
    NoOtg,
    /// The tremor notch off and the feed-forward low-passed at 4 Hz instead of 6 Hz.
    NoNotch4Hz,
    /// The tremor notch off (everything else as today).
    NoNotch,
}

impl SmoothTune {
    const NAMES: [(&'static str, SmoothTune); 8] = [
        ("slow", SmoothTune::Slow),
        ("no-notch-4hz", SmoothTune::NoNotch4Hz),
        ("no-notch", SmoothTune::NoNotch),
        ("no-euro", SmoothTune::NoEuro),
        ("no-deadband", SmoothTune::NoDeadband),
        ("no-gate", SmoothTune::NoGate),
        ("no-tracker", SmoothTune::NoTracker),
        ("no-otg", SmoothTune::NoOtg),
    ];

    /// The name after `smooth~`, or `None` for today's defaults.
    pub fn name(self) -> Option<&'static str> {
        Self::NAMES
            .iter()
            .find(|(_, t)| *t == self)
            .map(|(n, _)| *n)
    }

    /// These parameters applied to `base`.
    pub fn apply(self, base: &SmoothConfig) -> SmoothConfig {
        let mut c = base.clone();
        match self {
            SmoothTune::Current => {}
            SmoothTune::Slow => c = SmoothConfig::slow(),
            SmoothTune::NoNotch4Hz => {
                c.tremor_notch_hz = 0.0;
                c.ff_cutoff_hz = 4.0;
            }
            SmoothTune::NoNotch => c.tremor_notch_hz = 0.0,
            SmoothTune::NoEuro => {
                c.euro_mincutoff_pos_hz = 1e4;
                c.euro_mincutoff_rot_hz = 1e4;
            }
            SmoothTune::NoDeadband => {
                c.deadband_on_m = 0.0;
                c.deadband_off_m = 0.0;
                c.deadband_on_rad = 0.0;
                c.deadband_off_rad = 0.0;
            }
            SmoothTune::NoGate => {
                c.glitch_jump_m = 1e3;
                c.glitch_jump_rad = 1e3;
            }
            SmoothTune::NoTracker => {
                c.k_pos_per_s = 100.0;
                c.k_rot_per_s = 100.0;
            }
            SmoothTune::NoOtg => {
                c.a_max_m_s2 = 1e6;
                c.alpha_max_rad_s2 = 1e6;
                c.j_max_m_s3 = 1e6;
                c.j_rot_max_rad_s3 = 1e6;
            }
        }
        c
    }
}

impl Variant {
    /// A variant with today's `smooth` parameters.
    pub fn new(filter: FilterKind, safety: bool) -> Self {
        Variant {
            filter,
            safety,
            tune: SmoothTune::Current,
        }
    }

    /// Label used in tables: `paper`, `paper+safety`, `smooth`, `smooth~slow`, …
    pub fn label(&self) -> String {
        let f = match (self.filter, self.tune.name()) {
            (FilterKind::Smooth, Some(t)) => format!("smooth~{t}"),
            _ => self.filter.as_str().to_owned(),
        };
        match (self.filter, self.safety) {
            (FilterKind::Smooth, true) => f,
            (FilterKind::Smooth, false) => format!("{f}-safety"),
            (_, true) => format!("{f}+safety"),
            (_, false) => f,
        }
    }
}

/// Parses `none,paper,paper+safety,smooth`: `none` and `paper` run as published (safety off),
/// `smooth` with safety on; `+safety` / `-safety` override.
pub fn parse_variants(s: &str) -> Result<Vec<Variant>, EvalError> {
    s.split(',')
        .map(str::trim)
        .filter(|x| !x.is_empty())
        .map(|x| {
            let (name, safety) = if let Some(n) = x.strip_suffix("+safety") {
                (n, Some(true))
            } else if let Some(n) = x.strip_suffix("-safety") {
                (n, Some(false))
            } else {
                (x, None)
            };
            let (name, tune) = match name.split_once('~') {
                Some(("smooth", t)) => {
                    let tune = SmoothTune::NAMES
                        .iter()
                        .find(|(n, _)| *n == t)
                        .map(|(_, tune)| *tune)
                        .ok_or_else(|| EvalError::Variant(x.into()))?;
                    ("smooth", tune)
                }
                Some(_) => return Err(EvalError::Variant(x.into())),
                None => (name, SmoothTune::Current),
            };
            let filter: FilterKind = name.parse().map_err(|_| EvalError::Variant(x.into()))?;
            let safety = safety.unwrap_or(filter == FilterKind::Smooth);
            Ok(Variant {
                filter,
                safety,
                tune,
            })
        })
        .collect()
}

/// Parses `lan`, `wan` or `wifi` (`eval --profile`).
pub fn parse_profile(s: &str) -> Result<Profile, EvalError> {
    Profile::parse(s).ok_or_else(|| EvalError::Profile(s.into()))
}

/// Parses `--contact`: `off` or `stiffness`.
pub fn parse_contact_mode(s: &str) -> Result<crate::pipeline::ContactMode, EvalError> {
    match s.trim() {
        "off" => Ok(crate::pipeline::ContactMode::Off),
        "stiffness" => Ok(crate::pipeline::ContactMode::Stiffness),
        o => Err(EvalError::ContactMode(o.into())),
    }
}

/// Parses `all` or a comma-separated list of task names.
pub fn parse_tasks(s: &str) -> Result<Vec<TaskName>, EvalError> {
    if s.trim() == "all" {
        return Ok(TaskName::ALL.to_vec());
    }
    s.split(',')
        .map(str::trim)
        .filter(|x| !x.is_empty())
        .map(|x| x.parse().map_err(|_| EvalError::Task(x.into())))
        .collect()
}

/// `eval --filters` when neither it nor `--config` is given.
pub const DEFAULT_FILTERS: &str = "none,paper,paper+safety,smooth";

/// What an `eval` runs, from its command line: the pipeline every variant starts from, the
/// site's `[contact]`, and the variants.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// The `[pipeline]` each variant starts from (each sets `filter` and `safety.enabled`).
    pub base: PipelineConfig,
    /// `[contact]` of every run.
    pub contact: ContactConfig,
    /// The variants, in order.
    pub variants: Vec<Variant>,
}

impl EvalPlan {
    /// `--config FILE`, `--filters` and `--contact` as given. The file is the site's
    /// configuration, parsed and validated like `run`'s ([`SiteConfig::effective`]); eval uses
    /// its `[pipeline]` and `[contact]` and refuses, by name, any other key the file sets
    /// ([`check_eval_config`]). Without `--filters`, a file's own configuration is the one
    /// variant run (its filter and safety switch); without either, [`DEFAULT_FILTERS`].
    /// `--contact` sets the mode over the file's `[contact]`.
    ///
    /// [`SiteConfig::effective`]: crate::config::SiteConfig::effective
    pub fn from_args(
        config: Option<&std::path::Path>,
        filters: Option<&str>,
        contact: Option<&str>,
    ) -> Result<Self, EvalError> {
        let site = match config {
            Some(path) => {
                let cfg = crate::config::SiteConfig::effective(
                    Some(path),
                    &crate::config::Overrides::default(),
                )?;
                check_eval_config(&cfg)?;
                Some(cfg)
            }
            None => None,
        };
        let (base, mut contact_cfg) = match &site {
            Some(c) => (c.pipeline.clone(), c.contact.clone()),
            None => (PipelineConfig::default(), ContactConfig::default()),
        };
        if let Some(m) = contact {
            contact_cfg.mode = parse_contact_mode(m)?;
        }
        let variants = match (filters, &site) {
            (Some(f), _) => parse_variants(f)?,
            (None, Some(c)) => vec![Variant::new(c.pipeline.filter, c.pipeline.safety.enabled)],
            (None, None) => parse_variants(DEFAULT_FILTERS)?,
        };
        Ok(EvalPlan {
            base,
            contact: contact_cfg,
            variants,
        })
    }
}

/// Eval runs the pipeline, the driver's side and the simulator in-process on the CR800-D cycle
/// (3.5 ms), in an empty world or the tasks' fixtures: of the site's configuration it uses
/// `[pipeline]` and `[contact]`. Any other key set in the file is refused by name.
pub fn check_eval_config(cfg: &crate::config::SiteConfig) -> Result<(), EvalError> {
    use crate::config::key_in;
    cfg.refuse_unused("eval", |k| {
        (!(key_in(k, "pipeline") || key_in(k, "contact"))).then_some(
            "eval runs the pipeline and the simulator in-process, in lockstep on the 3.5 ms \
             cycle, and takes only [pipeline] and [contact] from the file",
        )
    })?;
    Ok(())
}

/// One run's parameters.
#[derive(Debug, Clone)]
pub struct RunSpec {
    /// Task.
    pub task: TaskName,
    /// Synthetic-operator seed.
    pub seed: u64,
    /// Filter and safety.
    pub variant: Variant,
    /// Cut the run after this many seconds.
    pub max_s: Option<f64>,
    /// One-way delay of every message, ns, for [`run_one`] (a [`Profile::Fixed`] link);
    /// [`run_one_profile`] takes its profile instead.
    pub latency_ns: u64,
    /// The site's `[contact]` (default: stiffness mode).
    pub contact: ContactConfig,
    /// The simulator's world holds the table and the task's fixtures as the task reaches them
    /// (`true`, `--fixtures`: contact tasks touch them, docs/CONTACT.md) or is empty (`false`,
    /// what `eval` and `demo` run without `--fixtures`).
    pub fixtures: bool,
}

/// The simulator world of a task at one instant: the table and the fixtures present.
pub fn task_world(fixtures: &[Fixture], present: u128) -> crate::melfa::sim::World {
    crate::melfa::sim::World {
        table_z_m: Some(TABLE_Z_M),
        boxes: fixtures
            .iter()
            .enumerate()
            .filter(|(i, _)| *i < 128 && (present >> i) & 1 == 1)
            .map(|(_, f)| Aabb {
                min_m: f.min_m,
                max_m: f.max_m,
            })
            .collect(),
    }
}

/// Which of `fixtures` are present at task time `t_s`, as a bit set (the first 128).
pub fn present_fixtures(fixtures: &[Fixture], t_s: f64) -> u128 {
    fixtures
        .iter()
        .take(128)
        .enumerate()
        .filter(|(_, f)| f.present_at(t_s))
        .fold(0u128, |m, (i, _)| m | 1 << i)
}

/// Which fixtures are in the world: `present` (the script's clock) less those that would appear
/// around the tool point `tool_m` while the arm stands still. The script's clock puts the column
/// "built so far" in place at the next reach; when a force hold kept the arm at the previous
/// release point, the block it never let go of is still in the gripper, so the column does not
/// have it until the tool is clear (it used to appear around the stopped tool, and the simulator
/// took the sudden penetration for a collision: block-stacking, 13 s after the hold). Only an
/// arm standing still defers a fixture (`arm_stopped`: its measured tool speed below 1 mm/s
/// when the fixture is due, in any site state); an arm moving where a fixture appears meets
/// it. Returns `(in the world, deferred)`; a deferred fixture appears as soon as the tool is
/// clear of it. Only the tool point is tested.
pub fn appearing_clear_of(
    fixtures: &[Fixture],
    present: u128,
    before: u128,
    deferred: u128,
    tool_m: &[f64; 3],
    arm_stopped: bool,
) -> (u128, u128) {
    let (mut world, mut held) = (present, 0u128);
    for (i, f) in fixtures.iter().take(128).enumerate() {
        let bit = 1u128 << i;
        let due = present & bit != 0 && before & bit == 0;
        let inside = (0..3).all(|k| tool_m[k] >= f.min_m[k] && tool_m[k] <= f.max_m[k]);
        if due && inside && (arm_stopped || deferred & bit != 0) {
            world &= !bit;
            held |= bit;
        }
    }
    (world, held)
}

/// Below this measured tool speed the arm stands still for [`appearing_clear_of`], m/s.
const STILL_M_S: f64 = 0.001;

/// Faults after which a run is abandoned.
pub const MAX_FAULTS: u64 = 50;

/// The driver sends this far after the control cycle's wake-up: the live control thread wakes
/// `PHASE_NUM / PHASE_DEN` of a cycle after a send (`site::control`'s phase lock), so the next
/// send is the rest of the cycle later.
const SEND_AFTER_WAKE_NUM: u64 = crate::site::control::PHASE_DEN - crate::site::control::PHASE_NUM;
const SEND_AFTER_WAKE_DEN: u64 = crate::site::control::PHASE_DEN;

/// Arbitrary fixed origins: monotonic 1 s, wall clock 2026-01-01.
const T0_MONO_NS: u64 = 1_000_000_000;
const T0_WALL_NS: u64 = 1_767_225_600_000_000_000;

/// One run, set up: the control cycle, the plant, the operator's world, the shared queues.
pub(crate) struct Setup {
    pub(crate) cycle: ControlCycle,
    pub(crate) plant: EvalPlant,
    pub(crate) world: World,
    pub(crate) shared: ControlShared,
    pub(crate) clock: WallClock,
    pub(crate) chain: Chain,
    pub(crate) cycle_ns: u64,
    pub(crate) t0_mono_ns: u64,
    pub(crate) n_cycles: u64,
    pub(crate) fixtures: Vec<Fixture>,
}

impl Setup {
    /// The run of `spec` over `profile`, with the driver side of `dcfg`.
    pub(crate) fn new(
        spec: &RunSpec,
        profile: Profile,
        base: &PipelineConfig,
        dcfg: &DriverConfig,
    ) -> Result<Self, EvalError> {
        let chain = Chain::rv5as()?;
        let mut sim_cfg = SimConfig::default();
        let task = Task::new(spec.task, spec.seed, chain.fk_tool(&sim_cfg.initial_q_rad));
        let fixtures = if spec.fixtures {
            task.fixtures().to_vec()
        } else {
            Vec::new()
        };
        sim_cfg.world = if spec.fixtures {
            task_world(&fixtures, present_fixtures(&fixtures, 0.0))
        } else {
            crate::melfa::sim::World::default()
        };
        let cycle_ns = sim_cfg.cycle.as_nanos() as u64;
        let sim = SimCore::new(sim_cfg)?;
        let plant = EvalPlant::new(sim, dcfg, T0_MONO_NS)?;
        let mut cfg = base.clone();
        cfg.filter = spec.variant.filter;
        cfg.safety.enabled = spec.variant.safety;
        cfg.smooth = spec.variant.tune.apply(&base.smooth);
        cfg.cycle_s = cycle_ns as f64 * 1e-9;
        let mut pipeline = Pipeline::new(cfg, chain.clone())?;
        pipeline.set_contact(&spec.contact)?;
        let q0 = plant.initial_q_rad();
        let cycle = ControlCycle::new(pipeline, &q0, cycle_ns, None);
        let duration_s = spec
            .max_s
            .map_or(task.duration_s(), |m| m.min(task.duration_s()));
        let clock = WallClock::with_offset(T0_WALL_NS as i128 - T0_MONO_NS as i128);
        let world = World::new(task, profile, spec.seed, T0_MONO_NS, clock)?;
        Ok(Setup {
            cycle,
            plant,
            world,
            shared: ControlShared::new(),
            clock,
            chain,
            cycle_ns,
            t0_mono_ns: T0_MONO_NS,
            n_cycles: (duration_s * 1e9 / cycle_ns as f64).ceil() as u64,
            fixtures,
        })
    }
}

/// How long after a control cycle's wake-up the driver sends, ns.
pub(crate) fn send_after_wake_ns(cycle_ns: u64) -> u64 {
    cycle_ns * SEND_AFTER_WAKE_NUM / SEND_AFTER_WAKE_DEN
}

/// The driver the site starts on the embedded simulator: [`DriverConfig::new`] at the
/// simulator's cycle (its step shaper limits, coast and link-loss counts). A test may switch
/// `clamp_steps` off to run without the shaper.
pub fn eval_driver_config() -> DriverConfig {
    DriverConfig::new(SocketAddr::from(([127, 0, 0, 1], 10_000)))
        .with_cycle(SimConfig::default().cycle)
}

/// Runs one task in lockstep with every command delayed by exactly `spec.latency_ns`
/// ([`Profile::Fixed`]); returns its metrics and the recorded series.
pub fn run_one(spec: &RunSpec, base: &PipelineConfig) -> Result<(TaskMetrics, Series), EvalError> {
    run_one_profile(spec, Profile::Fixed(spec.latency_ns), base)
}

/// Runs one task in lockstep over the link `profile` (`spec.latency_ns` is not used).
pub fn run_one_profile(
    spec: &RunSpec,
    profile: Profile,
    base: &PipelineConfig,
) -> Result<(TaskMetrics, Series), EvalError> {
    run_with(spec, profile, base, &eval_driver_config())
}

/// [`run_one_profile`] with the driver side of `dcfg` (e.g. without the step shaper).
pub fn run_with(
    spec: &RunSpec,
    profile: Profile,
    base: &PipelineConfig,
    dcfg: &DriverConfig,
) -> Result<(TaskMetrics, Series), EvalError> {
    run_traced(spec, profile, base, dcfg, None, None)
}

/// The ledger check on one run (today's pipeline defaults, the eval's driver): the run's
/// metrics and its ledger against the hand-to-motion delay measured from the run's ground truth
/// ([`ledger_check`]).
pub fn run_ledger_check(
    spec: &RunSpec,
    profile: Profile,
) -> Result<(TaskMetrics, ledger_check::LedgerCheck), EvalError> {
    let mut probe = ledger_check::LedgerProbe::default();
    let (m, series) = run_traced(
        spec,
        profile,
        &PipelineConfig::default(),
        &eval_driver_config(),
        None,
        Some(&mut probe),
    )?;
    Ok((m, probe.finish(&series)))
}

/// The run; `trace` gets the joints of every MOVE sent, at wire precision, and `probe` the
/// ledger's entries and the hand path.
pub(crate) fn run_traced(
    spec: &RunSpec,
    profile: Profile,
    base: &PipelineConfig,
    dcfg: &DriverConfig,
    mut trace: Option<&mut Vec<[f32; 6]>>,
    mut probe: Option<&mut ledger_check::LedgerProbe>,
) -> Result<(TaskMetrics, Series), EvalError> {
    let Setup {
        mut cycle,
        mut plant,
        mut world,
        shared,
        clock,
        chain,
        cycle_ns,
        t0_mono_ns: t0_mono,
        n_cycles,
        fixtures,
    } = Setup::new(spec, profile, base, dcfg)?;
    let mut present = present_fixtures(&fixtures, 0.0);
    let (mut deferred, mut arm_stopped) = (0u128, false);
    let send_after_ns = send_after_wake_ns(cycle_ns);
    let mut series = Series {
        info: RunInfo {
            task: Some(spec.task.as_str().to_owned()),
            seed: Some(spec.seed),
            filter: Some(spec.variant.filter.as_str().to_owned()),
            safety: Some(spec.variant.safety),
            version: Some(env!("CARGO_PKG_VERSION").to_owned()),
            config: None,
        },
        t0_ns: clock.wall_ns(t0_mono),
        ..Series::default()
    };
    let dt_s = cycle_ns as f64 * 1e-9;
    let mut q_cmd_prev = plant.initial_q_rad();
    let mut faults = 0u64;

    for k in 0..n_cycles {
        let now = t0_mono + k * cycle_ns;
        let t_s = (now - t0_mono) as f64 * 1e-9;
        // The task's world as of now (a stack grows, a hole appears).
        let mut p = present_fixtures(&fixtures, t_s);
        if let Some(tool) = series.measured.last() {
            (p, deferred) =
                appearing_clear_of(&fixtures, p, present, deferred, &tool.p_m, arm_stopped);
        }
        if p != present {
            present = p;
            plant.set_world(task_world(&fixtures, present));
        }
        // The async side up to now, then the one control cycle the live thread runs.
        world.advance_to(now, &shared);
        let out = cycle.step(now, clock.wall_ns(now), &mut plant, &shared);
        while let Some(e) = shared.events.pop() {
            match e {
                ControlEvent::LinkLost { .. } => {
                    faults += 1;
                    series.events.push(EventSample {
                        t_ns_rel: now - t0_mono,
                        kind: "fault".into(),
                        code: "link_lost".into(),
                    });
                }
                // The alarm the driver read after the link loss names the fault.
                ControlEvent::Alarm { number, .. } => {
                    let code = format!("controller_alarm_{number}");
                    match series.events.last_mut() {
                        Some(last) if last.kind == "fault" && last.code == "link_lost" => {
                            last.code = code;
                        }
                        _ => {
                            faults += 1;
                            series.events.push(EventSample {
                                t_ns_rel: now - t0_mono,
                                kind: "fault".into(),
                                code,
                            });
                        }
                    }
                }
                // The force watchdog's holds (the contact metrics count them).
                ControlEvent::Pipeline(PipelineEvent {
                    code: EventCode::Hold(HoldReason::ForceLimit),
                    ..
                }) => series.events.push(EventSample {
                    t_ns_rel: now - t0_mono,
                    kind: "watchdog".into(),
                    code: HoldReason::ForceLimit.code().into(),
                }),
                _ => {}
            }
        }
        let s = &out.snapshot;
        // Still, whatever the state (an arm re-engaged where the hold left it is still too).
        arm_stopped = series.measured.last().is_some_and(|m| {
            let p = s.measured.translation.vector;
            let d =
                ((p.x - m.p_m[0]).powi(2) + (p.y - m.p_m[1]).powi(2) + (p.z - m.p_m[2]).powi(2))
                    .sqrt();
            d < STILL_M_S * dt_s
        });
        if let Some(p) = probe.as_deref_mut() {
            p.after_step(
                &shared,
                &clock,
                t0_mono,
                s.counters.accepted,
                s.target.as_ref(),
            );
        }
        if let Some(target) = &s.target {
            series.target.push(pose_sample(t_s, target));
        }
        series.commanded.push(pose_sample(t_s, &s.commanded));
        series.measured.push(pose_sample(t_s, &s.measured));
        if s.force_monitoring {
            let w = s.wrench_tool;
            series.wrench.push(WrenchSample {
                t_s,
                force_n: [w[0], w[1], w[2]],
            });
        }
        let qd_cmd = std::array::from_fn(|i| (s.q_cmd_rad[i] - q_cmd_prev[i]) / dt_s);
        q_cmd_prev = s.q_cmd_rad;
        series.joint_states.push(JointSample {
            t_s,
            position_rad: s.q_meas_rad,
            velocity_rad_s: s.qd_meas_rad_s,
        });
        series.joint_command.push(JointSample {
            t_s,
            position_rad: s.q_cmd_rad,
            velocity_rad_s: qd_cmd,
        });
        // The driver's send of this cycle's set-point, and the controller's reply.
        if let Some(sent) = plant.exchange(now + send_after_ns)
            && let Some(t) = trace.as_deref_mut()
        {
            t.push(sent);
        }
        if faults >= MAX_FAULTS {
            break;
        }
    }
    let metrics = compute(&series, &chain.limits().max_vel_rad_s);
    Ok((metrics, series))
}

fn pose_sample(t_s: f64, iso: &nalgebra::Isometry3<f64>) -> PoseSample {
    let p = teleop_protocol::pose::iso_to_pose(iso);
    PoseSample {
        t_s,
        p_m: p.p,
        q_xyzw: p.q,
    }
}

/// Runs every (task, seed, variant) on every core and writes one table per variant, or the JSON
/// object of docs/CONTRACT.md §9 when `json`. Progress goes to `progress` (stderr in the CLI).
pub fn run_eval(
    tasks: &[TaskName],
    seeds: u64,
    variants: &[Variant],
    max_s: Option<f64>,
    json: bool,
    out: &mut impl Write,
    progress: &mut impl Write,
) -> Result<Vec<TaskMetrics>, EvalError> {
    run_eval_threads(
        tasks,
        seeds,
        variants,
        max_s,
        json,
        0,
        Profile::Lan,
        out,
        progress,
    )
}

/// [`run_eval`] on `threads` workers over `profile`, in the default `[contact]` (stiffness
/// mode) and an empty world; [`run_eval_contact`] takes both.
#[allow(clippy::too_many_arguments)]
pub fn run_eval_threads(
    tasks: &[TaskName],
    seeds: u64,
    variants: &[Variant],
    max_s: Option<f64>,
    json: bool,
    threads: usize,
    profile: Profile,
    out: &mut impl Write,
    progress: &mut impl Write,
) -> Result<Vec<TaskMetrics>, EvalError> {
    run_eval_contact(
        tasks,
        seeds,
        variants,
        max_s,
        json,
        threads,
        profile,
        &PipelineConfig::default(),
        &ContactConfig::default(),
        false,
        out,
        progress,
    )
}

/// [`run_eval`] on `threads` workers: 0 = one per core, 1 = sequential on the calling thread,
/// each variant applied to `base`, with `[contact]` = `contact`, in the tasks' worlds
/// (`fixtures`) or an empty one. Runs are independent and collected in (variant, task, seed)
/// order, so the returned metrics and everything written are the same for any `threads`;
/// progress lines are written, in that order, once all runs are done.
#[allow(clippy::too_many_arguments)]
pub fn run_eval_contact(
    tasks: &[TaskName],
    seeds: u64,
    variants: &[Variant],
    max_s: Option<f64>,
    json: bool,
    threads: usize,
    profile: Profile,
    base: &PipelineConfig,
    contact: &ContactConfig,
    fixtures: bool,
    out: &mut impl Write,
    progress: &mut impl Write,
) -> Result<Vec<TaskMetrics>, EvalError> {
    use rayon::prelude::*;

    let mut specs = Vec::new();
    for v in variants {
        for &task in tasks {
            for seed in 0..seeds {
                specs.push(RunSpec {
                    task,
                    seed,
                    variant: *v,
                    max_s,
                    latency_ns: 0,
                    contact: contact.clone(),
                    fixtures,
                });
            }
        }
    }
    let one = |spec: &RunSpec| -> Result<TaskMetrics, EvalError> {
        let (mut m, _) = run_one_profile(spec, profile, base)?;
        m.filter = spec.variant.label();
        Ok(m)
    };
    let runs: Vec<TaskMetrics> = if threads == 1 {
        specs.iter().map(one).collect::<Result<_, _>>()?
    } else {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("eval-{i}"))
            .build()?;
        pool.install(|| specs.par_iter().map(one).collect::<Result<_, _>>())?
    };
    for (spec, m) in specs.iter().zip(&runs) {
        writeln!(
            progress,
            "eval {:<14} {:<26} seed {}: rms {:>7.2} mm, faults {}",
            m.filter,
            spec.task.as_str(),
            spec.seed,
            m.rms_mm.unwrap_or(f64::NAN),
            m.faults
        )?;
    }
    if json {
        // The docs/CONTRACT.md §9 object, with the link profile the runs saw.
        let mut buf = Vec::new();
        crate::metrics::report::write_json(&runs, &mut buf)?;
        let mut v: serde_json::Value =
            serde_json::from_slice(&buf).map_err(std::io::Error::from)?;
        if let Some(o) = v.as_object_mut() {
            o.insert("profile".into(), profile.label().into());
        }
        serde_json::to_writer(&mut *out, &v).map_err(std::io::Error::from)?;
        writeln!(out)?;
    } else {
        writeln!(out, "link profile: {}", profile.label())?;
        for v in variants {
            let label = v.label();
            let sel: Vec<TaskMetrics> =
                runs.iter().filter(|r| r.filter == label).cloned().collect();
            writeln!(out, "\n## filter: {label}\n")?;
            crate::metrics::report::write_table(&sel, out)?;
        }
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `smooth~TUNE` name parses to its own set and labels back to the same name, with the
    /// safety layer on unless `-safety` says otherwise; the two named sets that are not a single
    /// stage taken out differ from today's defaults in what their docs say, and nothing else.
    #[test]
    fn smooth_tune_names_round_trip_and_the_sets_change_what_they_say() {
        for (name, tune) in SmoothTune::NAMES {
            let label = format!("smooth~{name}");
            let v = parse_variants(&label).unwrap();
            assert_eq!(
                (v.len(), v[0].tune, v[0].safety),
                (1, tune, true),
                "{label}"
            );
            assert_eq!(v[0].label(), label);
            let off = parse_variants(&format!("{label}-safety")).unwrap();
            assert!(!off[0].safety, "{label}-safety");
            assert_eq!(off[0].label(), format!("{label}-safety"));
        }
        assert!(matches!(
            parse_variants("smooth~unknown"),
            Err(EvalError::Variant(_))
        ));

        let base = SmoothConfig::default();
        let slow = SmoothTune::Slow.apply(&base);
        assert_eq!(slow, SmoothConfig::slow());
        assert_eq!(
            (slow.k_pos_per_s, slow.v_max_m_s, slow.j_max_m_s3),
            (5.0, 0.25, 20.0)
        );
        assert_eq!(
            (slow.glitch_jump_m, slow.tremor_notch_hz, slow.ff_cutoff_hz),
            (0.03, 0.0, 4.0)
        );
        let n4 = SmoothTune::NoNotch4Hz.apply(&base);
        assert_eq!((n4.tremor_notch_hz, n4.ff_cutoff_hz), (0.0, 4.0));
        let back = SmoothConfig {
            tremor_notch_hz: base.tremor_notch_hz,
            ff_cutoff_hz: base.ff_cutoff_hz,
            ..n4
        };
        assert_eq!(back, base);
        assert_ne!(base.ff_cutoff_hz, 4.0);
    }

    /// bandu seed 3 with its fixtures: at its last regrasp the arm stood 4.6 mm below where the
    /// script wants it; with a 5 mm re-aim threshold the hand went on with that offset, the
    /// next approach ran onto the support at 86 mm/s and the run ended in the collision alarm at
    /// 133 N (world.rs, `REAIM_MIN_M`). Aimed out, that placement touches like the others.
    #[test]
    fn a_regrasp_offset_the_operator_sees_is_aimed_out_before_the_next_placement() {
        let spec = RunSpec {
            task: TaskName::Bandu,
            seed: 3,
            variant: Variant::new(FilterKind::Smooth, true),
            max_s: None,
            latency_ns: 0,
            contact: Default::default(),
            fixtures: true,
        };
        let (m, _) =
            run_one_profile(&spec, Profile::Lan, &PipelineConfig::default()).expect("the run");
        assert!(
            m.peak_force_n.is_some_and(|f| f > 5.0),
            "it touched: {:?}",
            m.peak_force_n
        );
        assert_eq!(
            (m.collision_alarms, m.faults, m.force_holds),
            (0, 0, 0),
            "peak {:?}",
            m.peak_force_n
        );
        assert!(
            m.peak_force_n.is_some_and(|f| f < 60.0),
            "{:?}",
            m.peak_force_n
        );
    }

    #[test]
    fn a_fixture_appears_only_clear_of_a_stopped_tool() {
        let column = |from_s| Fixture {
            name: "column",
            min_m: [0.45, -0.05, 0.0],
            max_m: [0.55, 0.05, 0.06],
            from_s,
            until_s: 100.0,
        };
        let f = [column(0.0), column(10.0)];
        let before = present_fixtures(&f, 5.0);
        assert_eq!(before, 0b01);
        let now = present_fixtures(&f, 12.0);
        assert_eq!(now, 0b11);
        let inside = [0.5, 0.0, 0.05];
        // A stopped tool inside the second column's box: it waits; the one already there stays.
        let (world, held) = appearing_clear_of(&f, now, before, 0, &inside, true);
        assert_eq!((world, held), (0b01, 0b10));
        // Still inside, the arm moving again: it keeps waiting (it was deferred) …
        assert_eq!(
            appearing_clear_of(&f, now, world, held, &inside, false),
            (0b01, 0b10)
        );
        // … until the tool is clear of it.
        assert_eq!(
            appearing_clear_of(&f, now, world, held, &[0.5, 0.0, 0.07], false),
            (0b11, 0)
        );
        // A moving arm where a fixture becomes due meets it (the collision is counted).
        assert_eq!(
            appearing_clear_of(&f, now, before, 0, &inside, false),
            (0b11, 0)
        );
        // Once present it stays, wherever the tool is.
        assert_eq!(
            appearing_clear_of(&f, now, now, 0, &inside, true),
            (0b11, 0)
        );
    }
}
