//! MCAP recorder (docs/CONTRACT.md §9): the channels `metrics` reads, JSON messages with JSON
//! schemas, poses in the `foxglove.PoseInFrame` shape, `/tf` (one transform per URDF link from the
//! measured joints, plus the target and commanded frames) at the feedback rate and the latched
//! `/robot_description` at the start, so Foxglove shows the arm in 3D. Topics, schemas and
//! message bytes come from `teleop_viz` (its one channel table and encoders), the same the live
//! Foxglove view serves. Chunked with indexes and a summary, so Foxglove can seek.
//!
//! The control thread hands fixed-size [`CycleSample`]s to a bounded queue (no allocation, no
//! blocking; when the queue is full the sample is dropped and counted); a named writer thread
//! serialises them and finishes a chunk (and flushes the file) every [`FLUSH_EVERY`], so a killed
//! process leaves a file readable up to the last chunk and loses at most about that much time
//! (tests/tests/site/recorder_kill.rs measures it).
//!
//! Owns: the queue and its bounds — [`QUEUE_CAPACITY`] slots, of which JSON records (whose bytes
//! an outside sender controls) may take at most [`JSON_MAX_ENTRIES`] and [`JSON_BUDGET_BYTES`]
//! of heap in all, so a flood can neither grow memory nor crowd out the control cycles; every
//! drop is counted ([`RecordSink::dropped`], `SiteStatus.counters.recorder_dropped`).
//! Must never: block a producer, allocate on the control thread's push, or hold more queued JSON
//! bytes than the budget.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_queue::ArrayQueue;
use teleop_protocol::messages::{JOINT_NAMES, Pose};
use teleop_viz::camera::{CameraModel, CameraTopics};
use teleop_viz::channels::{ALL, MESSAGE_ENCODING, SCHEMA_ENCODING, Topic};
use teleop_viz::{TfTree, derive};

/// Samples the queue holds before dropping (about 7 s of cycles at 286 Hz plus headroom).
pub const QUEUE_CAPACITY: usize = 4096;
/// Heap bytes queued JSON records may hold in all (their `Vec` capacities); a record that
/// would pass it is dropped and counted.
pub const JSON_BUDGET_BYTES: usize = 16 << 20;
/// Queue slots JSON records may take; the rest stay free for the control cycles.
pub const JSON_MAX_ENTRIES: usize = QUEUE_CAPACITY / 2;
/// Longest time between finished chunks: the recording a SIGKILL can lose. A quarter second keeps
/// the loss well under the 1 s budget even when the writer thread is scheduled late, at the cost
/// of about 4 chunks (and their message indexes, a few hundred bytes each) per second.
pub const FLUSH_EVERY: Duration = Duration::from_millis(250);

