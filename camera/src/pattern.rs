//! The moving test pattern: a frame source that needs no device. Eight colour bars, a grey ramp,
//! a box that sweeps left and right (one sweep a second), and the capture-time code at the top.
//!
//! It owns only the drawing; it never reads a clock (the frame time is passed in) and keeps no
//! state between frames, so the same `t_ns` always gives the same picture.

use crate::code;
use crate::frame::RgbFrame;

/// The eight bars, left to right: white, yellow, cyan, green, magenta, red, blue, black.
pub const BARS: [[u8; 3]; 8] = [
    [255, 255, 255],
    [255, 255, 0],
    [0, 255, 255],
    [0, 255, 0],
    [255, 0, 255],
    [255, 0, 0],
    [0, 0, 255],
    [0, 0, 0],
];

/// One sweep of the moving box, left to right or back.
const SWEEP_NS: u64 = 1_000_000_000;
/// The band the box moves in.
const BAND_GREY: [u8; 3] = [40, 40, 40];
/// The box.
const BOX_COLOUR: [u8; 3] = [255, 160, 0];

/// Why a pattern source could not be made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PatternError {
    /// The picture is too small for the code plus the pattern.
    #[error(
        "a {width}x{height} test pattern is too small: it needs a width of at least 40 and a \
         height of at least 2 * (width / 40) + 8"
    )]
    TooSmall {
        /// Requested width in pixels.
        width: u32,
        /// Requested height in pixels.
        height: u32,
    },
}

/// A source of test-pattern frames of one size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatternSource {
    width: u32,
    height: u32,
    /// First pixel row below the code.
    top: u32,
}

impl PatternSource {
    /// A source of `width` × `height` frames; refused when the code and the pattern do not fit.
    pub fn new(width: u32, height: u32) -> Result<Self, PatternError> {
        let too_small = PatternError::TooSmall { width, height };
        let b = code::block_px(width, height).ok_or(too_small.clone())?;
        let top = code::BLOCK_ROWS * b;
        if height < top + 8 {
            return Err(too_small);
        }
        Ok(Self { width, height, top })
    }

    /// Frame width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Frame height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The left edge of the moving box at `t_ns`, in pixels: a triangle wave over the band.
    pub fn box_x(&self, t_ns: u64) -> u32 {
        let travel = u64::from(self.width - self.box_side());
        let phase = t_ns % (2 * SWEEP_NS);
        let along = if phase < SWEEP_NS {
            phase
        } else {
            2 * SWEEP_NS - phase
        };
        (travel * along / SWEEP_NS) as u32
    }

    /// Side of the moving box: the height of its band.
    fn box_side(&self) -> u32 {
        ((self.height - self.top) / 4).clamp(1, self.width)
    }

    /// The picture at `t_ns`, stamped with `t_ns`.
    pub fn frame(&self, t_ns: u64) -> RgbFrame {
        let (w, h) = (self.width, self.height);
        let mut frame = RgbFrame::black(w, h);
        let side = self.box_side();
        let band_top = h - side;
        let ramp_top = self.top + (band_top - self.top) * 3 / 4;
        for y in self.top..band_top {
            for x in 0..w {
                let rgb = if y < ramp_top {
                    BARS[(x as usize * BARS.len()) / w as usize]
                } else {
                    [(x * 255 / (w - 1).max(1)) as u8; 3]
                };
                frame.set(x, y, rgb);
            }
        }
        let box_x = self.box_x(t_ns);
        for y in band_top..h {
            for x in 0..w {
                let inside = x >= box_x && x < box_x + side;
                frame.set(x, y, if inside { BOX_COLOUR } else { BAND_GREY });
            }
        }
        // Cannot fail: the size was checked in `new` and the buffer is the one made above.
        let stamped = code::stamp(&mut frame, t_ns);
        debug_assert!(stamped.is_ok(), "{stamped:?}");
        frame
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_frame_carries_its_own_time() {
        let source = PatternSource::new(640, 480).unwrap();
        for k in 0..50u64 {
            let t_ns = 1_765_530_000_000_000_000 + k * 33_333_333;
            assert_eq!(code::read_rgb(&source.frame(t_ns)), Some(t_ns));
        }
    }

    #[test]
    fn the_box_moves_and_the_bars_stay() {
        let source = PatternSource::new(640, 480).unwrap();
        let a = source.frame(0);
        let b = source.frame(250_000_000);
        let c = source.frame(250_000_000);
        assert_eq!(b, c, "the same time gives the same picture");
        assert!(source.box_x(250_000_000) > source.box_x(0));
        // The box sweeps there and back: at 1.5 s it is where it was at 0.5 s.
        assert_eq!(source.box_x(1_500_000_000), source.box_x(500_000_000));
        assert_eq!(source.box_x(1_000_000_000), 640 - source.box_side());
        let band_row = 479;
        let row = |f: &RgbFrame, y: u32| f.data[f.offset(0, y)..f.offset(639, y) + 3].to_vec();
        assert_ne!(row(&a, band_row), row(&b, band_row));
        assert_eq!(row(&a, 100), row(&b, 100));
        // Bar colours, sampled mid-bar.
        for (i, rgb) in BARS.iter().enumerate() {
            assert_eq!(a.pixel(i as u32 * 80 + 40, 100), Some(*rgb));
        }
    }

    #[test]
    fn sizes_that_cannot_hold_the_pattern_are_refused() {
        assert_eq!(
            PatternSource::new(39, 480),
            Err(PatternError::TooSmall {
                width: 39,
                height: 480
            })
        );
        assert!(PatternSource::new(640, 39).is_err());
        assert!(PatternSource::new(640, 40).is_ok());
        let tiny = PatternSource::new(40, 10).unwrap();
        assert_eq!(code::read_rgb(&tiny.frame(42)), Some(42));
    }
}
