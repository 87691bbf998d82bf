//! Cameras on the robot site (docs/CONTRACT.md §4, §6.5, §9; docs/CAMERA.md): `[[camera]]`
//! sources (a UVC camera, the simulated cell, a test pattern) encoded to H.264 on their own
//! threads and published on `teleop/{cell}/site/camera/{name}`, recorded, served to Foxglove, and
//! the delay from capture to a viewer's draw accounted for.
//!
//! - [`config`]: the `[[camera]]` keys and their checks.
//! - [`core`]: the pure decisions (frame schedule, keyframe rate limit, back-off, rates).
//! - [`ledger`]: the camera delay ledger from draw reports.
//! - [`sim_scene`]: the simulated cell as the `sim` camera draws it.
//! - [`source`]: the frame sources.
//! - [`stream`]: the capture and encoder threads.
//! - [`output`]: the site's outputs of an access unit (Zenoh, recorder, live view).
//!
//! The cell agent's control and driver threads never see a picture: the cameras read the
//! control thread's newest snapshot and nothing else.

pub mod config;
pub mod core;
pub mod ledger;
pub mod output;
pub mod sim_scene;
pub mod source;
pub mod stream;

pub use config::{CameraConfig, CameraSpec, SourceSpec};
pub use stream::{CameraHub, CameraNotice, CameraShared, CameraThreads};

use teleop_viz::camera::{CameraModel, CameraTopics};

/// The channel names and model of `spec` for the recorder and the live views.
pub fn model_of(spec: &CameraSpec) -> (CameraTopics, CameraModel) {
    let t = &spec.table;
    let k = teleop_camera::scene::Intrinsics::from_fov(t.width, t.height, t.fov_deg)
        .map(|k| k.k())
        .unwrap_or([f64::NAN; 9]);
    let q_base = teleop_camera::scene::CameraPose::from_xyz_rpy(spec.pose_m, spec.rpy_rad)
        .map(|p| p.q_xyzw())
        .unwrap_or([f64::NAN; 4]);
    (
        CameraTopics::of(spec.name.as_str()),
        CameraModel {
            width: t.width,
            height: t.height,
            k,
            p_base_m: spec.pose_m,
            q_base,
        },
    )
}
