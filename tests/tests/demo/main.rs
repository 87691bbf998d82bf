//! The README's two commands end to end: the live demo (and its recording read back) and the
//! offline eval. One binary per area (each links Zenoh; a binary per file filled CI's disk);
//! `scripts/test` runs one module at a time, so a test's neighbours are the ones it had when its
//! file was a binary of its own.

mod demo;
mod eval_demo;
mod export;

/// The demo's site configuration: the defaults with `--realtime auto`, validated the way the
/// binary's `demo` does it.
#[allow(clippy::expect_used)] // tests: a panic is a failure report
fn auto_realtime() -> teleop_robot_site::config::SiteConfig {
    let overrides = teleop_robot_site::config::Overrides {
        realtime: Some(teleop_robot_site::melfa::realtime::RtPolicy::Auto),
        ..Default::default()
    };
    teleop_robot_site::demo::demo_config(None, &overrides, false).expect("the defaults validate")
}
