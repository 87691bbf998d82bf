//! Per-run metrics ([`TaskMetrics`]) from time-stamped series, the paper-format table and the
//! `{"runs":[…],"summary":{…}}` JSON of docs/CONTRACT.md §9.
//!
//! Choices (filtering.md §4, stated again in [`Definitions`], which the JSON carries):
//! - "Commanded" = `/site/target` (the operator's `anchor ∘ delta`), "executed" =
//!   `/site/measured` (FK of the encoders), as in docs/CONTRACT.md §9 and the paper.
//! - Engaged segments: `/site/target` exists only while engaged; a gap longer than
//!   [`SEGMENT_GAP_S`] between target samples ends a segment. Every comparison uses only times
//!   inside a segment, so nothing is interpolated across a clutch-out.
//! - Completion time: `t_success − t_start`; `t_start` is the first target sample more than
//!   [`START_DEADBAND_M`] (or [`START_DEADBAND_RAD`]) from the first target sample; `t_success`
//!   is [`Series::success_t_s`] (a success event) if recorded, else the last target sample.
//! - Tracking RMS on a uniform [`EVAL_RATE_HZ`] grid, linear interpolation (slerp for
//!   orientation); lag τ\* ∈ [0, [`MAX_LAG_S`]] scanned at [`LAG_STEP_S`] and refined.
//! - Jerk (paper column): `J_d3` = mean ‖Δ³p‖ in metres after resampling at [`F_REF_HZ`].
//! - LDLJ / SPARC of the executed speed: 100 Hz resampling, zero-phase 4th-order Butterworth at
//!   [`PREFILTER_HZ`], central-difference speed, segmented where speed < 5 % of the peak;
//!   the median over movements is reported.
//! - A run that faulted or was e-stopped: every figure is computed on the part before the first
//!   `fault` / `estop` event ([`first_stop`]; what follows a fault — braking, a reset, a
//!   re-approach — is not teleoperation); `faults` / `fault_codes` still count the whole run,
//!   `first_fault_*` say when and why, and [`write_table`] prints a banner above the table.

use std::collections::BTreeMap;
use std::io::{self, Write};

use serde::{Deserialize, Serialize};

use super::signal::{self, SparcParams};

/// A gap between `/site/target` samples longer than this ends an engaged segment, s.
pub const SEGMENT_GAP_S: f64 = 0.25;
/// Evaluation grid rate of the tracking RMS and the lag search, Hz.
pub const EVAL_RATE_HZ: f64 = 500.0;
/// Upper bound of the lag search, s (filtering.md §4.2).
pub const MAX_LAG_S: f64 = 0.5;
/// Step of the lag scan before refinement, s (resolution ≤ 1 ms).
pub const LAG_STEP_S: f64 = 0.001;
/// Resampling rate of the jerk and smoothness metrics, Hz (the fixed f_ref of filtering.md §4.4).
pub const F_REF_HZ: f64 = 100.0;
/// Cut-off of the zero-phase Butterworth pre-filter for physical jerk, LDLJ and SPARC, Hz.
pub const PREFILTER_HZ: f64 = 10.0;
/// Movement segmentation threshold: fraction of the peak speed.
pub const MOVEMENT_THRESHOLD_FRAC: f64 = 0.05;
/// Shortest movement kept for LDLJ / SPARC, s.
pub const MIN_MOVEMENT_S: f64 = 0.2;
/// Position deadband of the completion-time start, m.
pub const START_DEADBAND_M: f64 = 0.001;
/// Orientation deadband of the completion-time start, rad.
pub const START_DEADBAND_RAD: f64 = 0.01;

/// Joint speed limits of the RV-5AS, rad/s (URDF velocities, docs/reference/melfa.md §5.1).
// 6.28318 is the URDF's literal J6 limit, not an attempt at 2π.
#[allow(clippy::approx_constant)]
pub const RV5AS_MAX_JOINT_VEL_RAD_S: [f64; 6] =
    [2.16421, 2.16421, 2.16421, 3.4383, 6.21337, 6.28318];

/// One pose sample: time since the recording's first message, position (m), quaternion `[x,y,z,w]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseSample {
    /// Time, s since [`Series::t0_ns`].
    pub t_s: f64,
    /// Position in the base frame, m.
    pub p_m: [f64; 3],
    /// Orientation `[x, y, z, w]`.
    pub q_xyzw: [f64; 4],
}

/// One joint sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JointSample {
    /// Time, s since [`Series::t0_ns`].
    pub t_s: f64,
    /// Joint positions, rad.
    pub position_rad: [f64; 6],
    /// Joint velocities, rad/s.
    pub velocity_rad_s: [f64; 6],
}

/// One site event (`/site/events`), reduced to what the metrics need.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EventSample {
    /// Time, ns since [`Series::t0_ns`].
    pub t_ns_rel: u64,
    /// `fault`, `watchdog`, `lease`, `estop`, `state`, `reset`.
    pub kind: String,
    /// Stable code, e.g. `controller_alarm`.
    pub code: String,
}

/// One wrist-force sample (`/site/wrench`): the force on the tool, N (tool frame).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WrenchSample {
    /// Time, s since [`Series::t0_ns`].
    pub t_s: f64,
    /// Force, N.
    pub force_n: [f64; 3],
}

/// A force above this is contact for `mean_contact_force_n` and `contact_s`, N (the simulated
/// sensor's noise is 0.05 N per axis; the admittance stage's default deadband is 1 N).
pub const CONTACT_FORCE_N: f64 = 1.0;
/// A wrench sample stands for at most this much time in `contact_s`, s (a gap in the stream is
/// not contact time).
pub const MAX_WRENCH_GAP_S: f64 = 0.05;

/// The recording's `teleop` metadata (all optional: other tools may write the channels only).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RunInfo {
    /// Task name, e.g. `peg-in-hole`.
    pub task: Option<String>,
    /// Synthetic-operator seed.
    pub seed: Option<u64>,
    /// Filter, `paper|smooth|none`.
    pub filter: Option<String>,
    /// Whether the safety layer was on.
    pub safety: Option<bool>,
    /// Software version that recorded.
    pub version: Option<String>,
    /// Effective configuration (JSON), if recorded.
    pub config: Option<serde_json::Value>,
}

