//! The site crate's integration tests, one binary (each test binary links Zenoh; a binary per
//! file filled CI's disk). A module per former test file; `scripts/test` runs one module at a time.

mod cli;
mod config_props;
// The edge tests drive the lockstep evaluation, which is lab code (feature `lab`).
#[cfg(feature = "lab")]
mod edge_props;
// The operator's input mapper against the pipeline (the operator crate is lab-only here).
#[cfg(feature = "lab")]
mod keepalive;
// The operator's predictive ghost scored on the lockstep eval (lab code).
#[cfg(feature = "lab")]
mod ghost_wan;
