//! The aggregators' 3×3×3 convolutions (zero padding 1, stride 1 or 2, optional ReLU) of a
//! volume — the cost volume, the filtered volume `V ⊙ W` (Eq. 9), or a layer's f32 output.
//!
//! Why they live here rather than in the graph: the first, strided one is the aggregators'
//! only full-resolution 3-D convolution, and in tract it needs the whole volume as an f32
//! tensor (59 MB at 640×480), the product `V ⊙ W` as another, and a zero-padded copy (63 MB)
//! before its matrix product — the graph run's memory peak and ~90 ms a pass; the stride-1 one
//! behind it is as many multiply-adds, run by tract as a matrix product over a lazily built
//! im2col matrix. Here each output row reads the 9 input rows per channel it needs straight
//! from the (f16 or f32) volume, widened, multiplied by `W` (stride 2: split into odd and even
//! columns) in a small scratch that stays in cache, and runs on [`crate::conv2d`]'s register
//! tiles (fused multiply-adds, AVX-512 / AVX2 / NEON): a 3-D convolution of `C` channels is a
//! 2-D one of `3·C` (channel × depth tap). `dv-tract` peels such convolutions off a graph at
//! plan time (when it finds them) and feeds their output to the graph as an input.
//!
//! ```
//! use dv_kernels::conv3d::Conv3d;
//! use dv_core::{VolumeData, VolumeView};
//! // One channel in and out, the centre tap only, stride 2: every other voxel, plus 1.
//! let mut weights = [0.0f32; 27];
//! weights[13] = 1.0;
//! let mut packed = vec![0.0f32; Conv3d::packed_len(1, 1)];
//! Conv3d::pack(&weights, 1, 1, &mut packed)?;
//! let down = Conv3d::new(&packed, &[1.0], 1)?.with_stride(2)?;
//! let data: Vec<f32> = (0..2 * 4 * 4).map(|i| i as f32).collect();
//! let v = VolumeView::new(VolumeData::F32(&data), 1, 2, 4, 4)?;
//! assert_eq!(down.output_dims(&v), (1, 2, 2));
//! let mut out = [0.0f32; 4];
//! let mut scratch = vec![0.0f32; down.scratch_len(&v)];
//! down.run(&v, None, false, 0..1, &mut out, &mut scratch)?;
//! assert_eq!(out, [1.0, 3.0, 9.0, 11.0]);
//! # Ok::<(), dv_core::Error>(())
//! ```

use crate::conv2d::{sweep, Conv2d};
use crate::tile::{padded, rows_any, split_columns, Rows, Tile};
use core::ops::Range;
use dv_core::error::{check_len, Error};
use dv_core::volume::VolumeView;

/// A 3×3×3 convolution with zero padding 1: a [`Conv2d`] whose `3·C` input channels are the
/// `C` volume channels times the 3 depth taps (PyTorch's `[O][C][3][3][3]` weights are
/// `[O][3·C][3][3]`), so it runs on the same register tiles.
#[derive(Debug, Clone, Copy)]
pub struct Conv3d<'a> {
    conv: Conv2d<'a>,
}

/// Input rows per channel one output row reads: 3 depth taps × 3 row taps.
const ROWS: usize = 9;

impl<'a> Conv3d<'a> {
    /// f32s [`Conv3d::pack`] writes for `outputs` channels of `inputs` channels.
    pub const fn packed_len(inputs: usize, outputs: usize) -> usize {
        Conv2d::packed_len(3 * inputs, outputs, 3)
    }

    /// Reorders `weights` (`[O][C][3][3][3]`, PyTorch's order) as [`Conv2d::pack`] does.
    pub fn pack(weights: &[f32], inputs: usize, outputs: usize, packed: &mut [f32]) -> Result<(), Error> {
        Conv2d::pack(weights, 3 * inputs, outputs, 3, packed)
    }

    /// A convolution from `inputs` channels to `bias.len()` over `packed` (as
    /// [`Conv3d::pack`] wrote it), stride 1; all values finite.
    pub fn new(packed: &'a [f32], bias: &'a [f32], inputs: usize) -> Result<Self, Error> {
        let conv = Conv2d::new(packed, bias, 3 * inputs, 3)?;
        Ok(Conv3d { conv })
    }

