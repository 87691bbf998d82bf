//! RGB to JPEG (baseline, JFIF), for viewers that take still pictures, such as a ROS
//! `sensor_msgs/CompressedImage` (`format: "jpeg"`). Encoding is done by the pure-Rust
//! `jpeg-encoder` crate; this module only checks its inputs and maps its errors. It does no I/O.

use crate::frame::RgbFrame;

/// The largest picture side JPEG can state (its header fields are 16 bits).
pub const MAX_SIDE_PX: u32 = u16::MAX as u32;

/// Why a picture could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum JpegError {
    /// The quality is outside 1..=100.
    #[error("JPEG quality must be in 1..=100, got {0}")]
    Quality(u8),
    /// The picture's size cannot be a JPEG's, or its buffer does not match it.
    #[error("a {width}x{height} RGB picture with {len} bytes cannot be encoded: {reason}")]
    BadFrame {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// Bytes in the buffer.
        len: usize,
        /// What is wrong.
        reason: &'static str,
    },
    /// The encoder failed.
    #[error("JPEG encoding failed")]
    Encode(#[source] jpeg_encoder::EncodingError),
}

/// Encodes `frame` as a baseline JPEG at `quality` (1..=100; 4:2:0 chroma below 90, 4:4:4 from
/// 90 up, as the encoder chooses).
pub fn encode(frame: &RgbFrame, quality: u8) -> Result<Vec<u8>, JpegError> {
    if !(1..=100).contains(&quality) {
        return Err(JpegError::Quality(quality));
    }
    let (width, height, len) = (frame.width, frame.height, frame.data.len());
    let bad = |reason| JpegError::BadFrame {
        width,
        height,
        len,
        reason,
    };
    if width == 0 || height == 0 {
        return Err(bad("zero width or height"));
    }
    if width > MAX_SIDE_PX || height > MAX_SIDE_PX {
        return Err(bad("a side is over 65535 pixels"));
    }
    if len != 3 * width as usize * height as usize {
        return Err(bad("the buffer is not 3 * width * height bytes"));
    }
    let mut out = Vec::with_capacity(len / 8);
    let encoder = jpeg_encoder::Encoder::new(&mut out, quality);
    encoder
        .encode(
            &frame.data,
            width as u16,
            height as u16,
            jpeg_encoder::ColorType::Rgb,
        )
        .map_err(JpegError::Encode)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::code;
    use crate::convert::mjpeg_to_rgb;
    use crate::pattern::PatternSource;

    fn mean_abs_diff(a: &RgbFrame, b: &RgbFrame) -> f64 {
        let sum: u64 = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| u64::from(x.abs_diff(*y)))
            .sum();
        sum as f64 / a.data.len() as f64
    }

    #[test]
    fn a_pattern_frame_round_trips_through_the_mjpeg_decoder() {
        let source = PatternSource::new(640, 480).unwrap();
        let t_ns = 1_765_530_000_987_654_321;
        let frame = source.frame(t_ns);
        let mut last_size = usize::MAX;
        for quality in [95, 80, 50] {
            let jpeg = encode(&frame, quality).unwrap();
            assert_eq!(&jpeg[..2], &[0xFF, 0xD8], "starts with SOI");
            assert_eq!(&jpeg[jpeg.len() - 2..], &[0xFF, 0xD9], "ends with EOI");
            assert!(jpeg.len() < last_size, "lower quality, smaller file");
            last_size = jpeg.len();
            let back = mjpeg_to_rgb(&jpeg).unwrap();
            assert_eq!((back.width, back.height), (640, 480));
            let diff = mean_abs_diff(&frame, &back);
            assert!(diff < 4.0, "quality {quality}: mean channel error {diff}");
            // The capture-time code survives JPEG too.
            assert_eq!(code::read_rgb(&back), Some(t_ns), "quality {quality}");
        }
    }

    #[test]
    fn bad_quality_and_bad_frames_are_refused() {
        let frame = RgbFrame::black(16, 16);
        assert!(matches!(encode(&frame, 0), Err(JpegError::Quality(0))));
        assert!(matches!(encode(&frame, 101), Err(JpegError::Quality(101))));
        assert!(matches!(
            encode(&RgbFrame::black(0, 4), 80),
            Err(JpegError::BadFrame { .. })
        ));
        let mut short = RgbFrame::black(16, 16);
        short.data.pop();
        assert!(matches!(
            encode(&short, 80),
            Err(JpegError::BadFrame { len: 767, .. })
        ));
        let huge = RgbFrame {
            width: 70_000,
            height: 1,
            data: vec![0; 210_000],
        };
        assert!(matches!(encode(&huge, 80), Err(JpegError::BadFrame { .. })));
    }
}
