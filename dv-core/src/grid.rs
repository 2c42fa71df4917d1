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

/// Which full-resolution pixels a map holds.
///
/// The ×4 reduction of a disparity map (two-hot, paper Eq. 7) and renewal's reliability test
/// (§3.3) read only the 2×2 centre block of each 4×4 cell — bilinear `align_corners=False`
/// reduces ×4 that way — so a step whose full-resolution map feeds nothing else (integration
/// weight 0, not the last, nobody observing) is regressed at those pixels alone: a quarter
/// of the work, bit-identical values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pixels {
    /// Every pixel: `4h × 4w`, row-major.
    All,
    /// Rows `4i+1, 4i+2` and columns `4j+1, 4j+2` of each cell: `2h × 2w`, row-major.
    Centres,
}

impl Pixels {
    /// Rows of a map in this layout.
    pub fn rows(self, grid: Grid) -> usize {
        match self {
            Pixels::All => grid.height(),
            Pixels::Centres => 2 * grid.h(),
        }
    }

    /// Columns of a map in this layout.
    pub fn cols(self, grid: Grid) -> usize {
        match self {
            Pixels::All => grid.width(),
            Pixels::Centres => 2 * grid.w(),
        }
    }

    /// Elements of a map in this layout.
    pub fn len(self, grid: Grid) -> usize {
        self.rows(grid) * self.cols(grid)
    }

    /// The full-resolution row (or column) of this layout's row (or column) `i`.
    #[inline]
    pub fn full(self, i: usize) -> usize {
        match self {
            Pixels::All => i,
            Pixels::Centres => DOWNSAMPLE * (i / 2) + 1 + i % 2,
        }
    }
}

/// A full-resolution map (disparity, uncertainty) in either [`Pixels`] layout.
#[derive(Debug, Clone, Copy)]
pub struct Map<'a> {
    data: &'a [f32],
    pixels: Pixels,
    cols: usize,
}

impl<'a> Map<'a> {
    /// `data` in layout `pixels` over `grid`; `what` names it in a length error.
    pub fn new(what: &'static str, data: &'a [f32], pixels: Pixels, grid: Grid) -> Result<Self, Error> {
        crate::error::check_len(what, data.len(), pixels.len(grid))?;
        Ok(Map {
            data,
            pixels,
            cols: pixels.cols(grid),
        })
    }

    /// A map of every pixel.
    pub fn all(what: &'static str, data: &'a [f32], grid: Grid) -> Result<Self, Error> {
        Map::new(what, data, Pixels::All, grid)
    }

    /// Centre sample `(a, b)` (`a, b ∈ {0, 1}`) of cell `(i, j)`: full-resolution pixel
    /// `(4i + 1 + a, 4j + 1 + b)`.
    #[inline]
    pub fn centre(&self, i: usize, j: usize, a: usize, b: usize) -> f32 {
        let (y, x) = match self.pixels {
            Pixels::All => (DOWNSAMPLE * i + 1 + a, DOWNSAMPLE * j + 1 + b),
            Pixels::Centres => (2 * i + a, 2 * j + b),
        };
        self.data[y * self.cols + x]
    }
}
