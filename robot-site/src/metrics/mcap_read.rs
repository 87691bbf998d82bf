//! Reads a recording (docs/CONTRACT.md §9: MCAP, `json` messages, `jsonschema` schemas) into a
//! [`Series`]. The whole file is read into memory (the `mcap` crate's slice readers need it);
//! records are walked once with chunks flattened (every record length bounded), so files with or without chunks, indexes or a
//! summary all work.
//!
//! [`walk`] is the record walk itself, shared with `export`: strict here (any damage is an
//! error, the metrics need the whole run), lenient there (a truncated or damaged tail ends the
//! walk and is reported, what came before it is kept).
//!
//! Required channels: `/site/target` and `/site/measured` (their absence is
//! [`ReadError::MissingChannel`]). Optional: `/site/commanded`, `/site/joint_command`,
//! `/site/joint_states`, `/site/events`, `/site/status`; other topics are ignored. Times are the
//! messages' `log_time` (site clock), relative to the earliest message. A malformed file, bad
//! JSON, a wrong-length vector or a non-finite number is a typed error, never a panic.
//!
//! Success flag: no topic of docs/CONTRACT.md §9 carries it yet, so a `/site/events` entry whose
//! `code` is one of [`SUCCESS_CODES`] (any kind) marks `t_success`; without one, the completion
//! time ends at the last target sample (see [`crate::metrics::report`]).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Deserialize;
use thiserror::Error;

use super::report::{EventSample, JointSample, PoseSample, RunInfo, Series};

/// Topic of the operator's commanded pose.
pub const TOPIC_TARGET: &str = "/site/target";
/// Topic of the filtered pose sent.
pub const TOPIC_COMMANDED: &str = "/site/commanded";
/// Topic of the executed (measured) pose.
pub const TOPIC_MEASURED: &str = "/site/measured";
/// Topic of the joint commands.
pub const TOPIC_JOINT_COMMAND: &str = "/site/joint_command";
/// Topic of the measured joint states.
pub const TOPIC_JOINT_STATES: &str = "/site/joint_states";
/// Topic of the site events.
pub const TOPIC_EVENTS: &str = "/site/events";
/// Topic of the site status.
pub const TOPIC_STATUS: &str = "/site/status";
/// Topic of the latency ledger (read by [`read_ledger_bytes`]).
pub const TOPIC_LEDGER: &str = "/site/ledger";
/// The camera delay ledger channel (`camera::ledger`).
pub const TOPIC_CAMERA_LEDGER: &str = "/site/camera_ledger";
/// Wrist wrench (`teleop.Wrench`, tool frame).
pub const TOPIC_WRENCH: &str = "/site/wrench";
/// Name of the metadata record.
pub const METADATA_NAME: &str = "teleop";
/// Topics whose messages are decoded (they must be `json`).
const DECODED_TOPICS: [&str; 7] = [
    TOPIC_TARGET,
    TOPIC_COMMANDED,
    TOPIC_MEASURED,
    TOPIC_JOINT_COMMAND,
    TOPIC_JOINT_STATES,
    TOPIC_EVENTS,
    TOPIC_STATUS,
];
/// Smallest bound on one record's length, bytes (the file size is used when larger).
const RECORD_LIMIT_BYTES: usize = 16 * 1024 * 1024;
/// Event codes taken as the task's success flag.
pub const SUCCESS_CODES: [&str; 3] = ["task_success", "task_complete", "success"];

