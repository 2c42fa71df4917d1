//! Fused trilinear upsampling + softmax + soft-argmin + uncertainty (DESIGN §3).
//!
//! The naive form upsamples the `L×h×w` cost to `maxdisp×H×W` (`align_corners=False` on all
//! three axes), takes a softmax over disparity and the expectation. At 640×480 that volume is
//! 236 MB of f32; here each output pixel is done on its own in O(`maxdisp`) stack space.
//!
//! With the ×4 factor the upsampled logits along disparity are piecewise linear: `D = 0, 1`
//! take `c₀`, `D = 4k+2 … 4k+5` lie between `c_k` and `c_{k+1}` at fractions
//! `1/8, 3/8, 5/8, 7/8`, and `D = 4L−2, 4L−1` take `c_{L−1}`. Relative to a bound on the
//! levels (the larger of the two neighbouring cells' maxima) no upsampled logit is positive,
//! so no term overflows; when the largest term is lost to underflow (levels ~180 logits apart)
//! the pixel is redone relative to the largest upsampled logit itself, whose term is exactly 1.
//!
//! Speed: every weight is a product of eighth powers of one `exp` per level (see `pixel`), so
//! a pixel costs `L` `exp`s, not `4L`; every per-pixel loop runs over contiguous arrays with
//! four-lane partial sums and maxima, so it vectorises with whatever SIMD the target has (SSE2
//! on any x86-64, NEON on aarch64; with `std` on x86-64 an AVX-512F or AVX2 copy is chosen at
//! run time, bit-identical). criterion `regress` at 640×480 (`cargo bench -p dv-core --features std
//! --bench kernels -- regress`): 228 ms for one `exp` per term, 99 ms for a geometric run of
//! two `exp`s per segment, 86 ms with AVX2, 61 ms with the segment peaks in one loop and every
//! loop over whole vectors, 51 ms with one `exp` per level and the uncertainty's whole
//! segments as `d·Σ mass − Σ first`, 45 ms with the bound taken per cell, not per pixel
//! (34 ms without the uncertainty). The strided reads of the
//! `[L][h][w]` cost happen once per cell and output row (the vertical interpolation of a tile
//! of cells), not once per pixel.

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

/// Arguments below this give `e^x = 0`, as `expf` underflows there too.
const EXP_MIN: f32 = -87.0;

/// `e^x` for `x ≤ 0` in f32: `x = n·ln2 + r` with `|r| ≤ ln2/2` ([`exp_reduced`] does the
/// rest). Branch-free (rounding by the 1.5·2²³ trick, underflow by a select) so a loop of
/// them vectorises. Arguments below [`EXP_MIN`] give 0.
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds |v| < 2²² to an integer
    let xc = x.max(EXP_MIN);
    let n = (xc * core::f32::consts::LOG2_E + ROUND) - ROUND;
    // Two-part ln 2 (Cody–Waite) keeps r exact enough at large |n|.
    let r = (xc - n * 0.693_145_75) - n * 1.428_606_8e-6;
    let v = exp_reduced(r, n);
    if x < EXP_MIN {
        0.0
    } else {
        v
    }
}

/// `e^r·2^n` for `|r| ≤ ln2/2` and an integer `n ∈ [−126, 127]`: a degree-7 Taylor polynomial
/// (truncation < 6e-9 relative, so the f32 rounding dominates) and `2^n` put into the exponent
/// bits.
#[inline(always)]
fn exp_reduced(r: f32, n: f32) -> f32 {
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // n + 127 is a normal exponent. It is read off the mantissa of n + 127 + 2²³ (an integer
    // there) and shifted into the exponent field: integer ops only, where `as i32` would be a
    // saturating scalar conversion that stops the loop vectorising.
    let bits = (n + (127.0 + 8_388_608.0)).to_bits() << 23;
    p * f32::from_bits(bits)
}

