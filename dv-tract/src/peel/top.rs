//! An aggregator's top: the last ×2 upsampling's phase convolution (with the 3×3×3 convolution
//! before it), the parity interleave, the skip connection and the cost head, taken off the end
//! of a plan to run in `dv_kernels::top`.

use super::*;
use crate::bands::in_bands;
use crate::error::{Error, Result};
use crate::run;
use dv_core::volume::{VolumeData, VolumeView};
use std::time::{Duration, Instant};

/// An aggregator's top taken out of the plan to run in `dv_kernels::top`: the graph (its
/// head already peeled) ended in `relu(up(P) + relu(skip))`, `up` the three transposes that
/// interleave a phase convolution's eight parities (~60 ms a pass at 640×480 and two 29.5 MB
/// copies) and `skip` a peeled 1×1×1 convolution of the volume. The plan now ends at `P`.
#[derive(Debug, Clone)]
pub(crate) struct PeeledTop {
    /// The skip convolution, computed row by row inside the top.
    pub(crate) skip: PeeledInput,
    /// The phases, `[1, 8·C, L/2, h/2, w/2]`: the plan's output, or that of `phase_convs`.
    pub(crate) phases: Vec<usize>,
    /// The convolutions before the phases, when they were peeled too (the plan then ends at
    /// their input).
    pub(crate) phase_convs: Option<PeeledPhases>,
}

/// The last two convolutions before a peeled top, taken out of the plan: a stride-1 3×3×3
/// convolution and its ReLU (the reference aggregators' `mid3`, by `dv_kernels::Winograd3d`) and
/// the 2×2×2 phase convolution of its output zero-padded at the far ends (`up1`'s, by
/// `dv_kernels::PhaseConv`). In tract both were matrix products over lazily packed im2col
/// matrices, the packing as long as the products, with fresh outputs (up to 29.5 MB) each run.
#[derive(Debug, Clone)]
pub(crate) struct PeeledPhases {
    /// The 3×3×3 convolution (`Winograd3d` weights) and its ReLU.
    pub(crate) mid: Stage,
    /// The phase convolution's weights packed for `dv_kernels::PhaseConv`.
    pub(crate) weights: Vec<f32>,
    /// `[8·C]`.
    pub(crate) bias: Vec<f32>,
    /// The plan's output (the 3×3×3 convolution's input), `[1, C′, L/2, h/2, w/2]`.
    pub(crate) input: Vec<usize>,
}

impl PeeledPhases {
    /// The phase convolution's `dv-core` view.
    pub(crate) fn phase_conv(&self) -> std::result::Result<dv_kernels::PhaseConv<'_>, dv_core::Error> {
        dv_kernels::PhaseConv::new(&self.weights, &self.bias, self.mid.bias.len())
    }
}

impl Peel for PeeledPhases {
    type Given<'a> = OutletId;

