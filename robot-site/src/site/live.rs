//! The site's live Foxglove view (`--foxglove ADDR`, `[foxglove] bind`; docs/CONTRACT.md §9): the
//! recording's channels, built by the same `teleop_viz` encoders from what the publisher task
//! already has (the control thread's newest [`Snapshot`] at the feedback rate, and the status,
//! event, reject and command bytes the recorder gets), served by `teleop_viz::server`.
//!
//! Owns: the server and the `/tf` tree of the site's URDF.
//! Must never: run on or wait for the control thread (it is fed from the publisher task and
//! the Zenoh callbacks, and [`teleop_viz::Hub::publish`] never waits), or build a message no
//! viewer subscribes to.

use std::net::SocketAddr;
use std::sync::Arc;

use teleop_protocol::messages::JOINT_NAMES;
use teleop_protocol::pose::iso_to_pose;
use teleop_viz::camera::{self, CameraModel, CameraTopics};
use teleop_viz::channels::{SITE_LIVE, Topic};
use teleop_viz::server::{LiveError, QUEUE_FRAMES};
use teleop_viz::{ExtraChannel, Hub, LiveServer, LiveStats, TfTree, derive};

use super::control::Snapshot;
use super::publish::Feedback;
use crate::record::JsonTopic;

/// Why the live view could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SiteLiveError {
    /// The listening socket.
    #[error(transparent)]
    Server(#[from] LiveError),
    /// The URDF has no transform tree.
    #[error("robot description: {0}")]
    Urdf(#[from] teleop_viz::derive::TfError),
}

/// The running view.
#[derive(Debug)]
pub struct SiteLive {
    server: LiveServer,
    tree: TfTree,
    cameras: Vec<(CameraTopics, CameraModel)>,
    /// When the cameras' fixed frames were last sent on `/tf` (wall ns).
    camera_tf_ns: std::sync::atomic::AtomicU64,
    /// Per camera: whether a viewer subscribed to its video at its last access unit.
    video_wanted: Vec<std::sync::atomic::AtomicBool>,
}

/// How often the cameras' fixed frames go out on `/tf`, ns (a viewer that subscribes late has
/// them within this time).
const CAMERA_TF_PERIOD_NS: u64 = 1_000_000_000;

/// The live hub's extra channels of `cameras`: per camera its video (index `2i`) and its latched
/// calibration (`2i + 1`).
fn camera_channels(cameras: &[(CameraTopics, CameraModel)]) -> Vec<ExtraChannel> {
    cameras
        .iter()
        .flat_map(|(t, _)| {
            [
                ExtraChannel {
                    topic: t.video.clone(),
                    schema_name: camera::VIDEO_SCHEMA_NAME,
                    schema: camera::COMPRESSED_VIDEO,
                    latched: false,
                },
                ExtraChannel {
                    topic: t.calibration.clone(),
                    schema_name: camera::CALIBRATION_SCHEMA_NAME,
                    schema: camera::CAMERA_CALIBRATION,
                    latched: true,
                },
            ]
        })
        .collect()
}

impl SiteLive {
    /// Serves the site's channels on `bind`; `urdf` is the robot description (latched) and the
    /// `/tf` tree; `t_ns` stamps the description.
    pub async fn start(
        bind: SocketAddr,
        urdf: &str,
        t_ns: u64,
        cameras: Vec<(CameraTopics, CameraModel)>,
    ) -> Result<Self, SiteLiveError> {
        let tree = TfTree::from_urdf(urdf)?;
        let hub = Arc::new(Hub::with_extra(
            "teleop-robot-site",
            SITE_LIVE,
            camera_channels(&cameras),
            QUEUE_FRAMES,
        ));
        hub.publish(
            Topic::RobotDescription,
            t_ns,
            &derive::robot_description(urdf),
        );
        for (i, (t, m)) in cameras.iter().enumerate() {
            if let Some(j) = camera::camera_calibration(t_ns, &t.frame_id, m) {
                hub.publish_extra(2 * i + 1, t_ns, &j);
            }
        }
        let server = LiveServer::start(bind, hub).await?;
        Ok(Self {
            server,
            tree,
            video_wanted: cameras.iter().map(|_| Default::default()).collect(),
            cameras,
            camera_tf_ns: std::sync::atomic::AtomicU64::new(0),
        })
    }

    /// Camera `index`'s access unit, if a viewer subscribes to its channel (called from the
    /// camera's encoder thread; never waits). True when the video has viewers again since the
    /// last access unit: the camera should send an IDR, so a new viewer's picture starts soon.
    pub fn video(
        &self,
        index: usize,
        t_capture_ns: u64,
        seq: u64,
        keyframe: bool,
        au: &[u8],
    ) -> bool {
        let hub = self.server.hub();
        let (Some((t, _)), Some(was)) = (self.cameras.get(index), self.video_wanted.get(index))
        else {
            return false;
        };
        let wanted = hub.wants_extra(2 * index);
        let joined = wanted && !was.swap(wanted, std::sync::atomic::Ordering::Relaxed);
        if !wanted {
            was.store(false, std::sync::atomic::Ordering::Relaxed);
            return false;
        }
        let j = camera::compressed_video(t_capture_ns, &t.frame_id, seq, keyframe, au);
        hub.publish_extra(2 * index, t_capture_ns, &j);
        joined && !keyframe
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.server.local_addr()
    }

    /// What the server has done (viewers, frames queued and dropped).
    pub fn stats(&self) -> LiveStats {
        self.server.hub().stats()
    }

    /// The hub (per-viewer counters).
    pub fn hub(&self) -> &Arc<Hub> {
        self.server.hub()
    }

    /// One round of feedback: poses, joints, wrench and `/tf`, as the recorder writes them.
    pub fn feed(&self, s: &Snapshot, f: &Feedback) {
        let hub = self.server.hub();
        let t = s.t_ns;
        let target = s.target.as_ref().map(iso_to_pose);
        let commanded = iso_to_pose(&s.commanded);
        if let Some(p) = &target {
            if hub.wants(Topic::Target) {
                hub.publish(Topic::Target, t, &derive::pose_in_frame(t, p));
            }
        }
        if hub.wants(Topic::Commanded) {
            hub.publish(Topic::Commanded, t, &derive::pose_in_frame(t, &commanded));
        }
        if hub.wants(Topic::Measured) {
            hub.publish(
                Topic::Measured,
                t,
                &derive::pose_in_frame(t, &f.ee.measured),
            );
        }
        if hub.wants(Topic::JointStates) {
            let j = &f.joints;
            let js = derive::joint_state(t, s.cycle, &JOINT_NAMES, &j.position, &j.velocity);
            hub.publish(Topic::JointStates, t, &js);
        }
        if f.wrench.is_some() && hub.wants(Topic::Wrench) {
            hub.publish(Topic::Wrench, t, &derive::wrench(t, &s.wrench_tool));
        }
        if hub.wants(Topic::Tf) {
            let tf = self.tree.frame_transforms(
                t,
                &JOINT_NAMES,
                &s.q_meas_rad,
                target.as_ref(),
                Some(&commanded),
            );
            hub.publish(Topic::Tf, t, &tf);
            let last = self.camera_tf_ns.load(std::sync::atomic::Ordering::Relaxed);
            if !self.cameras.is_empty() && t.saturating_sub(last) >= CAMERA_TF_PERIOD_NS {
                self.camera_tf_ns
                    .store(t, std::sync::atomic::Ordering::Relaxed);
                let frames = camera::camera_frames(
                    t,
                    self.cameras.iter().map(|(c, m)| (c.frame_id.as_str(), m)),
                );
                hub.publish(Topic::Tf, t, &frames);
            }
        }
    }

    /// A JSON record (status, event, reject, command) as the recorder gets it.
    pub fn json(&self, topic: JsonTopic, t_ns: u64, data: &[u8]) {
        let hub = self.server.hub();
        let topic = topic.topic();
        if hub.wants(topic) {
            hub.publish(topic, t_ns, data);
        }
    }

    /// Closes every viewer.
    pub fn shutdown(&self) {
        self.server.shutdown();
    }
}
