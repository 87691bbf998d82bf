//! The Zenoh shell of the operator's cameras and the hub every viewer hangs off.
//!
//! [`CameraService::start`] subscribes `teleop/{cell}/site/camera/*`. Each sample goes through
//! [`CameraHub::on_sample`]: refused and counted by [`super::ingest::parse_sample`] (bad name,
//! no or bad attachment, larger than `max_frame_bytes`, never copied then), stamped with the
//! operator's wall clock (`t_received_ns`), judged by its camera's [`super::ingest::Stream`],
//! then, when forwardable, built once into the viewers' WebSocket message and offered to each
//! viewer's bounded queue and to the JPEG path. Keyframe wishes (a `seq` gap, a new viewer, a
//! viewer that fell behind, the JPEG path starting) pass the per-camera rate limit and are
//! queued to a task that asks `…/camera/{name}/keyframe` with a Zenoh `get`. Draw reports are
//! queued to a task that publishes them on `teleop/{cell}/operator/{op}/camera_drawn`. The
//! site's `site/config` is asked (until it answers, then now and then) for the camera names.
//!
//! Owns: the subscriber, the keyframe, draw-report and config tasks, the hub's state.
//! Must never: block or await in the Zenoh callback (every hand-off is a `try_send` or a short
//! lock), panic on a sample, or keep anything unbounded (cameras, viewers, queues are capped).

use std::collections::{BTreeMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

use serde_json::Value;
use teleop_protocol::camera::{CameraAttachment, CameraDrawn, CameraName, KeyframeReply};
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{CellId, Keys, OperatorId};
use tokio::sync::{Notify, mpsc};
use tokio::task::JoinHandle;
use tokio_tungstenite::tungstenite::Bytes;
use zenoh::Session;
use zenoh::bytes::Encoding;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::sample::{Sample, SampleKind};

use super::CameraSettings;
use super::clock::PageClock;
use super::ingest::{self, Ingest, Refusal, StreamStats};
use super::ros::{JpegStats, RosCameras};
use super::viewer::{FrameMsg, SentLog, ViewerQueue, ViewerStats};
use super::wire::{FrameHeader, frame_message};
use crate::rosbridge::{Bridge, HeaderStyle};

/// Browser viewers at most, over every camera.
pub const MAX_VIEWERS: usize = 16;
/// Control messages queued per viewer (oldest dropped).
pub const CONTROL_QUEUE: usize = 32;
/// Frames a viewer's sent log remembers for its draw reports.
pub const SENT_LOG: usize = 128;
/// Keyframe wishes and draw reports waiting for their tasks at most.
const TASK_QUEUE: usize = 256;
/// Timeout of a keyframe query.
const KEYFRAME_TIMEOUT: Duration = Duration::from_secs(1);

/// Why the camera side could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CameraError {
    /// A Zenoh declaration failed.
    #[error("cameras: zenoh: {context}: {cause}")]
    Zenoh {
        /// What we were doing.
        context: &'static str,
        /// Zenoh's message.
        cause: String,
    },
    /// A camera thread could not be spawned.
    #[error("cameras: cannot spawn the {name} thread: {source}")]
    Thread {
        /// The thread's name.
        name: String,
        /// The cause.
        source: std::io::Error,
    },
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// ns on a monotonic clock of this process (the rate limits run on it).
pub(crate) fn mono_ns() -> u64 {
    static ORIGIN: OnceLock<Instant> = OnceLock::new();
    let o = ORIGIN.get_or_init(Instant::now);
    u64::try_from(o.elapsed().as_nanos()).unwrap_or(u64::MAX)
}

/// ms since the Unix epoch, operator wall clock, as the page's clock messages carry it.
pub(crate) fn wall_ms() -> f64 {
    unix_now_ns() as f64 / 1e6
}

/// A message for a viewer's socket other than a frame.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Control {
    /// Send as is.
    Text(String),
    /// A clock reply, stamped `t2_ms` by the writer just before it is sent.
    ClockReply {
        /// Exchange id.
        id: u64,
        /// The page's stamp.
        t0_ms: f64,
        /// Arrival, operator clock.
        t1_ms: f64,
    },
}