/// Recorder failures.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordError {
    /// The file could not be created.
    #[error("cannot create recording {path}: {source}")]
    Create {
        /// The path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The MCAP writer failed.
    #[error("MCAP write failed: {0}")]
    Mcap(#[from] mcap::McapError),
    /// The writer thread could not be spawned.
    #[error("cannot start the recorder thread: {0}")]
    Thread(std::io::Error),
    /// The robot description has no transform tree.
    #[error("robot description: {0}")]
    Urdf(#[from] teleop_viz::derive::TfError),
}

/// What a recording carries besides the cycles: the robot, the `/tf` rate and the cameras.
#[derive(Debug, Clone)]
pub struct RecordOptions {
    /// URDF text: recorded once on `/robot_description`, and the `/tf` tree.
    pub urdf: String,
    /// Shortest site-clock time between two `/tf` messages, ns (the feedback period; the
    /// cycles between are not repeated on `/tf`).
    pub tf_period_ns: u64,
    /// The cameras, in the site's camera order: each gets `/camera/{name}` and its latched
    /// `/camera/{name}/calibration`, and its frame on `/tf` (at most [`MAX_RECORDED_CAMERAS`]).
    pub cameras: Vec<(CameraTopics, CameraModel)>,
}

/// Cameras one recording carries at most.
pub const MAX_RECORDED_CAMERAS: usize = 8;
/// Heap bytes queued access units may hold in all: about 20 s of one default camera. When video
/// outruns the disk, a camera's access units are skipped up to its next IDR (counted in
/// [`RecordSink::video_skipped`]) and the camera is asked for one; the JSON budget and the
/// control cycles' slots are untouched.
pub const VIDEO_BUDGET_BYTES: usize = 4 << 20;
/// Queue slots access units may take.
pub const VIDEO_MAX_ENTRIES: usize = QUEUE_CAPACITY / 8;

impl Default for RecordOptions {
    /// The embedded RV-5AS at the default feedback rate (100 Hz).
    fn default() -> Self {
        Self {
            urdf: crate::kinematics::RV5AS_URDF.to_owned(),
            tf_period_ns: 10_000_000,
            cameras: Vec::new(),
        }
    }
}

/// One control cycle, as the control thread saw it. Plain data: pushing it never allocates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleSample {
    /// Site wall-clock time of the cycle, ns since the Unix epoch.
    pub t_ns: u64,
    /// Cycle counter.
    pub seq: u64,
    /// Operator target `anchor ∘ delta` (base frame), while engaged.
    pub target: Option<Pose>,
    /// Filtered pose sent (FK of the joint command).
    pub commanded: Pose,
    /// Measured pose (FK of encoder feedback).
    pub measured: Pose,
    /// Joint command sent, rad, and its per-cycle velocity, rad/s.
    pub q_cmd_rad: [f64; 6],
    /// Commanded joint velocity, rad/s.
    pub qd_cmd_rad_s: [f64; 6],
    /// Measured joints, rad.
    pub q_meas_rad: [f64; 6],
    /// Measured joint velocity, rad/s.
    pub qd_meas_rad_s: [f64; 6],
    /// Wrench in the tool frame (N, N·m), if a sample arrived this cycle.
    pub wrench_tool: Option<[f64; 6]>,
    /// The hand-output bits sent with this cycle's command (the gripper; bit 0 = closed), or
    /// `None` when no command was sent or it carried no hand value (no gripper command since
    /// the seed: the driver keeps the outputs as read back at the handshake). Recorded as
    /// `hand_out` on `/site/joint_command`.
    pub hand_out: Option<u16>,
}

/// Topics carried as pre-encoded JSON from the async side.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum JsonTopic {
    /// `/operator/cmd`: every `DeltaCommand` received (raw payload).
    OperatorCmd,
    /// `/site/rejects`: why a received command was rejected.
    Rejects,
    /// `/site/status`.
    Status,
    /// `/site/events`.
    Events,
    /// `/site/ledger`: one latency-ledger entry per command (`site::ledger`).
    Ledger,
    /// `/site/camera_ledger`: one camera draw report judged on the site clock.
    CameraLedger,
}

impl JsonTopic {
    /// Its channel.
    pub fn topic(self) -> Topic {
        match self {
            JsonTopic::OperatorCmd => Topic::OperatorCmd,
            JsonTopic::Rejects => Topic::Rejects,
            JsonTopic::Status => Topic::Status,
            JsonTopic::Events => Topic::Events,
            JsonTopic::Ledger => Topic::Ledger,
            JsonTopic::CameraLedger => Topic::CameraLedger,
        }
    }
}

/// One item for the writer.
// Boxing the large variant would allocate on the control thread every cycle; the queue's slots
// are fixed-size anyway, so the size difference costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug)]
pub enum Record {
    /// A control cycle.
    Cycle(CycleSample),
    /// A JSON message on a topic.
    Json {
        /// Topic.
        topic: JsonTopic,
        /// Site wall-clock time, ns since the Unix epoch.
        log_time_ns: u64,
        /// The JSON bytes.
        data: Vec<u8>,
    },
    /// One camera access unit (written as `foxglove.CompressedVideo`).
    Video {
        /// The camera's index in [`RecordOptions::cameras`].
        camera: u16,
        /// Capture time, site wall clock, ns since the Unix epoch.
        t_capture_ns: u64,
        /// The camera's frame number.
        seq: u64,
        /// An IDR.
        keyframe: bool,
        /// The Annex B access unit.
        data: Vec<u8>,
    },
}

