//! Fused trilinear upsampling + softmax + soft-argmin + uncertainty (DESIGN §3).
//!
//! The naive form upsamples the `L×h×w` cost to `maxdisp×H×W` (`align_corners=False` on all
//! three axes), takes a softmax over disparity and the expectation. At 640×480 that volume is
//! 236 MB of f32; here each output pixel is done on its own in O(`maxdisp`) stack space.
//!
//! With the ×4 factor the upsampled logits along disparity are piecewise linear: `D = 0, 1`
//! take `c₀`, `D = 4k+2 … 4k+5` lie between `c_k` and `c_{k+1}` at fractions
//! `1/8, 3/8, 5/8, 7/8`, and `D = 4L−2, 4L−1` take `c_{L−1}`. The spatial taps are at
//! eighths too, so every upsampled logit is a combination of cell levels with weights in
//! 512ths, and its softmax weight a product of integer powers of one exponential per cell
//! level, `T = e^{(level − top)/512}` (`top` the cell's largest level): no `exp` per pixel
//! at all. Relative to the same combination of the cells' tops no weight exceeds 1, so none
//! overflows; when the largest is lost to underflow (~55 logits below that reference) the
//! pixel is redone exactly, relative to its largest upsampled logit.
//!
//! Speed: the per-cell exponentials are f64, and so is everything after them (the powers and
//! moments keep f64 accuracy, and f64 does not underflow where f32 would), one per level and
//! cell per frame (an eighth more where strips meet); a row of cells gets its vertical
//! interpolation `U` once per output row; eight consecutive cells' pixels of one column phase then run as the eight
//! lanes of one vector, every value a plain lane-wise sequence of operations (SSE2 on any
//! x86-64, NEON on aarch64; with `std` on x86-64 an AVX-512F or AVX2 copy is chosen at run
//! time, bit-identical). Each of these choices was kept because criterion's `regress` at
//! 640×480 got faster with it (`cargo bench -p dv-core --features std --bench math --
//! regress`, ~19.5 ms against 228 ms for one `exp` per term): per-cell exponentials and the
//! segments' sums in closed form, pixels as lanes, the strip's exponentials as one run, f64
//! moments (no f32 underflow: trained costs have levels far below the rest), and the
//! uncertainty from running sums.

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
/// `|r| ≤ ln2/2`, then `e^r = (e^{r/8})⁸`: a degree-6 Taylor polynomial in `r/8` (truncation
/// < 6e-14 relative, 5e-13 after the three squarings) and `2^n` put into the exponent bits.
/// Branch-free, so a loop of them vectorises.
#[inline(always)]
fn exp64(x: f64) -> f64 {
    // 1.5·2⁵²: adding it rounds to an integer.
    const ROUND: f64 = 6_755_399_441_055_744.0;
    // ln 2 in two parts (fdlibm's, by their bits): `LN2_HI` has 32 low zero bits, so
    // `n·LN2_HI` is exact for |n| < 2³².
    const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
    const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);
    let x = x.max(EXP64_MIN);
    let n = (x * core::f64::consts::LOG2_E + ROUND) - ROUND;
    let r = ((x - n * LN2_HI) - n * LN2_LO) * 0.125;
    let mut p = 1.0 / 720.0;
    for k in (1..6).rev() {
        p = p * r + 1.0 / FACTORIAL[k];
    }
    p = p * r + 1.0;
    let p2 = p * p;
    let p4 = p2 * p2;
    // n + 1023 ∈ [13, 1023] is a normal exponent, read off the mantissa of n + 1023 + 2⁵²
    // and shifted into the exponent field (integer ops, as in `exp_reduced`).
    let bits = (n + (1023.0 + 4_503_599_627_370_496.0)).to_bits() << 52;
    p4 * p4 * f64::from_bits(bits)
}

/// `k!` for `k < 6`, the Taylor coefficients' denominators.
const FACTORIAL: [f64; 6] = [1.0, 1.0, 2.0, 6.0, 24.0, 120.0];

/// Cells a strip of pixels takes its left taps from: one lane each.
const LANES: usize = 8;
/// Cells held per strip: the lanes' cells and the next one (the last lane's right tap).
const SPAN: usize = LANES + 1;

