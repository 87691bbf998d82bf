//! Fuzz target `config_parse`: both agents' TOML configuration, parse and validate.
//!
//! The input, if UTF-8, is read as a robot-site file (`SiteConfig::parse`) and as an operator
//! file (`RawConfig::from_toml` then `Config::from_raw`).
//!
//! Properties:
//! - parsing and validation never panic;
//! - an operator file that parses prints (`to_toml`, what `print-config` writes) to a text that
//!   parses again to the same `RawConfig` and prints identically; if it validated, the printed
//!   file validates too;
//! - a site file that parses re-serialises (the raw table through `toml`) to a text that parses
//!   and validates the same way, with the same effective configuration (`to_json`).

#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use teleop_operator::config::{Config, RawConfig};
use teleop_robot_site::config::{RawSiteConfig, SiteConfig};

fn operator(text: &str) {
    let Ok(raw) = RawConfig::from_toml(text, Path::new("fuzz.toml")) else {
        return;
    };
    let printed = raw.to_toml();
    let back = RawConfig::from_toml(&printed, Path::new("printed.toml"))
        .unwrap_or_else(|e| panic!("printed operator config does not parse: {e}\n{printed}"));
    assert_eq!(back.to_toml(), printed, "print is not a fixpoint");
    let valid = Config::from_raw(raw.clone()).is_ok();
    if valid {
        assert_eq!(back, raw, "validated operator config changed across print");
    }
    assert_eq!(Config::from_raw(back).is_ok(), valid);
}

fn site(text: &str) {
    let Ok(raw) = toml::from_str::<RawSiteConfig>(text) else {
        assert!(SiteConfig::parse(text, "fuzz.toml").is_err());
        return;
    };
    let first = SiteConfig::parse(text, "fuzz.toml");
    let printed = match toml::to_string(&raw) {
        Ok(p) => p,
        Err(e) => panic!("a parsed site config does not print: {e}"),
    };
    let second = SiteConfig::parse(&printed, "printed.toml");
    match (first, second) {
        (Ok(a), Ok(b)) => assert_eq!(a.to_json(), b.to_json(), "{printed}"),
        (Err(_), Err(_)) => {}
        (a, b) => panic!(
            "validity changed across print: {:?} vs {:?}\n{printed}",
            a.err(),
            b.err()
        ),
    }
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    operator(text);
    site(text);
});