    /// Ends the plan at the input of `phases`' convolutions when `phases` is a 2×2×2
    /// convolution (stride, dilation and groups 1, constant weights and bias) of
    /// `pad(relu(conv(x)))`, the pad one zero at the far end of each of the three axes (an
    /// explicit `Pad`, or the convolution's own padding in decluttered NNEF graphs), `conv` a
    /// stride-1 3×3×3 one with zero padding 1, and each value between them used only by the
    /// next.
    fn peel(model: &mut TypedModel, phases: OutletId) -> Option<PeeledPhases> {
        use tract_nnef::tract_core::ops::array::{Pad, PadMode};
        use tract_nnef::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec};
        use tract_nnef::tract_core::ops::nn::DataFormat;
        let node = model.node(before_casts(model, phases).node);
        let conv = node.op_as::<Conv>()?;
        let spec = &conv.pool_spec;
        let ones = |v: &Option<TVec<usize>>| v.as_ref().is_none_or(|v| v.iter().all(|&d| d == 1));
        let plain = spec.data_format == DataFormat::NCHW
            && spec.kernel_shape[..] == [2, 2, 2]
            && ones(&spec.strides)
            && ones(&spec.dilations)
            && conv.group == 1
            && conv.q_params.is_none()
            && conv.kernel_fmt == KernelFormat::OIHW
            && node.inputs.len() == 3;
        if !plain {
            return None;
        }
        let far = [(0, 0), (0, 0), (0, 1), (0, 1), (0, 1)];
        let data = match &spec.padding {
            PaddingSpec::Explicit(b, a) if b.iter().all(|&p| p == 0) && a.iter().all(|&p| p == 1) => node.inputs[0],
            PaddingSpec::Explicit(b, a) if b.iter().chain(a.iter()).all(|&p| p == 0) => {
                let pad = model.node(before_casts(model, node.inputs[0]).node);
                let op = pad.op_as::<Pad>()?;
                let zero =
                    matches!(&op.mode, PadMode::Constant(v) if v.cast_to_scalar::<f32>().is_ok_and(|v| v == 0.0));
                if op.pads[..] != far || !zero {
                    return None;
                }
                *pad.inputs.first()?
            }
            _ => return None,
        };
        let mid_out = relu_of(model, data)?;
        let mid_node = model.node(mid_out.node);
        let mid = plain_conv(mid_node, 3, 3, 1, 1)?;
        let (om, cm) = (mid.pool_spec.output_channels, mid.pool_spec.input_channels);
        let (o, c) = (spec.output_channels, spec.input_channels);
        let input = mid_node.inputs[0];
        let (Some(mw), Some(mb), Some(w), Some(b), Some(dims), Some(mid_dims), Some(out_dims)) = (
            const_f32(model, mid_node.inputs[1]),
            const_f32(model, mid_node.inputs[2]),
            const_f32(model, node.inputs[1]),
            const_f32(model, node.inputs[2]),
            f32_shape(model, input),
            f32_shape(model, mid_out),
            f32_shape(model, phases),
        ) else {
            return None;
        };
        let same = |d: &[usize], ch: usize| d.len() == 5 && d[..2] == [1, ch] && d[2..] == dims[2..];
        if om != c
            || mw.len() != om * cm * 27
            || mb.len() != om
            || w.len() != o * c * 8
            || b.len() != o
            || !same(&dims, cm)
            || !same(&mid_dims, om)
            || !same(&out_dims, o)
        {
            return None;
        }
        // Each value from the 3×3×3 convolution to the phases feeds only the next.
        let mut at = mid_out;
        for _ in 0..8 {
            let [next] = model.outlet_successors(at) else {
                return None;
            };
            if next.node == node.id {
                break;
            }
            at = OutletId::new(next.node, 0);
        }
        if model.outlet_successors(at).first().map(|n| n.node) != Some(node.id) {
            return None;
        }
        let mut mid_packed = vec![0.0; dv_kernels::Winograd3d::packed_len(cm, om)];
        dv_kernels::Winograd3d::pack(&mw, cm, om, &mut mid_packed).ok()?;
        let mut packed = vec![0.0; dv_kernels::PhaseConv::packed_len(c, o)];
        dv_kernels::PhaseConv::pack(&w, c, o, &mut packed).ok()?;
        let peeled = PeeledPhases {
            mid: Stage {
                weights: mid_packed,
                bias: mb,
                inputs: cm,
                relu: true,
            },
            weights: packed,
            bias: b,
            input: dims,
        };
        peeled.mid.conv().ok()?;
        peeled.phase_conv().ok()?;
        model.outputs = vec![input];
        Some(peeled)
    }
}

impl Peel for PeeledTop {
    type Given<'a> = &'a [Feed];

