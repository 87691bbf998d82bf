//! `[[camera]]` tables (docs/CONTRACT.md §8): one per camera, parsed with unknown keys refused by
//! name, then checked once with the rest of the site's effective configuration.
//!
//! Owns: the camera keys, their defaults and their bounds, the `source` grammar, and the
//! default `sim` camera that looks at the workspace.
//! Must never: open a device or read a file (a `v4l2:` path is checked only for its form; the
//! device is opened by the camera's thread, which retries it).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use teleop_protocol::camera::CameraName;

/// Most cameras one site streams.
pub const MAX_CAMERAS: usize = 8;

/// Where a camera's pictures come from (`source`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SourceSpec {
    /// `v4l2:/dev/videoN`: a UVC camera (MJPEG or YUYV).
    V4l2(PathBuf),
    /// `sim`: a render of the simulated cell, posed from the measured joints.
    Sim,
    /// `pattern`: a moving test pattern.
    Pattern,
}

impl SourceSpec {
    /// Parses a `source` value.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s {
            "sim" => Ok(Self::Sim),
            "pattern" => Ok(Self::Pattern),
            _ => match s.strip_prefix("v4l2:") {
                Some(p) if p.starts_with("/dev/") && p.len() > 5 && !p.contains("..") => {
                    Ok(Self::V4l2(PathBuf::from(p)))
                }
                Some(p) => Err(format!(
                    "{p:?} is not a device path; expected \"v4l2:/dev/videoN\""
                )),
                None => Err(format!(
                    "{s:?} is not a source; expected \"v4l2:/dev/videoN\", \"sim\" or \"pattern\""
                )),
            },
        }
    }

    /// Whether the capture time is stamped into the pixels (the sources that make their own
    /// pictures; a real camera's picture is left as the sensor saw it).
    pub fn stamps_code(&self) -> bool {
        matches!(self, Self::Sim | Self::Pattern)
    }
}

/// One `[[camera]]` table as written; [`CameraConfig::check`] validates it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// `[a-z0-9_]{1,32}`: a Zenoh key chunk, a Foxglove topic and a LeRobot feature name.
    pub name: String,
    /// `"v4l2:/dev/videoN"`, `"sim"` or `"pattern"`.
    pub source: String,
    /// Picture width, px (even, 160…3840).
    #[serde(default = "default_width")]
    pub width: u32,
    /// Picture height, px (even, 120…2160).
    #[serde(default = "default_height")]
    pub height: u32,
    /// Frames per second (1…60).
    #[serde(default = "default_fps")]
    pub fps: u32,
    /// H.264 target bit rate, kbit/s (100…50000).
    #[serde(default = "default_bitrate")]
    pub bitrate_kbps: u32,
    /// Seconds between periodic IDRs (0.1…60).
    #[serde(default = "default_keyframe")]
    pub keyframe_s: f64,
    /// The camera frame's origin in the base frame, m (default: the workspace view for `sim`,
    /// the base origin otherwise).
    #[serde(default)]
    pub pose_m: Option<[f64; 3]>,
    /// The camera frame's roll, pitch, yaw in the base frame (fixed axes, R = Rz·Ry·Rx), rad.
    /// The camera frame is optical: +z along the view, +x right, +y down in the picture.
    #[serde(default)]
    pub rpy_rad: Option<[f64; 3]>,
    /// Horizontal field of view of the `sim` camera, degrees (10…150).
    #[serde(default = "default_fov")]
    pub fov_deg: f64,
    /// Largest access unit published, bytes (64 KiB…16 MiB); a larger one is not published,
    /// counted, and an IDR is forced at a lower quality.
    #[serde(default = "default_max_frame")]
    pub max_frame_bytes: usize,
}

fn default_width() -> u32 {
    640
}
fn default_height() -> u32 {
    480
}
fn default_fps() -> u32 {
    30
}
fn default_bitrate() -> u32 {
    1500
}
fn default_keyframe() -> f64 {
    2.0
}
fn default_fov() -> f64 {
    60.0
}
fn default_max_frame() -> usize {
    1 << 20
}

/// Where the default `sim` camera stands (m, base frame): in front of the arm, to one side and
/// above, so the table, the task area (x 0.3–0.6 m) and the arm are all in view.
pub const SIM_VIEW_EYE_M: [f64; 3] = [1.25, -0.85, 0.95];
/// What the default `sim` camera looks at (m, base frame).
pub const SIM_VIEW_TARGET_M: [f64; 3] = [0.35, 0.0, 0.2];

/// A camera table that failed its check.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("camera[{index}] ({name:?}).{key} {problem}")]
pub struct CameraConfigError {
    /// The table's position in the file.
    pub index: usize,
    /// Its `name` as written.
    pub name: String,
    /// The key.
    pub key: &'static str,
    /// What is wrong.
    pub problem: String,
}

