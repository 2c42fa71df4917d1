//! Fused trilinear upsampling + softmax + soft-argmin + uncertainty (DESIGN §3).
//!
//! The naive form upsamples the `L×h×w` cost to `maxdisp×H×W` (`align_corners=False` on all
//! three axes), takes a softmax over disparity and the expectation. At 640×480 that volume is
//! 236 MB of f32; here each output pixel is done on its own in O(`maxdisp`) stack space.
//!
//! With the ×4 factor the upsampled logits along disparity are piecewise linear: `D = 0, 1`
//! take `c₀`, `D = 4k+2 … 4k+5` lie between `c_k` and `c_{k+1}` at fractions
//! `1/8, 3/8, 5/8, 7/8`, and `D = 4L−2, 4L−1` take `c_{L−1}`, so the largest upsampled logit
//! is known from the `L` levels alone and is subtracted before any `exp`: no term overflows,
//! and the largest is exactly 1, so the sum never vanishes.
//!
//! Speed: every per-pixel loop is branch-free over contiguous arrays (`L` interpolated levels,
//! `4L` exponentials, four-lane partial sums), so it vectorises with whatever SIMD the target
//! has (SSE2 on any x86-64, NEON on aarch64). The strided reads of the `[L][h][w]` cost happen
//! once per cell and output row (the vertical interpolation of a tile of cells), not once per
//! pixel.

use crate::error::{check_len, Error};
use crate::grid::{Grid, DOWNSAMPLE};

/// Source taps of one output index along an axis upsampled ×4 with `align_corners=False`:
/// `src = (i + 0.5)/4 − 0.5`, clamped below at 0 and above at `n − 1`.
#[inline]
fn taps(i: usize, n: usize) -> (usize, usize, f32) {
    // (i + 0.5)/4 − 0.5 = (2i − 3)/8; the fraction is a multiple of 1/8, exact in f32.
    let num = 2 * i as isize - 3;
    if num <= 0 {
        return (0, 0, 0.0);
    }
    let i0 = (num / 8) as usize;
    let frac = (num % 8) as f32 / 8.0;
    if i0 >= n - 1 {
        (n - 1, n - 1, 0.0)
    } else {
        (i0, i0 + 1, frac)
    }
}

/// `e^x` for `x ≤ 0` in f32: `x = n·ln2 + r` with `|r| ≤ ln2/2`, a degree-6 Taylor polynomial
/// for `e^r` (relative error < 2e-7 there), and `2^n` put into the exponent bits. Branch-free
/// (rounding by the 1.5·2²³ trick, underflow by a select) so a loop of them vectorises.
/// Arguments below −87 give 0, as `expf` underflows there too.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds |v| < 2²² to an integer
    let xc = x.max(-87.0);
    let n = (xc * core::f32::consts::LOG2_E + ROUND) - ROUND;
    // Two-part ln 2 (Cody–Waite) keeps r exact enough at large |n|.
    let r = (xc - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // n ∈ [−126, 0] here, so n + 127 is a normal exponent.
    let bits = ((n as i32 + 127) as u32) << 23;
    let v = p * f32::from_bits(bits);
    if x < -87.0 {
        0.0
    } else {
        v
    }
}

/// Upsampled position `D` of every exponential, `[k][j]` for `D = 4k + j`, as f64.
fn positions<const L: usize>() -> [[f64; 4]; L] {
    let mut pos = [[0.0f64; 4]; L];
    for (k, q) in pos.iter_mut().enumerate() {
        for (j, v) in q.iter_mut().enumerate() {
            *v = (4 * k + j) as f64;
        }
    }
    pos
}

