//! The camera part of the wire contract: camera names, the frame attachment, the viewer's
//! draw report, the keyframe reply, and the names of the camera delay stages.
//!
//! A camera frame is the one binary payload on Zenoh: the sample is one H.264 Annex B access unit
//! (encoding `video/h264`) and this module's [`CameraAttachment`] rides beside it as JSON.

use std::fmt;

use serde::{Deserialize, Serialize};

/// Longest camera name accepted, in bytes.
pub const MAX_CAMERA_NAME_LEN: usize = 32;

/// The encoding string of a camera sample's payload.
pub const VIDEO_H264: &str = "video/h264";

/// The codec field of every [`CameraAttachment`] this version sends.
pub const CODEC_H264: &str = "h264";

/// The camera delay stages, in order from the sensor to the operator's screen. Their sum is
/// capture → drawn.
pub const CAMERA_STAGES: [&str; 4] = [
    STAGE_CAPTURE_TO_ENCODED,
    STAGE_ENCODED_TO_PUBLISHED,
    STAGE_PUBLISHED_TO_OPERATOR,
    STAGE_OPERATOR_TO_DRAWN,
];
/// Capture time → the access unit left the encoder (site clock).
pub const STAGE_CAPTURE_TO_ENCODED: &str = "capture_to_encoded";
/// Encoder output → handed to Zenoh (site clock).
pub const STAGE_ENCODED_TO_PUBLISHED: &str = "encoded_to_published";
/// Handed to Zenoh → received by the operator agent (across the clock sync).
pub const STAGE_PUBLISHED_TO_OPERATOR: &str = "published_to_operator";
/// Received by the operator agent → drawn by a viewer (operator clock).
pub const STAGE_OPERATOR_TO_DRAWN: &str = "operator_to_drawn";

/// Why a string is not a camera name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum CameraNameError {
    /// The name is empty.
    #[error("camera name is empty")]
    Empty,
    /// The name is longer than [`MAX_CAMERA_NAME_LEN`] bytes.
    #[error("camera name is {len} bytes long, the limit is {max}")]
    TooLong {
        /// Length of the offending name in bytes.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The name holds a character outside `[a-z0-9_]`.
    #[error("camera name holds {ch:?} at byte {index}; only a-z 0-9 _ are allowed")]
    BadChar {
        /// The offending character.
        ch: char,
        /// Its byte index.
        index: usize,
    },
}

/// A camera name: `[a-z0-9_]{1,32}`. It becomes a Zenoh key chunk, a Foxglove topic and a
/// LeRobot feature name, so nothing else is accepted.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct CameraName(String);

impl CameraName {
    /// Validates and wraps `s`.
    pub fn new(s: impl Into<String>) -> Result<Self, CameraNameError> {
        let s = s.into();
        if s.is_empty() {
            return Err(CameraNameError::Empty);
        }
        if s.len() > MAX_CAMERA_NAME_LEN {
            return Err(CameraNameError::TooLong {
                len: s.len(),
                max: MAX_CAMERA_NAME_LEN,
            });
        }
        if let Some((index, ch)) = s
            .char_indices()
            .find(|(_, c)| !(c.is_ascii_lowercase() || c.is_ascii_digit() || *c == '_'))
        {
            return Err(CameraNameError::BadChar { ch, index });
        }
        Ok(Self(s))
    }
    /// The name as a string slice.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for CameraName {
    type Error = CameraNameError;
    fn try_from(s: String) -> Result<Self, CameraNameError> {
        Self::new(s)
    }
}

impl From<CameraName> for String {
    fn from(n: CameraName) -> String {
        n.0
    }
}

impl fmt::Display for CameraName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The JSON attachment of each `teleop/{cell}/site/camera/{name}` sample.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraAttachment {
    /// Frame number of this camera, from 0, one per published access unit: a gap means a
    /// sample was lost in transit.
    pub seq: u64,
    /// Capture time, ns since the Unix epoch, site clock.
    pub t_ns: u64,
    /// Whether the access unit is an IDR (it then carries SPS and PPS).
    pub keyframe: bool,
    /// Picture width, px.
    pub width: u32,
    /// Picture height, px.
    pub height: u32,
    /// Always [`CODEC_H264`] in this version.
    pub codec: String,
    /// The WebCodecs codec string of the stream, e.g. `avc1.42E01F`.
    pub codec_string: String,
    /// When the site handed the sample to Zenoh, ns since the Unix epoch, site clock
    /// (extension; the `encoded_to_published` stage ends here).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_published_ns: Option<u64>,
    /// When the encoder returned the access unit, ns since the Unix epoch, site clock
    /// (extension; the `capture_to_encoded` stage ends here).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_encoded_ns: Option<u64>,
}

