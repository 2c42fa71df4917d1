//! The aggregators' first layers: the convolutions of the volume (or of `V ⊙ W`, Eq. 9) taken
//! off a plan's inputs to run in `dv_kernels` straight from the stored f16 volume.

use super::*;
use crate::bands::{channel_bands, level_bands};
use crate::error::{Error, Result};
use dv_core::volume::{VolumeData, VolumeView};

/// Which `dv-core` kernel computes a peeled layer of the volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FirstLayer {
    /// A 1×1×1 convolution, `dv_kernels::pointwise`: tract packs the whole f32 volume into its
    /// matrix-panel layout for it (59 MB and 55 ms at 640×480 for a 28 ms product).
    Pointwise,
    /// A stride-2 3×3×3 convolution with zero padding 1, `dv_kernels::conv3d`: in tract it needs
    /// the f32 volume, `V ⊙ W` and a padded copy (63 MB), ~90 ms a pass at 640×480.
    Down,
}

/// A convolution of the volume (or of the filtered volume `V ⊙ W`) taken out of the plan to
/// run in `dv-core` from the stored f16 volume; its output becomes an extra plan input. When
/// every use of the volume is peeled, the plan takes neither the volume nor the filter.
#[derive(Debug, Clone)]
pub(crate) struct PeeledInput {
    /// The kernel that computes it.
    pub(crate) layer: FirstLayer,
    /// `[O][C]` (pointwise), or `[O][C][3][3][3]` as `dv_kernels::Conv3d::pack` packs them.
    pub(crate) weights: Vec<f32>,
    /// `[O]`.
    pub(crate) bias: Vec<f32>,
    /// Whether it takes `V ⊙ W` (the graph's product of its two inputs) rather than `V`.
    pub(crate) filtered: bool,
    /// Its data when not the volume: the plan input of this index (another peeled layer's
    /// output, which the plan reads too), an f32 `[1, C, L', h', w']`.
    pub(crate) source: Option<usize>,
    /// The new input's shape (`[1, O, L', h', w']`, or `[1, O, L·h·w]` for a matrix-product
    /// pointwise layer of a decluttered NNEF graph): the last stage's output.
    pub(crate) shape: Vec<usize>,
    /// A ReLU fused into the layer's write (strided layers: the ReLU was its only use).
    pub(crate) relu: bool,
    /// The stride-1 3×3×3 convolutions peeled with a strided layer, each the only use of the
    /// output before it, in order.
    pub(crate) then: Vec<Stage>,
}

/// A stride-1 3×3×3 convolution (zero padding 1) of the f32 output before it, run in
/// `dv_kernels::winograd` (`Winograd3d`): tract runs it as a matrix product over a lazily built
/// im2col matrix, and Winograd's `F(4×4, 3×3)` over rows and columns is ~2× the direct
/// `dv_kernels::conv3d` tiles (criterion `conv3d_c16_o16_eighth` vs `winograd3d_c16_o16_eighth`).
#[derive(Debug, Clone)]
pub(crate) struct Stage {
    /// `[O][C][3][3][3]` as `dv_kernels::Winograd3d::pack` packs them.
    pub(crate) weights: Vec<f32>,
    /// `[O]`.
    pub(crate) bias: Vec<f32>,
    /// Input channels `C`.
    pub(crate) inputs: usize,
    /// A ReLU fused into its write.
    pub(crate) relu: bool,
}

impl Stage {
    /// The `dv-core` view of it.
    pub(crate) fn conv(&self) -> std::result::Result<dv_kernels::Winograd3d<'_>, dv_core::Error> {
        dv_kernels::Winograd3d::new(&self.weights, &self.bias, self.inputs)
    }
}

/// The `dv-core` 3×3×3 convolution (stride 1) over packed weights, its input channels read off
/// their length.
fn conv3d<'a>(packed: &'a [f32], bias: &'a [f32]) -> std::result::Result<dv_kernels::Conv3d<'a>, dv_core::Error> {
    let per_input = dv_kernels::Conv3d::packed_len(1, bias.len()).max(1);
    dv_kernels::Conv3d::new(packed, bias, packed.len() / per_input)
}

/// `weights` (`[O][C][3][3][3]`) packed for `dv_kernels::Conv3d`.
fn packed3d(weights: &[f32], c: usize, o: usize) -> Option<Vec<f32>> {
    let mut packed = vec![0.0; dv_kernels::Conv3d::packed_len(c, o)];
    dv_kernels::Conv3d::pack(weights, c, o, &mut packed).ok()?;
    Some(packed)
}

/// What feeds one input of a plan.
#[derive(Debug, Clone)]
pub(crate) enum Feed {
    /// The graph's own input of this index (for aggregators: 0 the volume, 1 the filter).
    Input(usize),
    /// A layer `dv-core` computes from the volume.
    Layer(PeeledInput),
}

