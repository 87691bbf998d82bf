//! Frame sources behind one interface: the moving test pattern, the render of the simulated
//! cell, and a UVC camera. Each returns a picture with its capture time on the site's wall clock.
//!
//! Owns: opening a source from its spec, and turning one due frame into a picture.
//! Must never: sleep to pace frames (the capture thread's [`super::core::FramePacer`] does), or
//! keep a failed device open (the capture thread reopens it after its back-off).

use std::sync::Arc;

use teleop_camera::frame::RgbFrame;
use teleop_camera::pattern::PatternSource;
use teleop_camera::render::Renderer;
use teleop_camera::scene::{CameraPose, Intrinsics, Scene};
use teleop_camera::v4l2::{CaptureRequest, V4l2Source};

use super::config::{CameraSpec, SourceSpec};
use super::sim_scene::SimScene;
use crate::site::control::ControlShared;

/// A source that failed; the capture thread reports it and retries.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SourceError {
    /// The pattern cannot be made at this size.
    #[error("pattern: {0}")]
    Pattern(#[from] teleop_camera::pattern::PatternError),
    /// The camera model is refused.
    #[error("camera model: {0}")]
    Camera(#[from] teleop_camera::scene::CameraError),
    /// The cell cannot be drawn.
    #[error("scene: {0}")]
    Scene(#[from] super::sim_scene::SimSceneError),
    /// The UVC device.
    #[error("{0}")]
    V4l2(#[from] teleop_camera::v4l2::V4l2Error),
    /// The simulator source needs the control thread's joints and has none to read.
    #[error("no measured joints to draw the arm from")]
    NoJoints,
    /// The picture's size is not the configured one.
    #[error("the device gives {got_w}x{got_h}, the camera is configured for {want_w}x{want_h}")]
    Size {
        /// Given width.
        got_w: u32,
        /// Given height.
        got_h: u32,
        /// Configured width.
        want_w: u32,
        /// Configured height.
        want_h: u32,
    },
}

/// One picture and when it was taken (site wall clock, ns).
#[derive(Debug)]
pub struct Captured {
    /// The picture.
    pub frame: RgbFrame,
    /// Capture time.
    pub t_ns: u64,
}

/// A frame source.
pub enum Source {
    /// The moving test pattern.
    Pattern(PatternSource),
    /// The simulated cell.
    Sim(Box<SimSource>),
    /// A UVC camera.
    V4l2(Box<V4l2Source>),
}

impl std::fmt::Debug for Source {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Pattern(_) => "Source::Pattern",
            Self::Sim(_) => "Source::Sim",
            Self::V4l2(_) => "Source::V4l2",
        })
    }
}

/// The simulated cell's camera: the scene, a renderer and the joints to pose the arm from.
pub struct SimSource {
    scene: SimScene,
    renderer: Renderer,
    items: Scene,
    joints: Arc<ControlShared>,
}

/// What a source needs besides its spec.
#[derive(Clone)]
pub struct SourceContext {
    /// The URDF text (the arm of the `sim` source).
    pub urdf: String,
    /// The simulator's world (the table and boxes of the `sim` source).
    pub world: crate::melfa::sim::World,
    /// The control thread's snapshots (the measured joints of the `sim` source).
    pub joints: Option<Arc<ControlShared>>,
}

impl Source {
    /// Opens the source of `spec`.
    pub fn open(spec: &CameraSpec, ctx: &SourceContext) -> Result<Self, SourceError> {
        let t = &spec.table;
        match &spec.source {
            SourceSpec::Pattern => Ok(Self::Pattern(PatternSource::new(t.width, t.height)?)),
            SourceSpec::Sim => {
                let k = Intrinsics::from_fov(t.width, t.height, t.fov_deg)?;
                let pose = CameraPose::from_xyz_rpy(spec.pose_m, spec.rpy_rad)?;
                Ok(Self::Sim(Box::new(SimSource {
                    scene: SimScene::new(&ctx.urdf, &ctx.world)?,
                    renderer: Renderer::new(k, pose)?,
                    items: Scene {
                        items: Vec::new(),
                        background_rgb: [0; 3],
                        light_dir_base: [0.0, 0.0, -1.0],
                    },
                    joints: ctx.joints.clone().ok_or(SourceError::NoJoints)?,
                })))
            }
            SourceSpec::V4l2(path) => {
                let v = V4l2Source::open(
                    &format!("v4l2:{}", path.display()),
                    CaptureRequest {
                        width: t.width,
                        height: t.height,
                        fps: t.fps,
                        timeout_ms: 1000,
                    },
                )?;
                if (v.width(), v.height()) != (t.width, t.height) {
                    return Err(SourceError::Size {
                        got_w: v.width(),
                        got_h: v.height(),
                        want_w: t.width,
                        want_h: t.height,
                    });
                }
                Ok(Self::V4l2(Box::new(v)))
            }
        }
    }

    /// Whether [`Source::capture`] blocks until the device has a frame (then the capture thread
    /// does not pace it).
    pub fn paced_by_device(&self) -> bool {
        matches!(self, Self::V4l2(_))
    }

    /// The next picture. `now_wall_ns` is the site's wall clock now: the capture time of the
    /// pictures this process makes (a device stamps its own).
    pub fn capture(&mut self, now_wall_ns: u64) -> Result<Captured, SourceError> {
        match self {
            Self::Pattern(p) => Ok(Captured {
                frame: p.frame(now_wall_ns),
                t_ns: now_wall_ns,
            }),
            Self::Sim(s) => {
                let snap = s.joints.latest().ok_or(SourceError::NoJoints)?;
                s.scene.scene(&snap.q_meas_rad, &mut s.items);
                let k = s.renderer.intrinsics();
                let mut frame = RgbFrame::black(k.width, k.height);
                s.renderer.render(&s.items, &mut frame);
                // The renderer made the picture at the configured size, which the config check
                // keeps at least 160 px wide: the code always fits.
                let _ = teleop_camera::code::stamp(&mut frame, now_wall_ns);
                Ok(Captured {
                    frame,
                    t_ns: now_wall_ns,
                })
            }
            Self::V4l2(v) => {
                let c = v.next_frame()?;
                Ok(Captured {
                    frame: c.frame,
                    t_ns: c.t_ns,
                })
            }
        }
    }
}
