//! The camera threads: per camera, a capture thread (`cam-{name}`) that takes each due picture
//! and leaves it in a one-slot newest-wins hand-off, and an encoder thread (`h264-{name}`) that
//! encodes the newest picture and hands the access unit to every output (Zenoh, the recorder, the
//! live Foxglove view, the delay ledger). Both run at normal priority with nice 10, never on the
//! control or driver threads.
//!
//! **Raw frames are dropped, encoded ones never.** A picture the encoder has not taken when the
//! next one is ready is replaced (counted in `drops`); an access unit, once made, reaches every
//! output: Zenoh's Drop congestion control may lose it on the wire (a viewer sees the `seq` gap
//! and asks for a keyframe), and the recorder, when its budget is spent, skips to the next IDR
//! and asks for one, counted there.
//!
//! A source that fails (device gone, read error) is reported in status and events, closed, and
//! reopened after a back-off; the site keeps driving.
//!
//! Owns: the threads, the hand-off slot, the encoder, the per-camera counters.
//! Must never: block a producer on a consumer, touch the control thread's locks (it reads the
//! newest snapshot only), or stop the site when a camera fails.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;

use crossbeam_queue::ArrayQueue;
use teleop_camera::h264::{AccessUnit, EncoderSettings, H264Encoder, codec_string};
use teleop_protocol::camera::{CODEC_H264, CameraAttachment, CameraName, CameraStatus};

use super::config::CameraSpec;
use super::core::{Backoff, FramePacer, KeyframeGate, RateWindow};
use super::ledger::{CameraLedger, FrameStamps};
use super::source::{Captured, Source, SourceContext};
use crate::melfa::{mono_now_ns, set_thread_nice};
use crate::site::control::WallClock;

/// The nice value of the camera threads.
pub const CAMERA_NICE: i32 = 10;

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Plain counters and windows: a panic elsewhere leaves nothing half-done that matters.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// A camera's state shared by its threads, the status and the keyframe queryable.
#[derive(Debug)]
pub struct CameraShared {
    /// The camera's name.
    pub name: CameraName,
    /// Its checked configuration.
    pub spec: CameraSpec,
    force_idr: AtomicBool,
    /// Raw pictures dropped before the encoder (replaced in the slot, or skipped by a late
    /// capture).
    pub drops: AtomicU64,
    /// Access units published.
    pub published: AtomicU64,
    /// Access units above `max_frame_bytes`, not published.
    pub oversize: AtomicU64,
    /// Encoder failures.
    pub encode_errors: AtomicU64,
    /// Source failures since start.
    pub failures: AtomicU64,
    last_capture_ns: AtomicU64,
    rates: Mutex<RateWindow>,
    error: Mutex<Option<String>>,
    keyframes: Mutex<KeyframeGate>,
    codec_string: Mutex<Option<String>>,
}

impl CameraShared {
    fn new(spec: CameraSpec) -> Self {
        Self {
            name: spec.name.clone(),
            spec,
            force_idr: AtomicBool::new(true),
            drops: AtomicU64::new(0),
            published: AtomicU64::new(0),
            oversize: AtomicU64::new(0),
            encode_errors: AtomicU64::new(0),
            failures: AtomicU64::new(0),
            last_capture_ns: AtomicU64::new(0),
            rates: Mutex::new(RateWindow::default()),
            error: Mutex::new(None),
            keyframes: Mutex::new(KeyframeGate::default()),
            codec_string: Mutex::new(None),
        }
    }

    /// A keyframe request at site monotonic `now_ns`: honoured (an IDR on the next frame) unless
    /// rate-limited.
    pub fn request_keyframe(&self, now_ns: u64) -> bool {
        let ok = lock(&self.keyframes).request(now_ns);
        if ok {
            self.force_idr.store(true, Ordering::Release);
        }
        ok
    }

    /// Forces an IDR on the next frame without the rate limit (the recorder's own request,
    /// after it skipped access units).
    pub fn force_keyframe(&self) {
        self.force_idr.store(true, Ordering::Release);
    }

    /// `(honoured, rate-limited)` keyframe requests since start.
    pub fn keyframe_requests(&self) -> (u64, u64) {
        let g = lock(&self.keyframes);
        (g.accepted, g.limited)
    }

    /// The stream's WebCodecs codec string, once the first IDR is out.
    pub fn codec_string(&self) -> Option<String> {
        lock(&self.codec_string).clone()
    }