impl Feed {
    /// Each of a model's own inputs fed as it is.
    pub(crate) fn inputs(model: &TypedModel) -> Vec<Feed> {
        (0..model.inputs.len()).map(Feed::Input).collect()
    }
}

impl PeeledInput {
    /// The `dv-core` pointwise view of it.
    pub(crate) fn pointwise(&self) -> std::result::Result<dv_kernels::Pointwise<'_>, dv_core::Error> {
        dv_kernels::Pointwise::new(&self.weights, &self.bias)
    }

    /// The `dv-core` strided view of it.
    pub(crate) fn down(&self) -> std::result::Result<dv_kernels::Conv3d<'_>, dv_core::Error> {
        conv3d(&self.weights, &self.bias)?.with_stride(2)
    }

    /// Checks the weights once at plan time.
    pub(crate) fn check(&self) -> std::result::Result<(), dv_core::Error> {
        match self.layer {
            FirstLayer::Pointwise => self.pointwise().map(drop)?,
            FirstLayer::Down => self.down().map(drop)?,
        }
        self.then.iter().try_for_each(|s| s.conv().map(drop))
    }

    /// Extends a strided layer whose output is `out` over what only it feeds: its ReLU, then
    /// while the value's only use is one, a stride-1 3×3×3 convolution (dilation and groups 1,
    /// constant weights and bias, same shape out) and its ReLU. Returns where it now ends;
    /// `None` (and `self` unchanged) when no ReLU follows.
    fn extend(&mut self, model: &TypedModel, mut out: OutletId) -> Option<OutletId> {
        // The only use of `o`, past no-op casts (decluttered NNEF graphs have them).
        let only = |mut o: OutletId| loop {
            let [inlet] = model.outlet_successors(o) else {
                return None;
            };
            let node = model.node(inlet.node);
            if before_casts(model, OutletId::new(node.id, 0)) != o {
                return Some((node, inlet.slot));
            }
            o = OutletId::new(node.id, 0);
        };
        let relu_after = |o: OutletId| {
            only(o)
                .map(|(n, _)| OutletId::new(n.id, 0))
                .filter(|&r| relu_of(model, r) == Some(o))
        };
        out = relu_after(out)?;
        self.relu = true;
        while let Some((node, 0)) = only(out) {
            let Some(conv) = plain_conv(node, 3, 3, 1, 1) else {
                break;
            };
            let (o, c) = (conv.pool_spec.output_channels, conv.pool_spec.input_channels);
            let next = OutletId::new(node.id, 0);
            // Anything unexpected ends the chain here, at a value the stages so far compute.
            let (Some(weights), Some(bias), Some(shape), Some(dims)) = (
                const_f32(model, node.inputs[1]),
                const_f32(model, node.inputs[2]),
                f32_shape(model, next),
                f32_shape(model, out),
            ) else {
                break;
            };
            if weights.len() != o * c * 27
                || bias.len() != o
                || dims.len() != 5
                || shape[..] != [&[1, o], &dims[2..]].concat()[..]
            {
                break;
            }
            let mut packed = vec![0.0; dv_kernels::Winograd3d::packed_len(c, o)];
            if dv_kernels::Winograd3d::pack(&weights, c, o, &mut packed).is_err() {
                break;
            }
            let relu = relu_after(next);
            self.then.push(Stage {
                weights: packed,
                bias,
                inputs: c,
                relu: relu.is_some(),
            });
            self.shape = shape;
            out = relu.unwrap_or(next);
            if relu.is_none() {
                break;
            }
        }
        Some(out)
    }

    /// Replaces, while it finds one, an f32 convolution `dv-core` can compute whose data is
    /// the volume (input 0) or its product with the filter (input 1) by a new last model input
    /// (a 1×1×1 one, stride 1, or a 3×3×3 one, stride 2, zero padding 1; dilation and groups
    /// 1, constant weights and bias, batch 1; in decluttered NNEF graphs a 1×1×1 one is a
    /// reshape, matrix product and bias add), and a strided one whose data is a strided
    /// layer's new input that the model reads elsewhere too (its [`PeeledInput::source`]).
    /// Returns what feeds each input of the model, in order.
    pub(crate) fn peel_inputs(model: &mut TypedModel) -> TractResult<Vec<Feed>> {
        let mut feeds = Feed::inputs(model);
        let (Some(&volume), filter) = (model.inputs.first(), model.inputs.get(1).copied()) else {
            return Ok(feeds);
        };
        // Peeled layers stay in the model, unused, until tract prunes them: skip them here.
        let mut peeled_nodes = vec![];
        loop {
            // (data, filtered, the plan input it is when not the volume)
            let mut sources: Vec<(OutletId, bool, Option<usize>)> = same_values(model, volume)
                .into_iter()
                .map(|o| (o, false, None))
                .collect();
            if let Some(filter) = filter {
                sources.extend(filtered(model, volume, filter).into_iter().map(|o| (o, true, None)));
            }
            // A strided layer's output that the plan reads elsewhere too (the aggregators'
            // `mid1`, which `up2`'s residual add reads) may feed a strided layer of its own.
            for (i, feed) in feeds.iter().enumerate() {
                if let Feed::Layer(p) = feed {
                    if p.layer == FirstLayer::Down && model.outlet_successors(model.inputs[i]).len() > 1 {
                        sources.push((model.inputs[i], false, Some(i)));
                    }
                }
            }
            let found = sources.iter().find_map(|&(src, filtered, source)| {
                model.outlet_successors(src).iter().find_map(|inlet| {
                    let node = model.node(inlet.node);
                    let peel = |(mut p, out): (PeeledInput, OutletId)| {
                        p.source = source;
                        (source.is_none() || p.layer == FirstLayer::Down).then_some((p, node.id, out))
                    };
                    (node.inputs[0] == src && !peeled_nodes.contains(&node.id))
                        .then(|| Self::conv(model, node, filtered).or_else(|| Self::einsum(model, node, filtered)))
                        .flatten()
                        .and_then(peel)
                })
            });
            let Some((mut peeled, first, mut out)) = found else {
                break;
            };
            peeled_nodes.push(first);
            if peeled.layer == FirstLayer::Down {
                // `extend` changes nothing unless the ReLU follows, and stops at a computed value.
                if let Some(end) = peeled.extend(model, out) {
                    out = end;
                }
            }
            let fact = model.outlet_fact(out)?.clone();
            let successors = model.outlet_successors(out).to_vec();
            let name = format!("{}.dv_core", model.node(out.node).name);
            let input = model.add_source(name, fact)?;
            for inlet in successors {
                model.add_edge(input, inlet)?;
            }
            feeds.push(Feed::Layer(peeled));
        }
        Ok(feeds)
    }

    /// A plain convolution of `node` (data from the volume), with the outlet it replaces.
    fn conv(model: &TypedModel, node: &TypedNode, filtered: bool) -> Option<(PeeledInput, OutletId)> {
        let (layer, conv) = if let Some(c) = plain_conv(node, 3, 1, 0, 1) {
            (FirstLayer::Pointwise, c)
        } else {
            (FirstLayer::Down, plain_conv(node, 3, 3, 1, 2)?)
        };
        let (o, c) = (conv.pool_spec.output_channels, conv.pool_spec.input_channels);
        let taps = if layer == FirstLayer::Down {
            dv_kernels::cost_head::TAPS
        } else {
            1
        };
        let (mut weights, bias) = (const_f32(model, node.inputs[1])?, const_f32(model, node.inputs[2])?);
        let out = OutletId::new(node.id, 0);
        let shape = f32_shape(model, out)?;
        let ok = weights.len() == o * c * taps && bias.len() == o && shape.len() == 5 && shape[..2] == [1, o];
        if ok && layer == FirstLayer::Down {
            weights = packed3d(&weights, c, o)?;
        }
        ok.then_some((
            PeeledInput {
                layer,
                weights,
                bias,
                filtered,
                source: None,
                shape,
                relu: false,
                then: vec![],
            },
            out,
        ))
    }

    /// A decluttered 1×1×1 convolution from `node` on: a reshape of the data `[1,C,L,h,w]` to
    /// `[1,C,L·h·w]`, a product `amk,akn->amn` with constant weights `[1,O,C]`, (a no-op cast,)
    /// an add of a constant bias `[1,O,1]`; the bias add's output is replaced.
    fn einsum(model: &TypedModel, node: &TypedNode, filtered: bool) -> Option<(PeeledInput, OutletId)> {
        use tract_nnef::tract_core::ops::{change_axes::AxisOp, einsum::EinSum};
        let data = f32_shape(model, node.inputs[0])?;
        let merged = f32_shape(model, OutletId::new(node.id, 0))?;
        let c = *data.get(1)?;
        if !node.op_is::<AxisOp>() || data.len() != 5 || merged != [1, c, data[2..].iter().product()] {
            return None;
        }
        let only = |outlet: OutletId| match model.outlet_successors(outlet) {
            [inlet] => Some(model.node(inlet.node)),
            _ => None,
        };
        let product = only(OutletId::new(node.id, 0))?;
        let einsum = product.op_as::<EinSum>()?;
        let weights = const_f32(model, product.inputs[0])?;
        let plain = channel_product(einsum);
        let shape = f32_shape(model, OutletId::new(product.id, 0))?;
        let o = *shape.get(1)?;
        if !plain || product.inputs[1] != OutletId::new(node.id, 0) || weights.len() != o * c {
            return None;
        }
        let mut add = only(OutletId::new(product.id, 0))?;
        if same_values(model, OutletId::new(product.id, 0)).contains(&OutletId::new(add.id, 0)) {
            add = only(OutletId::new(add.id, 0))?;
        }
        let is_add = binary(add, "Add");
        let bias_at = add
            .inputs
            .iter()
            .position(|i| i.node != product.id && model.outlet_fact(*i).is_ok_and(|f| f.konst.is_some()))?;
        let bias = const_f32(model, add.inputs[bias_at])?;
        let bias_shape = model
            .outlet_fact(add.inputs[bias_at])
            .ok()?
            .shape
            .as_concrete()?
            .to_vec();
        let out = OutletId::new(add.id, 0);
        if !is_add || bias_shape != [1, o, 1] || f32_shape(model, out)? != shape {
            return None;
        }
        Some((
            PeeledInput {
                layer: FirstLayer::Pointwise,
                weights,
                bias,
                filtered,
                source: None,
                shape,
                relu: false,
                then: vec![],
            },
            out,
        ))
    }
}

