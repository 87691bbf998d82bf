//! The capture-time code: a capture time `t_ns` written into the pixels of a frame as black and
//! white blocks, and read back from a decoded picture (RGB, or the luma plane of a decoded video
//! frame), so any viewer can measure glass-to-glass latency from the picture alone.
//!
//! The layout is a contract that independent readers (Python, JavaScript) implement, so it is
//! fixed here once:
//! - blocks of `b = width / 40` pixels square (16 at 640 wide), 40 blocks a row, in the top two
//!   rows of blocks (pixel rows `[0, b)` and `[b, 2b)`), most significant bit first, black = 0,
//!   white = 1; readers threshold the mean luma of a block at 128;
//! - block row 0: the magic byte `0xA5` (8 blocks), then bits 63…32 of `t_ns` (32 blocks);
//! - block row 1: bits 31…0 of `t_ns` (32 blocks), then the XOR of the eight bytes of `t_ns`
//!   (8 blocks).
//!
//! Readers sample only the inner part of each block (a margin of `b / 4` on every side), so the
//! ringing a codec leaves at block edges does not flip a bit. A read checks the magic and the XOR
//! and gives `None` when either is wrong. This module never reads a clock: the time is passed in.

use crate::frame::RgbFrame;

/// The first byte of the code; a picture without it carries no code.
pub const MAGIC: u8 = 0xA5;
/// Blocks in one row of the code (and so the smallest width, at one pixel a block).
pub const BLOCKS_PER_ROW: u32 = 40;
/// Rows of blocks the code takes at the top of the picture.
pub const BLOCK_ROWS: u32 = 2;
/// Luma at or above this reads as a 1.
pub const LUMA_THRESHOLD: u32 = 128;

/// Bits in the code: magic (8), `t_ns` (64), XOR (8).
const CODE_BITS: u32 = BLOCKS_PER_ROW * BLOCK_ROWS;

/// Why a frame could not be stamped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StampError {
    /// The picture cannot hold the code.
    #[error(
        "a {width}x{height} picture cannot hold the capture-time code: it needs a width of at \
         least 40 and a height of at least 2 * (width / 40)"
    )]
    TooSmall {
        /// Picture width in pixels.
        width: u32,
        /// Picture height in pixels.
        height: u32,
    },
    /// The frame's buffer does not match its dimensions.
    #[error("a {width}x{height} RGB frame needs {expected} bytes, its buffer holds {len}")]
    BadBuffer {
        /// Picture width in pixels.
        width: u32,
        /// Picture height in pixels.
        height: u32,
        /// `3 * width * height`.
        expected: usize,
        /// Bytes in the buffer.
        len: usize,
    },
}

/// The block size in pixels for a picture `width` pixels wide, or `None` when a picture of
/// `width` × `height` cannot hold the code.
pub fn block_px(width: u32, height: u32) -> Option<u32> {
    let b = width / BLOCKS_PER_ROW;
    (b > 0 && height >= BLOCK_ROWS * b).then_some(b)
}

/// The XOR of the eight bytes of `t_ns`.
pub fn checksum(t_ns: u64) -> u8 {
    t_ns.to_be_bytes().iter().fold(0, |acc, byte| acc ^ byte)
}

/// The 80 code bits, most significant first: magic, `t_ns`, XOR.
fn code_word(t_ns: u64) -> u128 {
    (u128::from(MAGIC) << 72) | (u128::from(t_ns) << 8) | u128::from(checksum(t_ns))
}

/// Checks magic and XOR of an 80-bit word read from a picture.
fn parse_word(word: u128) -> Option<u64> {
    let magic = (word >> 72) as u8;
    let t_ns = (word >> 8) as u64;
    let xor = word as u8;
    (magic == MAGIC && xor == checksum(t_ns)).then_some(t_ns)
}

/// The pixel rectangle `[x0, x1) × [y0, y1)` of code bit `i` (0 = most significant).
fn block_rect(i: u32, b: u32) -> (u32, u32, u32, u32) {
    let (row, col) = (i / BLOCKS_PER_ROW, i % BLOCKS_PER_ROW);
    (col * b, (col + 1) * b, row * b, (row + 1) * b)
}

/// The sampled part of a block: `[lo, hi)` in block-local pixels on both axes.
fn inner_span(b: u32) -> (u32, u32) {
    let margin = b / 4;
    (margin, b - margin)
}