    /// The source's error while it is failing.
    pub fn error(&self) -> Option<String> {
        lock(&self.error).clone()
    }

    /// The `SiteStatus.cameras` entry at site monotonic `now_mono_ns` / wall `now_wall_ns`.
    pub fn status(&self, now_mono_ns: u64, now_wall_ns: u64) -> CameraStatus {
        let (fps, kbps) = lock(&self.rates).rates(now_mono_ns);
        let last = self.last_capture_ns.load(Ordering::Acquire);
        CameraStatus {
            name: self.name.to_string(),
            fps,
            kbps,
            drops: self.drops.load(Ordering::Relaxed),
            frame_age_ms: (last > 0).then(|| now_wall_ns.saturating_sub(last) as f64 * 1e-6),
            error: self.error(),
        }
    }
}

/// One published access unit, as every output sees it.
#[derive(Debug)]
pub struct Published<'a> {
    /// The camera.
    pub camera: &'a CameraShared,
    /// Its index among the site's cameras (the recorder's and live view's channel).
    pub index: usize,
    /// The attachment sent with it.
    pub attachment: &'a CameraAttachment,
    /// The access unit.
    pub au: &'a AccessUnit,
}

/// Where access units go besides the ledger: Zenoh, the recorder, the live view. Each call
/// returns at once.
pub trait FrameOutput: Send + Sync {
    /// Hands out one access unit.
    fn publish(&self, p: &Published<'_>);
}

/// What a camera reports to the event stream: it failed, or it is back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CameraNotice {
    /// The source failed; it is retried after `retry_ms`.
    Failed {
        /// Camera.
        name: String,
        /// Why.
        error: String,
        /// Back-off before the next attempt, ms.
        retry_ms: u64,
    },
    /// The source delivers pictures again after a failure.
    Recovered {
        /// Camera.
        name: String,
    },
}

/// The site's cameras: their shared state and the delay ledger.
#[derive(Debug)]
pub struct CameraHub {
    cameras: Vec<Arc<CameraShared>>,
    ledger: Mutex<CameraLedger>,
}

impl CameraHub {
    /// The cameras of `specs`, not yet running.
    pub fn new(specs: &[CameraSpec]) -> Arc<Self> {
        Arc::new(Self {
            ledger: Mutex::new(CameraLedger::new(specs.iter().map(|s| s.name.as_str()))),
            cameras: specs
                .iter()
                .cloned()
                .map(|s| Arc::new(CameraShared::new(s)))
                .collect(),
        })
    }

    /// The cameras, in configuration order.
    pub fn cameras(&self) -> &[Arc<CameraShared>] {
        &self.cameras
    }

    /// Camera `name`.
    pub fn get(&self, name: &str) -> Option<&Arc<CameraShared>> {
        self.cameras.iter().find(|c| c.name.as_str() == name)
    }

    /// `SiteStatus.cameras`.
    pub fn status(&self, now_mono_ns: u64, now_wall_ns: u64) -> Vec<CameraStatus> {
        self.cameras
            .iter()
            .map(|c| c.status(now_mono_ns, now_wall_ns))
            .collect()
    }

    /// The delay ledger (draw reports come in on the Zenoh side).
    pub fn ledger(&self) -> MutexGuard<'_, CameraLedger> {
        lock(&self.ledger)
    }
}

/// The running camera threads. Dropping it stops and joins them.
pub struct CameraThreads {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    encoders: Vec<std::thread::Thread>,
}

impl std::fmt::Debug for CameraThreads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraThreads")
            .field("threads", &self.threads.len())
            .finish()
    }
}

/// Everything a camera's threads need.
pub struct StreamDeps {
    /// The sources' context (the sim camera's arm, world and joints).
    pub ctx: SourceContext,
    /// The site's one monotonic → wall mapping.
    pub clock: WallClock,
    /// Zenoh, recorder, live view.
    pub output: Arc<dyn FrameOutput>,
    /// Failure and recovery notices (the event stream); a full channel drops the notice.
    pub notices: Box<dyn Fn(CameraNotice) + Send + Sync>,
}