/// Per-pixel scratch, structure-of-arrays over levels and segments.
struct Scratch<const L: usize> {
    /// Rows `g¹, g³, g⁵, g⁷` of `g_k = e^{(c_k − c_max)/8}` per level (`c_max` ≥ every level),
    /// then a zero row, so that segment `L − 1` may read level `L` (its result is discarded).
    pow: [[f32; L]; 5],
    /// `terms[j][k]`: the weight of `D = 4k + 2 + j` (segment `k`, term `j`) up to a common
    /// factor.
    terms: [[f32; L]; 4],
    /// Segment mass `Σ_j w_j` and first moment `Σ_j (4k + 2 + j)·w_j` (f32 terms summed in f64).
    mass: [f64; L],
    first: [f64; L],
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
            pow: [[0.0; L]; 5],
            terms: [[0.0; L]; 4],
            mass: [0.0; L],
            first: [0.0; L],
            start,
        }
    }

    /// Mass and first moment of each segment from `terms`; slot `L − 1` (no segment) is 0.
    #[inline(always)]
    fn moments(&mut self) {
        for k in 0..L {
            let [t0, t1, t2, t3] = [0, 1, 2, 3].map(|j| self.terms[j][k]);
            let mass = (t0 + t1) + (t2 + t3);
            let moment = t1 + 2.0 * t2 + 3.0 * t3;
            self.mass[k] = mass as f64;
            self.first[k] = self.mass[k] * self.start[k] + moment as f64;
        }
        (self.mass[L - 1], self.first[L - 1]) = (0.0, 0.0);
    }

    /// The exact fallback of [`pixel`] for costs so steep that terms relative to the largest
    /// level underflow: every term's own `exp`, relative to the largest upsampled logit `m`
    /// (the largest term is exactly 1). Returns the end weights (`D = 0, 1` and `D = 4L − 2,
    /// 4L − 1`).
    #[cold]
    fn exact_terms(&mut self, c: &[f64]) -> (f64, f64) {
        let n = L - 1;
        // Segment `k`'s logits are `a + (2j + 1)/8·Δ`: its largest is the term nearest the
        // larger end.
        let mut m = if c[n] > c[0] { c[n] } else { c[0] };
        for k in 0..n {
            let (a, b) = (c[k], c[k + 1]);
            let top = if b > a {
                b - 0.125 * (b - a)
            } else {
                a + 0.125 * (b - a)
            };
            m = if top > m { top } else { m };
        }
        for k in 0..n {
            let delta = c[k + 1] - c[k];
            for j in 0..4 {
                let z = c[k] + (2 * j + 1) as f64 * 0.125 * delta;
                self.terms[j][k] = exp_nonpositive((z - m) as f32);
            }
        }
        self.moments();
        (
            exp_nonpositive((c[0] - m) as f32) as f64,
            exp_nonpositive((c[n] - m) as f32) as f64,
        )
    }
}

/// `f(0) ⊕ … ⊕ f(n−1)` folded in `W` lanes from `init` (independent chains, so it pipelines
/// and vectorises; one running value would be one long dependency chain). The lanes are
/// combined by halving, lane `i` with lane `i + W/2` (for four: `(0 ⊕ 2) ⊕ (1 ⊕ 3)`), which
/// LLVM's SLP pass pairs into vector halves. `W` is a power of two.
#[inline(always)]
fn fold<const W: usize>(n: usize, init: f64, mut f: impl FnMut(usize) -> f64, op: impl Fn(f64, f64) -> f64) -> f64 {
    let mut acc = [init; W];
    let mut k = 0;
    while k + W <= n {
        for (i, a) in acc.iter_mut().enumerate() {
            *a = op(*a, f(k + i));
        }
        k += W;
    }
    for (i, kk) in (k..n).enumerate() {
        acc[i] = op(acc[i], f(kk));
    }
    let mut width = W;
    while width > 1 {
        width /= 2;
        for i in 0..width {
            acc[i] = op(acc[i], acc[i + width]);
        }
    }
    acc[0]
}

/// The largest `f(k)` over `k < n` in four lanes (`−∞` when `n = 0`).
#[inline(always)]
fn max4(n: usize, f: impl FnMut(usize) -> f64) -> f64 {
    fold::<4>(n, f64::NEG_INFINITY, f, |a, b| if b > a { b } else { a })
}

/// Sum of `f(k)` over `k < n` in four f64 lanes.
#[inline(always)]
fn sum4(n: usize, f: impl FnMut(usize) -> f64) -> f64 {
    fold::<4>(n, 0.0, f, |a, b| a + b)
}

/// Sum of `f(k)` over `k < n` in eight f64 lanes (two vectors: half the dependency chain).
#[inline(always)]
fn sum8(n: usize, f: impl FnMut(usize) -> f64) -> f64 {
    fold::<8>(n, 0.0, f, |a, b| a + b)
}