/// Writes `t_ns` into the top two block rows of `frame` (the rest of the picture is untouched).
pub fn stamp(frame: &mut RgbFrame, t_ns: u64) -> Result<(), StampError> {
    let (width, height) = (frame.width, frame.height);
    let b = block_px(width, height).ok_or(StampError::TooSmall { width, height })?;
    let expected = 3 * width as usize * height as usize;
    if frame.data.len() != expected {
        return Err(StampError::BadBuffer {
            width,
            height,
            expected,
            len: frame.data.len(),
        });
    }
    let word = code_word(t_ns);
    let row_bytes = 3 * width as usize;
    for i in 0..CODE_BITS {
        let bit = (word >> (CODE_BITS - 1 - i)) & 1 == 1;
        let value = if bit { 255 } else { 0 };
        let (x0, x1, y0, y1) = block_rect(i, b);
        for y in y0..y1 {
            let start = y as usize * row_bytes + 3 * x0 as usize;
            let end = y as usize * row_bytes + 3 * x1 as usize;
            if let Some(span) = frame.data.get_mut(start..end) {
                span.fill(value);
            }
        }
    }
    Ok(())
}

/// Reads the 80 bits with `luma(x, y)` (`None` outside the data) and checks them.
fn read_with(b: u32, luma: impl Fn(u32, u32) -> Option<u8>) -> Option<u64> {
    let (lo, hi) = inner_span(b);
    let samples = (hi - lo) * (hi - lo);
    let mut word = 0u128;
    for i in 0..CODE_BITS {
        let (x0, _, y0, _) = block_rect(i, b);
        let mut sum = 0u32;
        for y in y0 + lo..y0 + hi {
            for x in x0 + lo..x0 + hi {
                sum += u32::from(luma(x, y)?);
            }
        }
        let bit = sum >= LUMA_THRESHOLD * samples;
        word = (word << 1) | u128::from(bit);
    }
    parse_word(word)
}

/// Reads the code from an RGB picture (luma = BT.601 weights on the RGB values); `None` when the
/// picture is too small, its buffer does not match its size, or magic or XOR is wrong.
pub fn read_rgb(frame: &RgbFrame) -> Option<u64> {
    let b = block_px(frame.width, frame.height)?;
    if frame.data.len() != 3 * frame.width as usize * frame.height as usize {
        return None;
    }
    read_with(b, |x, y| {
        let o = frame.offset(x, y);
        let p = frame.data.get(o..o + 3)?;
        let y = (77 * u32::from(p[0]) + 150 * u32::from(p[1]) + 29 * u32::from(p[2]) + 128) >> 8;
        Some(y.min(255) as u8)
    })
}

