//! The messages of the page's camera WebSocket, `/camera/{name}` on the page's origin.
//!
//! **Binary, agent → page: one access unit per message.**
//!
//! ```text
//! +----------------+----------------------------+--------------------------------+
//! | N: u32, big-   | N bytes: UTF-8 JSON header | the H.264 Annex B access unit, |
//! | endian         |                            | as the site published it       |
//! +----------------+----------------------------+--------------------------------+
//! ```
//!
//! The header is `{"seq", "t_ns", "keyframe", "width", "height", "codec", "codec_string",
//! "t_received_ns"}`: the site's attachment (docs/CONTRACT.md §4; `t_ns` is the capture time on
//! the site clock) and when the agent received the sample (operator clock), both ns since the
//! Unix epoch. The first frame a viewer gets is an IDR, and no frame is ever missing between
//! two frames it gets unless the later one is an IDR.
//!
//! **Text, both ways: JSON objects with a `type`.**
//!
//! - page → agent `{"type":"clock","t0_ms"}`, agent → page
//!   `{"type":"clock","id","t0_ms","t1_ms","t2_ms"}`, page → agent `{"type":"clock_done","id",
//!   "t3_ms"}`, agent → page `{"type":"offset","offset_ms","rtt_ms"}`: the clock sync
//!   ([`super::clock`]).
//! - page → agent `{"type":"drawn","seq","t_drawn_page_ms"}`: frame `seq` was drawn at that
//!   time on the page clock (ms since the Unix epoch); the agent publishes it as `CameraDrawn`
//!   on the operator clock.
//! - agent → page `{"type":"hello","camera","cameras":[…]}` when the socket opens.
//!
//! Owns: building and parsing these messages. Must never: panic on what a page sends, or parse
//! a text message longer than [`MAX_TEXT_BYTES`].

use serde::{Deserialize, Serialize};
use serde_json::json;

/// Largest text message from a page parsed, bytes.
pub const MAX_TEXT_BYTES: usize = 1024;

/// The JSON header of a binary frame message.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameHeader {
    /// The camera's frame number.
    pub seq: u64,
    /// Capture time, ns since the Unix epoch, site clock.
    pub t_ns: u64,
    /// An IDR (with SPS and PPS).
    pub keyframe: bool,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// `h264`.
    pub codec: String,
    /// The WebCodecs codec string, e.g. `avc1.42E01F`.
    pub codec_string: String,
    /// When the operator agent received the sample, ns since the Unix epoch, operator clock.
    pub t_received_ns: u64,
}

/// Why a message is not one of ours.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum WireError {
    /// Longer than [`MAX_TEXT_BYTES`].
    #[error("text message of {0} bytes; the limit is {MAX_TEXT_BYTES}")]
    TooLong(usize),
    /// Not JSON of a known shape.
    #[error("malformed message: {0}")]
    Malformed(String),
    /// A binary frame message shorter than its header length says.
    #[error("binary message truncated")]
    Truncated,
}

/// The binary message of one frame: header length, header, access unit.
pub fn frame_message(h: &FrameHeader, au: &[u8]) -> Vec<u8> {
    let header = serde_json::to_vec(h).unwrap_or_default();
    let n = u32::try_from(header.len()).unwrap_or(u32::MAX);
    let mut out = Vec::with_capacity(4 + header.len() + au.len());
    out.extend_from_slice(&n.to_be_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(au);
    out
}

/// Splits a binary frame message into its header and access unit (for Rust clients and tests).
pub fn parse_frame_message(b: &[u8]) -> Result<(FrameHeader, &[u8]), WireError> {
    let (len, rest) = b.split_first_chunk::<4>().ok_or(WireError::Truncated)?;
    let n = usize::try_from(u32::from_be_bytes(*len)).map_err(|_| WireError::Truncated)?;
    if rest.len() < n {
        return Err(WireError::Truncated);
    }
    let (head, au) = rest.split_at(n);
    let h = serde_json::from_slice(head).map_err(|e| WireError::Malformed(e.to_string()))?;
    Ok((h, au))
}

/// A text message from a page.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum PageMessage {
    /// Start of a clock exchange.
    Clock {
        /// The page's send time, ms since the Unix epoch, page clock.
        t0_ms: f64,
    },
    /// End of a clock exchange.
    ClockDone {
        /// The agent's reply id.
        id: u64,
        /// When the page received the reply, page clock, ms.
        t3_ms: f64,
    },
    /// A frame was drawn.
    Drawn {
        /// Its `seq`.
        seq: u64,
        /// When, ms since the Unix epoch, page clock.
        t_drawn_page_ms: f64,
    },
}

