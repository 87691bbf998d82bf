//! The operator's ingest of the site's camera samples, as a pure core: whether a Zenoh sample is
//! a camera frame we accept ([`parse_sample`]), and, per camera, what to do with each accepted
//! frame ([`Stream::on_frame`]): forward it, hold it back until the next IDR (after a `seq` gap
//! or before the first IDR, a decoder fed a P-frame draws garbage), and whether to ask the site
//! for a keyframe now (rate-limited per camera, docs/CONTRACT.md §4).
//!
//! Owns: the per-camera sequence state, the keyframe-request limiter and their counters.
//! Must never: read a clock (`now_ns` is passed in), do I/O, panic on any sample, or track more
//! than [`MAX_CAMERAS`] cameras.

use std::collections::BTreeMap;

use teleop_protocol::camera::{CODEC_H264, CameraAttachment, CameraName};

/// Cameras tracked at most; samples of further names are refused.
pub const MAX_CAMERAS: usize = 16;
/// Largest attachment parsed, bytes.
pub const MAX_ATTACHMENT_BYTES: usize = 4096;
/// Largest picture side accepted, px.
pub const MAX_SIDE_PX: u32 = 8192;

/// Why a sample on a camera key is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Refusal {
    /// The key is not `teleop/{cell}/site/camera/{name}` with a valid name.
    #[error("not a camera key: {0}")]
    BadName(String),
    /// No attachment.
    #[error("the sample has no attachment")]
    NoAttachment,
    /// The attachment is not the JSON `CameraAttachment`, or its values are impossible.
    #[error("bad attachment: {0}")]
    BadAttachment(String),
    /// The payload is larger than `max_frame_bytes`.
    #[error("frame of {bytes} bytes; the limit is {max}")]
    Oversize {
        /// Payload size.
        bytes: usize,
        /// The configured bound.
        max: usize,
    },
    /// The payload is empty.
    #[error("empty frame")]
    Empty,
    /// A camera beyond [`MAX_CAMERAS`].
    #[error("more than {MAX_CAMERAS} cameras; {0} ignored")]
    TooManyCameras(String),
}

impl Refusal {
    /// A stable short code, for counters and logs.
    pub fn code(&self) -> &'static str {
        match self {
            Self::BadName(_) => "bad_name",
            Self::NoAttachment => "no_attachment",
            Self::BadAttachment(_) => "bad_attachment",
            Self::Oversize { .. } => "oversize",
            Self::Empty => "empty",
            Self::TooManyCameras(_) => "too_many_cameras",
        }
    }
}

/// Whether `s` is a WebCodecs AVC codec string, `avc1.PPCCLL` or `avc3.PPCCLL` (hex).
pub fn is_avc_codec_string(s: &str) -> bool {
    let Some(hex) = s.strip_prefix("avc1.").or_else(|| s.strip_prefix("avc3.")) else {
        return false;
    };
    hex.len() == 6 && hex.bytes().all(|b| b.is_ascii_hexdigit())
}

/// Checks one sample: the camera name from `key` (through `name_of`, the cell's key parser),
/// the payload size against `max_frame_bytes` (checked first, before anything is copied), and
/// the JSON attachment.
pub fn parse_sample(
    name: Result<CameraName, String>,
    payload_bytes: usize,
    attachment: Option<&[u8]>,
    max_frame_bytes: usize,
) -> Result<(CameraName, CameraAttachment), Refusal> {
    let name = name.map_err(Refusal::BadName)?;
    if payload_bytes > max_frame_bytes {
        return Err(Refusal::Oversize {
            bytes: payload_bytes,
            max: max_frame_bytes,
        });
    }
    if payload_bytes == 0 {
        return Err(Refusal::Empty);
    }
    let raw = attachment.ok_or(Refusal::NoAttachment)?;
    if raw.len() > MAX_ATTACHMENT_BYTES {
        return Err(Refusal::BadAttachment(format!(
            "{} bytes; the limit is {MAX_ATTACHMENT_BYTES}",
            raw.len()
        )));
    }
    let a: CameraAttachment =
        serde_json::from_slice(raw).map_err(|e| Refusal::BadAttachment(e.to_string()))?;
    if a.codec != CODEC_H264 {
        return Err(Refusal::BadAttachment(format!(
            "codec {:?}; only {CODEC_H264:?} is understood",
            a.codec
        )));
    }
    if !is_avc_codec_string(&a.codec_string) {
        return Err(Refusal::BadAttachment(format!(
            "codec_string {:?} is not avc1.PPCCLL",
            a.codec_string
        )));
    }
    for (what, v) in [("width", a.width), ("height", a.height)] {
        if v == 0 || v > MAX_SIDE_PX {
            return Err(Refusal::BadAttachment(format!(
                "{what} {v} must be in 1..={MAX_SIDE_PX}"
            )));
        }
    }
    Ok((name, a))
}

