//! Site configuration (docs/CONTRACT.md §8): TOML parsed into raw structs that reject unknown keys
//! by name, the command line's [`Overrides`] applied, then validated once into [`SiteConfig`]
//! ([`SiteConfig::effective`]). The only place configuration is checked, and it checks what
//! will run, after every override; it does no I/O beyond reading the file it is given.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use teleop_protocol::CellId;
use teleop_protocol::messages::FilterKind;

use crate::camera::config::{CameraConfig, CameraSpec};
use crate::melfa::realtime::RtPolicy;
use crate::melfa::sim::SimSection;
use crate::pipeline::admittance::{ContactConfig, ContactConfigError};
use crate::pipeline::config::PipelineConfig;

/// Configuration failures. Each names the key or the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// TOML syntax, a wrong type, or an unknown key (the message names it).
    #[error("config {origin}: {message}")]
    Parse {
        /// File name or `<string>`.
        origin: String,
        /// The parser's message, naming the key.
        message: String,
    },
    /// A value out of range.
    #[error("config: {key} {problem}")]
    Invalid {
        /// Dotted key.
        key: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// The configuration could not be written out (`print-config`; not expected to happen).
    #[error("config: cannot print {section}: {message}")]
    Print {
        /// The section.
        section: &'static str,
        /// The serializer's message.
        message: String,
    },
    /// A key the subcommand cannot use (it sets that value itself, or has nothing it applies
    /// to): refused by name rather than ignored.
    #[error("config: {key} is not used by `{by}`: {why}; remove it from the file for `{by}`")]
    NotUsed {
        /// Dotted key.
        key: String,
        /// The subcommand.
        by: &'static str,
        /// What that subcommand does instead.
        why: &'static str,
    },
    /// The pipeline section is invalid.
    #[error("config: pipeline: {0}")]
    Pipeline(#[from] crate::pipeline::config::ConfigError),
    /// The `[contact]` section is invalid.
    #[error("config: {0}")]
    Contact(#[from] ContactConfigError),
    /// A `[[camera]]` table is invalid (the message names the table and the key).
    #[error("config: {0}")]
    Camera(#[from] crate::camera::config::CameraConfigError),
}

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Peer (default): talks directly to the operator on a LAN.
    #[default]
    Peer,
    /// Client of a router.
    Client,
    /// Router: the cell PC routes for others.
    Router,
}

impl ZenohMode {
    /// Zenoh's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
            Self::Router => "router",
        }
    }
}

impl std::str::FromStr for ZenohMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "peer" => Ok(Self::Peer),
            "client" => Ok(Self::Client),
            "router" => Ok(Self::Router),
            o => Err(format!(
                "unknown mode {o:?}; expected peer, client or router"
            )),
        }
    }
}

/// `[zenoh]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// Session mode.
    pub mode: ZenohMode,
    /// Listen endpoints, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Connect endpoints, e.g. `tcp/192.168.1.10:7447`.
    pub connect: Vec<String>,
    /// Multicast scouting. Off by default: explicit endpoints are reliable, multicast is not.
    pub multicast: bool,
    /// Optional Zenoh JSON5 config file merged first (TLS, ACL, auth); our keys override it.
    pub config_file: Option<PathBuf>,
}

impl Default for ZenohConfig {
    fn default() -> Self {
        Self {
            mode: ZenohMode::Peer,
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            multicast: false,
            config_file: None,
        }
    }
}

/// Which controller to drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ControllerChoice {
    /// The embedded simulator on loopback (default).
    #[default]
    Sim,
    /// A real MELFA controller at `robot`.
    Melfa,
}

