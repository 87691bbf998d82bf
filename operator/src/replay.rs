//! Recording and replay of raw VR input.
//!
//! - **CSV** (the recording format, see `docs/REPLAY.md`): a header line
//!   `t_s,px,py,pz,qx,qy,qz,qw,engaged,gripper`, then one row per sample — time (s), the virtual
//!   end-effector copy's position (m) and orientation quaternion in the robot base frame, the
//!   clutch (`1`/`0`, `true`/`false` accepted) and the gripper trigger (0 open … 1 closed).
//!   Blank lines and lines starting with `#` are skipped. Floats are written in Rust's shortest
//!   round-trip form, so a recording replays bit for bit at its own instants.
//! - **MCAP** (our site recordings, docs/CONTRACT.md §9): the pose from `/site/target`
//!   (`foxglove.PoseInFrame` JSON, the operator's commanded EE pose), the clutch and gripper from
//!   `/operator/cmd` (`DeltaCommand`; without that channel the replay is engaged with the gripper
//!   open). The time line is the MCAP `log_time` (the recorder's clock) of each message.
//!
//! A [`Replay`] is a [`VrSource`]: `sample(t_s)` with `t_s` measured from the first row,
//! interpolating between rows (linear position, shortest-path slerp orientation) and taking
//! `engaged`/`gripper` from the previous row; before the first row it returns the first, after
//! the last it holds the last. Bad files give a typed [`ReplayError`] (with the line number for
//! CSV), never a panic.

