//! The feature extractor's 2-D convolutions (`k × k`, `k` = 1 or 3, zero padding `k / 2`,
//! stride 1 or 2), with the residual add and ReLU of its residual blocks fused into the write.
//!
//! Why it lives here rather than in the graph: tract runs a 3×3 convolution as a matrix
//! product over a lazily built im2col matrix, and the gather that packs its panels costs about
//! a third of the convolution (the reference encoder's eight 3×3 32 → 32 convolutions at 1/4
//! resolution were 45 of its 68 ms at 640×480, 2.7–4× onnxruntime's direct kernels). Here
//! each output row reads its `k` zero-padded input rows per channel from a small scratch that
//! stays in cache, and a register tile of output channels × columns accumulates every
//! channel and tap with fused multiply-adds, so the output is written once. `dv-tract` peels
//! the encoder's residual blocks and 1×1 heads off its graph at plan time (when it finds them)
//! and runs them here.
//!
//! ```
//! use dv_kernels::conv2d::Conv2d;
//! // One channel in and out, a 3×3 box sum plus 0.5, then ReLU.
//! let weights = [1.0f32; 9];
//! let mut packed = vec![0.0f32; Conv2d::packed_len(1, 1, 3)];
//! Conv2d::pack(&weights, 1, 1, 3, &mut packed)?;
//! let conv = Conv2d::new(&packed, &[0.5], 1, 3)?;
//! let x = [1.0f32, 2.0, 3.0, 4.0]; // 2×2
//! let mut out = [0.0f32; 4];
//! let mut scratch = vec![0.0f32; conv.scratch_len(2)];
//! conv.run(&x, (2, 2), None, true, 0..1, &mut out, &mut scratch)?;
//! assert_eq!(out, [10.5; 4]); // every output sees all four inputs
//! # Ok::<(), dv_core::Error>(())
//! ```

use crate::tile::{padded, rows_any, split_columns, Rows, Tile, BLOCK};
use core::ops::Range;
use dv_core::error::{check_len, Error};

/// Packed weights (see [`Conv2d::pack`]) and biases of a `k × k` convolution, stride 1 or 2.
#[derive(Debug, Clone, Copy)]
pub struct Conv2d<'a> {
    pub(crate) packed: &'a [f32],
    pub(crate) bias: &'a [f32],
    pub(crate) inputs: usize,
    pub(crate) k: usize,
    pub(crate) stride: usize,
}

impl<'a> Conv2d<'a> {
    /// f32s [`Conv2d::pack`] writes for `outputs` channels of `inputs` channels, `k × k`.
    pub const fn packed_len(inputs: usize, outputs: usize, k: usize) -> usize {
        outputs.div_ceil(BLOCK) * BLOCK * inputs * k * k
    }

    /// Reorders `weights` (`[O][C][k][k]`, PyTorch's order) into blocks of eight output
    /// channels, each `[C][k][k][8]` (the eight weights one input tap meets adjacent), the last
    /// block zero-filled past `O`.
    pub fn pack(weights: &[f32], inputs: usize, outputs: usize, k: usize, packed: &mut [f32]) -> Result<(), Error> {
        if !(k == 1 || k == 3) {
            return Err(Error::Dimensions("conv2d kernels are 1×1 or 3×3, with channels"));
        }
        Self::pack_any(weights, inputs, outputs, k, packed)
    }

    /// [`Conv2d::pack`] for any kernel side (the crate's 2×2 phase convolutions use `k = 2`).
    pub(crate) fn pack_any(
        weights: &[f32],
        inputs: usize,
        outputs: usize,
        k: usize,
        packed: &mut [f32],
    ) -> Result<(), Error> {
        if k == 0 || inputs == 0 || outputs == 0 {
            return Err(Error::Dimensions("conv2d kernels are 1×1 or 3×3, with channels"));
        }
        let taps = inputs * k * k;
        check_len("conv2d weights", weights.len(), outputs * taps)?;
        check_len(
            "conv2d packed weights",
            packed.len(),
            Self::packed_len(inputs, outputs, k),
        )?;
        for (b, block) in packed.chunks_exact_mut(BLOCK * taps).enumerate() {
            for (t, lanes) in block.chunks_exact_mut(BLOCK).enumerate() {
                for (j, p) in lanes.iter_mut().enumerate() {
                    let o = b * BLOCK + j;
                    *p = if o < outputs { weights[o * taps + t] } else { 0.0 };
                }
            }
        }
        Ok(())
    }

