//! `teleop-robot-site export`: recordings (docs/CONTRACT.md §9) become a LeRobot dataset for
//! imitation learning (docs/DATASETS.md).
//!
//! Owns: reading each recording leniently ([`recording`]), resampling it to `--fps` frames on
//! the site clock and cutting episodes ([`frames`], the pure core), the statistics
//! ([`stats`]), and the dataset files ([`lerobot`], the writer shell). Must never: drop a
//! frame silently (frames where the site was not engaged are written with
//! `observation.engaged = false`), write frames faster than a recording's feedback, hide what a
//! damaged file lost (each file's line says what was skipped), or write into a directory that
//! already holds files (a dataset is written whole, never merged).
//!
//! Lab only (feature `lab`): the cell-PC deploy build has no export (docs/CONTRACT.md §2).

pub mod frames;
pub mod lerobot;
pub mod recording;
pub mod stats;

use std::io::Write;
use std::path::{Path, PathBuf};

pub use frames::{FrameError, Split};
pub use lerobot::Layout;
use recording::Recording;

/// Default `--fps`.
pub const DEFAULT_FPS: u32 = 50;
/// The task text when neither `--task` nor the recording names one.
pub const DEFAULT_TASK: &str = "teleoperation";

/// `--format`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `lerobot`: LeRobot dataset v3.0.
    LeRobot,
    /// `lerobot-v2.1`: the previous layout, for trainers that still need it.
    LeRobotV21,
}

impl Format {
    /// The CLI name.
    pub fn as_str(self) -> &'static str {
        match self {
            Format::LeRobot => "lerobot",
            Format::LeRobotV21 => "lerobot-v2.1",
        }
    }

    fn layout(self) -> Layout {
        match self {
            Format::LeRobot => Layout::V30,
            Format::LeRobotV21 => Layout::V21,
        }
    }
}

impl std::str::FromStr for Format {
    type Err = ExportError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lerobot" => Ok(Format::LeRobot),
            "lerobot-v2.1" => Ok(Format::LeRobotV21),
            other => Err(ExportError::Args(format!(
                "unknown --format `{other}` (lerobot, lerobot-v2.1)"
            ))),
        }
    }
}

/// Parses `--split` (`recording`, the default, or `epochs`).
pub fn parse_split(s: &str) -> Result<Split, ExportError> {
    match s {
        "recording" => Ok(Split::Recording),
        "epochs" => Ok(Split::Epochs),
        other => Err(ExportError::Args(format!(
            "unknown --split `{other}` (recording, epochs)"
        ))),
    }
}

/// What to export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// Output format.
    pub format: Format,
    /// Output directory (created; must be empty if it exists).
    pub out: PathBuf,
    /// Frames per second.
    pub fps: u32,
    /// Task text for every episode (else each recording's metadata task).
    pub task: Option<String>,
    /// Episode cuts.
    pub split: Split,
    /// The recordings, in episode order.
    pub files: Vec<PathBuf>,
}

/// Export failures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExportError {
    /// Arguments.
    #[error("{0}")]
    Args(String),
    /// A recording could not be read at all.
    #[error("cannot read {}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A recording gives no frames (empty, too short, fps too high).
    #[error("{}: {source}{}", path.display(), skipped.as_deref().map_or(String::new(), |s| format!(" ({s})")))]
    Frames {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: FrameError,
        /// What its lenient read skipped, if anything (a damaged file can be empty because of it).
        skipped: Option<String>,
    },
    /// The output directory is not empty.
    #[error("{} already holds files: export writes a new dataset into an empty directory", .0.display())]
    OutNotEmpty(PathBuf),
    /// Writing the dataset.
    #[error("writing the dataset: {0}")]
    Write(#[from] lerobot::WriteError),
    /// The progress output.
    #[error("progress output: {0}")]
    Progress(#[source] std::io::Error),
    /// The recording reader.
    #[error("recording: {0}")]
    Mcap(#[from] crate::metrics::mcap_read::ReadError),
}

/// One recording's part of the export.
#[derive(Debug, Clone, PartialEq)]
pub struct FileReport {
    /// The file.
    pub path: PathBuf,
    /// Frames exported from it.
    pub frames: u64,
    /// Episodes made of it.
    pub episodes: u64,
    /// Frames with `observation.engaged = false`.
    pub not_engaged: u64,
    /// What was skipped (`None`: nothing).
    pub skipped: Option<String>,
    /// Its feedback rate, Hz.
    pub feedback_hz: f64,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    /// Per recording.
    pub files: Vec<FileReport>,
    /// Episodes in the dataset.
    pub episodes: u64,
    /// Frames in the dataset.
    pub frames: u64,
    /// Bytes written.
    pub bytes: u64,
    /// The dataset's data files.
    pub data_files: Vec<PathBuf>,
    /// Bytes of MCAP read.
    pub mcap_bytes: u64,
}

fn check_out_dir(out: &Path) -> Result<(), ExportError> {
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(ExportError::OutNotEmpty(out.to_owned()));
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(out).map_err(|source| {
                ExportError::Write(lerobot::WriteError::Io {
                    path: out.to_owned(),
                    source,
                })
            })
        }
        Err(source) => Err(ExportError::Write(lerobot::WriteError::Io {
            path: out.to_owned(),
            source,
        })),
    }
}

