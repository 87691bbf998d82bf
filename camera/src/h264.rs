//! H.264 encode and decode with Cisco's OpenH264 (the `openh264` crate, built from source), and
//! the few bitstream facts the rest of Teleop needs: which NAL units an access unit holds, and
//! the WebCodecs codec string of a stream.
//!
//! The encoder makes constrained-baseline H.264 (no B-frames, so every input frame gives exactly
//! one access unit, in order), one Annex B access unit per call, with frame skipping off. It
//! writes an IDR every `keyframe_s` (counted in frames, `round(fps * keyframe_s)`) and whenever
//! the caller forces one; every IDR carries SPS and PPS, so a viewer can join at any keyframe.
//! Colour is BT.601 limited range, signalled in the SPS's VUI. The codec runs single-threaded.
//!
//! The decoder takes access units from any point of a stream: until it has an IDR (at the start,
//! or after the codec reported an error, e.g. a gap), it refuses other frames with
//! [`H264Error::NeedsKeyframe`] instead of showing a broken picture.
//!
//! This module never does I/O, spawns no threads and reads no clock.

use crate::convert::{self, ConvertError, I420Frame};
use crate::frame::RgbFrame;
use openh264::OpenH264API;
use openh264::decoder::{Decoder, DecoderConfig};
use openh264::encoder::{
    BitRate, Encoder, EncoderConfig, FrameRate, FrameType, IntraFramePeriod, Profile,
    RateControlMode, SpsPpsStrategy, UsageType, VuiConfig,
};
use openh264::formats::YUVSource;

/// Default target bit rate.
pub const DEFAULT_BITRATE_KBPS: u32 = 1500;
/// Default time between IDR frames.
pub const DEFAULT_KEYFRAME_S: f64 = 2.0;

/// NAL unit types (H.264 Table 7-1) this module looks for.
pub mod nal {
    /// A slice of a non-IDR picture.
    pub const SLICE: u8 = 1;
    /// A slice of an IDR picture.
    pub const IDR: u8 = 5;
    /// Supplemental enhancement information.
    pub const SEI: u8 = 6;
    /// Sequence parameter set.
    pub const SPS: u8 = 7;
    /// Picture parameter set.
    pub const PPS: u8 = 8;
}

/// What the encoder is asked to make.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncoderSettings {
    /// Picture width in pixels: even, 16..=3840 (the larger side at most 3840, the smaller at
    /// most 2160).
    pub width: u32,
    /// Picture height in pixels: even, 16..=3840 (see `width`).
    pub height: u32,
    /// Frames a second the source delivers: 1..=240.
    pub fps: u32,
    /// Target bit rate: 10..=100000.
    pub bitrate_kbps: u32,
    /// Time between IDR frames: more than 0, at most 3600.
    pub keyframe_s: f64,
}

impl EncoderSettings {
    /// Settings for `width` × `height` at `fps`, with the default bit rate and keyframe time.
    pub fn new(width: u32, height: u32, fps: u32) -> Self {
        Self {
            width,
            height,
            fps,
            bitrate_kbps: DEFAULT_BITRATE_KBPS,
            keyframe_s: DEFAULT_KEYFRAME_S,
        }
    }

    /// Checks every field; the error names the first one that is refused.
    pub fn validate(&self) -> Result<(), SettingsError> {
        let refuse = |field: &'static str, value: String, reason: &'static str| {
            Err(SettingsError {
                field,
                value,
                reason,
            })
        };
        for (field, side) in [("width", self.width), ("height", self.height)] {
            if side < 16 || side % 2 != 0 {
                return refuse(field, side.to_string(), "must be even and at least 16");
            }
            if side > 3840 {
                return refuse(field, side.to_string(), "must be at most 3840");
            }
        }
        if self.width.min(self.height) > 2160 {
            let field = if self.width < self.height {
                "width"
            } else {
                "height"
            };
            let value = self.width.min(self.height).to_string();
            return refuse(field, value, "the smaller side must be at most 2160");
        }
        if !(1..=240).contains(&self.fps) {
            return refuse("fps", self.fps.to_string(), "must be in 1..=240");
        }
        if !(10..=100_000).contains(&self.bitrate_kbps) {
            let value = self.bitrate_kbps.to_string();
            return refuse("bitrate_kbps", value, "must be in 10..=100000");
        }
        if !(self.keyframe_s.is_finite() && self.keyframe_s > 0.0 && self.keyframe_s <= 3600.0) {
            let value = self.keyframe_s.to_string();
            return refuse("keyframe_s", value, "must be more than 0 and at most 3600");
        }
        Ok(())
    }

