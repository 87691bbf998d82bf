//! The cameras for rosbridge clients (Unity's ROS#, roslibpy): `/camera/{name}/image/compressed`
//! (`sensor_msgs/CompressedImage`, `format: "jpeg"`, `data` base64 as rosbridge's JSON carries
//! `uint8[]`, `header.stamp` = the capture time `t_ns` on the site clock, `frame_id`
//! `camera_{name}`) at `[camera] jpeg_hz`, and `/camera/{name}/age_ms` (`std_msgs/Float64`:
//! capture → this JPEG published, ms, operator clock against the site's stamp), both only while
//! a client subscribes to one of them.
//!
//! Threads: one decoder per camera (`cam-dec-{name}`), fed every access unit from an IDR on
//! through a bounded channel (a full channel drops up to the next IDR and asks for one); each
//! decoded picture that the rate gate ([`JpegGate`]) passes goes to a newest-wins slot that the
//! one JPEG thread (`camera-jpeg`) encodes and publishes. Nothing here runs on the input path or
//! on the tokio reactor; [`RosCameras::on_frame`] only does a `try_send`.
//!
//! Owns: the decoder and JPEG threads, their slots, the JPEG rate gate, their counters.
//! Must never: block the caller, decode while nobody subscribes, feed a decoder a P-frame
//! without its references, or queue more than [`DECODE_QUEUE`] access units per camera.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

use base64::Engine as _;
use serde_json::{Value, json};
use teleop_camera::frame::RgbFrame;
use teleop_protocol::camera::{CameraAttachment, CameraName};
use teleop_protocol::time::unix_now_ns;
use tokio_tungstenite::tungstenite::Bytes;

use super::CameraSettings;
use super::service::{CameraError, mono_ns};
use crate::rosbridge::{Bridge, HeaderStyle, msgs};

/// Access units queued for one camera's decoder at most.
pub const DECODE_QUEUE: usize = 64;

/// The rosbridge topic of camera `name`'s JPEG pictures.
pub fn image_topic(name: &CameraName) -> String {
    format!("/camera/{name}/image/compressed")
}

/// The rosbridge topic of camera `name`'s picture age.
pub fn age_topic(name: &CameraName) -> String {
    format!("/camera/{name}/age_ms")
}

/// Caps the pictures passed to the JPEG encoder at one per `period_ns` on average, with at
/// most one extra after a pause (pure; `now_ns` on a monotonic clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JpegGate {
    period_ns: u64,
    next_ns: Option<u64>,
}

impl JpegGate {
    /// A gate of one picture per `period_ns`.
    pub fn new(period_ns: u64) -> Self {
        Self {
            period_ns,
            next_ns: None,
        }
    }

    /// Whether a picture at `now_ns` passes.
    pub fn pass(&mut self, now_ns: u64) -> bool {
        let next = self.next_ns.unwrap_or(now_ns);
        if now_ns < next {
            return false;
        }
        let floor = now_ns.saturating_sub(self.period_ns / 2);
        self.next_ns = Some((next + self.period_ns).max(floor));
        true
    }
}

/// Counters of the JPEG path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct JpegStats {
    /// Access units handed to a decoder.
    pub fed: u64,
    /// Access units not handed over: the decoder's queue was full (then up to the next IDR).
    pub dropped: u64,
    /// Pictures decoded.
    pub decoded: u64,
    /// Decoder errors.
    pub decode_errors: u64,
    /// Decoded pictures replaced in the slot before the JPEG thread took them.
    pub replaced: u64,
    /// JPEG encodes.
    pub encoded: u64,
    /// JPEG encoder errors.
    pub encode_errors: u64,
    /// Messages published to rosbridge (images and ages).
    pub published: u64,
}

#[derive(Debug, Default)]
struct Counters {
    fed: AtomicU64,
    dropped: AtomicU64,
    decoded: AtomicU64,
    decode_errors: AtomicU64,
    replaced: AtomicU64,
    encoded: AtomicU64,
    encode_errors: AtomicU64,
    published: AtomicU64,
}

/// What a decoder thread gets.
enum Job {
    /// An access unit; `first` after a (re)start: the decoder starts afresh.
    Au {
        au: Bytes,
        seq: u64,
        t_ns: u64,
        first: bool,
    },
}

/// A decoded picture waiting for the JPEG thread.
struct Picture {
    rgb: RgbFrame,
    seq: u64,
    t_ns: u64,
}

/// One camera's feed into its decoder.
struct Pipe {
    tx: SyncSender<Job>,
    /// The decoder has been fed from an IDR on without a hole.
    active: bool,
    /// A keyframe was wished for since the pipe last went inactive.
    wished: bool,
    thread: Option<JoinHandle<()>>,
}

