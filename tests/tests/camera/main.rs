//! End-to-end tests of the site's cameras: a real site on the embedded simulator streams its
//! `sim` camera over real Zenoh to independent clients (Python eclipse-zenoh and PyAV), records
//! it to MCAP, and keeps driving when a camera fails. One binary for the area; `scripts/test` runs
//! one module at a time.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

mod faults;
mod stream;

use teleop_robot_site::camera::CameraConfig;
use teleop_robot_site::config::SiteConfig;

/// A test site listening on `port`, with `cameras` and no other change from the test defaults.
pub fn site_with(port: u16, cameras: Vec<CameraConfig>) -> SiteConfig {
    let mut cfg = teleop_tests::site_defaults().expect("defaults");
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    cfg.cameras = teleop_robot_site::camera::config::check_all(&cameras).expect("cameras");
    cfg
}
