//! Offline lockstep evaluation (DESIGN §8 `eval`): the synthetic operator, the input mapper, the
//! pipeline and the controller-simulator core, all on one injected clock with no sockets and no
//! threads, so a run is deterministic for its seed and runs far faster than real time.
//!
//! Per controller cycle (3.5 ms): the operator's 90 Hz ticks that fall due are mapped to
//! `DeltaCommand`s and offered to the pipeline (delivered after `latency_ns`, judged with that
//! age); the pipeline steps on the freshest encoder joints; its joint command goes to the
//! simulator as a real 196-byte Mxt MOVE datagram, and the reply's FB_JOINT is the next feedback.
//! A simulator alarm is a fault: it is counted, then cleared (as an operator would on the
//! pendant) and the run continues; the operator must clutch in again.
//!
//! `run_eval` spreads the independent runs over a rayon pool (`--threads`): each run builds its
//! own pipeline, simulator and seeded operator from its `RunSpec` alone and shares nothing
//! mutable, and results are collected in (variant, task, seed) order, so the output is
//! bit-identical whatever the thread count.
//!
//! Must never read a clock or touch the network.

use std::collections::VecDeque;
use std::io::Write;

use teleop_operator::input::{InputMapper, InputSettings, Now};
use teleop_operator::tasks::{Task, TaskName, VrSource};
use teleop_protocol::Validate;
use teleop_protocol::messages::FilterKind;

use crate::kinematics::Chain;
use crate::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet, Payload};
use crate::melfa::sim::{SimConfig, SimCore};
use crate::metrics::report::{
    EventSample, JointSample, PoseSample, RunInfo, Series, TaskMetrics, compute,
};
use crate::pipeline::intake::CmdAge;
use crate::pipeline::{FaultReason, Pipeline, PipelineConfig};