    /// Frames from one IDR to the next: `round(fps * keyframe_s)`, at least 1.
    pub fn keyframe_interval_frames(&self) -> u32 {
        ((f64::from(self.fps) * self.keyframe_s).round() as u32).max(1)
    }
}

/// An encoder setting that is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("encoder setting `{field}` = {value} is refused: it {reason}")]
pub struct SettingsError {
    /// The field of [`EncoderSettings`].
    pub field: &'static str,
    /// Its value.
    pub value: String,
    /// Why.
    pub reason: &'static str,
}

/// One encoded picture: an H.264 Annex B access unit (start codes included).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AccessUnit {
    /// The NAL units of the picture, each behind a start code.
    pub data: Vec<u8>,
    /// An IDR picture (then SPS and PPS come first): a decoder can start here.
    pub keyframe: bool,
}

/// Why encoding or decoding failed.
#[derive(Debug, thiserror::Error)]
pub enum H264Error {
    /// The encoder settings are refused.
    #[error(transparent)]
    Settings(#[from] SettingsError),
    /// The frame is not the size the encoder was made for.
    #[error("a {got_width}x{got_height} frame was given to an encoder for {width}x{height}")]
    FrameSize {
        /// The encoder's width.
        width: u32,
        /// The encoder's height.
        height: u32,
        /// The frame's width.
        got_width: u32,
        /// The frame's height.
        got_height: u32,
    },
    /// A picture could not be converted to or from I420.
    #[error("picture conversion failed")]
    Convert(#[from] ConvertError),
    /// OpenH264 reported an error.
    #[error("OpenH264 {op} failed")]
    Codec {
        /// What was being done.
        op: &'static str,
        /// OpenH264's error.
        #[source]
        source: openh264::Error,
    },
    /// The encoder gave no access unit for a frame (frame skipping is off, so this is a codec
    /// fault, not rate control).
    #[error("the encoder gave no access unit for a frame (frame type {frame_type:?})")]
    NoOutput {
        /// The frame type OpenH264 reported.
        frame_type: String,
    },
    /// A keyframe was due or forced, but the encoder did not make one.
    #[error("an IDR was due but the encoder made a {frame_type:?} frame")]
    MissedKeyframe {
        /// The frame type OpenH264 reported.
        frame_type: String,
    },
    /// The data is not an Annex B access unit.
    #[error("not an H.264 Annex B access unit: {reason}")]
    NotAnnexB {
        /// What is wrong.
        reason: &'static str,
    },
    /// The decoder has no IDR to start from (the stream was joined mid-GOP, or broke); this
    /// access unit was not decoded. Ask the sender for a keyframe.
    #[error("the decoder waits for a keyframe: this access unit holds no IDR")]
    NeedsKeyframe,
}

/// An [`I420Frame`] as OpenH264's input.
struct I420Source<'a>(&'a I420Frame);

impl YUVSource for I420Source<'_> {
    fn dimensions(&self) -> (usize, usize) {
        (self.0.width as usize, self.0.height as usize)
    }

    fn strides(&self) -> (usize, usize, usize) {
        let w = self.0.width as usize;
        (w, w / 2, w / 2)
    }

    fn y(&self) -> &[u8] {
        &self.0.y
    }

    fn u(&self) -> &[u8] {
        &self.0.u
    }

    fn v(&self) -> &[u8] {
        &self.0.v
    }
}

/// The H.264 encoder of one stream.
pub struct H264Encoder {
    encoder: Encoder,
    settings: EncoderSettings,
    interval_frames: u32,
    /// Frames since the last IDR, counting it; `None` before the first frame.
    since_idr: Option<u32>,
    frames: u64,
}

impl H264Encoder {
    /// An encoder for `settings` (checked first).
    pub fn new(settings: EncoderSettings) -> Result<Self, H264Error> {
        Self::with_frame_skip(settings, false)
    }

