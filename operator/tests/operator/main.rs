//! The operator crate's integration tests, one binary (each test binary links Zenoh; a binary per
//! file filled CI's disk). A module per former test file; `scripts/test` runs one module at a time.

mod camera;
mod cli;
mod config_props;
mod fuzz_regressions;
mod rosbridge_ws;
mod tasks;
mod web_server;
mod zenoh_link;
