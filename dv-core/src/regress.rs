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
/// `src = (i + 0.5)/4 − 0.5 = (2i − 3)/8`, clamped below at 0 and above at `n − 1`. Returns
/// the two cells and the upper one's weight in eighths, `m ∈ {1, 3, 5, 7}` (always odd). A
/// clamped index gets the same cell twice (with `m = 1`), which weighs it fully either way.
#[inline(always)]
fn taps(i: usize, n: usize) -> (usize, usize, usize) {
    let num = 2 * i as isize - 3;
    if num <= 0 {
        return (0, 0, 1);
    }
    let i0 = (num / 8) as usize;
    if i0 >= n - 1 {
        (n - 1, n - 1, 1)
    } else {
        (i0, i0 + 1, (num % 8) as usize)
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

/// Arguments below this clamp in [`exp64`] (`e^{−700}` is still a normal f64). A level
/// clamped there lies over 358 400 logits below its cell's largest ([`cell_powers`] scales
/// by 1/512); every trilinear weight of a cell is at least 1/512, so every term it enters lies
/// over 700 logits below the pixel's reference, where no term matters.
const EXP64_MIN: f64 = -700.0;

/// `e^x` in f64 for `x ≤ 0` (arguments below [`EXP64_MIN`] clamp to it): `x = n·ln2 + r`,
/// `|r| ≤ ln2/2`, a degree-10 Taylor polynomial (truncation < 3e-13 relative) and `2^n` put
/// into the exponent bits. Branch-free, so a loop of them vectorises.
#[inline(always)]
fn exp64(x: f64) -> f64 {
    const ROUND: f64 = 6_755_399_441_055_744.0; // 1.5·2⁵²: adding it rounds to an integer
                                                // ln 2 in two parts (fdlibm's): `n·LN2_HI` is exact for |n| < 2³².
    const LN2_HI: f64 = 6.931_471_803_691_238_2e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    let x = x.max(EXP64_MIN);
    let n = (x * core::f64::consts::LOG2_E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 3_628_800.0;
    for k in (1..10).rev() {
        p = p * r + 1.0 / FACTORIAL[k];
    }
    p = p * r + 1.0;
    // n + 1023 ∈ [13, 1023] is a normal exponent, read off the mantissa of n + 1023 + 2⁵²
    // and shifted into the exponent field (integer ops, as in `exp_reduced`).
    let bits = (n + (1023.0 + 4_503_599_627_370_496.0)).to_bits() << 52;
    p * f64::from_bits(bits)
}

/// `k!` for `k < 10`, the Taylor coefficients' denominators.
const FACTORIAL: [f64; 10] = [1.0, 1.0, 2.0, 6.0, 24.0, 120.0, 720.0, 5040.0, 40_320.0, 362_880.0];

/// The odd powers `v¹, v³, v⁵, v⁷` of `L` values, indexed `(p − 1)/2`; `v[0]` holds `v` on
/// entry. An upsampling weight `m/8` (odd `m`) and its complement `(8 − m)/8` pick rows
/// `(m − 1)/2` and `(7 − m)/2`.
type Odd<const L: usize> = [[f64; L]; 4];

/// Fills rows 1–3 of `v` from row 0.
#[inline(always)]
fn odd_powers<const L: usize>(v: &mut Odd<L>) {
    let [v1, v3, v5, v7] = v;
    for (((&a, a3), a5), a7) in v1.iter().zip(v3).zip(v5).zip(v7) {
        let a2 = a * a;
        *a3 = a2 * a;
        *a5 = *a3 * a2;
        *a7 = *a5 * a2;
    }
}

/// `(v_lo^{8−m} · v_hi^m)` per level: the exponential of an upsampled (interpolated at
/// `m/8`) argument from the odd powers of the exponentials at its two taps.
#[inline(always)]
fn blend<const L: usize>(lo: &Odd<L>, hi: &Odd<L>, m: usize, out: &mut [f64; L]) {
    for ((o, &a), &b) in out.iter_mut().zip(&lo[(7 - m) / 2]).zip(&hi[(m - 1) / 2]) {
        *o = a * b;
    }
}

/// The per-cell start of the multiplicative form of [`pixel`] for one row of cells of a
/// strip: `T_k = e^{(c_k − top)/512}` for each of `n` cells `x_s..` of cell row `y` (`top`
/// the cell's largest level, so `T ≤ 1`) and its odd powers.
#[inline(always)]
fn cell_powers<const L: usize>(cost: &[f32], grid: Grid, y: usize, x_s: usize, n: usize, out: &mut [Odd<L>; SPAN]) {
    let cells = grid.cells();
    let at = y * grid.w() + x_s;
    for l in 0..L {
        // A level's cells are contiguous: one row read per level, scattered to the cells.
        for (o, &v) in out.iter_mut().zip(&cost[l * cells + at..][..n]) {
            o[0][l] = v as f64;
        }
    }
    for o in out.iter_mut().take(n) {
        let top = max4(L, |k| o[0][k]);
        // `c − top` is exact in f64 (two f32s), and so is the scaling by a power of two.
        for v in o[0].iter_mut() {
            *v = exp64((*v - top) * (1.0 / 512.0));
        }
        odd_powers(o);
    }
}

/// Per-pixel scratch, structure-of-arrays over levels and segments.
struct Scratch<const L: usize> {
    /// `g_k = e^{(c_k − R)/8}` per level (row 0, filled by [`rows`]), then a zero row, so
    /// that segment `L − 1` reads a level `L` of weight 0 (and gets no mass).
    g: [[f32; L]; 2],
    /// `terms[j][k]`: the weight of `D = 4k + 2 + j` (segment `k`, term `j`) up to a common
    /// factor, in the exact fallback only.
    terms: [[f32; L]; 4],
    /// Segment mass `Σ_j w_j` and first moment `Σ_j (4k + 2 + j)·w_j` (f32 terms summed in f64).
    mass: [f64; L],
    first: [f64; L],
    /// Position of each segment's first term, `4k + 2`.
    start: [f64; L],
}

/// The four weights `a^{7−2j}·b^{2j+1}` of a segment between levels of `g = a` and `b`.
#[inline(always)]
fn segment_terms(a: f32, b: f32) -> [f32; 4] {
    let (a2, b2) = (a * a, b * b);
    let (a3, b3) = (a2 * a, b2 * b);
    let (a5, b5) = (a3 * a2, b3 * b2);
    [a5 * a2 * b, a5 * b3, a3 * b5, a * (b5 * b2)]
}

/// `a⁸` (the weight of an end of the disparity range, two values of one level).
#[inline(always)]
fn eighth(a: f32) -> f64 {
    let a2 = a * a;
    let a4 = a2 * a2;
    (a4 * a4) as f64
}

impl<const L: usize> Scratch<L> {
    fn new() -> Self {
        let mut start = [0.0f64; L];
        for (k, v) in start.iter_mut().enumerate() {
            *v = (4 * k + 2) as f64;
        }
        Scratch {
            g: [[0.0; L]; 2],
            terms: [[0.0; L]; 4],
            mass: [0.0; L],
            first: [0.0; L],
            start,
        }
    }

    /// Mass and first moment of each segment straight from `g`, its four terms summed in
    /// closed form: with `a = g_k`, `b = g_{k+1}`, `Σ_j a^{7−2j} b^{2j+1} = ab(a²+b²)(a⁴+b⁴)`
    /// and `Σ_j j·a^{7−2j} b^{2j+1} = ab·b²((a²+b²)² + 2b⁴)`: all terms positive, so no
    /// cancellation, and fewer roundings than the terms one by one. Slot `L − 1` reads the
    /// zero level and gets 0.
    #[inline(always)]
    fn moments_from_g(&mut self) {
        let g = self.g.as_flattened();
        let segs = g[..L].iter().zip(&g[1..=L]);
        for (((&a, &b), m), (f, &st)) in segs.zip(&mut self.mass).zip(self.first.iter_mut().zip(&self.start)) {
            let (a2, b2) = (a * a, b * b);
            let (a4, b4) = (a2 * a2, b2 * b2);
            let (ab, s2) = (a * b, a2 + b2);
            let mass = ab * s2 * (a4 + b4);
            let moment = ab * b2 * (s2 * s2 + (b4 + b4));
            *m = mass as f64;
            *f = *m * st + moment as f64;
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

/// Below this total (relative to the pixel's reference `R` ≥ every upsampled logit, whose
/// `e^0 = 1` need not be a term) the fast terms may have lost precision to underflow, and
/// [`pixel`] takes the exact form. At `1e-24 ≈ e^{−55}` every term that can move the result by
/// 1e-5 px (within `e^{−17}` of the total) is over `e^{−72}`, a normal f32 (from `e^{−87}`),
/// and so is every factor of it (all are ≤ 1). It takes a pixel whose largest upsampled logit
/// lies ~55 logits below `R` (steep peaks, ~440 logits over their neighbours, or cells peaked
/// at levels far apart on floors ~70 logits down), far from trained costs.
const FAST_TOTAL_MIN: f64 = 1e-24;

/// `e^{−87}`: [`pixel`]'s `g` is kept at or above it (a normal f32), so no product of them
/// starts from a subnormal; a `g` that small only enters terms far below [`FAST_TOTAL_MIN`].
const G_MIN: f64 = 1.646_4e-38;

/// Disparity and uncertainty of one pixel from `g_k = e^{(c_k − R)/8}` of its `L`
/// interpolated logits `c_k` (in `s.g[0]`, from [`rows`]), relative to a reference `R` ≥
/// every `c_k`. `exact_col` gives the `c_k` themselves, for the exact fallback.
///
/// Segment `k` holds the upsampled logits `(1 − f)·c_k + f·c_{k+1}` at `f = (2j+1)/8`
/// (`j = 0..4`, `D = 4k + 2 + j`), so relative to `R` each weight is a product of eighth
/// powers, `g_k^{7−2j}·g_{k+1}^{2j+1}`: no `exp` per term, and no term exceeds 1. When that
/// loses the largest term to underflow (see [`FAST_TOTAL_MIN`]) the pixel is redone term by
/// term.
/// The uncertainty `Σ w·|D − d|` is `2·Σ_{D<d} w·(d − D)` (the signed sum about the mean is
/// zero): whole segments below `d` as `d·Σ mass − Σ first`, one straddling segment term by term.
/// Without `with_u` the uncertainty is skipped (returned as 0); a run-time flag, not a
/// const parameter, so the (large, inlined) row loop exists once in the binary.
#[inline(always)]
fn pixel<const L: usize>(s: &mut Scratch<L>, with_u: bool, exact_col: impl FnOnce() -> [f64; L]) -> (f32, f32) {
    let n = L - 1; // segments
    s.moments_from_g();
    let mut ends = (eighth(s.g[0][0]), eighth(s.g[0][n]));

    let last = (4 * L - 2) as f64;
    let sums = |s: &Scratch<L>, (e_first, e_last): (f64, f64)| {
        let total = 2.0 * (e_first + e_last) + sum4(L, |k| s.mass[k]);
        let first = e_first + e_last * (2.0 * last + 1.0) + sum4(L, |k| s.first[k]);
        (total, first)
    };
    let (mut total, mut first) = sums(s, ends);
    let exact = total < FAST_TOTAL_MIN;
    if exact {
        ends = s.exact_terms(&exact_col());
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
    let terms = if exact {
        [0, 1, 2, 3].map(|j| s.terms[j][k])
    } else {
        let g = s.g.as_flattened();
        segment_terms(g[k], g[k + 1])
    };
    half += on * sum4(4, |j| terms[j] as f64 * below(s.start[k] + j as f64));
    (d as f32, (2.0 * half / total) as f32)
}

/// The slot of `slots` that holds cell row `y` of the strip of `n` cells from `x_s`, filled
/// now if neither does, in place of the slot that does not hold `keep` (the row's other cell
/// row). Rows go down, so the slot replaced is never needed again.
#[inline(always)]
fn slot<const L: usize>(
    slots: &mut [[Odd<L>; SPAN]; 2],
    tags: &mut [usize; 2],
    (y, keep): (usize, usize),
    cost: &[f32],
    grid: Grid,
    (x_s, n): (usize, usize),
) -> usize {
    if let Some(i) = tags.iter().position(|&t| t == y) {
        return i;
    }
    let i = usize::from(tags[0] == keep);
    cell_powers::<L>(cost, grid, y, x_s, n, &mut slots[i]);
    tags[i] = y;
    i
}

/// Cells a strip's pixels take their left tap from; a strip holds `SPAN = TILE + 1` cells
/// (the last one for the right taps).
const TILE: usize = 8;
/// Cells held per strip.
const SPAN: usize = TILE + 1;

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
    let (h, w, cols) = (grid.h(), grid.w(), pixels.cols(grid));
    let mut scratch = Scratch::<L>::new();
    // The multiplicative form (see the module docs): a pixel's logits are interpolations at
    // eighths, so `e^{(c − R)/8}` is a product of odd powers of per-cell exponentials
    // `T = e^{(level − top)/512}` — vertically `U = T₀^{8−m}·T₁^m = e^{(v − R_v)/64}`, then
    // horizontally `g = U_a^{8−m}·U_b^m`, where `R` is the same interpolation of the cells'
    // tops (so `R` ≥ every `c_k`, `g ≤ 1`). Everything before `g` is f64 (rounding ~1e-14
    // relative): an f32 logit would carry ~2e-6 logits of error next to a sharp peak, and with
    // two near-equal modes far apart the disparity moves ~30 px per logit.
    // `slots`: the cell powers of two cell rows of the strip (`tags` says which).
    let mut slots = [[[[0.0f64; L]; 4]; SPAN]; 2];
    let mut upow = [[[0.0f64; L]; 4]; SPAN];
    let mut c_begin = 0;
    while c_begin < cols {
        // A strip: the pixels whose taps lie in cells `x_s .. x_s + SPAN`, every row of the band.
        let x_s = taps(pixels.full(c_begin), w).0;
        let n_cells = SPAN.min(w - x_s);
        let mut c_end = c_begin;
        while c_end < cols && taps(pixels.full(c_end), w).1 < x_s + SPAN {
            c_end += 1;
        }
        let mut tags = [usize::MAX; 2];
        for (row, r) in out_rows.clone().enumerate() {
            let (y0, y1, my) = taps(pixels.full(r), h);
            let s0 = slot::<L>(&mut slots, &mut tags, (y0, y1), cost, grid, (x_s, n_cells));
            let s1 = slot::<L>(&mut slots, &mut tags, (y1, y0), cost, grid, (x_s, n_cells));
            for (u, (lo, hi)) in upow.iter_mut().zip(slots[s0].iter().zip(&slots[s1])).take(n_cells) {
                blend(lo, hi, my, &mut u[0]);
                odd_powers(u);
            }
            for c in c_begin..c_end {
                let (x0, x1, mx) = taps(pixels.full(c), w);
                let (ua, ub) = (&upow[x0 - x_s], &upow[x1 - x_s]);
                let g = &mut scratch.g[0];
                for ((g, &a), &b) in g.iter_mut().zip(&ua[(7 - mx) / 2]).zip(&ub[(mx - 1) / 2]) {
                    *g = (a * b).max(G_MIN) as f32;
                }
                // The exact fallback's logits: the bilinear interpolation itself, in f64.
                let exact_col = || {
                    let (fy, fx) = (my as f64 / 8.0, mx as f64 / 8.0);
                    let mut col = [0.0f64; L];
                    for (l, v) in col.iter_mut().enumerate() {
                        let at = |y: usize, x: usize| cost[l * grid.cells() + y * w + x] as f64;
                        let vert = |x: usize| at(y0, x) + fy * (at(y1, x) - at(y0, x));
                        let (p, q) = (vert(x0), vert(x1));
                        *v = p + fx * (q - p);
                    }
                    col
                };
                let (d, u) = pixel::<L>(&mut scratch, with_u, exact_col);
                disparity[row * cols + c] = d;
                if with_u {
                    uncertainty[row * cols + c] = u;
                }
            }
        }
        c_begin = c_end;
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
