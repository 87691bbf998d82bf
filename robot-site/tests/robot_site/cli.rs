//! The `teleop-robot-site` binary's command line: the run flags reach the effective
//! configuration, every subcommand that takes `--config` honours the file or refuses it naming
//! the key, and each subcommand shows only its own options. Being an integration test of this
//! package, it also makes `cargo test` build the binary, which tests/tests/net/topology.rs
//! starts as a separate process.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_teleop-robot-site");

/// Runs the binary with `args` until it exits (a refusal must come before anything starts: after
/// 30 s it is killed and the test fails); returns (exit success, stdout, stderr).
fn site(args: &[&str]) -> (bool, String, String) {
    let mut child = Command::new(BIN)
        .args(args)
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
            panic!("teleop-robot-site {args:?} still runs after 30 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let out = child.wait_with_output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_str().unwrap().to_owned()
}

#[test]
fn print_config_applies_the_run_flags() {
    let out = Command::new(BIN)
        .args(["print-config", "--cell", "c7", "--mode", "router"])
        .args([
            "--listen",
            "tcp/127.0.0.1:7999",
            "--connect",
            "tcp/127.0.0.1:7998",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["cell"], "c7");
    assert_eq!(j["zenoh"]["mode"], "router");
    assert_eq!(
        j["zenoh"]["listen"],
        serde_json::json!(["tcp/127.0.0.1:7999"])
    );
    assert_eq!(
        j["zenoh"]["connect"],
        serde_json::json!(["tcp/127.0.0.1:7998"])
    );
}

#[test]
fn an_unknown_mode_is_refused() {
    let out = Command::new(BIN)
        .args(["print-config", "--mode", "relay"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

/// The subcommands that take `--config`: the bare invocation (which is `run`) among them.
fn config_takers() -> Vec<Vec<&'static str>> {
    let mut v = vec![vec![], vec!["run"], vec!["check"], vec!["print-config"]];
    if cfg!(feature = "lab") {
        v.push(vec![
            "demo",
            "--no-camera",
            "--realtime",
            "off",
            "--max-s",
            "0.1",
        ]);
        v.push(vec![
            "eval",
            "--tasks",
            "peg-in-hole",
            "--seeds",
            "1",
            "--max-s",
            "0.1",
        ]);
    }
    v
}

#[test]
fn every_subcommand_that_takes_a_config_refuses_an_unknown_key_by_name() {
    let dir = tempfile::tempdir().unwrap();
    for (name, text, key) in [
        ("section.toml", "[pipline]\nfilter = \"paper\"\n", "pipline"),
        ("key.toml", "[pipeline]\nfilterr = \"paper\"\n", "filterr"),
        (
            "nested.toml",
            "[contact]\nstifness_n_m = [1.0, 1.0, 1.0]\n",
            "stifness_n_m",
        ),
    ] {
        let file = write(dir.path(), name, text);
        for cmd in config_takers() {
            let mut args = cmd.clone();
            args.extend(["--config", &file]);
            let (ok, out, err) = site(&args);
            assert!(!ok, "{args:?} accepted {name}:\n{out}{err}");
            assert!(
                out.contains(key) || err.contains(key),
                "{args:?} with {name} should name {key}:\n{out}{err}"
            );
        }
    }
}

/// `sim`, `metrics` and `export` use no site configuration: `--config` is not one of their
/// options (it was once accepted there and ignored).
#[test]
fn subcommands_without_a_configuration_refuse_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    let file = write(dir.path(), "cell.toml", "cell = \"c2\"\n");
    let mut cmds = vec![vec!["sim"]];
    if cfg!(feature = "lab") {
        cmds.push(vec!["metrics", "x.mcap"]);
        cmds.push(vec!["export", "--out", "ds", "x.mcap"]);
    }
    for cmd in cmds {
        let mut args = cmd.clone();
        args.extend(["--config", &file]);
        let (ok, out, err) = site(&args);
        assert!(!ok, "{args:?}: {out}{err}");
        assert!(
            err.contains("unexpected argument '--config'"),
            "{args:?}: {err}"
        );
    }
}

/// Each subcommand lists only its own options; the run flags before a subcommand are refused
/// rather than silently given to it.
#[test]
fn each_subcommand_shows_only_its_own_options() {
    let help = |cmd: &str| {
        let (ok, out, err) = site(&[cmd, "--help"]);
        assert!(ok, "{cmd} --help: {err}");
        out
    };
    let run_only = [
        "--robot",
        "--listen",
        "--connect",
        "--mode",
        "--foxglove",
        "--record",
    ];
    let run = help("run");
    for flag in run_only
        .iter()
        .chain(&["--config", "--cell", "--filter", "--realtime"])
    {
        assert!(run.contains(flag), "run --help lacks {flag}:\n{run}");
    }
    let sim = help("sim");
    for flag in run_only.iter().chain(&["--config", "--cell", "--filter"]) {
        assert!(!sim.contains(flag), "sim --help lists {flag}:\n{sim}");
    }
    assert!(sim.contains("--realtime"), "{sim}");
    if cfg!(feature = "lab") {
        let eval = help("eval");
        for flag in run_only
            .iter()
            .chain(&["--cell", "--filter ", "--realtime"])
        {
            assert!(!eval.contains(flag), "eval --help lists {flag}:\n{eval}");
        }
        assert!(
            eval.contains("--config") && eval.contains("--filters"),
            "{eval}"
        );
        let demo = help("demo");
        for flag in run_only {
            assert!(!demo.contains(flag), "demo --help lists {flag}:\n{demo}");
        }
        for flag in ["--config", "--filter", "--realtime", "--fixtures"] {
            assert!(demo.contains(flag), "demo --help lacks {flag}:\n{demo}");
        }
        for cmd in ["metrics", "export"] {
            let h = help(cmd);
            for flag in run_only.iter().chain(&["--config", "--realtime"]) {
                assert!(!h.contains(flag), "{cmd} --help lists {flag}:\n{h}");
            }
        }
        let (ok, _, err) = site(&["--realtime", "off", "demo", "--max-s", "0.1"]);
        assert!(!ok, "a run flag before `demo` was accepted: {err}");
        assert!(err.contains("--realtime"), "{err}");
    }
}

#[cfg(feature = "lab")]
mod lab {
    use super::*;
    use teleop_robot_site::eval::{DEFAULT_FILTERS, EvalPlan, parse_variants};
    use teleop_robot_site::pipeline::ContactMode;

    /// The labels of the runs of `eval ARGS --json` (one short run per variant).
    fn eval_labels(args: &[&str]) -> Vec<String> {
        let mut all = vec![
            "eval",
            "--tasks",
            "peg-in-hole",
            "--seeds",
            "1",
            "--max-s",
            "0.2",
            "--threads",
            "1",
            "--json",
        ];
        all.extend(args);
        let (ok, out, err) = site(&all);
        assert!(ok, "{all:?}: {err}");
        let j: serde_json::Value = serde_json::from_str(&out).unwrap();
        j["runs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["filter"].as_str().unwrap().to_owned())
            .collect()
    }

    #[test]
    fn eval_runs_the_files_configuration() {
        let dir = tempfile::tempdir().unwrap();
        let paper = write(dir.path(), "paper.toml", "[pipeline]\nfilter = \"paper\"\n");
        // The file's configuration, as `run` would drive it: paper with the safety layer on.
        assert_eq!(eval_labels(&["--config", &paper]), ["paper+safety"]);
        let bare = write(
            dir.path(),
            "bare.toml",
            "[pipeline]\nfilter = \"paper\"\n[pipeline.safety]\nenabled = false\n",
        );
        assert_eq!(eval_labels(&["--config", &bare]), ["paper"]);
        // --filters names the variants over the file's base.
        assert_eq!(
            eval_labels(&["--config", &paper, "--filters", "smooth,none"]),
            ["smooth", "none"]
        );
        assert_eq!(eval_labels(&[]).len(), 4, "{DEFAULT_FILTERS}");
    }

    #[test]
    fn the_eval_plan_takes_the_files_pipeline_and_contact() {
        let dir = tempfile::tempdir().unwrap();
        let file = write(
            dir.path(),
            "tuned.toml",
            "[pipeline.smooth]\nk_pos_per_s = 3.0\n[contact]\nmode = \"off\"\n",
        );
        let p = Path::new(&file);
        let plan = EvalPlan::from_args(Some(p), None, None).unwrap();
        assert_eq!(plan.base.smooth.k_pos_per_s, 3.0);
        assert_eq!(plan.contact.mode, ContactMode::Off);
        assert_eq!(plan.variants.len(), 1);
        assert_eq!(plan.variants[0].label(), "smooth");
        // --contact over the file's mode; --filters over its filter.
        let plan = EvalPlan::from_args(Some(p), Some("paper"), Some("stiffness")).unwrap();
        assert_eq!(plan.contact.mode, ContactMode::Stiffness);
        assert_eq!(plan.base.smooth.k_pos_per_s, 3.0);
        assert_eq!(plan.variants, parse_variants("paper").unwrap());
        // No file: today's defaults and the four published variants.
        let plan = EvalPlan::from_args(None, None, None).unwrap();
        assert_eq!(plan.variants, parse_variants(DEFAULT_FILTERS).unwrap());
        assert_eq!(plan.contact.mode, ContactMode::Stiffness);
    }

    #[test]
    fn eval_refuses_keys_it_cannot_use_by_name() {
        let dir = tempfile::tempdir().unwrap();
        for (text, key) in [
            ("cell = \"c2\"\n", "cell"),
            (
                "[zenoh]\nlisten = [\"tcp/127.0.0.1:7999\"]\n",
                "zenoh.listen",
            ),
            ("[controller]\ncycle_ms = 7.11\n", "controller.cycle_ms"),
            ("record = \"r.mcap\"\n", "record"),
            ("[sim.world]\ntable_z_m = 0.0\n", "sim.world.table_z_m"),
        ] {
            let file = write(dir.path(), "f.toml", text);
            let (ok, out, err) = site(&["eval", "--config", &file, "--max-s", "0.1"]);
            assert!(!ok, "{text}: {out}");
            assert!(
                err.contains(&format!("{key} is not used by `eval`")),
                "{text}: {err}"
            );
        }
    }

    #[test]
    fn demo_runs_the_files_filter() {
        let dir = tempfile::tempdir().unwrap();
        let paper = write(dir.path(), "paper.toml", "[pipeline]\nfilter = \"paper\"\n");
        let out = dir.path().join("out");
        let args = |extra: &[&'static str]| {
            let mut a = vec![
                "demo".to_owned(),
                "--no-camera".into(),
                "--config".into(),
                paper.clone(),
                "--realtime".into(),
                "off".into(),
                "--max-s".into(),
                "0.3".into(),
                "--out".into(),
                out.to_str().unwrap().into(),
            ];
            a.extend(extra.iter().map(|s| s.to_string()));
            a
        };
        let run = |a: Vec<String>| {
            let a: Vec<&str> = a.iter().map(String::as_str).collect();
            let (ok, _, err) = site(&a);
            assert!(ok, "{a:?}: {err}");
            err
        };
        let err = run(args(&[]));
        assert!(err.contains("filter paper"), "{err}");
        assert!(out.join("peg-in-hole_paper.mcap").is_file());
        // --filter over the file.
        let err = run(args(&["--filter", "none"]));
        assert!(err.contains("filter none"), "{err}");
        assert!(out.join("peg-in-hole_none.mcap").is_file());
    }

    #[test]
    fn demo_refuses_what_it_sets_itself_by_name() {
        let dir = tempfile::tempdir().unwrap();
        for (text, extra, key) in [
            (
                "[zenoh]\nconnect = [\"tcp/127.0.0.1:7999\"]\n",
                None,
                "zenoh.connect",
            ),
            ("record = \"r.mcap\"\n", None, "record"),
            (
                "[controller]\nkind = \"melfa\"\nrobot = \"127.0.0.1:10000\"\n",
                None,
                "controller.kind",
            ),
            (
                "[sim.world]\ntable_z_m = 0.0\n",
                Some("--fixtures"),
                "sim.world.table_z_m",
            ),
        ] {
            let file = write(dir.path(), "f.toml", text);
            let mut args = vec!["demo", "--no-camera", "--config", &file, "--max-s", "0.1"];
            args.extend(extra);
            let (ok, out, err) = site(&args);
            assert!(!ok, "{text}: {out}");
            assert!(
                err.contains(&format!("{key} is not used by `demo`")),
                "{text}: {err}"
            );
        }
        // The simulator's world from the file is the demo's without --fixtures.
        let cfg = teleop_robot_site::config::SiteConfig::parse("[sim.world]\ntable_z_m = 0.0", "t")
            .unwrap();
        assert!(teleop_robot_site::demo::check_demo_config(&cfg, false).is_ok());
    }
}
