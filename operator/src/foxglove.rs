//! The operator's live Foxglove view (`teleop-operator run --foxglove ADDR`, `[foxglove] bind`;
//! docs/CONTRACT.md §9): the recording's channels that can be derived from the site's Zenoh
//! feedback, so it works wherever the operator's session reaches the site (LAN or WAN through
//! routers).
//!
//! `joint_states` → `/site/joint_states` and `/tf` (the URDF's transforms at the measured
//! joints, plus the target and commanded frames of the newest `ee_pose`); `ee_pose` →
//! `/site/measured`, `/site/target`, `/site/commanded`; `wrench`, `status`, `events` as they
//! come; the `robot_description` queryable → `/robot_description` (latched; asked until the
//! site answers). Topics, schemas and encoders are `teleop_viz`'s, the recorder's.
//!
//! Cameras: `/camera/{name}` (`foxglove.CompressedVideo`, `frame_id` `camera_{name}`, stamped
//! with the capture time) for each camera named when the view starts (the site's `site/config`,
//! asked then), fed by the operator's camera hub ([`OperatorLive::camera_sink`]) with the frames
//! it forwards, and only while a Foxglove viewer subscribes; a new subscription asks the site
//! for a keyframe. Calibration and the camera's `/tf` frame come from the site's own view and
//! recording.
//!
//! Owns: its Zenoh subscribers, the description task and the server.
//! Must never: block a Zenoh callback (the hub never waits), forward a payload that does not
//! decode as its message (counted in [`OperatorLive::invalid`]), or affect the teleop link.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use std::time::Duration;

use std::sync::atomic::AtomicBool;

use teleop_protocol::camera::{CameraAttachment, CameraName};
use teleop_protocol::messages::{EePose, JointState, SiteEvent, SiteStatus, Wrench};
use teleop_protocol::{CellId, Keys, decode};
use teleop_viz::camera::{self, CameraTopics};
use teleop_viz::channels::{OPERATOR_LIVE, Topic};
use teleop_viz::server::{LiveError, QUEUE_FRAMES};
use teleop_viz::{ExtraChannel, Hub, LiveServer, LiveStats, TfTree, derive};
use tokio_tungstenite::tungstenite::Bytes;

use crate::camera::FrameSink;
use zenoh::Session;
use zenoh::pubsub::Subscriber;

/// How often the robot description is asked for until the site answers.
const DESCRIPTION_RETRY: Duration = Duration::from_secs(1);

/// Why the view could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OperatorLiveError {
    /// The listening socket.
    #[error(transparent)]
    Server(#[from] LiveError),
    /// A subscriber.
    #[error("Foxglove view: zenoh: {0}")]
    Zenoh(String),
}

/// What one feedback key's payloads are handed to.
type Route = fn(&Feed, &[u8]);

