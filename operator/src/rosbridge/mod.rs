//! rosbridge v2 WebSocket server for the Unity ROS# client (and roslibpy), docs/CONTRACT.md §7.
//!
//! - [`frame`]: the pure per-client protocol state machine ([`frame::handle_frame`]).
//! - [`msgs`]: ROS message JSON shapes in and out (ROS 1 and ROS 2 header styles).
//! - [`outbox`]: per-client bounded, newest-wins outbound queues with throttling.
//! - [`server`]: the tokio WebSocket server and the [`Bridge`] publishing handle.

pub mod frame;
pub mod msgs;
pub mod outbox;
pub mod server;

pub use frame::{Inbound, InboundKind, OutboundKind, TopicTable};
pub use msgs::HeaderStyle;
pub use server::{
    Bridge, BridgeError, BridgeServer, BridgeSettings, BridgeStats, ClientEvent, ClientEventKind,
    ParamFetcher, ParamFuture,
};