    /// Makes the phases the model's output when its only output (the peeled head's input) is
    /// `relu(U + relu(S))` (either order; ReLU as a max with zero, through no-op casts), `S`
    /// the input of a peeled pointwise layer and `U` reshapes and axis moves of `P`
    /// `[1, 8·C, l, h, w]` that put channel `8c + 4·pd + 2·ph + pw` at voxels
    /// `(2z + pd, 2y + ph, 2x + pw)` of channel `c`. The skip's feed is then unused (dropped
    /// with [`drop_unused_inputs`]).
    fn peel(model: &mut TypedModel, feeds: &[Feed]) -> Option<PeeledTop> {
        let [x] = model.outputs[..] else { return None };
        let sum = relu_of(model, x)?;
        let add = model.node(sum.node);
        if !binary(add, "Add") {
            return None;
        }
        let (a, b) = (add.inputs[0], add.inputs[1]);
        let (up, skip) = [(a, b), (b, a)].into_iter().find_map(|(up, r)| {
            // A decluttered NNEF graph's skip is `[1, C, L·h·w]`, reshaped back after its ReLU.
            let r = match axis_chain(model, r) {
                Some((flat, ops)) if ops.len() == 1 && f32_shape(model, flat)?.len() == 3 => flat,
                _ => r,
            };
            let s = before_casts(model, relu_of(model, r)?);
            let i = model.inputs.iter().position(|&input| input == s)?;
            match feeds.get(i)? {
                Feed::Layer(p) if p.layer == FirstLayer::Pointwise => Some((up, p.clone())),
                _ => None,
            }
        })?;
        let full = f32_shape(model, up)?;
        let (phases, ops) = axis_chain(model, up)?;
        let dims = f32_shape(model, phases)?;
        let c = *full.get(1)?;
        let halves: Vec<usize> = full.iter().skip(2).map(|&d| d / 2).collect();
        let even = full.len() == 5 && full[2..].iter().all(|d| d % 2 == 0);
        let skip_fits =
            skip.shape[..2] == [1, c] && skip.shape.iter().product::<usize>() == full.iter().product::<usize>();
        if !even || full[..2] != [1, c] || dims[..] != [&[1, 8 * c][..], &halves].concat()[..] || !skip_fits {
            return None;
        }
        // Where U's voxels come from: every phase at the corners and a step inside.
        let picks = |n: usize| [0, 1, 2, 3, n - 2, n - 1].map(|v| v.min(n - 1));
        let ok = (0..c).all(|k| {
            picks(full[2]).iter().all(|&z| {
                picks(full[3]).iter().all(|&y| {
                    picks(full[4]).iter().all(|&q| {
                        let want = [0, 8 * k + 4 * (z % 2) + 2 * (y % 2) + q % 2, z / 2, y / 2, q / 2];
                        source_index(&ops, &[0, k, z, y, q]).is_some_and(|got| got[..] == want)
                    })
                })
            })
        });
        if !ok {
            return None;
        }
        model.outputs = vec![phases];
        let phase_convs = PeeledPhases::peel(model, phases);
        Some(PeeledTop {
            skip,
            phases: dims,
            phase_convs,
        })
    }
}

impl PeeledPhases {
    /// The input of the phase convolution: the plan's output `x` through the peeled 3×3×3
    /// convolution and ReLU, in bands of output channels (one per thread). The phases
    /// themselves are made level by level as the top reads them ([`PeeledTop::run`]).
    /// Returns the output and its `(channels, levels, rows, cols)`.
    fn mid(&self, file: &str, x: TValue, threads: usize) -> Result<(Vec<f32>, [usize; 4])> {
        let p = self;
        let &[_, c, l, h, w] = &p.input[..] else {
            return Err(dv_core::Error::Dimensions("a peeled 3-D layer's input is 5-D").into());
        };
        let mid = p.mid.conv()?;
        let mut y = vec![0.0f32; mid.outputs() * l * h * w];
        // In bands of output channels, written in place: bands of levels need buffers of their
        // own; a channel band re-reads the whole f32 input (and, in `Winograd3d`, transforms
        // it again).
        let x = run::output_f32(file, &x, &p.input)?;
        let x = VolumeView::new(VolumeData::F32(x), c, l, h, w)?;
        let per_output = y.len() / mid.outputs().max(1);
        in_bands(threads, &mut y, per_output, mid.scratch_len(&x), |ch, out, sc| {
            mid.run_levels(&x, None, true, (ch, 0..l), out, sc)
        })?;
        Ok((y, [mid.outputs(), l, h, w]))
    }
}