/// Why a recording could not be read.
#[derive(Debug, Error)]
pub enum ReadError {
    /// The file could not be read.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Not a readable MCAP file (bad magic, truncated, corrupt record or chunk).
    #[error("not a readable MCAP file: {0}")]
    Mcap(#[from] mcap::McapError),
    /// A required channel is absent.
    #[error("recording has no `{topic}` channel, which the metrics need")]
    MissingChannel {
        /// The topic.
        topic: &'static str,
    },
    /// A channel we decode is not JSON.
    #[error("channel `{topic}` has message encoding `{encoding}`, expected `json`")]
    Encoding {
        /// The topic.
        topic: String,
        /// Its encoding.
        encoding: String,
    },
    /// A message referenced a channel id never defined.
    #[error("message (sequence {sequence}) references undefined channel id {channel_id}")]
    UnknownChannel {
        /// Channel id.
        channel_id: u16,
        /// The message's sequence number.
        sequence: u32,
    },
    /// A message is not valid JSON of the expected shape.
    #[error("bad JSON on `{topic}` (sequence {sequence}, log_time {log_time_ns} ns): {source}")]
    BadJson {
        /// The topic.
        topic: String,
        /// The message's sequence number.
        sequence: u32,
        /// The message's log time, ns.
        log_time_ns: u64,
        /// The parser error.
        #[source]
        source: serde_json::Error,
    },
    /// A message parsed but holds an unusable value.
    #[error("bad value on `{topic}` (sequence {sequence}): {reason}")]
    BadValue {
        /// The topic.
        topic: String,
        /// The message's sequence number.
        sequence: u32,
        /// What is wrong.
        reason: String,
    },
}

#[derive(Deserialize)]
pub(crate) struct Xyz {
    pub(crate) x: f64,
    pub(crate) y: f64,
    pub(crate) z: f64,
}

#[derive(Deserialize)]
pub(crate) struct Xyzw {
    pub(crate) x: f64,
    pub(crate) y: f64,
    pub(crate) z: f64,
    pub(crate) w: f64,
}

#[derive(Deserialize)]
pub(crate) struct PoseJson {
    pub(crate) position: Xyz,
    pub(crate) orientation: Xyzw,
}

/// `foxglove.PoseInFrame`; the timestamp and frame are not needed (log_time is used). Also
/// the exporter's pose reader (`export::recording`).
#[derive(Deserialize)]
pub(crate) struct PoseInFrameJson {
    pub(crate) pose: PoseJson,
}

#[derive(Deserialize)]
struct EventJson {
    kind: String,
    #[serde(default)]
    code: String,
}

/// `teleop.Wrench`: only the force is needed.
#[derive(Deserialize)]
struct WrenchJson {
    force: [f64; 3],
}

#[derive(Deserialize)]
struct CountersJson {
    #[serde(default)]
    faults: u64,
}

#[derive(Deserialize)]
struct StatusJson {
    #[serde(default)]
    filter: Option<String>,
    #[serde(default)]
    counters: Option<CountersJson>,
}

/// One message's identity, for error reports.
struct Ctx<'a> {
    topic: &'a str,
    sequence: u32,
    log_time_ns: u64,
}

impl Ctx<'_> {
    fn json<T: for<'de> Deserialize<'de>>(&self, data: &[u8]) -> Result<T, ReadError> {
        serde_json::from_slice(data).map_err(|source| ReadError::BadJson {
            topic: self.topic.to_string(),
            sequence: self.sequence,
            log_time_ns: self.log_time_ns,
            source,
        })
    }

    fn bad(&self, reason: impl Into<String>) -> ReadError {
        ReadError::BadValue {
            topic: self.topic.to_string(),
            sequence: self.sequence,
            reason: reason.into(),
        }
    }
}

/// Samples with absolute times, before the origin is known.
#[derive(Default)]
struct Raw {
    target: Vec<(u64, [f64; 3], [f64; 4])>,
    commanded: Vec<(u64, [f64; 3], [f64; 4])>,
    measured: Vec<(u64, [f64; 3], [f64; 4])>,
    joint_command: Vec<(u64, [f64; 6], [f64; 6])>,
    joint_states: Vec<(u64, [f64; 6], [f64; 6])>,
    events: Vec<(u64, String, String)>,
    status_faults: Vec<(u64, u64)>,
    status_filter: Option<String>,
    t_min: Option<u64>,
    wrench: Vec<(u64, [f64; 3])>,
}