/// A strip's per-cell values, level-major so that a level's cells are contiguous (as in the
/// `[L][h][w]` cost) and the lanes read them as one vector: `[power][level][cell]`, the odd
/// powers `v¹, v³, v⁵, v⁷` indexed `(p − 1)/2`. An upsampling weight `m/8` (odd `m`) and its
/// complement `(8 − m)/8` pick powers `(m − 1)/2` and `(7 − m)/2`.
type Strip<const L: usize> = [[[f64; SPAN]; L]; 4];

/// Fills powers 1–3 of `v` from power 0.
#[inline(always)]
fn odd_powers<const L: usize>(v: &mut Strip<L>) {
    let [v1, v3, v5, v7] = v;
    let rows = v1.as_flattened().iter().zip(v3.as_flattened_mut());
    for ((&a, a3), (a5, a7)) in rows.zip(v5.as_flattened_mut().iter_mut().zip(v7.as_flattened_mut())) {
        let a2 = a * a;
        *a3 = a2 * a;
        *a5 = *a3 * a2;
        *a7 = *a5 * a2;
    }
}

/// `T = e^{(c − top)/512}` for the cells `x_s .. x_s + n` of cell row `y` (`top` each cell's
/// largest level, so `T ≤ 1`), and its odd powers; cells past `n` (past the grid) get `T = 1`
/// and are never read.
#[inline(always)]
fn cell_powers<const L: usize>(cost: &[f32], grid: Grid, y: usize, x_s: usize, n: usize, out: &mut Strip<L>) {
    let cells = grid.cells();
    let at = y * grid.w() + x_s;
    let mut top = [f64::NEG_INFINITY; SPAN];
    for (l, row) in out[0].iter_mut().enumerate() {
        *row = [0.0; SPAN];
        for (o, &v) in row.iter_mut().zip(&cost[l * cells + at..][..n]) {
            *o = v as f64;
        }
        for (t, &v) in top.iter_mut().zip(row.iter()) {
            *t = if v > *t { v } else { *t };
        }
    }
    for row in out[0].iter_mut() {
        // `c − top` is exact in f64 (two f32s), and so is the scaling by a power of two.
        for (v, &t) in row.iter_mut().zip(&top) {
            *v = (*v - t) * (1.0 / 512.0);
        }
    }
    // The exponentials over the whole strip as one run: row by row, a ninth of them would
    // be a scalar remainder.
    for v in out[0].as_flattened_mut() {
        *v = exp64(*v);
    }
    odd_powers(out);
}

