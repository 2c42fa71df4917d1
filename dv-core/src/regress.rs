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
//! Speed: each segment's four exponentials are a geometric run, so a pixel costs `2L` `exp`s,
//! not `4L` (see `pixel`); every per-pixel loop is branch-free over contiguous arrays with
//! four-lane partial sums and maxima, so it vectorises with whatever SIMD the target has (SSE2
//! on any x86-64, NEON on aarch64; with `std` on x86-64 an AVX2 copy is chosen at run time,
//! bit-identical). criterion `regress` at 640×480: 228 → 99 ms against the previous
//! one-`exp`-per-term form, then 99 → 86 ms with AVX2 and → 68 ms with the segment peaks in one
//! element-wise loop and the moments taken about 0, → 63 ms (from 65 measured the same day)
//! with every loop over whole vectors (`cargo bench -p dv-core --features std --bench kernels
//! -- regress`). One `exp` per level instead of two per segment (58 ms) does not work: a level
//! can exceed the largest upsampled logit, so products of per-level factors overflow on steep
//! costs. The strided reads of the `[L][h][w]` cost happen once per cell and output row (the
//! vertical interpolation of a tile of cells), not once per pixel.

use crate::error::{check_len, Error};
use crate::grid::{Grid, Pixels, DOWNSAMPLE};

/// Source taps of one output index along an axis upsampled ×4 with `align_corners=False`:
/// `src = (i + 0.5)/4 − 0.5`, clamped below at 0 and above at `n − 1`.
#[inline(always)]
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
    // n ∈ [−126, 0] here, so n + 127 is a normal exponent. It is read off the mantissa of
    // n + 127 + 2²³ (an integer there) and shifted into the exponent field: integer ops only,
    // where `as i32` would be a saturating scalar conversion that stops the loop vectorising.
    let bits = (n + (127.0 + 8_388_608.0)).to_bits() << 23;
    let v = p * f32::from_bits(bits);
    if x < -87.0 {
        0.0
    } else {
        v
    }
}

/// Per-pixel scratch, structure-of-arrays over the `L − 1` segments between adjacent levels
/// (slot `L − 1` of `args` holds the two clamped ends instead).
struct Scratch<const L: usize> {
    /// `[0]`: each segment's largest exponent argument, `[1]`: `−|Δ|/4`; then their `exp`s.
    args: [[f32; L]; 2],
    /// 1 where the segment rises (`Δ ≥ 0`, largest term last), else 0.
    up: [f32; L],
    /// Segment mass `Σ_j w_j` and local first moment `Σ_j j·w_j` (f32 terms, kept in f64
    /// for the sums).
    mass: [f64; L],
    moment: [f64; L],
    /// Each segment's largest upsampled logit (slot `L − 1`: the larger clamped end).
    peak: [f64; L],
    /// Position of each segment's first term, `4k + 2`.
    start: [f64; L],
}

impl<const L: usize> Scratch<L> {
    fn new() -> Self {
        let mut start = [0.0f64; L];
        for (k, v) in start.iter_mut().enumerate() {
            *v = (4 * k + 2) as f64;
        }
        Scratch {
            args: [[0.0; L]; 2],
            up: [0.0; L],
            mass: [0.0; L],
            moment: [0.0; L],
            peak: [0.0; L],
            start,
        }
    }
}

/// `f(0) ⊕ … ⊕ f(n−1)` folded in four lanes from `init` (independent chains, so it
/// pipelines and vectorises; one running value would be one long dependency chain).
#[inline(always)]
fn fold4(n: usize, init: f64, mut f: impl FnMut(usize) -> f64, op: impl Fn(f64, f64) -> f64) -> f64 {
    let mut acc = [init; 4];
    let mut k = 0;
    while k + 4 <= n {
        for (i, a) in acc.iter_mut().enumerate() {
            *a = op(*a, f(k + i));
        }
        k += 4;
    }
    for (i, kk) in (k..n).enumerate() {
        acc[i] = op(acc[i], f(kk));
    }
    op(op(acc[0], acc[2]), op(acc[1], acc[3]))
}

/// Sum of `f(k)` over `k < n` in four f64 lanes.
#[inline(always)]
fn sum4(n: usize, f: impl FnMut(usize) -> f64) -> f64 {
    fold4(n, 0.0, f, |a, b| a + b)
}

/// A segment's four exponentials by distance from its largest: `E·R^i`, `i = 0..4`.
#[inline(always)]
fn geometric_run(e: f32, r: f32) -> [f32; 4] {
    let t1 = e * r;
    let t2 = t1 * r;
    [e, t1, t2, t2 * r]
}

