//! Operator configuration: a TOML file (every key optional, unknown keys rejected with their
//! name), command-line overrides, then validation into the typed settings the rest of the
//! crate uses ([`Config`]).
//!
//! [`RawConfig`] mirrors the file one to one and carries the documented defaults, so
//! `teleop-operator print-config` prints a complete, valid file.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use teleop_protocol::keys::LeaseForm;
use teleop_protocol::{CellId, IdError, OperatorId};

use crate::input::{ButtonMap, FrameMap, FrameMapError, InputMode, InputSettings};
use crate::link::{FeedbackRates, LinkSettings, Mode, ZenohSettings};
use crate::rosbridge::{BridgeSettings, HeaderStyle, InboundKind, OutboundKind, TopicTable};

/// Why a configuration is unusable.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read {path}: {cause}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        cause: std::io::Error,
    },
    /// The file is not valid TOML of our shape (unknown keys are named here).
    #[error("{path}: {cause}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message, with the offending key and line.
        cause: Box<toml::de::Error>,
    },
    /// An id is invalid.
    #[error("{key}: {cause}")]
    Id {
        /// The config key.
        key: &'static str,
        /// The cause.
        cause: IdError,
    },
    /// A value is out of range or malformed.
    #[error("{key}: {message}")]
    Invalid {
        /// The config key.
        key: &'static str,
        /// What is wrong.
        message: String,
    },
    /// The axis map is not a signed permutation.
    #[error("input.axis_map: {0}")]
    AxisMap(#[from] FrameMapError),
}

fn invalid(key: &'static str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key,
        message: message.into(),
    }
}

/// The file, one to one. Every section and key is optional.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawConfig {
    /// `[operator]`.
    pub operator: RawOperator,
    /// `[zenoh]`.
    pub zenoh: RawZenoh,
    /// `[rosbridge]`.
    pub rosbridge: RawRosbridge,
    /// `[input]`.
    pub input: RawInput,
    /// `[topics]`.
    pub topics: RawTopics,
    /// `[feedback]`.
    pub feedback: RawFeedback,
    /// `[lease]`.
    pub lease: RawLease,
    /// `[foxglove]`: the live Foxglove view (`bind`), off unless set.
    pub foxglove: teleop_viz::FoxgloveConfig,
    /// `[web]`: the browser page (`bind`, `--web`), off unless set.
    pub web: crate::web::WebConfig,
    /// `[camera]`: the site's cameras for the page and rosbridge (`jpeg_hz`, `max_frame_bytes`).
    pub camera: crate::camera::CameraConfig,
}

/// `[operator]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawOperator {
    /// Operator id (`[A-Za-z0-9_-]+`).
    pub id: String,
    /// Robot cell id.
    pub cell: String,
}

impl Default for RawOperator {
    fn default() -> Self {
        Self {
            id: "operator".into(),
            cell: "cell1".into(),
        }
    }
}

/// `[zenoh]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawZenoh {
    /// `peer` or `client`.
    pub mode: Mode,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Endpoints to listen on.
    pub listen: Vec<String>,
    /// Multicast scouting (default false: give explicit endpoints).
    pub multicast: bool,
    /// Optional Zenoh config file (TLS, auth …), applied first.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub config_file: Option<PathBuf>,
}

/// `[rosbridge]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawRosbridge {
    /// Serve Unity clients.
    pub enabled: bool,
    /// Listen address.
    pub bind: String,
    /// Header and type-name style of messages sent to clients: `ros1` or `ros2`.
    pub header_style: HeaderStyle,
    /// Queue length for subscriptions with `queue_length` 0.
    pub default_queue: usize,
    /// Simultaneous clients.
    pub max_clients: usize,
}

impl Default for RawRosbridge {
    fn default() -> Self {
        Self {
            enabled: true,
            bind: "0.0.0.0:9090".into(),
            header_style: HeaderStyle::Ros2,
            default_queue: 4,
            max_clients: 8,
        }
    }
}