use std::io::{self, BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde::Deserialize;
use teleop_protocol::messages::DeltaCommand;
use teleop_protocol::pose::interpolate;

use crate::tasks::{TimedVrSample, VrSample, VrSource};

/// The CSV header line (without the newline).
pub const CSV_HEADER: &str = "t_s,px,py,pz,qx,qy,qz,qw,engaged,gripper";
/// Column names, in order.
const COLUMNS: [&str; 10] = [
    "t_s", "px", "py", "pz", "qx", "qy", "qz", "qw", "engaged", "gripper",
];
/// A quaternion whose norm is further than this from 1 is rejected (not silently normalised).
const QUAT_NORM_TOL: f64 = 1e-3;
/// MCAP file magic.
const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";
/// The MCAP topic carrying the commanded EE pose.
pub const TARGET_TOPIC: &str = "/site/target";
/// The MCAP topic carrying the operator's commands (clutch, gripper).
pub const CMD_TOPIC: &str = "/operator/cmd";

/// Why a recording could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: io::Error,
    },
    /// Reading a recording from a stream failed.
    #[error("cannot read the recording: {0}")]
    Read(#[source] io::Error),
    /// Writing a recording failed.
    #[error("cannot write the recording: {0}")]
    Write(#[source] io::Error),
    /// A CSV line is malformed (1-based line number; the header is line 1).
    #[error("line {line}: {message}")]
    Csv {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The MCAP container is malformed.
    #[error("malformed MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    /// An MCAP message's payload is malformed.
    #[error("MCAP {topic} message #{index} (log time {log_time_ns} ns): {message}")]
    McapMessage {
        /// Channel topic.
        topic: String,
        /// 0-based index among that topic's messages.
        index: usize,
        /// The message's log time, ns.
        log_time_ns: u64,
        /// What is wrong.
        message: String,
    },
    /// The recording holds no samples.
    #[error("the recording holds no samples")]
    Empty,
}

fn row_line(t_s: f64, s: &VrSample) -> String {
    let p = s.pose.translation.vector;
    let q = s.pose.rotation.coords; // (i, j, k, w)
    format!(
        "{},{},{},{},{},{},{},{},{},{}\n",
        t_s,
        p.x,
        p.y,
        p.z,
        q.x,
        q.y,
        q.z,
        q.w,
        u8::from(s.engaged),
        s.gripper
    )
}

/// Writes `samples` as a CSV recording (header included).
pub fn write_csv<W: Write>(mut w: W, samples: &[TimedVrSample]) -> Result<(), ReplayError> {
    writeln!(w, "{CSV_HEADER}").map_err(ReplayError::Write)?;
    for s in samples {
        w.write_all(row_line(s.t_s, &s.sample).as_bytes())
            .map_err(ReplayError::Write)?;
    }
    w.flush().map_err(ReplayError::Write)
}

/// Streaming CSV recorder for live input: writes the header on creation, one row per
/// [`CsvRecorder::record`].
#[derive(Debug)]
pub struct CsvRecorder<W: Write> {
    w: W,
}

impl<W: Write> CsvRecorder<W> {
    /// Starts a recording on `w` (wrap files in a `BufWriter`).
    pub fn new(mut w: W) -> Result<Self, ReplayError> {
        writeln!(w, "{CSV_HEADER}").map_err(ReplayError::Write)?;
        Ok(Self { w })
    }

    /// Appends one sample taken at `t_s`.
    pub fn record(&mut self, t_s: f64, sample: &VrSample) -> Result<(), ReplayError> {
        self.w
            .write_all(row_line(t_s, sample).as_bytes())
            .map_err(ReplayError::Write)
    }

    /// Flushes and returns the writer.
    pub fn finish(mut self) -> Result<W, ReplayError> {
        self.w.flush().map_err(ReplayError::Write)?;
        Ok(self.w)
    }
}

/// A recorded VR input stream, replayable with the same interface as a synthetic task.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    /// Rows with `t_s` relative to the first row, strictly increasing.
    rows: Vec<TimedVrSample>,
}

fn csv_err(line: usize, message: impl Into<String>) -> ReplayError {
    ReplayError::Csv {
        line,
        message: message.into(),
    }
}

fn parse_f64(line: usize, name: &str, field: &str) -> Result<f64, ReplayError> {
    let v: f64 = field
        .parse()
        .map_err(|_| csv_err(line, format!("{name}: cannot parse {field:?} as a number")))?;
    if !v.is_finite() {
        return Err(csv_err(line, format!("{name}: {field} is not finite")));
    }
    Ok(v)
}

/// Builds a unit quaternion from `[x, y, z, w]`, rejecting non-unit input.
fn unit_quat(q: [f64; 4]) -> Result<UnitQuaternion<f64>, String> {
    let raw = Quaternion::new(q[3], q[0], q[1], q[2]);
    let n = raw.norm();
    if !n.is_finite() || (n - 1.0).abs() > QUAT_NORM_TOL {
        return Err(format!(
            "quaternion ({}, {}, {}, {}) is not unit (norm {n})",
            q[0], q[1], q[2], q[3]
        ));
    }
    Ok(UnitQuaternion::from_quaternion(raw))
}

fn parse_row(line: usize, text: &str) -> Result<TimedVrSample, ReplayError> {
    let fields: Vec<&str> = text.split(',').map(str::trim).collect();
    if fields.len() != COLUMNS.len() {
        return Err(csv_err(
            line,
            format!(
                "expected {} fields ({CSV_HEADER}), found {}",
                COLUMNS.len(),
                fields.len()
            ),
        ));
    }
    let mut v = [0.0; 8];
    for (i, slot) in v.iter_mut().enumerate() {
        *slot = parse_f64(line, COLUMNS[i], fields[i])?;
    }
    let engaged = match fields[8] {
        "1" | "true" | "TRUE" | "True" => true,
        "0" | "false" | "FALSE" | "False" => false,
        other => {
            return Err(csv_err(
                line,
                format!("engaged: expected 0, 1, true or false, found {other:?}"),
            ));
        }
    };
    let gripper = parse_f64(line, "gripper", fields[9])?;
    if !(0.0..=1.0).contains(&gripper) {
        return Err(csv_err(line, format!("gripper {gripper} outside [0, 1]")));
    }
    let q = unit_quat([v[4], v[5], v[6], v[7]]).map_err(|m| csv_err(line, m))?;
    Ok(TimedVrSample {
        t_s: v[0],
        sample: VrSample {
            pose: Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), q),
            engaged,
            gripper,
        },
    })
}

fn header_matches(text: &str) -> bool {
    let text = text.trim_start_matches('\u{feff}');
    let names: Vec<&str> = text.split(',').map(str::trim).collect();
    names == COLUMNS
}

