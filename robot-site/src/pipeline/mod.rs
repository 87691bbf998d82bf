//! The motion pipeline: pure step functions with an injected clock (docs/CONTRACT.md §1, §6).
//!
//! ```text
//! offer(cmd, age, now) ─▶ intake gates ─▶ newest-wins slot
//! step(now, measured_q, wrench, scale):
//!   supervisor (idle/engaged/holding/stopped/fault/estop, watchdogs)
//!   target = anchor ∘ delta ─▶ filter (paper | smooth | none) ─▶ workspace box
//!   ─▶ IK (damped least squares from the last command) ─▶ safety clamps ─▶ q_cmd
//! ```
//!
//! # What this module owns
//! - [`intake`]: sequence and age gates, the typed [`Reject`] with stable codes.
//! - [`supervisor`]: hold / fault reasons, fixed-size [`PipelineEvent`]s, the joint [`Brake`].
//! - [`latency`]: the latency → speed-scale map and the 1 s percentile window.
//! - [`filter`], [`paper`], [`smooth`]: the [`MotionFilter`] trait and its three filters.
//! - [`safety`]: joint speed / acceleration caps relative to the last command sent, joint-limit
//!   margins, the workspace box and the singularity damping law.
//! - [`edge`]: the edge guard after the IK (slow and stop at the edge of the workspace, never
//!   wander or reverse; the reason in `StepOutput::limit`).
//! - [`admittance`]: the site-side stiffness mode (`[contact]`): the yield after the filter.
//! - [`config`]: [`PipelineConfig`] and its validation.
//! - `core`: [`Pipeline`], which ties them together.
//!
//! # What it must never do
//! No I/O, threads, async, Zenoh, logging or locks, and no clock reads: time arrives as
//! `now_ns: u64` (site monotonic clock). [`Pipeline::offer`] and [`Pipeline::step`] never
//! allocate: they run on the controller thread every 3.5 ms and in the offline evaluator at
//! ≥ 100× real time. Per-cycle limits use the nominal cycle, never the elapsed time, so a late
//! cycle can never turn into a catch-up jump.

pub mod admittance;
pub mod config;
pub mod core;
pub mod edge;
pub mod filter;
pub mod intake;
pub mod latency;
pub mod paper;
pub mod safety;
pub mod smooth;
pub mod supervisor;

#[cfg(test)]
mod contact_tests;
#[cfg(test)]
mod tests;

pub use self::admittance::{Admittance, ContactConfig, ContactConfigError, ContactMode};
pub use self::config::{
    ConfigError, IntakeConfig, PaperConfig, PipelineConfig, SafetyConfig, SmoothConfig,
    WatchdogConfig, WorkspaceBox,
};
pub use self::core::{Accepted, ContactSwitchError, Pipeline, PipelineCounters, StepOutput};
pub use self::filter::MotionFilter;
pub use self::intake::Reject;
pub use self::latency::{LatencyAction, LatencyWindow, Percentiles, speed_scale};
pub use self::safety::Clamps;
pub use self::supervisor::{Brake, EventCode, FaultReason, HoldReason, PipelineEvent};