/// `[controller]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// `sim` or `melfa`.
    pub kind: ControllerChoice,
    /// Controller address for `melfa` (Mxt UDP, port 10000).
    pub robot: Option<SocketAddr>,
    /// Control cycle, ms: 3.5 (CR800-D) or 7.11 (CR750 / CR800 with user mechanical).
    pub cycle_ms: f64,
    /// SCHED_FIFO + mlockall on the cycle-keeping threads (the driver's and the embedded
    /// simulator's): `"auto"` (default: when the process may, else one warning line), `"on"`
    /// (`check` fails when not permitted), `"off"`. The old booleans still load (`true` = on,
    /// `false` = off). docs/CONTRACT.md §6.4, docs/DEPLOY.md.
    #[serde(deserialize_with = "realtime_policy")]
    pub realtime: RtPolicy,
    /// First bit of the gripper's hand-output window (900 on CR800).
    pub hand_bit_top: u16,
    /// F/T monitor datagram address (unconfirmed on real hardware; simulator: automatic).
    pub ft_monitor: Option<SocketAddr>,
    /// R3 text-protocol address for alarm text and reset (default: the controller's IP, port
    /// 10001). Set it for a controller simulator run as its own process.
    pub r3: Option<SocketAddr>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            kind: ControllerChoice::Sim,
            robot: None,
            cycle_ms: 3.5,
            realtime: RtPolicy::Auto,
            hand_bit_top: 900,
            ft_monitor: None,
            r3: None,
        }
    }
}

/// Parses a `controller.realtime` value as written on the command line (`--realtime`) or in a
/// file: `auto`, `on` or `off`; anything else is refused by name.
pub fn parse_realtime(s: &str) -> Result<RtPolicy, String> {
    match s {
        "auto" => Ok(RtPolicy::Auto),
        "on" => Ok(RtPolicy::On),
        "off" => Ok(RtPolicy::Off),
        o => Err(format!(
            "unknown realtime policy {o:?}; expected \"auto\", \"on\" or \"off\""
        )),
    }
}

/// `controller.realtime`: a policy name, or the boolean older files carry (`true` = on,
/// `false` = off).
fn realtime_policy<'de, D: serde::Deserializer<'de>>(d: D) -> Result<RtPolicy, D::Error> {
    struct V;
    impl serde::de::Visitor<'_> for V {
        type Value = RtPolicy;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("\"auto\", \"on\", \"off\" (or a boolean: true = on, false = off)")
        }
        fn visit_bool<E: serde::de::Error>(self, v: bool) -> Result<RtPolicy, E> {
            Ok(if v { RtPolicy::On } else { RtPolicy::Off })
        }
        fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<RtPolicy, E> {
            parse_realtime(v).map_err(E::custom)
        }
    }
    d.deserialize_any(V)
}

/// `[publish]` rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PublishConfig {
    /// `joint_states`, `ee_pose` and `wrench` rate, Hz.
    pub feedback_hz: f64,
    /// `status` rate, Hz (also sent on every state change).
    pub status_hz: f64,
}

impl Default for PublishConfig {
    fn default() -> Self {
        Self {
            feedback_hz: 100.0,
            status_hz: 5.0,
        }
    }
}

/// `[lease]` and clock sync.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LeaseConfig {
    /// Lease time-to-live, ms.
    pub ttl_ms: u64,
    /// Clock-sync queries per second to the lease holder.
    pub clock_sync_hz: f64,
    /// Answer the docs/CONTRACT.md §4 selector `teleop/{cell}/site/lease?op=ID;action=…` (default
    /// true). The keyed form `teleop/{cell}/site/lease/{op}?action=…` is always served; set this to
    /// false behind a router whose ACL grants each operator its own lease key
    /// (docs/SECURITY.md), and the legacy key then answers `granted: false` naming the keyed
    /// form.
    pub legacy_selector: bool,
}

impl Default for LeaseConfig {
    fn default() -> Self {
        Self {
            ttl_ms: 1000,
            clock_sync_hz: 4.0,
            legacy_selector: true,
        }
    }
}

/// The file as written.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RawSiteConfig {
    /// Robot cell id.
    pub cell: Option<String>,
    /// Zenoh.
    pub zenoh: ZenohConfig,
    /// Controller.
    pub controller: ControllerConfig,
    /// Filters, watchdogs, safety.
    pub pipeline: Option<toml::Value>,
    /// Publish rates.
    pub publish: PublishConfig,
    /// Lease and clock sync.
    pub lease: LeaseConfig,
    /// MCAP file to record to.
    pub record: Option<PathBuf>,
    /// `[foxglove] bind`: the live Foxglove view (off unless set).
    pub foxglove: teleop_viz::FoxgloveConfig,
    /// Contact behaviour (docs/CONTRACT.md §6.3a).
    pub contact: ContactConfig,
    /// The embedded simulator's world (used with `controller.kind = "sim"`).
    pub sim: SimSection,
    /// `[[camera]]` tables; absent: none, or the default `sim` camera where the command line
    /// asks for it ([`Overrides::default_camera`]); `camera = []` is none at all.
    pub camera: Option<Vec<CameraConfig>>,
}