/// Everything [`compute`] needs, time-sorted, times relative to `t0_ns`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    /// Run description.
    pub info: RunInfo,
    /// Origin of all `t_s`, ns since the Unix epoch (site clock).
    pub t0_ns: u64,
    /// `/site/target`: the operator's commanded pose (present only while engaged).
    pub target: Vec<PoseSample>,
    /// `/site/commanded`: the filtered pose sent.
    pub commanded: Vec<PoseSample>,
    /// `/site/measured`: FK of the encoders (executed).
    pub measured: Vec<PoseSample>,
    /// `/site/joint_command`.
    pub joint_command: Vec<JointSample>,
    /// `/site/joint_states`.
    pub joint_states: Vec<JointSample>,
    /// `/site/events`.
    pub events: Vec<EventSample>,
    /// Increase of `SiteStatus.counters.faults` over the recording, if statuses were recorded.
    pub status_fault_count: Option<u64>,
    /// Time of the task's success flag, s, if recorded (see [`crate::metrics::mcap_read`]).
    pub success_t_s: Option<f64>,
    /// `/site/wrench` (empty without a force source).
    pub wrench: Vec<WrenchSample>,
}

/// The metrics of one run; field names are the docs/CONTRACT.md §9 contract (extra fields are
/// additions). Values that cannot be computed from the recording are `null`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskMetrics {
    /// Task name (`unknown` if not recorded).
    pub task: String,
    /// Seed, if recorded.
    pub seed: Option<u64>,
    /// Filter (`unknown` if not recorded).
    pub filter: String,
    /// Safety layer on, if recorded.
    pub safety: Option<bool>,
    /// Completion time, s.
    pub time_s: Option<f64>,
    /// RMS position error target vs measured, mm.
    pub rms_mm: Option<f64>,
    /// RMS position error at the best-fit lag, mm.
    pub rms_lagcomp_mm: Option<f64>,
    /// Best-fit lag τ\*, ms.
    pub lag_ms: Option<f64>,
    /// RMS orientation error target vs measured, deg.
    pub rms_rot_deg: Option<f64>,
    /// Paper jerk `J_d3` of the target at `f_ref_hz`, m.
    pub jerk_cmd: Option<f64>,
    /// Paper jerk `J_d3` of the measured pose at `f_ref_hz`, m.
    pub jerk_exe: Option<f64>,
    /// Resampling rate of `jerk_cmd` / `jerk_exe`, Hz.
    pub f_ref_hz: f64,
    /// LDLJ of the executed speed, median over movements.
    pub ldlj_exe: Option<f64>,
    /// SPARC of the executed speed, median over movements.
    pub sparc_exe: Option<f64>,
    /// Controller faults during the run.
    pub faults: u64,
    /// Distinct fault codes, in order of first occurrence.
    pub fault_codes: Vec<String>,
    /// Peak over joints and samples of `|q̇_i| / q̇_max,i` (measured).
    pub peak_joint_speed_frac: Option<f64>,
    /// How `time_s` ended: `success_event`, `last_target` or `none`.
    pub time_basis: String,
    /// LDLJ of the commanded (target) speed, median over movements.
    pub ldlj_cmd: Option<f64>,
    /// SPARC of the commanded (target) speed, median over movements.
    pub sparc_cmd: Option<f64>,
    /// RMS physical jerk of the executed pose after the pre-filter, m/s³.
    pub jerk_phys_exe_rms_m_s3: Option<f64>,
    /// Peak commanded (target) speed after the pre-filter, m/s.
    pub peak_speed_cmd_m_s: Option<f64>,
    /// Peak executed speed after the pre-filter, m/s.
    pub peak_speed_exe_m_s: Option<f64>,
    /// Number of engaged segments.
    pub segments: usize,
    /// Time of the first `fault` or `estop` event, s since the recording's start; when set,
    /// every figure above except `faults` / `fault_codes` covers only the run before it.
    #[serde(default)]
    pub first_fault_s: Option<f64>,
    /// Its code, e.g. `controller_alarm`, `estop_received`.
    #[serde(default)]
    pub first_fault_code: Option<String>,
    /// Its kind: `fault` or `estop`.
    #[serde(default)]
    pub first_fault_kind: Option<String>,
    /// Largest wrist force over the whole run, N (`null` without `/site/wrench`).
    #[serde(default)]
    pub peak_force_n: Option<f64>,
    /// Mean force while in contact (above [`CONTACT_FORCE_N`]), N (`null` without contact).
    #[serde(default)]
    pub mean_contact_force_n: Option<f64>,
    /// Time in contact, s (`null` without `/site/wrench`).
    #[serde(default)]
    pub contact_s: Option<f64>,
    /// Holds by the force watchdog (`force_limit` events), whole run.
    #[serde(default)]
    pub force_holds: u64,
    /// Controller collision alarms (fault code `controller_alarm_9070`, the simulator's),
    /// whole run.
    #[serde(default)]
    pub collision_alarms: u64,
}

