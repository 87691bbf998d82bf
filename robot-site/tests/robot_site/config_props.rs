//! Property tests of the site configuration (the bounded, in-CI twin of the `config_parse` fuzz
//! target in fuzz/): arbitrary and mutated TOML never panics the loader; a valid file survives
//! being printed and read back, and so does what `print-config` prints (TOML and JSON); an
//! unknown key in any table is refused with its name.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use proptest::prelude::*;
use teleop_protocol::messages::FilterKind;
use teleop_robot_site::config::{ControllerChoice, Overrides, RawSiteConfig, SiteConfig};

/// The example files, plus one that opens every table the loader knows.
const EXAMPLES: [&str; 3] = [
    include_str!("../../../configs/cell.toml"),
    include_str!("../../../configs/cell-sim.toml"),
    include_str!("../../../fuzz/seeds/config_parse/cell-full.toml"),
];

/// Every table of the site file, as dotted paths ("" is the root).
const TABLES: [&str; 11] = [
    "",
    "zenoh",
    "controller",
    "publish",
    "lease",
    "pipeline",
    "pipeline.intake",
    "pipeline.watchdog",
    "pipeline.paper",
    "pipeline.smooth",
    "pipeline.safety",
];

/// Parses, and for a file that parses re-serialises its raw tables and parses again: the same
/// verdict and the same effective configuration. Returns whether the text validated.
fn parse_and_reprint(text: &str) -> bool {
    let first = SiteConfig::parse(text, "t.toml");
    let Ok(raw) = toml::from_str::<RawSiteConfig>(text) else {
        assert!(
            first.is_err(),
            "the loader accepted what the raw parser refused"
        );
        return false;
    };
    let printed = toml::to_string(&raw).expect("a parsed file prints");
    let second = SiteConfig::parse(&printed, "printed.toml");
    match (&first, &second) {
        (Ok(a), Ok(b)) => assert_eq!(a.to_json(), b.to_json(), "{printed}"),
        (Err(_), Err(_)) => {}
        _ => panic!(
            "verdict changed across printing: {:?} / {:?}\n{printed}",
            first.as_ref().err(),
            second.as_ref().err()
        ),
    }
    first.is_ok()
}

/// `print-config`'s two forms read back: the TOML (`--toml`) as a config file, the JSON into
/// [`RawSiteConfig`] (whose unknown-key refusal still applies). Both must give `cfg` again;
/// returns the TOML's, after checking the JSON's equals it.
fn loads_back(cfg: &SiteConfig) -> SiteConfig {
    let text = cfg.to_toml().unwrap();
    let from_toml =
        SiteConfig::parse(&text, "printed.toml").unwrap_or_else(|e| panic!("{e}\n{text}"));
    let raw: RawSiteConfig = serde_json::from_value(cfg.to_json()).unwrap();
    let from_json = SiteConfig::from_raw(raw).unwrap();
    assert_eq!(from_json, from_toml, "{text}");
    from_toml
}

#[test]
fn examples_print_and_load_back() {
    for text in EXAMPLES {
        let cfg = SiteConfig::parse(text, "example.toml").unwrap();
        assert_eq!(loads_back(&cfg), cfg);
        assert!(!cfg.to_json().to_string().contains("PipelineConfig"));
    }
}

#[test]
fn examples_validate_and_reprint() {
    for text in EXAMPLES {
        assert!(parse_and_reprint(text), "{text}");
    }
}

/// One edit of a text: insert, delete or replace at a position (a fraction of the length).
#[derive(Debug, Clone)]
enum Edit {
    Insert(f64, char),
    Delete(f64),
    Replace(f64, char),
}

fn edit() -> impl Strategy<Value = Edit> {
    // Characters that matter to TOML, plus some that do not.
    let ch = prop::sample::select(
        "[]{}=\"'.,#\n \t-+_019eExnaifltru\\:/"
            .chars()
            .collect::<Vec<_>>(),
    );
    prop_oneof![
        (0.0..1.0, ch.clone()).prop_map(|(at, c)| Edit::Insert(at, c)),
        (0.0..1.0).prop_map(Edit::Delete),
        (0.0..1.0, ch).prop_map(|(at, c)| Edit::Replace(at, c)),
    ]
}