/// Validated configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteConfig {
    /// Robot cell id.
    pub cell: CellId,
    /// Zenoh.
    pub zenoh: ZenohConfig,
    /// Controller.
    pub controller: ControllerConfig,
    /// Pipeline (validated).
    pub pipeline: PipelineConfig,
    /// Publish rates.
    pub publish: PublishConfig,
    /// Lease.
    pub lease: LeaseConfig,
    /// Recording target.
    pub record: Option<PathBuf>,
    /// The live Foxglove view.
    pub foxglove: teleop_viz::FoxgloveConfig,
    /// Contact behaviour (docs/CONTRACT.md §6.3a).
    pub contact: ContactConfig,
    /// The embedded simulator's world.
    pub sim: SimSection,
    /// The cameras, checked (their tables are in `CameraSpec::table`).
    pub cameras: Vec<CameraSpec>,
}

/// What the command line sets over the file (docs/CONTRACT.md §8): `--cell`, `--robot` / `--sim`,
/// `--filter`, `--record`, `--listen`, `--connect`, `--mode`, `--realtime`. The site reads no environment
/// variable for its configuration (`RUST_LOG` only sets the log filter).
///
/// Applied by [`SiteConfig::effective`] *before* the one validation, so a flag can never
/// bring in a combination the file alone would be refused for.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// `--cell`.
    pub cell: Option<String>,
    /// `--robot IP:PORT`: drive a real controller there (`controller.kind = "melfa"`).
    pub robot: Option<SocketAddr>,
    /// `--sim`: the embedded simulator (`controller.kind = "sim"`).
    pub sim: bool,
    /// `--filter`.
    pub filter: Option<FilterKind>,
    /// `--record`.
    pub record: Option<PathBuf>,
    /// `--listen` (replaces the file's list when not empty).
    pub listen: Vec<String>,
    /// `--connect` (replaces the file's list when not empty).
    pub connect: Vec<String>,
    /// `--mode`.
    pub mode: Option<ZenohMode>,
    /// `--realtime` (`controller.realtime`).
    pub realtime: Option<RtPolicy>,
    /// `--foxglove ADDR` (`foxglove.bind`).
    pub foxglove: Option<SocketAddr>,
    /// With the embedded simulator and no `[[camera]]` key in the file, stream the default
    /// `sim` camera (`run --sim` and `demo` set it).
    pub default_camera: bool,
    /// `--no-camera`: no camera at all, whatever the file says.
    pub no_camera: bool,
}

/// Which values came from the command line, so a refusal can say where they came from.
#[derive(Debug, Clone, Copy, Default)]
struct Origins {
    kind: Option<&'static str>,
    filter: Option<&'static str>,
}

impl Origins {
    fn of(o: &Overrides) -> Self {
        Self {
            kind: if o.robot.is_some() {
                Some("--robot")
            } else if o.sim {
                Some("--sim")
            } else {
                None
            },
            filter: o.filter.map(|_| "--filter"),
        }
    }
}

fn from_flag(flag: Option<&str>) -> String {
    flag.map(|f| format!(", from {f}")).unwrap_or_default()
}

impl RawSiteConfig {
    /// Reads a TOML file (syntax, types and unknown keys only; nothing is validated yet).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses TOML text (syntax, types and unknown keys only).
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            origin: origin.to_owned(),
            message: e.to_string(),
        })
    }
}

impl SiteConfig {
    /// Defaults: cell1, peer on tcp/127.0.0.1:7447, simulator, smooth filter.
    pub fn defaults() -> Result<Self, ConfigError> {
        Self::from_raw(RawSiteConfig::default())
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::from_raw(RawSiteConfig::load(path)?)
    }

