//! Two-hot discretisation of a disparity map (paper Eq. 7; DESIGN §1.2).
//!
//! The released code reduces the full-resolution disparity ×4 with PyTorch's
//! `interpolate(bilinear, align_corners=False)`: for an exact factor 4 that is the mean of the
//! 2×2 block at rows `4i+1, 4i+2`, columns `4j+1, 4j+2`, divided by 4 to give bin units. Bin
//! `⌊d⌋` gets `1 − frac(d)`, the next bin `frac(d)`; at the top bin `L − 1` it saturates to
//! one-hot.

use crate::error::{check_len, Error};
use crate::grid::{Grid, Map, DOWNSAMPLE};

/// Reduces a full-resolution disparity (pixels) to the 1/4 grid in bin units: clamp to
/// `[0, maxdisp − 1]`, mean of the 2×2 centre block of each 4×4 cell, divided by 4. The map
/// may hold every pixel or the centres only ([`Pixels`](crate::grid::Pixels)).
pub fn reduce(disparity: Map<'_>, grid: Grid, maxdisp: usize, out: &mut [f32]) -> Result<(), Error> {
    check_len("reduced", out.len(), grid.cells())?;
    let top = (maxdisp - 1) as f32;
    let cl = |v: f32| v.clamp(0.0, top);
    for i in 0..grid.h() {
        for (j, o) in out[i * grid.w()..][..grid.w()].iter_mut().enumerate() {
            let at = |a, b| cl(disparity.centre(i, j, a, b));
            // Same association as bilinear interpolation at the block centre: rows then columns.
            let top_row = (at(0, 0) + at(0, 1)) * 0.5;
            let bottom_row = (at(1, 0) + at(1, 1)) * 0.5;
            *o = (top_row + bottom_row) * 0.5 / DOWNSAMPLE as f32;
        }
    }
    Ok(())
}

/// The two bins and weights of a reduced disparity `d` (bin units) over `levels` bins:
/// `(k, 1 − frac, frac)`, or `(L − 1, 1, 0)` at and above the top bin.
#[inline]
pub fn bins(d: f32, levels: usize) -> (usize, f32, f32) {
    let top = (levels - 1) as f32;
    if d.is_nan() || d >= top {
        // Also catches NaN: saturate rather than index out of range.
        return (levels - 1, 1.0, 0.0);
    }
    let d = d.max(0.0);
    let k = libm::floorf(d);
    let frac = d - k;
    (k as usize, 1.0 - frac, frac)
}

/// The probability of bin `l` for a reduced disparity `d`.
#[inline]
pub fn weight(d: f32, l: usize, levels: usize) -> f32 {
    let (k, lo, hi) = bins(d, levels);
    if l == k {
        lo
    } else if l == k + 1 {
        hi
    } else {
        0.0
    }
}

/// Writes the two-hot probabilities `[levels][h][w]` of reduced disparities `reduced` (`h·w`).
/// With `signed`, writes `2p − 1` instead (the diffusion state space).
pub fn encode(reduced: &[f32], levels: usize, signed: bool, out: &mut [f32]) -> Result<(), Error> {
    let cells = reduced.len();
    check_len("twohot", out.len(), levels * cells)?;
    let (scale, offset) = if signed { (2.0, -1.0) } else { (1.0, 0.0) };
    out.fill(offset);
    for (cell, &d) in reduced.iter().enumerate() {
        let (k, lo, hi) = bins(d, levels);
        out[k * cells + cell] = scale * lo + offset;
        if k + 1 < levels {
            out[(k + 1) * cells + cell] = scale * hi + offset;
        }
    }
    Ok(())
}