    /// The same convolution with stride `stride` (1 or 2) on all three axes.
    pub fn with_stride(self, stride: usize) -> Result<Self, Error> {
        Ok(Conv3d {
            conv: self.conv.with_stride(stride)?,
        })
    }

    /// Input channels `C`.
    pub fn inputs(&self) -> usize {
        self.conv.inputs() / 3
    }

    /// Output channels `O`.
    pub fn outputs(&self) -> usize {
        self.conv.outputs()
    }

    /// Stride (1 or 2).
    pub fn stride(&self) -> usize {
        self.conv.stride()
    }

    /// The output's `(levels, rows, cols)` for `v`: `v`'s at stride 1, each axis `⌈n / 2⌉` at
    /// stride 2.
    pub fn output_dims(&self, v: &VolumeView<'_>) -> (usize, usize, usize) {
        let s = self.stride();
        (v.levels().div_ceil(s), v.h().div_ceil(s), v.w().div_ceil(s))
    }

    /// f32s of scratch [`Conv3d::run`] needs for `v`: one input row, and the 9 rows of every
    /// channel one output row reads (padded; at stride 2 split into odd and even columns).
    pub fn scratch_len(&self, v: &VolumeView<'_>) -> usize {
        v.w() + v.channels() * ROWS * row_len(self.stride(), v.w())
    }

    /// Output channels `outputs` (all of them: `0..O`) of the convolution of `v`, or of
    /// `V ⊙ W` when `filter` (`L·h·w`) is `W`, multiplied into each input value first (as the
    /// graph's product is), then ReLU when `relu`: `out` holds exactly those channels,
    /// `[outputs][L'][h'][w']` with the dims of [`Conv3d::output_dims`]. Every value is the
    /// sum, in order of channel, depth tap, row tap and column tap, of the products with the
    /// zero-padded input (fused multiply-adds), plus the bias, whatever the split of the
    /// channels (one band per thread) or the instruction set: every split and target gives
    /// bit-identical values.
    pub fn run(
        &self,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        relu: bool,
        outputs: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let levels = 0..self.output_dims(v).0;
        self.run_levels(v, filter, relu, (outputs, levels), out, scratch)
    }

    /// [`Conv3d::run`] for output levels `levels` only: `out` holds `[outputs][levels][h'][w']`.
    /// A band of levels reads only the input levels under it, where a band of output channels
    /// reads (widens, filters) the whole input: the split for threads. The values are those
    /// of [`Conv3d::run`], bit for bit.
    pub fn run_levels(
        &self,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        relu: bool,
        (outputs, levels): (Range<usize>, Range<usize>),
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let shape = (self.inputs(), self.outputs(), self.output_dims(v), self.scratch_len(v));
        if let Some(job) = Job::checked(self, shape, v, filter, relu, (outputs, levels), out, scratch)? {
            rows_any(job);
        }
        Ok(())
    }
}

/// A 2×2×2 convolution (stride 1) of a volume zero-padded by one at the far end of each
/// axis, the same size out: what a ×2 transposed 3-D convolution becomes as its eight parity
/// phases (the aggregators' upsampling; `dv-tract` peels the last one, `up1`, off tract's
/// plan, where it is a matrix product over a lazily packed im2col matrix and a padded copy).
/// As [`Conv3d`], a 2-D convolution of `2·C` pseudo-channels (channel × depth tap) on
/// [`crate::conv2d`]'s register tiles, here with 2×2 taps.
#[derive(Debug, Clone, Copy)]
pub struct PhaseConv<'a> {
    conv: Conv2d<'a>,
}

impl<'a> PhaseConv<'a> {
    /// f32s [`PhaseConv::pack`] writes for `outputs` channels of `inputs` channels.
    pub const fn packed_len(inputs: usize, outputs: usize) -> usize {
        Conv2d::packed_len(2 * inputs, outputs, 2)
    }

