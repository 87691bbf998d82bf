//! The camera channels (docs/CONTRACT.md §9): `/camera/{name}` (`foxglove.CompressedVideo`, one
//! H.264 access unit a message), `/camera/{name}/calibration` (`foxglove.CameraCalibration`,
//! latched) and the camera's fixed frame `camera_{name}` on `/tf`. Unlike the channels of
//! [`crate::channels::ALL`] they exist once per configured camera, so they are built from the
//! camera's name at start-up; the recorder and both live servers take them from here alike.
//!
//! Owns: the topic names, schema names and schemas of the camera channels, and their message
//! JSON (the access unit base64 in `data`, as Foxglove's JSON encoding requires).
//! Must never: do I/O, or put a non-finite number on the wire.

use base64::Engine as _;
use serde_json::{Value, json};

use crate::derive::BASE_FRAME;

/// `foxglove.CompressedVideo` (the fields Foxglove reads).
pub const COMPRESSED_VIDEO: &[u8] = br#"{
 "title":"foxglove.CompressedVideo","type":"object",
 "properties":{
  "timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}},"required":["sec","nsec"]},
  "frame_id":{"type":"string"},
  "data":{"type":"string","contentEncoding":"base64","description":"one H.264 Annex B access unit; a keyframe carries SPS and PPS"},
  "format":{"type":"string","enum":["h264"]},
  "seq":{"type":"integer","minimum":0,"description":"extension: the camera's frame number; a gap means access units are missing (decode from the next keyframe)"},
  "keyframe":{"type":"boolean","description":"extension: the access unit is an IDR with SPS and PPS"}},
 "required":["timestamp","frame_id","data","format"]}"#;

/// `foxglove.CameraCalibration` (pinhole, no distortion for the `sim` camera).
pub const CAMERA_CALIBRATION: &[u8] = br#"{
 "title":"foxglove.CameraCalibration","type":"object",
 "properties":{
  "timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}},"required":["sec","nsec"]},
  "frame_id":{"type":"string"},
  "width":{"type":"integer","minimum":1},"height":{"type":"integer","minimum":1},
  "distortion_model":{"type":"string"},
  "D":{"type":"array","items":{"type":"number"}},
  "K":{"type":"array","items":{"type":"number"},"minItems":9,"maxItems":9},
  "R":{"type":"array","items":{"type":"number"},"minItems":9,"maxItems":9},
  "P":{"type":"array","items":{"type":"number"},"minItems":12,"maxItems":12}},
 "required":["timestamp","frame_id","width","height","distortion_model","D","K","R","P"]}"#;

/// `/site/camera_ledger`: one viewer's draw report judged on the site clock, ms per stage.
pub const CAMERA_LEDGER_ENTRY: &[u8] = br#"{
 "title":"teleop.CameraLedgerEntry","type":"object",
 "properties":{"t_ns":{"type":"integer"},"name":{"type":"string"},"seq":{"type":"integer"},"op":{"type":"string"},
  "t_capture_ns":{"type":"integer"},
  "stages_ms":{"type":"object","additionalProperties":{"type":["number","null"]}},
  "whole_ms":{"type":["number","null"]}},
 "required":["t_ns","name","seq","op","t_capture_ns","stages_ms","whole_ms"]}"#;

/// Schema name of `/camera/{name}`.
pub const VIDEO_SCHEMA_NAME: &str = "foxglove.CompressedVideo";
/// Schema name of `/camera/{name}/calibration`.
pub const CALIBRATION_SCHEMA_NAME: &str = "foxglove.CameraCalibration";

/// A camera's pinhole model and its place in the base frame, as the channels carry it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Picture width, px.
    pub width: u32,
    /// Picture height, px.
    pub height: u32,
    /// Intrinsic matrix, row-major (fx 0 cx; 0 fy cy; 0 0 1).
    pub k: [f64; 9],
    /// The optical frame's origin in the base frame, m.
    pub p_base_m: [f64; 3],
    /// The optical frame's orientation in the base frame, quaternion `[x, y, z, w]`.
    pub q_base: [f64; 4],
}

/// The channel names of one camera.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraTopics {
    /// `/camera/{name}`.
    pub video: String,
    /// `/camera/{name}/calibration`.
    pub calibration: String,
    /// The camera's frame: `camera_{name}`.
    pub frame_id: String,
}

impl CameraTopics {
    /// The topics of camera `name` (a validated camera name).
    pub fn of(name: &str) -> Self {
        Self {
            video: format!("/camera/{name}"),
            calibration: format!("/camera/{name}/calibration"),
            frame_id: format!("camera_{name}"),
        }
    }
}

fn stamp(t_ns: u64) -> Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

