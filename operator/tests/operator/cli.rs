//! The `teleop-operator` binary refuses a configuration file with an unknown key in every
//! subcommand, naming the key, before it opens a session.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn every_subcommand_refuses_an_unknown_key_by_name() {
    let dir = tempfile::tempdir().unwrap();
    for (name, text, key) in [
        ("section.toml", "[operatr]\nid = \"alice\"\n", "operatr"),
        (
            "key.toml",
            "[zenoh]\nconect = [\"tcp/127.0.0.1:7447\"]\n",
            "conect",
        ),
        ("web.toml", "[web]\nbnd = \"127.0.0.1:8080\"\n", "bnd"),
    ] {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let file = path.to_str().unwrap();
        for cmd in [&[][..], &["run"], &["estop"], &["print-config"], &["check"]] {
            let mut child = Command::new(env!("CARGO_BIN_EXE_teleop-operator"))
                .args(cmd)
                .args(["--config", file])
                .env("RUST_LOG", "warn")
                .stdin(Stdio::null())
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap();
            let t0 = Instant::now();
            while child.try_wait().unwrap().is_none() {
                if t0.elapsed() > Duration::from_secs(30) {
                    let _ = child.kill();
                    let _ = child.wait();
                    panic!("teleop-operator {cmd:?} with {name} still runs after 30 s");
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            let out = child.wait_with_output().unwrap();
            let text = format!(
                "{}{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
            assert!(!out.status.success(), "{cmd:?} accepted {name}: {text}");
            assert!(
                text.contains(key),
                "{cmd:?} with {name} should name {key}: {text}"
            );
        }
    }
}
