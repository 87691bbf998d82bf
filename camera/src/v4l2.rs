//! The UVC camera source `v4l2:/dev/videoN`: opens a V4L2 capture device, picks MJPEG (else
//! YUYV) at the requested size and rate, and hands out RGB frames with their capture time.
//!
//! The device is driven through `moq-v4l` (the `v4l` crate's API with the kernel bindings checked
//! in, so no libclang is needed to build). Pixel conversion is [`crate::convert`]'s, through
//! [`convert_capture`]; this file adds only the device.
//!
//! Clocks: this is the one file of the crate that reads clocks. At [`V4l2Source::open`] it reads
//! `CLOCK_MONOTONIC`, the wall clock, then `CLOCK_MONOTONIC` again, once, and keeps
//! `wall - monotonic` (against the midpoint of the two monotonic reads). Each frame's `t_ns` is
//! then the kernel's buffer timestamp (for UVC, `CLOCK_MONOTONIC` at the start of exposure) plus
//! that offset, so a frame's time does not depend on when this process got round to it. A driver
//! whose buffers are not stamped with the monotonic clock gets the monotonic time at dequeue
//! instead (and [`CapturedFrame::kernel_timestamp`] says so). A wall-clock step after open is not
//! followed: reopen the device to pick it up.
//!
//! It never spawns threads and does no network I/O; [`V4l2Source::next_frame`] blocks on the
//! device for at most the timeout given at open.

use crate::convert::{self, ConvertError};
use crate::frame::RgbFrame;
use moq_v4l::buffer::{Flags, Type};
use moq_v4l::io::mmap::Stream;
use moq_v4l::io::traits::CaptureStream;
use moq_v4l::video::Capture;
use moq_v4l::video::capture::Parameters;
use moq_v4l::{Device, Format, FourCC};
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The prefix of a V4L2 source spec.
pub const SCHEME: &str = "v4l2:";
/// Buffers queued with the driver.
const BUFFERS: u32 = 4;

/// A capture format this source can convert.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureFormat {
    /// Motion JPEG: one baseline JPEG a frame.
    Mjpeg,
    /// YUYV 4:2:2, BT.601 limited range.
    Yuyv,
}

impl CaptureFormat {
    /// The V4L2 four-character code.
    pub fn fourcc(self) -> [u8; 4] {
        match self {
            Self::Mjpeg => *b"MJPG",
            Self::Yuyv => *b"YUYV",
        }
    }

    fn from_fourcc(code: [u8; 4]) -> Option<Self> {
        [Self::Mjpeg, Self::Yuyv]
            .into_iter()
            .find(|f| f.fourcc() == code)
    }
}

/// What to ask the camera for; the driver may give the nearest it has (see
/// [`V4l2Source::width`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CaptureRequest {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Frames a second.
    pub fps: u32,
    /// The longest [`V4l2Source::next_frame`] waits for a frame.
    pub timeout_ms: u32,
}

/// One captured frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CapturedFrame {
    /// The picture.
    pub frame: RgbFrame,
    /// Capture time, ns since the Unix epoch on this machine's wall clock.
    pub t_ns: u64,
    /// The driver's frame counter (gaps mean dropped frames).
    pub sequence: u32,
    /// True when `t_ns` comes from the kernel's monotonic buffer timestamp; false when the driver
    /// gave none and the dequeue time was used.
    pub kernel_timestamp: bool,
}