impl PeeledTop {
    /// The cost levels (`cost`: `[L][h][w]`, `dims`) from the graph's output `out` — the
    /// phases, or the phase convolution's input when that was peeled too — with `head` as the
    /// cost head and `v` (and `w`, when the skip takes `V ⊙ W`) as the skip's input, in bands
    /// of levels, one per thread (bit-identical to one band). Returns the time spent before
    /// the phases (the peeled 3×3×3 convolution), zero when that runs in the graph.
    #[allow(clippy::too_many_arguments)] // one call a pass; a struct would only rename them
    pub(crate) fn run(
        &self,
        head: dv_kernels::CostHead<'_>,
        file: &str,
        out: TVec<TValue>,
        (v, w): (&VolumeView<'_>, Option<&[f32]>),
        dims: (usize, usize, usize),
        cost: &mut [f32],
        threads: usize,
    ) -> Result<Duration> {
        let plane = dims.1 * dims.2;
        let top = dv_kernels::AggregatorTop::new(self.skip.pointwise()?, head)?;
        let filter = if self.skip.filtered { w } else { None };
        let Some(p) = &self.phase_convs else {
            let phases = run::output_f32(file, &out[0], &self.phases)?;
            let scratch = dv_kernels::AggregatorTop::scratch_len(v, top.channels());
            in_bands(threads, cost, plane, scratch, |planes, c, s| {
                top.run(phases, v, filter, planes, c, s)
            })?;
            return Ok(Duration::ZERO);
        };
        let t1 = Instant::now();
        let x = out
            .into_iter()
            .next()
            .ok_or_else(|| Error::Input(format!("{file}: no output")))?;
        let (y, [yc, l, h, w]) = p.mid(file, x, threads)?;
        let phases_time = t1.elapsed();
        // The phases are made one level at a time inside each band of cost levels (a band
        // also makes the one level its neighbour shares), so no pass holds the whole
        // `[8·C, L/2, h/2, w/2]` buffer (29.5 MB at 640×480, 88 MB at 1280×720).
        let k = p.phase_conv()?;
        let y = VolumeView::new(VolumeData::F32(&y), yc, l, h, w)?;
        let top_len = dv_kernels::AggregatorTop::streamed_scratch_len(v, top.channels());
        let scratch = top_len + k.scratch_len(&y);
        in_bands(threads, cost, plane, scratch, |planes, c, s| {
            let (s, conv) = s.split_at_mut(top_len);
            let level = |j: usize, dst: &mut [f32]| k.run_levels(&y, (0..k.outputs(), j..j + 1), dst, conv);
            top.run_streamed(level, v, filter, planes, c, s)
        })?;
        Ok(phases_time)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `relu(up(P) + relu(S))` for C = 1 and 2×2×2 phases, the interleave written as the
    /// exported graphs write it, with `moves` as its three axis moves (every axis of the
    /// 8-D tensor has size 2, so any moves keep the shapes).
    fn top_model(moves: [(usize, usize); 3]) -> TractResult<(TypedModel, Vec<Feed>)> {
        use tract_nnef::tract_core::ops::{change_axes::AxisOp, math};
        let mut m = TypedModel::default();
        let p = m.add_source("phases", f32::fact([1, 8, 2, 2, 2]))?;
        let skip = m.add_source("skip", f32::fact([1, 1, 4, 4, 4]))?;
        let zero = m.add_const("zero", Tensor::zero::<f32>(&[1, 1, 1, 1, 1])?)?;
        let d = |v: &[usize]| v.iter().map(|&x| x.to_dim()).collect::<TVec<_>>();
        let mut x = m.wire_node("split", AxisOp::Reshape(1, d(&[8]), d(&[1, 2, 2, 2])), &[p])?[0];
        for (i, (from, to)) in moves.into_iter().enumerate() {
            x = m.wire_node(format!("move{i}"), AxisOp::Move(from, to), &[x])?[0];
        }
        for (i, at) in [2, 3, 4].into_iter().enumerate() {
            x = m.wire_node(format!("merge{i}"), AxisOp::Reshape(at, d(&[2, 2]), d(&[4])), &[x])?[0];
        }
        let s = m.wire_node("skip_relu", math::max(), &[skip, zero])?[0];
        let sum = m.wire_node("add", math::add(), &[x, s])?[0];
        let out = m.wire_node("relu", math::max(), &[sum, zero])?[0];
        m.outputs = vec![out];
        let layer = PeeledInput {
            layer: FirstLayer::Pointwise,
            weights: vec![1.0],
            bias: vec![0.0],
            filtered: false,
            source: None,
            shape: vec![1, 1, 4, 4, 4],
            relu: false,
            then: vec![],
        };
        Ok((m, vec![Feed::Input(0), Feed::Layer(layer)]))
    }

    #[test]
    fn the_top_is_peeled_only_for_the_parity_interleave() {
        // The exported graphs' moves: [c, pd, ph, pw, d, h, w] → [c, d, pd, h, ph, w, pw].
        let (mut m, feeds) = top_model([(5, 2), (6, 4), (6, 7)]).unwrap();
        let tail = PeeledTop::peel(&mut m, &feeds).expect("interleave recognised");
        assert_eq!(tail.phases, [1, 8, 2, 2, 2]);
        assert_eq!(m.outputs, [m.inputs[0]], "the model now ends at the phases");
        // Same shapes, other permutations: the parities land elsewhere, nothing is peeled.
        for moves in [
            [(5, 2), (6, 4), (4, 6)],
            [(5, 2), (4, 6), (6, 7)],
            [(2, 5), (6, 4), (6, 7)],
        ] {
            let (mut m, feeds) = top_model(moves).unwrap();
            let before = m.outputs.clone();
            assert!(PeeledTop::peel(&mut m, &feeds).is_none(), "{moves:?}");
            assert_eq!(m.outputs, before);
        }
    }
}