    /// Parses and validates TOML text.
    pub fn parse(text: &str, origin: &str) -> Result<Self, ConfigError> {
        Self::from_raw(RawSiteConfig::parse(text, origin)?)
    }

    /// Validates a raw configuration.
    pub fn from_raw(raw: RawSiteConfig) -> Result<Self, ConfigError> {
        Self::from_raw_with(raw, &Overrides::default())
    }

    /// The effective configuration of every entry path (`run`, `check`, `print-config`, and
    /// `demo` and `eval`, which then refuse by name what they cannot use): the file (or the
    /// defaults), then every override, then one validation of the result.
    pub fn effective(file: Option<&Path>, overrides: &Overrides) -> Result<Self, ConfigError> {
        let raw = match file {
            Some(p) => RawSiteConfig::load(p)?,
            None => RawSiteConfig::default(),
        };
        Self::from_raw_with(raw, overrides)
    }

    /// Applies `o` to `raw`, then validates the result once ([`SiteConfig::validate`]).
    pub fn from_raw_with(mut raw: RawSiteConfig, o: &Overrides) -> Result<Self, ConfigError> {
        if o.robot.is_some() && o.sim {
            return Err(ConfigError::Invalid {
                key: "controller.kind",
                problem: "--robot and --sim exclude each other".into(),
            });
        }
        if let Some(c) = &o.cell {
            raw.cell = Some(c.clone());
        }
        if let Some(r) = o.robot {
            raw.controller.kind = ControllerChoice::Melfa;
            raw.controller.robot = Some(r);
        }
        if o.sim {
            raw.controller.kind = ControllerChoice::Sim;
        }
        if let Some(r) = &o.record {
            raw.record = Some(r.clone());
        }
        if !o.listen.is_empty() {
            raw.zenoh.listen = o.listen.clone();
        }
        if !o.connect.is_empty() {
            raw.zenoh.connect = o.connect.clone();
        }
        if let Some(m) = o.mode {
            raw.zenoh.mode = m;
        }
        if let Some(p) = o.realtime {
            raw.controller.realtime = p;
        }
        if let Some(a) = o.foxglove {
            raw.foxglove.bind = Some(a);
        }
        let cell = CellId::new(raw.cell.unwrap_or_else(|| "cell1".into())).map_err(|e| {
            ConfigError::Invalid {
                key: "cell",
                problem: e.to_string(),
            }
        })?;
        let mut pipeline: PipelineConfig = match raw.pipeline {
            Some(v) => v
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin: "[pipeline]".into(),
                    message: e.to_string(),
                })?,
            None => PipelineConfig::default(),
        };
        if let Some(f) = o.filter {
            pipeline.filter = f;
        }
        pipeline.cycle_s = raw.controller.cycle_ms * 1e-3;
        let tables = match (o.no_camera, raw.camera) {
            (true, _) => Vec::new(),
            (false, Some(t)) => t,
            (false, None) if o.default_camera && raw.controller.kind == ControllerChoice::Sim => {
                vec![CameraConfig::sim_default()]
            }
            (false, None) => Vec::new(),
        };
        let cameras = crate::camera::config::check_all(&tables)?;
        let cfg = Self {
            cell,
            zenoh: raw.zenoh,
            controller: raw.controller,
            pipeline,
            publish: raw.publish,
            lease: raw.lease,
            record: raw.record,
            foxglove: raw.foxglove,
            contact: raw.contact,
            sim: raw.sim,
            cameras,
        };
        cfg.check(Origins::of(o))?;
        Ok(cfg)
    }

    /// Checks this configuration as it stands (every rule of the file, the real-controller
    /// rules included). [`SiteConfig::effective`] calls it after the overrides; a caller that
    /// edits the fields of a loaded configuration may call it again.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.check(Origins::default())
    }

    fn check(&self, from: Origins) -> Result<(), ConfigError> {
        let c = &self.controller;
        if !(c.cycle_ms.is_finite() && (1.0..=20.0).contains(&c.cycle_ms)) {
            return Err(ConfigError::Invalid {
                key: "controller.cycle_ms",
                problem: format!("{} is outside [1, 20] ms", c.cycle_ms),
            });
        }
        if c.kind == ControllerChoice::Melfa {
            let melfa = format!("controller.kind = \"melfa\"{}", from_flag(from.kind));
            if c.robot.is_none() {
                return Err(ConfigError::Invalid {
                    key: "controller.robot",
                    problem: format!("is required with {melfa} (e.g. \"192.168.0.20:10000\")"),
                });
            }
            if self.pipeline.filter == FilterKind::None {
                return Err(ConfigError::Invalid {
                    key: "pipeline.filter",
                    problem: format!(
                        "= \"none\"{} is for evaluation only and refused with a real \
                         controller ({melfa})",
                        from.filter
                            .map(|f| format!(" (from {f})"))
                            .unwrap_or_default()
                    ),
                });
            }
            if !self.pipeline.safety.enabled {
                return Err(ConfigError::Invalid {
                    key: "pipeline.safety.enabled",
                    problem: format!(
                        "= false is refused with a real controller ({melfa}): the safety \
                         layer cannot be switched off there"
                    ),
                });
            }
        }
        for (key, hz) in [
            ("publish.feedback_hz", self.publish.feedback_hz),
            ("publish.status_hz", self.publish.status_hz),
            ("lease.clock_sync_hz", self.lease.clock_sync_hz),
        ] {
            if !(hz.is_finite() && (0.5..=1000.0).contains(&hz)) {
                return Err(ConfigError::Invalid {
                    key,
                    problem: format!("{hz} is outside [0.5, 1000] Hz"),
                });
            }
        }
        if self.publish.status_hz < 5.0 {
            return Err(ConfigError::Invalid {
                key: "publish.status_hz",
                problem: "must be at least 5 Hz (docs/CONTRACT.md §4)".into(),
            });
        }
        if self.lease.clock_sync_hz < 2.0 {
            return Err(ConfigError::Invalid {
                key: "lease.clock_sync_hz",
                problem: "must be at least 2 Hz".into(),
            });
        }
        if !(100..=60_000).contains(&self.lease.ttl_ms) {
            return Err(ConfigError::Invalid {
                key: "lease.ttl_ms",
                problem: format!("{} is outside [100, 60000] ms", self.lease.ttl_ms),
            });
        }
        self.pipeline.validate()?;
        self.contact.validate()?;
        if let Err(problem) = self.sim.world.validate() {
            return Err(ConfigError::Invalid {
                key: "sim.world",
                problem,
            });
        }
        Ok(())
    }

    /// Control cycle.
    pub fn cycle(&self) -> Duration {
        Duration::from_secs_f64(self.controller.cycle_ms * 1e-3)
    }

    /// The effective configuration as JSON (served on `teleop/{cell}/site/config`, recorded as
    /// the `config` metadata, printed by `print-config`): exactly the file's tables and keys
    /// (`pipeline` a structured table like the others, `null` for an unset optional key), so the
    /// same values written as TOML load back to this configuration ([`SiteConfig::to_toml`]).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "cell": self.cell.as_str(),
            "zenoh": self.zenoh,
            "controller": self.controller,
            "pipeline": self.pipeline,
            "publish": self.publish,
            "lease": self.lease,
            "record": self.record,
            "foxglove": self.foxglove,
            "contact": self.contact,
            "sim": self.sim,
            "camera": self.camera_tables(),
        })
    }

    /// The cameras as `[[camera]]` tables, their poses resolved (so a printed configuration
    /// loads back to the same cameras).
    pub fn camera_tables(&self) -> Vec<CameraConfig> {
        self.cameras.iter().map(|c| c.table.clone()).collect()
    }

    /// The effective configuration as a file: every key with the value it resolved to (unset
    /// optional keys left out). Loading it gives back this configuration (`print-config --toml`).
    pub fn to_raw(&self) -> Result<RawSiteConfig, ConfigError> {
        let pipeline = toml::Value::try_from(&self.pipeline).map_err(|e| ConfigError::Print {
            section: "[pipeline]",
            message: e.to_string(),
        })?;
        Ok(RawSiteConfig {
            cell: Some(self.cell.as_str().to_owned()),
            zenoh: self.zenoh.clone(),
            controller: self.controller.clone(),
            pipeline: Some(pipeline),
            publish: self.publish.clone(),
            lease: self.lease.clone(),
            record: self.record.clone(),
            foxglove: self.foxglove.clone(),
            contact: self.contact.clone(),
            sim: self.sim.clone(),
            camera: Some(self.camera_tables()),
        })
    }

    /// The dotted keys (`zenoh.listen`, `pipeline.smooth.k_pos_per_s`, `record`, …) whose
    /// values differ from the defaults, sorted. A key written with its default value is not
    /// listed: it changes nothing.
    pub fn keys_set(&self) -> Result<Vec<String>, ConfigError> {
        let table = |c: &SiteConfig| {
            toml::Value::try_from(c.to_raw()?).map_err(|e| ConfigError::Print {
                section: "the file",
                message: e.to_string(),
            })
        };
        let mut keys = Vec::new();
        differing_keys("", &table(self)?, &table(&Self::defaults()?)?, &mut keys);
        keys.sort();
        Ok(keys)
    }

    /// Refuses, by name, the first key set in this configuration ([`SiteConfig::keys_set`]) for
    /// which `unused` gives a reason: a subcommand that honours only part of the file says so
    /// instead of running without the rest. The reason says what `by` does instead.
    pub fn refuse_unused(
        &self,
        by: &'static str,
        unused: impl Fn(&str) -> Option<&'static str>,
    ) -> Result<(), ConfigError> {
        for key in self.keys_set()? {
            if let Some(why) = unused(&key) {
                return Err(ConfigError::NotUsed { key, by, why });
            }
        }
        Ok(())
    }

    /// [`SiteConfig::to_raw`] as TOML text.
    pub fn to_toml(&self) -> Result<String, ConfigError> {
        toml::to_string(&self.to_raw()?).map_err(|e| ConfigError::Print {
            section: "the file",
            message: e.to_string(),
        })
    }
}

