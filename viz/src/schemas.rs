//! JSON schemas (draft 2020-12) of the channels, recorded and live alike. The interop tests
//! validate every recorded message against them with Python `jsonschema`, so keep them exact.

/// `foxglove.PoseInFrame` (the subset Foxglove requires).
pub const POSE_IN_FRAME: &[u8] = br#"{
 "title":"foxglove.PoseInFrame","type":"object",
 "properties":{
  "timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}},"required":["sec","nsec"]},
  "frame_id":{"type":"string"},
  "pose":{"type":"object","properties":{
    "position":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}},"required":["x","y","z"]},
    "orientation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}},"required":["x","y","z","w"]}},
   "required":["position","orientation"]}},
 "required":["timestamp","frame_id","pose"]}"#;

/// `JointState` (rad, rad/s).
pub const JOINT_STATE: &[u8] = br#"{
 "title":"teleop.JointState","type":"object",
 "properties":{"t_ns":{"type":"integer"},"seq":{"type":"integer"},
  "name":{"type":"array","items":{"type":"string"}},
  "position":{"type":"array","items":{"type":"number"}},
  "velocity":{"type":"array","items":{"type":"number"}},
  "hand_out":{"type":["integer","null"],"description":"/site/joint_command only: hand-output bits sent (bit 0 = output 900), null when the site sent no hand value"}},
 "required":["t_ns","seq","name","position","velocity"]}"#;

/// `Wrench` (N, N·m, tool frame).
pub const WRENCH: &[u8] = br#"{
 "title":"teleop.Wrench","type":"object",
 "properties":{"t_ns":{"type":"integer"},"frame":{"type":"string"},
  "force":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3},
  "torque":{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3}},
 "required":["t_ns","frame","force","torque"]}"#;

/// `DeltaCommand` as received. Not required to be valid: rejects are recorded too. A payload
/// above the 64 KiB protocol cap is never copied (only its `/site/rejects` entry, `too_large`),
/// and one that does not fit the recorder's byte budget is dropped and counted.
pub const DELTA_COMMAND: &[u8] = br#"{
 "title":"teleop.DeltaCommand","description":"every command received within the 64 KiB cap and the recorder's byte budget, valid or not; invalid ones have a matching /site/rejects entry (a payload above the cap has only that entry)"}"#;

/// A rejected command: `{"t_ns","op","seq","reason","code"}`.
pub const REJECT: &[u8] = br#"{
 "title":"teleop.Reject","type":"object",
 "properties":{"t_ns":{"type":"integer"},"op":{"type":["string","null"]},"seq":{"type":["integer","null"]},
  "code":{"type":"string"},"reason":{"type":"string"}},
 "required":["t_ns","code","reason"]}"#;

/// `SiteStatus`.
pub const SITE_STATUS: &[u8] = br#"{
 "title":"teleop.SiteStatus","type":"object",
 "properties":{"t_ns":{"type":"integer"},
  "state":{"enum":["idle","engaged","holding","stopped","fault","estop"]},
  "filter":{"enum":["paper","smooth","none"]},
  "lease":{"type":["object","null"]},"fault":{"type":["object","null"]},
  "latency_ms":{"type":["object","null"]},"speed_scale":{"type":"number","minimum":0,"maximum":1},
  "controller":{"type":"object","required":["kind","cycle_ms","connected"]},
  "counters":{"type":"object","required":["accepted","stale","invalid","unauthorized","duplicate","watchdog_holds","missed_replies","faults"]}},
 "required":["t_ns","state","filter","lease","fault","latency_ms","speed_scale","controller","counters"]}"#;

/// `SiteEvent`.
pub const SITE_EVENT: &[u8] = br#"{
 "title":"teleop.SiteEvent","type":"object",
 "properties":{"t_ns":{"type":"integer"},"kind":{"enum":["fault","watchdog","lease","estop","state","reset","camera"]},
  "code":{"type":"string"},"message":{"type":"string"},
  "state":{"enum":["idle","engaged","holding","stopped","fault","estop"]}},
 "required":["t_ns","kind","code","message","state"]}"#;

/// `foxglove.FrameTransforms` (the fields Foxglove reads): one parent → child transform each.
pub const FRAME_TRANSFORMS: &[u8] = br#"{
 "title":"foxglove.FrameTransforms","type":"object",
 "properties":{"transforms":{"type":"array","items":{"type":"object",
  "properties":{
   "timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}},"required":["sec","nsec"]},
   "parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},
   "translation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"}},"required":["x","y","z"]},
   "rotation":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"z":{"type":"number"},"w":{"type":"number"}},"required":["x","y","z","w"]}},
  "required":["timestamp","parent_frame_id","child_frame_id","translation","rotation"]}}},
 "required":["transforms"]}"#;

/// The robot description, `std_msgs/String` shaped: `{"data": "<robot …>"}` (URDF text).
pub const ROBOT_DESCRIPTION: &[u8] = br#"{
 "title":"std_msgs/String","type":"object",
 "properties":{"data":{"type":"string","description":"URDF text"}},
 "required":["data"]}"#;

/// `/site/ledger`: one command's latency ledger (`site::ledger`), ms; a stage that did not
/// happen is `null`.
pub const LEDGER_ENTRY: &[u8] = br#"{
 "title":"teleop.LedgerEntry","type":"object",
 "properties":{"t_ns":{"type":"integer"},"seq":{"type":"integer"},"sample_ns":{"type":"integer"},
  "stages_ms":{"type":"object","additionalProperties":{"type":["number","null"]}},
  "whole_ms":{"type":"number"}},
 "required":["t_ns","seq","sample_ns","stages_ms","whole_ms"]}"#;
