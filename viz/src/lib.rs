//! teleop-viz: the Foxglove view of a teleop session (docs/CONTRACT.md §9).
//!
//! - [`channels`]: the one table of topics, schema names and JSON schemas that the MCAP recorder
//!   and both live servers use, so a layout made on a recording works live and vice versa.
//! - [`derive`]: the messages (PoseInFrame, JointState, Wrench, FrameTransforms from the URDF,
//!   the robot description), pure functions used by every producer.
//! - [`server`]: the `foxglove.websocket.v1` live server with bounded per-viewer queues.
//! - [`FoxgloveConfig`]: the `[foxglove]` section both agents' configs carry.
//!
//! No operator, plotting or thread-pool code: the cell-PC deploy build links this crate.

pub mod camera;
pub mod channels;
pub mod derive;
pub mod schemas;
pub mod server;

use std::net::SocketAddr;

pub use channels::{ChannelSpec, Topic};
pub use derive::TfTree;
pub use server::{ExtraChannel, Hub, LiveServer, LiveStats};

/// `[foxglove]`: the live Foxglove WebSocket view, off unless `bind` is set.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FoxgloveConfig {
    /// Listen address, e.g. `127.0.0.1:8765` (Foxglove's default port); absent = off.
    pub bind: Option<SocketAddr>,
}