/// Drops the model inputs no output depends on any more (a plan must be fed every input it
/// has), with their feeds.
pub(crate) fn drop_unused_inputs(model: &mut TypedModel, feeds: &mut Vec<Feed>) -> TractResult<()> {
    let order = model.eval_order()?;
    let keep: Vec<bool> = model.inputs.iter().map(|i| order.contains(&i.node)).collect();
    let mut keep_it = keep.iter();
    model.inputs.retain(|_| *keep_it.next().unwrap_or(&true));
    // Plan input `i` becomes `new[i]`: a layer computed from another keeps pointing at it.
    let new: Vec<Option<usize>> = keep
        .iter()
        .scan(0, |n, &k| {
            *n += usize::from(k);
            Some(k.then(|| *n - 1))
        })
        .collect();
    for (feed, _) in feeds.iter_mut().zip(&keep).filter(|(_, &k)| k) {
        if let Feed::Layer(PeeledInput { source: Some(i), .. }) = feed {
            *i =
                new.get(*i).copied().flatten().ok_or_else(|| {
                    tract_nnef::tract_core::internal::format_err!("a peeled layer reads a dropped input")
                })?;
        }
    }
    let mut keep_it = keep.iter();
    feeds.retain(|_| *keep_it.next().unwrap_or(&true));
    Ok(())
}