fn pose(ctx: &Ctx<'_>, data: &[u8]) -> Result<([f64; 3], [f64; 4]), ReadError> {
    let m: PoseInFrameJson = ctx.json(data)?;
    let p = [m.pose.position.x, m.pose.position.y, m.pose.position.z];
    let o = &m.pose.orientation;
    let q = [o.x, o.y, o.z, o.w];
    if !p.iter().chain(&q).all(|v| v.is_finite()) {
        return Err(ctx.bad("non-finite pose component"));
    }
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n.is_nan() || n <= 1e-6 {
        return Err(ctx.bad("zero-norm orientation quaternion"));
    }
    Ok((p, [q[0] / n, q[1] / n, q[2] / n, q[3] / n]))
}

fn joints(ctx: &Ctx<'_>, data: &[u8]) -> Result<([f64; 6], [f64; 6]), ReadError> {
    let m: teleop_protocol::messages::JointState = ctx.json(data)?;
    let six = |v: &[f64], what: &str| -> Result<[f64; 6], ReadError> {
        let a: [f64; 6] = v
            .try_into()
            .map_err(|_| ctx.bad(format!("{what} has {} entries, expected 6", v.len())))?;
        if a.iter().all(|x| x.is_finite()) {
            Ok(a)
        } else {
            Err(ctx.bad(format!("non-finite {what}")))
        }
    };
    let pos = six(&m.position, "position")?;
    // Velocity may be omitted (empty) by a tool that only records positions.
    let vel = if m.velocity.is_empty() {
        [0.0; 6]
    } else {
        six(&m.velocity, "velocity")?
    };
    Ok((pos, vel))
}

impl Raw {
    fn message(&mut self, ctx: &Ctx<'_>, data: &[u8]) -> Result<(), ReadError> {
        let t = ctx.log_time_ns;
        match ctx.topic {
            TOPIC_TARGET => {
                let (p, q) = pose(ctx, data)?;
                self.target.push((t, p, q));
            }
            TOPIC_COMMANDED => {
                let (p, q) = pose(ctx, data)?;
                self.commanded.push((t, p, q));
            }
            TOPIC_MEASURED => {
                let (p, q) = pose(ctx, data)?;
                self.measured.push((t, p, q));
            }
            TOPIC_JOINT_COMMAND => {
                let (p, v) = joints(ctx, data)?;
                self.joint_command.push((t, p, v));
            }
            TOPIC_JOINT_STATES => {
                let (p, v) = joints(ctx, data)?;
                self.joint_states.push((t, p, v));
            }
            TOPIC_EVENTS => {
                let e: EventJson = ctx.json(data)?;
                self.events.push((t, e.kind, e.code));
            }
            TOPIC_WRENCH => {
                let w: WrenchJson = ctx.json(data)?;
                if !w.force.iter().all(|v| v.is_finite()) {
                    return Err(ctx.bad("non-finite force component"));
                }
                self.wrench.push((t, w.force));
            }
            TOPIC_STATUS => {
                let s: StatusJson = ctx.json(data)?;
                if self.status_filter.is_none() {
                    self.status_filter = s.filter;
                }
                if let Some(c) = s.counters {
                    self.status_faults.push((t, c.faults));
                }
            }
            _ => return Ok(()),
        }
        self.t_min = Some(self.t_min.map_or(t, |m| m.min(t)));
        Ok(())
    }
}

fn rel_s(t_ns: u64, t0_ns: u64) -> f64 {
    t_ns.saturating_sub(t0_ns) as f64 * 1e-9
}

/// Sorts by time and keeps the last sample of equal times (interpolation needs strictly
/// increasing times).
fn poses(mut v: Vec<(u64, [f64; 3], [f64; 4])>, t0: u64) -> Vec<PoseSample> {
    v.sort_by_key(|s| s.0);
    let mut out: Vec<PoseSample> = Vec::with_capacity(v.len());
    for (t, p, q) in v {
        let s = PoseSample {
            t_s: rel_s(t, t0),
            p_m: p,
            q_xyzw: q,
        };
        match out.last_mut() {
            Some(last) if last.t_s >= s.t_s => *last = s,
            _ => out.push(s),
        }
    }
    out
}

