//! teleop-operator: the operator-PC agent.
//!
//! - [`rosbridge`]: rosbridge v2 WebSocket server for the Unity ROS# client (and roslibpy).
//! - [`input`]: clutch, axis map, re-centre, scaling → `DeltaCommand`.
//! - [`link`]: the Zenoh side: liveliness, lease, clock queryable, e-stop, feedback forwarding.
//! - [`tasks`]: synthetic operator for the paper's 8 tasks (seeded, human-like).
//! - [`replay`]: recording and replay of raw VR input.
//! - [`predict`]: the predictive ghost (`/teleop/predicted_pose`), a pure model of the site.
//! - [`web`]: the browser page (`--web`): static assets and rosbridge on one origin.
//! - [`camera`]: the site's cameras to the page's viewers, rosbridge JPEG, draw reports.

pub mod camera;
pub mod check;
pub mod config;
pub mod foxglove;
pub mod input;
pub mod link;
pub mod predict;
pub mod replay;
pub mod rosbridge;
pub mod run;
pub mod tasks;
pub mod web;