/// What one viewer's socket shares with the hub.
#[derive(Debug)]
pub(crate) struct ViewerState {
    pub(crate) queue: ViewerQueue,
    pub(crate) control: VecDeque<Control>,
    pub(crate) clock: PageClock,
    pub(crate) sent: SentLog,
    /// Messages from the page refused (malformed, unsynced or unknown draw reports, binary).
    pub(crate) refused: u64,
    /// Draw reports accepted.
    pub(crate) drawn: u64,
    /// Keyframes the page asked for.
    pub(crate) keyframe_wishes: u64,
}

/// One viewer: its state and the writer's wake-up.
#[derive(Debug)]
pub(crate) struct Viewer {
    pub(crate) id: u64,
    pub(crate) camera: CameraName,
    pub(crate) state: Mutex<ViewerState>,
    pub(crate) wake: Notify,
}

impl Viewer {
    pub(crate) fn state(&self) -> MutexGuard<'_, ViewerState> {
        lock(&self.state)
    }

    pub(crate) fn push_control(&self, c: Control) {
        {
            let mut s = self.state();
            if s.control.len() >= CONTROL_QUEUE {
                s.control.pop_front();
            }
            s.control.push_back(c);
        }
        self.wake.notify_one();
    }
}

/// A camera as the page's selector lists it (`GET /cameras`).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct CameraInfo {
    /// Name.
    pub name: String,
    /// Listed in the site's `site/config`.
    pub configured: bool,
    /// Width of the newest frame, px (absent before the first).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub width: Option<u32>,
    /// Height of the newest frame, px.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub height: Option<u32>,
    /// Codec string of the newest frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub codec_string: Option<String>,
}

/// One viewer in [`CameraStats`].
#[derive(Debug, Clone, PartialEq)]
pub struct ViewerSnapshot {
    /// Viewer number.
    pub id: u64,
    /// Its camera.
    pub camera: String,
    /// Queue counters.
    pub stats: ViewerStats,
    /// Frames queued now.
    pub queued_frames: usize,
    /// Bytes queued now.
    pub queued_bytes: usize,
    /// Clock exchanges completed.
    pub clock_exchanges: u64,
    /// The page's clock offset (operator − page), ms, once known.
    pub offset_ms: Option<f64>,
    /// Page messages refused.
    pub refused: u64,
    /// Draw reports accepted.
    pub drawn: u64,
    /// Keyframes the page asked for (its decoder fell behind or failed).
    pub keyframe_wishes: u64,
}

/// Counters of the operator's camera side.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraStats {
    /// Samples refused, by [`Refusal::code`].
    pub refused: BTreeMap<String, u64>,
    /// Per camera.
    pub streams: BTreeMap<String, StreamStats>,
    /// The viewers connected now.
    pub viewers: Vec<ViewerSnapshot>,
    /// Viewers refused (over [`MAX_VIEWERS`]).
    pub viewers_refused: u64,
    /// Keyframe queries sent.
    pub keyframe_queries: u64,
    /// Answered `accepted: true`.
    pub keyframe_accepted: u64,
    /// Answered `accepted: false` (rate-limited at the site, or no such camera).
    pub keyframe_refused: u64,
    /// Unanswered, failed, or answered with something else.
    pub keyframe_unanswered: u64,
    /// Wishes lost because the query task's queue was full.
    pub keyframe_queue_full: u64,
    /// Draw reports published on Zenoh.
    pub drawn_published: u64,
    /// Draw reports that could not be queued or published.
    pub drawn_failed: u64,
    /// The JPEG path's counters, when rosbridge runs.
    pub jpeg: Option<JpegStats>,
}