/// What [`RecordSink::push_video`] did with an access unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VideoPush {
    /// Queued.
    Queued,
    /// Skipped: the camera is waiting for its next IDR after an earlier drop.
    Skipped,
    /// Dropped for lack of room: the camera should send an IDR soon.
    Dropped,
}

/// Producer side, cheap to clone.
#[derive(Debug, Clone)]
pub struct RecordSink {
    queue: Arc<ArrayQueue<Record>>,
    dropped: Arc<AtomicU64>,
    json: Arc<JsonBudget>,
    video: Arc<VideoGate>,
}

/// The access units' own budget and each camera's "skip to the next IDR" flag.
#[derive(Debug)]
struct VideoGate {
    budget: JsonBudget,
    waiting_idr: [AtomicBool; MAX_RECORDED_CAMERAS],
    skipped: AtomicU64,
}

/// What queued JSON records hold, against their bounds.
#[derive(Debug)]
struct JsonBudget {
    bytes: AtomicUsize,
    entries: AtomicUsize,
    max_bytes: usize,
    max_entries: usize,
}

impl JsonBudget {
    fn new(max_bytes: usize, max_entries: usize) -> Self {
        Self {
            bytes: AtomicUsize::new(0),
            entries: AtomicUsize::new(0),
            max_bytes,
            max_entries,
        }
    }

    /// Reserves room for one record of `bytes`; false (nothing reserved) if it does not fit.
    fn reserve(&self, bytes: usize) -> bool {
        let before = self.bytes.fetch_add(bytes, Ordering::AcqRel);
        if before.saturating_add(bytes) > self.max_bytes {
            self.bytes.fetch_sub(bytes, Ordering::AcqRel);
            return false;
        }
        if self.entries.fetch_add(1, Ordering::AcqRel) >= self.max_entries {
            self.entries.fetch_sub(1, Ordering::AcqRel);
            self.bytes.fetch_sub(bytes, Ordering::AcqRel);
            return false;
        }
        true
    }