/// The contact figures of `series`, over the whole run: `(peak_force_n, mean_contact_force_n,
/// contact_s, force_holds, collision_alarms)`.
fn contact_metrics(series: &Series) -> (Option<f64>, Option<f64>, Option<f64>, u64, u64) {
    let w = &series.wrench;
    let mag = |s: &WrenchSample| {
        let f = s.force_n;
        (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt()
    };
    let peak = w.iter().map(mag).filter(|v| v.is_finite()).reduce(f64::max);
    let (mut sum, mut n, mut t) = (0.0, 0u64, 0.0);
    for (i, s) in w.iter().enumerate() {
        let f = mag(s);
        if f.is_finite() && f > CONTACT_FORCE_N {
            sum += f;
            n += 1;
            if let Some(next) = w.get(i + 1) {
                t += (next.t_s - s.t_s).clamp(0.0, MAX_WRENCH_GAP_S);
            }
        }
    }
    let holds = series
        .events
        .iter()
        .filter(|e| e.code == "force_limit")
        .count() as u64;
    let collisions = series
        .events
        .iter()
        .filter(|e| e.kind == "fault" && e.code == "controller_alarm_9070")
        .count() as u64;
    (
        peak,
        (n > 0).then(|| sum / n as f64),
        (!w.is_empty()).then_some(t),
        holds,
        collisions,
    )
}

/// Event kinds after which a run's figures mean nothing (the arm brakes, then is reset).
pub const STOP_EVENT_KINDS: [&str; 2] = ["fault", "estop"];

/// The first `fault` or `estop` event of the run, if any.
pub fn first_stop(series: &Series) -> Option<&EventSample> {
    series
        .events
        .iter()
        .filter(|e| STOP_EVENT_KINDS.contains(&e.kind.as_str()))
        .min_by_key(|e| e.t_ns_rel)
}

/// The run up to `cut_s` (inclusive): every sample and event at or before it; a success flag
/// after it is dropped, and the status fault count with it (it spans the whole recording).
pub fn truncated(series: &Series, cut_s: f64) -> Series {
    let poses = |v: &[PoseSample]| -> Vec<PoseSample> {
        v.iter().filter(|s| s.t_s <= cut_s).copied().collect()
    };
    let joints = |v: &[JointSample]| -> Vec<JointSample> {
        v.iter().filter(|s| s.t_s <= cut_s).copied().collect()
    };
    Series {
        info: series.info.clone(),
        t0_ns: series.t0_ns,
        target: poses(&series.target),
        commanded: poses(&series.commanded),
        measured: poses(&series.measured),
        joint_command: joints(&series.joint_command),
        joint_states: joints(&series.joint_states),
        events: series
            .events
            .iter()
            .filter(|e| e.t_ns_rel as f64 * 1e-9 <= cut_s)
            .cloned()
            .collect(),
        status_fault_count: None,
        success_t_s: series.success_t_s.filter(|t| *t <= cut_s),
        wrench: series
            .wrench
            .iter()
            .filter(|s| s.t_s <= cut_s)
            .copied()
            .collect(),
    }
}

/// Engaged segments: index ranges into `target` split where consecutive samples are more than
/// [`SEGMENT_GAP_S`] apart; segments with fewer than 2 samples are dropped.
pub fn engaged_segments(target: &[PoseSample]) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = 0;
    for k in 1..=target.len() {
        if k == target.len() || target[k].t_s - target[k - 1].t_s > SEGMENT_GAP_S {
            if k - start >= 2 {
                out.push(start..k);
            }
            start = k;
        }
    }
    out
}

/// Tracking-error evaluation times: a uniform [`EVAL_RATE_HZ`] grid over each engaged segment,
/// restricted to the measured time range.
pub fn eval_grid(series: &Series) -> Vec<f64> {
    let (Some(m0), Some(m1)) = (series.measured.first(), series.measured.last()) else {
        return Vec::new();
    };
    let mut grid = Vec::new();
    for r in engaged_segments(&series.target) {
        let a = series.target[r.start].t_s.max(m0.t_s);
        let b = series.target[r.end - 1].t_s.min(m1.t_s);
        grid.extend(signal::uniform_grid(a, b, EVAL_RATE_HZ));
    }
    grid
}

fn times(s: &[PoseSample]) -> Vec<f64> {
    s.iter().map(|x| x.t_s).collect()
}

fn positions(s: &[PoseSample]) -> Vec<[f64; 3]> {
    s.iter().map(|x| x.p_m).collect()
}

fn quats(s: &[PoseSample]) -> Vec<[f64; 4]> {
    s.iter().map(|x| x.q_xyzw).collect()
}

/// Smoothness of one trajectory over a set of windows (each handled on its own).
#[derive(Debug, Default)]
struct Smoothness {
    /// Σ ‖Δ³p‖ and count, unfiltered, at F_REF_HZ (for J_d3).
    d3_sum: f64,
    d3_n: usize,
    ldlj: Vec<f64>,
    sparc: Vec<f64>,
    jerk_phys: Vec<f64>,
    peak_speed: Option<f64>,
}

fn smoothness(samples: &[PoseSample], windows: &[(f64, f64)]) -> Smoothness {
    let mut out = Smoothness::default();
    if samples.len() < 2 {
        return out;
    }
    let (t, p) = (times(samples), positions(samples));
    let dt = 1.0 / F_REF_HZ;
    let min_len = (MIN_MOVEMENT_S * F_REF_HZ).ceil() as usize;
    let sp = SparcParams::default();
    for &(a, b) in windows {
        let a = a.max(t[0]);
        let b = b.min(t[t.len() - 1]);
        let grid = signal::uniform_grid(a, b, F_REF_HZ);
        if grid.len() < 4 {
            continue;
        }
        let raw = signal::interp_vec3(&t, &p, &grid);
        let d3 = signal::third_difference_norms(&raw);
        out.d3_sum += d3.iter().sum::<f64>();
        out.d3_n += d3.len();
        let filt = signal::butterworth4_zero_phase_vec3(&raw, F_REF_HZ, PREFILTER_HZ);
        out.jerk_phys.extend(signal::jerk_norms(&filt, dt));
        let speed = signal::speed_profile(&filt, dt);
        if let Some(pk) = signal::peak(&speed) {
            out.peak_speed = Some(out.peak_speed.map_or(pk, |v: f64| v.max(pk)));
        }
        for r in signal::movement_segments(&speed, MOVEMENT_THRESHOLD_FRAC, min_len) {
            let s = &speed[r];
            out.ldlj.extend(signal::log_dimensionless_jerk(s, F_REF_HZ));
            out.sparc.extend(signal::sparc(s, F_REF_HZ, &sp));
        }
    }
    out
}

/// Completion time and how it ended (module docs).
fn completion_time(series: &Series) -> (Option<f64>, &'static str) {
    let Some(first) = series.target.first() else {
        return (None, "none");
    };
    let start = series.target.iter().find(|s| {
        let d = [
            s.p_m[0] - first.p_m[0],
            s.p_m[1] - first.p_m[1],
            s.p_m[2] - first.p_m[2],
        ];
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        dist > START_DEADBAND_M
            || signal::quat_angle_rad(&s.q_xyzw, &first.q_xyzw) > START_DEADBAND_RAD
    });
    let Some(start) = start else {
        return (None, "none");
    };
    let (end, basis) = match series.success_t_s {
        Some(t) => (t, "success_event"),
        None => (series.target[series.target.len() - 1].t_s, "last_target"),
    };
    let dt = end - start.t_s;
    if dt >= 0.0 {
        (Some(dt), basis)
    } else {
        (None, "none")
    }
}