struct Shared {
    bridge: Bridge,
    style: HeaderStyle,
    period_ns: u64,
    quality: u8,
    counters: Counters,
    slots: Mutex<BTreeMap<CameraName, Picture>>,
    wake: Condvar,
    stop: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The JPEG path. See the module docs.
pub struct RosCameras {
    shared: Arc<Shared>,
    pipes: Mutex<BTreeMap<CameraName, Pipe>>,
    jpeg: Mutex<Option<JoinHandle<()>>>,
}

impl std::fmt::Debug for RosCameras {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RosCameras")
            .field("stats", &self.stats())
            .finish()
    }
}

impl RosCameras {
    /// Starts the JPEG thread; decoders start with each camera's first subscriber.
    pub fn start(
        bridge: Bridge,
        style: HeaderStyle,
        settings: &CameraSettings,
    ) -> Result<Self, CameraError> {
        let shared = Arc::new(Shared {
            bridge,
            style,
            period_ns: settings.jpeg_period_ns,
            quality: settings.jpeg_quality,
            counters: Counters::default(),
            slots: Mutex::new(BTreeMap::new()),
            wake: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let s = shared.clone();
        let name = "camera-jpeg".to_owned();
        let jpeg = std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || jpeg_loop(&s))
            .map_err(|source| CameraError::Thread { name, source })?;
        Ok(Self {
            shared,
            pipes: Mutex::new(BTreeMap::new()),
            jpeg: Mutex::new(Some(jpeg)),
        })
    }

    /// A forwardable frame of `name` (the hub calls this outside its lock). Returns whether
    /// the path needs an IDR (a client just subscribed, or its decoder queue overflowed).
    pub fn on_frame(
        &self,
        name: &CameraName,
        a: &CameraAttachment,
        au: Bytes,
        _t_received_ns: u64,
    ) -> bool {
        let b = &self.shared.bridge;
        let wanted = b.has_subscribers(&image_topic(name)) || b.has_subscribers(&age_topic(name));
        let mut pipes = lock(&self.pipes);
        if !wanted {
            if let Some(p) = pipes.get_mut(name) {
                p.active = false;
                p.wished = false;
            }
            return false;
        }
        let pipe = match pipes.get_mut(name) {
            Some(p) => p,
            None => match self.spawn_decoder(name) {
                Ok(p) => pipes.entry(name.clone()).or_insert(p),
                Err(e) => {
                    tracing::warn!(error = %e, "camera decoder not started");
                    return false;
                }
            },
        };
        let first = !pipe.active;
        if first && !a.keyframe {
            let wish = !pipe.wished;
            pipe.wished = true;
            return wish;
        }
        let job = Job::Au {
            au,
            seq: a.seq,
            t_ns: a.t_ns,
            first,
        };
        let c = &self.shared.counters;
        match pipe.tx.try_send(job) {
            Ok(()) => {
                pipe.active = true;
                pipe.wished = false;
                c.fed.fetch_add(1, Ordering::Relaxed);
                false
            }
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                c.dropped.fetch_add(1, Ordering::Relaxed);
                pipe.active = false;
                pipe.wished = true;
                true
            }
        }
    }

    fn spawn_decoder(&self, name: &CameraName) -> Result<Pipe, CameraError> {
        let (tx, rx) = sync_channel(DECODE_QUEUE);
        let (s, n) = (self.shared.clone(), name.clone());
        let tname = format!("cam-dec-{name}");
        let thread = std::thread::Builder::new()
            .name(tname.clone())
            .spawn(move || decode_loop(&s, &n, &rx))
            .map_err(|source| CameraError::Thread {
                name: tname,
                source,
            })?;
        Ok(Pipe {
            tx,
            active: false,
            wished: false,
            thread: Some(thread),
        })
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> JpegStats {
        let c = &self.shared.counters;
        let get = |a: &AtomicU64| a.load(Ordering::Relaxed);
        JpegStats {
            fed: get(&c.fed),
            dropped: get(&c.dropped),
            decoded: get(&c.decoded),
            decode_errors: get(&c.decode_errors),
            replaced: get(&c.replaced),
            encoded: get(&c.encoded),
            encode_errors: get(&c.encode_errors),
            published: get(&c.published),
        }
    }
}

impl Drop for RosCameras {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.wake.notify_all();
        let pipes = std::mem::take(&mut *lock(&self.pipes));
        for (_, mut p) in pipes {
            drop(p.tx);
            if let Some(t) = p.thread.take() {
                let _ = t.join();
            }
        }
        if let Some(t) = lock(&self.jpeg).take() {
            let _ = t.join();
        }
    }
}