impl CameraThreads {
    /// Starts two threads per camera of `hub`.
    pub fn start(hub: &Arc<CameraHub>, deps: StreamDeps) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let deps = Arc::new(deps);
        let mut threads = Vec::new();
        let mut encoders = Vec::new();
        for (index, cam) in hub.cameras().iter().enumerate() {
            let slot: Arc<ArrayQueue<Captured>> = Arc::new(ArrayQueue::new(1));
            let enc = {
                let (cam, slot, stop, deps, hub) = (
                    cam.clone(),
                    slot.clone(),
                    stop.clone(),
                    deps.clone(),
                    hub.clone(),
                );
                std::thread::Builder::new()
                    .name(format!("h264-{}", cam.name))
                    .spawn(move || encode_loop(&cam, index, &slot, &stop, &deps, &hub))?
            };
            encoders.push(enc.thread().clone());
            let cap = {
                let (cam, stop, deps) = (cam.clone(), stop.clone(), deps.clone());
                let encoder = enc.thread().clone();
                std::thread::Builder::new()
                    .name(format!("cam-{}", cam.name))
                    .spawn(move || capture_guarded(&cam, &slot, &encoder, &stop, &deps))?
            };
            threads.push(enc);
            threads.push(cap);
        }
        Ok(Self {
            stop,
            threads,
            encoders,
        })
    }

    /// Stops and joins every thread.
    pub fn stop(mut self) {
        self.halt();
    }

    fn halt(&mut self) {
        self.stop.store(true, Ordering::Release);
        for t in &self.encoders {
            t.unpark();
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for CameraThreads {
    fn drop(&mut self) {
        self.halt();
    }
}

fn nice_self() {
    if let Err(e) = set_thread_nice(CAMERA_NICE) {
        tracing::debug!("camera thread keeps its nice value: {e}");
    }
}

/// Sleeps until monotonic `deadline_ns`, waking early when stopping; false if stopping.
fn sleep_until(deadline_ns: u64, stop: &AtomicBool) -> bool {
    const STEP_NS: u64 = 50_000_000;
    loop {
        if stop.load(Ordering::Acquire) {
            return false;
        }
        let now = mono_now_ns();
        if now >= deadline_ns {
            return true;
        }
        let d = (deadline_ns - now).min(STEP_NS);
        std::thread::sleep(std::time::Duration::from_nanos(d));
    }
}

/// [`capture_loop`], restarted after a panic in a device layer (reported like any other
/// failure, after the first back-off), so a camera never goes quiet unannounced.
fn capture_guarded(
    cam: &CameraShared,
    slot: &ArrayQueue<Captured>,
    encoder: &std::thread::Thread,
    stop: &AtomicBool,
    deps: &StreamDeps,
) {
    while !stop.load(Ordering::Acquire) {
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            capture_loop(cam, slot, encoder, stop, deps)
        }));
        if run.is_ok() {
            return;
        }
        cam.failures.fetch_add(1, Ordering::Relaxed);
        let error = "the capture panicked; restarting the source".to_owned();
        *lock(&cam.error) = Some(error.clone());
        (deps.notices)(CameraNotice::Failed {
            name: cam.name.to_string(),
            error,
            retry_ms: super::core::BACKOFF_FIRST_NS / 1_000_000,
        });
        if !sleep_until(mono_now_ns() + super::core::BACKOFF_FIRST_NS, stop) {
            return;
        }
    }
}

fn capture_loop(
    cam: &CameraShared,
    slot: &ArrayQueue<Captured>,
    encoder: &std::thread::Thread,
    stop: &AtomicBool,
    deps: &StreamDeps,
) {
    nice_self();
    let mut backoff = Backoff::default();
    let mut failing = false;
    let fail = |e: String, failing: &mut bool, backoff: &mut Backoff| -> u64 {
        let retry_ns = backoff.failed();
        cam.failures.fetch_add(1, Ordering::Relaxed);
        if !*failing {
            // Announced once a failure streak; the status carries the error until it ends.
            tracing::warn!(
                "camera {}: {e}; retrying in {} ms",
                cam.name,
                retry_ns / 1_000_000
            );
            (deps.notices)(CameraNotice::Failed {
                name: cam.name.to_string(),
                error: e.clone(),
                retry_ms: retry_ns / 1_000_000,
            });
        }
        *lock(&cam.error) = Some(e);
        *failing = true;
        retry_ns
    };
    while !stop.load(Ordering::Acquire) {
        let mut source = match Source::open(&cam.spec, &deps.ctx) {
            Ok(s) => s,
            Err(e) => {
                let retry = fail(e.to_string(), &mut failing, &mut backoff);
                if !sleep_until(mono_now_ns() + retry, stop) {
                    return;
                }
                continue;
            }
        };
        let mut pacer = FramePacer::new(f64::from(cam.spec.table.fps), mono_now_ns());
        loop {
            if !source.paced_by_device() && !sleep_until(pacer.due_ns(), stop) {
                return;
            }
            if stop.load(Ordering::Acquire) {
                return;
            }
            let now = mono_now_ns();
            match source.capture(deps.clock.wall_ns(now)) {
                Ok(c) => {
                    if failing {
                        failing = false;
                        *lock(&cam.error) = None;
                        tracing::info!("camera {}: delivering pictures again", cam.name);
                        (deps.notices)(CameraNotice::Recovered {
                            name: cam.name.to_string(),
                        });
                    }
                    backoff.succeeded();
                    if slot.force_push(c).is_some() {
                        cam.drops.fetch_add(1, Ordering::Relaxed);
                    }
                    encoder.unpark();
                    if !source.paced_by_device() {
                        let skipped = pacer.taken(mono_now_ns());
                        cam.drops.fetch_add(skipped, Ordering::Relaxed);
                    }
                }
                Err(e) => {
                    let retry = fail(e.to_string(), &mut failing, &mut backoff);
                    drop(source);
                    if !sleep_until(mono_now_ns() + retry, stop) {
                        return;
                    }
                    break;
                }
            }
        }
    }
}