#[derive(Debug, Default)]
struct HubState {
    ingest: Ingest,
    viewers: BTreeMap<u64, Arc<Viewer>>,
    next_viewer: u64,
    configured: Vec<CameraName>,
    refused: BTreeMap<&'static str, u64>,
    viewers_refused: u64,
    log_at_ns: u64,
}

#[derive(Debug, Default)]
struct Counters {
    keyframe_queries: AtomicU64,
    keyframe_accepted: AtomicU64,
    keyframe_refused: AtomicU64,
    keyframe_unanswered: AtomicU64,
    keyframe_queue_full: AtomicU64,
    drawn_published: AtomicU64,
    drawn_failed: AtomicU64,
}

/// Something more fed each forwardable frame (the operator's Foxglove view). Called outside
/// the hub's lock, on the Zenoh callback: it must not block. Returns whether it needs an IDR now
/// (e.g. a viewer of its own just subscribed).
pub trait FrameSink: Send + Sync {
    /// One frame of `name`, decodable from the last IDR on; `au` is the access unit.
    fn on_frame(&self, name: &CameraName, a: &CameraAttachment, au: &Bytes) -> bool;
}

struct Inner {
    settings: CameraSettings,
    state: Mutex<HubState>,
    keyframes: mpsc::Sender<CameraName>,
    drawn: mpsc::Sender<CameraDrawn>,
    counters: Counters,
    ros: OnceLock<RosCameras>,
    sinks: Mutex<Vec<Arc<dyn FrameSink>>>,
}

/// The hub: what the Zenoh subscriber feeds and the viewers' sockets read. Cheap to clone.
#[derive(Clone)]
pub struct CameraHub {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for CameraHub {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraHub")
            .field("settings", &self.inner.settings)
            .finish()
    }
}

/// The receiving ends of a hub's task queues (what [`CameraService`] drains into Zenoh).
#[derive(Debug)]
pub struct HubQueues {
    /// Cameras to ask a keyframe of.
    pub keyframes: mpsc::Receiver<CameraName>,
    /// Draw reports to publish.
    pub drawn: mpsc::Receiver<CameraDrawn>,
}

impl CameraHub {
    /// A hub with `settings`; its queues are drained by the caller ([`CameraService`] does it
    /// into Zenoh; a test may read them).
    pub fn new(settings: CameraSettings) -> (Self, HubQueues) {
        let (ktx, krx) = mpsc::channel(TASK_QUEUE);
        let (dtx, drx) = mpsc::channel(TASK_QUEUE);
        let hub = Self {
            inner: Arc::new(Inner {
                settings,
                state: Mutex::new(HubState::default()),
                keyframes: ktx,
                drawn: dtx,
                counters: Counters::default(),
                ros: OnceLock::new(),
                sinks: Mutex::new(Vec::new()),
            }),
        };
        (
            hub,
            HubQueues {
                keyframes: krx,
                drawn: drx,
            },
        )
    }

    /// The settings.
    pub fn settings(&self) -> &CameraSettings {
        &self.inner.settings
    }