/// Disparity and uncertainty of one pixel from its `L` interpolated logits.
///
/// Segment `k` holds the upsampled logits `a + (2j+1)/8·Δ` (`j = 0..4`, at `D = 4k + 2 + j`),
/// so its exponentials are a geometric run: the largest `E` times `R^i` with `R = e^{−|Δ|/4}`,
/// `i` the distance from the largest term. That takes two `exp`s per segment, not four, and the
/// segment's mass and moment follow in closed form. The uncertainty `Σ w·|D − d|` is
/// `2·Σ_{D<d} w·(d − D)` (the signed sum about the mean is zero): whole segments below `d` in
/// closed form, one straddling segment term by term.
/// Without `with_u` the uncertainty is skipped (returned as 0); a run-time flag, not a
/// const parameter, so the (large, inlined) row loop exists once in the binary.
#[inline(always)]
fn pixel<const L: usize>(c: &[f64], s: &mut Scratch<L>, with_u: bool) -> (f32, f32) {
    // Every per-segment loop runs over all `L` slots (a whole number of vectors for L = 48):
    // slot `n` reads the padding value `c[L]` and is overwritten afterwards with the clamped
    // ends, which is cheaper than the scalar remainder a loop over `L − 1` slots would leave.
    let n = L - 1; // segments
    let c = &c[..L + 1];
    // Each segment's largest upsampled logit (its term nearest the larger end: `a + Δ/8`,
    // plus `3Δ/4` when rising), its ratio argument `−|Δ|/4` and direction in one pass; then
    // the overall largest, with the clamped ends (slot `n`).
    for k in 0..L {
        let (a, b) = (c[k], c[k + 1]);
        let delta = b - a;
        let rise = 0.75 * delta;
        s.peak[k] = a + 0.125 * delta + if rise > 0.0 { rise } else { 0.0 };
        s.args[1][k] = (-0.25 * delta.abs()) as f32;
        s.up[k] = if delta >= 0.0 { 1.0 } else { 0.0 };
    }
    s.peak[n] = if c[L - 1] > c[0] { c[L - 1] } else { c[0] };
    let m = fold4(L, f64::NEG_INFINITY, |k| s.peak[k], |a, b| if b > a { b } else { a });
    // Arguments relative to the max, formed in f64, are ≤ 0 (exactly 0 at the max, so the
    // largest term is exactly 1 and the sum never vanishes): each f32 `exp` is accurate to an
    // ulp or two. All arguments first, then one contiguous `exp` loop.
    for k in 0..L {
        s.args[0][k] = (s.peak[k] - m) as f32;
    }
    s.args[0][n] = (c[0] - m) as f32; // D = 0, 1
    s.args[1][n] = (c[L - 1] - m) as f32; // D = 4L − 2, 4L − 1
    for v in s.args.as_flattened_mut() {
        *v = exp_nonpositive(*v);
    }
    let (e_first, e_last) = (s.args[0][n] as f64, s.args[1][n] as f64);
    for k in 0..L {
        let [t0, t1, t2, t3] = geometric_run(s.args[0][k], s.args[1][k]);
        let mass = (t0 + t1) + (t2 + t3);
        // Σ i·t_i, i = distance from the largest. Falling: the largest is at j = 0, so
        // Σ j·w_j = by_distance; rising: 3·mass − that.
        let by_distance = t1 + 2.0 * t2 + 3.0 * t3;
        s.mass[k] = mass as f64;
        s.moment[k] = (by_distance + s.up[k] * (3.0 * mass - 2.0 * by_distance)) as f64;
    }
    // Slot `n` holds the ends, counted on their own below.
    (s.mass[n], s.moment[n]) = (0.0, 0.0);

    // f64 sums of f32 terms: the first moment about 0 loses nothing that matters (~1e-14 px).
    let last = (4 * L - 2) as f64;
    let total = 2.0 * (e_first + e_last) + sum4(L, |k| s.mass[k]);
    let first = e_first + e_last * (2.0 * last + 1.0) + sum4(L, |k| s.mass[k] * s.start[k] + s.moment[k]);
    let d = first / total;
    if !with_u {
        return (d as f32, 0.0);
    }

    // Σ_{D<d} w·(d − D): the ends, whole segments (last term at start + 3 ≤ d), then the one
    // segment with start < d < start + 3.
    let below = |p: f64| (d - p).max(0.0);
    let mut half = e_first * (below(0.0) + below(1.0)) + e_last * (below(last) + below(last + 1.0));
    half += sum4(L, |k| {
        let whole = if s.start[k] + 3.0 <= d { 1.0 } else { 0.0 };
        whole * (s.mass[k] * (d - s.start[k]) - s.moment[k])
    });
    let k = if d > 2.0 { ((d - 2.0) / 4.0) as usize } else { n }; // truncation = floor here
    if k < n && d < s.start[k] + 3.0 {
        let t = geometric_run(s.args[0][k], s.args[1][k]);
        for j in 0..4 {
            let w = if s.up[k] > 0.0 { t[3 - j] } else { t[j] };
            half += w as f64 * below(s.start[k] + j as f64);
        }
    }
    (d as f32, (2.0 * half / total) as f32)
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
    regress_rows::<L>(cost, grid, Pixels::All, 0..grid.height(), disparity, Some(uncertainty))
}