struct Feed {
    hub: Arc<Hub>,
    tree: OnceLock<TfTree>,
    last_ee: Mutex<Option<EePose>>,
    invalid: AtomicU64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Feed {
    fn decoded<T: serde::de::DeserializeOwned>(&self, bytes: &[u8]) -> Option<T> {
        match decode::<T>(bytes) {
            Ok(v) => Some(v),
            Err(_) => {
                self.invalid.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    fn joint_states(&self, bytes: &[u8]) {
        let Some(js) = self.decoded::<JointState>(bytes) else {
            return;
        };
        let t = js.t_ns;
        if self.hub.wants(Topic::JointStates) {
            let m = derive::joint_state(t, js.seq, &js.name, &js.position, &js.velocity);
            self.hub.publish(Topic::JointStates, t, &m);
        }
        if let Some(tree) = self.tree.get() {
            if self.hub.wants(Topic::Tf) {
                let ee = lock(&self.last_ee).clone();
                let target = ee.as_ref().and_then(|e| e.target);
                let commanded = ee.as_ref().and_then(|e| e.commanded);
                let tf = tree.frame_transforms(
                    t,
                    &js.name,
                    &js.position,
                    target.as_ref(),
                    commanded.as_ref(),
                );
                self.hub.publish(Topic::Tf, t, &tf);
            }
        }
    }

    fn ee_pose(&self, bytes: &[u8]) {
        let Some(ee) = self.decoded::<EePose>(bytes) else {
            return;
        };
        let t = ee.t_ns;
        for (topic, pose) in [
            (Topic::Measured, Some(ee.measured)),
            (Topic::Target, ee.target),
            (Topic::Commanded, ee.commanded),
        ] {
            if let Some(p) = pose {
                if self.hub.wants(topic) {
                    self.hub.publish(topic, t, &derive::pose_in_frame(t, &p));
                }
            }
        }
        *lock(&self.last_ee) = Some(ee);
    }

    fn wrench(&self, bytes: &[u8]) {
        if let Some(w) = self.decoded::<Wrench>(bytes) {
            let v = [
                w.force[0],
                w.force[1],
                w.force[2],
                w.torque[0],
                w.torque[1],
                w.torque[2],
            ];
            self.hub
                .publish(Topic::Wrench, w.t_ns, &derive::wrench(w.t_ns, &v));
        }
    }

    /// Status and events are forwarded as the site encoded them (the bytes it records), once
    /// they decode as their message.
    fn status(&self, bytes: &[u8]) {
        if let Some(s) = self.decoded::<SiteStatus>(bytes) {
            self.hub.publish(Topic::Status, s.t_ns, bytes);
        }
    }

    fn event(&self, bytes: &[u8]) {
        if let Some(e) = self.decoded::<SiteEvent>(bytes) {
            self.hub.publish(Topic::Events, e.t_ns, bytes);
        }
    }

    fn description(&self, urdf: &str) -> Result<(), derive::TfError> {
        let tree = TfTree::from_urdf(urdf)?;
        let _ = self.tree.set(tree);
        let t = teleop_protocol::time::unix_now_ns();
        self.hub
            .publish(Topic::RobotDescription, t, &derive::robot_description(urdf));
        Ok(())
    }
}

/// The camera channels of the view: name, extra channel index, frame id, whether a viewer
/// subscribed at the last frame.
struct CameraFeed {
    hub: Arc<Hub>,
    cameras: Vec<(CameraName, usize, String, AtomicBool)>,
}

impl FrameSink for CameraFeed {
    fn on_frame(&self, name: &CameraName, a: &CameraAttachment, au: &Bytes) -> bool {
        let Some((_, index, frame_id, wanted)) = self.cameras.iter().find(|c| &c.0 == name) else {
            return false;
        };
        let wants = self.hub.wants_extra(*index);
        let was = wanted.swap(wants, Ordering::Relaxed);
        if wants {
            let m = camera::compressed_video(a.t_ns, frame_id, a.seq, a.keyframe, au);
            self.hub.publish_extra(*index, a.t_ns, &m);
        }
        wants && !was
    }
}

/// The running view. Dropping it stops the server and undeclares the subscribers.
pub struct OperatorLive {
    server: LiveServer,
    feed: Arc<Feed>,
    cameras: Arc<CameraFeed>,
    _subs: Vec<Subscriber<()>>,
    description: tokio::task::JoinHandle<()>,
}

impl std::fmt::Debug for OperatorLive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OperatorLive")
            .field("addr", &self.server.local_addr())
            .finish()
    }
}

impl OperatorLive {
    /// Subscribes to `cell`'s feedback on `session` and serves it on `bind` (no cameras).
    pub async fn start(
        session: Session,
        cell: &CellId,
        bind: SocketAddr,
    ) -> Result<Self, OperatorLiveError> {
        Self::start_with_cameras(session, cell, bind, &[]).await
    }

    /// [`OperatorLive::start`] with a `/camera/{name}` channel for each of `cameras`, fed
    /// through [`OperatorLive::camera_sink`].
    pub async fn start_with_cameras(
        session: Session,
        cell: &CellId,
        bind: SocketAddr,
        cameras: &[CameraName],
    ) -> Result<Self, OperatorLiveError> {
        let extra: Vec<ExtraChannel> = cameras
            .iter()
            .map(|n| ExtraChannel {
                topic: CameraTopics::of(n.as_str()).video,
                schema_name: camera::VIDEO_SCHEMA_NAME,
                schema: camera::COMPRESSED_VIDEO,
                latched: false,
            })
            .collect();
        let hub = Arc::new(Hub::with_extra(
            "teleop-operator",
            OPERATOR_LIVE,
            extra,
            QUEUE_FRAMES,
        ));
        let camera_feed = Arc::new(CameraFeed {
            hub: hub.clone(),
            cameras: cameras
                .iter()
                .enumerate()
                .map(|(i, n)| {
                    let frame_id = CameraTopics::of(n.as_str()).frame_id;
                    (n.clone(), i, frame_id, AtomicBool::new(false))
                })
                .collect(),
        });
        let feed = Arc::new(Feed {
            hub: hub.clone(),
            tree: OnceLock::new(),
            last_ee: Mutex::new(None),
            invalid: AtomicU64::new(0),
        });
        let keys = Keys::new(cell);
        let mut subs = Vec::new();
        let routes: [(String, Route); 5] = [
            (keys.joint_states(), Feed::joint_states),
            (keys.ee_pose(), Feed::ee_pose),
            (keys.wrench(), Feed::wrench),
            (keys.status(), Feed::status),
            (keys.events(), Feed::event),
        ];
        for (key, handle) in routes {
            let f = feed.clone();
            let sub = session
                .declare_subscriber(key)
                .callback(move |s| {
                    let bytes = s.payload().to_bytes();
                    handle(&f, &bytes);
                })
                .await
                .map_err(|e| OperatorLiveError::Zenoh(e.to_string()))?;
            subs.push(sub);
        }
        let fetch = crate::link::robot_description_fetcher(session, cell);
        let f = feed.clone();
        let description = tokio::spawn(async move {
            loop {
                match fetch().await {
                    Ok(urdf) => match f.description(&urdf) {
                        Ok(()) => return,
                        Err(e) => {
                            f.invalid.fetch_add(1, Ordering::Relaxed);
                            tracing::warn!("Foxglove view: the site's robot description: {e}");
                        }
                    },
                    Err(e) => tracing::debug!("Foxglove view: {e}"),
                }
                tokio::time::sleep(DESCRIPTION_RETRY).await;
            }
        });
        let server = LiveServer::start(bind, hub).await?;
        Ok(Self {
            server,
            feed,
            cameras: camera_feed,
            _subs: subs,
            description,
        })
    }

    /// What the operator's camera hub feeds ([`crate::camera::CameraHub::add_sink`]).
    pub fn camera_sink(&self) -> Arc<dyn FrameSink> {
        self.cameras.clone()
    }

    /// The cameras served, by name.
    pub fn cameras(&self) -> Vec<CameraName> {
        self.cameras.cameras.iter().map(|c| c.0.clone()).collect()
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.server.local_addr()
    }

    /// What the server has done (viewers, frames queued and dropped).
    pub fn stats(&self) -> LiveStats {
        self.server.hub().stats()
    }

    /// Feedback payloads that did not decode as their message (not forwarded).
    pub fn invalid(&self) -> u64 {
        self.feed.invalid.load(Ordering::Relaxed)
    }
}

impl Drop for OperatorLive {
    fn drop(&mut self) {
        self.description.abort();
        self.server.shutdown();
    }
}