/// `[input]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawInput {
    /// `target_pose` or `controller`.
    pub mode: InputMode,
    /// Rate of the agent's timer, Hz: the keep-alive's checks and the release repeats (client
    /// samples are forwarded on arrival; a synthetic source is sampled at this rate).
    pub rate_hz: f64,
    /// Translation scale.
    pub scale: f64,
    /// Rotation scale.
    pub rotation_scale: f64,
    /// Which VR axis feeds base x, y, z (`x y z -x -y -z`).
    pub axis_map: [String; 3],
    /// Further rotation VR → base after the axis map (roll, pitch, yaw), degrees.
    pub rotation_rpy_deg: [f64; 3],
    /// A pose older than this counts as lost tracking, ms: the keep-alive stops and the agent
    /// clutches out (docs/CONTRACT.md §7: at most 250 ms).
    pub stale_ms: u64,
    /// `engaged=false` commands sent at clutch-out.
    pub release_repeats: u32,
    /// While engaged and input stalls, the last delta is re-sent after this long without a
    /// command, ms (below the site's `hold_after_s`, 100 ms by default).
    pub keepalive_ms: u64,
    /// Joy button index of the clutch (grip).
    pub clutch_button: usize,
    /// Clutch toggles on each press instead of hold-to-engage.
    pub clutch_toggle: bool,
    /// Joy button index of re-centre (menu).
    pub recentre_button: usize,
    /// Joy axis index of the gripper (trigger).
    pub trigger_axis: usize,
    /// Trigger values mapped to gripper 0 and 1.
    pub trigger_range: [f64; 2],
}

impl Default for RawInput {
    fn default() -> Self {
        let b = ButtonMap::default();
        Self {
            mode: InputMode::TargetPose,
            rate_hz: 90.0,
            scale: 1.0,
            rotation_scale: 1.0,
            axis_map: ["x".into(), "y".into(), "z".into()],
            rotation_rpy_deg: [0.0; 3],
            stale_ms: 250,
            release_repeats: 5,
            keepalive_ms: 20,
            clutch_button: b.clutch,
            clutch_toggle: b.clutch_toggle,
            recentre_button: b.recentre,
            trigger_axis: b.trigger_axis,
            trigger_range: b.trigger_range,
        }
    }
}

/// `[topics]`: rosbridge topic names.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawTopics {
    pub target_pose: String,
    pub engage: String,
    pub gripper: String,
    pub controller_pose: String,
    pub joy: String,
    pub estop: String,
    pub joint_states: String,
    pub wrench: String,
    pub ee_pose: String,
    pub status: String,
    /// The site's target `anchor ∘ delta` (PoseStamped; the page's target ghost).
    pub site_target: String,
    /// The filtered pose the site last sent (PoseStamped; the commanded ghost).
    pub commanded_pose: String,
    /// Where the arm will be when the current command takes effect (PoseStamped).
    pub predicted_pose: String,
}

impl Default for RawTopics {
    fn default() -> Self {
        Self {
            target_pose: "/teleop/target_pose".into(),
            engage: "/teleop/engage".into(),
            gripper: "/teleop/gripper".into(),
            controller_pose: "/vr/controller_pose".into(),
            joy: "/vr/joy".into(),
            estop: "/teleop/estop".into(),
            joint_states: "/joint_states".into(),
            wrench: "/wrench".into(),
            ee_pose: "/teleop/ee_pose".into(),
            status: "/teleop/status".into(),
            site_target: "/teleop/site_target".into(),
            commanded_pose: "/teleop/commanded_pose".into(),
            predicted_pose: "/teleop/predicted_pose".into(),
        }
    }
}

/// `[feedback]`: forwarding limits, Hz.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[allow(missing_docs)]
pub struct RawFeedback {
    pub joint_states_hz: f64,
    pub wrench_hz: f64,
    pub ee_pose_hz: f64,
    pub status_hz: f64,
}

impl Default for RawFeedback {
    fn default() -> Self {
        let r = FeedbackRates::default();
        Self {
            joint_states_hz: r.joint_states_hz,
            wrench_hz: r.wrench_hz,
            ee_pose_hz: r.ee_pose_hz,
            status_hz: r.status_hz,
        }
    }
}

