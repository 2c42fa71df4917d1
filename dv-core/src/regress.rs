//! Fused trilinear upsampling + softmax + soft-argmin + uncertainty (DESIGN §3).
//!
//! The naive form upsamples the `L×h×w` cost to `maxdisp×H×W` (`align_corners=False` on all
//! three axes), takes a softmax over disparity and the expectation. At 640×480 that volume is
//! 236 MB of f32; here each output pixel is done on its own in O(`maxdisp`) stack space.
//!
//! With the ×4 factor the upsampled logits along disparity are piecewise linear: `D = 0, 1`
//! take `c₀`, `D = 4k+2 … 4k+5` lie between `c_k` and `c_{k+1}` at fractions
//! `1/8, 3/8, 5/8, 7/8`, and `D = 4L−2, 4L−1` take `c_{L−1}`. Within a segment the
//! exponentials are a geometric sequence, so each segment costs two `exp`s, not four. The
//! sequence is walked from its larger end with a ratio ≤ 1: no term overflows, and the
//! largest term of the pixel is exactly 1 (the max is subtracted), so the sum never vanishes.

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
/// for `e^r` (relative error < 2e-7 there), and `2^n` put into the exponent bits. About 5×
/// cheaper than `libm::expf` and branch-free apart from the underflow cut, so the per-pixel
/// loop stays vectorisable. Arguments below −87 give 0, as `expf` underflows there too.
#[inline]
fn exp_nonpositive(x: f32) -> f32 {
    if x < -87.0 {
        return 0.0;
    }
    let n = libm::roundf(x * core::f32::consts::LOG2_E);
    // Two-part ln 2 (Cody–Waite) keeps r exact enough at large |n|.
    let r = (x - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    let bits = ((n as i32 + 127) as u32) << 23;
    p * f32::from_bits(bits)
}

/// Disparity and uncertainty of one pixel from its `L` interpolated logits.
///
/// `exps` is scratch for the `4L` exponentials, laid out `[k][j]` for `D = 4k + j`.
#[inline]
fn pixel<const L: usize>(c: &[f64; L], exps: &mut [[f32; 4]; L]) -> (f32, f32) {
    // Largest upsampled logit: the clamped ends, and each segment's end nearest its larger side.
    let mut m = c[0].max(c[L - 1]);
    let mut kmax = 0;
    for (k, &v) in c.iter().enumerate() {
        if v > c[kmax] {
            kmax = k;
        }
    }
    for k in 0..L - 1 {
        let (a, b) = (c[k], c[k + 1]);
        m = m.max(0.875 * a.max(b) + 0.125 * a.min(b));
    }
    // Flat list position D → (D / 4, D % 4).
    let mut put = |d: usize, v: f32| exps[d / 4][d % 4] = v;
    // Arguments relative to the max are formed in f64 and are ≤ 0, so each f32 `exp` is
    // accurate to an ulp; the ratios' own rounding is damped by the terms they scale.
    let ex = |v: f64| exp_nonpositive(v as f32);
    let e0 = ex(c[0] - m);
    put(0, e0);
    put(1, e0);
    for k in 0..L - 1 {
        let (a, b) = (c[k], c[k + 1]);
        let delta = b - a;
        let base = 4 * k + 2;
        // z_j = a + (2j+1)/8·Δ for j = 0..4; ratio e^{Δ/4} between neighbours.
        if delta >= 0.0 {
            let r = ex(-0.25 * delta);
            let mut v = ex(a + 0.875 * delta - m);
            for j in (0..4).rev() {
                put(base + j, v);
                v *= r;
            }
        } else {
            let r = ex(0.25 * delta);
            let mut v = ex(a + 0.125 * delta - m);
            for j in 0..4 {
                put(base + j, v);
                v *= r;
            }
        }
    }
    let el = ex(c[L - 1] - m);
    put(4 * L - 2, el);
    put(4 * L - 1, el);

    // Moments about the strongest level's position (bin k sits at 4k + 1.5): the large terms
    // then carry small offsets, so summation error does not scale with the disparity.
    // The sums are f64: a broad distribution spreads its mass over all 4L terms, and f32
    // accumulation of the uncertainty would drift by ~1e-4 px.
    let origin = 4.0 * kmax as f64 + 1.5;
    let (mut s, mut s1) = (0.0f64, 0.0f64);
    for (k, q) in exps.iter().enumerate() {
        for (j, &e) in q.iter().enumerate() {
            s += e as f64;
            s1 += e as f64 * ((4 * k + j) as f64 - origin);
        }
    }
    let d = origin + s1 / s;
    let mut su = 0.0f64;
    for (k, q) in exps.iter().enumerate() {
        for (j, &e) in q.iter().enumerate() {
            su += e as f64 * ((4 * k + j) as f64 - d).abs();
        }
    }
    (d as f32, (su / s) as f32)
}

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
    // The column is interpolated in f64: with two near-equal modes far apart the disparity
    // moves ~30 px per unit of logit difference, so f32 interpolation error would show.
    let mut col = [0.0f64; L];
    let mut exps = [[0.0f32; 4]; L];
    for oy in 0..grid.height() {
        let (y0, y1, fy) = taps(oy, h);
        for ox in 0..width {
            let (x0, x1, fx) = taps(ox, w);
            let (fx, fy) = (fx as f64, fy as f64);
            let (i00, i01, i10, i11) = (y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1);
            for (l, v) in col.iter_mut().enumerate() {
                let p = &cost[l * cells..];
                // PyTorch's order: interpolate along x within each row, then along y.
                let (a, b, c, d) = (p[i00] as f64, p[i01] as f64, p[i10] as f64, p[i11] as f64);
                let top = a + fx * (b - a);
                let bot = c + fx * (d - c);
                *v = top + fy * (bot - top);
            }
            let (d, u) = pixel(&col, &mut exps);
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