/// Whether dotted `key` is `section` or lies inside it (`zenoh.listen` in `zenoh`).
pub fn key_in(key: &str, section: &str) -> bool {
    key.strip_prefix(section)
        .is_some_and(|rest| rest.is_empty() || rest.starts_with('.'))
}

/// Appends to `out` the dotted keys where `a` and `b` differ: tables are compared key by key,
/// anything else (arrays included) as a whole.
fn differing_keys(prefix: &str, a: &toml::Value, b: &toml::Value, out: &mut Vec<String>) {
    let join = |k: &str| {
        if prefix.is_empty() {
            k.to_owned()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match (a, b) {
        (toml::Value::Table(ta), toml::Value::Table(tb)) => {
            for (k, va) in ta {
                match tb.get(k) {
                    Some(vb) => differing_keys(&join(k), va, vb, out),
                    None => out.push(join(k)),
                }
            }
            out.extend(tb.keys().filter(|k| !ta.contains_key(*k)).map(|k| join(k)));
        }
        _ if a != b => out.push(prefix.to_owned()),
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        assert!(SiteConfig::from_raw(RawSiteConfig::default()).is_ok());
        assert_eq!(SiteConfig::defaults().unwrap().cell.as_str(), "cell1");
    }

    #[test]
    fn unknown_keys_are_named() {
        for (text, key) in [
            ("colour = 1", "colour"),
            ("[zenoh]\nmod = \"peer\"", "mod"),
            ("[controller]\ncycle = 3.5", "cycle"),
            ("[pipeline]\nfilterr = \"paper\"", "filterr"),
            ("[lease]\nlegacy_selectors = false", "legacy_selectors"),
        ] {
            let e = SiteConfig::parse(text, "t.toml").unwrap_err().to_string();
            assert!(e.contains(key), "{e} should name {key}");
        }
    }

    #[test]
    fn real_controller_rules() {
        let e = SiteConfig::parse("[controller]\nkind = \"melfa\"", "t").unwrap_err();
        assert!(e.to_string().contains("controller.robot"));
        let e = SiteConfig::parse(
            "[controller]\nkind = \"melfa\"\nrobot = \"10.0.0.2:10000\"\n[pipeline]\nfilter = \"none\"",
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("evaluation only"));
        let ok = SiteConfig::parse(
            "cell = \"c2\"\n[controller]\nkind = \"melfa\"\nrobot = \"10.0.0.2:10000\"\ncycle_ms = 7.11\n[pipeline]\nfilter = \"paper\"",
            "t",
        )
        .unwrap();
        assert!((ok.pipeline.cycle_s - 0.00711).abs() < 1e-12);
        assert_eq!(ok.pipeline.filter, FilterKind::Paper);
    }

    #[test]
    fn legacy_lease_selector_defaults_on() {
        assert!(SiteConfig::defaults().unwrap().lease.legacy_selector);
        let c = SiteConfig::parse("[lease]\nlegacy_selector = false", "t").unwrap();
        assert!(!c.lease.legacy_selector);
        assert_eq!(c.to_json()["lease"]["legacy_selector"], false);
        assert!(SiteConfig::parse("[lease]\nlegacy_selector = \"no\"", "t").is_err());
    }

    #[test]
    fn realtime_is_a_policy_and_old_booleans_still_load() {
        assert_eq!(
            SiteConfig::defaults().unwrap().controller.realtime,
            RtPolicy::Auto
        );
        for (text, want) in [
            ("realtime = \"auto\"", RtPolicy::Auto),
            ("realtime = \"on\"", RtPolicy::On),
            ("realtime = \"off\"", RtPolicy::Off),
            ("realtime = true", RtPolicy::On),
            ("realtime = false", RtPolicy::Off),
        ] {
            let c = SiteConfig::parse(&format!("[controller]\n{text}"), "t").unwrap();
            assert_eq!(c.controller.realtime, want, "{text}");
        }
        for bad in ["\"yes\"", "\"Auto\"", "1"] {
            let e = SiteConfig::parse(&format!("[controller]\nrealtime = {bad}"), "t")
                .unwrap_err()
                .to_string();
            assert!(e.contains("realtime"), "{e}");
            assert!(e.contains("\"auto\", \"on\""), "{e}");
        }
        // Printed as its name, and the flag goes through the one validation path.
        let c = SiteConfig::parse("[controller]\nrealtime = true", "t").unwrap();
        assert_eq!(c.to_json()["controller"]["realtime"], "on");
        assert!(c.to_toml().unwrap().contains("realtime = \"on\""));
        let o = Overrides {
            realtime: Some(RtPolicy::Off),
            ..Overrides::default()
        };
        let c = SiteConfig::from_raw_with(RawSiteConfig::default(), &o).unwrap();
        assert_eq!(c.controller.realtime, RtPolicy::Off);
        assert_eq!(parse_realtime("on"), Ok(RtPolicy::On));
        assert!(parse_realtime("true").unwrap_err().contains("\"off\""));
    }

    #[test]
    fn contact_and_the_simulator_world_are_checked_and_print_back() {
        use crate::pipeline::admittance::ContactMode;
        let d = SiteConfig::defaults().unwrap();
        assert_eq!(d.contact.mode, ContactMode::Stiffness);
        assert_eq!(d.sim.world.table_z_m, None);
        let text = "[contact]\nmode = \"off\"\nstiffness_n_m = [800.0, 900.0, 1000.0]\n\
                    [sim.world]\ntable_z_m = 0.02\n[[sim.world.boxes]]\n\
                    min_m = [0.4, -0.1, 0.0]\nmax_m = [0.5, 0.1, 0.05]\n";
        let c = SiteConfig::parse(text, "t").unwrap();
        assert_eq!(c.contact.mode, ContactMode::Off);
        assert_eq!(c.contact.stiffness_n_m, [800.0, 900.0, 1000.0]);
        assert_eq!(c.sim.world.table_z_m, Some(0.02));
        assert_eq!(c.sim.world.boxes[0].max_m, [0.5, 0.1, 0.05]);
        assert_eq!(c.to_json()["contact"]["mode"], "off");
        let printed = c.to_toml().unwrap();
        assert_eq!(SiteConfig::parse(&printed, "p").unwrap(), c, "{printed}");
        for (bad, key) in [
            ("[contact]\nmode = \"soft\"", "mode"),
            ("[contact]\nstifness_n_m = [1.0, 1.0, 1.0]", "stifness_n_m"),
            (
                "[contact]\nstiffness_n_m = [1000.0, -1.0, 1000.0]",
                "contact.stiffness_n_m",
            ),
            ("[sim.world]\ntable = 0.0", "table"),
            (
                "[[sim.world.boxes]]\nmin_m = [0.0, 0.0, 0.0]\nmax_m = [0.1, 0.1, 0.0]",
                "sim.world",
            ),
        ] {
            let e = SiteConfig::parse(bad, "t").unwrap_err().to_string();
            assert!(e.contains(key), "{e} should name {key}");
        }
    }

    #[test]
    fn keys_set_names_what_differs_from_the_defaults() {
        assert!(
            SiteConfig::defaults()
                .unwrap()
                .keys_set()
                .unwrap()
                .is_empty()
        );
        // A default value written out changes nothing and is not listed.
        let c = SiteConfig::parse(
            "cell = \"cell1\"\n[zenoh]\nlisten = [\"tcp/127.0.0.1:7999\"]\n\
             [pipeline]\nfilter = \"smooth\"\n[pipeline.smooth]\nk_pos_per_s = 9.0\n\
             [sim.world]\ntable_z_m = 0.0\n",
            "t",
        )
        .unwrap();
        assert_eq!(
            c.keys_set().unwrap(),
            [
                "pipeline.smooth.k_pos_per_s",
                "sim.world.table_z_m",
                "zenoh.listen"
            ]
        );
        let e = c
            .refuse_unused("eval", |k| {
                (!key_in(k, "pipeline")).then_some("it runs in-process")
            })
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sim.world.table_z_m is not used by `eval`"),
            "{e}"
        );
        assert!(
            e.ends_with("it runs in-process; remove it from the file for `eval`"),
            "{e}"
        );
        assert!(c.refuse_unused("x", |_| None).is_ok());
        assert!(key_in("zenoh.listen", "zenoh") && key_in("record", "record"));
        assert!(!key_in("recording", "record") && !key_in("zenoh", "zenoh.listen"));
    }

    #[test]
    fn ranges_checked() {
        assert!(SiteConfig::parse("[publish]\nstatus_hz = 1.0", "t").is_err());
        assert!(SiteConfig::parse("[controller]\ncycle_ms = 0.1", "t").is_err());
        assert!(SiteConfig::parse("cell = \"a/b\"", "t").is_err());
        assert!(SiteConfig::parse("[lease]\nttl_ms = 5", "t").is_err());
    }

    #[test]
    fn printed_config_loads_back_to_the_same_configuration() {
        let text = "cell = \"c3\"\nrecord = \"r.mcap\"\n[controller]\ncycle_ms = 7.11\n\
                    [pipeline]\nfilter = \"paper\"\n[pipeline.paper]\ns_p_m_s = 0.2\n\
                    [pipeline.safety.workspace]\nmin_m = [-0.5, -0.5, 0.0]\nmax_m = [0.5, 0.5, 0.9]\n";
        let cfg = SiteConfig::parse(text, "t.toml").unwrap();
        let printed = cfg.to_toml().unwrap();
        assert_eq!(
            SiteConfig::parse(&printed, "printed").unwrap(),
            cfg,
            "{printed}"
        );
        // The pipeline is a table of keys, not a debug string, in both forms.
        assert!(printed.contains("[pipeline.smooth]"), "{printed}");
        assert!(!printed.contains("PipelineConfig"), "{printed}");
        let json = cfg.to_json();
        assert_eq!(json["pipeline"]["filter"], "paper");
        assert_eq!(json["pipeline"]["paper"]["s_p_m_s"], 0.2);
        assert_eq!(json["pipeline"]["safety"]["workspace"]["max_m"][2], 0.9);
        // `cycle_s` follows `controller.cycle_ms`; it is not printed as a key of its own.
        assert!(json["pipeline"].get("cycle_s").is_none());
        assert!(!printed.contains("cycle_s"), "{printed}");
    }
}