/// `[lease]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RawLease {
    /// Renewal period, ms (the site's TTL is 1000 ms).
    pub renew_ms: u64,
    /// Timeout of lease queries, ms.
    pub query_timeout_ms: u64,
    /// Query the keyed lease `teleop/{cell}/site/lease/{op}?action=…` instead of the
    /// docs/CONTRACT.md §4 selector `teleop/{cell}/site/lease?op=ID;action=…` (default false).
    /// Needed behind a router whose ACL binds each operator to its own lease key
    /// (docs/SECURITY.md).
    pub keyed: bool,
}

impl Default for RawLease {
    fn default() -> Self {
        Self {
            renew_ms: 300,
            query_timeout_ms: 250,
            keyed: false,
        }
    }
}

impl RawConfig {
    /// Parses TOML text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_owned(),
            cause: Box::new(e),
        })
    }

    /// Reads and parses a file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|cause| ConfigError::Read {
            path: path.to_owned(),
            cause,
        })?;
        Self::from_toml(&text, path)
    }

    /// The file's TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot print the configuration: {e}\n"))
    }
}

/// Validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Operator id.
    pub operator: OperatorId,
    /// Robot cell.
    pub cell: CellId,
    /// Zenoh session.
    pub zenoh: ZenohSettings,
    /// rosbridge server, if enabled.
    pub rosbridge: Option<BridgeSettings>,
    /// Input mapping.
    pub input: InputSettings,
    /// Command rate while engaged, Hz.
    pub rate_hz: f64,
    /// Lease, forwarding and header style.
    pub link: LinkSettings,
    /// The live Foxglove view's address, if enabled (`[foxglove] bind`, `--foxglove`).
    pub foxglove: Option<std::net::SocketAddr>,
    /// The browser page, if enabled (`[web]`, `--web`).
    pub web: Option<crate::web::WebSettings>,
    /// The cameras, if enabled (`[camera]`).
    pub camera: Option<crate::camera::CameraSettings>,
    /// What was validated (for `print-config`).
    pub raw: RawConfig,
}

fn positive(key: &'static str, v: f64, max: f64) -> Result<f64, ConfigError> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(v)
    } else {
        Err(invalid(key, format!("{v} must be in (0, {max}]")))
    }
}

fn topic(key: &'static str, t: &str) -> Result<String, ConfigError> {
    if t.starts_with('/') && t.len() > 1 && !t.contains(char::is_whitespace) {
        Ok(t.to_owned())
    } else {
        Err(invalid(
            key,
            format!("{t:?} must start with '/' and contain no spaces"),
        ))
    }
}

fn endpoints(key: &'static str, eps: &[String]) -> Result<Vec<String>, ConfigError> {
    for e in eps {
        let ok = e
            .split_once('/')
            .is_some_and(|(proto, addr)| !proto.is_empty() && !addr.is_empty());
        if !ok {
            return Err(invalid(
                key,
                format!("{e:?} is not a Zenoh endpoint like tcp/192.168.1.20:7447"),
            ));
        }
    }
    Ok(eps.to_vec())
}