/// Computes one run's metrics. `limits` are the joint speed limits (rad/s) used for
/// `peak_joint_speed_frac`; non-positive limits are ignored. Definitions: module docs; a run
/// with a `fault` / `estop` event is measured up to the first one ([`first_stop`]), its faults
/// over the whole run.
pub fn compute(series: &Series, limits: &[f64; 6]) -> TaskMetrics {
    let Some(stop) = first_stop(series) else {
        return compute_whole(series, limits);
    };
    let cut_s = stop.t_ns_rel as f64 * 1e-9;
    let mut m = compute_whole(&truncated(series, cut_s), limits);
    let whole = fault_counts(series);
    m.faults = whole.0;
    m.fault_codes = whole.1;
    if m.time_basis == "last_target" {
        // No success before the fault: the time is how long it ran, not a completion time.
        m.time_basis = "fault".into();
    }
    m.first_fault_s = Some(cut_s);
    m.first_fault_code = Some(stop.code.clone());
    m.first_fault_kind = Some(stop.kind.clone());
    // Contact is judged over the whole run: the force that made the fault is in it.
    (
        m.peak_force_n,
        m.mean_contact_force_n,
        m.contact_s,
        m.force_holds,
        m.collision_alarms,
    ) = contact_metrics(series);
    m
}

/// `faults` and `fault_codes` (see [`Definitions`]).
fn fault_counts(series: &Series) -> (u64, Vec<String>) {
    let mut fault_codes: Vec<String> = Vec::new();
    let mut fault_events = 0u64;
    for e in series.events.iter().filter(|e| e.kind == "fault") {
        fault_events += 1;
        if !fault_codes.contains(&e.code) {
            fault_codes.push(e.code.clone());
        }
    }
    (
        fault_events.max(series.status_fault_count.unwrap_or(0)),
        fault_codes,
    )
}

/// [`compute`] on the series as given, whatever its events.
fn compute_whole(series: &Series, limits: &[f64; 6]) -> TaskMetrics {
    let info = &series.info;
    let (tt, pt, qt) = (
        times(&series.target),
        positions(&series.target),
        quats(&series.target),
    );
    let (tm, pm, qm) = (
        times(&series.measured),
        positions(&series.measured),
        quats(&series.measured),
    );
    let grid = eval_grid(series);

    let raw = signal::rms_error_at_lag(&tt, &pt, &tm, &pm, &grid, 0.0);
    let fit = signal::lag_search(&tt, &pt, &tm, &pm, &grid, MAX_LAG_S, LAG_STEP_S);
    let rms_rot_deg = if grid.is_empty() || tt.len() < 2 || tm.len() < 2 {
        None
    } else {
        signal::rms_orientation_deg(
            &signal::interp_quat(&tt, &qt, &grid),
            &signal::interp_quat(&tm, &qm, &grid),
        )
    };

    let windows: Vec<(f64, f64)> = engaged_segments(&series.target)
        .into_iter()
        .map(|r| (series.target[r.start].t_s, series.target[r.end - 1].t_s))
        .collect();
    let cmd = smoothness(&series.target, &windows);
    let exe = smoothness(&series.measured, &windows);
    let j_d3 = |s: &Smoothness| (s.d3_n > 0).then(|| s.d3_sum / s.d3_n as f64);

    let (time_s, basis) = completion_time(series);

    let (faults, fault_codes) = fault_counts(series);
    let (peak_force_n, mean_contact_force_n, contact_s, force_holds, collision_alarms) =
        contact_metrics(series);

    let peak_joint_speed_frac = series
        .joint_states
        .iter()
        .flat_map(|s| {
            s.velocity_rad_s
                .iter()
                .zip(limits)
                .filter(|(v, l)| **l > 0.0 && v.is_finite())
                .map(|(v, l)| v.abs() / l)
        })
        .reduce(f64::max);

    TaskMetrics {
        task: info.task.clone().unwrap_or_else(|| "unknown".into()),
        seed: info.seed,
        filter: info.filter.clone().unwrap_or_else(|| "unknown".into()),
        safety: info.safety,
        time_s,
        rms_mm: raw.map(|(r, _)| r * 1e3),
        rms_lagcomp_mm: fit.map(|f| f.rms_m * 1e3),
        lag_ms: fit.map(|f| f.lag_s * 1e3),
        rms_rot_deg,
        jerk_cmd: j_d3(&cmd),
        jerk_exe: j_d3(&exe),
        f_ref_hz: F_REF_HZ,
        ldlj_exe: signal::median(&exe.ldlj),
        sparc_exe: signal::median(&exe.sparc),
        faults,
        fault_codes,
        peak_joint_speed_frac,
        time_basis: basis.into(),
        ldlj_cmd: signal::median(&cmd.ldlj),
        sparc_cmd: signal::median(&cmd.sparc),
        jerk_phys_exe_rms_m_s3: signal::rms(&exe.jerk_phys),
        peak_speed_cmd_m_s: cmd.peak_speed,
        peak_speed_exe_m_s: exe.peak_speed,
        segments: windows.len(),
        first_fault_s: None,
        first_fault_code: None,
        first_fault_kind: None,
        peak_force_n,
        mean_contact_force_n,
        contact_s,
        force_holds,
        collision_alarms,
    }
}

/// The metric definitions, carried in the JSON summary so a reader never has to guess.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Definitions {
    /// Topic of the commanded trajectory.
    pub commanded_topic: String,
    /// Topic of the executed trajectory.
    pub executed_topic: String,
    /// One line per metric.
    pub metrics: BTreeMap<String, String>,
}

