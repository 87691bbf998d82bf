//! Pixel-format conversion: the V4L2 capture formats (YUYV 4:2:2, MJPEG) to RGB, and RGB to and
//! from planar I420 (what the H.264 encoder takes and the decoder gives).
//!
//! YUV here is BT.601 with limited ("studio") range, Y in [16, 235] and U, V in [16, 240]: what
//! UVC cameras deliver as YUYV and what the H.264 stream signals in its VUI. MJPEG is decoded by
//! zune-jpeg (JPEG's own full-range YCbCr, converted by the decoder). Every input is checked
//! against its stated size: short, truncated or corrupt input gives a [`ConvertError`], never a
//! panic. This module does no I/O and reads no clock.

use crate::frame::RgbFrame;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;

/// The largest MJPEG picture side accepted (UVC cameras stop well below).
pub const MAX_JPEG_SIDE_PX: usize = 8192;

/// Why a picture could not be converted.
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    /// The buffer is shorter than its stated size needs.
    #[error("a {width}x{height} {format} picture needs {needed} bytes, the buffer holds {got}")]
    Truncated {
        /// The input format.
        format: &'static str,
        /// Stated width in pixels.
        width: u32,
        /// Stated height in pixels.
        height: u32,
        /// Bytes the stated size needs.
        needed: usize,
        /// Bytes given.
        got: usize,
    },
    /// The stated size cannot be in this format (zero, odd where it must be even, a stride
    /// shorter than a row).
    #[error("{format}: {width}x{height} is not a valid size: {reason}")]
    BadSize {
        /// The format.
        format: &'static str,
        /// Stated width in pixels.
        width: u32,
        /// Stated height in pixels.
        height: u32,
        /// What is wrong.
        reason: &'static str,
    },
    /// The JPEG decoder refused the data.
    #[error("MJPEG frame could not be decoded")]
    Jpeg(#[source] zune_jpeg::errors::DecodeErrors),
    /// The JPEG decoded, but not to a whole RGB picture.
    #[error("MJPEG frame decoded to {got} bytes for {width}x{height} RGB")]
    JpegOutput {
        /// Decoded width in pixels.
        width: usize,
        /// Decoded height in pixels.
        height: usize,
        /// Bytes decoded.
        got: usize,
    },
}

/// A planar 4:2:0 picture, BT.601 limited range, rows packed with no padding: `y` is
/// `width * height` bytes, `u` and `v` are `(width / 2) * (height / 2)` each. Width and height
/// are even.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct I420Frame {
    /// Width in pixels (even).
    pub width: u32,
    /// Height in pixels (even).
    pub height: u32,
    /// Luma, `width` bytes a row.
    pub y: Vec<u8>,
    /// Cb, `width / 2` bytes a row.
    pub u: Vec<u8>,
    /// Cr, `width / 2` bytes a row.
    pub v: Vec<u8>,
}

impl I420Frame {
    /// Copies strided planes (a decoder's buffers), each given as `(data, stride)`, into a
    /// packed frame.
    pub fn from_planes(
        width: u32,
        height: u32,
        y: (&[u8], usize),
        u: (&[u8], usize),
        v: (&[u8], usize),
    ) -> Result<Self, ConvertError> {
        check_even("I420", width, height)?;
        let (w, h) = (width as usize, height as usize);
        let y = copy_plane(y, w, h, width, height)?;
        let u = copy_plane(u, w / 2, h / 2, width, height)?;
        let v = copy_plane(v, w / 2, h / 2, width, height)?;
        Ok(Self {
            width,
            height,
            y,
            u,
            v,
        })
    }

    /// Checks that the size is even and the planes are exactly as long as it needs.
    pub fn validate(&self) -> Result<(), ConvertError> {
        check_even("I420", self.width, self.height)?;
        let luma = self.width as usize * self.height as usize;
        let needed = luma + luma / 2;
        let got = self.y.len() + self.u.len() + self.v.len();
        if self.y.len() != luma || self.u.len() != luma / 4 || self.v.len() != luma / 4 {
            return Err(ConvertError::Truncated {
                format: "I420",
                width: self.width,
                height: self.height,
                needed,
                got,
            });
        }
        Ok(())
    }
}