impl Config {
    /// Validates a raw configuration.
    pub fn from_raw(raw: RawConfig) -> Result<Self, ConfigError> {
        let operator =
            OperatorId::new(raw.operator.id.clone()).map_err(|cause| ConfigError::Id {
                key: "operator.id",
                cause,
            })?;
        let cell = CellId::new(raw.operator.cell.clone()).map_err(|cause| ConfigError::Id {
            key: "operator.cell",
            cause,
        })?;

        let z = &raw.zenoh;
        let zenoh = ZenohSettings {
            mode: z.mode,
            connect: endpoints("zenoh.connect", &z.connect)?,
            listen: endpoints("zenoh.listen", &z.listen)?,
            multicast: z.multicast,
            config_file: z.config_file.clone(),
        };

        let i = &raw.input;
        let rate_hz = positive("input.rate_hz", i.rate_hz, 1000.0)?;
        let scale = positive("input.scale", i.scale, 10.0)?;
        let rotation_scale = positive("input.rotation_scale", i.rotation_scale, 10.0)?;
        if !i.rotation_rpy_deg.iter().all(|x| x.is_finite()) {
            return Err(invalid("input.rotation_rpy_deg", "angles must be finite"));
        }
        let period_ms = 1000.0 / rate_hz;
        if (i.stale_ms as f64) < 2.0 * period_ms || i.stale_ms > 5000 {
            return Err(invalid(
                "input.stale_ms",
                format!(
                    "{} must be at least two input periods ({:.0} ms) and at most 5000",
                    i.stale_ms,
                    2.0 * period_ms
                ),
            ));
        }
        if i.keepalive_ms == 0 || i.keepalive_ms >= i.stale_ms || i.keepalive_ms > 90 {
            return Err(invalid(
                "input.keepalive_ms",
                format!(
                    "{} must be in 1..=90 and below input.stale_ms ({})",
                    i.keepalive_ms, i.stale_ms
                ),
            ));
        }
        if i.release_repeats == 0 || i.release_repeats > 100 {
            return Err(invalid("input.release_repeats", "must be in 1..=100"));
        }
        let [lo, hi] = i.trigger_range;
        if !(lo.is_finite() && hi.is_finite()) || (hi - lo).abs() < 1e-6 {
            return Err(invalid(
                "input.trigger_range",
                "needs two different finite values",
            ));
        }
        let input = InputSettings {
            mode: i.mode,
            frame: FrameMap::new(&i.axis_map, i.rotation_rpy_deg.map(f64::to_radians))?,
            scale,
            rotation_scale,
            buttons: ButtonMap {
                clutch: i.clutch_button,
                clutch_toggle: i.clutch_toggle,
                recentre: i.recentre_button,
                trigger_axis: i.trigger_axis,
                trigger_range: i.trigger_range,
            },
            stale_ns: i.stale_ms * 1_000_000,
            release_repeats: i.release_repeats,
            keepalive_ns: i.keepalive_ms * 1_000_000,
        };

        let t = &raw.topics;
        let inbound = vec![
            (
                topic("topics.target_pose", &t.target_pose)?,
                InboundKind::TargetPose,
            ),
            (topic("topics.engage", &t.engage)?, InboundKind::Engage),
            (topic("topics.gripper", &t.gripper)?, InboundKind::Gripper),
            (
                topic("topics.controller_pose", &t.controller_pose)?,
                InboundKind::ControllerPose,
            ),
            (topic("topics.joy", &t.joy)?, InboundKind::Joy),
            (topic("topics.estop", &t.estop)?, InboundKind::Estop),
        ];
        let outbound = vec![
            (
                topic("topics.joint_states", &t.joint_states)?,
                OutboundKind::JointStates,
            ),
            (topic("topics.wrench", &t.wrench)?, OutboundKind::Wrench),
            (topic("topics.ee_pose", &t.ee_pose)?, OutboundKind::EePose),
            (topic("topics.status", &t.status)?, OutboundKind::Status),
            (
                topic("topics.site_target", &t.site_target)?,
                OutboundKind::SiteTarget,
            ),
            (
                topic("topics.commanded_pose", &t.commanded_pose)?,
                OutboundKind::CommandedPose,
            ),
            (
                topic("topics.predicted_pose", &t.predicted_pose)?,
                OutboundKind::PredictedPose,
            ),
        ];
        let mut names: Vec<&str> = inbound
            .iter()
            .map(|(n, _)| n.as_str())
            .chain(outbound.iter().map(|(n, _)| n.as_str()))
            .collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            return Err(invalid("topics", format!("{} is used twice", w[0])));
        }

        let r = &raw.rosbridge;
        let style = r.header_style;
        let rosbridge = if r.enabled {
            let bind: SocketAddr = r
                .bind
                .parse()
                .map_err(|e| invalid("rosbridge.bind", format!("{:?}: {e}", r.bind)))?;
            if r.default_queue == 0 || r.default_queue > 1024 {
                return Err(invalid("rosbridge.default_queue", "must be in 1..=1024"));
            }
            if r.max_clients == 0 || r.max_clients > 256 {
                return Err(invalid("rosbridge.max_clients", "must be in 1..=256"));
            }
            Some(BridgeSettings {
                bind,
                topics: TopicTable {
                    inbound,
                    outbound,
                    style,
                },
                default_queue: r.default_queue,
                max_clients: r.max_clients,
            })
        } else {
            None
        };

