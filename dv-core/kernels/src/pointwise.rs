//! A 1×1×1 convolution of the cost volume (a channel mix at every voxel), optionally of the
//! filtered volume `V ⊙ W` (Eq. 9): the first layer of an aggregator's skip connection.
//!
//! Why it lives here rather than in the graph: tract runs a 1×1 convolution as a matrix
//! product whose input it first copies into its packed panel layout — for the reference
//! aggregator at 640×480 a 59 MB copy (55 ms) for a 16 → 8 channel mix (28 ms), and the
//! packed copy is the graph run's memory peak. Here it reads the stored (f16) volume row by
//! row, so neither the packed copy nor a second use of the f32 volume exists. `dv-tract`
//! peels such a convolution off a graph at plan time (when it finds one) and feeds its output
//! to the graph as an input.
//!
//! ```
//! use dv_kernels::pointwise::Pointwise;
//! use dv_core::{VolumeData, VolumeView};
//! // Two input channels, one output: 2·c0 − c1 + 0.5.
//! let mix = Pointwise::new(&[2.0, -1.0], &[0.5])?;
//! let data = [1.0f32, 2.0, 3.0, 4.0, /* c1: */ 1.0, 1.0, 1.0, 1.0];
//! let v = VolumeView::new(VolumeData::F32(&data), 2, 1, 2, 2)?;
//! let mut out = [0.0f32; 4];
//! let mut scratch = vec![0.0f32; Pointwise::scratch_len(&v)];
//! mix.run(&v, None, 0..1, &mut out, &mut scratch)?;
//! assert_eq!(out, [1.5, 3.5, 5.5, 7.5]);
//! # Ok::<(), dv_core::Error>(())
//! ```

use core::ops::Range;
use dv_core::error::{check_len, Error};
use dv_core::volume::VolumeView;

/// The weights (`[O][C]`, output-channel major) and biases (`[O]`) of a 1×1×1 convolution.
#[derive(Debug, Clone, Copy)]
pub struct Pointwise<'a> {
    weights: &'a [f32],
    bias: &'a [f32],
}

impl<'a> Pointwise<'a> {
    /// A channel mix from `weights.len() / bias.len()` channels to `bias.len()`; all finite.
    pub fn new(weights: &'a [f32], bias: &'a [f32]) -> Result<Self, Error> {
        if bias.is_empty() || weights.is_empty() || !weights.len().is_multiple_of(bias.len()) {
            return Err(Error::Dimensions("pointwise weights must be O·C values for O biases"));
        }
        if !weights.iter().chain(bias).all(|w| w.is_finite()) {
            return Err(Error::NonFinite("pointwise weights"));
        }
        Ok(Pointwise { weights, bias })
    }

    /// Input channels `C`.
    pub fn inputs(&self) -> usize {
        self.weights.len() / self.bias.len()
    }

    /// Output channels `O`.
    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// f32s of scratch [`Pointwise::run`] needs for `v`: one row of every channel.
    pub fn scratch_len(v: &VolumeView<'_>) -> usize {
        v.channels() * v.w()
    }