/// Reads the code from a luma plane (`stride` bytes a row, `width` × `height` pixels), e.g. the
/// Y plane of a decoded H.264 frame; `None` when the plane is too small for its stated size or
/// the code, or magic or XOR is wrong.
pub fn read_luma(y_plane: &[u8], stride: usize, width: u32, height: u32) -> Option<u64> {
    let b = block_px(width, height)?;
    if stride < width as usize {
        return None;
    }
    read_with(b, |x, y| {
        y_plane.get(y as usize * stride + x as usize).copied()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A mid-grey picture, so neither bit value is the background.
    fn grey(width: u32, height: u32) -> RgbFrame {
        RgbFrame {
            width,
            height,
            data: vec![128; 3 * width as usize * height as usize],
        }
    }

    fn luma_plane(frame: &RgbFrame, stride: usize) -> Vec<u8> {
        let mut plane = vec![7; stride * frame.height as usize];
        for y in 0..frame.height {
            for x in 0..frame.width {
                let [r, g, b] = frame.pixel(x, y).unwrap();
                plane[y as usize * stride + x as usize] =
                    ((77 * r as u32 + 150 * g as u32 + 29 * b as u32 + 128) >> 8) as u8;
            }
        }
        plane
    }

    fn edge_values() -> Vec<u64> {
        let mut values = vec![
            0,
            u64::MAX,
            0xAAAA_AAAA_AAAA_AAAA,
            0x5555_5555_5555_5555,
            0x0000_0000_FFFF_FFFF,
            0xFFFF_FFFF_0000_0000,
            1_765_530_000_123_456_789,
        ];
        values.extend((0..64).map(|k| 1u64 << k));
        values.extend((0..64).map(|k| !(1u64 << k)));
        values
    }

    #[test]
    fn every_edge_value_round_trips_through_rgb_and_luma_at_640x480() {
        let mut frame = grey(640, 480);
        for t_ns in edge_values() {
            stamp(&mut frame, t_ns).unwrap();
            assert_eq!(read_rgb(&frame), Some(t_ns), "rgb {t_ns:#x}");
            let plane = luma_plane(&frame, 640 + 32);
            assert_eq!(
                read_luma(&plane, 640 + 32, 640, 480),
                Some(t_ns),
                "luma {t_ns:#x}"
            );
        }
    }

    #[test]
    fn random_values_round_trip_at_many_sizes() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (w, h) in [
            (40, 2),
            (41, 3),
            (79, 2),
            (80, 4),
            (100, 5),
            (1280, 720),
            (333, 17),
        ] {
            let mut frame = grey(w, h);
            for _ in 0..200 {
                let t_ns: u64 = rng.random();
                stamp(&mut frame, t_ns).unwrap();
                assert_eq!(read_rgb(&frame), Some(t_ns), "{w}x{h} {t_ns:#x}");
            }
        }
    }

    #[test]
    fn the_layout_is_the_documented_one() {
        // 640 wide: 16 px blocks. The XOR of 11 22 33 44 55 66 77 88 is 88.
        let t_ns = 0x1122_3344_5566_7788_u64;
        assert_eq!(checksum(t_ns), 0x88);
        let mut frame = grey(640, 480);
        stamp(&mut frame, t_ns).unwrap();
        let bit_at =
            |row: u32, col: u32| frame.pixel(col * 16 + 8, row * 16 + 8).unwrap()[0] == 255;
        let read_bits = |row: u32, cols: std::ops::Range<u32>| {
            cols.fold(0u64, |acc, c| (acc << 1) | u64::from(bit_at(row, c)))
        };
        assert_eq!(read_bits(0, 0..8), 0xA5);
        assert_eq!(read_bits(0, 8..40), 0x1122_3344);
        assert_eq!(read_bits(1, 0..32), 0x5566_7788);
        assert_eq!(read_bits(1, 32..40), 0x88);
        // Only the two block rows are written.
        assert_eq!(frame.pixel(3, 32), Some([128, 128, 128]));
        // Whole blocks, corner to corner.
        assert_eq!(frame.pixel(0, 0), Some([255, 255, 255])); // magic bit 7 = 1
        assert_eq!(frame.pixel(31, 15), Some([0, 0, 0])); // magic bit 6 = 0
    }

    #[test]
    fn a_wrong_magic_or_xor_or_data_bit_reads_as_none() {
        let t_ns = 0xDEAD_BEEF_0BAD_F00D_u64;
        let mut clean = grey(640, 480);
        stamp(&mut clean, t_ns).unwrap();
        // Flip one block: in the magic (bit 0), in the time (bit 30), in the XOR (bit 79).
        for bit in [0u32, 1, 7, 8, 30, 40, 71, 72, 79] {
            let mut frame = clean.clone();
            let (x0, x1, y0, y1) = block_rect(bit, 16);
            for y in y0..y1 {
                for x in x0..x1 {
                    let [r, _, _] = frame.pixel(x, y).unwrap();
                    frame.set(x, y, [255 - r; 3]);
                }
            }
            assert_eq!(read_rgb(&frame), None, "flipped bit {bit}");
        }
        assert_eq!(read_rgb(&grey(640, 480)), None);
        assert_eq!(read_rgb(&RgbFrame::black(640, 480)), None);
    }

    #[test]
    fn ringing_at_block_edges_does_not_flip_a_bit() {
        // Invert a 3 px ring at the edge of every 16 px block: more than half of each block's
        // pixels change, so a whole-block mean would misread; the inner 8x8 samples do not.
        let t_ns = 0x1234_5678_9ABC_DEF0_u64;
        let mut frame = grey(640, 480);
        stamp(&mut frame, t_ns).unwrap();
        for i in 0..CODE_BITS {
            let (x0, x1, y0, y1) = block_rect(i, 16);
            for y in y0..y1 {
                for x in x0..x1 {
                    let edge = x < x0 + 3 || x >= x1 - 3 || y < y0 + 3 || y >= y1 - 3;
                    if edge {
                        let [r, _, _] = frame.pixel(x, y).unwrap();
                        frame.set(x, y, [255 - r; 3]);
                    }
                }
            }
        }
        assert_eq!(read_rgb(&frame), Some(t_ns));
        // Mild noise inside the blocks (a lossy codec's) is tolerated too.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for p in frame.data.iter_mut() {
            *p = p.saturating_add_signed(rng.random_range(-60..=60));
        }
        assert_eq!(read_rgb(&frame), Some(t_ns));
    }

    #[test]
    fn too_small_pictures_and_bad_buffers_are_refused() {
        assert_eq!(
            stamp(&mut grey(39, 100), 5),
            Err(StampError::TooSmall {
                width: 39,
                height: 100
            })
        );
        assert_eq!(
            stamp(&mut grey(640, 31), 5),
            Err(StampError::TooSmall {
                width: 640,
                height: 31
            })
        );
        let mut short = grey(640, 480);
        short.data.truncate(100);
        assert!(matches!(
            stamp(&mut short, 5),
            Err(StampError::BadBuffer { len: 100, .. })
        ));
        assert_eq!(read_rgb(&short), None);
        assert_eq!(read_rgb(&grey(39, 480)), None);
        assert_eq!(read_luma(&[0; 10], 640, 640, 480), None);
        assert_eq!(read_luma(&[0; 640 * 480], 639, 640, 480), None);
        assert!(block_px(640, 32).is_some());
        assert_eq!(block_px(640, 480), Some(16));
        assert_eq!(block_px(1280, 720), Some(32));
    }
}