/// Parses a page's text message.
pub fn parse_page_message(text: &str) -> Result<PageMessage, WireError> {
    if text.len() > MAX_TEXT_BYTES {
        return Err(WireError::TooLong(text.len()));
    }
    serde_json::from_str(text).map_err(|e| WireError::Malformed(e.to_string()))
}

/// The agent's reply to a clock request.
pub fn clock_reply(id: u64, t0_ms: f64, t1_ms: f64, t2_ms: f64) -> String {
    json!({"type": "clock", "id": id, "t0_ms": t0_ms, "t1_ms": t1_ms, "t2_ms": t2_ms}).to_string()
}

/// The agent's current offset estimate for the page.
pub fn offset_message(offset_ms: f64, rtt_ms: f64) -> String {
    json!({"type": "offset", "offset_ms": offset_ms, "rtt_ms": rtt_ms}).to_string()
}

/// The greeting on a new socket: its camera and every camera known.
pub fn hello_message(camera: &str, cameras: &[String]) -> String {
    json!({"type": "hello", "camera": camera, "cameras": cameras}).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_messages_round_trip_with_the_documented_layout() {
        let h = FrameHeader {
            seq: 3,
            t_ns: 1_760_000_000_123_456_789,
            keyframe: true,
            width: 640,
            height: 480,
            codec: "h264".into(),
            codec_string: "avc1.42E01F".into(),
            t_received_ns: 1_760_000_000_130_000_000,
        };
        let au = [0u8, 0, 0, 1, 0x67, 1, 2];
        let m = frame_message(&h, &au);
        let n = u32::from_be_bytes([m[0], m[1], m[2], m[3]]) as usize;
        let v: serde_json::Value = serde_json::from_slice(&m[4..4 + n]).unwrap();
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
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
                "t_received_ns",
                "width"
            ]
        );
        assert_eq!(&m[4 + n..], &au);
        let (back, rest) = parse_frame_message(&m).unwrap();
        assert_eq!(back, h);
        assert_eq!(rest, &au);
        assert_eq!(
            parse_frame_message(&m[..4 + n - 1]),
            Err(WireError::Truncated)
        );
        assert_eq!(parse_frame_message(&[0, 0]), Err(WireError::Truncated));
    }

    #[test]
    fn page_messages_parse_and_garbage_is_refused() {
        assert_eq!(
            parse_page_message(r#"{"type":"clock","t0_ms":1760000000000.25}"#),
            Ok(PageMessage::Clock {
                t0_ms: 1_760_000_000_000.25
            })
        );
        assert_eq!(
            parse_page_message(r#"{"type":"clock_done","id":4,"t3_ms":5.5}"#),
            Ok(PageMessage::ClockDone { id: 4, t3_ms: 5.5 })
        );
        assert_eq!(
            parse_page_message(r#"{"type":"drawn","seq":9,"t_drawn_page_ms":7}"#),
            Ok(PageMessage::Drawn {
                seq: 9,
                t_drawn_page_ms: 7.0
            })
        );
        for bad in [
            "",
            "null",
            "{}",
            r#"{"type":"drawn","seq":-1,"t_drawn_page_ms":7}"#,
            r#"{"type":"clock"}"#,
            r#"{"type":"reboot"}"#,
            r#"{"type":"clock","t0_ms":"now"}"#,
        ] {
            assert!(
                matches!(parse_page_message(bad), Err(WireError::Malformed(_))),
                "{bad}"
            );
        }
        let long = format!(r#"{{"type":"clock","t0_ms":1,"x":"{}"}}"#, "a".repeat(2000));
        assert!(matches!(
            parse_page_message(&long),
            Err(WireError::TooLong(_))
        ));
    }
}