/// One recording's frames and its episodes (frame ranges with their task index).
type FileEpisodes = (Vec<frames::Frame>, Vec<(std::ops::Range<usize>, usize)>);

/// Runs the export; one line per recording (and a last one for the dataset) on `progress`.
pub fn run_export(
    opts: &ExportOptions,
    progress: &mut dyn Write,
) -> Result<ExportSummary, ExportError> {
    if opts.files.is_empty() {
        return Err(ExportError::Args("no recording given".into()));
    }
    if opts.fps == 0 {
        return Err(ExportError::Args("--fps must be at least 1".into()));
    }
    if opts.task.as_deref().is_some_and(|t| t.trim().is_empty()) {
        return Err(ExportError::Args("--task is empty".into()));
    }
    check_out_dir(&opts.out)?;
    let say =
        |p: &mut dyn Write, line: String| writeln!(p, "{line}").map_err(ExportError::Progress);
    let mut tasks: Vec<String> = Vec::new();
    // (frames, task index) per episode, frames owned per recording.
    let mut per_file: Vec<FileEpisodes> = Vec::new();
    let mut reports = Vec::new();
    let mut mcap_bytes = 0u64;
    for (i, path) in opts.files.iter().enumerate() {
        let buf = std::fs::read(path).map_err(|source| ExportError::Read {
            path: path.clone(),
            source,
        })?;
        mcap_bytes += buf.len() as u64;
        let rec = Recording::from_bytes(&buf)?;
        let skipped = (!rec.skipped.is_empty()).then(|| rec.skipped.describe());
        let fr = frames::resample(&rec, opts.fps).map_err(|source| ExportError::Frames {
            path: path.clone(),
            source,
            skipped: skipped.clone(),
        })?;
        let task = opts
            .task
            .clone()
            .or_else(|| rec.task().map(str::to_owned))
            .unwrap_or_else(|| DEFAULT_TASK.to_owned());
        let task_index = match tasks.iter().position(|t| *t == task) {
            Some(k) => k,
            None => {
                tasks.push(task.clone());
                tasks.len() - 1
            }
        };
        let ranges = frames::episodes(&fr.frames, opts.split);
        let not_engaged = fr.frames.iter().filter(|f| !f.engaged).count() as u64;
        let mut notes = Vec::new();
        if fr.gripper_unrecorded {
            notes.push("no hand output recorded: gripper 0");
        }
        if fr.wrench_unrecorded {
            notes.push("no wrench recorded: wrench 0");
        }
        say(
            progress,
            format!(
                "export [{}/{}] {}: {} frames at {} fps ({} not engaged), {} episode(s), task \
                 \"{task}\", feedback {:.1} Hz; {}{}",
                i + 1,
                opts.files.len(),
                path.display(),
                fr.frames.len(),
                opts.fps,
                not_engaged,
                ranges.len(),
                fr.feedback_hz,
                skipped.as_deref().unwrap_or("nothing skipped"),
                if notes.is_empty() {
                    String::new()
                } else {
                    format!("; {}", notes.join(", "))
                }
            ),
        )?;
        reports.push(FileReport {
            path: path.clone(),
            frames: fr.frames.len() as u64,
            episodes: ranges.len() as u64,
            not_engaged,
            skipped,
            feedback_hz: fr.feedback_hz,
        });
        per_file.push((
            fr.frames,
            ranges.into_iter().map(|r| (r, task_index)).collect(),
        ));
    }
    let episodes: Vec<lerobot::EpisodeData<'_>> = per_file
        .iter()
        .flat_map(|(frames, eps)| {
            eps.iter().map(move |(r, task_index)| lerobot::EpisodeData {
                frames: &frames[r.clone()],
                task_index: *task_index,
            })
        })
        .collect();
    let written = lerobot::write(&opts.out, opts.format.layout(), opts.fps, &tasks, &episodes)?;
    say(
        progress,
        format!(
            "export: {} dataset ({}) in {}: {} episode(s), {} frames, {} task(s), {:.1} MB",
            opts.format.as_str(),
            match opts.format.layout() {
                Layout::V30 => lerobot::V30,
                Layout::V21 => lerobot::V21,
            },
            opts.out.display(),
            written.episodes,
            written.frames,
            tasks.len(),
            written.bytes as f64 / 1e6
        ),
    )?;
    Ok(ExportSummary {
        files: reports,
        episodes: written.episodes,
        frames: written.frames,
        bytes: written.bytes,
        data_files: written.data_files,
        mcap_bytes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::{CycleSample, Record, Recorder};
    use std::collections::BTreeMap;
    use teleop_protocol::messages::Pose;

    const T0: u64 = 1_765_530_000_000_000_000;

    /// A recording written by the real recorder: `cycles` control cycles of 3.5 ms, engaged on
    /// `engaged(k)`, joint 1 moving as `sin(t)`.
    fn record(path: &Path, cycles: u64, engaged: impl Fn(u64) -> bool) {
        let mut meta = BTreeMap::new();
        meta.insert("task".to_owned(), "peg-in-hole".to_owned());
        let rec = Recorder::start(path, meta).unwrap();
        let sink = rec.sink();
        for k in 0..cycles {
            let t_s = k as f64 * 0.0035;
            let pose = Pose {
                p: [0.4 + 0.01 * t_s, 0.0, 0.5],
                q: [0.0, 1.0, 0.0, 0.0],
            };
            let q = [t_s.sin(), 0.1, 0.2, 0.3, 0.4, 0.5];
            let sample = CycleSample {
                t_ns: T0 + k * 3_500_000,
                seq: k,
                target: engaged(k).then_some(pose),
                commanded: pose,
                measured: pose,
                q_cmd_rad: q,
                qd_cmd_rad_s: [0.0; 6],
                q_meas_rad: q,
                qd_meas_rad_s: [0.0; 6],
                wrench_tool: Some([1.0, 2.0, 3.0, 0.0, 0.0, 0.0]),
                hand_out: Some(u16::from(k > cycles / 2)),
            };
            while !sink.push(Record::Cycle(sample)) {
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        }
        rec.finish().unwrap();
    }

    fn opts(dir: &Path, out: &str, files: Vec<PathBuf>) -> ExportOptions {
        ExportOptions {
            format: Format::LeRobot,
            out: dir.join(out),
            fps: 50,
            task: None,
            split: Split::Recording,
            files,
        }
    }

    fn info(dir: &Path) -> serde_json::Value {
        let text = std::fs::read_to_string(dir.join("meta/info.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    }

    #[test]
    fn writes_both_layouts_with_totals_and_a_line_per_file() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.mcap");
        let b = dir.path().join("b.mcap");
        record(&a, 2000, |k| (300..1200).contains(&k) || k >= 1500);
        record(&b, 1000, |_| true);
        let mut progress = Vec::new();
        let mut o = opts(dir.path(), "v30", vec![a.clone(), b.clone()]);
        o.split = Split::Epochs;
        let s = run_export(&o, &mut progress).unwrap();
        let text = String::from_utf8(progress).unwrap();
        assert_eq!(text.lines().count(), 3, "{text}");
        assert!(
            text.contains("export [1/2]") && text.contains("export [2/2]"),
            "{text}"
        );
        assert!(text.contains("nothing skipped"), "{text}");
        // a: 1999 cycles × 3.5 ms = 6.9965 s → 350 frames, two epochs; b: 175 frames, one.
        assert_eq!(s.files[0].frames, 350);
        assert_eq!(s.files[0].episodes, 2);
        assert_eq!(s.files[1].frames, 175);
        assert!(s.files[0].not_engaged > 0);
        assert_eq!((s.episodes, s.frames), (3, 525));
        let i = info(&o.out);
        assert_eq!(i["codebase_version"], "v3.0");
        assert_eq!(i["total_frames"], 525);
        assert_eq!(i["total_episodes"], 3);
        assert_eq!(i["total_tasks"], 1);
        assert!(i["video_path"].is_null());
        for f in [
            "data/chunk-000/file-000.parquet",
            "meta/episodes/chunk-000/file-000.parquet",
            "meta/tasks.parquet",
            "meta/stats.json",
        ] {
            assert!(o.out.join(f).is_file(), "{f}");
        }
        let mut o = opts(dir.path(), "v21", vec![a, b]);
        o.format = Format::LeRobotV21;
        o.task = Some("insert the peg".into());
        run_export(&o, &mut Vec::new()).unwrap();
        let i = info(&o.out);
        assert_eq!(i["codebase_version"], "v2.1");
        assert_eq!(i["total_chunks"], 1);
        for f in [
            "data/chunk-000/episode_000000.parquet",
            "data/chunk-000/episode_000001.parquet",
            "meta/episodes.jsonl",
            "meta/tasks.jsonl",
            "meta/episodes_stats.jsonl",
        ] {
            assert!(o.out.join(f).is_file(), "{f}");
        }
        let tasks = std::fs::read_to_string(o.out.join("meta/tasks.jsonl")).unwrap();
        assert_eq!(tasks.trim(), r#"{"task":"insert the peg","task_index":0}"#);
    }

    #[test]
    fn gripper_wrench_and_engaged_come_from_what_the_recorder_wrote() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        // Hand output closed from cycle 501 (see `record`), engaged on cycles 200..800.
        record(&path, 1000, |k| (200..800).contains(&k));
        let rec = Recording::from_bytes(&std::fs::read(&path).unwrap()).unwrap();
        assert!(rec.skipped.is_empty(), "{:?}", rec.skipped);
        assert_eq!(rec.task(), Some("peg-in-hole"));
        let f = frames::resample(&rec, 50).unwrap();
        assert!(!f.gripper_unrecorded && !f.wrench_unrecorded);
        for fr in &f.frames {
            let cycle = (fr.t_ns - T0) / 3_500_000;
            assert_eq!(
                fr.state[13],
                f32::from(u8::from(cycle > 500)),
                "cycle {cycle}"
            );
            assert_eq!(fr.engaged, (200..800).contains(&cycle), "cycle {cycle}");
            assert_eq!(fr.wrench, [1.0, 2.0, 3.0, 0.0, 0.0, 0.0]);
            let q = ((cycle as f64) * 0.0035).sin() as f32;
            assert_eq!(fr.action[0], q, "cycle {cycle}");
        }
    }

    #[test]
    fn truncated_or_damaged_files_export_what_is_readable_and_say_what_was_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let full = dir.path().join("full.mcap");
        record(&full, 6000, |_| true);
        let bytes = std::fs::read(&full).unwrap();
        let whole = run_export(&opts(dir.path(), "whole", vec![full]), &mut Vec::new()).unwrap();
        assert_eq!(whole.frames, 1050);

        let cut = dir.path().join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
        let mut progress = Vec::new();
        let s = run_export(&opts(dir.path(), "cut", vec![cut]), &mut progress).unwrap();
        let text = String::from_utf8(progress).unwrap();
        assert!(text.contains("skipped: unreadable after byte"), "{text}");
        assert!(s.files[0].skipped.is_some());
        assert!(s.frames > 100 && s.frames < whole.frames, "{}", s.frames);

        // A flipped byte inside a chunk: its CRC fails, the chunks before it are kept.
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let chunk = &summary.chunk_indexes[summary.chunk_indexes.len() / 2];
        let at = usize::try_from(chunk.chunk_start_offset + chunk.chunk_length / 2).unwrap();
        let mut bad = bytes.clone();
        bad[at] ^= 0x5A;
        let flipped = dir.path().join("flipped.mcap");
        std::fs::write(&flipped, &bad).unwrap();
        let mut progress = Vec::new();
        let s = run_export(&opts(dir.path(), "flipped", vec![flipped]), &mut progress).unwrap();
        let text = String::from_utf8(progress).unwrap();
        assert!(text.contains("skipped"), "{text}");
        assert!(s.frames > 100 && s.frames < whole.frames, "{}", s.frames);
    }

    /// A chunk counts only whole and CRC-checked: a file cut (or damaged) inside a chunk gives
    /// exactly the samples of the chunks before it, as a reader of whole records sees it (the
    /// Python checker). Reading into the torn chunk gave frames past that reader's data, whose
    /// held command then differed from the checker's by a cycle or more.
    #[test]
    fn a_torn_or_damaged_chunk_contributes_no_sample() {
        let dir = tempfile::tempdir().unwrap();
        let full = dir.path().join("full.mcap");
        record(&full, 6000, |_| true);
        let bytes = std::fs::read(&full).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let chunks = &summary.chunk_indexes;
        assert!(chunks.len() >= 4, "{} chunks", chunks.len());
        let (start, len) = {
            let c = &chunks[chunks.len() / 2];
            (c.chunk_start_offset, c.chunk_length)
        };
        let start_at = usize::try_from(start).unwrap();
        // The file ending right before the chunk: the whole chunks before it, nothing torn.
        let before = Recording::from_bytes(&bytes[..start_at]).unwrap();
        let n = before.joint_states.len();
        assert!(n > 100 && n < 6000, "{n}");
        let at = |f: u64| usize::try_from(start + len * f / 10).unwrap();
        let mut flipped = bytes.clone();
        flipped[at(5)] ^= 0x5A;
        for (what, buf) in [
            ("cut at 30%", &bytes[..at(3)]),
            ("cut at 90%", &bytes[..at(9)]),
            ("flipped byte", &flipped[..]),
        ] {
            let r = Recording::from_bytes(buf).unwrap();
            let span = |v: &[(u64, [f64; 6])]| (v.len(), v.last().map(|s| s.0));
            assert_eq!(span(&r.joint_states), span(&before.joint_states), "{what}");
            assert_eq!(r.joint_states, before.joint_states, "{what}");
            assert_eq!(r.joint_command, before.joint_command, "{what}");
            assert_eq!(r.measured, before.measured, "{what}");
            // Said where the readable part ends: the start of the torn chunk.
            let (read, file_len, _) = r.skipped.tail.clone().unwrap();
            assert_eq!((read, file_len), (start_at, buf.len()), "{what}");
        }
    }

    #[test]
    fn empty_recordings_fast_fps_and_used_directories_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.mcap");
        record(&empty, 0, |_| true);
        let e = run_export(
            &opts(dir.path(), "o1", vec![empty.clone()]),
            &mut Vec::new(),
        )
        .unwrap_err();
        assert!(
            matches!(
                e,
                ExportError::Frames {
                    source: FrameError::NoData { .. },
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("empty.mcap"), "{e}");
        assert!(e.to_string().contains("nothing to export"), "{e}");
        let zero = dir.path().join("zero.mcap");
        std::fs::write(&zero, b"").unwrap();
        let e = run_export(&opts(dir.path(), "o2", vec![zero]), &mut Vec::new()).unwrap_err();
        assert!(
            e.to_string().contains("unreadable after byte 0 of 0"),
            "{e}"
        );

        let ok = dir.path().join("ok.mcap");
        record(&ok, 500, |_| true);
        let mut o = opts(dir.path(), "o3", vec![ok.clone()]);
        o.fps = 300;
        let e = run_export(&o, &mut Vec::new()).unwrap_err();
        assert!(e.to_string().contains("feedback rate"), "{e}");
        // A used directory is refused, and nothing is written into it.
        let used = dir.path().join("used");
        std::fs::create_dir_all(&used).unwrap();
        std::fs::write(used.join("keep.txt"), b"x").unwrap();
        let e = run_export(&opts(dir.path(), "used", vec![ok]), &mut Vec::new()).unwrap_err();
        assert!(matches!(e, ExportError::OutNotEmpty(_)), "{e}");
        assert_eq!(std::fs::read_dir(&used).unwrap().count(), 1);
        assert!("lerobot-v2.1".parse::<Format>().is_ok());
        assert!("lerobot-v3".parse::<Format>().is_err());
        assert!(parse_split("episodes").is_err());
    }
}