    fn with_frame_skip(settings: EncoderSettings, skip_frames: bool) -> Result<Self, H264Error> {
        settings.validate()?;
        let config = EncoderConfig::new()
            .bitrate(BitRate::from_bps(settings.bitrate_kbps * 1000))
            .max_frame_rate(FrameRate::from_hz(settings.fps as f32))
            .rate_control_mode(RateControlMode::Bitrate)
            .skip_frames(skip_frames)
            .usage_type(UsageType::CameraVideoRealTime)
            .profile(Profile::Baseline)
            .sps_pps_strategy(SpsPpsStrategy::ConstantId)
            // IDRs are scheduled here (by frame count), not by the codec or its scene-change
            // detection, so they come exactly when due or forced.
            .intra_frame_period(IntraFramePeriod::from_num_frames(0))
            .scene_change_detect(false)
            .num_threads(1)
            .vui(VuiConfig::bt601());
        let encoder =
            Encoder::with_api_config(OpenH264API::from_source(), config).map_err(|source| {
                H264Error::Codec {
                    op: "encoder creation",
                    source,
                }
            })?;
        Ok(Self {
            encoder,
            interval_frames: settings.keyframe_interval_frames(),
            settings,
            since_idr: None,
            frames: 0,
        })
    }

    /// The settings this encoder was made with.
    pub fn settings(&self) -> &EncoderSettings {
        &self.settings
    }

    /// Encodes one RGB frame (converted to I420 first); `force_idr` makes it an IDR.
    pub fn encode(&mut self, frame: &RgbFrame, force_idr: bool) -> Result<AccessUnit, H264Error> {
        self.check_size(frame.width, frame.height)?;
        let i420 = convert::rgb_to_i420(frame)?;
        self.encode_i420(&i420, force_idr)
    }

    /// Encodes one I420 frame; `force_idr` makes it an IDR.
    pub fn encode_i420(
        &mut self,
        frame: &I420Frame,
        force_idr: bool,
    ) -> Result<AccessUnit, H264Error> {
        self.check_size(frame.width, frame.height)?;
        // The planes must match the size before OpenH264 reads them.
        frame.validate()?;
        let due = match self.since_idr {
            None => true,
            Some(n) => force_idr || n >= self.interval_frames,
        };
        // Before the first frame the codec is not initialised; its first frame is an IDR anyway.
        if due && self.since_idr.is_some() {
            self.encoder.force_intra_frame();
        }
        let t_ms = self.frames * 1000 / u64::from(self.settings.fps);
        let stream = self
            .encoder
            .encode_at(&I420Source(frame), openh264::Timestamp::from_millis(t_ms))
            .map_err(|source| H264Error::Codec {
                op: "encode",
                source,
            })?;
        let frame_type = stream.frame_type();
        let data = stream.to_vec();
        self.frames += 1;
        if data.is_empty() || matches!(frame_type, FrameType::Skip | FrameType::Invalid) {
            return Err(H264Error::NoOutput {
                frame_type: format!("{frame_type:?}"),
            });
        }
        let keyframe = nal_unit_types(&data).contains(&nal::IDR);
        if due && !keyframe {
            return Err(H264Error::MissedKeyframe {
                frame_type: format!("{frame_type:?}"),
            });
        }
        self.since_idr = Some(if keyframe {
            1
        } else {
            self.since_idr.map_or(1, |n| n + 1)
        });
        Ok(AccessUnit { data, keyframe })
    }

    fn check_size(&self, width: u32, height: u32) -> Result<(), H264Error> {
        if (width, height) != (self.settings.width, self.settings.height) {
            return Err(H264Error::FrameSize {
                width: self.settings.width,
                height: self.settings.height,
                got_width: width,
                got_height: height,
            });
        }
        Ok(())
    }
}

/// The H.264 decoder of one stream.
pub struct H264Decoder {
    decoder: Decoder,
    needs_keyframe: bool,
}

impl H264Decoder {
    /// A decoder that waits for the stream's first IDR.
    pub fn new() -> Result<Self, H264Error> {
        let decoder = Decoder::with_api_config(OpenH264API::from_source(), DecoderConfig::new())
            .map_err(|source| H264Error::Codec {
                op: "decoder creation",
                source,
            })?;
        Ok(Self {
            decoder,
            needs_keyframe: true,
        })
    }

    /// True until an IDR has been decoded, and again after the codec reported an error: the
    /// sender should be asked for a keyframe.
    pub fn needs_keyframe(&self) -> bool {
        self.needs_keyframe
    }