impl Default for Definitions {
    fn default() -> Self {
        let m = [
            (
                "time_s",
                format!(
                    "t_success - t_start; t_start = first /site/target sample > {} mm or {} rad from the first; \
                     t_success = success event if recorded, else last /site/target sample (see time_basis)",
                    START_DEADBAND_M * 1e3,
                    START_DEADBAND_RAD
                ),
            ),
            (
                "rms_mm",
                format!(
                    "sqrt(mean ||p_target(t_k) - p_measured(t_k)||^2), linear interpolation on a {EVAL_RATE_HZ} Hz grid \
                     inside engaged segments (target gaps > {SEGMENT_GAP_S} s split segments)"
                ),
            ),
            (
                "lag_ms",
                format!(
                    "tau* = argmin over [0, {}] ms of RMS with p_measured(t_k + tau); {} ms scan + parabolic refinement",
                    MAX_LAG_S * 1e3,
                    LAG_STEP_S * 1e3
                ),
            ),
            ("rms_lagcomp_mm", "RMS at tau*".to_string()),
            (
                "rms_rot_deg",
                "sqrt(mean theta_k^2), theta = 2 acos(|<q_target, q_measured>|), slerp on the same grid, no lag".to_string(),
            ),
            (
                "jerk_cmd/jerk_exe",
                format!(
                    "paper 'average jerk norm' J_d3 = mean_k ||p_k - 3p_(k-1) + 3p_(k-2) - p_(k-3)|| in metres, \
                     unfiltered, after linear resampling at f_ref = {F_REF_HZ} Hz inside engaged segments"
                ),
            ),
            (
                "ldlj/sparc",
                format!(
                    "on the speed of positions resampled at {F_REF_HZ} Hz, zero-phase 4th-order Butterworth {PREFILTER_HZ} Hz, \
                     central differences; movements = runs above {} % of peak speed, >= {MIN_MOVEMENT_S} s; median over movements; \
                     DJ = -(T^3/v_peak^2) sum (d2s/dt2)^2 dt, LDLJ = -ln|DJ|; SPARC padlevel 4, fc 10 Hz, amp_th 0.05",
                    MOVEMENT_THRESHOLD_FRAC * 100.0
                ),
            ),
            (
                "jerk_phys_exe_rms_m_s3",
                "RMS ||Delta^3 p|| / dt^3 of the pre-filtered executed positions".to_string(),
            ),
            (
                "faults",
                "max(#/site/events of kind fault, increase of SiteStatus.counters.faults)".to_string(),
            ),
            (
                "peak_joint_speed_frac",
                "max over /site/joint_states samples and joints of |velocity_i| / limit_i".to_string(),
            ),
            (
                "peak_force_n",
                "max over /site/wrench samples of |force| (N), whole run (also after a fault)".to_string(),
            ),
            (
                "mean_contact_force_n",
                format!("mean |force| over /site/wrench samples above {CONTACT_FORCE_N} N, whole run"),
            ),
            (
                "contact_s",
                format!(
                    "sum of the intervals (each at most {MAX_WRENCH_GAP_S} s) after /site/wrench samples \
                     above {CONTACT_FORCE_N} N"
                ),
            ),
            (
                "force_holds",
                "number of /site/events with code force_limit (force watchdog holds), whole run".to_string(),
            ),
            (
                "collision_alarms",
                "number of fault events controller_alarm_9070 (the simulator's collision alarm)".to_string(),
            ),
            (
                "first_fault_s",
                "time of the first /site/events entry of kind fault or estop (s since the recording's start); \
                 when set, every figure but faults/fault_codes is computed on the recording up to it, \
                 and time_basis = fault unless a success event came first"
                    .to_string(),
            ),
        ];
        Self {
            commanded_topic: "/site/target".into(),
            executed_topic: "/site/measured".into(),
            metrics: m.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
        }
    }
}

/// Median and interquartile range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Spread {
    /// Median.
    pub median: f64,
    /// First quartile.
    pub q1: f64,
    /// Third quartile.
    pub q3: f64,
}

impl Spread {
    fn of(x: &[f64]) -> Option<Self> {
        Some(Self {
            median: signal::median(x)?,
            q1: signal::quantile(x, 0.25)?,
            q3: signal::quantile(x, 0.75)?,
        })
    }
}

/// Per (task, filter, safety) aggregate over runs (seeds / trials).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupSummary {
    /// Task.
    pub task: String,
    /// Filter.
    pub filter: String,
    /// Safety layer on.
    pub safety: Option<bool>,
    /// Number of runs.
    pub n: usize,
    /// Completion time, s.
    pub time_s: Option<Spread>,
    /// Tracking RMS, mm.
    pub rms_mm: Option<Spread>,
    /// Lag-compensated RMS, mm.
    pub rms_lagcomp_mm: Option<Spread>,
    /// Lag, ms.
    pub lag_ms: Option<Spread>,
    /// Commanded jerk J_d3, m.
    pub jerk_cmd: Option<Spread>,
    /// Executed jerk J_d3, m.
    pub jerk_exe: Option<Spread>,
    /// Executed LDLJ.
    pub ldlj_exe: Option<Spread>,
    /// Executed SPARC.
    pub sparc_exe: Option<Spread>,
    /// Total faults.
    pub faults: u64,
    /// Runs with at least one fault.
    pub runs_with_faults: usize,
}

/// The `summary` object of the JSON output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Number of runs.
    pub n_runs: usize,
    /// Jerk resampling rate, Hz.
    pub f_ref_hz: f64,
    /// Metric definitions.
    pub definitions: Definitions,
    /// Aggregates per (task, filter, safety), in first-appearance order.
    pub groups: Vec<GroupSummary>,
}

/// The whole `metrics --json` / `eval --json` object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// One entry per run.
    pub runs: Vec<TaskMetrics>,
    /// Aggregates and definitions.
    pub summary: Summary,
}