/// Copies `rows` rows of `row_len` bytes from a plane with `stride` bytes a row.
fn copy_plane(
    (data, stride): (&[u8], usize),
    row_len: usize,
    rows: usize,
    width: u32,
    height: u32,
) -> Result<Vec<u8>, ConvertError> {
    if stride < row_len {
        return Err(ConvertError::BadSize {
            format: "I420",
            width,
            height,
            reason: "a plane's stride is shorter than its row",
        });
    }
    let needed = if rows == 0 {
        0
    } else {
        stride * (rows - 1) + row_len
    };
    if data.len() < needed {
        return Err(ConvertError::Truncated {
            format: "I420",
            width,
            height,
            needed,
            got: data.len(),
        });
    }
    let mut out = Vec::with_capacity(row_len * rows);
    for r in 0..rows {
        out.extend_from_slice(&data[r * stride..r * stride + row_len]);
    }
    Ok(out)
}

fn check_even(format: &'static str, width: u32, height: u32) -> Result<(), ConvertError> {
    let reason = if width == 0 || height == 0 {
        "zero width or height"
    } else if width % 2 != 0 || height % 2 != 0 {
        "4:2:0 needs an even width and height"
    } else {
        return Ok(());
    };
    Err(ConvertError::BadSize {
        format,
        width,
        height,
        reason,
    })
}

// BT.601 in 16.16 fixed point, derived from Kr, Kb and the limited-range scales (219 for luma,
// 224 for chroma, over 255).
const KR: f64 = 0.299;
const KB: f64 = 0.114;
const KG: f64 = 1.0 - KR - KB;
const Y_RANGE: f64 = 219.0 / 255.0;
const C_RANGE: f64 = 224.0 / 255.0;

/// `x` in 16.16 fixed point, rounded to nearest.
const fn fix(x: f64) -> i32 {
    if x >= 0.0 {
        (x * 65536.0 + 0.5) as i32
    } else {
        -((-x * 65536.0 + 0.5) as i32)
    }
}

const Y_R: i32 = fix(KR * Y_RANGE);
const Y_G: i32 = fix(KG * Y_RANGE);
const Y_B: i32 = fix(KB * Y_RANGE);
const U_R: i32 = fix(-KR / (2.0 * (1.0 - KB)) * C_RANGE);
const U_G: i32 = fix(-KG / (2.0 * (1.0 - KB)) * C_RANGE);
const U_B: i32 = fix(0.5 * C_RANGE);
const V_R: i32 = fix(0.5 * C_RANGE);
const V_G: i32 = fix(-KG / (2.0 * (1.0 - KR)) * C_RANGE);
const V_B: i32 = fix(-KB / (2.0 * (1.0 - KR)) * C_RANGE);

const R_V: i32 = fix(2.0 * (1.0 - KR) / C_RANGE);
const G_U: i32 = fix(2.0 * (1.0 - KB) * KB / KG / C_RANGE);
const G_V: i32 = fix(2.0 * (1.0 - KR) * KR / KG / C_RANGE);
const B_U: i32 = fix(2.0 * (1.0 - KB) / C_RANGE);
const Y_SCALE: i32 = fix(1.0 / Y_RANGE);

const HALF: i32 = 1 << 15;

fn clamp_u8(x: i32) -> u8 {
    x.clamp(0, 255) as u8
}

fn luma(r: i32, g: i32, b: i32) -> u8 {
    clamp_u8(16 + ((Y_R * r + Y_G * g + Y_B * b + HALF) >> 16))
}

/// Cb and Cr of an RGB value (or of the sum of `n` RGB values, with `n` = 1 << `shift`).
fn chroma(r: i32, g: i32, b: i32, shift: u32) -> (u8, u8) {
    let round = HALF << shift;
    let u = 128 + ((U_R * r + U_G * g + U_B * b + round) >> (16 + shift));
    let v = 128 + ((V_R * r + V_G * g + V_B * b + round) >> (16 + shift));
    (clamp_u8(u), clamp_u8(v))
}

/// RGB of a limited-range BT.601 YUV value.
fn yuv_to_rgb_px(y: u8, u: u8, v: u8) -> [u8; 3] {
    let c = Y_SCALE * (i32::from(y) - 16);
    let d = i32::from(u) - 128;
    let e = i32::from(v) - 128;
    [
        clamp_u8((c + R_V * e + HALF) >> 16),
        clamp_u8((c - G_U * d - G_V * e + HALF) >> 16),
        clamp_u8((c + B_U * d + HALF) >> 16),
    ]
}