/// Below this total (relative to the reference `c_max` ≥ every level, whose `e^0 = 1` need
/// not be an upsampled logit) the fast terms may have lost precision to underflow, and
/// [`pixel`] takes the exact form. A total of `1e-10 ≈ e^{−23}` keeps every term that matters
/// (within `e^{−30}` of the total) a normal f32. It takes the largest level's neighbours
/// ~180 logits below it, or a reference ~23 logits above the pixel's largest upsampled logit
/// (the reference is the larger of two neighbouring cells' maxima), both far from trained costs.
const FAST_TOTAL_MIN: f64 = 1e-10;

/// Disparity and uncertainty of one pixel from its `L` interpolated logits `c`, given a bound
/// `c_max` ≥ every `c_k` (to an ulp) that is near the largest.
///
/// Segment `k` holds the upsampled logits `(1 − f)·c_k + f·c_{k+1}` at `f = (2j+1)/8`
/// (`j = 0..4`, `D = 4k + 2 + j`), so relative to `c_max` each weight is a product of eighth
/// powers, `g_k^{7−2j}·g_{k+1}^{2j+1}` with `g_k = e^{(c_k − c_max)/8} ≤ 1`:
/// one `exp` per level, not one per term, and no term exceeds 1. When that loses the largest
/// term to underflow (see [`FAST_TOTAL_MIN`]) the pixel is redone term by term.
/// The uncertainty `Σ w·|D − d|` is `2·Σ_{D<d} w·(d − D)` (the signed sum about the mean is
/// zero): whole segments below `d` as `d·Σ mass − Σ first`, one straddling segment term by term.
/// Without `with_u` the uncertainty is skipped (returned as 0); a run-time flag, not a
/// const parameter, so the (large, inlined) row loop exists once in the binary.
#[inline(always)]
fn pixel<const L: usize>(c: &[f64], c_max: f64, s: &mut Scratch<L>, with_u: bool) -> (f32, f32) {
    let n = L - 1; // segments
    let c = &c[..L];
    // `g_k`'s argument `x = (c_k − c_max)/8 ≤ 0` (to an ulp) is formed and reduced to
    // `x = n·ln2 + r` in f64, so `r` is exact to f32 rounding however large `|x|`: next to a
    // sharp peak the largest term is `g_peak⁷·g_k` with `x` far below 0, and an f32 `x` would
    // carry an absolute error of ~2e-6 there (two near-equal modes far apart move the
    // disparity ~30 px per unit of logit difference). Then the f32 polynomial on whole f32
    // vectors.
    const ROUND: f64 = 6_755_399_441_055_744.0; // 1.5·2⁵²: adding it rounds to an integer
    let pow = s.pow.as_flattened_mut();
    let (rs, ns) = pow[..2 * L].split_at_mut(L);
    for ((r, n), &c) in rs.iter_mut().zip(ns.iter_mut()).zip(c) {
        let x = (0.125 * (c - c_max)).max(EXP_MIN as f64);
        let nf = (x * core::f64::consts::LOG2_E + ROUND) - ROUND;
        (*r, *n) = ((x - nf * core::f64::consts::LN_2) as f32, nf as f32);
    }
    for (r, &n) in rs.iter_mut().zip(ns.iter()) {
        // x = EXP_MIN (clamped) stands for anything below: its 2^n·e^r ≈ 1.6e-38 ≪ any term
        // that matters, so no select is needed.
        *r = exp_reduced(*r, n);
    }
    for k in 0..L {
        let g = pow[k];
        let g2 = g * g;
        let g3 = g2 * g;
        let g5 = g3 * g2;
        (pow[L + k], pow[2 * L + k], pow[3 * L + k]) = (g3, g5, g5 * g2);
    }
    let (p1, p3, p5, p7) = (&pow[..=L], &pow[L..=2 * L], &pow[2 * L..=3 * L], &pow[3 * L..=4 * L]);
    // One zipped loop per term: indexed `k`/`k + 1` reads become a scalar recurrence.
    for (t, (lo, hi)) in s.terms.iter_mut().zip([(p7, p1), (p5, p3), (p3, p5), (p1, p7)]) {
        for ((t, &a), &b) in t.iter_mut().zip(&lo[..L]).zip(&hi[1..]) {
            *t = a * b;
        }
    }
    let mut ends = ((p7[0] * p1[0]) as f64, (p7[n] * p1[n]) as f64);
    s.moments();

    let last = (4 * L - 2) as f64;
    let sums = |s: &Scratch<L>, (e_first, e_last): (f64, f64)| {
        let total = 2.0 * (e_first + e_last) + sum4(L, |k| s.mass[k]);
        let first = e_first + e_last * (2.0 * last + 1.0) + sum4(L, |k| s.first[k]);
        (total, first)
    };
    let (mut total, mut first) = sums(s, ends);
    if total < FAST_TOTAL_MIN {
        ends = s.exact_terms(c);
        (total, first) = sums(s, ends);
    }
    let d = first / total;
    if !with_u {
        return (d as f32, 0.0);
    }

    // Σ_{D<d} w·(d − D): the ends, the `whole` segments whose last term `4k + 5 ≤ d`, then
    // the next one, which straddles `d`.
    let (e_first, e_last) = ends;
    let below = |p: f64| (d - p).max(0.0);
    let mut half = e_first * (below(0.0) + below(1.0)) + e_last * (below(last) + below(last + 1.0));
    // `whole` = #{k : 4k + 5 ≤ d} = ⌊(d − 1)/4⌋ (the cast saturates d < 1 to 0). Branch-free
    // from here: a per-pixel branch on `d` mispredicts.
    let whole = (((d - 1.0) * 0.25) as usize).min(n);
    let span = whole.next_multiple_of(8).min(L);
    half += sum8(span, |k| if k < whole { d * s.mass[k] - s.first[k] } else { 0.0 });
    // The straddling segment is the next one, if there is one (its terms past `d` add 0).
    let k = whole.min(n - 1);
    let on = if whole < n { 1.0 } else { 0.0 };
    half += on * sum4(4, |j| s.terms[j][k] as f64 * below(s.start[k] + j as f64));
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

crate::simd::simd_dispatch!(
    /// [`rows`] for the best instruction set the CPU has (AVX2 has twice the lanes of the
    /// SSE2 baseline, AVX-512F four times; every value is bit-identical whichever runs).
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
    let mut col = [0.0f64; L];
    let mut scratch = Scratch::<L>::new();
    // `rows[i]` = the vertical interpolation of cell `x_start + i` for this output row.
    let mut rows = [[0.0f64; L]; TILE];
    // `top[i]`: the largest level of `rows[i]`; a pixel's levels, convex combinations of two
    // rows, lie below the larger of their two (to an ulp).
    let mut top = [0.0f64; TILE];
    for (row, r) in out_rows.enumerate() {
        let (y0, y1, fy) = taps(pixels.full(r), h);
        let fy = fy as f64;
        let mut x_start = usize::MAX; // first cell held in `rows`
        for c in 0..cols {
            let (x0, x1, fx) = taps(pixels.full(c), w);
            if x_start == usize::MAX || x1 >= x_start + TILE {
                // Refill from x0: every later pixel's taps are ≥ x0.
                x_start = x0;
                let n = TILE.min(w - x0);
                let (up, down) = (y0 * w + x0, y1 * w + x0);
                for l in 0..L {
                    // A level's cells are contiguous: interpolate them as one vector, then
                    // scatter into the per-cell columns.
                    let p = &cost[l * cells..];
                    let mut v = [0.0f64; TILE];
                    if let (Some(a), Some(b)) = (p.get(up..up + TILE), p.get(down..down + TILE)) {
                        for ((v, &a), &b) in v.iter_mut().zip(a).zip(b) {
                            *v = a as f64 + fy * (b as f64 - a as f64);
                        }
                    } else {
                        for ((v, &a), &b) in v.iter_mut().zip(&p[up..up + n]).zip(&p[down..down + n]) {
                            *v = a as f64 + fy * (b as f64 - a as f64);
                        }
                    }
                    for (r, &v) in rows.iter_mut().zip(&v).take(n) {
                        r[l] = v;
                    }
                }
                for (r, m) in rows.iter().zip(&mut top).take(n) {
                    *m = max4(L, |k| r[k]);
                }
            }
            let (a, b, fx) = (&rows[x0 - x_start], &rows[x1 - x_start], fx as f64);
            for ((v, &p), &q) in col.iter_mut().zip(a).zip(b) {
                *v = p + fx * (q - p);
            }
            let (ta, tb) = (top[x0 - x_start], top[x1 - x_start]);
            let (d, u) = pixel::<L>(&col, if tb > ta { tb } else { ta }, &mut scratch, with_u);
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