fn joint_samples(mut v: Vec<(u64, [f64; 6], [f64; 6])>, t0: u64) -> Vec<JointSample> {
    v.sort_by_key(|s| s.0);
    v.into_iter()
        .map(|(t, p, q)| JointSample {
            t_s: rel_s(t, t0),
            position_rad: p,
            velocity_rad_s: q,
        })
        .collect()
}

fn run_info(meta: &BTreeMap<String, String>) -> RunInfo {
    let get = |k: &str| meta.get(k).map(|s| s.trim()).filter(|s| !s.is_empty());
    RunInfo {
        task: get("task").map(str::to_string),
        seed: get("seed").and_then(|s| s.parse().ok()),
        filter: get("filter").map(str::to_string),
        safety: get("safety").and_then(|s| match s {
            "true" | "on" | "1" => Some(true),
            "false" | "off" | "0" => Some(false),
            _ => None,
        }),
        version: get("version").map(str::to_string),
        config: get("config").map(|s| {
            serde_json::from_str(s).unwrap_or_else(|_| serde_json::Value::String(s.to_string()))
        }),
    }
}

/// One message met by [`walk`].
#[derive(Debug, Clone, Copy)]
pub struct RawMessage<'a> {
    /// Its channel's topic.
    pub topic: &'a str,
    /// Its channel's message encoding.
    pub encoding: &'a str,
    /// The message's sequence number.
    pub sequence: u32,
    /// Its log time, ns (the site clock for our recordings).
    pub log_time_ns: u64,
    /// The payload.
    pub data: &'a [u8],
}

/// Where a lenient [`walk`] stopped short of the end of the file.
#[derive(Debug)]
pub struct Damage {
    /// Where the last whole record read ended: the bytes after it (a torn or damaged chunk
    /// included) were not used.
    pub bytes_read: usize,
    /// The file's length.
    pub file_len: usize,
    /// Why the rest could not be read.
    pub error: mcap::McapError,
}

/// What a [`walk`] saw besides the messages.
#[derive(Debug, Default)]
pub struct WalkSummary {
    /// The `teleop` metadata record's entries.
    pub metadata: BTreeMap<String, String>,
    /// Topics of every channel defined (with or without messages).
    pub topics: BTreeSet<String>,
    /// Lenient walks only: the damaged or truncated tail that was skipped.
    pub damage: Option<Damage>,
    /// Lenient walks only: messages whose channel was never defined (skipped).
    pub unknown_channel: u64,
}

/// Walks every message of an in-memory recording in file order, chunks flattened and every
/// record length bounded. Strict (`lenient = false`): any damage is an error. Lenient: the walk
/// ends at the first unreadable record (a truncated tail, a chunk whose CRC fails) and reports
/// it in [`WalkSummary::damage`]; everything before it has been delivered. A chunk is delivered
/// only whole, after its CRC checked: a torn or damaged chunk contributes no message, so the
/// walk sees what any reader of whole records (the Python `mcap` stream reader) sees. The
/// callback's error ends the walk either way.
pub fn walk<E: From<ReadError>>(
    buf: &[u8],
    lenient: bool,
    mut on_message: impl FnMut(&RawMessage<'_>) -> Result<(), E>,
) -> Result<WalkSummary, E> {
    let mut channels: HashMap<u16, (String, String)> = HashMap::new();
    let mut summary = WalkSummary::default();
    // Driven by hand (not `read::ChunkFlattener`) to bound every record, inside chunks too:
    // without a limit a corrupt length inside a decompressed chunk makes the reader allocate
    // whatever the garbage says (an abort, not an error).
    let limit = buf.len().max(RECORD_LIMIT_BYTES);
    let mut reader = LinearReader::new_with_options(
        LinearReaderOptions::default()
            .with_record_length_limit(limit)
            .with_validate_chunk_crcs(true)
            // Checked before any record of the chunk is yielded: with the check only at the
            // chunk's end, a torn last chunk (a killed recorder) delivered the messages of its
            // readable prefix, unverified, and a cut file gave frames past what a whole-record
            // reader sees. A chunk written without a CRC (0) is still streamed.
            .with_prevalidate_chunk_crcs(true),
    );
    let mut rest = buf;
    // End of the last whole record: with chunks checked first, the point the readable part
    // ends at (what was handed to the reader may run into the torn record).
    let mut record_end = 0;
    while let Some(event) = reader.next_event() {
        let record = match event {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = need.min(rest.len());
                reader.insert(n).copy_from_slice(&rest[..n]);
                reader.notify_read(n);
                rest = &rest[n..];
                continue;
            }
            Ok(LinearReadEvent::Record { data, opcode }) => mcap::parse_record(opcode, data),
            Err(e) => Err(e),
        };
        let record = match record {
            Ok(r) => {
                record_end = buf.len() - rest.len();
                r
            }
            Err(error) if lenient => {
                summary.damage = Some(Damage {
                    bytes_read: record_end,
                    file_len: buf.len(),
                    error,
                });
                break;
            }
            Err(e) => return Err(ReadError::from(e).into()),
        };
        match record {
            Record::Channel(c) => {
                summary.topics.insert(c.topic.clone());
                channels.insert(c.id, (c.topic, c.message_encoding));
            }
            Record::Metadata(m) if m.name == METADATA_NAME => summary.metadata.extend(m.metadata),
            Record::Message { header, data } => {
                let Some((topic, encoding)) = channels.get(&header.channel_id) else {
                    if lenient {
                        summary.unknown_channel += 1;
                        continue;
                    }
                    return Err(ReadError::UnknownChannel {
                        channel_id: header.channel_id,
                        sequence: header.sequence,
                    }
                    .into());
                };
                on_message(&RawMessage {
                    topic,
                    encoding,
                    sequence: header.sequence,
                    log_time_ns: header.log_time,
                    data: &data,
                })?;
            }
            _ => {}
        }
    }
    Ok(summary)
}