    /// Reorders `weights` (`[O][C][2][2][2]`, PyTorch's order) as [`Conv2d::pack`] does.
    pub fn pack(weights: &[f32], inputs: usize, outputs: usize, packed: &mut [f32]) -> Result<(), Error> {
        Conv2d::pack_any(weights, 2 * inputs, outputs, 2, packed)
    }

    /// A convolution from `inputs` channels to `bias.len()` over `packed` (as
    /// [`PhaseConv::pack`] wrote it); all values finite.
    pub fn new(packed: &'a [f32], bias: &'a [f32], inputs: usize) -> Result<Self, Error> {
        if inputs == 0 || bias.is_empty() {
            return Err(Error::Dimensions("phase convolutions need channels"));
        }
        check_len(
            "phase conv packed weights",
            packed.len(),
            Self::packed_len(inputs, bias.len()),
        )?;
        if !packed.iter().chain(bias).all(|w| w.is_finite()) {
            return Err(Error::NonFinite("phase conv weights"));
        }
        Ok(PhaseConv {
            conv: Conv2d::unchecked(packed, bias, 2 * inputs, 2),
        })
    }

    /// Input channels `C`.
    pub fn inputs(&self) -> usize {
        self.conv.inputs() / 2
    }

    /// Output channels `O`.
    pub fn outputs(&self) -> usize {
        self.conv.outputs()
    }

    /// f32s of scratch [`PhaseConv::run_levels`] needs for `v`: two rows of every
    /// pseudo-channel.
    pub fn scratch_len(&self, v: &VolumeView<'_>) -> usize {
        v.channels() * 4 * padded(v.w(), 1)
    }

    /// Output channels `outputs` and levels `levels` of `out[o][z][y][x] = bias[o] +
    /// Σ_{c,dz,dy,dx} weights[o][c][dz][dy][dx] · v[c][z+dz][y+dy][x+dx]` (zeros past the
    /// volume's end), summed in order of channel, depth, row and column tap with fused
    /// multiply-adds; `out` holds `[outputs][levels][h][w]`. Every split of channels or
    /// levels, and every target, gives the same bits.
    pub fn run_levels(
        &self,
        v: &VolumeView<'_>,
        (outputs, levels): (Range<usize>, Range<usize>),
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let shape = (
            self.inputs(),
            self.outputs(),
            (v.levels(), v.h(), v.w()),
            self.scratch_len(v),
        );
        if let Some(job) = Job::checked(self, shape, v, None, false, (outputs, levels), out, scratch)? {
            rows_any(job);
        }
        Ok(())
    }
}

impl Rows for Job<'_, '_, PhaseConv<'_>> {
    /// One output row at a time: its two input rows of every pseudo-channel (the row below
    /// the last one and the level past the last are zeros), then the tiles.
    #[inline(always)]
    fn rows<const CO: usize, const XT: usize>(self, tile: impl Fn(Tile<'_>, &mut [[f32; XT]; CO])) {
        let Job {
            conv,
            v,
            outputs,
            levels: out_levels,
            out,
            scratch,
            ..
        } = self;
        let (levels, h, w) = (v.levels(), v.h(), v.w());
        let cells = h * w;
        let out_volume = out_levels.len() * cells;
        let len = padded(w, 1);
        for ol in out_levels.clone() {
            for oy in 0..h {
                // Row `(2·c + dz)·2 + dy` of the scratch: channel c, level ol + dz, row oy + dy.
                for (r, row) in scratch.chunks_exact_mut(len).take(4 * v.channels()).enumerate() {
                    let (c, dz, dy) = (r / 4, r / 2 % 2, r % 2);
                    let (l, y) = (ol + dz, oy + dy);
                    if l < levels && y < h {
                        v.row_f32(c, l * cells + y * w, None, &mut row[..w]);
                        row[w..].fill(0.0);
                    } else {
                        row.fill(0.0);
                    }
                }
                let at = (ol - out_levels.start) * cells + oy * w;
                sweep(
                    &conv.conv,
                    (scratch, len, [0, 1, 2]),
                    &outputs,
                    w,
                    &tile,
                    true,
                    |oc, x0, sums, cols| {
                        out[(oc - outputs.start) * out_volume + at + x0..][..cols].copy_from_slice(&sums[..cols]);
                    },
                );
            }
        }
    }
}

