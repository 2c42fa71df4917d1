//! The two resolutions every kernel works on: the 1/4 grid of the volume and the full image.

use crate::error::Error;

/// The network's downsampling factor between the image and the cost volume (DESIGN §1).
pub const DOWNSAMPLE: usize = 4;

/// A 1/4-resolution grid of `h × w` cells; the full-resolution (padded) image is `4h × 4w`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
    h: usize,
    w: usize,
}

/// Larger than any sensor we target: rejects absurd sizes before any buffer is sized from them.
const MAX_SIDE: usize = 1 << 14;

impl Grid {
    /// A grid of `h × w` cells (both in `1..=4096`).
    pub fn new(h: usize, w: usize) -> Result<Self, Error> {
        if h == 0 || w == 0 {
            return Err(Error::Dimensions("grid sides must be non-zero"));
        }
        if h * DOWNSAMPLE > MAX_SIDE || w * DOWNSAMPLE > MAX_SIDE {
            return Err(Error::Dimensions("image side larger than 16384 pixels"));
        }
        Ok(Grid { h, w })
    }

    /// The grid of a full-resolution image of `height × width` pixels (multiples of 4).
    pub fn from_image(height: usize, width: usize) -> Result<Self, Error> {
        if !height.is_multiple_of(DOWNSAMPLE) || !width.is_multiple_of(DOWNSAMPLE) {
            return Err(Error::Dimensions("image sides must be multiples of 4"));
        }
        Grid::new(height / DOWNSAMPLE, width / DOWNSAMPLE)
    }

    /// Rows of the 1/4 grid.
    pub fn h(&self) -> usize {
        self.h
    }

    /// Columns of the 1/4 grid.
    pub fn w(&self) -> usize {
        self.w
    }

    /// Cells of the 1/4 grid (`h·w`).
    pub fn cells(&self) -> usize {
        self.h * self.w
    }

    /// Rows of the full-resolution image (`4h`).
    pub fn height(&self) -> usize {
        self.h * DOWNSAMPLE
    }

    /// Columns of the full-resolution image (`4w`).
    pub fn width(&self) -> usize {
        self.w * DOWNSAMPLE
    }

    /// Pixels of the full-resolution image.
    pub fn pixels(&self) -> usize {
        self.height() * self.width()
    }
}