    fn release(&self, bytes: usize) {
        self.bytes.fetch_sub(bytes, Ordering::AcqRel);
        self.entries.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Record {
    /// Heap bytes the record holds while queued (0 for a cycle sample).
    fn heap_bytes(&self) -> Option<usize> {
        match self {
            Record::Cycle(_) => None,
            Record::Json { data, .. } => Some(data.capacity()),
            Record::Video { .. } => None,
        }
    }
}

impl RecordSink {
    fn with_bounds(capacity: usize, json_max_bytes: usize, json_max_entries: usize) -> Self {
        Self {
            queue: Arc::new(ArrayQueue::new(capacity)),
            dropped: Arc::new(AtomicU64::new(0)),
            json: Arc::new(JsonBudget::new(json_max_bytes, json_max_entries)),
            video: Arc::new(VideoGate {
                budget: JsonBudget::new(VIDEO_BUDGET_BYTES, VIDEO_MAX_ENTRIES),
                waiting_idr: Default::default(),
                skipped: AtomicU64::new(0),
            }),
        }
    }

    /// Queues a copy of camera `camera`'s access unit; never blocks. After a drop the camera's
    /// access units are skipped up to its next IDR, so the recording never holds a stream that
    /// cannot be decoded; every skipped or dropped one is counted ([`RecordSink::video_skipped`]).
    pub fn push_video(
        &self,
        camera: usize,
        t_capture_ns: u64,
        seq: u64,
        keyframe: bool,
        au: &[u8],
    ) -> VideoPush {
        let Some(waiting) = self.video.waiting_idr.get(camera) else {
            return VideoPush::Skipped;
        };
        if waiting.load(Ordering::Acquire) {
            if !keyframe {
                self.video.skipped.fetch_add(1, Ordering::Relaxed);
                return VideoPush::Skipped;
            }
            waiting.store(false, Ordering::Release);
        }
        let dropped = || {
            waiting.store(true, Ordering::Release);
            self.video.skipped.fetch_add(1, Ordering::Relaxed);
            VideoPush::Dropped
        };
        if !self.video.budget.reserve(au.len()) {
            return dropped();
        }
        let r = Record::Video {
            camera: camera as u16,
            t_capture_ns,
            seq,
            keyframe,
            data: au.to_vec(),
        };
        match self.queue.push(r) {
            Ok(()) => VideoPush::Queued,
            Err(_) => {
                self.video.budget.release(au.len());
                dropped()
            }
        }
    }

    /// Access units skipped or dropped (the video budget was spent, or waiting for an IDR).
    pub fn video_skipped(&self) -> u64 {
        self.video.skipped.load(Ordering::Relaxed)
    }

    /// Queues a record; never blocks. Returns false (and counts) when the queue is full or a
    /// JSON record does not fit the JSON bounds.
    pub fn push(&self, r: Record) -> bool {
        let json_bytes = r.heap_bytes();
        if let Some(n) = json_bytes {
            if !self.json.reserve(n) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                return false;
            }
        }
        match self.queue.push(r) {
            Ok(()) => true,
            Err(_) => {
                if let Some(n) = json_bytes {
                    self.json.release(n);
                }
                self.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Queues a JSON message (see [`RecordSink::push`]).
    pub fn push_json(&self, topic: JsonTopic, log_time_ns: u64, data: Vec<u8>) -> bool {
        self.push(Record::Json {
            topic,
            log_time_ns,
            data,
        })
    }

    /// Queues a copy of `bytes` as a JSON message, copying only if it fits the JSON bounds (a
    /// flood that has spent the budget costs no copy at all).
    pub fn push_json_copy(&self, topic: JsonTopic, log_time_ns: u64, bytes: &[u8]) -> bool {
        if !self.json.reserve(bytes.len()) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        let data = bytes.to_vec();
        // `to_vec` allocates exactly `len`; account for what it really holds.
        let extra = data.capacity() - bytes.len();
        self.json.bytes.fetch_add(extra, Ordering::AcqRel);
        match self.queue.push(Record::Json {
            topic,
            log_time_ns,
            data,
        }) {
            Ok(()) => true,
            Err(r) => {
                if let Some(n) = r.heap_bytes() {
                    self.json.release(n);
                }
                self.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Takes the oldest record (the writer's side), releasing its JSON budget.
    fn pop(&self) -> Option<Record> {
        let r = self.queue.pop()?;
        if let Some(n) = r.heap_bytes() {
            self.json.release(n);
        }
        if let Record::Video { data, .. } = &r {
            self.video.budget.release(data.len());
        }
        Some(r)
    }

    /// Records dropped because the queue was full or the JSON budget was spent.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Heap bytes queued JSON records hold now.
    pub fn queued_json_bytes(&self) -> usize {
        self.json.bytes.load(Ordering::Acquire)
    }
}

/// A running recorder. Dropping it without [`Recorder::finish`] still finishes the file.
#[derive(Debug)]
pub struct Recorder {
    sink: RecordSink,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<u64, RecordError>>>,
    path: PathBuf,
}

impl Recorder {
    /// Creates `path` and starts the writer thread. `metadata` becomes the `teleop` metadata
    /// record (task, filter, configuration, software version). The robot is the embedded
    /// RV-5AS ([`RecordOptions::default`]).
    pub fn start(path: &Path, metadata: BTreeMap<String, String>) -> Result<Self, RecordError> {
        Self::start_with(path, metadata, RecordOptions::default())
    }

    /// [`Recorder::start`] with the robot description and `/tf` rate of `options`.
    pub fn start_with(
        path: &Path,
        metadata: BTreeMap<String, String>,
        options: RecordOptions,
    ) -> Result<Self, RecordError> {
        let tree = TfTree::from_urdf(&options.urdf)?;
        let file = File::create(path).map_err(|source| RecordError::Create {
            path: path.to_owned(),
            source,
        })?;
        let mut writer = Channels::open(BufWriter::new(file), metadata, tree, &options)?;
        let sink = RecordSink::with_bounds(QUEUE_CAPACITY, JSON_BUDGET_BYTES, JSON_MAX_ENTRIES);
        let stop = Arc::new(AtomicBool::new(false));
        let (q, s) = (sink.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || writer.run(&q, &s))
            .map_err(RecordError::Thread)?;
        Ok(Self {
            sink,
            stop,
            thread: Some(thread),
            path: path.to_owned(),
        })
    }

    /// The producer handle.
    pub fn sink(&self) -> RecordSink {
        self.sink.clone()
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Drains the queue, writes the summary and closes the file; returns messages written.
    pub fn finish(mut self) -> Result<u64, RecordError> {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> Result<u64, RecordError> {
        self.stop.store(true, Ordering::Release);
        match self.thread.take() {
            Some(t) => t.join().unwrap_or(Ok(0)),
            None => Ok(0),
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Err(e) = self.stop_and_join() {
            tracing::error!(
                "recording {} did not finish cleanly: {e}",
                self.path.display()
            );
        }
    }
}

/// The MCAP writer with its channel ids.
struct Channels<W: Write + std::io::Seek> {
    w: mcap::Writer<W>,
    ids: BTreeMap<Topic, u16>,
    seq: u32,
    written: u64,
    tree: TfTree,
    tf_period_ns: u64,
    last_tf_ns: Option<u64>,
    /// The robot description, until it is written at the first message's time (a log time of
    /// 0 would stretch Foxglove's timeline back to 1970).
    description: Option<Vec<u8>>,
    /// Per camera: the video and calibration channel ids, the frame id, the model.
    cameras: Vec<CameraChannels>,
    /// The cameras' calibrations and `/tf` frames are written with the first message.
    cameras_pending: bool,
}

struct CameraChannels {
    video: u16,
    calibration: u16,
    topics: CameraTopics,
    model: CameraModel,
}

impl<W: Write + std::io::Seek> Channels<W> {
    fn open(
        inner: W,
        metadata: BTreeMap<String, String>,
        tree: TfTree,
        options: &RecordOptions,
    ) -> Result<Self, RecordError> {
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .profile("")
            .library(concat!("teleop-robot-site ", env!("CARGO_PKG_VERSION")))
            .create(inner)?;
        let mut ids = BTreeMap::new();
        let mut schema_ids: BTreeMap<&str, u16> = BTreeMap::new();
        let none = BTreeMap::new();
        for c in &ALL {
            let schema = match schema_ids.get(c.schema_name) {
                Some(&id) => id,
                None => {
                    let id = w.add_schema(c.schema_name, SCHEMA_ENCODING, c.schema)?;
                    schema_ids.insert(c.schema_name, id);
                    id
                }
            };
            ids.insert(
                c.topic,
                w.add_channel(schema, c.name, MESSAGE_ENCODING, &none)?,
            );
        }
        let mut cameras = Vec::new();
        for (topics, model) in options.cameras.iter().take(MAX_RECORDED_CAMERAS) {
            let mut schema_of =
                |name: &'static str, schema: &'static [u8]| match schema_ids.get(name) {
                    Some(&id) => Ok::<u16, RecordError>(id),
                    None => {
                        let id = w.add_schema(name, SCHEMA_ENCODING, schema)?;
                        schema_ids.insert(name, id);
                        Ok(id)
                    }
                };
            let vs = schema_of(
                teleop_viz::camera::VIDEO_SCHEMA_NAME,
                teleop_viz::camera::COMPRESSED_VIDEO,
            )?;
            let cs = schema_of(
                teleop_viz::camera::CALIBRATION_SCHEMA_NAME,
                teleop_viz::camera::CAMERA_CALIBRATION,
            )?;
            cameras.push(CameraChannels {
                video: w.add_channel(vs, &topics.video, MESSAGE_ENCODING, &none)?,
                calibration: w.add_channel(cs, &topics.calibration, MESSAGE_ENCODING, &none)?,
                topics: topics.clone(),
                model: model.clone(),
            });
        }
        w.write_metadata(&mcap::records::Metadata {
            name: "teleop".into(),
            metadata,
        })?;
        Ok(Self {
            w,
            ids,
            seq: 0,
            written: 0,
            tree,
            tf_period_ns: options.tf_period_ns,
            last_tf_ns: None,
            description: Some(derive::robot_description(&options.urdf)),
            cameras_pending: !cameras.is_empty(),
            cameras,
        })
    }

    /// The cameras' latched calibrations and their fixed frames on `/tf`, at `t_ns`.
    fn put_cameras(&mut self, t_ns: u64) -> Result<(), RecordError> {
        self.cameras_pending = false;
        let mut calibrations = Vec::new();
        for c in &self.cameras {
            if let Some(j) =
                teleop_viz::camera::camera_calibration(t_ns, &c.topics.frame_id, &c.model)
            {
                calibrations.push((c.calibration, j));
            }
        }
        for (id, j) in calibrations {
            self.put_to(id, t_ns, &j)?;
        }
        let frames = teleop_viz::camera::camera_frames(
            t_ns,
            self.cameras
                .iter()
                .map(|c| (c.topics.frame_id.as_str(), &c.model)),
        );
        self.put_now(Topic::Tf, t_ns, &frames)
    }

    fn put_to(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), RecordError> {
        self.seq = self.seq.wrapping_add(1);
        self.w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.seq,
                log_time: t_ns,
                publish_time: t_ns,
            },
            data,
        )?;
        self.written += 1;
        Ok(())
    }

    fn put(&mut self, topic: Topic, t_ns: u64, data: &[u8]) -> Result<(), RecordError> {
        // Latched: once, at the start (Foxglove's URDF layer loads it by topic).
        self.latched_first(t_ns)?;
        self.put_now(topic, t_ns, data)
    }

    /// The latched records (robot description, camera calibrations and frames), once, at the
    /// first message's time.
    fn latched_first(&mut self, t_ns: u64) -> Result<(), RecordError> {
        if let Some(d) = self.description.take() {
            self.put_now(Topic::RobotDescription, t_ns, &d)?;
        }
        if self.cameras_pending {
            self.put_cameras(t_ns)?;
        }
        Ok(())
    }

    fn put_now(&mut self, topic: Topic, t_ns: u64, data: &[u8]) -> Result<(), RecordError> {
        let Some(&channel_id) = self.ids.get(&topic) else {
            return Ok(());
        };
        self.put_to(channel_id, t_ns, data)
    }

    fn write(&mut self, r: Record) -> Result<(), RecordError> {
        match r {
            Record::Json {
                topic,
                log_time_ns,
                data,
            } => self.put(topic.topic(), log_time_ns, &data),
            Record::Video {
                camera,
                t_capture_ns,
                seq,
                keyframe,
                data,
            } => {
                let Some(c) = self.cameras.get(usize::from(camera)) else {
                    return Ok(());
                };
                let (id, frame_id) = (c.video, c.topics.frame_id.clone());
                self.latched_first(t_capture_ns)?;
                let j = teleop_viz::camera::compressed_video(
                    t_capture_ns,
                    &frame_id,
                    seq,
                    keyframe,
                    &data,
                );
                self.put_to(id, t_capture_ns, &j)
            }
            Record::Cycle(c) => {
                let t = c.t_ns;
                if let Some(target) = &c.target {
                    self.put(Topic::Target, t, &pose_in_frame(t, target))?;
                }
                self.put(Topic::Commanded, t, &pose_in_frame(t, &c.commanded))?;
                self.put(Topic::Measured, t, &pose_in_frame(t, &c.measured))?;
                let js = |q: &[f64; 6], qd: &[f64; 6]| {
                    derive::joint_state(t, c.seq, &JOINT_NAMES, q, qd)
                };
                let cmd = derive::joint_command(
                    t,
                    c.seq,
                    &JOINT_NAMES,
                    &c.q_cmd_rad,
                    &c.qd_cmd_rad_s,
                    c.hand_out,
                );
                self.put(Topic::JointCommand, t, &cmd)?;
                self.put(Topic::JointStates, t, &js(&c.q_meas_rad, &c.qd_meas_rad_s))?;
                if let Some(w) = c.wrench_tool {
                    self.put(Topic::Wrench, t, &derive::wrench(t, &w))?;
                }
                let due = self
                    .last_tf_ns
                    .is_none_or(|last| t.saturating_sub(last) >= self.tf_period_ns);
                if due {
                    self.last_tf_ns = Some(t);
                    let tf = self.tree.frame_transforms(
                        t,
                        &JOINT_NAMES,
                        &c.q_meas_rad,
                        c.target.as_ref(),
                        Some(&c.commanded),
                    );
                    self.put(Topic::Tf, t, &tf)?;
                }
                Ok(())
            }
        }
    }

    fn run(&mut self, q: &RecordSink, stop: &AtomicBool) -> Result<u64, RecordError> {
        let mut last_flush = Instant::now();
        loop {
            let stopping = stop.load(Ordering::Acquire);
            let mut any = false;
            while let Some(r) = q.pop() {
                self.write(r)?;
                any = true;
            }
            if stopping {
                self.w.finish()?;
                return Ok(self.written);
            }
            if last_flush.elapsed() >= FLUSH_EVERY {
                self.w.flush()?;
                last_flush = Instant::now();
            }
            if !any {
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
}

/// A pose as `foxglove.PoseInFrame` JSON in the `base` frame (`teleop_viz::derive`).
pub fn pose_in_frame(t_ns: u64, p: &Pose) -> Vec<u8> {
    derive::pose_in_frame(t_ns, p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: u64) -> CycleSample {
        let pose = Pose {
            p: [0.5, 0.0, 0.8 + i as f64 * 1e-4],
            q: [0.0, 1.0, 0.0, 0.0],
        };
        CycleSample {
            t_ns: 1_700_000_000_000_000_000 + i * 3_500_000,
            seq: i,
            target: (i % 2 == 0).then_some(pose),
            commanded: pose,
            measured: pose,
            q_cmd_rad: [0.0; 6],
            qd_cmd_rad_s: [0.0; 6],
            q_meas_rad: [0.1; 6],
            qd_meas_rad_s: [0.0; 6],
            wrench_tool: Some([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]),
            hand_out: Some(u16::from(i >= 50)),
        }
    }

    #[test]
    fn writes_every_channel_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        let mut meta = BTreeMap::new();
        meta.insert("task".to_owned(), "peg-in-hole".to_owned());
        let rec = Recorder::start(&path, meta).unwrap();
        let sink = rec.sink();
        for i in 0..100 {
            assert!(sink.push(Record::Cycle(sample(i))));
        }
        sink.push(Record::Json {
            topic: JsonTopic::Status,
            log_time_ns: 5,
            data: br#"{"state":"idle"}"#.to_vec(),
        });
        let n = rec.finish().unwrap();
        // 100 cycles × (commanded, measured, 2 joint channels, wrench) + 50 targets + 1 status
        // + the robot description + /tf at ≥ 10 ms: every third 3.5 ms cycle (34).
        assert_eq!(n, 100 * 5 + 50 + 1 + 1 + 34);
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let topics: std::collections::BTreeSet<_> =
            summary.channels.values().map(|c| c.topic.clone()).collect();
        assert_eq!(topics.len(), teleop_viz::channels::ALL.len());
        let mut counts: BTreeMap<String, usize> = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            if m.channel.topic == "/site/measured" {
                assert_eq!(v["frame_id"], "base");
                assert!(v["pose"]["orientation"]["w"].is_number());
            }
            *counts.entry(m.channel.topic.clone()).or_default() += 1;
        }
        assert_eq!(counts["/site/target"], 50);
        assert_eq!(counts["/site/joint_states"], 100);
        assert_eq!(counts["/tf"], 34);
        assert_eq!(counts["/robot_description"], 1);
    }

    #[test]
    fn chunks_reach_the_file_without_finish() {
        // What a SIGKILL leaves behind: the file as it is while the recorder still runs.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.mcap");
        let rec = Recorder::start(&path, BTreeMap::new()).unwrap();
        let sink = rec.sink();
        for i in 0..10 {
            assert!(sink.push(Record::Cycle(sample(i))));
        }
        let readable = |bytes: &[u8]| {
            mcap::MessageStream::new(bytes)
                .map(|s| s.take_while(Result::is_ok).count())
                .unwrap_or(0)
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        let mut n = 0;
        while n < 60 && Instant::now() < deadline {
            std::thread::sleep(FLUSH_EVERY / 2);
            n = readable(&std::fs::read(&path).unwrap());
        }
        // 10 cycles × (commanded, measured, 2 joint channels, wrench) + 5 targets + the robot
        // description + 4 /tf (cycles 0, 3, 6, 9).
        assert_eq!(n, 60, "messages readable before finish");
        rec.finish().unwrap();
    }

    #[test]
    fn full_queue_drops_and_counts() {
        let sink = RecordSink::with_bounds(2, 1 << 20, 2);
        assert!(sink.push(Record::Cycle(sample(0))));
        assert!(sink.push(Record::Cycle(sample(1))));
        assert!(!sink.push(Record::Cycle(sample(2))));
        assert_eq!(sink.dropped(), 1);
    }

    fn json(bytes: usize) -> Record {
        Record::Json {
            topic: JsonTopic::OperatorCmd,
            log_time_ns: 1,
            data: vec![b'x'; bytes],
        }
    }

    #[test]
    fn json_bytes_are_bounded_drops_counted_and_cycles_keep_their_slots() {
        // 60 KiB payloads against a 1 MiB budget: 17 fit, every further one is dropped.
        let sink = RecordSink::with_bounds(64, 1 << 20, 32);
        let mut kept = 0;
        for _ in 0..100 {
            kept += usize::from(sink.push(json(60 << 10)));
            assert!(sink.queued_json_bytes() <= 1 << 20);
        }
        assert_eq!(kept, (1 << 20) / (60 << 10));
        assert_eq!(sink.dropped(), 100 - kept as u64);
        // Small JSON until the entry bound, then drops; cycle samples still get their slots.
        while sink.push(json(8)) {}
        assert!(sink.queue.len() <= 32);
        for i in 0..32 {
            assert!(sink.push(Record::Cycle(sample(i))), "cycle {i} crowded out");
        }
        // Draining gives the budget back.
        while sink.pop().is_some() {}
        assert_eq!(sink.queued_json_bytes(), 0);
        assert!(sink.push(json(60 << 10)));
        // A single record above the whole budget never fits.
        assert!(!sink.push(json(2 << 20)));
    }

    #[test]
    fn copies_only_within_the_budget() {
        let sink = RecordSink::with_bounds(64, 200 << 10, 32);
        let payload = vec![b'x'; 60 << 10];
        let kept = (0..10)
            .filter(|_| sink.push_json_copy(JsonTopic::OperatorCmd, 1, &payload))
            .count();
        assert_eq!(kept, 3);
        assert_eq!(sink.dropped(), 7);
        assert_eq!(sink.queued_json_bytes(), 3 * (60 << 10));
        while sink.pop().is_some() {}
        assert_eq!(sink.queued_json_bytes(), 0);
    }

    #[test]
    fn a_full_queue_returns_the_json_budget() {
        let sink = RecordSink::with_bounds(1, 1 << 20, 8);
        assert!(sink.push(Record::Cycle(sample(0))));
        assert!(!sink.push(json(1000)));
        assert_eq!(sink.queued_json_bytes(), 0);
        assert_eq!(sink.dropped(), 1);
    }
}
