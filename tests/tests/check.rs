//! The preflight checklist: passes on the simulator, fails the controller line (with the
//! documented fix) where nothing answers.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use teleop_robot_site::check::{CONTROLLER_FIX, Outcome, run_check};
use teleop_robot_site::config::{ControllerChoice, SiteConfig};
use teleop_tests::free_port;

#[test]
fn check_passes_against_the_simulator() {
    let mut cfg = SiteConfig::defaults().unwrap();
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{}", free_port())];
    let r = run_check(&cfg, "test");
    let mut out = Vec::new();
    r.print(&mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert!(!r.failed(), "{text}");
    let ctl = r.lines.iter().find(|l| l.what == "controller").unwrap();
    assert_eq!(ctl.outcome, Outcome::Pass, "{text}");
    assert!(ctl.detail.contains("NULL handshake"), "{text}");
}

#[test]
fn check_fails_the_controller_line_where_nothing_answers() {
    // A UDP port with nothing behind it on loopback.
    let dead = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = dead.local_addr().unwrap();
    drop(dead);
    let mut cfg = SiteConfig::defaults().unwrap();
    cfg.controller.kind = ControllerChoice::Melfa;
    cfg.controller.robot = Some(addr);
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{}", free_port())];
    let r = run_check(&cfg, "test");
    assert!(r.failed());
    let ctl = r.lines.iter().find(|l| l.what == "controller").unwrap();
    assert_eq!(ctl.outcome, Outcome::Fail);
    assert_eq!(ctl.fix.as_deref(), Some(CONTROLLER_FIX));
    assert!(CONTROLLER_FIX.contains("Open \"ENET:"));
    // A port already taken fails the listen line.
    let held = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    cfg.zenoh.listen = vec![format!("tcp/{}", held.local_addr().unwrap())];
    let r = run_check(&cfg, "test");
    let l = r.lines.iter().find(|l| l.what == "zenoh listen").unwrap();
    assert_eq!(l.outcome, Outcome::Fail);
}
