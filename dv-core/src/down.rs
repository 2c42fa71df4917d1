//! The aggregator's first strided layer: a 3×3×3 convolution with stride 2 and zero padding 1
//! of the cost volume, or of the filtered volume `V ⊙ W` (Eq. 7), down to 1/8 resolution.
//!
//! Why it lives here rather than in the graph: it is the only full-resolution 3-D
//! convolution of the reference aggregators, and in tract it needs the whole volume as an f32
//! tensor (59 MB at 640×480), the product `V ⊙ W` as another, and a zero-padded copy (63 MB)
//! before its matrix product — the graph run's memory peak and ~90 ms a pass. Here each
//! output row reads the 9 input rows per channel it needs straight from the stored (f16)
//! volume, widened, multiplied by `W` and split into even and odd columns in a small scratch
//! that stays in cache. `dv-tract` peels such a convolution off a graph at plan time (when it
//! finds one) and feeds its output to the graph as an input.
//!
//! ```
//! use dv_core::down::Down;
//! use dv_core::{VolumeData, VolumeView};
//! // One channel in and out, the centre tap only: every other voxel, plus 1.
//! let mut weights = [0.0f32; 27];
//! weights[13] = 1.0;
//! let down = Down::new(&weights, &[1.0])?;
//! let data: Vec<f32> = (0..2 * 4 * 4).map(|i| i as f32).collect();
//! let v = VolumeView::new(VolumeData::F32(&data), 1, 2, 4, 4)?;
//! assert_eq!(Down::output_dims(&v), (1, 2, 2));
//! let mut out = [0.0f32; 4];
//! let mut scratch = vec![0.0f32; Down::scratch_len(&v)];
//! down.run(&v, None, 0..1, &mut out, &mut scratch)?;
//! assert_eq!(out, [1.0, 3.0, 9.0, 11.0]);
//! # Ok::<(), dv_core::Error>(())
//! ```

use crate::error::{check_len, Error};
use crate::head::TAPS;
use crate::volume::VolumeView;
use core::ops::Range;

/// The weights (`[O][C][3][3][3]`, depth then rows then columns) and biases (`[O]`) of a
/// stride-2 3×3×3 convolution.
#[derive(Debug, Clone, Copy)]
pub struct Down<'a> {
    weights: &'a [f32],
    bias: &'a [f32],
}

/// Output columns computed together, their sums kept in registers across all `27·C` taps.
/// With [`BLOCK`] channels that is 10 AVX2 registers (20 NEON ones). A loop of 40 is also past
/// LLVM's full-unroll size: at 16 columns × 4 channels the release build (fat LTO) unrolled
/// it and left it scalar, 3× slower (criterion `down_c16_o16_filtered` with
/// `--profile release`: 188 ms, now 58 ms). 640-pixel-wide frames have 80 output columns.
const CHUNK: usize = 40;
/// Output channels computed together (they share every input load).
const BLOCK: usize = 2;
/// Input rows per channel one output row reads: 3 depth taps × 3 row taps.
const ROWS: usize = 9;

impl<'a> Down<'a> {
    /// A convolution from `weights.len() / (27·bias.len())` channels to `bias.len()`; all
    /// values finite.
    pub fn new(weights: &'a [f32], bias: &'a [f32]) -> Result<Self, Error> {
        let per_output = TAPS * bias.len();
        if bias.is_empty() || weights.is_empty() || !weights.len().is_multiple_of(per_output) {
            return Err(Error::Dimensions("down weights must be O·C·27 values for O biases"));
        }
        if !weights.iter().chain(bias).all(|w| w.is_finite()) {
            return Err(Error::NonFinite("down weights"));
        }
        Ok(Down { weights, bias })
    }

    /// Input channels `C`.
    pub fn inputs(&self) -> usize {
        self.weights.len() / (TAPS * self.bias.len())
    }

    /// Output channels `O`.
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// The output's `(levels, rows, cols)` for `v`: each axis `⌈n / 2⌉` (stride 2, padding 1).
    pub fn output_dims(v: &VolumeView<'_>) -> (usize, usize, usize) {
        (v.levels().div_ceil(2), v.h().div_ceil(2), v.w().div_ceil(2))
    }

    /// f32s of scratch [`Down::run`] needs for `v`: one input row, and the 9 rows of every
    /// channel one output row reads, split into even and odd columns.
    pub fn scratch_len(v: &VolumeView<'_>) -> usize {
        v.w() + v.channels() * ROWS * row_stride(v.w().div_ceil(2))
    }

