//! The site's outputs of one access unit: the Zenoh sample (raw Annex B payload, encoding
//! `video/h264`, the JSON attachment), the recording, and the live Foxglove view.
//!
//! Owns: the cameras' Zenoh publishers (Data priority, express, congestion control Drop).
//! Must never: wait on a consumer (a Zenoh put with Drop never blocks; the recorder and the hub
//! never wait), or drop an access unit on the site's own side of Zenoh.

use std::sync::Arc;

use zenoh::Wait;

use super::stream::{FrameOutput, Published};
use crate::record::{RecordSink, VideoPush};
use crate::site::live::SiteLive;

/// Zenoh, recorder and live view, for every camera.
pub struct SiteOutput {
    /// One publisher per camera, in camera order.
    pub publishers: Vec<zenoh::pubsub::Publisher<'static>>,
    /// The recording, when the site records.
    pub recorder: Option<RecordSink>,
    /// The live Foxglove view, when it runs.
    pub live: Option<Arc<SiteLive>>,
}

impl FrameOutput for SiteOutput {
    fn publish(&self, p: &Published<'_>) {
        if let Some(publisher) = self.publishers.get(p.index) {
            match serde_json::to_vec(p.attachment) {
                Ok(att) => {
                    if let Err(e) = publisher.put(p.au.data.clone()).attachment(att).wait() {
                        tracing::debug!("camera {}: put failed: {e}", p.camera.name);
                    }
                }
                Err(e) => tracing::debug!("camera {}: attachment: {e}", p.camera.name),
            }
        }
        let a = p.attachment;
        if let Some(r) = &self.recorder {
            if r.push_video(p.index, a.t_ns, a.seq, a.keyframe, &p.au.data) == VideoPush::Dropped {
                p.camera.force_keyframe();
            }
        }
        if let Some(l) = &self.live {
            if l.video(p.index, a.t_ns, a.seq, a.keyframe, &p.au.data) {
                // A Foxglove viewer subscribed: an IDR soon (rate-limited like any request).
                p.camera.request_keyframe(crate::melfa::mono_now_ns());
            }
        }
    }
}
