//! teleop-robot-site: the cell-PC agent.
//!
//! Layout:
//! - [`melfa`]: Mxt packet codec (pure), UDP driver thread, controller simulator.
//! - [`check`]: the preflight checklist (`teleop-robot-site check`).
//! - [`demo`]: the one-command demo (simulator + site + synthetic operator over Zenoh).
//! - [`eval`]: offline lockstep evaluation (operator, pipeline, simulator on one clock).
//! - [`export`]: recordings to LeRobot datasets (`teleop-robot-site export`).
//! - [`kinematics`]: RV-5AS chain from URDF; FK, Jacobian, IK (fixed-size, no allocation per call).
//! - [`metrics`]: the paper's table and smoothness metrics from recordings; plots.
//! - [`pipeline`]: pure step functions with an injected clock: intake, target, filters, safety.
//! - [`record`]: MCAP recorder fed by a bounded, never-blocking queue.
//! - [`site`]: Zenoh wiring, lease, clock sync, feedback, status, events.
//!
//! [`demo`], [`eval`], [`export`] and [`metrics`] are the lab around the agent and sit behind the default-on
//! cargo feature `lab` (docs/CONTRACT.md §2): a deploy build (`--no-default-features`) is the bare
//! cell agent, linking neither the operator crate nor the plotting stack.
//!
//! Invariant: the controller exchange runs on its own named thread and never awaits, blocks on a
//! lock, allocates or logs per cycle.

pub mod camera;
pub mod check;
pub mod cli;
pub mod config;
#[cfg(feature = "lab")]
pub mod demo;
#[cfg(feature = "lab")]
pub mod eval;
#[cfg(feature = "lab")]
pub mod export;
pub mod kinematics;
pub mod melfa;
#[cfg(feature = "lab")]
pub mod metrics;
pub mod pipeline;
pub mod record;
pub mod site;
