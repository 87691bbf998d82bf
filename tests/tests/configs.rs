//! Every example configuration in configs/ loads and validates; unknown keys are named.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::path::Path;

use teleop_robot_site::config::SiteConfig;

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