    /// `out[o][l][y][x] = bias[o] + Σ_c weights[o][c] · V[c][l][y][x] (· W[l][y][x])`, the sum
    /// in channel order, for the output channels `outputs` (all of them: `0..O`; `out` holds
    /// exactly those, `outputs.len()·L·h·w` values); `filter` (`L·h·w`) is `W`, multiplied
    /// into each input value first (as the graph's product `V ⊙ W` is). Any split of the
    /// output channels (one band per thread) gives bit-identical values.
    pub fn run(
        &self,
        v: &VolumeView<'_>,
        filter: Option<&[f32]>,
        outputs: Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> Result<(), Error> {
        let (channels, levels, h, w) = (v.channels(), v.levels(), v.h(), v.w());
        if channels != self.inputs() {
            return Err(Error::Dimensions("pointwise input channels differ from the volume's"));
        }
        let volume = levels * h * w;
        if let Some(f) = filter {
            check_len("filter", f.len(), volume)?;
        }
        if outputs.start > outputs.end || outputs.end > self.outputs() {
            return Err(Error::Dimensions("pointwise output channels out of range"));
        }
        check_len("pointwise output", out.len(), outputs.len() * volume)?;
        check_len("pointwise scratch", scratch.len(), Self::scratch_len(v))?;
        let (weights, bias) = (
            &self.weights[outputs.start * channels..outputs.end * channels],
            &self.bias[outputs],
        );
        mix_any(Job {
            mix: Pointwise { weights, bias },
            v,
            filter,
            out,
            scratch,
        });
        Ok(())
    }
}

/// A channel mix with its lengths checked.
struct Job<'a, 'v> {
    mix: Pointwise<'a>,
    v: &'a VolumeView<'v>,
    filter: Option<&'a [f32]>,
    out: &'a mut [f32],
    scratch: &'a mut [f32],
}

dv_core::simd_dispatch!(
    /// [`mix`] for the best instruction set the CPU has.
    fn mix_any(job: Job<'_, '_>) => mix
);

/// Row by row ([`mix_row`]).
#[inline(always)]
fn mix(job: Job<'_, '_>) {
    let Job {
        mix,
        v,
        filter,
        out,
        scratch,
    } = job;
    let volume = v.levels() * v.cells();
    for at in (0..volume).step_by(v.w()) {
        mix_row(&mix, v, filter, at, scratch, out, (volume, at));
    }
}

/// One row, the cells from `at` (`l·h·w + y·w`): every channel's row widened to f32 (times
/// the filter's row) into `scratch` (`C·w`), then output row `o`, at `out[o·stride + base..]`,
/// the bias plus the weighted rows in channel order.
#[inline(always)]
pub(crate) fn mix_row(
    mix: &Pointwise<'_>,
    v: &VolumeView<'_>,
    filter: Option<&[f32]>,
    at: usize,
    scratch: &mut [f32],
    out: &mut [f32],
    (stride, base): (usize, usize),
) {
    let w = v.w();
    for (c, dst) in scratch.chunks_exact_mut(w).enumerate() {
        v.row_f32(c, at, filter, dst);
    }
    for (o, (k, &b)) in mix.weights.chunks_exact(v.channels()).zip(mix.bias).enumerate() {
        let acc = &mut out[o * stride + base..][..w];
        acc.fill(b);
        for (&k, src) in k.iter().zip(scratch.chunks_exact(w)) {
            for (a, s) in acc.iter_mut().zip(src) {
                *a += k * s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dv_core::volume::VolumeData;
    use half::f16;

    #[test]
    fn mixes_channels_of_f16_and_filtered_volumes() {
        let (c, l, h, w) = (3, 2, 3, 5);
        let n = l * h * w;
        let vals: Vec<f32> = (0..c * n).map(|i| ((i * 7) % 11) as f32 * 0.25 - 1.0).collect();
        let halves: Vec<f16> = vals.iter().map(|&x| f16::from_f32(x)).collect();
        let filter: Vec<f32> = (0..n).map(|i| (i % 4) as f32 * 0.25).collect();
        let weights = [0.5, -1.0, 2.0, 1.0, 0.0, -0.25];
        let bias = [0.125, -3.0];
        let mix = Pointwise::new(&weights, &bias).unwrap();
        for (data, filt) in [
            (VolumeData::F32(&vals), None),
            (VolumeData::F16(&halves), Some(filter.as_slice())),
        ] {
            let v = VolumeView::new(data, c, l, h, w).unwrap();
            let mut out = vec![0.0f32; 2 * n];
            let mut scratch = vec![0.0f32; Pointwise::scratch_len(&v)];
            mix.run(&v, filt, 0..2, &mut out, &mut scratch).unwrap();
            for o in 0..2 {
                for i in 0..n {
                    let f = filt.map_or(1.0, |f| f64::from(f[i]));
                    let want = f64::from(bias[o])
                        + (0..c)
                            .map(|ch| f64::from(weights[o * c + ch]) * f64::from(vals[ch * n + i]) * f)
                            .sum::<f64>();
                    // The values are exact in f16 (multiples of 1/4 up to 1.5): only f32 rounding.
                    assert!((f64::from(out[o * n + i]) - want).abs() < 1e-5, "o {o} i {i}");
                }
            }
        }
    }

    #[test]
    fn channel_bands_are_bit_identical() {
        let (c, l, h, w) = (4, 3, 2, 7);
        let n = l * h * w;
        let vals: Vec<f32> = (0..c * n).map(|i| ((i * 13) % 17) as f32 * 0.37 - 2.0).collect();
        let weights: Vec<f32> = (0..5 * c).map(|i| (i as f32 * 0.71).sin()).collect();
        let bias = [0.3, -0.1, 0.7, 0.0, 1.1];
        let mix = Pointwise::new(&weights, &bias).unwrap();
        let v = VolumeView::new(VolumeData::F32(&vals), c, l, h, w).unwrap();
        let mut scratch = vec![0.0f32; Pointwise::scratch_len(&v)];
        let mut whole = vec![0.0f32; 5 * n];
        mix.run(&v, None, 0..5, &mut whole, &mut scratch).unwrap();
        let mut banded = vec![0.0f32; 5 * n];
        let (a, b) = banded.split_at_mut(2 * n);
        mix.run(&v, None, 0..2, a, &mut scratch).unwrap();
        mix.run(&v, None, 2..5, b, &mut scratch).unwrap();
        assert_eq!(whole, banded);
        assert!(matches!(
            mix.run(&v, None, 4..6, &mut whole[..2 * n], &mut scratch),
            Err(Error::Dimensions(_))
        ));
    }

    #[test]
    fn refuses_bad_shapes_and_values() {
        assert!(matches!(
            Pointwise::new(&[1.0; 5], &[0.0; 2]),
            Err(Error::Dimensions(_))
        ));
        assert!(matches!(Pointwise::new(&[], &[0.0]), Err(Error::Dimensions(_))));
        assert!(matches!(
            Pointwise::new(&[1.0, f32::INFINITY], &[0.0]),
            Err(Error::NonFinite(_))
        ));
        let mix = Pointwise::new(&[1.0, 1.0], &[0.0]).unwrap();
        let data = [0.0f32; 12];
        let v = VolumeView::new(VolumeData::F32(&data), 2, 1, 2, 3).unwrap();
        let mut scratch = [0.0f32; 6];
        let mut out = [0.0f32; 6];
        assert!(matches!(
            mix.run(&v, None, 0..1, &mut out[..5], &mut scratch),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            mix.run(&v, Some(&[1.0; 5]), 0..1, &mut out, &mut scratch),
            Err(Error::BufferSize { .. })
        ));
        assert!(matches!(
            mix.run(&v, None, 0..1, &mut out, &mut scratch[..5]),
            Err(Error::BufferSize { .. })
        ));
        let one = VolumeView::new(VolumeData::F32(&data[..6]), 1, 1, 2, 3).unwrap();
        assert!(matches!(
            mix.run(&one, None, 0..1, &mut out, &mut scratch[..3]),
            Err(Error::Dimensions(_))
        ));
    }
}
