//! teleop-robot-site: the cell-PC agent.
//!
//! Layout:
//! - [`melfa`]: Mxt packet codec (pure), UDP driver thread, controller simulator.
//! - [`kinematics`]: RV-5AS chain from URDF; FK, Jacobian, IK (fixed-size, no allocation per call).
//! - [`metrics`]: the paper's table and smoothness metrics from recordings; plots.
//! - [`pipeline`]: pure step functions with an injected clock: intake, target, filters, safety.
//!
//! Invariant: the controller exchange runs on its own named thread and never awaits, blocks on a
//! lock, allocates or logs per cycle.

pub mod kinematics;
pub mod melfa;
pub mod metrics;
pub mod pipeline;