    /// Output channels `outputs` (all of them: `0..O`) of the convolution of `v`, or of
    /// `V ⊙ W` when `filter` (`L·h·w`) is `W`, multiplied into each input value first (as the
    /// graph's product is): `out` holds exactly those channels, `[outputs][L'][h'][w']` with
    /// the dims of [`Down::output_dims`]. Every value is the bias plus, in order of channel,
    /// depth tap, row tap and column tap, the products with the zero-padded input, whatever
    /// the split of the channels (one band per thread) or the instruction set: every split
    /// gives bit-identical values.
    pub fn run(
        &self,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        outputs: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        if v.channels() != self.inputs() {
            return Err(Error::Dimensions("down input channels differ from the volume's"));
        }
        if outputs.start > outputs.end || outputs.end > self.outputs() {
            return Err(Error::Dimensions("down output channels out of range"));
        }
        if let Some(f) = filter {
            check_len("filter", f.len(), v.levels() * v.cells())?;
        }
        let (lo, ho, wo) = Self::output_dims(v);
        check_len("down output", out.len(), outputs.len() * lo * ho * wo)?;
        check_len("down scratch", scratch.len(), Self::scratch_len(v))?;
        rows_any(Job {
            down: *self,
            v,
            filter,
            outputs,
            out,
            scratch,
        });
        Ok(())
    }
}

/// Floats of one scratch row for `wo` output columns: the even input columns (`wp` values,
/// `wp` = `wo` rounded up to [`CHUNK`]), then the odd ones behind a leading zero (`wp + 1`),
/// so the three column taps of output `x` are `odd[x]`, `even[x]` and `odd[x + 1]`.
fn row_stride(wo: usize) -> usize {
    2 * wo.div_ceil(CHUNK) * CHUNK + 1
}

/// A convolution with its lengths checked.
struct Job<'a, 'v> {
    down: Down<'a>,
    v: &'a VolumeView<'v>,
    filter: Option<&'a [f32]>,
    outputs: Range<usize>,
    out: &'a mut [f32],
    scratch: &'a mut [f32],
}

crate::simd::avx2_dispatch!(
    /// [`rows_loop`] for the best instruction set the CPU has.
    fn rows_any(job: Job<'_, '_>) => rows_loop
);

/// One output row at a time: gather its input rows into the scratch, then every block of
/// output channels over every chunk of columns.
#[inline(always)]
fn rows_loop(job: Job<'_, '_>) {
    let Job {
        down,
        v,
        filter,
        outputs,
        out,
        scratch,
    } = job;
    let (channels, levels, h, w) = (v.channels(), v.levels(), v.h(), v.w());
    let (lo, ho, wo) = Down::output_dims(v);
    let wp = wo.div_ceil(CHUNK) * CHUNK;
    let stride = row_stride(wo);
    let (cells, out_plane) = (h * w, ho * wo);
    let out_volume = lo * out_plane;
    let per_output = channels * TAPS;
    let (tmp, rows) = scratch.split_at_mut(w);
    // The gathered rows of channel c and depth tap dl sit in three slots, input row y in slot
    // (y + 1) % 3: output row oy reads rows 2·oy − 1 ..= 2·oy + 1, so the next one reuses the
    // last of them and gathers two.
    let slot = |y: usize| (y + 1) % 3;
    for ol in 0..lo {
        for oy in 0..ho {
            let fresh = if oy == 0 { 0..3 } else { 1..3 };
            for r in (0..channels * 3).flat_map(|cd| fresh.clone().map(move |dy| (cd, dy))) {
                let ((cd, dy), c, dl) = (r, r.0 / 3, r.0 % 3);
                let at_row = (cd * 3 + slot(2 * oy + dy)) * stride;
                let row = &mut rows[at_row..at_row + stride];
                let l = (2 * ol + dl).checked_sub(1).filter(|&l| l < levels);
                let y = (2 * oy + dy).checked_sub(1).filter(|&y| y < h);
                let (Some(l), Some(y)) = (l, y) else {
                    row.fill(0.0);
                    continue;
                };
                v.row_f32(c, l * cells + y * w, filter, tmp);
                split_columns(tmp, row, wp);
            }
            let slots = [slot(2 * oy), slot(2 * oy + 1), slot(2 * oy + 2)];
            let rows = &*rows;
            let mut o = outputs.start;
            while o < outputs.end {
                let n = (outputs.end - o).min(BLOCK);
                for x0 in (0..wo).step_by(CHUNK) {
                    let take = (wo - x0).min(CHUNK);
                    let mut store = |k: usize, acc: &[f32; CHUNK]| {
                        let at = (o + k - outputs.start) * out_volume + ol * out_plane + oy * wo + x0;
                        out[at..at + take].copy_from_slice(&acc[..take]);
                    };
                    let weights = &down.weights[o * per_output..];
                    if n == BLOCK {
                        let acc = block::<BLOCK>(weights, &down.bias[o..], per_output, rows, (stride, wp, slots), x0);
                        acc.iter().enumerate().for_each(|(k, a)| store(k, a));
                    } else {
                        for k in 0..n {
                            let w = &weights[k * per_output..];
                            let [acc] = block::<1>(w, &down.bias[o + k..], per_output, rows, (stride, wp, slots), x0);
                            store(k, &acc);
                        }
                    }
                }
                o += n;
            }
        }
    }
}