/// One scratch row's f32s for input rows `w` wide: padded by one column each side at stride 1
/// (as [`Conv2d`]'s), two halves of the output's width at stride 2.
fn row_len(stride: usize, w: usize) -> usize {
    match stride {
        1 => padded(w, 2),
        _ => 2 * padded(w.div_ceil(2), 1),
    }
}

/// A convolution with its lengths checked: for [`Conv3d`] and for
/// [`crate::winograd::Winograd3d`] (`K`), which share [`Conv3d::run_levels`]' contract.
pub(crate) struct Job<'c, 'v, K> {
    pub(crate) conv: &'c K,
    pub(crate) v: &'c VolumeView<'v>,
    pub(crate) filter: Option<&'c [f32]>,
    pub(crate) relu: bool,
    pub(crate) outputs: Range<usize>,
    /// Output levels computed (`out` holds those only).
    pub(crate) levels: Range<usize>,
    pub(crate) out: &'c mut [f32],
    pub(crate) scratch: &'c mut [f32],
}

impl<'c, 'v, K> Job<'c, 'v, K> {
    /// A call of `conv` (from `inputs` to `total` channels, output `(levels, h, w)` `dims` for
    /// `v`, `need` f32s of scratch), its arguments checked; `None` when it computes nothing.
    #[allow(clippy::too_many_arguments)] // the run's own arguments
    pub(crate) fn checked(
        conv: &'c K,
        (inputs, total, (out_levels, ho, wo), need): (usize, usize, (usize, usize, usize), usize),
        v: &'c VolumeView<'v>,
        filter: Option<&'c [f32]>,
        relu: bool,
        (outputs, levels): (Range<usize>, Range<usize>),
        out: &'c mut [f32],
        scratch: &'c mut [f32],
    ) -> Result<Option<Self>, Error> {
        if levels.start > levels.end || levels.end > out_levels {
            return Err(Error::Dimensions("3-D conv output levels out of range"));
        }
        if v.channels() != inputs {
            return Err(Error::Dimensions("3-D conv input channels differ from the volume's"));
        }
        if outputs.start > outputs.end || outputs.end > total {
            return Err(Error::Dimensions("3-D conv output channels out of range"));
        }
        if let Some(f) = filter {
            check_len("filter", f.len(), v.levels() * v.cells())?;
        }
        check_len("3-D conv output", out.len(), outputs.len() * levels.len() * ho * wo)?;
        check_len("3-D conv scratch", scratch.len(), need)?;
        Ok((!outputs.is_empty() && !levels.is_empty()).then_some(Job {
            conv,
            v,
            filter,
            relu,
            outputs,
            levels,
            out,
            scratch,
        }))
    }
}