/// One `/site/ledger` entry of a recording (`site::ledger`), ms.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct LedgerRow {
    /// The command's `seq`.
    pub seq: u64,
    /// Sample time, site wall clock, ns.
    pub sample_ns: i64,
    /// End of the entry (motion), site wall clock, ns.
    pub t_ns: i64,
    /// Each stage by name, ms (`None`: it did not happen).
    pub stages_ms: BTreeMap<String, Option<f64>>,
    /// Sample → end, ms.
    pub whole_ms: f64,
}

/// Every `/site/ledger` entry of an in-memory recording, in file order (empty for a recording
/// without the channel).
pub fn read_ledger_bytes(buf: &[u8]) -> Result<Vec<LedgerRow>, ReadError> {
    let mut rows = Vec::new();
    walk(buf, false, |m: &RawMessage<'_>| {
        if m.topic != TOPIC_LEDGER {
            return Ok(());
        }
        if m.encoding != "json" {
            return Err(ReadError::Encoding {
                topic: m.topic.to_string(),
                encoding: m.encoding.to_string(),
            });
        }
        let ctx = Ctx {
            topic: m.topic,
            sequence: m.sequence,
            log_time_ns: m.log_time_ns,
        };
        let r: LedgerRow = ctx.json(m.data)?;
        if !r.whole_ms.is_finite() || r.stages_ms.values().flatten().any(|v| !v.is_finite()) {
            return Err(ctx.bad("a ledger time is not finite"));
        }
        rows.push(r);
        Ok(())
    })?;
    Ok(rows)
}

/// One `/site/camera_ledger` entry of a recording (`camera::ledger`), ms.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct CameraLedgerRow {
    /// The camera.
    pub name: String,
    /// The frame's `seq`.
    pub seq: u64,
    /// Each stage by name, ms (`None`: not judgeable without the viewer's clock offset).
    pub stages_ms: BTreeMap<String, Option<f64>>,
    /// Capture → drawn on the site clock, ms (`None` without the clock offset).
    pub whole_ms: Option<f64>,
}