/// Why the camera could not be opened or read.
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    /// The source spec is not `v4l2:` followed by an absolute device path.
    #[error("camera source `{spec}` is not of the form `v4l2:/dev/videoN`")]
    BadSpec {
        /// The spec given.
        spec: String,
    },
    /// The device could not be opened.
    #[error("cannot open camera {}", path.display())]
    Open {
        /// The device path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// A device request failed.
    #[error("camera {}: {op} failed", path.display())]
    Device {
        /// The device path.
        path: PathBuf,
        /// The request.
        op: &'static str,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// The device is not a streaming video-capture device.
    #[error("{} is not a streaming V4L2 capture device (driver `{driver}`)", path.display())]
    NotCapture {
        /// The device path.
        path: PathBuf,
        /// The driver's name.
        driver: String,
    },
    /// The camera offers no format this source converts.
    #[error("camera {} offers neither MJPEG nor YUYV (it offers: {offered})", path.display())]
    NoFormat {
        /// The device path.
        path: PathBuf,
        /// The four-character codes it offers.
        offered: String,
    },
    /// No frame came within the timeout.
    #[error("camera {} gave no frame within {timeout_ms} ms", path.display())]
    Timeout {
        /// The device path.
        path: PathBuf,
        /// The timeout.
        timeout_ms: u32,
    },
    /// A frame could not be converted to RGB.
    #[error("camera {}: frame {sequence} could not be converted", path.display())]
    Convert {
        /// The device path.
        path: PathBuf,
        /// The driver's frame counter.
        sequence: u32,
        /// Why.
        #[source]
        source: ConvertError,
    },
    /// The driver flagged the buffer as corrupt.
    #[error("camera {}: the driver flagged frame {sequence} as corrupt", path.display())]
    CorruptFrame {
        /// The device path.
        path: PathBuf,
        /// The driver's frame counter.
        sequence: u32,
    },
    /// The frame's time is not representable as ns since the epoch.
    #[error("camera {}: frame {sequence} has a timestamp before the epoch", path.display())]
    BadTimestamp {
        /// The device path.
        path: PathBuf,
        /// The driver's frame counter.
        sequence: u32,
    },
}

/// The device path of a `v4l2:/dev/videoN` spec.
pub fn parse_spec(spec: &str) -> Result<PathBuf, V4l2Error> {
    match spec.strip_prefix(SCHEME) {
        Some(path) if path.starts_with('/') && path.len() > 1 => Ok(PathBuf::from(path)),
        _ => Err(V4l2Error::BadSpec {
            spec: spec.to_string(),
        }),
    }
}

/// The format to capture in, given the device's offered four-character codes: MJPEG if offered
/// (a UVC camera sends larger sizes at full rate only so over USB 2), else YUYV.
pub fn choose_format(offered: &[[u8; 4]]) -> Option<CaptureFormat> {
    [CaptureFormat::Mjpeg, CaptureFormat::Yuyv]
        .into_iter()
        .find(|f| offered.contains(&f.fourcc()))
}

/// Converts one captured buffer (`stride_bytes` a row for YUYV) to RGB; an MJPEG frame must
/// decode to `width` × `height`.
pub fn convert_capture(
    format: CaptureFormat,
    data: &[u8],
    width: u32,
    height: u32,
    stride_bytes: usize,
) -> Result<RgbFrame, ConvertError> {
    match format {
        CaptureFormat::Yuyv => convert::yuyv_to_rgb(data, width, height, stride_bytes),
        CaptureFormat::Mjpeg => {
            let frame = convert::mjpeg_to_rgb(data)?;
            if (frame.width, frame.height) != (width, height) {
                return Err(ConvertError::BadSize {
                    format: "MJPEG",
                    width: frame.width,
                    height: frame.height,
                    reason: "the frame is not the size the device was set to",
                });
            }
            Ok(frame)
        }
    }
}

/// A monotonic time (`sec`, `usec`, as in a V4L2 buffer) on the wall clock, in ns since the
/// epoch; `None` when that falls outside `u64`.
pub fn monotonic_to_wall_ns(sec: i64, usec: i64, wall_minus_mono_ns: i128) -> Option<u64> {
    let mono_ns = i128::from(sec) * 1_000_000_000 + i128::from(usec) * 1000;
    u64::try_from(mono_ns + wall_minus_mono_ns).ok()
}

fn monotonic_ns() -> i128 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    i128::from(t.tv_sec) * 1_000_000_000 + i128::from(t.tv_nsec)
}

/// `wall - monotonic` in ns, from one read of each clock (monotonic on both sides of the wall read).
fn wall_minus_monotonic_ns() -> i128 {
    let before = monotonic_ns();
    let wall = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128);
    let after = monotonic_ns();
    wall - (before + after) / 2
}

/// An open, streaming V4L2 capture device.
pub struct V4l2Source {
    path: PathBuf,
    format: CaptureFormat,
    width: u32,
    height: u32,
    stride_bytes: usize,
    timeout_ms: u32,
    wall_minus_mono_ns: i128,
    stream: Stream<'static>,
    _device: Device,
}