/// `foxglove.PoseInFrame` (only the fields we need; others ignored).
#[derive(Deserialize)]
struct PoseInFrame {
    #[serde(default)]
    frame_id: Option<String>,
    pose: FoxglovePose,
}

#[derive(Deserialize)]
struct FoxglovePose {
    position: Xyz,
    orientation: Xyzw,
}

#[derive(Deserialize)]
struct Xyz {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Deserialize)]
struct Xyzw {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

impl Replay {
    /// Reads a CSV recording.
    pub fn from_csv_reader<R: Read>(r: R) -> Result<Self, ReplayError> {
        let mut rows: Vec<TimedVrSample> = Vec::new();
        let mut header_seen = false;
        for (i, line) in BufReader::new(r).lines().enumerate() {
            let n = i + 1;
            let line = line.map_err(|e| match e.kind() {
                io::ErrorKind::InvalidData => csv_err(n, "not UTF-8 text"),
                _ => ReplayError::Read(e),
            })?;
            let text = line.trim();
            if text.is_empty() || text.starts_with('#') {
                continue;
            }
            if !header_seen {
                if !header_matches(text) {
                    return Err(csv_err(n, format!("expected the header {CSV_HEADER:?}")));
                }
                header_seen = true;
                continue;
            }
            let row = parse_row(n, text)?;
            if let Some(prev) = rows.last()
                && row.t_s <= prev.t_s
            {
                return Err(csv_err(
                    n,
                    format!("t_s must increase: {} after {}", row.t_s, prev.t_s),
                ));
            }
            rows.push(row);
        }
        Self::from_rows(rows)
    }

    /// Reads a recording from memory: MCAP if it starts with the MCAP magic, CSV otherwise.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ReplayError> {
        if bytes.starts_with(MCAP_MAGIC) {
            Self::from_mcap_bytes(bytes)
        } else {
            Self::from_csv_reader(bytes)
        }
    }

    /// Reads a recording file (MCAP or CSV, told apart by the MCAP magic bytes).
    pub fn from_path(path: impl AsRef<Path>) -> Result<Self, ReplayError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| ReplayError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_bytes(&bytes)
    }

    /// Reads an MCAP recording: poses from `/site/target`, clutch and gripper from
    /// `/operator/cmd` (undecodable commands are skipped: the recorder keeps rejected ones too).
    pub fn from_mcap_bytes(bytes: &[u8]) -> Result<Self, ReplayError> {
        let mut targets: Vec<(u64, Isometry3<f64>)> = Vec::new();
        // (log time, engaged, gripper if present)
        let mut cmds: Vec<(u64, bool, Option<f64>)> = Vec::new();
        let mut any_cmd_channel = false;
        for msg in mcap::MessageStream::new(bytes)? {
            let msg = msg?;
            match msg.channel.topic.as_str() {
                TARGET_TOPIC => {
                    let index = targets.len();
                    let bad = |message: String| ReplayError::McapMessage {
                        topic: TARGET_TOPIC.to_owned(),
                        index,
                        log_time_ns: msg.log_time,
                        message,
                    };
                    let pif: PoseInFrame =
                        serde_json::from_slice(&msg.data).map_err(|e| bad(e.to_string()))?;
                    if let Some(f) = pif.frame_id.as_deref()
                        && !(f.is_empty() || f == "base")
                    {
                        return Err(bad(format!("frame_id {f:?} is not \"base\"")));
                    }
                    let (p, o) = (pif.pose.position, pif.pose.orientation);
                    if ![p.x, p.y, p.z].iter().all(|v| v.is_finite()) {
                        return Err(bad("position is not finite".to_owned()));
                    }
                    let q = unit_quat([o.x, o.y, o.z, o.w]).map_err(bad)?;
                    targets.push((
                        msg.log_time,
                        Isometry3::from_parts(Translation3::new(p.x, p.y, p.z), q),
                    ));
                }
                CMD_TOPIC => {
                    any_cmd_channel = true;
                    if let Ok(c) = serde_json::from_slice::<DeltaCommand>(&msg.data) {
                        let g = c.gripper.filter(|g| (0.0..=1.0).contains(g));
                        cmds.push((msg.log_time, c.engaged, g));
                    }
                }
                _ => {}
            }
        }
        if targets.is_empty() {
            return Err(ReplayError::Empty);
        }
        // Chunks need not be in time order; a stable sort keeps file order for equal times.
        targets.sort_by_key(|(t, _)| *t);
        cmds.sort_by_key(|(t, _, _)| *t);
        let t0_ns = targets[0].0;
        let mut rows: Vec<TimedVrSample> = Vec::with_capacity(targets.len());
        let (mut ci, mut engaged, mut gripper) = (0, !any_cmd_channel, 0.0);
        for (t_ns, pose) in targets {
            while ci < cmds.len() && cmds[ci].0 <= t_ns {
                engaged = cmds[ci].1;
                if let Some(g) = cmds[ci].2 {
                    gripper = g;
                }
                ci += 1;
            }
            let row = TimedVrSample {
                t_s: (t_ns - t0_ns) as f64 * 1e-9,
                sample: VrSample {
                    pose,
                    engaged,
                    gripper,
                },
            };
            // Equal log times: the later message wins.
            match rows.last_mut() {
                Some(last) if last.t_s >= row.t_s => *last = row,
                _ => rows.push(row),
            }
        }
        Self::from_rows(rows)
    }

    /// Wraps rows with strictly increasing times; times become relative to the first row.
    fn from_rows(mut rows: Vec<TimedVrSample>) -> Result<Self, ReplayError> {
        let Some(first) = rows.first() else {
            return Err(ReplayError::Empty);
        };
        let t0 = first.t_s;
        if t0 != 0.0 {
            for r in &mut rows {
                r.t_s -= t0;
            }
        }
        Ok(Self { rows })
    }

    /// The rows (times relative to the first row).
    pub fn rows(&self) -> &[TimedVrSample] {
        &self.rows
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// Whether there are no rows (never true for a successfully read recording).
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }
}

