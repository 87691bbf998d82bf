//! The picture every camera module exchanges: tightly packed 8-bit RGB, row-major.

/// An 8-bit RGB picture, rows top to bottom, `3 * width` bytes a row, no padding.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `3 * width * height` bytes: R, G, B of each pixel.
    pub data: Vec<u8>,
}

impl RgbFrame {
    /// A black picture of `width` × `height`.
    pub fn black(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![0; 3 * width as usize * height as usize],
        }
    }

    /// The byte offset of pixel (`x`, `y`); the caller keeps both in range.
    pub fn offset(&self, x: u32, y: u32) -> usize {
        3 * (y as usize * self.width as usize + x as usize)
    }

    /// The RGB of pixel (`x`, `y`), or `None` outside the picture.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let o = self.offset(x, y);
        self.data.get(o..o + 3).map(|p| [p[0], p[1], p[2]])
    }

    /// Sets pixel (`x`, `y`) to `rgb`; outside the picture it does nothing.
    pub fn set(&mut self, x: u32, y: u32, rgb: [u8; 3]) {
        if x >= self.width || y >= self.height {
            return;
        }
        let o = self.offset(x, y);
        if let Some(p) = self.data.get_mut(o..o + 3) {
            p.copy_from_slice(&rgb);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_and_read_back_a_pixel_and_ignore_outside() {
        let mut f = RgbFrame::black(4, 3);
        f.set(3, 2, [1, 2, 3]);
        f.set(4, 0, [9, 9, 9]);
        assert_eq!(f.pixel(3, 2), Some([1, 2, 3]));
        assert_eq!(f.pixel(4, 0), None);
        assert_eq!(f.data.iter().filter(|b| **b != 0).count(), 3);
    }
}
