//! The operator side of the cameras (docs/CONTRACT.md §4, §5): the site's H.264 access units
//! arrive on `teleop/{cell}/site/camera/{name}` and go to the browser page's viewers
//! (`/camera/{name}` WebSocket on the page's origin), to rosbridge clients as JPEG
//! (`/camera/{name}/image/compressed`), and the viewers' draw reports go back to the site as
//! `CameraDrawn`.
//!
//! - [`ingest`]: pure; which samples are accepted, per-camera `seq` tracking, keyframe requests.
//! - [`viewer`]: pure; one viewer's bounded queue (drops up to the next IDR), its sent log.
//! - [`clock`]: pure; the NTP-style clock sync with each page.
//! - [`wire`]: the WebSocket message format (documented there).
//! - [`service`]: the Zenoh shell: subscriber, keyframe queries, draw reports, the hub.
//! - [`ws`]: one viewer's WebSocket.
//! - [`ros`]: H.264 → JPEG for rosbridge, on its own threads, only while subscribed.
//!
//! This file owns the `[camera]` configuration. It must never do I/O.

pub mod clock;
pub mod ingest;
pub mod ros;
pub mod service;
pub mod viewer;
pub mod wire;
pub mod ws;

use serde::{Deserialize, Serialize};

pub use service::{CameraError, CameraHub, CameraInfo, CameraService, CameraStats};

/// `[camera]` in the operator's TOML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Subscribe to the site's cameras (default true; nothing flows when the site has none).
    pub enabled: bool,
    /// Largest access unit accepted, bytes (docs/CONTRACT.md §4: default 1 MiB).
    pub max_frame_bytes: usize,
    /// Rate of `/camera/{name}/image/compressed` on rosbridge, Hz (default 10).
    pub jpeg_hz: f64,
    /// JPEG quality, 1–100 (default 80).
    pub jpeg_quality: u8,
    /// Frames queued for one browser viewer before its frames are dropped up to the next IDR
    /// (default 30: a second at 30 fps).
    pub viewer_queue_frames: usize,
    /// Keyframe requests per camera per second at most (default 2).
    pub keyframe_requests_hz: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            max_frame_bytes: 1 << 20,
            jpeg_hz: 10.0,
            jpeg_quality: 80,
            viewer_queue_frames: 30,
            keyframe_requests_hz: 2.0,
        }
    }
}

/// Validated `[camera]`.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSettings {
    /// Largest access unit accepted, bytes.
    pub max_frame_bytes: usize,
    /// JPEG period on rosbridge, ns.
    pub jpeg_period_ns: u64,
    /// JPEG quality.
    pub jpeg_quality: u8,
    /// Frames queued per viewer.
    pub viewer_queue_frames: usize,
    /// Bytes queued per viewer: four largest frames.
    pub viewer_queue_bytes: usize,
    /// Shortest interval between two keyframe requests of one camera, ns.
    pub keyframe_interval_ns: u64,
}

impl Default for CameraSettings {
    fn default() -> Self {
        // The defaults are valid by construction (checked in the tests).
        CameraConfig::default()
            .settings()
            .ok()
            .flatten()
            .unwrap_or(Self {
                max_frame_bytes: 1 << 20,
                jpeg_period_ns: 100_000_000,
                jpeg_quality: 80,
                viewer_queue_frames: 30,
                viewer_queue_bytes: 4 << 20,
                keyframe_interval_ns: 500_000_000,
            })
    }
}

impl CameraConfig {
    /// The settings, `None` when off; `Err((key, message))` naming the key when invalid.
    pub fn settings(&self) -> Result<Option<CameraSettings>, (&'static str, String)> {
        if !(1024..=(16 << 20)).contains(&self.max_frame_bytes) {
            return Err((
                "camera.max_frame_bytes",
                format!("{} must be in 1024..=16777216", self.max_frame_bytes),
            ));
        }
        if !(self.jpeg_hz.is_finite() && self.jpeg_hz > 0.0 && self.jpeg_hz <= 60.0) {
            return Err((
                "camera.jpeg_hz",
                format!("{} must be in (0, 60]", self.jpeg_hz),
            ));
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return Err((
                "camera.jpeg_quality",
                format!("{} must be in 1..=100", self.jpeg_quality),
            ));
        }
        if !(2..=600).contains(&self.viewer_queue_frames) {
            return Err((
                "camera.viewer_queue_frames",
                format!("{} must be in 2..=600", self.viewer_queue_frames),
            ));
        }
        let k = self.keyframe_requests_hz;
        if !(k.is_finite() && k > 0.0 && k <= 10.0) {
            return Err((
                "camera.keyframe_requests_hz",
                format!("{k} must be in (0, 10]"),
            ));
        }
        if !self.enabled {
            return Ok(None);
        }
        Ok(Some(CameraSettings {
            max_frame_bytes: self.max_frame_bytes,
            jpeg_period_ns: (1e9 / self.jpeg_hz).round() as u64,
            jpeg_quality: self.jpeg_quality,
            viewer_queue_frames: self.viewer_queue_frames,
            viewer_queue_bytes: self.max_frame_bytes.saturating_mul(4),
            keyframe_interval_ns: (1e9 / k).round() as u64,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_each_key_is_checked() {
        let s = CameraConfig::default().settings().unwrap().unwrap();
        assert_eq!(s, CameraSettings::default());
        assert_eq!(s.max_frame_bytes, 1 << 20);
        assert_eq!(s.jpeg_period_ns, 100_000_000);
        assert_eq!(s.keyframe_interval_ns, 500_000_000);
        type Edit = fn(&mut CameraConfig);
        let cases: [(&str, Edit); 7] = [
            ("camera.max_frame_bytes", |c| c.max_frame_bytes = 10),
            ("camera.jpeg_hz", |c| c.jpeg_hz = 0.0),
            ("camera.jpeg_hz", |c| c.jpeg_hz = f64::NAN),
            ("camera.jpeg_quality", |c| c.jpeg_quality = 0),
            ("camera.viewer_queue_frames", |c| c.viewer_queue_frames = 1),
            ("camera.keyframe_requests_hz", |c| {
                c.keyframe_requests_hz = 100.0
            }),
            ("camera.jpeg_hz", |c| {
                c.enabled = false;
                c.jpeg_hz = -1.0;
            }),
        ];
        for (key, edit) in cases {
            let mut c = CameraConfig::default();
            edit(&mut c);
            assert_eq!(c.settings().unwrap_err().0, key);
        }
        let off = CameraConfig {
            enabled: false,
            ..CameraConfig::default()
        };
        assert_eq!(off.settings(), Ok(None));
    }
}