/// Disparity and uncertainty of one pixel from its `L` interpolated logits.
///
/// `exps` is scratch for the `4L` exponentials, laid out `[k][j]` for `D = 4k + j`; `pos` holds
/// each `D` (see [`positions`]).
#[inline]
fn pixel<const L: usize>(c: &[f64; L], exps: &mut [[f32; 4]; L], pos: &[[f64; 4]; L]) -> (f32, f32) {
    // Largest upsampled logit: the clamped ends, and each segment's end nearest its larger side.
    let mut m = c[0].max(c[L - 1]);
    for k in 0..L - 1 {
        let (a, b) = (c[k], c[k + 1]);
        m = m.max(0.875 * a.max(b) + 0.125 * a.min(b));
    }
    // Arguments relative to the max are formed in f64 and are ≤ 0 (up to rounding), so each
    // f32 `exp` is accurate to an ulp or two.
    // The arguments first, then one contiguous loop of `exp`s: the loop vectoriser's shape.
    let flat = exps.as_flattened_mut();
    let (c0, cl) = ((c[0] - m) as f32, (c[L - 1] - m) as f32);
    for k in 0..L - 1 {
        let (a, delta) = (c[k] - m, c[k + 1] - c[k]);
        // z_j = a + (2j+1)/8·Δ for j = 0..4, at D = 4k + 2 + j.
        flat[4 * k + 2] = (a + 0.125 * delta) as f32;
        flat[4 * k + 3] = (a + 0.375 * delta) as f32;
        flat[4 * k + 4] = (a + 0.625 * delta) as f32;
        flat[4 * k + 5] = (a + 0.875 * delta) as f32;
    }
    flat[0] = c0;
    flat[1] = c0;
    flat[4 * L - 2] = cl;
    flat[4 * L - 1] = cl;
    for v in flat.iter_mut() {
        *v = exp_nonpositive(*v);
    }

    // Moments about the strongest level's position (bin k sits at 4k + 1.5): the large terms
    // then carry small offsets, so summation error does not scale with the disparity.
    // The sums are f64 (a broad distribution spreads its mass over all 4L terms; f32 would
    // drift by ~1e-4 px in the uncertainty), in four lanes so they vectorise.
    let mut kmax = 0;
    for (k, &v) in c.iter().enumerate() {
        if v > c[kmax] {
            kmax = k;
        }
    }
    let origin = 4.0 * kmax as f64 + 1.5;
    let (mut s, mut s1) = ([0.0f64; 4], [0.0f64; 4]);
    for (q, p) in exps.iter().zip(pos) {
        for i in 0..4 {
            let e = q[i] as f64;
            s[i] += e;
            s1[i] += e * (p[i] - origin);
        }
    }
    let total = (s[0] + s[1]) + (s[2] + s[3]);
    let d = origin + ((s1[0] + s1[1]) + (s1[2] + s1[3])) / total;
    let mut su = [0.0f64; 4];
    for (q, p) in exps.iter().zip(pos) {
        for i in 0..4 {
            su[i] += q[i] as f64 * (p[i] - d).abs();
        }
    }
    (d as f32, (((su[0] + su[1]) + (su[2] + su[3])) / total) as f32)
}

/// Cells whose vertical interpolation is gathered at once (a stack tile of `TILE × L` f64).
const TILE: usize = 8;

/// Regresses a cost `[L][h][w]` (a logit: larger = more likely) into full-resolution
/// disparity and uncertainty (`4h × 4w`, pixels); `maxdisp = 4L`.
pub fn regress<const L: usize>(
    cost: &[f32],
    grid: Grid,
    disparity: &mut [f32],
    uncertainty: &mut [f32],
) -> Result<(), Error> {
    if L < 2 {
        return Err(Error::Dimensions("regression needs at least 2 levels"));
    }
    let cells = grid.cells();
    check_len("cost", cost.len(), L * cells)?;
    check_len("disparity", disparity.len(), grid.pixels())?;
    check_len("uncertainty", uncertainty.len(), grid.pixels())?;
    let (h, w, width) = (grid.h(), grid.w(), grid.width());
    let pos = positions::<L>();
    // The column is interpolated in f64: with two near-equal modes far apart the disparity
    // moves ~30 px per unit of logit difference, so f32 interpolation error would show.
    let mut col = [0.0f64; L];
    let mut exps = [[0.0f32; 4]; L];
    // `rows[i]` = the vertical interpolation of cell `x_start + i` for this output row.
    let mut rows = [[0.0f64; L]; TILE];
    for oy in 0..grid.height() {
        let (y0, y1, fy) = taps(oy, h);
        let fy = fy as f64;
        let mut x_start = usize::MAX; // first cell held in `rows`
        for ox in 0..width {
            let (x0, x1, fx) = taps(ox, w);
            if x_start == usize::MAX || x1 >= x_start + TILE {
                // Refill from x0: every later pixel's taps are ≥ x0.
                x_start = x0;
                for (i, r) in rows.iter_mut().enumerate().take(w - x0) {
                    let x = x0 + i;
                    for (l, v) in r.iter_mut().enumerate() {
                        let p = &cost[l * cells..];
                        let (top, bot) = (p[y0 * w + x] as f64, p[y1 * w + x] as f64);
                        *v = top + fy * (bot - top);
                    }
                }
            }
            let (a, b, fx) = (&rows[x0 - x_start], &rows[x1 - x_start], fx as f64);
            for ((v, &p), &q) in col.iter_mut().zip(a).zip(b) {
                *v = p + fx * (q - p);
            }
            let (d, u) = pixel(&col, &mut exps, &pos);
            disparity[oy * width + ox] = d;
            uncertainty[oy * width + ox] = u;
        }
    }
    Ok(())
}

/// The maximum disparity (pixels, exclusive) that `L` levels cover.
pub const fn maxdisp(levels: usize) -> usize {
    levels * DOWNSAMPLE
}

#[cfg(test)]
mod tests {
    use super::exp_nonpositive;

    /// The fast exponential against f64 `exp` over its whole domain: 3e-7 relative.
    #[test]
    fn fast_exp_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let want = (x as f64).exp();
            let rel = ((exp_nonpositive(x) as f64) - want).abs() / want;
            worst = worst.max(rel);
        }
        assert!(worst < 3e-7, "worst relative error {worst:e}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-100.0), 0.0);
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
    }
}