    fn state(&self) -> MutexGuard<'_, HubState> {
        lock(&self.inner.state)
    }

    fn refuse(&self, st: &mut HubState, r: &Refusal) {
        let n = st.refused.entry(r.code()).or_default();
        *n += 1;
        let now = mono_ns();
        if now.saturating_sub(st.log_at_ns) >= 1_000_000_000 || st.log_at_ns == 0 {
            st.log_at_ns = now;
            tracing::warn!(code = r.code(), error = %r, count = *n, "camera sample refused");
        }
    }

    fn send_keyframe_wish(&self, name: &CameraName) {
        if self.inner.keyframes.try_send(name.clone()).is_err() {
            self.inner
                .counters
                .keyframe_queue_full
                .fetch_add(1, Ordering::Relaxed);
        }
    }

    /// One sample of a camera key. `name` is the key's camera ([`ingest::name_from_key`]),
    /// `payload_bytes` its size, `payload` gives its bytes (called only for a sample that is
    /// forwarded), `t_received_ns` the operator's wall clock on arrival.
    pub fn on_sample<'a>(
        &self,
        name: Result<CameraName, String>,
        payload_bytes: usize,
        payload: impl FnOnce() -> std::borrow::Cow<'a, [u8]>,
        attachment: Option<&[u8]>,
        t_received_ns: u64,
    ) {
        let settings = &self.inner.settings;
        let now = mono_ns();
        let parsed =
            ingest::parse_sample(name, payload_bytes, attachment, settings.max_frame_bytes);
        let mut st = self.state();
        let (name, a) = match parsed {
            Ok(x) => x,
            Err(r) => return self.refuse(&mut st, &r),
        };
        let stream = match st.ingest.stream_mut(&name) {
            Ok(s) => s,
            Err(r) => return self.refuse(&mut st, &r),
        };
        let d = stream.on_frame(&a, t_received_ns, now, settings.keyframe_interval_ns);
        let mut wish = d.request_keyframe;
        let mut frame = None;
        if d.forward {
            let au = payload();
            let bytes = Bytes::from(frame_message(&header(&a, t_received_ns), &au));
            let au_bytes = bytes.slice(bytes.len() - au.len()..);
            let msg = Arc::new(FrameMsg {
                seq: a.seq,
                keyframe: a.keyframe,
                t_received_ns,
                bytes,
            });
            let mut viewer_wish = false;
            for v in st.viewers.values().filter(|v| v.camera == name) {
                let p = v.state().queue.push(msg.clone());
                if p.queued {
                    v.wake.notify_one();
                }
                viewer_wish |= p.want_keyframe;
            }
            if viewer_wish {
                let s = st.ingest.seen_mut(&name);
                wish |= s.is_some_and(|s| s.want_keyframe(now, settings.keyframe_interval_ns));
            }
            frame = Some((au_bytes, msg));
        }
        drop(st);
        if wish {
            self.send_keyframe_wish(&name);
        }
        if let Some((au, msg)) = frame {
            // Their wishes go through the limit like any other (want_keyframe queues the query).
            if let Some(ros) = self.inner.ros.get() {
                if ros.on_frame(&name, &a, au.clone(), msg.t_received_ns) {
                    self.want_keyframe(&name);
                }
            }
            let sinks = lock(&self.inner.sinks).clone();
            for s in sinks {
                if s.on_frame(&name, &a, &au) {
                    self.want_keyframe(&name);
                }
            }
        }
    }

    /// Feeds `sink` every forwardable frame from now on.
    pub fn add_sink(&self, sink: Arc<dyn FrameSink>) {
        lock(&self.inner.sinks).push(sink);
    }

    /// Someone needs an IDR of `name`: asks the site now if the camera's rate limit allows
    /// (else on a later frame). Returns whether a query was queued now. A camera not seen yet
    /// is not asked (its first frame, if not an IDR, asks by itself).
    pub fn want_keyframe(&self, name: &CameraName) -> bool {
        let now = mono_ns();
        let interval = self.inner.settings.keyframe_interval_ns;
        let ask = {
            let mut st = self.state();
            st.ingest
                .seen_mut(name)
                .is_some_and(|s| s.want_keyframe(now, interval))
        };
        if ask {
            self.send_keyframe_wish(name);
        }
        ask
    }

    /// Registers a viewer of `name`; `None` when [`MAX_VIEWERS`] are connected.
    pub(crate) fn register_viewer(&self, name: &CameraName) -> Option<Arc<Viewer>> {
        let s = &self.inner.settings;
        let mut st = self.state();
        if st.viewers.len() >= MAX_VIEWERS {
            st.viewers_refused += 1;
            return None;
        }
        let id = st.next_viewer;
        st.next_viewer += 1;
        let v = Arc::new(Viewer {
            id,
            camera: name.clone(),
            state: Mutex::new(ViewerState {
                queue: ViewerQueue::new(s.viewer_queue_frames, s.viewer_queue_bytes),
                control: VecDeque::new(),
                clock: PageClock::default(),
                sent: SentLog::new(SENT_LOG),
                refused: 0,
                drawn: 0,
                keyframe_wishes: 0,
            }),
            wake: Notify::new(),
        });
        st.viewers.insert(id, v.clone());
        Some(v)
    }

    /// Forgets viewer `id` (its socket closed).
    pub(crate) fn unregister_viewer(&self, id: u64) {
        self.state().viewers.remove(&id);
    }

    /// Queues a draw report for Zenoh; `false` when the queue is full (counted).
    pub(crate) fn publish_drawn(&self, d: CameraDrawn) -> bool {
        let ok = self.inner.drawn.try_send(d).is_ok();
        if !ok {
            self.inner
                .counters
                .drawn_failed
                .fetch_add(1, Ordering::Relaxed);
        }
        ok
    }

    /// Sets the camera names the site's `site/config` lists.
    pub fn set_configured(&self, names: Vec<CameraName>) {
        self.state().configured = names;
    }

    /// Every camera known: configured by the site, or seen.
    pub fn cameras(&self) -> Vec<CameraInfo> {
        let st = self.state();
        let mut out: BTreeMap<String, CameraInfo> = st
            .configured
            .iter()
            .map(|n| {
                (
                    n.to_string(),
                    CameraInfo {
                        name: n.to_string(),
                        configured: true,
                        width: None,
                        height: None,
                        codec_string: None,
                    },
                )
            })
            .collect();
        for (n, s) in st.ingest.streams() {
            let e = out.entry(n.to_string()).or_insert_with(|| CameraInfo {
                name: n.to_string(),
                configured: false,
                width: None,
                height: None,
                codec_string: None,
            });
            if let Some(i) = &s.info {
                e.width = Some(i.width);
                e.height = Some(i.height);
                e.codec_string = Some(i.codec_string.clone());
            }
        }
        out.into_values().collect()
    }

    /// A snapshot of every counter.
    pub fn stats(&self) -> CameraStats {
        let c = &self.inner.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let st = self.state();
        CameraStats {
            refused: st
                .refused
                .iter()
                .map(|(k, v)| ((*k).to_owned(), *v))
                .collect(),
            streams: st
                .ingest
                .streams()
                .map(|(n, s)| (n.to_string(), s.stats))
                .collect(),
            viewers: st
                .viewers
                .values()
                .map(|v| {
                    let s = v.state();
                    ViewerSnapshot {
                        id: v.id,
                        camera: v.camera.to_string(),
                        stats: s.queue.stats,
                        queued_frames: s.queue.len(),
                        queued_bytes: s.queue.bytes(),
                        clock_exchanges: s.clock.exchanges,
                        offset_ms: s.clock.estimate().map(|e| e.offset_ms),
                        refused: s.refused + s.clock.refused,
                        drawn: s.drawn,
                        keyframe_wishes: s.keyframe_wishes,
                    }
                })
                .collect(),
            viewers_refused: st.viewers_refused,
            keyframe_queries: get(&c.keyframe_queries),
            keyframe_accepted: get(&c.keyframe_accepted),
            keyframe_refused: get(&c.keyframe_refused),
            keyframe_unanswered: get(&c.keyframe_unanswered),
            keyframe_queue_full: get(&c.keyframe_queue_full),
            drawn_published: get(&c.drawn_published),
            drawn_failed: get(&c.drawn_failed),
            jpeg: self.inner.ros.get().map(RosCameras::stats),
        }
    }
}

