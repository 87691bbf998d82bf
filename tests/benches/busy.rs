//! The demo on a busy machine: `teleop-robot-site demo --max-s S` while 0, 1
//! and 2 processes spin (`sh -c 'while :; do :; done'`, one core each on this 2-core machine),
//! with `--realtime off` and `--realtime auto`, the quiet `off` run being the baseline of the same
//! run. Per case it prints what the demo's link line counted: site faults, missed and late
//! replies, coasted cycles (the driver had no fresh set-point: the control thread was late),
//! link losses, the send period's |interval − cycle| p99 and max, and the site's last fault.
//!
//! Uses the binary of the profile it is built with and never builds one; run it in the debug
//! profile (no release builds on the shared machine):
//! `cargo test -p teleop-tests --bench busy [-- SECONDS]` (default 25).

#![allow(clippy::unwrap_used, clippy::expect_used)] // a bench: a panic is a failure report

use std::process::{Command, Stdio};

use teleop_tests::{ChildGuard, workspace_binary};

/// What one demo run's `link:` line said (robot-site/src/demo.rs `link_line`).
#[derive(Debug, Default)]
struct Link {
    faults: u64,
    missed: u64,
    late: u64,
    coasted: u64,
    link_losses: u64,
    p99_ms: f64,
    max_ms: f64,
    sends: u64,
    /// The site's last fault, `code: message` (empty without one).
    fault: String,
}

/// The number after `key` in `line`.
fn after<T: std::str::FromStr>(line: &str, key: &str) -> Option<T> {
    let rest = &line[line.find(key)? + key.len()..];
    let num: String = rest
        .trim_start()
        .chars()
        .take_while(|c| c.is_ascii_digit() || *c == '.')
        .collect();
    num.parse().ok()
}

fn parse_link(stderr: &str) -> Option<Link> {
    let line = stderr
        .lines()
        .find(|l| l.trim_start().starts_with("link: "))?;
    Some(Link {
        faults: after(line, "faults")?,
        missed: after(line, "missed replies")?,
        late: after(line, "late")?,
        coasted: after(line, "coasted")?,
        link_losses: after(line, "link losses")?,
        p99_ms: after(line, "p99")?,
        max_ms: after(line, "max")?,
        sends: after(line, "over")?,
        fault: line
            .split_once("; last fault ")
            .map_or_else(String::new, |(_, f)| f.to_owned()),
    })
}

fn spinner() -> ChildGuard {
    ChildGuard(
        Command::new("sh")
            .args(["-c", "while :; do :; done"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn main() {
    let seconds: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(25.0);
    let bin = workspace_binary("teleop-robot-site").unwrap();
    let out = tempfile::tempdir().unwrap();
    println!(
        "demo --max-s {seconds} under load ({} cores); binary {}",
        std::thread::available_parallelism().map_or(0, |n| n.get()),
        bin.display()
    );
    println!(
        "| spinners | realtime | faults | missed | late | coasted | link losses | send |dev| p99 (ms) | max (ms) | sends | refused | last fault |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for spinners in 0..=2 {
        for policy in ["off", "auto"] {
            // Killed and reaped when this iteration ends, whatever happens to the demo.
            let _busy: Vec<ChildGuard> = (0..spinners).map(|_| spinner()).collect();
            let run = Command::new(&bin)
                .args([
                    "demo",
                    "--realtime",
                    policy,
                    "--max-s",
                    &seconds.to_string(),
                ])
                .arg("--out")
                .arg(out.path())
                .env("RUST_LOG", "warn,zenoh=error")
                .stdin(Stdio::null())
                .output()
                .unwrap();
            let stderr = String::from_utf8_lossy(&run.stderr);
            let refused = stderr.contains("refused");
            match parse_link(&stderr) {
                Some(l) => println!(
                    "| {spinners} | {policy} | {} | {} | {} | {} | {} | {:.3} | {:.3} | {} | {} | {} |",
                    l.faults,
                    l.missed,
                    l.late,
                    l.coasted,
                    l.link_losses,
                    l.p99_ms,
                    l.max_ms,
                    l.sends,
                    if refused { "yes" } else { "no" },
                    l.fault,
                ),
                None => println!(
                    "| {spinners} | {policy} | demo failed ({}): {} |",
                    run.status,
                    stderr.lines().last().unwrap_or("")
                ),
            }
        }
    }
}