/// Operator → site, `teleop/{cell}/operator/{op}/camera_drawn`: a viewer drew frame `seq`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraDrawn {
    /// The camera.
    pub name: String,
    /// The frame's [`CameraAttachment::seq`].
    pub seq: u64,
    /// When a viewer drew it, ns since the Unix epoch, operator clock.
    pub t_drawn_ns: u64,
    /// When the operator agent received the sample, ns since the Unix epoch, operator clock
    /// (extension; the `published_to_operator` stage ends here).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_received_ns: Option<u64>,
}

/// Reply of the `teleop/{cell}/site/camera/{name}/keyframe` queryable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct KeyframeReply {
    /// Whether an IDR will be forced on the next frame (`false`: rate-limited, or no such
    /// camera running).
    pub accepted: bool,
}

/// One camera's delay ledger in `SiteStatus.camera_ms`: p50/p99 per stage over the window, and
/// of the whole (capture → drawn on the site clock) when the viewers' clock offsets were known.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraLedgerMs {
    /// Draw reports in the window.
    pub n: u64,
    /// The stages judged in the window, in order ([`CAMERA_STAGES`]).
    pub stages: Vec<crate::messages::StageMs>,
    /// Median of the whole, ms; `null` when no report in the window could be judged across the
    /// clocks (the viewer's operator is not the lease holder, or not yet synced).
    pub whole_p50: Option<f64>,
    /// 99th percentile of the whole, ms; `null` as `whole_p50`.
    pub whole_p99: Option<f64>,
}

/// One camera in `SiteStatus.cameras`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraStatus {
    /// The camera's name.
    pub name: String,
    /// Access units published per second over the last window.
    pub fps: f64,
    /// Published bit rate over the last window, kbit/s.
    pub kbps: f64,
    /// Raw frames dropped before the encoder since start (newest wins).
    pub drops: u64,
    /// Age of the newest published frame's capture, ms; `null` before the first.
    pub frame_age_ms: Option<f64>,
    /// The source's last error while it is failing (retried with a back-off); `null` when
    /// healthy.
    pub error: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_names_follow_the_pattern() {
        assert!(CameraName::new("sim").is_ok());
        assert!(CameraName::new("wrist_2").is_ok());
        assert_eq!(CameraName::new(""), Err(CameraNameError::Empty));
        assert_eq!(
            CameraName::new("Wrist"),
            Err(CameraNameError::BadChar { ch: 'W', index: 0 })
        );
        assert_eq!(
            CameraName::new("a-b"),
            Err(CameraNameError::BadChar { ch: '-', index: 1 })
        );
        assert_eq!(
            CameraName::new("a/b"),
            Err(CameraNameError::BadChar { ch: '/', index: 1 })
        );
        assert!(matches!(
            CameraName::new("x".repeat(33)),
            Err(CameraNameError::TooLong { len: 33, .. })
        ));
        assert!(CameraName::new("x".repeat(32)).is_ok());
    }

    #[test]
    fn the_attachment_has_the_contract_field_names() {
        let a = CameraAttachment {
            seq: 7,
            t_ns: 11,
            keyframe: true,
            width: 640,
            height: 480,
            codec: CODEC_H264.into(),
            codec_string: "avc1.42E01F".into(),
            t_published_ns: None,
            t_encoded_ns: None,
        };
        let v: serde_json::Value = serde_json::to_value(&a).unwrap_or_default();
        let mut keys: Vec<&str> = v
            .as_object()
            .map(|o| o.keys().map(String::as_str).collect())
            .unwrap_or_default();
        keys.sort_unstable();
        assert_eq!(
            keys,
            [
                "codec",
                "codec_string",
                "height",
                "keyframe",
                "seq",
                "t_ns",
                "width"
            ]
        );
    }
}