fn header(a: &CameraAttachment, t_received_ns: u64) -> FrameHeader {
    FrameHeader {
        seq: a.seq,
        t_ns: a.t_ns,
        keyframe: a.keyframe,
        width: a.width,
        height: a.height,
        codec: a.codec.clone(),
        codec_string: a.codec_string.clone(),
        t_received_ns,
    }
}

/// The camera names in the site's `site/config` JSON: the `camera` (or `cameras`) array's
/// `name`s that are valid camera names.
pub fn configured_names(config: &Value) -> Vec<CameraName> {
    let list = config
        .get("camera")
        .or_else(|| config.get("cameras"))
        .and_then(Value::as_array);
    let mut names: Vec<CameraName> = list
        .into_iter()
        .flatten()
        .filter_map(|c| c.get("name").and_then(Value::as_str))
        .filter_map(|n| CameraName::new(n).ok())
        .take(ingest::MAX_CAMERAS)
        .collect();
    names.sort();
    names.dedup();
    names
}

/// The camera names of cell `cell`'s `site/config`, asked once; empty when the site does not
/// answer within `timeout` (the operator's Foxglove view builds its camera channels from them).
pub async fn site_camera_names(
    session: &Session,
    cell: &CellId,
    timeout: Duration,
) -> Vec<CameraName> {
    let key = Keys::new(cell).config();
    let Ok(replies) = session.get(&key).timeout(timeout).await else {
        return Vec::new();
    };
    while let Ok(reply) = replies.recv_async().await {
        if let Some(v) = reply
            .result()
            .ok()
            .and_then(|s| serde_json::from_slice::<Value>(&s.payload().to_bytes()).ok())
        {
            return configured_names(&v);
        }
    }
    Vec::new()
}