/// A checked camera: the table with its name and source parsed and its pose resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    /// The name.
    pub name: CameraName,
    /// The source.
    pub source: SourceSpec,
    /// The table (defaults filled in, the pose resolved).
    pub table: CameraConfig,
    /// The camera frame in the base frame: origin, m.
    pub pose_m: [f64; 3],
    /// The camera frame in the base frame: roll, pitch, yaw, rad.
    pub rpy_rad: [f64; 3],
}

impl CameraConfig {
    /// The default camera with the simulator: `sim`, 640×480 at 30 fps, at [`SIM_VIEW_EYE_M`]
    /// looking at [`SIM_VIEW_TARGET_M`].
    pub fn sim_default() -> Self {
        Self {
            name: "sim".into(),
            source: "sim".into(),
            width: default_width(),
            height: default_height(),
            fps: default_fps(),
            bitrate_kbps: default_bitrate(),
            keyframe_s: default_keyframe(),
            pose_m: None,
            rpy_rad: None,
            fov_deg: default_fov(),
            max_frame_bytes: default_max_frame(),
        }
    }

    /// Checks table `index`; every bound names its key.
    pub fn check(&self, index: usize) -> Result<CameraSpec, CameraConfigError> {
        let err = |key: &'static str, problem: String| CameraConfigError {
            index,
            name: self.name.clone(),
            key,
            problem,
        };
        let name = CameraName::new(self.name.clone()).map_err(|e| err("name", e.to_string()))?;
        let source = SourceSpec::parse(&self.source).map_err(|p| err("source", p))?;
        let dim = |key, v: u32, lo: u32, hi: u32| {
            if v % 2 != 0 || !(lo..=hi).contains(&v) {
                Err(err(
                    key,
                    format!("{v} must be even and within [{lo}, {hi}] px"),
                ))
            } else {
                Ok(())
            }
        };
        dim("width", self.width, 160, 3840)?;
        dim("height", self.height, 120, 2160)?;
        let range = |key, v: f64, lo: f64, hi: f64, unit: &str| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(err(key, format!("{v} is outside [{lo}, {hi}] {unit}")))
            }
        };
        if !(1..=60).contains(&self.fps) {
            return Err(err(
                "fps",
                format!("{} is outside [1, 60] frames/s", self.fps),
            ));
        }
        range("keyframe_s", self.keyframe_s, 0.1, 60.0, "s")?;
        range("fov_deg", self.fov_deg, 10.0, 150.0, "degrees")?;
        if !(100..=50_000).contains(&self.bitrate_kbps) {
            return Err(err(
                "bitrate_kbps",
                format!("{} is outside [100, 50000] kbit/s", self.bitrate_kbps),
            ));
        }
        if !((64 << 10)..=(16 << 20)).contains(&self.max_frame_bytes) {
            return Err(err(
                "max_frame_bytes",
                format!(
                    "{} is outside [65536, 16777216] bytes",
                    self.max_frame_bytes
                ),
            ));
        }
        let (pose_m, rpy_rad) = match (self.pose_m, self.rpy_rad, &source) {
            (Some(p), Some(r), _) => (p, r),
            (None, None, SourceSpec::Sim) => {
                teleop_camera::scene::look_at(SIM_VIEW_EYE_M, SIM_VIEW_TARGET_M, [0.0, 0.0, 1.0])
                    .map_err(|e| err("pose_m", e.to_string()))?
            }
            (None, None, _) => ([0.0; 3], [0.0; 3]),
            (Some(_), None, _) => {
                return Err(err("rpy_rad", "is required with pose_m".into()));
            }
            (None, Some(_), _) => {
                return Err(err("pose_m", "is required with rpy_rad".into()));
            }
        };
        if !pose_m.iter().all(|v| v.is_finite() && v.abs() <= 10.0) {
            return Err(err(
                "pose_m",
                format!("{pose_m:?} must be finite and within 10 m of the base"),
            ));
        }
        if !rpy_rad.iter().all(|v| v.is_finite()) {
            return Err(err("rpy_rad", format!("{rpy_rad:?} must be finite")));
        }
        Ok(CameraSpec {
            name,
            source,
            // The pose as resolved, so the table prints and loads back to this same camera.
            table: CameraConfig {
                pose_m: Some(pose_m),
                rpy_rad: Some(rpy_rad),
                ..self.clone()
            },
            pose_m,
            rpy_rad,
        })
    }
}