/// Converts a YUYV (YUY2, 4:2:2: Y0 U Y1 V for each pair of pixels) capture with `stride_bytes`
/// a row (V4L2's `bytesperline`, at least `2 * width`) to RGB.
pub fn yuyv_to_rgb(
    data: &[u8],
    width: u32,
    height: u32,
    stride_bytes: usize,
) -> Result<RgbFrame, ConvertError> {
    const FORMAT: &str = "YUYV";
    if width == 0 || height == 0 || width % 2 != 0 {
        return Err(ConvertError::BadSize {
            format: FORMAT,
            width,
            height,
            reason: "YUYV needs a non-zero even width and a non-zero height",
        });
    }
    let row_bytes = 2 * width as usize;
    if stride_bytes < row_bytes {
        return Err(ConvertError::BadSize {
            format: FORMAT,
            width,
            height,
            reason: "the stride is shorter than 2 * width",
        });
    }
    let needed = stride_bytes * (height as usize - 1) + row_bytes;
    if data.len() < needed {
        return Err(ConvertError::Truncated {
            format: FORMAT,
            width,
            height,
            needed,
            got: data.len(),
        });
    }
    let mut out = Vec::with_capacity(3 * width as usize * height as usize);
    for row in data.chunks(stride_bytes).take(height as usize) {
        for quad in row[..row_bytes].chunks_exact(4) {
            let (y0, u, y1, v) = (quad[0], quad[1], quad[2], quad[3]);
            out.extend_from_slice(&yuv_to_rgb_px(y0, u, v));
            out.extend_from_slice(&yuv_to_rgb_px(y1, u, v));
        }
    }
    Ok(RgbFrame {
        width,
        height,
        data: out,
    })
}

/// Decodes one MJPEG capture (a baseline JPEG; the Huffman tables UVC cameras leave out are the
/// standard ones and are filled in) to RGB. Truncated data is an error, not a grey-filled picture.
pub fn mjpeg_to_rgb(data: &[u8]) -> Result<RgbFrame, ConvertError> {
    let options = DecoderOptions::new_safe()
        .set_strict_mode(true)
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_max_width(MAX_JPEG_SIDE_PX)
        .set_max_height(MAX_JPEG_SIDE_PX);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(data), options);
    let pixels = decoder.decode().map_err(ConvertError::Jpeg)?;
    let (width, height) = decoder.dimensions().unwrap_or((0, 0));
    if width == 0 || height == 0 || pixels.len() != 3 * width * height {
        return Err(ConvertError::JpegOutput {
            width,
            height,
            got: pixels.len(),
        });
    }
    Ok(RgbFrame {
        // Both sides are at most MAX_JPEG_SIDE_PX, so they fit.
        width: width as u32,
        height: height as u32,
        data: pixels,
    })
}

/// Converts RGB to I420 (each chroma sample from the mean of its 2x2 pixels).
pub fn rgb_to_i420(frame: &RgbFrame) -> Result<I420Frame, ConvertError> {
    let (width, height) = (frame.width, frame.height);
    check_even("RGB for I420", width, height)?;
    let (w, h) = (width as usize, height as usize);
    if frame.data.len() != 3 * w * h {
        return Err(ConvertError::Truncated {
            format: "RGB",
            width,
            height,
            needed: 3 * w * h,
            got: frame.data.len(),
        });
    }
    let mut y_plane = vec![0u8; w * h];
    let mut u_plane = vec![0u8; w * h / 4];
    let mut v_plane = vec![0u8; w * h / 4];
    let rgb = &frame.data;
    for cy in 0..h / 2 {
        let top = &rgb[6 * cy * w..6 * cy * w + 3 * w];
        let bottom = &rgb[(6 * cy + 3) * w..(6 * cy + 3) * w + 3 * w];
        for cx in 0..w / 2 {
            let (mut sr, mut sg, mut sb) = (0, 0, 0);
            for (dy, row) in [top, bottom].into_iter().enumerate() {
                for dx in 0..2 {
                    let p = &row[3 * (2 * cx + dx)..3 * (2 * cx + dx) + 3];
                    let (r, g, b) = (i32::from(p[0]), i32::from(p[1]), i32::from(p[2]));
                    y_plane[(2 * cy + dy) * w + 2 * cx + dx] = luma(r, g, b);
                    sr += r;
                    sg += g;
                    sb += b;
                }
            }
            let (u, v) = chroma(sr, sg, sb, 2);
            u_plane[cy * (w / 2) + cx] = u;
            v_plane[cy * (w / 2) + cx] = v;
        }
    }
    Ok(I420Frame {
        width,
        height,
        y: y_plane,
        u: u_plane,
        v: v_plane,
    })
}