/// [`regress`] at the pixels of layout `pixels` ([`Pixels::Centres`]: the ones the ×4
/// reduction reads), rows `out_rows` of that layout only: `disparity` and `uncertainty` hold
/// exactly those rows (`out_rows.len() × pixels.cols(grid)`); without `uncertainty` it is not
/// computed (a sixth of the work). Every pixel is computed on its own, so any layout or split
/// into row bands (one per thread) gives bit-identical values.
pub fn regress_rows<const L: usize>(
    cost: &[f32],
    grid: Grid,
    pixels: Pixels,
    out_rows: core::ops::Range<usize>,
    disparity: &mut [f32],
    uncertainty: Option<&mut [f32]>,
) -> Result<(), Error> {
    if L < 2 {
        return Err(Error::Dimensions("regression needs at least 2 levels"));
    }
    if out_rows.start > out_rows.end || out_rows.end > pixels.rows(grid) {
        return Err(Error::Dimensions("regression rows outside the image"));
    }
    let n = out_rows.len() * pixels.cols(grid);
    check_len("cost", cost.len(), L * grid.cells())?;
    check_len("disparity", disparity.len(), n)?;
    if let Some(u) = &uncertainty {
        check_len("uncertainty", u.len(), n)?;
    }
    let job = Job {
        cost,
        grid,
        pixels,
        out_rows,
        disparity,
        uncertainty,
    };
    rows_any::<L>(job);
    Ok(())
}

/// A regression with its lengths checked: what the row loop reads and writes.
struct Job<'a> {
    cost: &'a [f32],
    grid: Grid,
    pixels: Pixels,
    out_rows: core::ops::Range<usize>,
    disparity: &'a mut [f32],
    uncertainty: Option<&'a mut [f32]>,
}

crate::simd::avx2_dispatch!(
    /// [`rows`] for the best instruction set the CPU has (AVX2 has twice the lanes of the
    /// SSE2 baseline; every value is bit-identical either way).
    fn rows_any<const L: usize>(job: Job<'_>) => rows
);

/// The row loop of [`regress_rows`], for whatever instruction set the caller was compiled for
/// (inlined into it); writes the uncertainty only when asked for it.
#[inline(always)]
fn rows<const L: usize>(job: Job<'_>) {
    let Job {
        cost,
        grid,
        pixels,
        out_rows,
        disparity,
        uncertainty,
    } = job;
    let with_u = uncertainty.is_some();
    let uncertainty = uncertainty.unwrap_or_default();
    let cells = grid.cells();
    let (h, w, cols) = (grid.h(), grid.w(), pixels.cols(grid));
    // The column is interpolated in f64: with two near-equal modes far apart the disparity
    // moves ~30 px per unit of logit difference, so f32 interpolation error would show.
    // The column and one padding slot (`pixel` reads `L + 1` values).
    let mut col = [[0.0f64; L]; 2];
    let mut scratch = Scratch::<L>::new();
    // `rows[i]` = the vertical interpolation of cell `x_start + i` for this output row.
    let mut rows = [[0.0f64; L]; TILE];
    for (row, r) in out_rows.enumerate() {
        let (y0, y1, fy) = taps(pixels.full(r), h);
        let fy = fy as f64;
        let mut x_start = usize::MAX; // first cell held in `rows`
        for c in 0..cols {
            let (x0, x1, fx) = taps(pixels.full(c), w);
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
            for ((v, &p), &q) in col[0].iter_mut().zip(a).zip(b) {
                *v = p + fx * (q - p);
            }
            let (d, u) = pixel::<L>(col.as_flattened(), &mut scratch, with_u);
            disparity[row * cols + c] = d;
            if with_u {
                uncertainty[row * cols + c] = u;
            }
        }
    }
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