/// One access unit as `foxglove.CompressedVideo` JSON, stamped with its capture time, with the
/// camera's frame number `seq` and whether it is a keyframe.
pub fn compressed_video(
    t_capture_ns: u64,
    frame_id: &str,
    seq: u64,
    keyframe: bool,
    access_unit: &[u8],
) -> Vec<u8> {
    json!({
        "timestamp": stamp(t_capture_ns),
        "frame_id": frame_id,
        "data": base64::engine::general_purpose::STANDARD.encode(access_unit),
        "format": "h264",
        "seq": seq,
        "keyframe": keyframe,
    })
    .to_string()
    .into_bytes()
}

/// The camera's `foxglove.CameraCalibration` JSON (no distortion: `plumb_bob` with zeros);
/// `None` if the model holds a non-finite number.
pub fn camera_calibration(t_ns: u64, frame_id: &str, m: &CameraModel) -> Option<Vec<u8>> {
    if !m.k.iter().all(|x| x.is_finite()) {
        return None;
    }
    let [fx, _, cx, _, fy, cy, _, _, _] = m.k;
    let p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0];
    Some(
        json!({
            "timestamp": stamp(t_ns),
            "frame_id": frame_id,
            "width": m.width,
            "height": m.height,
            "distortion_model": "plumb_bob",
            "D": [0.0, 0.0, 0.0, 0.0, 0.0],
            "K": m.k,
            "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "P": p,
        })
        .to_string()
        .into_bytes(),
    )
}

/// `foxglove.FrameTransforms` JSON with the fixed `base` → `camera_{name}` transform of each
/// camera; a camera whose pose holds a non-finite number is left out.
pub fn camera_frames<'a>(
    t_ns: u64,
    cameras: impl IntoIterator<Item = (&'a str, &'a CameraModel)>,
) -> Vec<u8> {
    let transforms: Vec<Value> = cameras
        .into_iter()
        .filter(|(_, m)| {
            m.p_base_m
                .iter()
                .chain(m.q_base.iter())
                .all(|x| x.is_finite())
        })
        .map(|(frame_id, m)| {
            let (p, q) = (m.p_base_m, m.q_base);
            json!({
                "timestamp": stamp(t_ns),
                "parent_frame_id": BASE_FRAME,
                "child_frame_id": frame_id,
                "translation": {"x": p[0], "y": p[1], "z": p[2]},
                "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]},
            })
        })
        .collect();
    json!({ "transforms": transforms }).to_string().into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> CameraModel {
        CameraModel {
            width: 640,
            height: 480,
            k: [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0],
            p_base_m: [1.0, 0.0, 0.5],
            q_base: [0.0, 0.0, 0.0, 1.0],
        }
    }

    #[test]
    fn video_carries_the_access_unit_in_base64_and_the_capture_stamp() {
        let au = [0u8, 0, 0, 1, 0x67, 0x42, 0xff];
        let v: Value =
            serde_json::from_slice(&compressed_video(1_500_000_001, "camera_sim", 4, true, &au))
                .unwrap_or_default();
        assert_eq!(v["format"], "h264");
        assert_eq!(v["frame_id"], "camera_sim");
        assert_eq!(v["timestamp"]["sec"], 1);
        assert_eq!(v["timestamp"]["nsec"], 500_000_001);
        assert_eq!(v["seq"], 4);
        assert_eq!(v["keyframe"], true);
        let data = base64::engine::general_purpose::STANDARD
            .decode(v["data"].as_str().unwrap_or_default())
            .unwrap_or_default();
        assert_eq!(data, au);
    }

    #[test]
    fn calibration_projection_matches_the_intrinsics_and_refuses_nan() {
        let v: Value = serde_json::from_slice(
            &camera_calibration(0, "camera_sim", &model()).unwrap_or_default(),
        )
        .unwrap_or_default();
        assert_eq!(v["P"][0], 500.0);
        assert_eq!(v["P"][2], 320.0);
        assert_eq!(v["P"][6], 240.0);
        assert_eq!(v["P"][10], 1.0);
        assert_eq!(v["width"], 640);
        let mut bad = model();
        bad.k[0] = f64::NAN;
        assert!(camera_calibration(0, "camera_sim", &bad).is_none());
    }

    #[test]
    fn frames_leave_out_a_camera_with_a_nan_pose() {
        let good = model();
        let mut bad = model();
        bad.p_base_m[1] = f64::INFINITY;
        let v: Value =
            serde_json::from_slice(&camera_frames(0, [("camera_a", &good), ("camera_b", &bad)]))
                .unwrap_or_default();
        let t = v["transforms"].as_array().cloned().unwrap_or_default();
        assert_eq!(t.len(), 1);
        assert_eq!(t[0]["child_frame_id"], "camera_a");
        assert_eq!(t[0]["parent_frame_id"], "base");
    }
}