/// Converts I420 to RGB (each chroma sample used for its 2x2 pixels).
pub fn i420_to_rgb(frame: &I420Frame) -> Result<RgbFrame, ConvertError> {
    frame.validate()?;
    let (w, h) = (frame.width as usize, frame.height as usize);
    let mut out = Vec::with_capacity(3 * w * h);
    for row in 0..h {
        let y_row = &frame.y[row * w..(row + 1) * w];
        let c0 = (row / 2) * (w / 2);
        let u_row = &frame.u[c0..c0 + w / 2];
        let v_row = &frame.v[c0..c0 + w / 2];
        for (x, &y) in y_row.iter().enumerate() {
            out.extend_from_slice(&yuv_to_rgb_px(y, u_row[x / 2], v_row[x / 2]));
        }
    }
    Ok(RgbFrame {
        width: frame.width,
        height: frame.height,
        data: out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pattern::BARS;

    // Fixtures: tests/fixtures/make_fixtures.sh made them with ffmpeg (libswscale for RGB -> YUYV,
    // its mjpeg encoder for the JPEGs) from bars.rgb, a 128x32 picture written by that script:
    // the eight bars of `pattern::BARS` (16 px each) over rows 0..16, eight grey steps
    // (0, 36, ..., 252) over rows 16..32.
    const BARS_RGB: &[u8] = include_bytes!("../tests/fixtures/bars.rgb");
    const BARS_YUYV: &[u8] = include_bytes!("../tests/fixtures/bars_128x32.yuyv");
    const BARS_JPEG: &[u8] = include_bytes!("../tests/fixtures/bars_128x32.jpg");
    const BARS_MJPEG_NO_DHT: &[u8] = include_bytes!("../tests/fixtures/bars_128x32_no_dht.jpg");
    const W: u32 = 128;
    const H: u32 = 32;

    fn expected(x: u32, y: u32) -> [u8; 3] {
        if y < 16 {
            BARS[(x / 16) as usize]
        } else {
            [(36 * (x / 16)) as u8; 3]
        }
    }

    /// Largest channel difference from the known picture over the middle of each bar and step
    /// (4 px in from every edge, where chroma subsampling and block edges blur colours).
    fn worst_inner_error(frame: &RgbFrame) -> u8 {
        let mut worst = 0;
        for y in (4..12).chain(20..28) {
            for x in 0..W {
                if x % 16 < 4 || x % 16 >= 12 {
                    continue;
                }
                let got = frame.pixel(x, y).unwrap();
                let want = expected(x, y);
                for c in 0..3 {
                    worst = worst.max(got[c].abs_diff(want[c]));
                }
            }
        }
        worst
    }

    #[test]
    fn the_fixture_source_is_the_known_picture() {
        let frame = RgbFrame {
            width: W,
            height: H,
            data: BARS_RGB.to_vec(),
        };
        for y in 0..H {
            for x in 0..W {
                assert_eq!(frame.pixel(x, y), Some(expected(x, y)), "({x}, {y})");
            }
        }
    }

    #[test]
    fn yuyv_from_ffmpeg_converts_to_the_known_picture() {
        assert_eq!(BARS_YUYV.len(), 2 * (W * H) as usize);
        let frame = yuyv_to_rgb(BARS_YUYV, W, H, 2 * W as usize).unwrap();
        assert_eq!((frame.width, frame.height), (W, H));
        // swscale and this conversion round differently; 8-bit limited range loses a little.
        let worst = worst_inner_error(&frame);
        assert!(worst <= 3, "worst channel error {worst}");
    }

    #[test]
    fn yuyv_with_a_padded_stride_gives_the_same_picture() {
        let stride = 2 * W as usize + 12;
        let mut padded = vec![0xEE; stride * H as usize];
        for (r, row) in BARS_YUYV.chunks(2 * W as usize).enumerate() {
            padded[r * stride..r * stride + row.len()].copy_from_slice(row);
        }
        padded.truncate(stride * (H as usize - 1) + 2 * W as usize);
        assert_eq!(
            yuyv_to_rgb(&padded, W, H, stride).unwrap(),
            yuyv_to_rgb(BARS_YUYV, W, H, 2 * W as usize).unwrap()
        );
    }

    #[test]
    fn mjpeg_from_ffmpeg_decodes_to_the_known_picture_with_and_without_huffman_tables() {
        for data in [BARS_JPEG, BARS_MJPEG_NO_DHT] {
            let frame = mjpeg_to_rgb(data).unwrap();
            assert_eq!((frame.width, frame.height), (W, H));
            let worst = worst_inner_error(&frame);
            assert!(worst <= 12, "worst channel error {worst}");
        }
        // The stripped fixture really lacks its DHT segments (marker 0xFFC4).
        assert!(BARS_JPEG.windows(2).any(|w| w == [0xFF, 0xC4]));
        assert!(!BARS_MJPEG_NO_DHT.windows(2).any(|w| w == [0xFF, 0xC4]));
    }

    #[test]
    fn truncated_or_corrupt_input_is_an_error_not_a_panic() {
        assert!(matches!(
            yuyv_to_rgb(&BARS_YUYV[..BARS_YUYV.len() - 1], W, H, 2 * W as usize),
            Err(ConvertError::Truncated {
                needed: 8192,
                got: 8191,
                ..
            })
        ));
        assert!(matches!(
            yuyv_to_rgb(BARS_YUYV, W + 1, H, 2 * W as usize + 2),
            Err(ConvertError::BadSize { .. })
        ));
        assert!(matches!(
            yuyv_to_rgb(BARS_YUYV, W, H, 2 * W as usize - 2),
            Err(ConvertError::BadSize { .. })
        ));
        assert!(yuyv_to_rgb(&[], 0, 0, 0).is_err());
        for cut in [0, 2, 20, BARS_JPEG.len() / 2, BARS_JPEG.len() - 2] {
            assert!(mjpeg_to_rgb(&BARS_JPEG[..cut]).is_err(), "cut at {cut}");
        }
        // Every single-byte corruption either fails or still gives a whole picture.
        for i in 0..BARS_MJPEG_NO_DHT.len() {
            let mut bad = BARS_MJPEG_NO_DHT.to_vec();
            bad[i] ^= 0x5A;
            if let Ok(frame) = mjpeg_to_rgb(&bad) {
                assert_eq!(frame.data.len(), 3 * (frame.width * frame.height) as usize);
            }
        }
        assert!(mjpeg_to_rgb(b"not a jpeg at all").is_err());
        let short = I420Frame {
            width: 4,
            height: 4,
            y: vec![0; 15],
            u: vec![0; 4],
            v: vec![0; 4],
        };
        assert!(matches!(
            i420_to_rgb(&short),
            Err(ConvertError::Truncated { .. })
        ));
        assert!(matches!(
            rgb_to_i420(&RgbFrame::black(5, 4)),
            Err(ConvertError::BadSize { .. })
        ));
    }

    #[test]
    fn the_fixed_point_coefficients_are_bt601_limited_range() {
        // The usual published values of the matrix, to 3 decimals.
        let close = |fixed: i32, x: f64| ((fixed as f64 / 65536.0) - x).abs() < 0.0005;
        assert!(close(Y_R, 0.257) && close(Y_G, 0.504) && close(Y_B, 0.098));
        assert!(close(U_R, -0.148) && close(U_G, -0.291) && close(U_B, 0.439));
        assert!(close(V_R, 0.439) && close(V_G, -0.368) && close(V_B, -0.071));
        assert!(close(Y_SCALE, 1.164) && close(R_V, 1.596) && close(B_U, 2.017));
        assert!(close(G_U, 0.392) && close(G_V, 0.813));
        assert_eq!(luma(0, 0, 0), 16);
        assert_eq!(luma(255, 255, 255), 235);
        assert_eq!(chroma(255, 255, 255, 0), (128, 128));
        assert_eq!(chroma(0, 0, 255, 0).0, 240);
        assert_eq!(chroma(255, 0, 0, 0).1, 240);
    }

    #[test]
    fn rgb_to_i420_and_back_keeps_flat_colours() {
        for rgb in BARS.iter().chain([[128, 128, 128], [10, 200, 90]].iter()) {
            let mut frame = RgbFrame::black(6, 4);
            for y in 0..4 {
                for x in 0..6 {
                    frame.set(x, y, *rgb);
                }
            }
            let i420 = rgb_to_i420(&frame).unwrap();
            assert_eq!((i420.y.len(), i420.u.len(), i420.v.len()), (24, 6, 6));
            let back = i420_to_rgb(&i420).unwrap();
            for p in back.data.chunks(3) {
                for c in 0..3 {
                    assert!(p[c].abs_diff(rgb[c]) <= 2, "{rgb:?} -> {p:?}");
                }
            }
        }
    }

    #[test]
    fn strided_planes_are_packed() {
        let y: Vec<u8> = (0..(8 * 2) as u8).collect(); // 2 rows of stride 8, width 4
        let u = [1, 2, 9, 9];
        let v = [3, 4, 9, 9];
        let f = I420Frame::from_planes(4, 2, (&y, 8), (&u, 4), (&v, 4)).unwrap();
        assert_eq!(f.y, vec![0, 1, 2, 3, 8, 9, 10, 11]);
        assert_eq!((f.u, f.v), (vec![1, 2], vec![3, 4]));
        assert!(I420Frame::from_planes(4, 2, (&y[..11], 8), (&u, 4), (&v, 4)).is_err());
        assert!(I420Frame::from_planes(4, 2, (&y, 3), (&u, 4), (&v, 4)).is_err());
    }
}