fn encode_loop(
    cam: &CameraShared,
    index: usize,
    slot: &ArrayQueue<Captured>,
    stop: &AtomicBool,
    deps: &StreamDeps,
    hub: &CameraHub,
) {
    nice_self();
    let t = &cam.spec.table;
    let settings = EncoderSettings {
        width: t.width,
        height: t.height,
        fps: t.fps,
        bitrate_kbps: t.bitrate_kbps,
        keyframe_s: t.keyframe_s,
    };
    let mut encoder = match H264Encoder::new(settings) {
        Ok(e) => e,
        Err(e) => {
            // The settings were checked with the configuration; this is the codec refusing.
            *lock(&cam.error) = Some(format!("H.264 encoder: {e}"));
            (deps.notices)(CameraNotice::Failed {
                name: cam.name.to_string(),
                error: format!("H.264 encoder: {e}"),
                retry_ms: 0,
            });
            return;
        }
    };
    let mut seq = 0u64;
    while !stop.load(Ordering::Acquire) {
        let Some(c) = slot.pop() else {
            std::thread::park_timeout(std::time::Duration::from_millis(100));
            continue;
        };
        let force = cam.force_idr.swap(false, Ordering::AcqRel);
        let au = match encoder.encode(&c.frame, force) {
            Ok(au) => au,
            Err(e) => {
                cam.encode_errors.fetch_add(1, Ordering::Relaxed);
                cam.force_idr.store(true, Ordering::Release);
                tracing::warn!("camera {}: encoding failed: {e}", cam.name);
                continue;
            }
        };
        let encoded_ns = deps.clock.wall_ns(mono_now_ns());
        if au.data.len() > t.max_frame_bytes {
            // Above the bound no receiver takes it: not published, counted, and its `seq` is
            // skipped so every receiver sees the gap and waits for the IDR forced here.
            cam.oversize.fetch_add(1, Ordering::Relaxed);
            cam.force_idr.store(true, Ordering::Release);
            seq += 1;
            continue;
        }
        if au.keyframe {
            if let Some(s) = codec_string(&au.data) {
                *lock(&cam.codec_string) = Some(s);
            }
        }
        let codec = cam.codec_string().unwrap_or_default();
        let published_ns = deps.clock.wall_ns(mono_now_ns());
        let attachment = CameraAttachment {
            seq,
            t_ns: c.t_ns,
            keyframe: au.keyframe,
            width: t.width,
            height: t.height,
            codec: CODEC_H264.into(),
            codec_string: codec,
            t_published_ns: Some(published_ns),
            t_encoded_ns: Some(encoded_ns),
        };
        deps.output.publish(&Published {
            camera: cam,
            index,
            attachment: &attachment,
            au: &au,
        });
        hub.ledger().published(
            cam.name.as_str(),
            FrameStamps {
                seq,
                capture_ns: c.t_ns,
                encoded_ns,
                published_ns,
            },
        );
        cam.last_capture_ns.store(c.t_ns, Ordering::Release);
        lock(&cam.rates).add(mono_now_ns(), au.data.len());
        cam.published.fetch_add(1, Ordering::Relaxed);
        seq += 1;
    }
}