/// Checks every table and that the names differ; the checked cameras in file order.
pub fn check_all(tables: &[CameraConfig]) -> Result<Vec<CameraSpec>, CameraConfigError> {
    if tables.len() > MAX_CAMERAS {
        return Err(CameraConfigError {
            index: MAX_CAMERAS,
            name: tables
                .get(MAX_CAMERAS)
                .map(|t| t.name.clone())
                .unwrap_or_default(),
            key: "name",
            problem: format!("is one camera too many: at most {MAX_CAMERAS}"),
        });
    }
    let mut out: Vec<CameraSpec> = Vec::with_capacity(tables.len());
    for (i, t) in tables.iter().enumerate() {
        let spec = t.check(i)?;
        if out.iter().any(|o| o.name == spec.name) {
            return Err(CameraConfigError {
                index: i,
                name: t.name.clone(),
                key: "name",
                problem: "is used by an earlier camera".into(),
            });
        }
        out.push(spec);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Vec<CameraConfig>, String> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct File {
            camera: Vec<CameraConfig>,
        }
        toml::from_str::<File>(text)
            .map(|f| f.camera)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn defaults_fill_a_minimal_table_and_the_sim_camera_looks_at_the_workspace() {
        let t = parse("[[camera]]\nname = \"sim\"\nsource = \"sim\"\n").unwrap();
        assert_eq!(t[0], CameraConfig::sim_default());
        let s = check_all(&t).unwrap();
        assert_eq!(s[0].source, SourceSpec::Sim);
        assert_eq!((s[0].table.width, s[0].table.height), (640, 480));
        assert_eq!(s[0].table.bitrate_kbps, 1500);
        assert!(
            s[0].pose_m != [0.0; 3],
            "the sim camera stands at its view, not the base"
        );
        let p = parse("[[camera]]\nname = \"bench\"\nsource = \"pattern\"\n").unwrap();
        assert_eq!(check_all(&p).unwrap()[0].pose_m, [0.0; 3]);
    }

    #[test]
    fn sources_parse_and_bad_ones_are_refused() {
        assert_eq!(
            SourceSpec::parse("v4l2:/dev/video2"),
            Ok(SourceSpec::V4l2("/dev/video2".into()))
        );
        for bad in [
            "v4l2:video0",
            "v4l2:/dev/",
            "v4l2:/dev/../etc/passwd",
            "usb",
            "",
        ] {
            assert!(SourceSpec::parse(bad).is_err(), "{bad:?}");
        }
        assert!(
            SourceSpec::Sim.stamps_code() && !SourceSpec::V4l2("/dev/video0".into()).stamps_code()
        );
    }

    #[test]
    fn unknown_keys_are_refused_by_name() {
        let e = parse("[[camera]]\nname = \"a\"\nsource = \"sim\"\nframerate = 30\n").unwrap_err();
        assert!(e.contains("framerate"), "{e}");
    }

    #[test]
    fn every_impossible_value_names_its_key() {
        let base = CameraConfig::sim_default();
        let cases: Vec<(&str, CameraConfig)> = vec![
            (
                "name",
                CameraConfig {
                    name: "Front-Cam".into(),
                    ..base.clone()
                },
            ),
            (
                "name",
                CameraConfig {
                    name: String::new(),
                    ..base.clone()
                },
            ),
            (
                "source",
                CameraConfig {
                    source: "rtsp://x".into(),
                    ..base.clone()
                },
            ),
            (
                "width",
                CameraConfig {
                    width: 641,
                    ..base.clone()
                },
            ),
            (
                "width",
                CameraConfig {
                    width: 0,
                    ..base.clone()
                },
            ),
            (
                "height",
                CameraConfig {
                    height: 100_000,
                    ..base.clone()
                },
            ),
            (
                "fps",
                CameraConfig {
                    fps: 0,
                    ..base.clone()
                },
            ),
            (
                "fps",
                CameraConfig {
                    fps: 61,
                    ..base.clone()
                },
            ),
            (
                "keyframe_s",
                CameraConfig {
                    keyframe_s: -1.0,
                    ..base.clone()
                },
            ),
            (
                "bitrate_kbps",
                CameraConfig {
                    bitrate_kbps: 0,
                    ..base.clone()
                },
            ),
            (
                "fov_deg",
                CameraConfig {
                    fov_deg: 180.0,
                    ..base.clone()
                },
            ),
            (
                "max_frame_bytes",
                CameraConfig {
                    max_frame_bytes: 10,
                    ..base.clone()
                },
            ),
            (
                "rpy_rad",
                CameraConfig {
                    pose_m: Some([1.0, 0.0, 1.0]),
                    ..base.clone()
                },
            ),
            (
                "pose_m",
                CameraConfig {
                    rpy_rad: Some([0.0; 3]),
                    ..base.clone()
                },
            ),
            (
                "pose_m",
                CameraConfig {
                    pose_m: Some([f64::INFINITY, 0.0, 0.0]),
                    rpy_rad: Some([0.0; 3]),
                    ..base.clone()
                },
            ),
        ];
        for (key, c) in cases {
            let e = c.check(3).unwrap_err();
            assert_eq!(e.key, key, "{e}");
            assert_eq!(e.index, 3);
            assert!(e.to_string().starts_with("camera[3]"), "{e}");
        }
    }

    #[test]
    fn names_must_differ_and_the_count_is_bounded() {
        let a = CameraConfig::sim_default();
        let e = check_all(&[a.clone(), a.clone()]).unwrap_err();
        assert_eq!((e.index, e.key), (1, "name"));
        let many: Vec<CameraConfig> = (0..=MAX_CAMERAS)
            .map(|i| CameraConfig {
                name: format!("c{i}"),
                ..a.clone()
            })
            .collect();
        assert!(check_all(&many).is_err());
        assert!(check_all(&many[..MAX_CAMERAS]).is_ok());
    }
}