/// Aggregates runs by (task, filter, safety): median and IQR of each metric.
pub fn summarize(runs: &[TaskMetrics]) -> Summary {
    let mut keys: Vec<(String, String, Option<bool>)> = Vec::new();
    for r in runs {
        let k = (r.task.clone(), r.filter.clone(), r.safety);
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    let groups = keys
        .into_iter()
        .map(|(task, filter, safety)| {
            let g: Vec<&TaskMetrics> = runs
                .iter()
                .filter(|r| r.task == task && r.filter == filter && r.safety == safety)
                .collect();
            let col = |f: fn(&TaskMetrics) -> Option<f64>| {
                Spread::of(&g.iter().filter_map(|r| f(r)).collect::<Vec<_>>())
            };
            GroupSummary {
                n: g.len(),
                time_s: col(|r| r.time_s),
                rms_mm: col(|r| r.rms_mm),
                rms_lagcomp_mm: col(|r| r.rms_lagcomp_mm),
                lag_ms: col(|r| r.lag_ms),
                jerk_cmd: col(|r| r.jerk_cmd),
                jerk_exe: col(|r| r.jerk_exe),
                ldlj_exe: col(|r| r.ldlj_exe),
                sparc_exe: col(|r| r.sparc_exe),
                faults: g.iter().map(|r| r.faults).sum(),
                runs_with_faults: g.iter().filter(|r| r.faults > 0).count(),
                task,
                filter,
                safety,
            }
        })
        .collect();
    Summary {
        n_runs: runs.len(),
        f_ref_hz: F_REF_HZ,
        definitions: Definitions::default(),
        groups,
    }
}

/// Builds the JSON report object.
pub fn report(runs: &[TaskMetrics]) -> Report {
    Report {
        runs: runs.to_vec(),
        summary: summarize(runs),
    }
}

/// Writes the report as one line of JSON.
pub fn write_json(runs: &[TaskMetrics], out: &mut impl Write) -> io::Result<()> {
    serde_json::to_writer(&mut *out, &report(runs)).map_err(io::Error::other)?;
    writeln!(out)
}

/// The paper's name for a task id (Table I), or the id itself.
pub fn paper_task_name(task: &str) -> &str {
    match task {
        "bandu" => "Bandu",
        "block-destacking" => "Block destacking",
        "block-stacking" => "Block stacking",
        "block-stacking-irregular" => "Block stacking (irreg.)",
        "flipping" => "Flipping",
        "handover" => "Handover",
        "peg-unplugging" => "Peg-in-hole unplugging",
        "peg-in-hole" => "Peg-in-hole",
        other => other,
    }
}

/// The table's label of a run: the paper's task name and `#seed`.
fn run_label(r: &TaskMetrics) -> String {
    let mut task = paper_task_name(&r.task).to_string();
    if let Some(s) = r.seed {
        task.push_str(&format!(" #{s}"));
    }
    task
}

/// One banner line per run that faulted or was e-stopped, saying when and why, and that its
/// figures cover only the part before; nothing for a clean run.
pub fn write_fault_banners(runs: &[TaskMetrics], out: &mut impl Write) -> io::Result<()> {
    for r in runs {
        let Some(t) = r.first_fault_s else {
            continue;
        };
        let what = match r.first_fault_kind.as_deref() {
            Some("estop") => "E-STOPPED",
            _ => "FAULTED",
        };
        let more = match r.faults {
            0 | 1 => String::new(),
            n => format!("; {n} faults in the whole run"),
        };
        writeln!(
            out,
            "{what}: {} ({}) at t = {t:.1} s ({}): figures cover the {t:.1} s before it{more}",
            run_label(r),
            r.filter,
            r.first_fault_code.as_deref().unwrap_or("unknown"),
        )?;
    }
    Ok(())
}

/// A jerk value: fixed 6 decimals like the paper's table when ≥ 1e-4, else 3 significant
/// digits in scientific notation (so small values never print as 0.000000).
fn jerk_cell(v: Option<f64>) -> String {
    match v {
        Some(x) if x.abs() >= 1e-4 || x == 0.0 => format!("{x:.6}"),
        Some(x) => format!("{x:.3e}"),
        None => "-".into(),
    }
}

fn cell(v: Option<f64>, prec: usize) -> String {
    match v {
        Some(x) => format!("{x:.prec$}"),
        None => "-".into(),
    }
}

/// Prints the paper-format table (Task | Time (s) | RMS (mm) | Comm. Jerk | Exe. Jerk) plus our
/// columns, then a legend stating the definitions. A run that faulted gets a banner line above
/// the table ([`write_fault_banners`]) and a `!` after its task name.
pub fn write_table(runs: &[TaskMetrics], out: &mut impl Write) -> io::Result<()> {
    write_fault_banners(runs, out)?;
    let header = [
        "Task",
        "Filter",
        "Time (s)",
        "RMS (mm)",
        "Comm. Jerk",
        "Exe. Jerk",
        "RMS* (mm)",
        "Lag (ms)",
        "Rot (deg)",
        "LDLJ",
        "SPARC",
        "Faults",
        "Peak q'",
        "Peak F (N)",
        "Mean F (N)",
        "Contact (s)",
        "F holds",
    ];
    let rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            let mut task = run_label(r);
            if r.first_fault_s.is_some() {
                task.push_str(" !");
            }
            let filter = match r.safety {
                Some(false) => format!("{} (no safety)", r.filter),
                _ => r.filter.clone(),
            };
            vec![
                task,
                filter,
                cell(r.time_s, 2),
                cell(r.rms_mm, 2),
                jerk_cell(r.jerk_cmd),
                jerk_cell(r.jerk_exe),
                cell(r.rms_lagcomp_mm, 2),
                cell(r.lag_ms, 1),
                cell(r.rms_rot_deg, 2),
                cell(r.ldlj_exe, 2),
                cell(r.sparc_exe, 3),
                if r.fault_codes.is_empty() {
                    r.faults.to_string()
                } else {
                    format!("{} ({})", r.faults, r.fault_codes.join(","))
                },
                cell(r.peak_joint_speed_frac, 2),
                cell(r.peak_force_n, 1),
                cell(r.mean_contact_force_n, 1),
                cell(r.contact_s, 1),
                r.force_holds.to_string(),
            ]
        })
        .collect();
    let mut widths: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for row in &rows {
        for (w, c) in widths.iter_mut().zip(row) {
            *w = (*w).max(c.chars().count());
        }
    }
    let line = |cells: Vec<String>, out: &mut dyn Write| -> io::Result<()> {
        let parts: Vec<String> = cells
            .iter()
            .zip(&widths)
            .enumerate()
            .map(|(i, (c, w))| {
                let pad = w.saturating_sub(c.chars().count());
                if i < 2 {
                    format!("{c}{}", " ".repeat(pad))
                } else {
                    format!("{}{c}", " ".repeat(pad))
                }
            })
            .collect();
        writeln!(out, "| {} |", parts.join(" | "))
    };
    line(header.iter().map(|s| s.to_string()).collect(), out)?;
    let rule: Vec<String> = widths.iter().map(|w| "-".repeat(*w)).collect();
    writeln!(out, "|-{}-|", rule.join("-|-"))?;
    for row in rows {
        line(row, out)?;
    }
    writeln!(
        out,
        "Commanded = /site/target, executed = /site/measured. Jerk = mean ||Δ³p|| (m) at f_ref = {F_REF_HZ} Hz \
         (the paper's 'average jerk norm', reconstructed). RMS* = lag-compensated RMS at the best lag. \
         LDLJ/SPARC: executed speed, {PREFILTER_HZ} Hz zero-phase pre-filter, median over movements. \
         Peak q' = peak joint speed / limit. Peak F / Mean F = largest / mean-in-contact wrist force, \
         Contact = time above {CONTACT_FORCE_N} N, F holds = force-watchdog holds (whole run).{}",
        if runs.iter().any(|r| r.first_fault_s.is_some()) {
            " ! = faulted or e-stopped: its figures cover the run up to the first fault (banner above)."
        } else {
            ""
        }
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run: target moves along a smooth path for 7.7 s, measured follows 60 ms late, 2 mm off
    /// in z and rotated 2° about its x axis; one clutch-out gap in the middle.
    pub(crate) fn synthetic_series() -> Series {
        let path = |t: f64| {
            [
                0.4 + 0.1 * (0.8 * t).sin(),
                0.05 * t,
                0.3 + 0.02 * (1.7 * t).cos(),
            ]
        };
        let q = |t: f64| {
            let h = 0.1 * t.sin() / 2.0;
            [0.0, 0.0, h.sin(), h.cos()]
        };
        let lag = 0.060;
        let target: Vec<PoseSample> = (0..=700)
            .map(|k| k as f64 * 0.011)
            .filter(|t| !(3.0..3.6).contains(t))
            .map(|t| PoseSample {
                t_s: t,
                p_m: path(t),
                q_xyzw: q(t),
            })
            .collect();
        let measured: Vec<PoseSample> = (0..2400)
            .map(|k| k as f64 * 0.0035)
            .map(|t| {
                let p = path(t - lag);
                // q(t) ⊗ (2° about x): 2° away from the target at every instant.
                let [_, _, s, c] = q(t);
                let (sx, cx) = (1f64.to_radians().sin(), 1f64.to_radians().cos());
                PoseSample {
                    t_s: t,
                    p_m: [p[0], p[1], p[2] + 0.002],
                    q_xyzw: [c * sx, s * sx, cx * s, c * cx],
                }
            })
            .collect();
        let joint_states = (0..100)
            .map(|k| JointSample {
                t_s: k as f64 * 0.08,
                position_rad: [0.0; 6],
                velocity_rad_s: [0.5, -1.0821, 0.0, 0.0, 0.0, 0.0],
            })
            .collect();
        Series {
            info: RunInfo {
                task: Some("peg-in-hole".into()),
                seed: Some(3),
                filter: Some("smooth".into()),
                safety: Some(true),
                ..RunInfo::default()
            },
            t0_ns: 1_765_530_000_000_000_000,
            target,
            measured,
            joint_states,
            events: vec![
                EventSample {
                    t_ns_rel: 1_000_000_000,
                    kind: "fault".into(),
                    code: "speed_exceeded".into(),
                },
                EventSample {
                    t_ns_rel: 2_000_000_000,
                    kind: "watchdog".into(),
                    code: "command_timeout".into(),
                },
                EventSample {
                    t_ns_rel: 2_500_000_000,
                    kind: "fault".into(),
                    code: "speed_exceeded".into(),
                },
            ],
            ..Series::default()
        }
    }

    #[test]
    fn compute_on_synthetic_run() {
        // The figures of the whole run: without its faults (a fault truncates, tested below).
        let mut s = synthetic_series();
        s.events.retain(|e| e.kind != "fault");
        assert_eq!(engaged_segments(&s.target).len(), 2);
        let m = compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m.task, "peg-in-hole");
        assert_eq!(m.segments, 2);
        let lag = m.lag_ms.unwrap_or(f64::NAN);
        assert!((lag - 60.0).abs() < 1.0, "lag {lag}");
        // The residual after removing the lag is the 2 mm offset.
        let lc = m.rms_lagcomp_mm.unwrap_or(f64::NAN);
        assert!((lc - 2.0).abs() < 0.05, "lag-compensated {lc}");
        assert!(m.rms_mm.unwrap_or(0.0) > 3.0);
        let rot = m.rms_rot_deg.unwrap_or(f64::NAN);
        assert!((rot - 2.0).abs() < 1e-3, "rot {rot}");
        assert_eq!(m.faults, 0);
        assert!(m.first_fault_s.is_none() && m.first_fault_code.is_none());
        let frac = m.peak_joint_speed_frac.unwrap_or(f64::NAN);
        assert!((frac - 0.5).abs() < 1e-4, "frac {frac}");
        // Starts when the target leaves the 1 mm deadband, ends at the last target sample.
        let t = m.time_s.unwrap_or(f64::NAN);
        assert!(t > 7.6 && t < 7.7, "time {t}");
        assert_eq!(m.time_basis, "last_target");
        assert!(m.jerk_cmd.is_some() && m.jerk_exe.is_some());
        assert!(m.ldlj_exe.is_some() && m.sparc_exe.is_some());
        assert_eq!(m.f_ref_hz, F_REF_HZ);
    }

    /// The synthetic run without its faults, with one `kind` event `code` at `t_s` after which
    /// the arm is 100 mm off (what a fault and its recovery do to the figures).
    fn stopped_at(t_s: f64, kind: &str, code: &str) -> Series {
        let mut s = synthetic_series();
        s.events.retain(|e| e.kind != "fault");
        s.events.push(EventSample {
            t_ns_rel: (t_s * 1e9).round() as u64,
            kind: kind.into(),
            code: code.into(),
        });
        for m in s.measured.iter_mut().filter(|m| m.t_s > t_s) {
            m.p_m[0] += 0.1;
        }
        s
    }

    #[test]
    fn a_fault_truncates_the_figures_to_the_part_before_it() {
        let s = stopped_at(5.0, "fault", "controller_alarm");
        let m = compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m.first_fault_s, Some(5.0));
        assert_eq!(m.first_fault_code.as_deref(), Some("controller_alarm"));
        assert_eq!(m.first_fault_kind.as_deref(), Some("fault"));
        assert_eq!(
            (m.faults, m.fault_codes.clone()),
            (1, vec!["controller_alarm".into()])
        );
        // The figures are those of the run cut at the fault, bit for bit …
        let before = compute_whole(&truncated(&s, 5.0), &RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m.rms_mm, before.rms_mm);
        assert_eq!(m.lag_ms, before.lag_ms);
        assert_eq!(m.jerk_exe, before.jerk_exe);
        // … untouched by the 100 mm after it, which the whole run's figures are not.
        let whole = compute_whole(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        let (cut_rms, whole_rms) = (m.rms_mm.unwrap_or(f64::NAN), whole.rms_mm.unwrap_or(0.0));
        assert!(cut_rms < 10.0 && whole_rms > 40.0, "{cut_rms} {whole_rms}");
        let lc = m.rms_lagcomp_mm.unwrap_or(f64::NAN);
        assert!((lc - 2.0).abs() < 0.05, "lag-compensated {lc}");
        // Not a completion time: how long it ran before the fault.
        let t = m.time_s.unwrap_or(f64::NAN);
        assert!(t > 4.9 && t <= 5.0, "time {t}");
        assert_eq!(m.time_basis, "fault");
        // The first of several counts; all of them are counted.
        let mut s2 = synthetic_series();
        s2.events.push(EventSample {
            t_ns_rel: 500_000_000,
            kind: "estop".into(),
            code: "estop_received".into(),
        });
        let m2 = compute(&s2, &RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m2.first_fault_s, Some(0.5));
        assert_eq!(m2.first_fault_kind.as_deref(), Some("estop"));
        assert_eq!(m2.faults, 2);
        // A watchdog hold is not a stop.
        let mut s3 = synthetic_series();
        s3.events.retain(|e| e.kind == "watchdog");
        assert!(
            compute(&s3, &RV5AS_MAX_JOINT_VEL_RAD_S)
                .first_fault_s
                .is_none()
        );
    }

    #[test]
    fn a_success_before_the_fault_still_counts() {
        let mut s = stopped_at(5.0, "estop", "estop_received");
        s.success_t_s = Some(4.0);
        let m = compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m.time_basis, "success_event");
        s.success_t_s = Some(6.0);
        let m = compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m.time_basis, "fault");
    }

    #[test]
    fn a_faulted_run_is_announced_above_the_table() {
        let clean = {
            let mut s = synthetic_series();
            s.events.clear();
            compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S)
        };
        let faulted = compute(&synthetic_series(), &RV5AS_MAX_JOINT_VEL_RAD_S);
        let stopped = compute(
            &stopped_at(17.25, "estop", "estop_received"),
            &RV5AS_MAX_JOINT_VEL_RAD_S,
        );
        let mut t = Vec::new();
        write_table(&[clean.clone(), faulted, stopped], &mut t).unwrap();
        let t = String::from_utf8(t).unwrap();
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(
            lines[0],
            "FAULTED: Peg-in-hole #3 (smooth) at t = 1.0 s (speed_exceeded): figures cover the \
             1.0 s before it; 2 faults in the whole run",
            "{t}"
        );
        assert_eq!(
            lines[1],
            "E-STOPPED: Peg-in-hole #3 (smooth) at t = 17.2 s (estop_received): figures cover \
             the 17.2 s before it",
            "{t}"
        );
        assert!(lines[2].starts_with("| Task"), "{t}");
        assert_eq!(t.matches("Peg-in-hole #3 !").count(), 2, "{t}");
        assert!(t.contains("! = faulted"), "{t}");
        // A clean table has no banner and no legend for it.
        let mut t = Vec::new();
        write_table(&[clean], &mut t).unwrap();
        let t = String::from_utf8(t).unwrap();
        assert!(t.starts_with("| Task"), "{t}");
        assert!(!t.contains('!'), "{t}");
    }

    #[test]
    fn json_without_the_fault_fields_still_reads() {
        let m = compute(&synthetic_series(), &RV5AS_MAX_JOINT_VEL_RAD_S);
        let mut v = serde_json::to_value(&m).unwrap();
        assert_eq!(v["first_fault_s"], 1.0);
        for k in ["first_fault_s", "first_fault_code", "first_fault_kind"] {
            v.as_object_mut().unwrap().remove(k);
        }
        let back: TaskMetrics = serde_json::from_value(v).unwrap();
        assert!(back.first_fault_s.is_none());
    }

    #[test]
    fn empty_series_gives_nulls_not_panics() {
        let m = compute(&Series::default(), &RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m.task, "unknown");
        assert!(m.rms_mm.is_none() && m.lag_ms.is_none() && m.time_s.is_none());
        assert!(m.jerk_cmd.is_none() && m.peak_joint_speed_frac.is_none());
        let mut buf = Vec::new();
        write_json(&[m], &mut buf).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&buf).unwrap();
        assert!(v["runs"][0]["rms_mm"].is_null());
    }

    #[test]
    fn json_has_contract_fields_and_table_prints() {
        let m = compute(&synthetic_series(), &RV5AS_MAX_JOINT_VEL_RAD_S);
        let mut buf = Vec::new();
        write_json(&[m.clone(), m.clone()], &mut buf).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&buf).unwrap();
        let run = &v["runs"][0];
        for key in [
            "task",
            "seed",
            "filter",
            "safety",
            "time_s",
            "rms_mm",
            "rms_lagcomp_mm",
            "lag_ms",
            "rms_rot_deg",
            "jerk_cmd",
            "jerk_exe",
            "f_ref_hz",
            "ldlj_exe",
            "sparc_exe",
            "faults",
            "fault_codes",
            "peak_joint_speed_frac",
        ] {
            assert!(run.get(key).is_some(), "missing {key}");
        }
        assert_eq!(run["seed"], 3);
        assert_eq!(run["safety"], true);
        assert_eq!(v["summary"]["n_runs"], 2);
        assert_eq!(v["summary"]["groups"][0]["n"], 2);
        assert_eq!(
            v["summary"]["definitions"]["commanded_topic"],
            "/site/target"
        );
        let mut t = Vec::new();
        write_table(&[m], &mut t).unwrap();
        let t = String::from_utf8(t).unwrap();
        assert!(t.contains("| Task"));
        assert!(t.contains("Comm. Jerk | Exe. Jerk"));
        assert!(t.contains("Peg-in-hole #3"));
        assert!(t.contains("/site/target"));
        assert_eq!(jerk_cell(Some(0.000611)), "0.000611");
        assert_eq!(jerk_cell(Some(1.3558e-7)), "1.356e-7");
        assert_eq!(jerk_cell(None), "-");
    }
}
