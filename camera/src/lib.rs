//! teleop-camera: the pictures Teleop streams from the cell.
//!
//! This crate owns the camera frame types, the frame sources that need no device (a moving test
//! pattern, a software render of the simulated cell), the conversion of V4L2 capture formats
//! (MJPEG, YUYV) to RGB, the capture-time code stamped into the pixels, and the H.264 encoder and
//! decoder. It must never do network or async I/O, never spawn threads, and never read a clock:
//! every time stamp is passed in. The site and the operator build their camera threads on it.
//!
//! - [`frame`]: [`frame::RgbFrame`], the one picture type every module exchanges.
//! - [`render`]: [`render::Renderer`], the software renderer of the simulated cell.
//! - [`scene`]: [`scene::Scene`] and the camera model (intrinsics, optical-frame pose, projection).

#![warn(missing_docs)]

pub mod frame;
pub mod render;
pub mod scene;