/// The running camera side: the hub, its Zenoh subscriber and tasks, the JPEG threads.
pub struct CameraService {
    hub: CameraHub,
    _sub: Subscriber<()>,
    tasks: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for CameraService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraService")
            .field("hub", &self.hub)
            .finish()
    }
}

impl Drop for CameraService {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

fn zerr(context: &'static str) -> impl FnOnce(zenoh::Error) -> CameraError {
    move |e| CameraError::Zenoh {
        context,
        cause: e.to_string(),
    }
}

impl CameraService {
    /// Subscribes to cell `cell`'s cameras for operator `op`. With `bridge`, the JPEG path
    /// serves `/camera/{name}/image/compressed` to its clients in `style`.
    pub async fn start(
        session: Session,
        cell: &CellId,
        op: &OperatorId,
        settings: CameraSettings,
        bridge: Option<(Bridge, HeaderStyle)>,
    ) -> Result<Self, CameraError> {
        let keys = Keys::new(cell);
        let (hub, queues) = CameraHub::new(settings.clone());
        if let Some((b, style)) = bridge {
            let ros = RosCameras::start(b, style, &settings)?;
            let _ = hub.inner.ros.set(ros);
        }
        let h = hub.clone();
        let k = keys.clone();
        let sub = session
            .declare_subscriber(keys.camera_all())
            .callback(move |s: Sample| {
                if s.kind() != SampleKind::Put {
                    return;
                }
                let t_received_ns = unix_now_ns();
                let name = ingest::name_from_key(s.key_expr().as_str(), |key| k.camera_of(key));
                let attachment = s.attachment().map(|a| a.to_bytes());
                let payload = s.payload();
                h.on_sample(
                    name,
                    payload.len(),
                    || payload.to_bytes(),
                    attachment.as_deref(),
                    t_received_ns,
                );
            })
            .await
            .map_err(zerr("subscribing to the cameras"))?;
        let drawn_pub = session
            .declare_publisher(keys.camera_drawn(op))
            .congestion_control(CongestionControl::Drop)
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .map_err(zerr("declaring the camera_drawn publisher"))?;
        let HubQueues {
            mut keyframes,
            mut drawn,
        } = queues;
        let mut tasks = Vec::new();
        let (h, s, k) = (hub.clone(), session.clone(), keys.clone());
        tasks.push(tokio::spawn(async move {
            while let Some(name) = keyframes.recv().await {
                let (h, s, key) = (h.clone(), s.clone(), k.camera_keyframe(&name));
                tokio::spawn(async move { h.ask_keyframe(&s, key).await });
            }
        }));
        let h = hub.clone();
        tasks.push(tokio::spawn(async move {
            while let Some(d) = drawn.recv().await {
                let counter = match serde_json::to_vec(&d) {
                    Ok(body) => match drawn_pub.put(body).await {
                        Ok(()) => &h.inner.counters.drawn_published,
                        Err(e) => {
                            tracing::debug!(error = %e, "camera_drawn publish failed");
                            &h.inner.counters.drawn_failed
                        }
                    },
                    Err(_) => &h.inner.counters.drawn_failed,
                };
                counter.fetch_add(1, Ordering::Relaxed);
            }
        }));
        let (h, s, key) = (hub.clone(), session.clone(), keys.config());
        tasks.push(tokio::spawn(async move { h.config_loop(s, key).await }));
        Ok(Self {
            hub,
            _sub: sub,
            tasks,
        })
    }