        let f = &raw.feedback;
        let rates = FeedbackRates {
            joint_states_hz: positive("feedback.joint_states_hz", f.joint_states_hz, 1000.0)?,
            wrench_hz: positive("feedback.wrench_hz", f.wrench_hz, 1000.0)?,
            ee_pose_hz: positive("feedback.ee_pose_hz", f.ee_pose_hz, 1000.0)?,
            status_hz: positive("feedback.status_hz", f.status_hz, 1000.0)?,
        };
        let l = &raw.lease;
        if !(20..=500).contains(&l.renew_ms) {
            return Err(invalid(
                "lease.renew_ms",
                format!(
                    "{} must be in 20..=500 (the site's lease TTL is 1000 ms)",
                    l.renew_ms
                ),
            ));
        }
        if !(10..=2000).contains(&l.query_timeout_ms) {
            return Err(invalid("lease.query_timeout_ms", "must be in 10..=2000"));
        }
        let link = LinkSettings {
            renew: Duration::from_millis(l.renew_ms),
            query_timeout: Duration::from_millis(l.query_timeout_ms),
            lease_form: if l.keyed {
                LeaseForm::Keyed
            } else {
                LeaseForm::Legacy
            },
            rates,
            style,
        };
        let web = raw
            .web
            .settings()
            .map_err(|(key, message)| invalid(key, message))?;
        let camera = raw
            .camera
            .settings()
            .map_err(|(key, message)| invalid(key, message))?;
        if web.is_some() && rosbridge.is_none() {
            return Err(invalid(
                "web.bind",
                "the page is a rosbridge client: it needs [rosbridge] enabled = true",
            ));
        }
        Ok(Self {
            operator,
            cell,
            zenoh,
            rosbridge,
            web,
            camera,
            input,
            rate_hz,
            link,
            foxglove: raw.foxglove.bind,
            raw,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip() {
        let raw = RawConfig::default();
        let c = Config::from_raw(raw.clone()).unwrap();
        assert_eq!(c.operator.as_str(), "operator");
        assert_eq!(c.rosbridge.as_ref().unwrap().bind.port(), 9090);
        assert!(!c.zenoh.multicast);
        assert_eq!(c.link.lease_form, LeaseForm::Legacy);
        let back = RawConfig::from_toml(&raw.to_toml(), Path::new("x")).unwrap();
        assert_eq!(back, raw);
    }

    #[test]
    fn keyed_lease_setting() {
        let raw = RawConfig::from_toml("[lease]\nkeyed = true\n", Path::new("x")).unwrap();
        assert_eq!(
            Config::from_raw(raw).unwrap().link.lease_form,
            LeaseForm::Keyed
        );
        let e = RawConfig::from_toml("[lease]\nkeyd = true\n", Path::new("op.toml")).unwrap_err();
        assert!(e.to_string().contains("keyd"), "{e}");
        assert!(RawConfig::from_toml("[lease]\nkeyed = 1\n", Path::new("x")).is_err());
    }

    #[test]
    fn web_section_parses_and_rejects_unknown_keys() {
        let raw = RawConfig::from_toml("[web]\nbind = \"127.0.0.1:8080\"\n", Path::new("op.toml"))
            .unwrap();
        let c = Config::from_raw(raw).unwrap();
        assert_eq!(c.web.unwrap().bind.port(), 8080);
        let e = RawConfig::from_toml("[web]\nbindd = 1\n", Path::new("op.toml")).unwrap_err();
        assert!(e.to_string().contains("bindd"), "{e}");
        assert!(
            Config::from_raw(RawConfig::default())
                .unwrap()
                .web
                .is_none()
        );
    }

    #[test]
    fn camera_section_is_validated_and_rejects_unknown_keys() {
        let raw = RawConfig::from_toml("[camera]\njpeg_hz = 5\n", Path::new("op.toml")).unwrap();
        let c = Config::from_raw(raw).unwrap();
        assert_eq!(c.camera.unwrap().jpeg_period_ns, 200_000_000);
        let e = RawConfig::from_toml("[camera]\njpeg_hzz = 5\n", Path::new("op.toml")).unwrap_err();
        assert!(e.to_string().contains("jpeg_hzz"), "{e}");
        let raw = RawConfig::from_toml("[camera]\njpeg_hz = 0\n", Path::new("op.toml")).unwrap();
        let e = Config::from_raw(raw).unwrap_err().to_string();
        assert!(e.starts_with("camera.jpeg_hz"), "{e}");
        assert_eq!(
            Config::from_raw(RawConfig::default())
                .unwrap()
                .camera
                .unwrap()
                .max_frame_bytes,
            1 << 20
        );
    }

    #[test]
    fn unknown_key_named() {
        let e = RawConfig::from_toml("[input]\nrate_hzz = 3\n", Path::new("op.toml")).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("rate_hzz") && msg.contains("op.toml"), "{msg}");
        let e = RawConfig::from_toml("[inputs]\n", Path::new("op.toml")).unwrap_err();
        assert!(e.to_string().contains("inputs"));
    }

    #[test]
    fn partial_file_keeps_defaults() {
        let raw = RawConfig::from_toml(
            "[operator]\nid = \"bob\"\n[zenoh]\nconnect = [\"tcp/10.0.0.2:7447\"]\n[rosbridge]\nheader_style = \"ros1\"\n",
            Path::new("x"),
        )
        .unwrap();
        let c = Config::from_raw(raw).unwrap();
        assert_eq!(c.operator.as_str(), "bob");
        assert_eq!(c.cell.as_str(), "cell1");
        assert_eq!(c.link.style, HeaderStyle::Ros1);
        assert_eq!(c.zenoh.connect, ["tcp/10.0.0.2:7447"]);
    }

    #[test]
    fn validation_names_the_key() {
        type Edit = Box<dyn Fn(&mut RawConfig)>;
        let cases: Vec<(&str, Edit)> = vec![
            ("operator.id", Box::new(|r| r.operator.id = "a b".into())),
            ("input.rate_hz", Box::new(|r| r.input.rate_hz = 0.0)),
            ("input.scale", Box::new(|r| r.input.scale = f64::NAN)),
            (
                "input.axis_map",
                Box::new(|r| r.input.axis_map[1] = "x".into()),
            ),
            ("input.stale_ms", Box::new(|r| r.input.stale_ms = 1)),
            ("input.keepalive_ms", Box::new(|r| r.input.keepalive_ms = 0)),
            ("lease.renew_ms", Box::new(|r| r.lease.renew_ms = 900)),
            (
                "rosbridge.bind",
                Box::new(|r| r.rosbridge.bind = "nope".into()),
            ),
            (
                "topics.wrench",
                Box::new(|r| r.topics.wrench = "wrench".into()),
            ),
            (
                "topics",
                Box::new(|r| r.topics.wrench = "/joint_states".into()),
            ),
            (
                "zenoh.connect",
                Box::new(|r| r.zenoh.connect = vec!["127.0.0.1".into()]),
            ),
            (
                "web.bind",
                Box::new(|r| {
                    r.web.bind = Some(SocketAddr::from(([127, 0, 0, 1], 8080)));
                    r.rosbridge.enabled = false;
                }),
            ),
            (
                "web.tls_key",
                Box::new(|r| {
                    r.web.bind = Some(SocketAddr::from(([127, 0, 0, 1], 8080)));
                    r.web.tls_cert = Some("page.crt".into());
                }),
            ),
            (
                "topics.predicted_pose",
                Box::new(|r| r.topics.predicted_pose = "predicted".into()),
            ),
        ];
        for (key, f) in cases {
            let mut raw = RawConfig::default();
            f(&mut raw);
            let e = Config::from_raw(raw).unwrap_err().to_string();
            assert!(e.starts_with(key), "{key}: {e}");
        }
    }
}