    /// Decodes one access unit to I420 (its `y` plane is what [`crate::code::read_luma`] reads).
    /// `Ok(None)`: the unit held no picture (e.g. parameter sets only).
    pub fn decode_i420(&mut self, access_unit: &[u8]) -> Result<Option<I420Frame>, H264Error> {
        let types = nal_unit_types(access_unit);
        if types.is_empty() || !starts_with_start_code(access_unit) {
            return Err(H264Error::NotAnnexB {
                reason: "no start code at the start",
            });
        }
        if self.needs_keyframe && !types.contains(&nal::IDR) {
            return Err(H264Error::NeedsKeyframe);
        }
        let decoded = match self.decoder.decode(access_unit) {
            Ok(decoded) => decoded,
            Err(source) => {
                self.needs_keyframe = true;
                return Err(H264Error::Codec {
                    op: "decode",
                    source,
                });
            }
        };
        let Some(picture) = decoded else {
            return Ok(None);
        };
        let (w, h) = picture.dimensions();
        let (sy, su, sv) = picture.strides();
        let frame = I420Frame::from_planes(
            w as u32,
            h as u32,
            (picture.y(), sy),
            (picture.u(), su),
            (picture.v(), sv),
        );
        match frame {
            Ok(frame) => {
                if types.contains(&nal::IDR) {
                    self.needs_keyframe = false;
                }
                Ok(Some(frame))
            }
            Err(e) => {
                self.needs_keyframe = true;
                Err(e.into())
            }
        }
    }

    /// Decodes one access unit to RGB. `Ok(None)`: the unit held no picture.
    pub fn decode(&mut self, access_unit: &[u8]) -> Result<Option<RgbFrame>, H264Error> {
        match self.decode_i420(access_unit)? {
            Some(frame) => Ok(Some(convert::i420_to_rgb(&frame)?)),
            None => Ok(None),
        }
    }
}

fn starts_with_start_code(data: &[u8]) -> bool {
    data.starts_with(&[0, 0, 1]) || data.starts_with(&[0, 0, 0, 1])
}

/// The NAL units of an Annex B byte stream, without their start codes (empty units skipped).
fn nal_units(data: &[u8]) -> impl Iterator<Item = &[u8]> {
    let mut starts = Vec::new();
    let mut i = 0;
    while i + 2 < data.len() {
        if data[i] == 0 && data[i + 1] == 0 && data[i + 2] == 1 {
            starts.push(i + 3);
            i += 3;
        } else {
            i += 1;
        }
    }
    let ends: Vec<usize> = starts
        .iter()
        .skip(1)
        .map(|&s| {
            // The next unit's start code, with a leading zero of a 4-byte start code.
            let mut end = s - 3;
            while end > 0 && data[end - 1] == 0 {
                end -= 1;
            }
            end
        })
        .chain(std::iter::once(data.len()))
        .collect();
    starts
        .into_iter()
        .zip(ends)
        .filter(|(s, e)| e > s)
        .map(move |(s, e)| &data[s..e])
}

/// The `nal_unit_type` of every NAL unit in an Annex B byte stream, in order.
pub fn nal_unit_types(annexb: &[u8]) -> Vec<u8> {
    nal_units(annexb).map(|unit| unit[0] & 0x1F).collect()
}