fn decode_loop(s: &Shared, name: &CameraName, rx: &Receiver<Job>) {
    let mut decoder: Option<teleop_camera::h264::H264Decoder> = None;
    let mut gate = JpegGate::new(s.period_ns);
    let c = &s.counters;
    while let Ok(Job::Au {
        au,
        seq,
        t_ns,
        first,
    }) = rx.recv()
    {
        if s.stop.load(Ordering::Relaxed) {
            return;
        }
        if first {
            decoder = None;
        }
        let d = match &mut decoder {
            Some(d) => d,
            None => match teleop_camera::h264::H264Decoder::new() {
                Ok(d) => decoder.insert(d),
                Err(e) => {
                    c.decode_errors.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(camera = %name, error = %e, "H.264 decoder could not start");
                    continue;
                }
            },
        };
        match d.decode(&au) {
            Ok(Some(rgb)) => {
                c.decoded.fetch_add(1, Ordering::Relaxed);
                if gate.pass(mono_ns()) {
                    let mut slots = lock(&s.slots);
                    if slots
                        .insert(name.clone(), Picture { rgb, seq, t_ns })
                        .is_some()
                    {
                        c.replaced.fetch_add(1, Ordering::Relaxed);
                    }
                    drop(slots);
                    s.wake.notify_one();
                }
            }
            Ok(None) => {}
            Err(e) => {
                let n = c.decode_errors.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!(camera = %name, error = %e, count = n, "H.264 decode failed");
                }
                // Start again at the next IDR the feed sends.
                decoder = None;
            }
        }
    }
}

fn jpeg_loop(s: &Shared) {
    let c = &s.counters;
    loop {
        let (name, pic) = {
            let mut slots = lock(&s.slots);
            loop {
                if s.stop.load(Ordering::Relaxed) {
                    return;
                }
                if let Some(first) = slots.keys().next().cloned() {
                    if let Some(p) = slots.remove(&first) {
                        break (first, p);
                    }
                }
                slots = s.wake.wait(slots).unwrap_or_else(|p| p.into_inner());
            }
        };
        let jpeg = match teleop_camera::jpeg::encode(&pic.rgb, s.quality) {
            Ok(j) => j,
            Err(e) => {
                let n = c.encode_errors.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::warn!(camera = %name, error = %e, count = n, "JPEG encode failed");
                }
                continue;
            }
        };
        c.encoded.fetch_add(1, Ordering::Relaxed);
        let image = image_topic(&name);
        let age = age_topic(&name);
        if s.bridge.has_subscribers(&image) {
            let msg = compressed_image_msg(s.style, &name, pic.seq, pic.t_ns, &jpeg);
            s.bridge.publish(&image, msg);
            c.published.fetch_add(1, Ordering::Relaxed);
        }
        if s.bridge.has_subscribers(&age) {
            let age_ms = unix_now_ns().saturating_sub(pic.t_ns) as f64 / 1e6;
            s.bridge.publish(&age, json!({ "data": age_ms }));
            c.published.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// `sensor_msgs/CompressedImage` of one JPEG: stamped with the capture time, `frame_id`
/// `camera_{name}`, `data` base64 (rosbridge's JSON encoding of `uint8[]`; ROS#'s
/// `CompressedImage.data` is a `byte[]` its JSON reader takes from base64, roslibpy hands the
/// string over as is).
pub fn compressed_image_msg(
    style: HeaderStyle,
    name: &CameraName,
    seq: u64,
    t_ns: u64,
    jpeg: &[u8],
) -> Value {
    json!({
        "header": msgs::header(style, t_ns, seq, &format!("camera_{name}")),
        "format": "jpeg",
        "data": base64::engine::general_purpose::STANDARD.encode(jpeg),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_gate_holds_the_average_rate() {
        // 30 fps with ±5 ms jitter through a 10 Hz gate for 10 s.
        let mut g = JpegGate::new(100 * MS);
        let passed = (0..300u64)
            .filter(|k| {
                let jitter = [0, 5, 2, 4, 1][(*k % 5) as usize] * MS;
                g.pass(k * 33_333_333 + jitter)
            })
            .count();
        assert!((99..=101).contains(&passed), "{passed}");
        // Slower input than the gate passes whole.
        let mut g = JpegGate::new(100 * MS);
        assert_eq!((0..50u64).filter(|k| g.pass(k * 250 * MS)).count(), 50);
        // After a pause, one extra at most.
        let mut g = JpegGate::new(100 * MS);
        assert!(g.pass(0));
        let burst = (0..10u64).filter(|k| g.pass(10_000 * MS + k * MS)).count();
        assert_eq!(burst, 2);
    }

    #[test]
    fn the_image_message_is_what_ros_clients_read() {
        let n = CameraName::new("sim").unwrap();
        let m = compressed_image_msg(
            HeaderStyle::Ros1,
            &n,
            4,
            1_500_000_000_250_000_000,
            &[0xff, 0xd8, 0xff],
        );
        assert_eq!(m["format"], "jpeg");
        assert_eq!(m["data"], "/9j/");
        assert_eq!(m["header"]["frame_id"], "camera_sim");
        assert_eq!(m["header"]["stamp"]["secs"], 1_500_000_000);
        assert_eq!(m["header"]["stamp"]["nsecs"], 250_000_000);
        let m = compressed_image_msg(HeaderStyle::Ros2, &n, 4, 7, &[]);
        assert_eq!(m["header"]["stamp"]["nanosec"], 7);
        assert_eq!(image_topic(&n), "/camera/sim/image/compressed");
    }
}