/// The name in a camera key, as [`parse_sample`] wants it.
pub fn name_from_key(
    key: &str,
    camera_of: impl Fn(&str) -> Option<CameraName>,
) -> Result<CameraName, String> {
    camera_of(key).ok_or_else(|| {
        let last = key.rsplit('/').next().unwrap_or(key);
        match CameraName::new(last) {
            Err(e) => format!("{key}: {e}"),
            Ok(_) => format!("{key}: not a camera key of this cell"),
        }
    })
}

/// What to do with one accepted frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decision {
    /// Hand it to the viewers: the stream is decodable from here (it is an IDR, or continues
    /// one without a gap).
    pub forward: bool,
    /// Ask the site for a keyframe now.
    pub request_keyframe: bool,
}

/// Counters of one camera's stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamStats {
    /// Frames accepted (well-formed).
    pub frames: u64,
    /// Of those, forwarded to the viewers.
    pub forwarded: u64,
    /// IDRs seen.
    pub keyframes: u64,
    /// Held back while waiting for an IDR.
    pub waited: u64,
    /// Times `seq` jumped forward (a sample lost in transit).
    pub gaps: u64,
    /// Frames missing over those jumps.
    pub lost: u64,
    /// Times `seq` went back or repeated (the site restarted, or a duplicate).
    pub rewinds: u64,
    /// Keyframe requests decided (sent to the site).
    pub keyframe_requests: u64,
    /// Keyframe wishes deferred by the rate limit (sent later if still wanted).
    pub requests_deferred: u64,
}

/// What is known of a camera's picture, from its newest frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamInfo {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// WebCodecs codec string.
    pub codec_string: String,
    /// Capture time of the newest frame, site clock, ns.
    pub t_ns: u64,
    /// When it arrived, operator clock, ns.
    pub t_received_ns: u64,
}

/// One camera's stream state.
#[derive(Debug, Clone, Default)]
pub struct Stream {
    last_seq: Option<u64>,
    /// Decodable from the current frame on (an IDR came after the last discontinuity).
    synced: bool,
    /// A keyframe is wanted and not yet asked for (or asked for and not yet seen).
    pending: bool,
    last_request_ns: Option<u64>,
    /// Counters.
    pub stats: StreamStats,
    /// The newest frame's picture.
    pub info: Option<StreamInfo>,
}