/// The WebCodecs codec string `avc1.PPCCLL` (profile_idc, constraint flags, level_idc, in hex)
/// of the first SPS in an Annex B byte stream, e.g. `avc1.42C01E`; `None` without an SPS.
pub fn codec_string(annexb: &[u8]) -> Option<String> {
    let sps = nal_units(annexb).find(|unit| unit[0] & 0x1F == nal::SPS)?;
    // Three bytes after the header; an emulation-prevention byte (00 00 03) cannot fall in them
    // because profile_idc is never zero, but strip any anyway.
    let mut rbsp = Vec::with_capacity(3);
    let mut zeros = 0;
    for &byte in &sps[1..] {
        if zeros >= 2 && byte == 3 {
            zeros = 0;
            continue;
        }
        zeros = if byte == 0 { zeros + 1 } else { 0 };
        rbsp.push(byte);
        if rbsp.len() == 3 {
            break;
        }
    }
    let [profile, constraints, level] = rbsp[..] else {
        return None;
    };
    Some(format!("avc1.{profile:02X}{constraints:02X}{level:02X}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::code;
    use crate::pattern::PatternSource;

    const T0_NS: u64 = 1_765_530_000_000_000_000;

    fn frame_time(k: u64, fps: u32) -> u64 {
        T0_NS + k * 1_000_000_000 / u64::from(fps)
    }

    /// Encodes `n` pattern frames; `force` lists frames with a forced IDR.
    fn encode_pattern(settings: EncoderSettings, n: u64, force: &[u64]) -> Vec<AccessUnit> {
        let source = PatternSource::new(settings.width, settings.height).unwrap();
        let mut encoder = H264Encoder::new(settings).unwrap();
        (0..n)
            .map(|k| {
                let frame = source.frame(frame_time(k, settings.fps));
                encoder.encode(&frame, force.contains(&k)).unwrap()
            })
            .collect()
    }

    #[test]
    fn the_code_survives_encode_and_decode_at_the_default_settings() {
        let settings = EncoderSettings::new(640, 480, 30);
        assert_eq!(settings.bitrate_kbps, 1500);
        let units = encode_pattern(settings, 75, &[]);
        let mut decoder = H264Decoder::new().unwrap();
        let mut bytes = 0;
        for (k, unit) in units.iter().enumerate() {
            bytes += unit.data.len();
            let picture = decoder.decode_i420(&unit.data).unwrap().unwrap();
            assert_eq!((picture.width, picture.height), (640, 480));
            let read = code::read_luma(&picture.y, 640, 640, 480);
            assert_eq!(read, Some(frame_time(k as u64, 30)), "frame {k}");
        }
        // Rate control is on: 75 frames (2.5 s) stay near 1500 kbps (the first IDR costs more).
        let kbps = bytes as f64 * 8.0 / 2.5 / 1000.0;
        assert!(kbps < 1500.0 * 2.0, "{kbps} kbps");
        // And the RGB path reads the same code.
        let mut decoder = H264Decoder::new().unwrap();
        let rgb = decoder.decode(&units[0].data).unwrap().unwrap();
        assert_eq!(code::read_rgb(&rgb), Some(frame_time(0, 30)));
    }

    #[test]
    fn idrs_come_on_schedule_and_when_forced_each_with_sps_and_pps() {
        // 10 fps, an IDR a second: frames 0, 10, 20, 30; forced at 4 (the count restarts there:
        // next at 14, then 24, 34).
        let mut settings = EncoderSettings::new(320, 240, 10);
        settings.keyframe_s = 1.0;
        assert_eq!(settings.keyframe_interval_frames(), 10);
        let units = encode_pattern(settings, 36, &[4]);
        let keyframes: Vec<usize> = (0..units.len()).filter(|&k| units[k].keyframe).collect();
        assert_eq!(keyframes, vec![0, 4, 14, 24, 34]);
        for (k, unit) in units.iter().enumerate() {
            let types = nal_unit_types(&unit.data);
            if unit.keyframe {
                let idr = types.iter().position(|&t| t == nal::IDR).unwrap();
                let sps = types.iter().position(|&t| t == nal::SPS).unwrap();
                let pps = types.iter().position(|&t| t == nal::PPS).unwrap();
                assert!(sps < pps && pps < idr, "frame {k}: {types:?}");
            } else {
                assert!(
                    types.iter().all(|&t| t == nal::SLICE),
                    "frame {k}: {types:?}"
                );
            }
        }
        // Forcing the frame right after an IDR still gives an IDR.
        let units = encode_pattern(settings, 3, &[1, 2]);
        assert!(units.iter().all(|u| u.keyframe));
    }

    #[test]
    fn every_frame_gives_an_access_unit_even_at_a_starved_bit_rate() {
        // A fast-changing picture at 10 kbps: with frame skipping on, rate control drops frames.
        let mut settings = EncoderSettings::new(320, 240, 30);
        settings.bitrate_kbps = 10;
        let source = PatternSource::new(320, 240).unwrap();
        let noisy = |k: u64| {
            let mut frame = source.frame(frame_time(k * 7, 30));
            for (i, p) in frame.data.iter_mut().enumerate().skip(3 * 320 * 20) {
                *p = p.wrapping_add(((i as u64 * 2_654_435_761 + k * 40_503) >> 7) as u8);
            }
            frame
        };
        let mut encoder = H264Encoder::new(settings).unwrap();
        for k in 0..40 {
            let unit = encoder.encode(&noisy(k), false).unwrap();
            assert!(!unit.data.is_empty());
        }
        // The same input with skipping on does skip: the setting is what keeps every frame.
        let mut skipping = H264Encoder::with_frame_skip(settings, true).unwrap();
        let skipped = (0..40)
            .filter(|&k| {
                matches!(
                    skipping.encode(&noisy(k), false),
                    Err(H264Error::NoOutput { .. })
                )
            })
            .count();
        assert!(skipped > 0, "rate control skipped no frame");
    }

    #[test]
    fn the_codec_string_comes_from_the_real_sps() {
        let units = encode_pattern(EncoderSettings::new(640, 480, 30), 2, &[]);
        let codec = codec_string(&units[0].data).unwrap();
        // Constrained baseline: profile_idc 66 with constraint_set1_flag (0x40).
        let bytes = u32::from_str_radix(&codec["avc1.".len()..], 16).unwrap();
        let (profile, constraints, level) = (bytes >> 16, (bytes >> 8) & 0xFF, bytes & 0xFF);
        assert_eq!(profile, 66, "{codec}");
        assert_ne!(constraints & 0x40, 0, "{codec}");
        // Level 3.0 or above carries 640x480 at 30 fps (Table A-1).
        assert!(level >= 30, "{codec}");
        assert_eq!(codec_string(&units[1].data), None, "a P frame has no SPS");
        // Fixed bytes, with an emulation-prevention byte and a 3-byte start code.
        assert_eq!(
            codec_string(&[0, 0, 1, 0x67, 0x42, 0xE0, 0x1F, 0xAA]).as_deref(),
            Some("avc1.42E01F")
        );
        assert_eq!(
            codec_string(&[0, 0, 0, 1, 0x67, 0x64, 0, 0, 3, 0x28]).as_deref(),
            Some("avc1.640000")
        );
        assert_eq!(codec_string(&[0, 0, 1, 0x67, 0x42]), None);
        assert_eq!(codec_string(b"garbage"), None);
    }

    #[test]
    fn nal_units_split_on_three_and_four_byte_start_codes() {
        let stream = [0, 0, 0, 1, 0x67, 9, 0, 0, 1, 0x68, 0, 0, 0, 1, 0x65, 1, 2];
        assert_eq!(nal_unit_types(&stream), vec![7, 8, 5]);
        let units: Vec<&[u8]> = nal_units(&stream).collect();
        assert_eq!(units, vec![&[0x67, 9][..], &[0x68][..], &[0x65, 1, 2][..]]);
        assert!(nal_unit_types(&[1, 2, 3]).is_empty());
    }

    #[test]
    fn a_decoder_joining_mid_gop_waits_for_the_next_idr() {
        let mut settings = EncoderSettings::new(320, 240, 10);
        settings.keyframe_s = 1.0;
        let units = encode_pattern(settings, 25, &[]);
        let mut decoder = H264Decoder::new().unwrap();
        assert!(decoder.needs_keyframe());
        for (k, unit) in units.iter().enumerate().skip(3) {
            match decoder.decode_i420(&unit.data) {
                Err(H264Error::NeedsKeyframe) => assert!(k < 10, "frame {k} refused"),
                Ok(Some(picture)) => {
                    assert!(k >= 10, "frame {k} decoded before the IDR");
                    let read = code::read_luma(&picture.y, 320, 320, 240);
                    assert_eq!(read, Some(frame_time(k as u64, 10)), "frame {k}");
                }
                other => panic!("frame {k}: {other:?}"),
            }
        }
        assert!(!decoder.needs_keyframe());
    }

    #[test]
    fn a_gap_never_shows_a_wrong_picture_and_the_next_idr_recovers() {
        let mut settings = EncoderSettings::new(320, 240, 10);
        settings.keyframe_s = 1.0;
        let units = encode_pattern(settings, 30, &[]);
        let mut decoder = H264Decoder::new().unwrap();
        let mut good_after_gap_before_idr = 0;
        for (k, unit) in units.iter().enumerate() {
            if (13..16).contains(&k) {
                continue; // lost on the way
            }
            let want = frame_time(k as u64, 10);
            match decoder.decode_i420(&unit.data) {
                Ok(Some(picture)) => {
                    let read = code::read_luma(&picture.y, 320, 320, 240);
                    if !(13..20).contains(&k) {
                        assert_eq!(read, Some(want), "frame {k}");
                    } else {
                        // A picture predicted from the wrong reference must not read as a
                        // (wrong) time.
                        assert!(read.is_none() || read == Some(want), "frame {k}: {read:?}");
                        good_after_gap_before_idr += usize::from(read == Some(want));
                    }
                }
                Err(H264Error::NeedsKeyframe | H264Error::Codec { .. }) | Ok(None) => {
                    assert!((16..20).contains(&k), "frame {k} failed");
                }
                Err(other) => panic!("frame {k}: {other}"),
            }
        }
        assert!(!decoder.needs_keyframe());
        assert_eq!(
            good_after_gap_before_idr, 0,
            "frames after the gap read as correct"
        );
    }

    #[test]
    fn garbage_and_truncated_units_are_errors_not_panics() {
        let units = encode_pattern(EncoderSettings::new(320, 240, 10), 3, &[]);
        let mut decoder = H264Decoder::new().unwrap();
        assert!(matches!(
            decoder.decode(&[]),
            Err(H264Error::NotAnnexB { .. })
        ));
        assert!(matches!(
            decoder.decode(b"hello"),
            Err(H264Error::NotAnnexB { .. })
        ));
        // Half an IDR, then garbage behind an IDR header: whatever comes back, no panic, and a
        // picture (if any) never reads as a wrong time.
        let idr = &units[0].data;
        let mut garbage = vec![0, 0, 0, 1, 0x65];
        garbage.extend((0..5000u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8));
        for data in [&idr[..idr.len() / 2], &garbage[..]] {
            if let Ok(Some(picture)) = decoder.decode_i420(data) {
                let read = code::read_luma(&picture.y, 320, 320, 240);
                assert!(read.is_none() || read == Some(T0_NS));
            }
        }
        // A whole IDR afterwards decodes.
        let mut decoder = H264Decoder::new().unwrap();
        let picture = decoder.decode_i420(idr).unwrap().unwrap();
        assert_eq!(code::read_luma(&picture.y, 320, 320, 240), Some(T0_NS));
    }

    #[test]
    fn impossible_settings_are_refused_naming_the_field() {
        let ok = EncoderSettings::new(640, 480, 30);
        assert_eq!(ok.validate(), Ok(()));
        let cases: [(&str, EncoderSettings); 10] = [
            ("width", EncoderSettings { width: 641, ..ok }),
            ("width", EncoderSettings { width: 0, ..ok }),
            ("height", EncoderSettings { height: 8, ..ok }),
            ("width", EncoderSettings { width: 3842, ..ok }),
            (
                "height",
                EncoderSettings {
                    width: 3000,
                    height: 3000,
                    ..ok
                },
            ),
            ("fps", EncoderSettings { fps: 0, ..ok }),
            (
                "bitrate_kbps",
                EncoderSettings {
                    bitrate_kbps: 0,
                    ..ok
                },
            ),
            (
                "keyframe_s",
                EncoderSettings {
                    keyframe_s: 0.0,
                    ..ok
                },
            ),
            (
                "keyframe_s",
                EncoderSettings {
                    keyframe_s: f64::NAN,
                    ..ok
                },
            ),
            (
                "keyframe_s",
                EncoderSettings {
                    keyframe_s: -1.0,
                    ..ok
                },
            ),
        ];
        for (field, settings) in cases {
            let err = settings.validate().unwrap_err();
            assert_eq!(err.field, field, "{settings:?}");
            assert!(err.to_string().contains(field));
            assert!(matches!(
                H264Encoder::new(settings),
                Err(H264Error::Settings(_))
            ));
        }
        let mut encoder = H264Encoder::new(EncoderSettings::new(320, 240, 10)).unwrap();
        assert!(matches!(
            encoder.encode(&RgbFrame::black(640, 480), false),
            Err(H264Error::FrameSize { got_width: 640, .. })
        ));
        let mut short = RgbFrame::black(320, 240);
        short.data.pop();
        assert!(matches!(
            encoder.encode(&short, false),
            Err(H264Error::Convert(_))
        ));
    }
}