    /// The hub (for the page's server).
    pub fn hub(&self) -> CameraHub {
        self.hub.clone()
    }

    /// A snapshot of every counter.
    pub fn stats(&self) -> CameraStats {
        self.hub.stats()
    }
}

impl CameraHub {
    async fn ask_keyframe(&self, session: &Session, key: String) {
        let c = &self.inner.counters;
        c.keyframe_queries.fetch_add(1, Ordering::Relaxed);
        let answer = match session.get(&key).timeout(KEYFRAME_TIMEOUT).await {
            Ok(replies) => match replies.recv_async().await {
                Ok(reply) => reply.result().ok().and_then(|s| {
                    serde_json::from_slice::<KeyframeReply>(&s.payload().to_bytes()).ok()
                }),
                Err(_) => None,
            },
            Err(e) => {
                tracing::debug!(error = %e, %key, "keyframe query failed");
                None
            }
        };
        let counter = match answer {
            Some(KeyframeReply { accepted: true }) => &c.keyframe_accepted,
            Some(KeyframeReply { accepted: false }) => &c.keyframe_refused,
            None => &c.keyframe_unanswered,
        };
        counter.fetch_add(1, Ordering::Relaxed);
    }

    async fn config_loop(&self, session: Session, key: String) {
        let mut answered = false;
        loop {
            let got = match session.get(&key).timeout(Duration::from_secs(2)).await {
                Ok(replies) => match replies.recv_async().await {
                    Ok(reply) => reply.result().ok().and_then(|s| {
                        serde_json::from_slice::<Value>(&s.payload().to_bytes()).ok()
                    }),
                    Err(_) => None,
                },
                Err(_) => None,
            };
            if let Some(v) = got {
                let names = configured_names(&v);
                if !answered {
                    tracing::info!(cameras = ?names.iter().map(CameraName::as_str).collect::<Vec<_>>(), "site cameras");
                }
                answered = true;
                self.set_configured(names);
            }
            let wait = if answered { 10 } else { 2 };
            tokio::time::sleep(Duration::from_secs(wait)).await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn att(seq: u64, keyframe: bool) -> Vec<u8> {
        serde_json::to_vec(&serde_json::json!({
            "seq": seq, "t_ns": 5 + seq, "keyframe": keyframe, "width": 64, "height": 48,
            "codec": "h264", "codec_string": "avc1.42E01F"
        }))
        .unwrap()
    }

    fn sim() -> CameraName {
        CameraName::new("sim").unwrap()
    }

    fn feed(hub: &CameraHub, seq: u64, keyframe: bool) {
        let a = att(seq, keyframe);
        let au = vec![7u8; 100];
        hub.on_sample(
            Ok(sim()),
            au.len(),
            || std::borrow::Cow::Owned(au.clone()),
            Some(&a),
            1000 + seq,
        );
    }

    #[test]
    fn the_hub_counts_refusals_and_forwards_to_a_viewer_from_an_idr() {
        let (hub, mut q) = CameraHub::new(CameraSettings::default());
        let v = hub.register_viewer(&sim()).unwrap();
        hub.on_sample(Ok(sim()), 10, || unreachable!(), None, 1);
        hub.on_sample(Err("x".into()), 10, || unreachable!(), Some(b"{}"), 1);
        hub.on_sample(
            Ok(sim()),
            2 << 20,
            || unreachable!(),
            Some(&att(0, true)),
            1,
        );
        feed(&hub, 0, false);
        // The first frame was a P-frame: one keyframe query queued.
        assert_eq!(q.keyframes.try_recv().unwrap(), sim());
        for seq in 1..5 {
            feed(&hub, seq, seq == 2);
        }
        let s = hub.stats();
        assert_eq!(s.refused["no_attachment"], 1);
        assert_eq!(s.refused["bad_name"], 1);
        assert_eq!(s.refused["oversize"], 1);
        assert_eq!(s.streams["sim"].forwarded, 3);
        let mut got = Vec::new();
        while let Some(f) = v.state().queue.pop() {
            got.push(f);
        }
        assert_eq!(got.iter().map(|f| f.seq).collect::<Vec<_>>(), [2, 3, 4]);
        let (h, au) = super::super::wire::parse_frame_message(&got[0].bytes).unwrap();
        assert_eq!(
            (h.seq, h.t_ns, h.keyframe, h.t_received_ns),
            (2, 7, true, 1002)
        );
        assert_eq!(au, &[7u8; 100][..]);
        assert_eq!(hub.cameras()[0].width, Some(64));
        hub.unregister_viewer(v.id);
        assert!(hub.stats().viewers.is_empty());
    }

    struct WantsOnce(std::sync::atomic::AtomicBool);
    impl FrameSink for WantsOnce {
        fn on_frame(&self, _: &CameraName, _: &CameraAttachment, au: &Bytes) -> bool {
            assert_eq!(au.len(), 100);
            !self.0.swap(true, Ordering::Relaxed)
        }
    }

    #[test]
    fn a_sink_s_wish_is_one_rate_limited_query() {
        let (hub, mut q) = CameraHub::new(CameraSettings::default());
        feed(&hub, 0, true);
        hub.add_sink(Arc::new(WantsOnce(std::sync::atomic::AtomicBool::new(
            false,
        ))));
        feed(&hub, 1, false);
        assert_eq!(q.keyframes.try_recv().unwrap(), sim());
        assert!(q.keyframes.try_recv().is_err(), "one query, not two");
        // A viewer connecting right after: deferred by the limit, not queued.
        assert!(!hub.want_keyframe(&sim()));
        assert!(q.keyframes.try_recv().is_err());
        assert_eq!(hub.stats().streams["sim"].keyframe_requests, 1);
    }

    #[test]
    fn viewers_are_bounded() {
        let (hub, _q) = CameraHub::new(CameraSettings::default());
        let vs: Vec<_> = (0..MAX_VIEWERS)
            .map(|_| hub.register_viewer(&sim()).unwrap())
            .collect();
        assert!(hub.register_viewer(&sim()).is_none());
        assert_eq!(hub.stats().viewers_refused, 1);
        hub.unregister_viewer(vs[0].id);
        assert!(hub.register_viewer(&sim()).is_some());
    }

    #[test]
    fn config_names_are_read_leniently() {
        let v = serde_json::json!({"camera": [{"name": "sim"}, {"name": "Bad"}, {"name": "wrist"}, {}]});
        let names: Vec<String> = configured_names(&v)
            .iter()
            .map(ToString::to_string)
            .collect();
        assert_eq!(names, ["sim", "wrist"]);
        assert!(configured_names(&serde_json::json!({"cycle_ms": 3.5})).is_empty());
        let v = serde_json::json!({"cameras": [{"name": "top"}]});
        assert_eq!(configured_names(&v).len(), 1);
    }
}