impl Stream {
    fn due(&self, now_ns: u64, min_interval_ns: u64) -> bool {
        self.last_request_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= min_interval_ns)
    }

    fn try_request(&mut self, now_ns: u64, min_interval_ns: u64) -> bool {
        if !self.pending {
            return false;
        }
        if self.due(now_ns, min_interval_ns) {
            self.last_request_ns = Some(now_ns);
            self.stats.keyframe_requests += 1;
            true
        } else {
            self.stats.requests_deferred += 1;
            false
        }
    }

    /// One accepted frame, received at `t_received_ns` (operator wall clock) and `now_ns`
    /// (operator monotonic clock, which the rate limit runs on). A keyframe request at most
    /// every `min_interval_ns`.
    pub fn on_frame(
        &mut self,
        a: &CameraAttachment,
        t_received_ns: u64,
        now_ns: u64,
        min_interval_ns: u64,
    ) -> Decision {
        self.stats.frames += 1;
        let continuous = self.last_seq.is_some_and(|l| a.seq == l.wrapping_add(1));
        match self.last_seq {
            Some(l) if a.seq > l.wrapping_add(1) && l != u64::MAX => {
                self.stats.gaps += 1;
                self.stats.lost += a.seq - l - 1;
            }
            Some(l) if a.seq <= l => self.stats.rewinds += 1,
            _ => {}
        }
        self.last_seq = Some(a.seq);
        if a.keyframe {
            self.stats.keyframes += 1;
            self.synced = true;
            // Whoever wanted a keyframe gets this one.
            self.pending = false;
        } else if !continuous {
            self.synced = false;
            self.pending = true;
        }
        self.info = Some(StreamInfo {
            width: a.width,
            height: a.height,
            codec_string: a.codec_string.clone(),
            t_ns: a.t_ns,
            t_received_ns,
        });
        let forward = self.synced;
        if forward {
            self.stats.forwarded += 1;
        } else {
            self.stats.waited += 1;
        }
        let request_keyframe = self.try_request(now_ns, min_interval_ns);
        Decision {
            forward,
            request_keyframe,
        }
    }

    /// Someone (a new viewer, a viewer that fell behind, the JPEG path starting) wants an IDR:
    /// whether to ask the site now. When the limit defers it, the wish stays until an IDR
    /// arrives and is asked for on a later frame once due.
    pub fn want_keyframe(&mut self, now_ns: u64, min_interval_ns: u64) -> bool {
        self.pending = true;
        self.try_request(now_ns, min_interval_ns)
    }
}

/// Every camera's stream, at most [`MAX_CAMERAS`].
#[derive(Debug, Clone, Default)]
pub struct Ingest {
    streams: BTreeMap<CameraName, Stream>,
}

impl Ingest {
    /// The stream of `name`, created if there is room.
    pub fn stream_mut(&mut self, name: &CameraName) -> Result<&mut Stream, Refusal> {
        if !self.streams.contains_key(name) && self.streams.len() >= MAX_CAMERAS {
            return Err(Refusal::TooManyCameras(name.to_string()));
        }
        Ok(self.streams.entry(name.clone()).or_default())
    }

    /// The stream of `name`, if seen.
    pub fn stream(&self, name: &CameraName) -> Option<&Stream> {
        self.streams.get(name)
    }

    /// Every camera seen, by name.
    pub fn streams(&self) -> impl Iterator<Item = (&CameraName, &Stream)> {
        self.streams.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const LIMIT: u64 = 500 * MS;

    fn att(seq: u64, keyframe: bool) -> CameraAttachment {
        CameraAttachment {
            seq,
            t_ns: seq.wrapping_add(1_000),
            keyframe,
            width: 640,
            height: 480,
            codec: CODEC_H264.into(),
            codec_string: "avc1.42E01F".into(),
            t_published_ns: None,
            t_encoded_ns: None,
        }
    }

    fn json(a: &CameraAttachment) -> Vec<u8> {
        serde_json::to_vec(a).unwrap()
    }

    fn sim() -> Result<CameraName, String> {
        Ok(CameraName::new("sim").unwrap())
    }

    #[test]
    fn samples_are_checked_in_order_size_first() {
        let good = json(&att(0, true));
        assert!(parse_sample(sim(), 100, Some(&good), 1000).is_ok());
        assert_eq!(
            parse_sample(sim(), 1001, None, 1000),
            Err(Refusal::Oversize {
                bytes: 1001,
                max: 1000
            })
        );
        assert_eq!(
            parse_sample(sim(), 0, Some(&good), 1000),
            Err(Refusal::Empty)
        );
        assert_eq!(
            parse_sample(sim(), 10, None, 1000),
            Err(Refusal::NoAttachment)
        );
        assert_eq!(
            parse_sample(Err("x".into()), 10, Some(&good), 1000)
                .unwrap_err()
                .code(),
            "bad_name"
        );
        let bad = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut v = serde_json::to_value(att(0, true)).unwrap();
            edit(&mut v);
            let b = serde_json::to_vec(&v).unwrap();
            parse_sample(sim(), 10, Some(&b), 1000).unwrap_err().code()
        };
        assert_eq!(bad(&|v| v["codec"] = "vp8".into()), "bad_attachment");
        assert_eq!(
            bad(&|v| v["codec_string"] = "avc1.42E0".into()),
            "bad_attachment"
        );
        assert_eq!(
            bad(&|v| v["codec_string"] = "avc1.42E0ZZ".into()),
            "bad_attachment"
        );
        assert_eq!(bad(&|v| v["width"] = 0.into()), "bad_attachment");
        assert_eq!(bad(&|v| v["height"] = 9000.into()), "bad_attachment");
        assert_eq!(bad(&|v| v["seq"] = (-1).into()), "bad_attachment");
        assert_eq!(bad(&|v| v["keyframe"] = "yes".into()), "bad_attachment");
        assert_eq!(
            bad(&|v| {
                v.as_object_mut().unwrap().remove("t_ns");
            }),
            "bad_attachment"
        );
        for garbage in [&b"not json"[..], b"", b"[]", &[0xff, 0xfe]] {
            assert_eq!(
                parse_sample(sim(), 10, Some(garbage), 1000)
                    .unwrap_err()
                    .code(),
                "bad_attachment"
            );
        }
        let huge = vec![b' '; MAX_ATTACHMENT_BYTES + 1];
        assert_eq!(
            parse_sample(sim(), 10, Some(&huge), 1000)
                .unwrap_err()
                .code(),
            "bad_attachment"
        );
        assert!(is_avc_codec_string("avc3.640028"));
        assert!(!is_avc_codec_string("hev1.1.6.L93.B0"));
    }

