//! teleop-camera: the pictures Teleop streams from the cell.
//!
//! This crate owns the camera frame types, the frame sources that need no device (a moving test
//! pattern, a software render of the simulated cell), the conversion of V4L2 capture formats
//! (MJPEG, YUYV) to RGB, the capture-time code stamped into the pixels, and the H.264 encoder and
//! decoder. It must never do network or async I/O, never spawn threads, and never read a clock:
//! every time stamp is passed in. The one exception is [`v4l2`], which reads the wall and
//! monotonic clocks once when it opens a device, to put the kernel's frame times on the wall
//! clock. The site and the operator build their camera threads on it.
//!
//! - [`frame`]: [`frame::RgbFrame`], the one picture type every module exchanges.
//! - [`render`]: [`render::Renderer`], the software renderer of the simulated cell.
//! - [`scene`]: [`scene::Scene`] and the camera model (intrinsics, optical-frame pose, projection).

#![warn(missing_docs)]

/// The capture-time code written into (and read back from) the top rows of a picture.
pub mod code;
/// Pixel formats: YUYV and MJPEG to RGB, RGB to and from I420.
pub mod convert;
pub mod frame;
/// H.264 encoder and decoder (OpenH264), NAL unit types, the WebCodecs codec string.
pub mod h264;
/// RGB to JPEG, for still-picture viewers.
pub mod jpeg;
/// The moving test pattern, a frame source without a device.
pub mod pattern;
pub mod render;
pub mod scene;
/// The UVC camera source `v4l2:/dev/videoN`.
pub mod v4l2;