/// The slot of `slots` that holds cell row `y` of the strip of `n` cells from `x_s`, filled
/// now if neither does, in place of the slot that does not hold `keep` (the row's other cell
/// row). Rows go down, so the slot replaced is never needed again.
#[inline(always)]
fn slot<const L: usize>(
    slots: &mut [Strip<L>; 2],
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

/// The four weights `a^{7−2j}·b^{2j+1}` of a segment between levels of `g = a` and `b`.
#[inline(always)]
fn segment_terms(a: f64, b: f64) -> [f64; 4] {
    let (a2, b2) = (a * a, b * b);
    let (a3, b3) = (a2 * a, b2 * b);
    let (a5, b5) = (a3 * a2, b3 * b2);
    [a5 * a2 * b, a5 * b3, a3 * b5, a * (b5 * b2)]
}

/// `a⁸` (the weight of an end of the disparity range, two values of one level).
#[inline(always)]
fn eighth(a: f64) -> f64 {
    let a2 = a * a;
    let a4 = a2 * a2;
    a4 * a4
}

/// The two ends of the disparity range (`D = 0, 1` weigh `e_first`, `D = 4L − 2, 4L − 1`
/// weigh `e_last`) added to the segments' `mass` and first moment: the pixel's total weight
/// and first moment.
#[inline(always)]
fn with_ends<const L: usize>((e_first, e_last): (f64, f64), mass: f64, first: f64) -> (f64, f64) {
    let last = (4 * L - 2) as f64;
    (
        2.0 * (e_first + e_last) + mass,
        e_first + e_last * (2.0 * last + 1.0) + first,
    )
}

/// The ends' share of `Σ_{D<d} w·(d − D)` (see [`with_ends`]).
#[inline(always)]
fn ends_below<const L: usize>((e_first, e_last): (f64, f64), d: f64) -> f64 {
    let last = (4 * L - 2) as f64;
    let below = |p: f64| (d - p).max(0.0);
    e_first * (below(0.0) + below(1.0)) + e_last * (below(last) + below(last + 1.0))
}

/// Below this total (relative to the pixel's reference `R` ≥ every upsampled logit, whose
/// `e^0 = 1` need not be a term) the pixel is redone exactly ([`Exact`]). The fast terms are
/// f64 products of `g`s kept at or above [`G_MIN`]; that floor adds at most `G_MIN` to a term
/// (every factor is ≤ 1), so on a total ≥ 1e-24 the `4L` terms move by under 3e-12 of it. It
/// takes a pixel whose largest upsampled logit lies ~55 logits below `R` (steep peaks ~440
/// logits over their neighbours, or cells peaked at levels far apart on floors ~70 logits
/// down), far from trained costs.
const FAST_TOTAL_MIN: f64 = 1e-24;

/// `e^{−87}`: the floor of every `g`, so that `g⁸ ≥ e^{−696}` and every product of the terms
/// stays a normal f64 (subnormal arithmetic is slow on x86).
const G_MIN: f64 = 1.646_4e-38;

/// Per-lane records of the first pass, for the uncertainty: the sums of mass and first moment
/// over the segments before each level (all of them at `L − 1`), and each level's `g`.
struct LaneScratch<const L: usize> {
    mass: [[f64; LANES]; L],
    first: [[f64; LANES]; L],
    g: [[f64; LANES]; L],
}

impl<const L: usize> LaneScratch<L> {
    /// Records level `k`'s sums so far and `g` for the first `N` lanes.
    #[inline(always)]
    fn record<const N: usize>(&mut self, k: usize, mass: &[f64; N], first: &[f64; N], g: &[f64; N]) {
        self.mass[k][..N].copy_from_slice(mass);
        self.first[k][..N].copy_from_slice(first);
        self.g[k][..N].copy_from_slice(g);
    }
}

/// What [`lanes`] gives for each of its pixels.
struct LaneOut<const N: usize> {
    d: [f32; N],
    u: [f32; N],
    /// Below [`FAST_TOTAL_MIN`]: the pixel must be redone exactly.
    total: [f64; N],
}

/// Disparity and uncertainty of `N` pixels at once, one per lane, from the exponentials of
/// their two horizontal taps: pixel `i`'s `g_k = e^{(c_k − R)/8}` is `lo[k][lo_at + i] ·
/// hi[k][hi_at + i]` (the right odd powers of the taps' `U`, see [`rows`]).
///
/// Segment `k` holds the upsampled logits `(1 − f)·c_k + f·c_{k+1}` at `f = (2j+1)/8`
/// (`j = 0..4`, `D = 4k + 2 + j`), so relative to `R` each weight is `a^{7−2j}·b^{2j+1}` with
/// `a = g_k`, `b = g_{k+1}`; the segment's four terms sum in closed form to
/// `ab(a²+b²)(a⁴+b⁴)`, and their first moment `Σ_j j·w_j` to `ab·b²((a²+b²)² + 2b⁴)` (all
/// terms positive: no cancellation). No term exceeds 1. The ends `D = 0, 1` and
/// `D = 4L−2, 4L−1` weigh `g⁸`.
/// Every pixel is computed by the same operations in the same order whatever `N` and
/// wherever its lane, so one pixel's bits never depend on its neighbours.
///
/// The uncertainty `Σ w·|D − d|` is `2·Σ_{D<d} w·(d − D)` (the signed sum about the mean is
/// zero): the whole segments below `d` as `d·M − F` of the running sums, then one straddling
/// segment term by term.
/// Without `with_u` it is skipped (0); a run-time flag, so the row loop exists once.
#[inline(always)]
fn lanes<const L: usize, const N: usize>(
    (lo, lo_at): (&[[f64; SPAN]; L], usize),
    (hi, hi_at): (&[[f64; SPAN]; L], usize),
    s: &mut LaneScratch<L>,
    with_u: bool,
) -> LaneOut<N> {
    let n = L - 1; // segments
    let g_at = |k: usize| -> [f64; N] {
        let (a, b) = (&lo[k][lo_at..lo_at + N], &hi[k][hi_at..hi_at + N]);
        core::array::from_fn(|i| (a[i] * b[i]).max(G_MIN))
    };
    let mut a = g_at(0);
    let e_first = a.map(eighth);
    // `a²`, `a⁴` carried over: this level's are the last segment's `b²`, `b⁴`.
    let mut a2: [f64; N] = core::array::from_fn(|i| a[i] * a[i]);
    let mut a4: [f64; N] = core::array::from_fn(|i| a2[i] * a2[i]);
    let (mut mass, mut first) = ([0.0f64; N], [0.0f64; N]);
    for k in 0..n {
        let b = g_at(k + 1);
        let start = (4 * k + 2) as f64;
        if with_u {
            // The sums before segment `k`, and `g_k`, for the uncertainty.
            s.record(k, &mass, &first, &a);
        }
        for i in 0..N {
            let b = b[i];
            let b2 = b * b;
            let b4 = b2 * b2;
            let (ab, s2) = (a[i] * b, a2[i] + b2);
            let m = ab * s2 * (a4[i] + b4);
            mass[i] += m;
            first[i] += m * start + ab * b2 * (s2 * s2 + (b4 + b4));
            (a2[i], a4[i]) = (b2, b4);
        }
        a = b;
    }
    let e_last = a.map(eighth);
    if with_u {
        s.record(n, &mass, &first, &a);
    }
    let ends: [(f64, f64); N] = core::array::from_fn(|i| (e_first[i], e_last[i]));
    let sums: [(f64, f64); N] = core::array::from_fn(|i| with_ends::<L>(ends[i], mass[i], first[i]));
    let total = sums.map(|(total, _)| total);
    let d = sums.map(|(total, first)| first / total);
    let mut out = LaneOut {
        d: d.map(|d| d as f32),
        u: [0.0; N],
        total,
    };
    if !with_u {
        return out;
    }
    for i in 0..N {
        let d = d[i];
        let half = ends_below::<L>(ends[i], d);
        // `whole` = #{k : 4k + 5 ≤ d} = ⌊(d − 1)/4⌋ (the cast saturates d < 1 to 0): their
        // `Σ (d·mass − first)` is `d·M − F` of the sums before segment `whole`. No
        // cancellation worth the name in f64: it costs at most ~1e-16·d of the uncertainty.
        let whole = (((d - 1.0) * 0.25) as usize).min(n);
        let half = half + (d * s.mass[whole][i] - s.first[whole][i]);
        // The straddling segment is the next one, if there is one (its terms past `d` add 0).
        let k = whole.min(n - 1);
        let on = if whole < n { 1.0 } else { 0.0 };
        let t = segment_terms(s.g[k][i], s.g[k + 1][i]);
        let start = (4 * k + 2) as f64;
        let half = half + on * sum4(4, |j| t[j] * (d - (start + j as f64)).max(0.0));
        out.u[i] = (2.0 * half / total[i]) as f32;
    }
    out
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

/// Sum of `f(k)` over `k < n` in four f64 lanes.
#[inline(always)]
fn sum4(n: usize, f: impl FnMut(usize) -> f64) -> f64 {
    fold::<4>(n, 0.0, f, |a, b| a + b)
}

/// The exact form of a pixel, for costs so steep that the fast terms underflow: every term's
/// own `exp`, relative to the largest upsampled logit (so the largest term is exactly 1).
/// Structure-of-arrays over segments.
struct Exact<const L: usize> {
    /// `terms[j][k]`: the weight of `D = 4k + 2 + j` (segment `k`, term `j`) up to a common
    /// factor.
    terms: [[f32; L]; 4],
    /// Segment mass `Σ_j w_j` and first moment `Σ_j (4k + 2 + j)·w_j` (f32 terms summed in f64).
    mass: [f64; L],
    first: [f64; L],
    /// Position of each segment's first term, `4k + 2`.
    start: [f64; L],
}

impl<const L: usize> Exact<L> {
    fn new() -> Self {
        let mut start = [0.0f64; L];
        for (k, v) in start.iter_mut().enumerate() {
            *v = (4 * k + 2) as f64;
        }
        Exact {
            terms: [[0.0; L]; 4],
            mass: [0.0; L],
            first: [0.0; L],
            start,
        }
    }

    /// Mass and first moment of each segment from `terms`; slot `L − 1` (no segment) is 0.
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

    /// The terms of the pixel of upsampled levels `c`; returns the end weights (`D = 0, 1`
    /// and `D = 4L − 2, 4L − 1`).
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

    /// Disparity and uncertainty (0 without `with_u`) of the pixel of levels `c`.
    #[cold]
    fn pixel(&mut self, c: &[f64; L], with_u: bool) -> (f32, f32) {
        let n = L - 1;
        let ends = self.exact_terms(c);
        let (total, first) = with_ends::<L>(ends, sum4(L, |k| self.mass[k]), sum4(L, |k| self.first[k]));
        let d = first / total;
        if !with_u {
            return (d as f32, 0.0);
        }
        let below = |p: f64| (d - p).max(0.0);
        let mut half = ends_below::<L>(ends, d);
        let whole = (((d - 1.0) * 0.25) as usize).min(n);
        half += sum4(whole, |k| d * self.mass[k] - self.first[k]);
        if whole < n {
            half += sum4(4, |j| self.terms[j][whole] as f64 * below(self.start[whole] + j as f64));
        }
        (d as f32, (2.0 * half / total) as f32)
    }
}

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
/// computed (about a fifth of the work). Every pixel is computed on its own, so any layout or
/// split into row bands (one per thread) gives bit-identical values. It needs no heap and
/// about `1.1·L` KB of stack (53 KB at `L = 48`: a strip's per-cell powers for two cell rows
/// and one output row, and the lanes' running sums).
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

crate::simd_dispatch!(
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
    // The multiplicative form (see the module docs): a pixel's logits are interpolations at
    // eighths, so `e^{(c − R)/8}` is a product of odd powers of per-cell exponentials
    // `T = e^{(level − top)/512}` — vertically `U = T₀^{8−m}·T₁^m = e^{(v − R_v)/64}`, then
    // horizontally `g = U_a^{8−m}·U_b^m`, where `R` is the same interpolation of the cells'
    // tops (so `R` ≥ every `c_k`, `g ≤ 1`). Everything from the exponentials on is f64
    // (rounding ~1e-14 relative): an f32 logit would carry ~2e-6 logits of error next to a
    // sharp peak, and with two near-equal modes far apart the disparity moves ~30 px per logit.
    //
    // Pixels between cells `j` and `j + 1` sit at columns `4j + 2 + q` (`q = 0..4`, weight
    // `(2q + 1)/8` on `j + 1`); a strip takes `LANES` consecutive `j` as lanes, one column
    // phase `q` at a time. The columns by the edges (0, 1 and the last two) weigh one cell.
    let phases: &[usize] = match pixels {
        Pixels::All => &[0, 1, 2, 3],
        Pixels::Centres => &[0, 3],
    };
    let column = |j: usize, q: usize| match pixels {
        Pixels::All => 4 * j + 2 + q,
        Pixels::Centres => 2 * j + 1 + q / 3,
    };
    let (left, right): (&[usize], &[usize]) = match pixels {
        Pixels::All => (&[0, 1], &[cols - 2, cols - 1]),
        Pixels::Centres => (&[0], &[cols - 1]),
    };
    // `slots`: the cell powers of two cell rows of the strip (`tags` says which); `upow`: a
    // row's `U` and its odd powers.
    let mut slots = [[[[0.0f64; SPAN]; L]; 4]; 2];
    let mut upow = [[[0.0f64; SPAN]; L]; 4];
    let mut lane = LaneScratch::<L> {
        mass: [[0.0; LANES]; L],
        first: [[0.0; LANES]; L],
        g: [[0.0; LANES]; L],
    };
    let mut exact = Exact::<L>::new();
    let bases = w - 1; // lanes `j` with a cell `j + 1`
    let mut x_s = 0;
    while x_s < bases.max(1) {
        let n_cells = SPAN.min(w - x_s);
        let n_lanes = LANES.min(bases.saturating_sub(x_s));
        let last_strip = x_s + LANES >= bases;
        let mut tags = [usize::MAX; 2];
        for (row, r) in out_rows.clone().enumerate() {
            let (y0, y1, my) = taps(pixels.full(r), h);
            let s0 = slot::<L>(&mut slots, &mut tags, (y0, y1), cost, grid, (x_s, n_cells));
            let s1 = slot::<L>(&mut slots, &mut tags, (y1, y0), cost, grid, (x_s, n_cells));
            let (lo, hi) = (&slots[s0][(7 - my) / 2], &slots[s1][(my - 1) / 2]);
            for ((u, &a), &b) in upow[0]
                .as_flattened_mut()
                .iter_mut()
                .zip(lo.as_flattened())
                .zip(hi.as_flattened())
            {
                *u = a * b;
            }
            odd_powers(&mut upow);
            // One pixel's result; `(x0, x1, mx)` its horizontal taps, for the exact form.
            let mut put = |col: usize, d: f32, u: f32, total: f64, (x0, x1, mx): (usize, usize, usize)| {
                let (d, u) = if total < FAST_TOTAL_MIN {
                    let (fy, fx) = (my as f64 / 8.0, mx as f64 / 8.0);
                    let mut c = [0.0f64; L];
                    for (l, v) in c.iter_mut().enumerate() {
                        let at = |y: usize, x: usize| cost[l * grid.cells() + y * w + x] as f64;
                        let vert = |x: usize| at(y0, x) + fy * (at(y1, x) - at(y0, x));
                        let (p, q) = (vert(x0), vert(x1));
                        *v = p + fx * (q - p);
                    }
                    exact.pixel(&c, with_u)
                } else {
                    (d, u)
                };
                disparity[row * cols + col] = d;
                if with_u {
                    uncertainty[row * cols + col] = u;
                }
            };
            for &q in phases.iter().filter(|_| n_lanes > 0) {
                let out = lanes::<L, LANES>((&upow[3 - q], 0), (&upow[q], 1), &mut lane, with_u);
                for i in 0..n_lanes {
                    let j = x_s + i;
                    put(column(j, q), out.d[i], out.u[i], out.total[i], (j, j + 1, 2 * q + 1));
                }
            }
            let edges = [(x_s == 0, left, 0), (last_strip, right, w - 1)];
            for (&col, cell) in edges
                .iter()
                .filter(|e| e.0)
                .flat_map(|e| e.1.iter().map(move |c| (c, e.2)))
            {
                let at = cell - x_s;
                let out = lanes::<L, 1>((&upow[3], at), (&upow[0], at), &mut lane, with_u);
                put(col, out.d[0], out.u[0], out.total[0], (cell, cell, 1));
            }
        }
        x_s += LANES;
    }
}

/// The maximum disparity (pixels, exclusive) that `L` levels cover.
pub const fn maxdisp(levels: usize) -> usize {
    levels * DOWNSAMPLE
}

#[cfg(test)]
mod tests {
    use super::{exp64, exp_nonpositive, EXP64_MIN};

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

    /// The f64 exponential of the per-cell weights against `exp`: 1e-12 relative over the
    /// arguments the regression gives it (`(level − top)/512`, clamped at −700).
    #[test]
    fn exp64_is_accurate() {
        let mut worst = 0.0f64;
        for i in 0..=400_000 {
            // Dense near 0 (trained costs), then out to the clamp.
            for x in [-(i as f64) / 400_000.0, -700.0 * i as f64 / 400_000.0] {
                let rel = (exp64(x) - x.exp()).abs() / x.exp();
                worst = worst.max(rel);
            }
        }
        assert!(worst < 1e-12, "worst relative error {worst:e}");
        assert_eq!(exp64(0.0), 1.0);
        assert_eq!(exp64(-1e6), exp64(EXP64_MIN));
    }
}