impl PeeledInput {
    /// Its output from `v` (times `w` when it takes `V ⊙ W`), through the stride-1
    /// convolutions peeled with it, one band per thread: of output channels for a pointwise
    /// layer, of output levels for the 3-D convolutions (bit-identical to one band either way).
    pub(crate) fn run(&self, v: &VolumeView<'_>, w: Option<&[f32]>, threads: usize) -> Result<Tensor> {
        let p = self;
        let filter = if p.filtered { w } else { None };
        let mut shape = p.shape.clone();
        if let Some(s) = shape.get_mut(1).filter(|_| !p.then.is_empty()) {
            *s = p.bias.len();
        }
        let mut t = match p.layer {
            FirstLayer::Pointwise => {
                let k = p.pointwise()?;
                let scratch = dv_kernels::Pointwise::scratch_len(v);
                channel_bands(threads, &shape, scratch, |ch, out, sc| k.run(v, filter, ch, out, sc))?
            }
            FirstLayer::Down => {
                let k = p.down()?;
                let all = 0..k.outputs();
                level_bands(threads, &shape, k.scratch_len(v), |levels, out, sc| {
                    k.run_levels(v, filter, p.relu, (all.clone(), levels), out, sc)
                })?
            }
        };
        for stage in &p.then {
            let k = stage.conv()?;
            let [_, c, l, h, w] = shape[..] else {
                return Err(dv_core::Error::Dimensions("a peeled 3-D layer's output is 5-D").into());
            };
            let bad = |e| Error::Input(format!("a peeled layer's output: {e}"));
            shape[1] = stage.bias.len();
            let next = {
                let view = t.try_as_plain_ram().map_err(bad)?;
                let x = VolumeView::new(VolumeData::F32(view.as_slice::<f32>().map_err(bad)?), c, l, h, w)?;
                let all = 0..k.outputs();
                level_bands(threads, &shape, k.scratch_len(&x), |levels, out, sc| {
                    k.run_levels(&x, None, stage.relu, (all.clone(), levels), out, sc)
                })?
            };
            t = next;
        }
        Ok(t)
    }
}