    /// A convolution from `inputs` channels to `bias.len()`, `k × k`, over `packed` (as
    /// [`Conv2d::pack`] wrote it); all finite. Stride 1; [`Conv2d::with_stride`] sets 2.
    pub fn new(packed: &'a [f32], bias: &'a [f32], inputs: usize, k: usize) -> Result<Self, Error> {
        if !(k == 1 || k == 3) || inputs == 0 || bias.is_empty() {
            return Err(Error::Dimensions("conv2d kernels are 1×1 or 3×3, with channels"));
        }
        check_len(
            "conv2d packed weights",
            packed.len(),
            Self::packed_len(inputs, bias.len(), k),
        )?;
        if !packed.iter().chain(bias).all(|w| w.is_finite()) {
            return Err(Error::NonFinite("conv2d weights"));
        }
        Ok(Conv2d {
            packed,
            bias,
            inputs,
            k,
            stride: 1,
        })
    }

    /// A stride-1 `k × k` convolution over `packed` (as [`Conv2d::pack_any`] writes it for
    /// `bias.len()` outputs) whose caller has checked the lengths and values: [`crate::winograd`]'s
    /// per-point products (`k = 1`, made once per chunk) and the phase convolutions (`k = 2`).
    pub(crate) fn unchecked(packed: &'a [f32], bias: &'a [f32], inputs: usize, k: usize) -> Self {
        Conv2d {
            packed,
            bias,
            inputs,
            k,
            stride: 1,
        }
    }

    /// The same convolution with stride `stride` (1 or 2) on both axes.
    pub fn with_stride(self, stride: usize) -> Result<Self, Error> {
        if !(stride == 1 || stride == 2) {
            return Err(Error::Dimensions("conv2d strides are 1 or 2"));
        }
        Ok(Conv2d { stride, ..self })
    }

    /// Stride (1 or 2).
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// The output's `(rows, columns)` for an `h × w` input: `⌊(n + 2·⌊k/2⌋ − k) / s⌋ + 1`
    /// (`n` at stride 1, `⌈n/2⌉` at stride 2).
    pub fn output_dims(&self, h: usize, w: usize) -> (usize, usize) {
        let side = |n: usize| (n + 2 * (self.k / 2)).saturating_sub(self.k) / self.stride + 1;
        (side(h), side(w))
    }

    /// Input channels `C`.
    pub fn inputs(&self) -> usize {
        self.inputs
    }

    /// Output channels `O`.
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// Kernel side `k`.
    pub fn k(&self) -> usize {
        self.k
    }

    /// f32s of scratch [`Conv2d::run`] needs for input rows `w` wide: `k` padded rows per
    /// channel at stride 1, `k` rows split into odd and even columns at stride 2.
    pub fn scratch_len(&self, w: usize) -> usize {
        match self.stride {
            1 => self.inputs * self.k * padded(w, self.k - 1),
            _ => self.inputs * self.k * 2 * padded(self.output_dims(1, w).1, 1),
        }
    }

    /// `out[o][y][x] = act(bias[o] + Σ_{c,i,j} weights[o][c][i][j] · x[c][s·y+i−k/2][s·x+j−k/2]
    /// (+ residual[o][y][x]))` with zeros outside the `h × w` image, the sum in channel then
    /// tap order with fused multiply-adds (the same bits on every target and instruction set),
    /// `act` ReLU when `relu`, for the output channels `outputs` (`out` holds exactly those:
    /// `outputs.len()·ho·wo` values, [`Conv2d::output_dims`]; `residual` holds all `O·ho·wo`).
    /// Any split of the output channels (one band per thread) gives bit-identical values.
    #[allow(clippy::too_many_arguments)] // one call per layer; a struct would only rename them
    pub fn run(
        &self,
        x: &[f32],
        (h, w): (usize, usize),
        residual: Option<&[f32]>,
        relu: bool,
        outputs: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        if h * w == 0 {
            return Err(Error::Dimensions("conv2d image is empty"));
        }
        if outputs.start >= outputs.end || outputs.end > self.outputs() {
            return Err(Error::Dimensions("conv2d output channels out of range"));
        }
        let (ho, wo) = self.output_dims(h, w);
        check_len("conv2d input", x.len(), self.inputs * h * w)?;
        check_len("conv2d output", out.len(), outputs.len() * ho * wo)?;
        check_len("conv2d scratch", scratch.len(), self.scratch_len(w))?;
        if let Some(r) = residual {
            check_len("conv2d residual", r.len(), self.outputs() * ho * wo)?;
        }
        rows_any(Job {
            conv: self,
            x,
            dims: (h, w),
            residual,
            relu,
            outputs,
            out,
            scratch,
        });
        Ok(())
    }
}