/// Evaluation failures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// A filter variant name is unknown.
    #[error(
        "unknown filter variant {0:?}; expected none, paper, paper+safety, smooth, smooth-safety"
    )]
    Variant(String),
    /// A task name is unknown.
    #[error("unknown task {0:?}")]
    Task(String),
    /// Model construction.
    #[error("robot model: {0}")]
    Kinematics(#[from] crate::kinematics::KinematicsError),
    /// Simulator construction.
    #[error("simulator: {0}")]
    Sim(#[from] crate::melfa::sim::SimError),
    /// Pipeline construction.
    #[error("pipeline: {0}")]
    Pipeline(#[from] crate::pipeline::ConfigError),
    /// Output.
    #[error("output: {0}")]
    Io(#[from] std::io::Error),
    /// The worker pool could not be started.
    #[error("eval worker pool: {0}")]
    Pool(#[from] rayon::ThreadPoolBuildError),
}

/// A filter with the safety layer on or off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Variant {
    /// Filter.
    pub filter: FilterKind,
    /// Safety layer.
    pub safety: bool,
}

impl Variant {
    /// Label used in tables: `paper`, `paper+safety`, `smooth`, …
    pub fn label(&self) -> String {
        let f = self.filter.as_str();
        match (self.filter, self.safety) {
            (FilterKind::Smooth, true) => f.to_owned(),
            (FilterKind::Smooth, false) => format!("{f}-safety"),
            (_, true) => format!("{f}+safety"),
            (_, false) => f.to_owned(),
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
            let filter: FilterKind = name.parse().map_err(|_| EvalError::Variant(x.into()))?;
            let safety = safety.unwrap_or(filter == FilterKind::Smooth);
            Ok(Variant { filter, safety })
        })
        .collect()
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
    /// One-way operator → site delay of every command, ns.
    pub latency_ns: u64,
}

/// VR rate of the synthetic operator, Hz (DESIGN §7).
pub const VR_RATE_HZ: f64 = 90.0;
/// Faults after which a run is abandoned.
pub const MAX_FAULTS: u64 = 50;

/// Runs one task in lockstep; returns its metrics and the recorded series.
pub fn run_one(spec: &RunSpec, base: &PipelineConfig) -> Result<(TaskMetrics, Series), EvalError> {
    let chain = Chain::rv5as()?;
    let sim_cfg = SimConfig::default();
    let cycle_ns = sim_cfg.cycle.as_nanos() as u64;
    let mut sim = SimCore::new(sim_cfg)?;
    let mut cfg = base.clone();
    cfg.filter = spec.variant.filter;
    cfg.safety.enabled = spec.variant.safety;
    cfg.cycle_s = cycle_ns as f64 * 1e-9;
    let mut pipeline = Pipeline::new(cfg, chain.clone())?;

    // Arbitrary fixed origins: monotonic 1 s, wall clock 2026-01-01.
    let t0_mono: u64 = 1_000_000_000;
    let t0_wall: u64 = 1_767_225_600_000_000_000;
    sim.tick(t0_mono);
    let mut q_meas = sim.joints();
    pipeline.seed(&q_meas);
    let task = Task::new(spec.task, spec.seed, chain.fk_tool(&q_meas));
    let duration_s = spec
        .max_s
        .map_or(task.duration_s(), |m| m.min(task.duration_s()));
    let mut mapper = InputMapper::new("eval", InputSettings::default());

    let mut series = Series {
        info: RunInfo {
            task: Some(spec.task.as_str().to_owned()),
            seed: Some(spec.seed),
            filter: Some(spec.variant.filter.as_str().to_owned()),
            safety: Some(spec.variant.safety),
            version: Some(env!("CARGO_PKG_VERSION").to_owned()),
            config: None,
        },
        t0_ns: t0_wall,
        ..Series::default()
    };
    let n_cycles = (duration_s * 1e9 / cycle_ns as f64).ceil() as u64;
    let vr_period_ns = (1e9 / VR_RATE_HZ) as u64;
    let mut next_vr = t0_mono;
    let mut in_flight: VecDeque<(
        u64,
        teleop_protocol::Valid<teleop_protocol::messages::DeltaCommand>,
    )> = VecDeque::new();
    let mut wrench = [0.0; 6];
    let mut q_prev = q_meas;
    let mut q_cmd_prev = q_meas;
    let mut faults = 0u64;
    let mut tx = [0u8; PACKET_LEN];
    let dt_s = cycle_ns as f64 * 1e-9;

    for k in 0..n_cycles {
        let now = t0_mono + k * cycle_ns;
        let t_s = (now - t0_mono) as f64 * 1e-9;
        while next_vr <= now {
            let ts = (next_vr - t0_mono) as f64 * 1e-9;
            let vr = task.sample(ts);
            mapper.set_pose(vr.pose, next_vr);
            mapper.set_clutch(vr.engaged);
            mapper.set_gripper(vr.gripper);
            let wall = t0_wall + (next_vr - t0_mono);
            if let Some(cmd) = mapper.tick(Now {
                mono_ns: next_vr,
                unix_ns: wall,
            }) {
                if let Ok(v) = cmd.validate() {
                    in_flight.push_back((next_vr + spec.latency_ns, v));
                }
            }
            next_vr += vr_period_ns;
        }
        while in_flight.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((due, cmd)) = in_flight.pop_front() {
                // The modelled link is the whole latency: its one-way latency is `latency_ns`.
                let age = CmdAge::Judged {
                    age_ns: (now - due + spec.latency_ns) as i64,
                    link_ns: spec.latency_ns as i64,
                };
                let _ = pipeline.offer(&cmd, age, now);
            }
        }

        let out = pipeline.step(now, &q_meas, &wrench, 1.0);
        let p = Packet {
            command: Command::Move,
            send_type: DataType::Joint,
            dat: Payload::from_joint(&joint8(&out.q_cmd)),
            recv_type: DataType::FbJoint,
            ..Packet::null()
        };
        packet::encode(&p, &mut tx);
        match sim.handle(&tx, now).and_then(|r| packet::decode(&r).ok()) {
            Some(reply) => {
                if let Some(fb) = reply.monitor(DataType::FbJoint) {
                    q_meas = fb.joint6_rad();
                }
                wrench = sim.wrench_tool();
            }
            None => {
                if let Some(alarm) = sim.alarm() {
                    faults += 1;
                    series.events.push(EventSample {
                        t_ns_rel: now - t0_mono,
                        kind: "fault".into(),
                        code: format!("controller_alarm_{}", alarm.code),
                    });
                    let _ =
                        pipeline.fault(FaultReason::ControllerAlarm { number: alarm.code }, now);
                    // Clear as an operator would, and carry on from where the arm stopped.
                    sim.reset();
                    sim.restart();
                    let _ = pipeline.reset(now);
                    if faults >= MAX_FAULTS {
                        break;
                    }
                }
            }
        }

        let measured = chain.fk_tool(&q_meas);
        if let Some(target) = &out.target {
            series.target.push(pose_sample(t_s, target));
        }
        series.commanded.push(pose_sample(t_s, &out.commanded));
        series.measured.push(pose_sample(t_s, &measured));
        let mut qd = [0.0; 6];
        let mut qd_cmd = [0.0; 6];
        for i in 0..6 {
            qd[i] = (q_meas[i] - q_prev[i]) / dt_s;
            qd_cmd[i] = (out.q_cmd[i] - q_cmd_prev[i]) / dt_s;
        }
        q_prev = q_meas;
        q_cmd_prev = out.q_cmd;
        series.joint_states.push(JointSample {
            t_s,
            position_rad: q_meas,
            velocity_rad_s: qd,
        });
        series.joint_command.push(JointSample {
            t_s,
            position_rad: out.q_cmd,
            velocity_rad_s: qd_cmd,
        });
    }
    let metrics = compute(&series, &chain.limits().max_vel_rad_s);
    Ok((metrics, series))
}

fn joint8(q: &[f64; 6]) -> [f32; 8] {
    [
        q[0] as f32,
        q[1] as f32,
        q[2] as f32,
        q[3] as f32,
        q[4] as f32,
        q[5] as f32,
        0.0,
        0.0,
    ]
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
/// object of DESIGN §9 when `json`. Progress goes to `progress` (stderr in the CLI).
pub fn run_eval(
    tasks: &[TaskName],
    seeds: u64,
    variants: &[Variant],
    max_s: Option<f64>,
    json: bool,
    out: &mut impl Write,
    progress: &mut impl Write,
) -> Result<Vec<TaskMetrics>, EvalError> {
    run_eval_threads(tasks, seeds, variants, max_s, json, 0, out, progress)
}

/// [`run_eval`] on `threads` workers: 0 = one per core, 1 = sequential on the calling thread.
/// Runs are independent and collected in (variant, task, seed) order, so the returned metrics and
/// everything written are the same for any `threads`; progress lines are written, in that order,
/// once all runs are done.
#[allow(clippy::too_many_arguments)]
pub fn run_eval_threads(
    tasks: &[TaskName],
    seeds: u64,
    variants: &[Variant],
    max_s: Option<f64>,
    json: bool,
    threads: usize,
    out: &mut impl Write,
    progress: &mut impl Write,
) -> Result<Vec<TaskMetrics>, EvalError> {
    use rayon::prelude::*;

    let base = PipelineConfig::default();
    let mut specs = Vec::new();
    for v in variants {
        for &task in tasks {
            for seed in 0..seeds {
                specs.push(RunSpec {
                    task,
                    seed,
                    variant: *v,
                    max_s,
                    latency_ns: 5_000_000,
                });
            }
        }
    }
    let one = |spec: &RunSpec| -> Result<TaskMetrics, EvalError> {
        let (mut m, _) = run_one(spec, &base)?;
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
        crate::metrics::report::write_json(&runs, out)?;
    } else {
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