    #[test]
    fn names_come_from_the_key() {
        let of = |k: &str| {
            k.strip_prefix("teleop/c/site/camera/")
                .and_then(|n| CameraName::new(n).ok())
        };
        assert_eq!(
            name_from_key("teleop/c/site/camera/wrist", of)
                .unwrap()
                .as_str(),
            "wrist"
        );
        let e = name_from_key("teleop/c/site/camera/Wrist", of).unwrap_err();
        assert!(e.contains("'W'"), "{e}");
    }

    #[test]
    fn a_continuous_stream_from_an_idr_is_forwarded_without_requests() {
        let mut s = Stream::default();
        for seq in 0..100 {
            let d = s.on_frame(
                &att(seq, seq % 30 == 0),
                seq * 33 * MS,
                seq * 33 * MS,
                LIMIT,
            );
            assert_eq!(
                d,
                Decision {
                    forward: true,
                    request_keyframe: false
                },
                "{seq}"
            );
        }
        assert_eq!(s.stats.forwarded, 100);
        assert_eq!(s.stats.keyframe_requests, 0);
        assert_eq!(s.stats.keyframes, 4);
        assert_eq!(s.info.as_ref().unwrap().t_ns, 1_099);
    }

    #[test]
    fn a_first_p_frame_waits_for_an_idr_and_asks_once() {
        let mut s = Stream::default();
        let d = s.on_frame(&att(5, false), 0, 0, LIMIT);
        assert_eq!(
            d,
            Decision {
                forward: false,
                request_keyframe: true
            }
        );
        // P-frames keep waiting; the request is not repeated within the limit.
        for k in 1..10 {
            let d = s.on_frame(&att(5 + k, false), k * 33 * MS, k * 33 * MS, LIMIT);
            assert!(!d.forward && !d.request_keyframe, "{k}");
        }
        let d = s.on_frame(&att(15, true), 330 * MS, 330 * MS, LIMIT);
        assert_eq!(
            d,
            Decision {
                forward: true,
                request_keyframe: false
            }
        );
        assert_eq!(s.stats.waited, 10);
        assert_eq!(s.stats.keyframe_requests, 1);
    }