impl V4l2Source {
    /// Opens `spec` (`v4l2:/dev/videoN`), sets the format and rate and maps the buffers. The
    /// stream starts with the first [`V4l2Source::next_frame`].
    pub fn open(spec: &str, request: CaptureRequest) -> Result<Self, V4l2Error> {
        let path = parse_spec(spec)?;
        let device = Device::with_path(&path).map_err(|source| V4l2Error::Open {
            path: path.clone(),
            source,
        })?;
        let failed = |op: &'static str, path: &Path| {
            let path = path.to_path_buf();
            move |source| V4l2Error::Device { path, op, source }
        };
        let caps = device
            .query_caps()
            .map_err(failed("querying capabilities", &path))?;
        let needed =
            moq_v4l::capability::Flags::VIDEO_CAPTURE | moq_v4l::capability::Flags::STREAMING;
        if !caps.capabilities.contains(needed) {
            return Err(V4l2Error::NotCapture {
                path,
                driver: caps.driver,
            });
        }
        let offered: Vec<[u8; 4]> = device
            .enum_formats()
            .map_err(failed("listing formats", &path))?
            .iter()
            .map(|d| d.fourcc.repr)
            .collect();
        let Some(wanted) = choose_format(&offered) else {
            let offered = offered
                .iter()
                .map(|c| String::from_utf8_lossy(c).into_owned())
                .collect::<Vec<_>>()
                .join(", ");
            return Err(V4l2Error::NoFormat { path, offered });
        };
        let asked = Format::new(request.width, request.height, FourCC::new(&wanted.fourcc()));
        let got = device
            .set_format(&asked)
            .map_err(failed("setting the format", &path))?;
        let Some(format) = CaptureFormat::from_fourcc(got.fourcc.repr) else {
            return Err(V4l2Error::NoFormat {
                path,
                offered: String::from_utf8_lossy(&got.fourcc.repr).into_owned(),
            });
        };
        if request.fps > 0 {
            device
                .set_params(&Parameters::with_fps(request.fps))
                .map_err(failed("setting the frame rate", &path))?;
        }
        let mut stream = Stream::with_buffers(&device, Type::VideoCapture, BUFFERS)
            .map_err(failed("mapping the buffers", &path))?;
        stream.set_timeout(Duration::from_millis(u64::from(request.timeout_ms.max(1))));
        Ok(Self {
            format,
            width: got.width,
            height: got.height,
            stride_bytes: got.stride as usize,
            timeout_ms: request.timeout_ms.max(1),
            wall_minus_mono_ns: wall_minus_monotonic_ns(),
            stream,
            _device: device,
            path,
        })
    }

    /// The format the device captures in.
    pub fn format(&self) -> CaptureFormat {
        self.format
    }

    /// Frame width the driver settled on.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Frame height the driver settled on.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Waits (at most the timeout) for the next frame and converts it.
    pub fn next_frame(&mut self) -> Result<CapturedFrame, V4l2Error> {
        let (path, timeout_ms) = (&self.path, self.timeout_ms);
        let (buffer, meta) = self.stream.next().map_err(|source| {
            if source.kind() == io::ErrorKind::TimedOut {
                V4l2Error::Timeout {
                    path: path.clone(),
                    timeout_ms,
                }
            } else {
                V4l2Error::Device {
                    path: path.clone(),
                    op: "dequeuing a frame",
                    source,
                }
            }
        })?;
        let sequence = meta.sequence;
        if meta.flags.contains(Flags::ERROR) {
            return Err(V4l2Error::CorruptFrame {
                path: path.clone(),
                sequence,
            });
        }
        let used = (meta.bytesused as usize).min(buffer.len());
        let kernel_timestamp = meta.flags & Flags::TIMESTAMP_MASK == Flags::TIMESTAMP_MONOTONIC;
        let t_ns = if kernel_timestamp {
            monotonic_to_wall_ns(
                meta.timestamp.sec,
                meta.timestamp.usec,
                self.wall_minus_mono_ns,
            )
        } else {
            u64::try_from(monotonic_ns() + self.wall_minus_mono_ns).ok()
        }
        .ok_or_else(|| V4l2Error::BadTimestamp {
            path: path.clone(),
            sequence,
        })?;
        let frame = convert_capture(
            self.format,
            &buffer[..used],
            self.width,
            self.height,
            self.stride_bytes,
        )
        .map_err(|source| V4l2Error::Convert {
            path: path.clone(),
            sequence,
            source,
        })?;
        Ok(CapturedFrame {
            frame,
            t_ns,
            sequence,
            kernel_timestamp,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BARS_YUYV: &[u8] = include_bytes!("../tests/fixtures/bars_128x32.yuyv");
    const BARS_MJPEG_NO_DHT: &[u8] = include_bytes!("../tests/fixtures/bars_128x32_no_dht.jpg");

    fn request() -> CaptureRequest {
        CaptureRequest {
            width: 640,
            height: 480,
            fps: 30,
            timeout_ms: 1000,
        }
    }

    #[test]
    fn a_missing_device_is_a_typed_error_naming_the_path() {
        let spec = "v4l2:/dev/video-teleop-absent-97";
        match V4l2Source::open(spec, request()) {
            Err(V4l2Error::Open { path, source }) => {
                assert_eq!(path, Path::new("/dev/video-teleop-absent-97"));
                assert_eq!(source.kind(), io::ErrorKind::NotFound);
            }
            Err(other) => panic!("{other}"),
            Ok(_) => panic!("opened a device that does not exist"),
        }
        let message = V4l2Source::open(spec, request()).err().unwrap().to_string();
        assert!(message.contains("/dev/video-teleop-absent-97"), "{message}");
    }

    #[test]
    fn a_file_that_is_not_a_device_is_refused_with_its_path() {
        // /dev/null opens, but answers no V4L2 request.
        match V4l2Source::open("v4l2:/dev/null", request()) {
            Err(V4l2Error::Device { path, op, .. }) => {
                assert_eq!(path, Path::new("/dev/null"));
                assert_eq!(op, "querying capabilities");
            }
            Err(other) => panic!("{other}"),
            Ok(_) => panic!("/dev/null streamed"),
        }
    }

    #[test]
    fn specs_are_parsed_strictly() {
        assert_eq!(
            parse_spec("v4l2:/dev/video0").unwrap(),
            Path::new("/dev/video0")
        );
        for bad in [
            "/dev/video0",
            "v4l2:",
            "v4l2:/",
            "v4l2:dev/video0",
            "pattern",
            "V4L2:/dev/x",
        ] {
            assert!(
                matches!(parse_spec(bad), Err(V4l2Error::BadSpec { .. })),
                "{bad}"
            );
        }
        let message = parse_spec("v4l2:video0").unwrap_err().to_string();
        assert!(message.contains("v4l2:video0"), "{message}");
    }

    #[test]
    fn mjpeg_is_preferred_and_yuyv_is_the_fallback() {
        assert_eq!(
            choose_format(&[*b"YUYV", *b"MJPG"]),
            Some(CaptureFormat::Mjpeg)
        );
        assert_eq!(
            choose_format(&[*b"YUYV", *b"H264"]),
            Some(CaptureFormat::Yuyv)
        );
        assert_eq!(choose_format(&[*b"H264", *b"NV12"]), None);
        assert_eq!(
            CaptureFormat::from_fourcc(*b"MJPG"),
            Some(CaptureFormat::Mjpeg)
        );
        assert_eq!(CaptureFormat::from_fourcc(*b"NV12"), None);
    }

    #[test]
    fn captured_buffers_go_through_the_tested_conversions() {
        let yuyv = convert_capture(CaptureFormat::Yuyv, BARS_YUYV, 128, 32, 256).unwrap();
        assert_eq!(yuyv, convert::yuyv_to_rgb(BARS_YUYV, 128, 32, 256).unwrap());
        let mjpeg = convert_capture(CaptureFormat::Mjpeg, BARS_MJPEG_NO_DHT, 128, 32, 0).unwrap();
        assert_eq!(mjpeg, convert::mjpeg_to_rgb(BARS_MJPEG_NO_DHT).unwrap());
        // A JPEG of another size than the device was set to is refused.
        assert!(matches!(
            convert_capture(CaptureFormat::Mjpeg, BARS_MJPEG_NO_DHT, 640, 480, 0),
            Err(ConvertError::BadSize { .. })
        ));
        // A short YUYV buffer (a frame cut off by the driver) is refused.
        assert!(matches!(
            convert_capture(CaptureFormat::Yuyv, &BARS_YUYV[..4000], 128, 32, 256),
            Err(ConvertError::Truncated { .. })
        ));
    }

    #[test]
    fn buffer_times_map_to_the_wall_clock_with_the_open_time_offset() {
        let offset = 1_765_530_000_000_000_000i128 - 5_000_000_000;
        assert_eq!(
            monotonic_to_wall_ns(5, 0, offset),
            Some(1_765_530_000_000_000_000)
        );
        assert_eq!(
            monotonic_to_wall_ns(6, 250_000, offset),
            Some(1_765_530_001_250_000_000)
        );
        assert_eq!(monotonic_to_wall_ns(0, 0, -1), None);
        assert_eq!(monotonic_to_wall_ns(i64::MAX, 0, 0), None);
        // The offset measured here puts "now" on the monotonic clock at about the wall time.
        let offset = wall_minus_monotonic_ns();
        let now = monotonic_ns();
        let wall = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .as_nanos() as i128;
        let mapped = i128::from(
            monotonic_to_wall_ns(
                (now / 1_000_000_000) as i64,
                ((now % 1_000_000_000) / 1000) as i64,
                offset,
            )
            .unwrap(),
        );
        assert!((mapped - wall).abs() < 1_000_000_000, "{mapped} vs {wall}");
    }
}