/// Every `/site/camera_ledger` entry of an in-memory recording, in file order (empty for a
/// recording without the channel).
pub fn read_camera_ledger_bytes(buf: &[u8]) -> Result<Vec<CameraLedgerRow>, ReadError> {
    let mut rows = Vec::new();
    walk(buf, false, |m: &RawMessage<'_>| {
        if m.topic != TOPIC_CAMERA_LEDGER {
            return Ok(());
        }
        let ctx = Ctx {
            topic: m.topic,
            sequence: m.sequence,
            log_time_ns: m.log_time_ns,
        };
        let r: CameraLedgerRow = ctx.json(m.data)?;
        if r.whole_ms.is_some_and(|w| !w.is_finite())
            || r.stages_ms.values().flatten().any(|v| !v.is_finite())
        {
            return Err(ctx.bad("a camera ledger time is not finite"));
        }
        rows.push(r);
        Ok(())
    })?;
    Ok(rows)
}

/// Parses an in-memory recording. See the module docs for what is required.
pub fn read_bytes(buf: &[u8]) -> Result<Series, ReadError> {
    let mut raw = Raw::default();
    let walked = walk(buf, false, |m: &RawMessage<'_>| {
        if DECODED_TOPICS.contains(&m.topic) && m.encoding != "json" {
            return Err(ReadError::Encoding {
                topic: m.topic.to_string(),
                encoding: m.encoding.to_string(),
            });
        }
        let ctx = Ctx {
            topic: m.topic,
            sequence: m.sequence,
            log_time_ns: m.log_time_ns,
        };
        raw.message(&ctx, m.data)
    })?;
    for topic in [TOPIC_TARGET, TOPIC_MEASURED] {
        if !walked.topics.contains(topic) {
            return Err(ReadError::MissingChannel { topic });
        }
    }
    let meta = walked.metadata;

    let t0 = raw.t_min.unwrap_or(0);
    let mut info = run_info(&meta);
    if info.filter.is_none() {
        info.filter = raw.status_filter.take();
    }
    raw.events.sort_by_key(|e| e.0);
    let success_t_s = raw
        .events
        .iter()
        .find(|(_, _, code)| SUCCESS_CODES.contains(&code.as_str()))
        .map(|(t, _, _)| rel_s(*t, t0));
    raw.status_faults.sort_by_key(|s| s.0);
    let status_fault_count = match (raw.status_faults.first(), raw.status_faults.last()) {
        (Some(a), Some(b)) => Some(b.1.saturating_sub(a.1)),
        _ => None,
    };
    Ok(Series {
        info,
        t0_ns: t0,
        target: poses(raw.target, t0),
        commanded: poses(raw.commanded, t0),
        measured: poses(raw.measured, t0),
        joint_command: joint_samples(raw.joint_command, t0),
        joint_states: joint_samples(raw.joint_states, t0),
        events: raw
            .events
            .into_iter()
            .map(|(t, kind, code)| EventSample {
                t_ns_rel: t.saturating_sub(t0),
                kind,
                code,
            })
            .collect(),
        status_fault_count,
        success_t_s,
        wrench: {
            let mut w = raw.wrench;
            w.sort_by_key(|s| s.0);
            w.into_iter()
                .map(|(t, force_n)| crate::metrics::report::WrenchSample {
                    t_s: rel_s(t, t0),
                    force_n,
                })
                .collect()
        },
    })
}