    #[test]
    fn a_gap_asks_for_a_keyframe_rate_limited_and_again_when_due() {
        let mut s = Stream::default();
        s.on_frame(&att(0, true), 0, 0, LIMIT);
        s.on_frame(&att(1, false), 33 * MS, 33 * MS, LIMIT);
        // seq 2 lost.
        let d = s.on_frame(&att(3, false), 100 * MS, 100 * MS, LIMIT);
        assert_eq!(
            d,
            Decision {
                forward: false,
                request_keyframe: true
            }
        );
        assert_eq!((s.stats.gaps, s.stats.lost), (1, 1));
        // The IDR did not come (the request was lost): asked again once 500 ms have passed,
        // not before, whatever the frame rate.
        let mut asked_at = Vec::new();
        for k in 1..=40u64 {
            let t = 100 * MS + k * 33 * MS;
            if s.on_frame(&att(3 + k, false), t, t, LIMIT).request_keyframe {
                asked_at.push(t);
            }
        }
        assert_eq!(asked_at, [100 * MS + 16 * 33 * MS, 100 * MS + 32 * 33 * MS]);
        assert_eq!(s.stats.keyframe_requests, 3);
        // The IDR ends the wait and the wish.
        assert!(
            s.on_frame(&att(44, true), 2000 * MS, 2000 * MS, LIMIT)
                .forward
        );
        assert!(
            !s.on_frame(&att(45, false), 3000 * MS, 3000 * MS, LIMIT)
                .request_keyframe
        );
    }

    #[test]
    fn wishes_are_rate_limited_and_kept_until_an_idr() {
        let mut s = Stream::default();
        s.on_frame(&att(0, true), 0, 0, LIMIT);
        // Two viewers connect 100 ms apart: one request, the second wish deferred.
        assert!(s.want_keyframe(10 * MS, LIMIT));
        assert!(!s.want_keyframe(110 * MS, LIMIT));
        // The IDR answering the first arrives: the second viewer is served too, no new request.
        assert!(s.on_frame(&att(1, true), 150 * MS, 150 * MS, LIMIT).forward);
        assert!(
            !s.on_frame(&att(2, false), 600 * MS, 600 * MS, LIMIT)
                .request_keyframe
        );
        // A wish that the limit defers, with no IDR coming, is asked for on a later frame.
        assert!(s.want_keyframe(700 * MS, LIMIT));
        assert!(!s.want_keyframe(800 * MS, LIMIT));
        assert!(
            !s.on_frame(&att(3, false), 900 * MS, 900 * MS, LIMIT)
                .request_keyframe
        );
        assert!(
            s.on_frame(&att(4, false), 1250 * MS, 1250 * MS, LIMIT)
                .request_keyframe
        );
        assert_eq!(s.stats.keyframe_requests, 3);
        assert!(s.stats.requests_deferred >= 2);
    }

    #[test]
    fn a_restarted_site_resyncs_on_its_idr() {
        let mut s = Stream::default();
        for seq in 0..50 {
            s.on_frame(&att(seq, seq == 0), seq * MS, seq * MS, LIMIT);
        }
        assert!(s.on_frame(&att(0, true), 60 * MS, 60 * MS, LIMIT).forward);
        assert_eq!(s.stats.rewinds, 1);
        // A rewind to a P-frame (its IDR lost) waits.
        let d = s.on_frame(&att(0, false), 61 * MS, 61 * MS, LIMIT);
        assert!(!d.forward);
        assert_eq!(s.stats.rewinds, 2);
        // No overflow at the top of the range.
        let mut t = Stream::default();
        t.on_frame(&att(u64::MAX, true), 0, 0, LIMIT);
        assert!(!t.on_frame(&att(3, false), MS, MS, LIMIT).forward);
    }

    #[test]
    fn cameras_are_bounded() {
        let mut i = Ingest::default();
        for k in 0..MAX_CAMERAS {
            i.stream_mut(&CameraName::new(format!("c{k}")).unwrap())
                .unwrap();
        }
        let extra = CameraName::new("extra").unwrap();
        assert_eq!(i.stream_mut(&extra).unwrap_err().code(), "too_many_cameras");
        assert!(i.stream_mut(&CameraName::new("c3").unwrap()).is_ok());
        assert_eq!(i.streams().count(), MAX_CAMERAS);
    }
}