/// One call's arguments, checked: for [`Conv2d`] and for [`crate::winograd::Winograd`]
/// (`K`), which share [`Conv2d::run`]'s contract.
pub(crate) struct Job<'c, K> {
    pub(crate) conv: &'c K,
    pub(crate) x: &'c [f32],
    pub(crate) dims: (usize, usize),
    pub(crate) residual: Option<&'c [f32]>,
    pub(crate) relu: bool,
    pub(crate) outputs: Range<usize>,
    pub(crate) out: &'c mut [f32],
    pub(crate) scratch: &'c mut [f32],
}

impl Rows for Job<'_, Conv2d<'_>> {
    /// Keeps each channel's last `k` padded input rows in the scratch (a ring: each output row
    /// gathers only the rows it does not share with the one before), then runs the tiles of
    /// every block of output channels that meets `outputs`.
    #[inline(always)]
    fn rows<const CO: usize, const XT: usize>(self, tile: impl Fn(Tile<'_>, &mut [[f32; XT]; CO])) {
        let Job {
            conv,
            x,
            dims: (h, w),
            residual,
            relu,
            outputs,
            out,
            scratch,
        } = self;
        let (k, plane) = (conv.k, h * w);
        let (ho, wo) = conv.output_dims(h, w);
        let half = k / 2;
        let wp = match conv.stride {
            1 => padded(w, k - 1),
            _ => padded(wo, 1),
        };
        // A ring of `k` rows per channel: padded row `p` (input row `p − k/2`) lives in slot
        // `p % k`, so output row `y` reads slots of `s·y ..= s·y + k − 1` and gathers only the
        // rows the row before did not (at 3×3: one at stride 1, two at stride 2).
        for y in 0..ho {
            let first = if y == 0 || k == 1 { 0 } else { k - conv.stride };
            for c in 0..conv.inputs {
                for i in first..k {
                    let p = conv.stride * y + i;
                    let r = c * k + p % k;
                    let src = p
                        .checked_sub(half)
                        .filter(|&yy| yy < h)
                        .map(|yy| &x[c * plane + yy * w..][..w]);
                    if conv.stride == 1 {
                        let row = &mut scratch[r * wp..][..wp];
                        match src {
                            Some(src) => {
                                row[..half].fill(0.0);
                                row[half..half + w].copy_from_slice(src);
                                row[half + w..].fill(0.0);
                            }
                            None => row.fill(0.0),
                        }
                    } else {
                        // Stride 2: split into its odd and even columns, so every tap reads
                        // whole vectors ([`tap`]).
                        let halves = &mut scratch[2 * r * wp..][..2 * wp];
                        let (odd, even) = halves.split_at_mut(wp);
                        match src {
                            Some(src) => split_columns(src, odd, even),
                            None => halves.fill(0.0),
                        }
                    }
                }
            }
            let slots = core::array::from_fn(|i| (conv.stride * y + i) % k);
            let at = y * wo;
            sweep(
                conv,
                (scratch, wp, slots),
                &outputs,
                wo,
                &tile,
                true,
                |oc, x0, acc, cols| {
                    let acc = &acc[..cols];
                    let dst = &mut out[(oc - outputs.start) * ho * wo + at + x0..][..acc.len()];
                    let res = residual.map(|r| &r[oc * ho * wo + at + x0..][..acc.len()]);
                    for (i, (d, &a)) in dst.iter_mut().zip(acc).enumerate() {
                        let mut v = a;
                        if let Some(r) = res {
                            v += r[i];
                        }
                        *d = if relu { v.max(0.0) } else { v };
                    }
                },
            );
        }
    }
}

/// The tiles of one output row: every block of `CO` output channels that meets `outputs`,
/// every `XT` of the `wo` columns, over `rows` (scratch rows `wp` apart, the row taps in
/// physical rows `slots`); `store(channel, first column, sums, columns)` takes each channel's
/// sums (plus its bias when `add_bias`), of which the first `columns` are in the row.
#[inline(always)]
pub(crate) fn sweep<const CO: usize, const XT: usize>(
    conv: &Conv2d<'_>,
    (rows, wp, slots): (&[f32], usize, [usize; 3]),
    outputs: &Range<usize>,
    wo: usize,
    tile: &impl Fn(Tile<'_>, &mut [[f32; XT]; CO]),
    add_bias: bool,
    mut store: impl FnMut(usize, usize, &[f32; XT], usize),
) {
    let taps = conv.inputs * conv.k * conv.k;
    // The tile writes its sums here: returned by value they went through `memcpy` (7 % of a
    // 3×3 convolution's `perf` samples on Zen 3).
    let mut acc = [[0.0f32; XT]; CO];
    let mut o = outputs.start - outputs.start % CO;
    while o < outputs.end {
        let block = &conv.packed[(o / BLOCK) * BLOCK * taps..][..BLOCK * taps];
        let lane = o % BLOCK;
        let mut x0 = 0;
        while x0 < wo {
            tile(
                Tile {
                    rows,
                    wp,
                    slots,
                    x0,
                    weights: &block[lane..],
                    inputs: conv.inputs,
                    k: conv.k,
                    stride: conv.stride,
                },
                &mut acc,
            );
            let cols = XT.min(wo - x0);
            for (j, a) in acc.iter_mut().enumerate() {
                if let Some(&b) = conv.bias.get(o + j).filter(|_| outputs.contains(&(o + j))) {
                    if add_bias {
                        a.iter_mut().for_each(|v| *v += b);
                    }
                    store(o + j, x0, a, cols);
                }
            }
            x0 += XT;
        }
        o += CO;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tile::portable;

    /// The definition in f64.
    fn naive(x: &[f32], wts: &[f32], bias: &[f32], (c, h, w): (usize, usize, usize), k: usize, s: usize) -> Vec<f64> {
        let o = bias.len();
        let half = k as isize / 2;
        let (ho, wo) = ((h - 1) / s + 1, (w - 1) / s + 1);
        let mut out = vec![0.0f64; o * ho * wo];
        for oc in 0..o {
            for y in 0..ho {
                for xx in 0..wo {
                    let mut sum = f64::from(bias[oc]);
                    for ci in 0..c {
                        for i in 0..k {
                            for j in 0..k {
                                let (yy, xs) = ((s * y + i) as isize - half, (s * xx + j) as isize - half);
                                if yy < 0 || xs < 0 || yy >= h as isize || xs >= w as isize {
                                    continue;
                                }
                                let v = x[(ci * h + yy as usize) * w + xs as usize];
                                sum += f64::from(wts[((oc * c + ci) * k + i) * k + j]) * f64::from(v);
                            }
                        }
                    }
                    out[(oc * ho + y) * wo + xx] = sum;
                }
            }
        }
        out
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| {
                let v = (i as u32)
                    .wrapping_mul(2_654_435_761)
                    .wrapping_add(seed.wrapping_mul(40_503));
                (v >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }

    #[test]
    fn matches_the_definition_on_odd_sizes() {
        let cases = [
            (3, 5, 7, 37, 3, 1),
            (32, 32, 5, 40, 3, 1),
            (8, 4, 3, 33, 1, 1),
            (2, 9, 1, 1, 3, 1),
        ];
        let strided = [
            (3, 16, 9, 70, 3, 2),
            (16, 32, 6, 65, 3, 2),
            (5, 3, 1, 2, 3, 2),
            (4, 6, 5, 9, 1, 2),
        ];
        for (c, o, h, w, k, stride) in cases.into_iter().chain(strided) {
            let x = values(c * h * w, 1);
            let wts = values(o * c * k * k, 2);
            let bias = values(o, 3);
            let mut packed = vec![0.0; Conv2d::packed_len(c, o, k)];
            Conv2d::pack(&wts, c, o, k, &mut packed).unwrap();
            let conv = Conv2d::new(&packed, &bias, c, k).unwrap().with_stride(stride).unwrap();
            let (ho, wo) = conv.output_dims(h, w);
            assert_eq!((ho, wo), ((h - 1) / stride + 1, (w - 1) / stride + 1));
            let res = values(o * ho * wo, 4);
            let want = naive(&x, &wts, &bias, (c, h, w), k, stride);
            let mut scratch = vec![0.0; conv.scratch_len(w)];
            for (residual, relu) in [(None, false), (Some(&res[..]), true)] {
                let mut out = vec![0.0; o * ho * wo];
                conv.run(&x, (h, w), residual, relu, 0..o, &mut out, &mut scratch)
                    .unwrap();
                for (i, (&got, &n)) in out.iter().zip(&want).enumerate() {
                    let mut n = n + residual.map_or(0.0, |r| f64::from(r[i]));
                    if relu {
                        n = n.max(0.0);
                    }
                    let tol = 1e-5 * (c * k * k) as f64;
                    assert!(
                        (f64::from(got) - n).abs() <= tol,
                        "c{c} o{o} {h}×{w} k{k} s{stride} at {i}: {got} vs {n}"
                    );
                }
            }
        }
    }

    #[test]
    fn channel_bands_are_bit_identical() {
        let (c, o, h, w) = (6, 19, 4, 21);
        let (x, wts, bias) = (values(c * h * w, 5), values(o * c * 9, 6), values(o, 7));
        let mut packed = vec![0.0; Conv2d::packed_len(c, o, 3)];
        Conv2d::pack(&wts, c, o, 3, &mut packed).unwrap();
        let conv = Conv2d::new(&packed, &bias, c, 3).unwrap();
        let mut scratch = vec![0.0; conv.scratch_len(w)];
        let mut whole = vec![0.0; o * h * w];
        conv.run(&x, (h, w), None, true, 0..o, &mut whole, &mut scratch)
            .unwrap();
        for band in [0..3, 3..11, 11..16, 16..19] {
            let mut part = vec![0.0; band.len() * h * w];
            conv.run(&x, (h, w), None, true, band.clone(), &mut part, &mut scratch)
                .unwrap();
            assert_eq!(part, whole[band.start * h * w..band.end * h * w], "{band:?}");
        }
    }

    #[test]
    fn the_intrinsic_tiles_give_the_portable_tiles_bits() {
        for (k, stride) in [(1, 1), (3, 1), (3, 2)] {
            let (c, o, h, w) = (7, 13, 5, 45);
            let mut packed = vec![0.0; Conv2d::packed_len(c, o, k)];
            Conv2d::pack(&values(o * c * k * k, 9), c, o, k, &mut packed).unwrap();
            let bias = values(o, 10);
            let conv = Conv2d::new(&packed, &bias, c, k).unwrap().with_stride(stride).unwrap();
            let (ho, wo) = conv.output_dims(h, w);
            let (x, res) = (values(c * h * w, 8), values(o * ho * wo, 11));
            let mut scratch = vec![0.0; conv.scratch_len(w)];
            let (mut fast, mut reference) = (vec![0.0; o * ho * wo], vec![0.0; o * ho * wo]);
            conv.run(&x, (h, w), Some(&res), true, 0..o, &mut fast, &mut scratch)
                .unwrap();
            let job = Job {
                conv: &conv,
                x: &x,
                dims: (h, w),
                residual: Some(&res),
                relu: true,
                outputs: 0..o,
                out: &mut reference,
                scratch: &mut scratch,
            };
            job.rows::<4, 16>(portable);
            assert!(
                fast.iter().zip(&reference).all(|(a, b)| a.to_bits() == b.to_bits()),
                "k = {k}"
            );
        }
    }

    #[test]
    fn refuses_bad_shapes_and_values() {
        let mut packed = vec![0.0; Conv2d::packed_len(2, 3, 3)];
        assert!(Conv2d::pack(&[0.0; 54], 2, 3, 5, &mut packed).is_err());
        assert!(Conv2d::pack(&[0.0; 53], 2, 3, 3, &mut packed).is_err());
        Conv2d::pack(&[0.0; 54], 2, 3, 3, &mut packed).unwrap();
        assert!(Conv2d::new(&packed, &[0.0; 9], 2, 3).is_err()); // two blocks
        assert!(Conv2d::new(&packed, &[0.0, f32::NAN, 0.0], 2, 3).is_err());
        assert!(Conv2d::new(&packed, &[0.0; 3], 2, 3).unwrap().with_stride(3).is_err());
        let conv = Conv2d::new(&packed, &[0.0; 3], 2, 3).unwrap();
        let mut scratch = vec![0.0; conv.scratch_len(4)];
        let (x, mut out) = (vec![0.0; 2 * 8], vec![0.0; 3 * 8]);
        assert!(conv.run(&x, (2, 4), None, false, 0..4, &mut out, &mut scratch).is_err());
        assert!(conv.run(&x, (2, 4), None, false, 1..1, &mut out, &mut scratch).is_err());
        assert!(conv
            .run(&x, (2, 40), None, false, 0..3, &mut out, &mut scratch)
            .is_err());
        assert!(conv
            .run(&x, (2, 4), Some(&[0.0; 3]), false, 0..3, &mut out, &mut scratch)
            .is_err());
        assert!(conv
            .run(&x[..15], (2, 4), None, false, 0..3, &mut out, &mut scratch)
            .is_err());
        assert!(conv.run(&x, (2, 4), None, false, 0..3, &mut out, &mut scratch).is_ok());
    }
}