fn apply(text: &str, edits: &[Edit]) -> String {
    let mut chars: Vec<char> = text.chars().collect();
    for e in edits {
        let at = |f: f64, n: usize| ((f * n as f64) as usize).min(n);
        match *e {
            Edit::Insert(f, c) => {
                let i = at(f, chars.len());
                chars.insert(i, c);
            }
            Edit::Delete(f) if !chars.is_empty() => {
                let i = at(f, chars.len() - 1);
                chars.remove(i);
            }
            Edit::Replace(f, c) if !chars.is_empty() => {
                let i = at(f, chars.len() - 1);
                chars[i] = c;
            }
            _ => {}
        }
    }
    chars.into_iter().collect()
}

prop_compose! {
    /// A site file with every range-checked value drawn inside its documented range.
    fn valid_file()(
        cell in "[A-Za-z0-9_-]{1,24}",
        mode in prop::sample::select(vec!["peer", "client", "router"]),
        port in 1024u16..65535,
        multicast in any::<bool>(),
        cycle_ms in 1.0f64..=20.0,
        feedback_hz in 0.5f64..=1000.0,
        status_hz in 5.0f64..=1000.0,
        ttl_ms in 100u64..=60_000,
        clock_sync_hz in 2.0f64..=1000.0,
        filter in prop::sample::select(vec!["paper", "smooth", "none"]),
        max_age_s in 0.001f64..=10.0,
        record in proptest::option::of("[a-z]{1,8}\\.mcap"),
    ) -> String {
        let record = record.map(|r| format!("record = {r:?}\n")).unwrap_or_default();
        format!(
            "cell = {cell:?}\n{record}\
             [zenoh]\nmode = {mode:?}\nlisten = [\"tcp/127.0.0.1:{port}\"]\nmulticast = {multicast}\n\
             [controller]\nkind = \"sim\"\ncycle_ms = {cycle_ms:?}\n\
             [publish]\nfeedback_hz = {feedback_hz:?}\nstatus_hz = {status_hz:?}\n\
             [lease]\nttl_ms = {ttl_ms}\nclock_sync_hz = {clock_sync_hz:?}\n\
             [pipeline]\nfilter = {filter:?}\n\
             [pipeline.intake]\nmax_age_s = {max_age_s:?}\n"
        )
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn arbitrary_text_never_panics(s in "\\PC{0,300}") {
        parse_and_reprint(&s);
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        parse_and_reprint(&String::from_utf8_lossy(&bytes));
    }

    #[test]
    fn mutated_examples_never_panic(
        which in 0..EXAMPLES.len(),
        edits in proptest::collection::vec(edit(), 1..8),
    ) {
        parse_and_reprint(&apply(EXAMPLES[which], &edits));
    }

    #[test]
    fn valid_files_round_trip(text in valid_file()) {
        let cfg = SiteConfig::parse(&text, "t.toml");
        prop_assert!(cfg.is_ok(), "{:?}\n{}", cfg.err(), text);
        prop_assert!(parse_and_reprint(&text));
        // What print-config serves reflects the file exactly (floats bit for bit).
        let cfg = cfg.unwrap();
        let raw: toml::Table = toml::from_str(&text).unwrap();
        let json = cfg.to_json();
        prop_assert_eq!(json["cell"].as_str(), raw["cell"].as_str());
        prop_assert_eq!(
            json["controller"]["cycle_ms"].as_f64(),
            raw["controller"]["cycle_ms"].as_float()
        );
        prop_assert_eq!(
            json["publish"]["feedback_hz"].as_f64(),
            raw["publish"]["feedback_hz"].as_float()
        );
        prop_assert_eq!(json["lease"]["ttl_ms"].as_i64(), raw["lease"]["ttl_ms"].as_integer());
        prop_assert_eq!(json["pipeline"]["filter"].as_str(), raw["pipeline"]["filter"].as_str());
        prop_assert_eq!(
            json["pipeline"]["intake"]["max_age_s"].as_f64(),
            raw["pipeline"]["intake"]["max_age_s"].as_float()
        );
        prop_assert_eq!(json["zenoh"]["mode"].as_str(), raw["zenoh"]["mode"].as_str());
        // And it loads back: the TOML as a file, the JSON into the file's tables.
        prop_assert_eq!(&loads_back(&cfg), &cfg);
    }

    #[test]
    fn unknown_key_anywhere_is_refused_by_name(
        which in 0..EXAMPLES.len(),
        table in prop::sample::select(TABLES.to_vec()),
        name in "x_[a-z0-9_]{1,12}",
        value in prop_oneof![
            Just(toml::Value::Integer(1)),
            Just(toml::Value::String("s".into())),
            Just(toml::Value::Boolean(true)),
            Just(toml::Value::Array(vec![])),
            Just(toml::Value::Table(toml::Table::new())),
        ],
    ) {
        let mut doc: toml::Table = toml::from_str(EXAMPLES[which]).unwrap();
        let mut t = &mut doc;
        for part in table.split('.').filter(|p| !p.is_empty()) {
            t = t
                .entry(part)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .unwrap();
        }
        t.insert(name.clone(), value);
        let text = toml::to_string(&doc).unwrap();
        let e = SiteConfig::parse(&text, "t.toml");
        prop_assert!(e.is_err(), "{}.{} accepted:\n{}", table, name, text);
        let msg = e.unwrap_err().to_string();
        prop_assert!(msg.contains(&name), "{}.{}: {}", table, name, msg);
    }
}

#[test]
fn unknown_key_in_the_workspace_box_is_named() {
    let text = EXAMPLES[2].replace("max_m = [", "x_colour = 1\nmax_m = [");
    let msg = SiteConfig::parse(&text, "t.toml").unwrap_err().to_string();
    assert!(msg.contains("x_colour"), "{msg}");
}

/// A real controller the tests never reach (the address is only parsed here).
const ROBOT: &str = "192.0.2.20:10000";

fn robot_flag() -> Overrides {
    Overrides {
        robot: Some(ROBOT.parse().unwrap()),
        ..Overrides::default()
    }
}

/// Site files that a simulator may run but a real controller must never.
const UNSAFE_FOR_A_ROBOT: [(&str, &str); 3] = [
    ("[pipeline]\nfilter = \"none\"\n", "pipeline.filter"),
    (
        "[pipeline.safety]\nenabled = false\n",
        "pipeline.safety.enabled",
    ),
    (
        "[pipeline]\nfilter = \"none\"\n[pipeline.safety]\nenabled = false\n",
        "pipeline.filter",
    ),
];

#[test]
fn robot_flag_over_an_unsafe_file_is_refused_naming_the_key() {
    for (text, key) in UNSAFE_FOR_A_ROBOT {
        let raw = RawSiteConfig::parse(text, "unsafe.toml").unwrap();
        // The file alone runs the simulator.
        SiteConfig::from_raw(raw.clone()).unwrap_or_else(|e| panic!("{text}: {e}"));
        let e = SiteConfig::from_raw_with(raw.clone(), &robot_flag())
            .expect_err(text)
            .to_string();
        assert!(e.contains(key), "{text}: {e} should name {key}");
        assert!(e.contains("controller.kind = \"melfa\""), "{e}");
        assert!(
            e.contains("--robot"),
            "{e} should say the flag made it melfa"
        );
        // `--sim` over a file that says melfa takes the simulator, which may run it.
        let mut melfa = raw;
        melfa.controller.kind = ControllerChoice::Melfa;
        melfa.controller.robot = Some(ROBOT.parse().unwrap());
        let e = SiteConfig::from_raw(melfa.clone())
            .expect_err(text)
            .to_string();
        assert!(e.contains(key), "{e}");
        let sim = Overrides {
            sim: true,
            ..Overrides::default()
        };
        SiteConfig::from_raw_with(melfa, &sim).unwrap_or_else(|e| panic!("{text}: {e}"));
    }
}

#[test]
fn filter_flag_none_with_a_robot_is_refused_whichever_side_says_robot() {
    let none = Overrides {
        filter: Some(FilterKind::None),
        ..robot_flag()
    };
    let e = SiteConfig::from_raw_with(RawSiteConfig::default(), &none)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("pipeline.filter") && e.contains("--filter"),
        "{e}"
    );
    let file = format!("[controller]\nkind = \"melfa\"\nrobot = \"{ROBOT}\"\n");
    let filter_only = Overrides {
        filter: Some(FilterKind::None),
        ..Overrides::default()
    };
    let raw = RawSiteConfig::parse(&file, "cell.toml").unwrap();
    let e = SiteConfig::from_raw_with(raw.clone(), &filter_only)
        .unwrap_err()
        .to_string();
    assert!(e.contains("pipeline.filter"), "{e}");
    // And a safe filter over that file is fine.
    let paper = Overrides {
        filter: Some(FilterKind::Paper),
        ..Overrides::default()
    };
    let ok = SiteConfig::from_raw_with(raw, &paper).unwrap();
    assert_eq!(ok.pipeline.filter, FilterKind::Paper);
}