/// Reads and parses a recording file.
pub fn read_file(path: &Path) -> Result<Series, ReadError> {
    let buf = std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_bytes(&buf)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::io::Cursor;

    fn pose_json(t_ns: u64, p: [f64; 3], q: [f64; 4]) -> String {
        serde_json::json!({
            "timestamp": {"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000},
            "frame_id": "base",
            "pose": {
                "position": {"x": p[0], "y": p[1], "z": p[2]},
                "orientation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}
            }
        })
        .to_string()
    }

    /// Which channels to include in the fixture, and an optional broken message.
    pub(crate) struct Fixture {
        pub with_target: bool,
        pub bad_measured_at: Option<u32>,
    }

    /// Writes a small recording: 4 s, target every 11 ms while engaged, measured every 3.5 ms
    /// following 50 ms late, joint states, one fault event, status, metadata.
    pub(crate) fn write_fixture(f: &Fixture) -> Vec<u8> {
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .chunk_size(Some(16 * 1024))
            .profile("")
            .create(Cursor::new(Vec::new()))
            .unwrap();
        let schema = br#"{"type":"object"}"#;
        let none = BTreeMap::new();
        let sp = w
            .add_schema("foxglove.PoseInFrame", "jsonschema", schema)
            .unwrap();
        let sj = w
            .add_schema("teleop.JointState", "jsonschema", schema)
            .unwrap();
        let se = w
            .add_schema("teleop.SiteEvent", "jsonschema", schema)
            .unwrap();
        let ss = w
            .add_schema("teleop.SiteStatus", "jsonschema", schema)
            .unwrap();
        let target = if f.with_target {
            Some(w.add_channel(sp, TOPIC_TARGET, "json", &none).unwrap())
        } else {
            None
        };
        let measured = w.add_channel(sp, TOPIC_MEASURED, "json", &none).unwrap();
        let commanded = w.add_channel(sp, TOPIC_COMMANDED, "json", &none).unwrap();
        let js = w
            .add_channel(sj, TOPIC_JOINT_STATES, "json", &none)
            .unwrap();
        let ev = w.add_channel(se, TOPIC_EVENTS, "json", &none).unwrap();
        let st = w.add_channel(ss, TOPIC_STATUS, "json", &none).unwrap();
        let mut meta = BTreeMap::new();
        for (k, v) in [
            ("task", "handover"),
            ("filter", "paper"),
            ("safety", "false"),
            ("seed", "7"),
            ("config", r#"{"cycle_ms":3.5}"#),
            ("version", "0.1.0"),
        ] {
            meta.insert(k.to_string(), v.to_string());
        }
        w.write_metadata(&mcap::records::Metadata {
            name: METADATA_NAME.into(),
            metadata: meta,
        })
        .unwrap();
        let t0: u64 = 1_765_530_000_000_000_000;
        let path = |t: f64| [0.4 + 0.05 * t, 0.1 * (0.9 * t).sin(), 0.35];
        let q = [0.0, 0.0, 0.0, 1.0];
        let put = |w: &mut mcap::Writer<_>, ch: u16, seq: u32, t: u64, data: &[u8]| {
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: seq,
                    log_time: t,
                    publish_time: t,
                },
                data,
            )
            .unwrap();
        };
        for k in 0..1200u32 {
            let t = k as f64 * 0.0035;
            let tn = t0 + (t * 1e9).round() as u64;
            let data = if f.bad_measured_at == Some(k) {
                "{\"pose\": {\"position\": 1}".to_string()
            } else {
                pose_json(tn, path(t - 0.05), q)
            };
            put(&mut w, measured, k, tn, data.as_bytes());
            put(
                &mut w,
                commanded,
                k,
                tn,
                pose_json(tn, path(t), q).as_bytes(),
            );
            if k % 4 == 0 {
                let v = [0.3 * (t).sin(), 0.2, 0.0, 0.0, 0.0, 0.0];
                let j = serde_json::json!({"t_ns": tn, "seq": k, "name": ["j1","j2","j3","j4","j5","j6"],
                    "position": [0.0, 0.1, 0.2, 0.3, 0.4, 0.5], "velocity": v});
                put(&mut w, js, k, tn, j.to_string().as_bytes());
            }
        }
        if let Some(target) = target {
            for k in 0..360u32 {
                let t = 0.1 + k as f64 * 0.011;
                let tn = t0 + (t * 1e9).round() as u64;
                put(&mut w, target, k, tn, pose_json(tn, path(t), q).as_bytes());
            }
        }
        let e = serde_json::json!({"t_ns": t0 + 2_000_000_000, "kind": "fault", "code": "joint_speed",
            "message": "J1 speed exceeded", "state": "fault"});
        put(&mut w, ev, 0, t0 + 2_000_000_000, e.to_string().as_bytes());
        let s = serde_json::json!({"t_ns": t0, "state": "engaged", "filter": "paper", "speed_scale": 1.0,
            "counters": {"faults": 0}});
        put(&mut w, st, 0, t0, s.to_string().as_bytes());
        w.finish().unwrap();
        w.into_inner().into_inner()
    }

    fn fixture() -> Vec<u8> {
        write_fixture(&Fixture {
            with_target: true,
            bad_measured_at: None,
        })
    }

    #[test]
    fn reads_fixture_into_series() {
        let s = read_bytes(&fixture()).unwrap();
        assert_eq!(s.info.task.as_deref(), Some("handover"));
        assert_eq!(s.info.filter.as_deref(), Some("paper"));
        assert_eq!(s.info.safety, Some(false));
        assert_eq!(s.info.seed, Some(7));
        assert_eq!(
            s.info.config.as_ref().and_then(|c| c["cycle_ms"].as_f64()),
            Some(3.5)
        );
        assert_eq!(s.t0_ns, 1_765_530_000_000_000_000);
        assert_eq!(s.measured.len(), 1200);
        assert_eq!(s.commanded.len(), 1200);
        assert_eq!(s.target.len(), 360);
        assert_eq!(s.joint_states.len(), 300);
        assert!((s.target[0].t_s - 0.1).abs() < 1e-9);
        assert!(s.measured.windows(2).all(|w| w[1].t_s > w[0].t_s));
        assert_eq!(s.events.len(), 1);
        assert_eq!(s.events[0].code, "joint_speed");
        assert_eq!(s.status_fault_count, Some(0));
        assert!(s.success_t_s.is_none());
    }

    #[test]
    fn fixture_metrics_are_plausible() {
        let s = read_bytes(&fixture()).unwrap();
        let m =
            crate::metrics::report::compute(&s, &crate::metrics::report::RV5AS_MAX_JOINT_VEL_RAD_S);
        assert_eq!(m.task, "handover");
        assert_eq!(m.safety, Some(false));
        let lag = m.lag_ms.unwrap_or(f64::NAN);
        assert!((lag - 50.0).abs() < 1.0, "lag {lag}");
        assert!(m.rms_lagcomp_mm.unwrap_or(f64::NAN) < 0.05);
        assert!(m.rms_mm.unwrap_or(0.0) > 1.0);
        assert_eq!(m.faults, 1);
        assert_eq!(m.fault_codes, vec!["joint_speed".to_string()]);
        let frac = m.peak_joint_speed_frac.unwrap_or(f64::NAN);
        assert!(frac > 0.13 && frac < 0.14, "frac {frac}");
    }

    #[test]
    fn missing_target_channel_is_named() {
        let buf = write_fixture(&Fixture {
            with_target: false,
            bad_measured_at: None,
        });
        let err = read_bytes(&buf).unwrap_err();
        assert!(
            matches!(
                err,
                ReadError::MissingChannel {
                    topic: TOPIC_TARGET
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("/site/target"));
    }

    #[test]
    fn bad_json_names_topic_and_sequence() {
        let buf = write_fixture(&Fixture {
            with_target: true,
            bad_measured_at: Some(17),
        });
        let err = read_bytes(&buf).unwrap_err();
        match &err {
            ReadError::BadJson {
                topic, sequence, ..
            } => {
                assert_eq!(topic, TOPIC_MEASURED);
                assert_eq!(*sequence, 17);
            }
            other => panic!("unexpected {other}"),
        }
    }

    #[test]
    fn truncated_and_garbage_files_are_errors_not_panics() {
        let buf = fixture();
        for cut in [
            0,
            4,
            8,
            20,
            buf.len() / 3,
            buf.len() / 2,
            buf.len() - 9,
            buf.len() - 1,
        ] {
            assert!(read_bytes(&buf[..cut]).is_err(), "cut at {cut} accepted");
        }
        // Flipped bytes anywhere must never panic (an error or, rarely, a still-valid file).
        for i in (0..buf.len()).step_by(buf.len() / 40 + 1) {
            let mut b = buf.clone();
            b[i] ^= 0xA5;
            let _ = read_bytes(&b);
        }
        assert!(read_bytes(b"not an mcap file at all").is_err());
        let dir = tempfile::tempdir().unwrap();
        let err = read_file(&dir.path().join("absent.mcap")).unwrap_err();
        assert!(matches!(err, ReadError::Io { .. }));
    }
}