/// `x` split into `row`'s even columns (`wp` values) and odd columns behind a leading zero
/// (`wp + 1`), zeros past the input.
#[inline(always)]
fn split_columns(x: &[f32], row: &mut [f32], wp: usize) {
    let (even, odd) = row.split_at_mut(wp);
    let pairs = x.len() / 2;
    odd[0] = 0.0;
    for ((e, o), p) in even.iter_mut().zip(&mut odd[1..]).zip(x.chunks_exact(2)) {
        *e = p[0];
        *o = p[1];
    }
    even[pairs..].fill(0.0);
    odd[pairs + 1..].fill(0.0);
    if x.len() % 2 == 1 {
        even[pairs] = x[x.len() - 1];
    }
}

/// [`CHUNK`] columns from `x0` of `N` consecutive output channels (`weights` and `bias` start
/// at the first): the bias, then per gathered row its three column taps, left to right.
#[inline(always)]
fn block<const N: usize>(
    weights: &[f32],
    bias: &[f32],
    per_output: usize,
    rows: &[f32],
    (stride, wp, slots): (usize, usize, [usize; 3]),
    x0: usize,
) -> [[f32; CHUNK]; N] {
    let mut acc = [[0.0f32; CHUNK]; N];
    for (a, &b) in acc.iter_mut().zip(bias) {
        *a = [b; CHUNK];
    }
    for (cd, three) in rows.chunks_exact(3 * stride).enumerate() {
        for (dy, &slot) in slots.iter().enumerate() {
            let r = cd * 3 + dy;
            let row = &three[slot * stride..][..stride];
            let even = &row[x0..][..CHUNK];
            let odd = &row[wp + x0..][..CHUNK + 1];
            for (k, a) in acc.iter_mut().enumerate() {
                let t = &weights[k * per_output + 3 * r..][..3];
                let (t0, t1, t2) = (t[0], t[1], t[2]);
                for j in 0..CHUNK {
                    a[j] = a[j] + t0 * odd[j] + t1 * even[j] + t2 * odd[j + 1];
                }
            }
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::lcg;
    use crate::volume::VolumeData;
    use half::f16;

    /// The convolution written out term by term from its definition, in f64.
    fn naive(
        x: &[f32],
        filt: Option<&[f32]>,
        w: &[f32],
        bias: &[f32],
        (c, l, h, wd): (usize, usize, usize, usize),
    ) -> Vec<f64> {
        let (lo, ho, wo) = (l.div_ceil(2), h.div_ceil(2), wd.div_ceil(2));
        let mut out = vec![0.0; bias.len() * lo * ho * wo];
        for (o, &b) in bias.iter().enumerate() {
            for z in 0..lo {
                for y in 0..ho {
                    for q in 0..wo {
                        let mut s = f64::from(b);
                        for ch in 0..c {
                            for (dz, dy, dx) in (0..27).map(|t| (t / 9, t / 3 % 3, t % 3)) {
                                let (zz, yy, xx) = (2 * z + dz, 2 * y + dy, 2 * q + dx);
                                if zz < 1 || yy < 1 || xx < 1 || zz > l || yy > h || xx > wd {
                                    continue;
                                }
                                let at = ((zz - 1) * h + yy - 1) * wd + xx - 1;
                                let f = filt.map_or(1.0, |f| f64::from(f[at]));
                                let v = f64::from(x[ch * l * h * wd + at]) * f;
                                s += f64::from(w[(o * c + ch) * 27 + dz * 9 + dy * 3 + dx]) * v;
                            }
                        }
                        out[((o * lo + z) * ho + y) * wo + q] = s;
                    }
                }
            }
        }
        out
    }

    #[test]
    fn matches_the_definition_on_odd_sizes() {
        // Odd and even axes, one-wide axes, more columns than a chunk, channel tails.
        for &(c, o, dims) in &[
            (3, 5, (5, 4, 7)),
            (2, 1, (1, 1, 1)),
            (1, 4, (3, 1, 5)),
            (4, 6, (2, 6, 1)),
            (2, 9, (4, 5, 67)),
        ] {
            let (l, h, w) = dims;
            let n = l * h * w;
            let x = lcg(1, c * n);
            let halves: Vec<f16> = x.iter().map(|&v| f16::from_f32(v)).collect();
            let widened: Vec<f32> = halves.iter().map(|v| v.to_f32()).collect();
            let filt = lcg(5, n);
            let (weights, bias) = (lcg(2, o * c * 27), lcg(3, o));
            let down = Down::new(&weights, &bias).unwrap();
            for (data, input, f) in [
                (VolumeData::F32(&x), &x, None),
                (VolumeData::F16(&halves), &widened, Some(filt.as_slice())),
            ] {
                let v = VolumeView::new(data, c, l, h, w).unwrap();
                let (lo, ho, wo) = Down::output_dims(&v);
                let mut out = vec![0.0f32; o * lo * ho * wo];
                let mut scratch = vec![0.0f32; Down::scratch_len(&v)];
                down.run(&v, f, 0..o, &mut out, &mut scratch).unwrap();
                for (i, (a, b)) in out
                    .iter()
                    .zip(naive(input, f, &weights, &bias, (c, l, h, w)))
                    .enumerate()
                {
                    // 27·C products of |·| ≤ 0.25: f32 summation error well under 1e-5.
                    assert!((f64::from(*a) - b).abs() < 1e-5, "{c} {o} {dims:?} [{i}] {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn channel_bands_are_bit_identical() {
        let (c, o, l, h, w) = (3, 7, 5, 6, 21);
        let x = lcg(3, c * l * h * w);
        let (weights, bias) = (lcg(4, o * c * 27), lcg(6, o));
        let down = Down::new(&weights, &bias).unwrap();
        let v = VolumeView::new(VolumeData::F32(&x), c, l, h, w).unwrap();
        let (lo, ho, wo) = Down::output_dims(&v);
        let per = lo * ho * wo;
        let mut scratch = vec![0.0f32; Down::scratch_len(&v)];
        let mut whole = vec![0.0f32; o * per];
        down.run(&v, None, 0..o, &mut whole, &mut scratch).unwrap();
        let mut banded = vec![0.0f32; o * per];
        let (a, b) = banded.split_at_mut(2 * per);
        down.run(&v, None, 0..2, a, &mut scratch).unwrap();
        down.run(&v, None, 2..o, b, &mut scratch).unwrap();
        assert_eq!(whole, banded);
    }

    #[test]
    fn refuses_bad_shapes_and_values() {
        let w = [0.0f32; 2 * 27];
        assert!(matches!(Down::new(&w[..53], &[0.0]), Err(Error::Dimensions(_))));
        assert!(matches!(Down::new(&w, &[0.0; 3]), Err(Error::Dimensions(_))));
        assert!(matches!(Down::new(&[], &[0.0]), Err(Error::Dimensions(_))));
        assert!(matches!(Down::new(&w, &[f32::NAN]), Err(Error::NonFinite(_))));
        let down = Down::new(&w, &[0.0]).unwrap(); // 2 channels → 1
        let data = [0.0f32; 2 * 2 * 3 * 4];
        let v = VolumeView::new(VolumeData::F32(&data), 2, 2, 3, 4).unwrap();
        let mut scratch = vec![0.0f32; Down::scratch_len(&v)];
        let mut out = [0.0f32; 4];
        assert!(matches!(
            down.run(&v, None, 0..1, &mut out[..3], &mut scratch),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            down.run(&v, Some(&[1.0; 5]), 0..1, &mut out, &mut scratch),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            down.run(&v, None, 0..1, &mut out, &mut scratch[1..]),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            down.run(&v, None, 0..2, &mut out, &mut scratch),
            Err(Error::Dimensions(_))
        ));
        let one = VolumeView::new(VolumeData::F32(&data[..12]), 1, 1, 3, 4).unwrap();
        assert!(matches!(
            down.run(&one, None, 0..1, &mut out[..4], &mut scratch),
            Err(Error::Dimensions(_))
        ));
    }
}