impl VrSource for Replay {
    fn duration_s(&self) -> f64 {
        self.rows.last().map_or(0.0, |r| r.t_s)
    }

    fn sample(&self, t_s: f64) -> VrSample {
        let Some(first) = self.rows.first() else {
            return VrSample {
                pose: Isometry3::identity(),
                engaged: false,
                gripper: 0.0,
            };
        };
        // Before the first row (or NaN): the first row.
        let i = self.rows.partition_point(|r| r.t_s <= t_s);
        let Some(prev) = i.checked_sub(1).and_then(|k| self.rows.get(k)) else {
            return first.sample;
        };
        // At or after the last row: hold it.
        let Some(next) = self.rows.get(i) else {
            return prev.sample;
        };
        let s = (t_s - prev.t_s) / (next.t_s - prev.t_s);
        if s <= 0.0 {
            return prev.sample;
        }
        VrSample {
            pose: interpolate(&prev.sample.pose, &next.sample.pose, s),
            ..prev.sample
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_tolerates_bom_and_spaces() {
        assert!(header_matches(
            "\u{feff}t_s, px,py,pz,qx,qy,qz,qw,engaged,gripper"
        ));
        assert!(!header_matches("t_s,px,py,pz,qx,qy,qz,qw,engaged"));
    }

    #[test]
    fn crlf_and_comments_are_accepted() {
        let csv = "# recorded by hand\r\nt_s,px,py,pz,qx,qy,qz,qw,engaged,gripper\r\n\
                   0,0.5,0,0.3,0,0,0,1,1,0\r\n0.5,0.5,0,0.3,0,0,0,1,0,0.5\r\n";
        let r = Replay::from_csv_reader(csv.as_bytes()).unwrap();
        assert_eq!(r.len(), 2);
        assert!(!r.sample(0.6).engaged);
    }

    #[test]
    fn slightly_denormalised_quaternions_are_renormalised() {
        let q = unit_quat([0.0, 0.0, 0.0, 1.0005]).unwrap();
        assert!((q.norm() - 1.0).abs() < 1e-15);
        assert!(unit_quat([0.0, 0.0, 0.0, 1.1]).is_err());
        assert!(unit_quat([f64::NAN, 0.0, 0.0, 1.0]).is_err());
    }
}