#[test]
fn robot_and_sim_flags_exclude_each_other() {
    let both = Overrides {
        sim: true,
        ..robot_flag()
    };
    let e = SiteConfig::from_raw_with(RawSiteConfig::default(), &both).unwrap_err();
    assert!(e.to_string().contains("--sim"), "{e}");
}

#[test]
fn effective_reads_the_file_then_the_flags() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("unsafe.toml");
    std::fs::write(&path, "[pipeline.safety]\nenabled = false\n").unwrap();
    assert!(SiteConfig::effective(Some(&path), &Overrides::default()).is_ok());
    let e = SiteConfig::effective(Some(&path), &robot_flag())
        .unwrap_err()
        .to_string();
    assert!(e.contains("pipeline.safety.enabled"), "{e}");
    // Without a file: the defaults, then the flags.
    let cfg = SiteConfig::effective(None, &robot_flag()).unwrap();
    assert_eq!(cfg.controller.kind, ControllerChoice::Melfa);
    assert_eq!(cfg.controller.robot, Some(ROBOT.parse().unwrap()));
    assert!(cfg.validate().is_ok());
    // A loaded configuration edited afterwards is checked again by `validate`.
    let mut edited = cfg;
    edited.pipeline.safety.enabled = false;
    assert!(edited.validate().is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// A flag is the same as writing its value in the file: `--robot` over any valid file
    /// gets the verdict (and the configuration) of that file with `kind = "melfa"` written in.
    #[test]
    fn robot_flag_equals_melfa_in_the_file(text in valid_file()) {
        let by_flag = SiteConfig::from_raw_with(
            RawSiteConfig::parse(&text, "t.toml").unwrap(),
            &robot_flag(),
        );
        let written = text.replace(
            "kind = \"sim\"",
            &format!("kind = \"melfa\"\nrobot = \"{ROBOT}\""),
        );
        let in_file = SiteConfig::parse(&written, "t.toml");
        match (&by_flag, &in_file) {
            (Ok(a), Ok(b)) => prop_assert_eq!(a.to_json(), b.to_json()),
            (Err(a), Err(b)) => {
                let (a, b) = (a.to_string(), b.to_string());
                prop_assert!(a.contains("pipeline.filter") == b.contains("pipeline.filter"), "{} / {}", a, b);
            }
            _ => prop_assert!(false, "flag {:?} / file {:?}\n{}", by_flag.err(), in_file.err(), written),
        }
        prop_assert_eq!(by_flag.is_ok(), !text.contains("filter = \"none\""));
    }
}
