//! Every example configuration in configs/ loads and validates; unknown keys are named; and
//! the `teleop-robot-site` binary, given `--robot` over a file a real controller must never run
//! (no filter, no safety layer), refuses on every entry path naming the key and sends the
//! controller nothing. `print-config` prints what loads back to the same
//! configuration, and a failed handshake is reported once.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::net::UdpSocket;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use teleop_robot_site::config::SiteConfig;
use teleop_tests::{ChildGuard, free_port, workspace_binary};

fn configs_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

#[test]
fn every_config_in_configs_validates() {
    let mut seen = 0;
    for entry in std::fs::read_dir(configs_dir()).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if name.ends_with(".json5") {
            zenoh::Config::from_file(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            seen += 1;
            continue;
        }
        if !name.ends_with(".toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        if name.starts_with("operator") {
            let raw = teleop_operator::config::RawConfig::from_toml(&text, &path)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            teleop_operator::config::Config::from_raw(raw)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
        } else {
            SiteConfig::load(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        seen += 1;
    }
    assert!(
        seen >= 3,
        "expected cell.toml, cell-sim.toml, operator.toml"
    );
}

#[test]
fn unknown_keys_fail_naming_the_key() {
    let text = std::fs::read_to_string(configs_dir().join("cell.toml")).unwrap();
    let bad = text.replace("[publish]", "[publish]\nfeedbak_hz = 3.0");
    let e = SiteConfig::parse(&bad, "cell.toml")
        .unwrap_err()
        .to_string();
    assert!(e.contains("feedbak_hz"), "{e}");
    let text = std::fs::read_to_string(configs_dir().join("operator.toml")).unwrap();
    let bad = text.replace("[input]", "[input]\nscael = 2.0");
    let e = teleop_operator::config::RawConfig::from_toml(&bad, Path::new("operator.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("scael"), "{e}");
}

/// Site files that the simulator may run and a real controller must not, with the key a
/// refusal must name.
const UNSAFE_FOR_A_ROBOT: [(&str, &str, &str); 3] = [
    (
        "no-filter.toml",
        "[pipeline]\nfilter = \"none\"\n",
        "pipeline.filter",
    ),
    (
        "no-safety.toml",
        "[pipeline.safety]\nenabled = false\n",
        "pipeline.safety.enabled",
    ),
    (
        "no-safety-melfa-file.toml",
        "[controller]\nkind = \"melfa\"\nrobot = \"127.0.0.1:9\"\n[pipeline.safety]\nenabled = false\n",
        "pipeline.safety.enabled",
    ),
];

/// A UDP socket standing in for the controller: it records whatever reaches it.
struct FakeRobot(UdpSocket);

impl FakeRobot {
    fn bind() -> Self {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        s.set_nonblocking(true).unwrap();
        Self(s)
    }
    fn addr(&self) -> String {
        self.0.local_addr().unwrap().to_string()
    }
    /// Datagrams received so far.
    fn drain(&self) -> usize {
        let mut buf = [0u8; 2048];
        let mut n = 0;
        while self.0.recv(&mut buf).is_ok() {
            n += 1;
        }
        n
    }
}

/// Runs the site binary with `args` until it exits (at most 20 s, then it is killed and the
/// test fails); returns (exit success, stdout + stderr).
fn run_site(args: &[&str]) -> (bool, String) {
    let bin = workspace_binary("teleop-robot-site").unwrap();
    let mut child = ChildGuard(
        Command::new(bin)
            .args(args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = child.0.try_wait().unwrap() {
            break st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "teleop-robot-site {args:?} is still running after 20 s: it did not refuse"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut out = String::new();
    use std::io::Read;
    if let Some(mut o) = child.0.stdout.take() {
        o.read_to_string(&mut out).unwrap();
    }
    if let Some(mut e) = child.0.stderr.take() {
        e.read_to_string(&mut out).unwrap();
    }
    (status.success(), out)
}

#[test]
fn robot_flag_over_an_unsafe_file_is_refused_and_nothing_reaches_the_controller() {
    let dir = tempfile::tempdir().unwrap();
    for (name, text, key) in UNSAFE_FOR_A_ROBOT {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let file = path.to_str().unwrap();
        let robot = FakeRobot::bind();
        let listen = format!("tcp/127.0.0.1:{}", free_port());
        for cmd in ["run", "check", "print-config"] {
            let (ok, out) = run_site(&[
                cmd,
                "--config",
                file,
                "--robot",
                &robot.addr(),
                "--listen",
                &listen,
            ]);
            assert!(!ok, "{cmd} --robot with {name} exited 0:\n{out}");
            assert!(
                out.contains(key),
                "{cmd} with {name}: {out} should name {key}"
            );
            assert!(
                out.contains("controller.kind = \"melfa\""),
                "{cmd} with {name}: {out}"
            );
            // Some time for a straggling datagram to land: not one reached the controller.
            std::thread::sleep(Duration::from_millis(100));
            assert_eq!(
                robot.drain(),
                0,
                "{cmd} with {name}: the site sent the controller datagrams"
            );
        }
        // `--sim` over the same file runs the simulator instead: accepted.
        let (ok, out) = run_site(&["print-config", "--config", file, "--sim"]);
        assert!(ok, "{name} with --sim: {out}");
    }
}

/// The control for the test above: the same fake controller, a safe file, `run --robot`: the
/// site does go on to the handshake, and the fake controller sees its datagrams. So a zero
/// count above means nothing was sent, not that nothing could be seen.
#[test]
fn robot_flag_over_a_safe_file_goes_on_to_the_handshake() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("safe.toml");
    std::fs::write(&path, "[pipeline]\nfilter = \"smooth\"\n").unwrap();
    let robot = FakeRobot::bind();
    let bin = workspace_binary("teleop-robot-site").unwrap();
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let _site = ChildGuard(
        Command::new(bin)
            .args(["run", "--config", path.to_str().unwrap()])
            .args([
                "--robot",
                &robot.addr(),
                "--listen",
                &listen,
                "--realtime",
                "off",
            ])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let t0 = Instant::now();
    while robot.drain() == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "no handshake datagram in 20 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `print-config` prints what loads back: its TOML as a `--config` file, and its JSON read into
/// the file's tables (unknown keys still refused), each give the effective configuration the
/// same file and flags give (the pipeline is TOML too, not a Rust debug string).
#[test]
fn print_config_loads_back_to_the_effective_configuration() {
    use teleop_robot_site::config::{Overrides, RawSiteConfig};
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("in.toml");
    std::fs::write(
        &file,
        "[controller]\ncycle_ms = 7.11\n[pipeline.smooth]\nv_max_m_s = 0.2\n\
         [pipeline.safety.workspace]\nmin_m = [-0.6, -0.6, 0.0]\nmax_m = [0.6, 0.6, 1.0]\n",
    )
    .unwrap();
    let flags = [
        "--config",
        file.to_str().unwrap(),
        "--cell",
        "c4",
        "--filter",
        "paper",
        "--record",
        "run.mcap",
        "--listen",
        "tcp/127.0.0.1:7555",
    ];
    let expected = SiteConfig::effective(
        Some(&file),
        &Overrides {
            cell: Some("c4".into()),
            filter: Some(teleop_protocol::messages::FilterKind::Paper),
            record: Some("run.mcap".into()),
            listen: vec!["tcp/127.0.0.1:7555".into()],
            // The command line's effective configuration, with the simulator's default camera.
            default_camera: true,
            ..Overrides::default()
        },
    )
    .unwrap();
    assert_eq!(expected.cameras.len(), 1, "the simulator's default camera");

    let bin = workspace_binary("teleop-robot-site").unwrap();
    let print = |extra: &[&str]| {
        let out = Command::new(&bin)
            .arg("print-config")
            .args(extra)
            .args(flags)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };

    let toml_text = print(&["--toml"]);
    let printed = dir.path().join("printed.toml");
    std::fs::write(&printed, &toml_text).unwrap();
    let back = SiteConfig::load(&printed).unwrap_or_else(|e| panic!("{e}\n{toml_text}"));
    assert_eq!(back, expected, "{toml_text}");
    assert!(!toml_text.contains("PipelineConfig"), "{toml_text}");

    let json_text = print(&[]);
    let json: serde_json::Value = serde_json::from_str(&json_text).unwrap();
    assert_eq!(json["pipeline"]["smooth"]["v_max_m_s"], 0.2, "{json_text}");
    let raw: RawSiteConfig =
        serde_json::from_value(json).unwrap_or_else(|e| panic!("{e}\n{json_text}"));
    assert_eq!(SiteConfig::from_raw(raw).unwrap(), expected, "{json_text}");
}

/// A controller that never answers: `run --robot` fails the NULL handshake and says so once,
/// its fix list included (not once in the error and again in its source). `check --robot`
/// prints its fix once too.
#[test]
fn a_failed_handshake_is_reported_once() {
    let robot = FakeRobot::bind();
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let (ok, out) = run_site(&["run", "--robot", &robot.addr(), "--listen", &listen]);
    assert!(!ok, "{out}");
    assert!(robot.drain() > 0, "the handshake was never tried:\n{out}");
    for text in [
        "no reply from the MELFA controller",
        "TELEOP.prg",
        "AUTOMATIC",
    ] {
        assert_eq!(out.matches(text).count(), 1, "{text:?} in:\n{out}");
    }
    let (ok, out) = run_site(&["check", "--robot", &robot.addr(), "--listen", &listen]);
    assert!(!ok, "{out}");
    assert!(out.contains("FAIL  controller"), "{out}");
    assert_eq!(out.matches("TELEOP.prg").count(), 1, "{out}");
}