impl Rows for Job<'_, '_, Conv3d<'_>> {
    /// One output row at a time: gather the input rows it does not share with the row
    /// before into the scratch, then run the tiles.
    #[inline(always)]
    fn rows<const CO: usize, const XT: usize>(self, tile: impl Fn(Tile<'_>, &mut [[f32; XT]; CO])) {
        let Job {
            conv,
            v,
            filter,
            relu,
            outputs,
            levels: out_levels,
            out,
            scratch,
        } = self;
        let (levels, h, w, s) = (v.levels(), v.h(), v.w(), conv.stride());
        let (_, ho, wo) = conv.output_dims(v);
        let (cells, out_plane) = (h * w, ho * wo);
        let out_volume = out_levels.len() * out_plane;
        let len = row_len(s, w);
        let (tmp, rows) = scratch.split_at_mut(w);
        // Pseudo-channel `cd = 3·c + dl` (volume channel c, depth tap dl) keeps three slots,
        // input row y in slot (y + 1) % 3: output row oy reads rows s·oy − 1 ..= s·oy + 1, so
        // the next one reuses the last of them (stride 2) or the last two (stride 1).
        let slot = |y: usize| (y + 1) % 3;
        for ol in out_levels.clone() {
            for oy in 0..ho {
                let fresh = if oy == 0 { 0 } else { 3 - s };
                for cd in 0..3 * v.channels() {
                    let (c, dl) = (cd / 3, cd % 3);
                    let l = (s * ol + dl).checked_sub(1).filter(|&l| l < levels);
                    for dy in fresh..3 {
                        let row = &mut rows[(cd * 3 + slot(s * oy + dy)) * len..][..len];
                        let y = (s * oy + dy).checked_sub(1).filter(|&y| y < h);
                        let (Some(l), Some(y)) = (l, y) else {
                            row.fill(0.0);
                            continue;
                        };
                        if s == 1 {
                            // Stride 1: the row behind one column of left padding, zeros after.
                            row[0] = 0.0;
                            v.row_f32(c, l * cells + y * w, filter, &mut row[1..=w]);
                            row[w + 1..].fill(0.0);
                        } else {
                            v.row_f32(c, l * cells + y * w, filter, tmp);
                            let (odd, even) = row.split_at_mut(len / 2);
                            split_columns(tmp, odd, even);
                        }
                    }
                }
                let slots = [slot(s * oy), slot(s * oy + 1), slot(s * oy + 2)];
                let at = (ol - out_levels.start) * out_plane + oy * wo;
                sweep(
                    &conv.conv,
                    (rows, len / s, slots),
                    &outputs,
                    wo,
                    &tile,
                    true,
                    |oc, x0, sums, cols| {
                        let sums = &sums[..cols];
                        let dst = &mut out[(oc - outputs.start) * out_volume + at + x0..][..sums.len()];
                        for (d, &v) in dst.iter_mut().zip(sums) {
                            *d = if relu { v.max(0.0) } else { v };
                        }
                    },
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::lcg;
    use dv_core::volume::VolumeData;
    use half::f16;

    /// `weights` (`[O][C][3][3][3]`) packed.
    fn packed(weights: &[f32], c: usize, o: usize) -> Vec<f32> {
        let mut p = vec![0.0; Conv3d::packed_len(c, o)];
        Conv3d::pack(weights, c, o, &mut p).unwrap();
        p
    }

    /// The convolution at stride `st` written out term by term from its definition, in f64.
    fn naive(
        x: &[f32],
        filt: Option<&[f32]>,
        w: &[f32],
        bias: &[f32],
        (c, l, h, wd): (usize, usize, usize, usize),
        st: usize,
    ) -> Vec<f64> {
        let (lo, ho, wo) = (l.div_ceil(st), h.div_ceil(st), wd.div_ceil(st));
        let mut out = vec![0.0; bias.len() * lo * ho * wo];
        for (o, &b) in bias.iter().enumerate() {
            for z in 0..lo {
                for y in 0..ho {
                    for q in 0..wo {
                        let mut s = f64::from(b);
                        for ch in 0..c {
                            for (dz, dy, dx) in (0..27).map(|t| (t / 9, t / 3 % 3, t % 3)) {
                                let (zz, yy, xx) = (st * z + dz, st * y + dy, st * q + dx);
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
        // Odd and even axes, one-wide axes, more columns than a tile, channel tails.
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
            let pk = packed(&weights, c, o);
            for (stride, relu) in [(2, false), (1, false), (1, true), (2, true)] {
                let conv = Conv3d::new(&pk, &bias, c).unwrap().with_stride(stride).unwrap();
                for (data, input, f) in [
                    (VolumeData::F32(&x), &x, None),
                    (VolumeData::F16(&halves), &widened, Some(filt.as_slice())),
                ] {
                    let v = VolumeView::new(data, c, l, h, w).unwrap();
                    let (lo, ho, wo) = conv.output_dims(&v);
                    let mut out = vec![0.0f32; o * lo * ho * wo];
                    let mut scratch = vec![0.0f32; conv.scratch_len(&v)];
                    conv.run(&v, f, relu, 0..o, &mut out, &mut scratch).unwrap();
                    let want = naive(input, f, &weights, &bias, (c, l, h, w), stride);
                    assert_eq!(out.len(), want.len());
                    for (i, (a, b)) in out.iter().zip(want).enumerate() {
                        let b = if relu { b.max(0.0) } else { b };
                        // 27·C products of |·| ≤ 0.25: f32 summation error well under 1e-5.
                        assert!(
                            (f64::from(*a) - b).abs() < 1e-5,
                            "{c} {o} {dims:?} s{stride} [{i}] {a} vs {b}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn phase_convs_match_the_definition_in_every_split() {
        for (c, o, l, h, w) in [(4, 9, 3, 5, 37), (16, 8, 2, 3, 70), (1, 1, 1, 1, 1), (3, 5, 4, 2, 33)] {
            let wts = lcg(31, o * c * 8);
            let bias = lcg(32, o);
            let x = lcg(33, c * l * h * w);
            let v = VolumeView::new(VolumeData::F32(&x), c, l, h, w).unwrap();
            let mut packed = vec![0.0; PhaseConv::packed_len(c, o)];
            PhaseConv::pack(&wts, c, o, &mut packed).unwrap();
            let conv = PhaseConv::new(&packed, &bias, c).unwrap();
            let mut scratch = vec![0.0; conv.scratch_len(&v)];
            let per = l * h * w;
            let mut got = vec![f32::NAN; o * per];
            conv.run_levels(&v, (0..o, 0..l), &mut got, &mut scratch).unwrap();
            for oc in 0..o {
                for z in 0..l {
                    for y in 0..h {
                        for q in 0..w {
                            let mut want = f64::from(bias[oc]);
                            for (ch, t) in (0..c).flat_map(|ch| (0..8).map(move |t| (ch, t))) {
                                let (zz, yy, xx) = (z + t / 4, y + t / 2 % 2, q + t % 2);
                                if zz < l && yy < h && xx < w {
                                    let wt = f64::from(wts[(oc * c + ch) * 8 + t]);
                                    want += wt * f64::from(x[((ch * l + zz) * h + yy) * w + xx]);
                                }
                            }
                            let g = f64::from(got[((oc * l + z) * h + y) * w + q]);
                            assert!(
                                (g - want).abs() <= 1e-6 * (8 * c) as f64,
                                "{c} {o} at {oc} {z} {y} {q}: {g} vs {want}"
                            );
                        }
                    }
                }
            }
            // Bands of channels and of levels, and the portable tiles: the same bits.
            let mut part = vec![0.0; (o - o / 2) * per];
            conv.run_levels(&v, (o / 2..o, 0..l), &mut part, &mut scratch).unwrap();
            assert_eq!(part, got[o / 2 * per..]);
            let mut lv = vec![0.0; o * h * w];
            conv.run_levels(&v, (0..o, l - 1..l), &mut lv, &mut scratch).unwrap();
            for oc in 0..o {
                assert_eq!(lv[oc * h * w..][..h * w], got[(oc * l + l - 1) * h * w..][..h * w]);
            }
            let mut reference = vec![0.0; o * per];
            Job {
                conv: &conv,
                v: &v,
                filter: None,
                relu: false,
                outputs: 0..o,
                levels: 0..l,
                out: &mut reference,
                scratch: &mut scratch,
            }
            .rows::<4, 16>(crate::tile::portable);
            assert!(reference.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    #[test]
    fn channel_bands_and_tiles_are_bit_identical() {
        let (c, o, l, h, w) = (3, 7, 5, 6, 21);
        let x = lcg(3, c * l * h * w);
        let (weights, bias) = (lcg(4, o * c * 27), lcg(6, o));
        let pk = packed(&weights, c, o);
        for stride in [1, 2] {
            let conv = Conv3d::new(&pk, &bias, c).unwrap().with_stride(stride).unwrap();
            let v = VolumeView::new(VolumeData::F32(&x), c, l, h, w).unwrap();
            let (lo, ho, wo) = conv.output_dims(&v);
            let per = lo * ho * wo;
            let mut scratch = vec![0.0f32; conv.scratch_len(&v)];
            let mut whole = vec![0.0f32; o * per];
            conv.run(&v, None, true, 0..o, &mut whole, &mut scratch).unwrap();
            let mut banded = vec![0.0f32; o * per];
            let (a, b) = banded.split_at_mut(2 * per);
            conv.run(&v, None, true, 0..2, a, &mut scratch).unwrap();
            conv.run(&v, None, true, 2..o, b, &mut scratch).unwrap();
            assert_eq!(whole, banded);
            // Bands of levels (how dv-tract splits it across threads), laid back in place.
            let plane = ho * wo;
            for cut in 0..=lo {
                for levels in [0..cut, cut..lo].into_iter().filter(|r| !r.is_empty()) {
                    let mut band = vec![0.0f32; o * levels.len() * plane];
                    conv.run_levels(&v, None, true, (0..o, levels.clone()), &mut band, &mut scratch)
                        .unwrap();
                    for (oc, got) in band.chunks_exact(levels.len() * plane).enumerate() {
                        let want = &whole[oc * per + levels.start * plane..][..got.len()];
                        assert!(
                            got.iter().zip(want).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "cut {cut}"
                        );
                    }
                }
            }
            assert!(matches!(
                conv.run_levels(&v, None, true, (0..o, 0..lo + 1), &mut whole, &mut scratch),
                Err(Error::Dimensions(_))
            ));
            // The portable tile (armv7, x86 without std) gives the dispatched tile's bits.
            let mut reference = vec![0.0f32; o * per];
            let job = Job {
                conv: &conv,
                v: &v,
                filter: None,
                relu: true,
                outputs: 0..o,
                levels: 0..lo,
                out: &mut reference,
                scratch: &mut scratch,
            };
            job.rows::<4, 16>(crate::tile::portable);
            assert!(whole.iter().zip(&reference).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }

    #[test]
    fn refuses_bad_shapes_and_values() {
        let w = [0.0f32; 2 * 27];
        let mut pk = vec![0.0; Conv3d::packed_len(2, 1)];
        assert!(matches!(
            Conv3d::pack(&w[..53], 2, 1, &mut pk),
            Err(Error::BufferSize { .. })
        ));
        Conv3d::pack(&w, 2, 1, &mut pk).unwrap();
        assert!(matches!(Conv3d::new(&pk, &[0.0; 9], 2), Err(Error::BufferSize { .. })));
        assert!(matches!(Conv3d::new(&pk, &[0.0], 3), Err(Error::BufferSize { .. })));
        assert!(matches!(Conv3d::new(&pk, &[0.0], 0), Err(Error::Dimensions(_))));
        assert!(matches!(Conv3d::new(&[], &[], 2), Err(Error::Dimensions(_))));
        assert!(matches!(Conv3d::new(&pk, &[f32::NAN], 2), Err(Error::NonFinite(_))));
        let conv = Conv3d::new(&pk, &[0.0], 2).unwrap(); // 2 channels → 1
        assert!(matches!(conv.with_stride(3), Err(Error::Dimensions(_))));
        let down = conv.with_stride(2).unwrap();
        let data = [0.0f32; 2 * 2 * 3 * 4];
        let v = VolumeView::new(VolumeData::F32(&data), 2, 2, 3, 4).unwrap();
        let mut scratch = vec![0.0f32; down.scratch_len(&v)];
        let mut out = [0.0f32; 4];
        let run = |o: Range<usize>, f: Option<&[f32]>, out: &mut [f32], scratch: &mut [f32]| {
            down.run(&v, f, false, o, out, scratch)
        };
        assert!(matches!(
            run(0..1, None, &mut out[..3], &mut scratch),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            run(0..1, Some(&[1.0; 5]), &mut out, &mut scratch),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            run(0..1, None, &mut out, &mut scratch[1..]),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            run(0..2, None, &mut out, &mut scratch),
            Err(Error::Dimensions(_))
        ));
        assert!(run(0..1, None, &mut out, &mut scratch).is_ok());
        let one = VolumeView::new(VolumeData::F32(&data[..12]), 1, 1, 3, 4).unwrap();
        assert!(matches!(
            down.run(&one, None, false, 0..1, &mut out[..4], &mut scratch),
            Err(Error::Dimensions(_))
        ));
    }
}
