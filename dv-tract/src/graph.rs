//! One bundle graph: parsed once (ONNX or NNEF), then planned per padded size and precision.
//!
//! Spatial axes are bound per frame size: ONNX graphs get concrete input facts when a size is
//! first seen. NNEF graphs are stored per padded size (`model.toml` `sizes`): tract 0.23 types
//! our graphs with symbolic sizes, but cannot serialise a transposed convolution whose output
//! size is a symbolic floor division (`2·(3+4·R)/4`), so each NNEF graph is fixed to one size.

use crate::bundle::{Bundle, GraphSpec};
use crate::error::{graph_err, Error, Result};
use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;
use std::sync::Arc;
use tract_nnef::prelude::*;
use tract_nnef::tract_core::model::Graph as Graph_;

/// Arithmetic precision of the graph runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// The bundle's f32 graphs (the reference).
    #[default]
    F32,
    /// The aggregator graphs converted to f16 by tract's `f32_to_f16`, the final 1-channel head
    /// kept in f32 (it turns features into logits; in f16 it cost ~1.3 px, DESIGN §8). Native only
    /// on ARM cores with FP16 arithmetic; emulated (very slowly) elsewhere.
    F16,
    /// The bundle's int8 (`QLinearConv`) graph variants (`*.int8.onnx`); a graph without one
    /// runs its f32 file (the reference bundle ships int8 aggregators and an f32 encoder).
    Int8,
}

impl Precision {
    /// Every precision, in the order `f32, f16, int8`.
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::F16, Precision::Int8];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::Int8 => "int8",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Precision> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| Error::Input(format!("unknown precision `{s}` (f32, f16 or int8)")))
    }
}

/// The file of a graph's int8 variant: `encoder.onnx` → `encoder.int8.onnx`.
pub fn int8_file(file: &str) -> String {
    for ext in [NNEF_EXT, ".onnx"] {
        if let Some(stem) = file.strip_suffix(ext) {
            return format!("{stem}.int8{ext}");
        }
    }
    format!("{file}.int8")
}

/// File extension of NNEF graphs.
pub const NNEF_EXT: &str = ".nnef.tgz";

/// The file of an NNEF graph fixed to padded size `w × h`: `encoder.nnef.tgz` →
/// `encoder.640x480.nnef.tgz`.
pub fn sized_file(file: &str, w: usize, h: usize) -> String {
    let stem = file.strip_suffix(NNEF_EXT).unwrap_or(file);
    format!("{stem}.{w}x{h}{NNEF_EXT}")
}

/// A runnable plan.
pub(crate) type Plan = Arc<TypedRunnableModel>;

/// A graph's trailing one-output-channel 3×3×3 convolution (stride 1, zero padding 1), taken
/// out of the plan to run in `dv_kernels::cost_head`: tract's matrix kernels compute 16 output channels
/// at a time, so this layer ran at 1/16 of their speed (115 of 522 ms of the reference
/// aggregator's pass at 640×480, 24 ms in `dv_kernels::cost_head`).
#[derive(Debug, Clone)]
pub(crate) struct PeeledHead {
    /// `[C][3][3][3]`.
    pub(crate) weights: Vec<f32>,
    /// The output channel's bias.
    pub(crate) bias: f32,
}

impl PeeledHead {
    /// The `dv-core` view of it.
    pub(crate) fn head(&self) -> std::result::Result<dv_kernels::CostHead<'_>, dv_core::Error> {
        dv_kernels::CostHead::new(&self.weights, self.bias)
    }

    /// Makes the input of `model`'s only output a trailing convolution `dv_kernels::cost_head` computes
    /// (f32, one output channel, 3×3×3, stride and dilation 1, padding 1, one group, constant
    /// weights and bias, batch 1; possibly followed by a cast) the model's output instead, and
    /// returns that convolution's weights. Any other graph is left as it is (`None`).
    fn peel(model: &mut TypedModel) -> Option<PeeledHead> {
        use tract_nnef::tract_core::ops::cast::Cast;
        let [mut out] = model.outputs[..] else { return None };
        // An f16 plan keeps the head in f32 and casts its output back to f16: look through that
        // cast (the head's f32 cost is then used as it is, unrounded).
        let last = model.node(out.node);
        if let ([input], true) = (&last.inputs[..], last.op_is::<Cast>()) {
            if model.outlet_successors(*input).len() == 1 {
                out = *input;
            }
        }
        let node = model.node(out.node);
        let conv = plain_conv(node, 3, 3, 1, 1)?;
        if conv.pool_spec.output_channels != 1 {
            return None;
        }
        let data = model.outlet_fact(node.inputs[0]).ok()?;
        let dims = data.shape.as_concrete()?;
        let (weights, bias) = (const_f32(model, node.inputs[1])?, const_f32(model, node.inputs[2])?);
        let channels = conv.pool_spec.input_channels;
        if data.datum_type != f32::datum_type()
            || dims.len() != 5
            || dims[0] != 1
            || dims[1] != channels
            || weights.len() != channels * dv_kernels::cost_head::TAPS
            || bias.len() != 1
        {
            return None;
        }
        model.outputs = vec![node.inputs[0]];
        Some(PeeledHead { weights, bias: bias[0] })
    }
}

enum Source {
    #[cfg(feature = "onnx")]
    Onnx(tract_onnx::prelude::InferenceModel),
    /// Typed graphs by padded `(width, height)`.
    Nnef(HashMap<(usize, usize), TypedModel>),
}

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
    fn inputs(model: &TypedModel) -> Vec<Feed> {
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
    fn check(&self) -> std::result::Result<(), dv_core::Error> {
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
    fn peel(model: &mut TypedModel) -> TractResult<Vec<Feed>> {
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
fn drop_unused_inputs(model: &mut TypedModel, feeds: &mut Vec<Feed>) -> TractResult<()> {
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

/// An aggregator's top taken out of the plan to run in `dv_kernels::top`: the graph (its
/// head already peeled) ended in `relu(up(P) + relu(skip))`, `up` the three transposes that
/// interleave a phase convolution's eight parities (~60 ms a pass at 640×480 and two 29.5 MB
/// copies) and `skip` a peeled 1×1×1 convolution of the volume. The plan now ends at `P`.
#[derive(Debug, Clone)]
pub(crate) struct PeeledTail {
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

impl PeeledTail {
    /// Makes the phases the model's output when its only output (the peeled head's input) is
    /// `relu(U + relu(S))` (either order; ReLU as a max with zero, through no-op casts), `S`
    /// the input of a peeled pointwise layer and `U` reshapes and axis moves of `P`
    /// `[1, 8·C, l, h, w]` that put channel `8c + 4·pd + 2·ph + pw` at voxels
    /// `(2z + pd, 2y + ph, 2x + pw)` of channel `c`. The skip's feed is then unused (dropped
    /// with [`drop_unused_inputs`]).
    fn peel(model: &mut TypedModel, feeds: &[Feed]) -> Option<PeeledTail> {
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
        Some(PeeledTail {
            skip,
            phases: dims,
            phase_convs,
        })
    }
}

/// Where a peeled convolution's data comes from: the plan's `i`-th output, or step `i`'s.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Value {
    /// The plan's output `i`.
    Plan(usize),
    /// The output of [`PeeledConvs::steps`]`[i]`.
    Step(usize),
}

/// One 2-D convolution of [`PeeledConvs`], with the residual add and ReLU after it.
#[derive(Debug, Clone)]
pub(crate) struct ConvStep {
    /// The weights packed for `dv_kernels::conv2d` ([`dv_kernels::Conv2d::pack`]), or for
    /// `dv_kernels::winograd` ([`dv_kernels::Winograd::pack`]) when `winograd`.
    pub(crate) packed: Vec<f32>,
    /// Whether it runs as Winograd's `F(4×4, 3×3)` (every 3×3 stride-1 step: ~1.5× faster
    /// than the direct tiles on the reference encoder's 32 → 32 convolutions, criterion
    /// `conv2d_c32_o32_k3_residual` vs `winograd_c32_o32_k3_residual`).
    pub(crate) winograd: bool,
    /// One per output channel.
    pub(crate) bias: Vec<f32>,
    /// Input channels.
    pub(crate) inputs: usize,
    /// Kernel side (1 or 3).
    pub(crate) k: usize,
    /// Stride (1 or 2).
    pub(crate) stride: usize,
    /// Its data's `(h, w)`.
    pub(crate) input_hw: (usize, usize),
    /// Its data.
    pub(crate) input: Value,
    /// The value added to its output (a residual block's skip), before the ReLU.
    pub(crate) residual: Option<Value>,
    /// Whether a ReLU follows.
    pub(crate) relu: bool,
    /// Its output `[O, h, w]`.
    pub(crate) dims: [usize; 3],
}

impl ConvStep {
    /// The step for `weights` (`[O][C][k][k]`) and `bias`, output `dims` `[O, h, w]`, its data
    /// and residual yet to be set (`None` when `dv_kernels::conv2d` refuses them).
    fn new(
        weights: &[f32],
        bias: Vec<f32>,
        (inputs, k, stride): (usize, usize, usize),
        input_hw: (usize, usize),
        dims: [usize; 3],
    ) -> Option<ConvStep> {
        let winograd = k == 3 && stride == 1;
        let packed = if winograd {
            let mut packed = vec![0.0; dv_kernels::Winograd::packed_len(inputs, dims[0])];
            dv_kernels::Winograd::pack(weights, inputs, dims[0], &mut packed).ok()?;
            packed
        } else {
            let mut packed = vec![0.0; dv_kernels::Conv2d::packed_len(inputs, dims[0], k)];
            dv_kernels::Conv2d::pack(weights, inputs, dims[0], k, &mut packed).ok()?;
            packed
        };
        let step = ConvStep {
            packed,
            winograd,
            bias,
            inputs,
            k,
            stride,
            input_hw,
            input: Value::Plan(0),
            residual: None,
            relu: false,
            dims,
        };
        let output_hw = match step.kernel().ok()? {
            Kernel::Direct(conv) => conv.output_dims(input_hw.0, input_hw.1),
            Kernel::Winograd(_) => input_hw,
        };
        (output_hw == (dims[1], dims[2])).then_some(step)
    }

    /// The `dv-core` view of it.
    pub(crate) fn kernel(&self) -> std::result::Result<Kernel<'_>, dv_core::Error> {
        Ok(if self.winograd {
            Kernel::Winograd(dv_kernels::Winograd::new(&self.packed, &self.bias, self.inputs)?)
        } else {
            Kernel::Direct(
                dv_kernels::Conv2d::new(&self.packed, &self.bias, self.inputs, self.k)?.with_stride(self.stride)?,
            )
        })
    }
}

/// A [`ConvStep`]'s kernel in `dv-core`.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Kernel<'a> {
    /// The direct register tiles.
    Direct(dv_kernels::Conv2d<'a>),
    /// Winograd's `F(4×4, 3×3)`.
    Winograd(dv_kernels::Winograd<'a>),
}

impl Kernel<'_> {
    /// f32s of scratch a run over rows `w` wide needs.
    pub(crate) fn scratch_len(&self, w: usize) -> usize {
        match self {
            Kernel::Direct(c) => c.scratch_len(w),
            Kernel::Winograd(c) => c.scratch_len(),
        }
    }

    /// `dv_kernels::Conv2d::run` (the same contract for both kernels).
    #[allow(clippy::too_many_arguments)] // the kernels' own arguments
    pub(crate) fn run(
        &self,
        x: &[f32],
        hw: (usize, usize),
        residual: Option<&[f32]>,
        relu: bool,
        outputs: std::ops::Range<usize>,
        out: &mut [f32],
        scratch: &mut [f32],
    ) -> std::result::Result<(), dv_core::Error> {
        match self {
            Kernel::Direct(c) => c.run(x, hw, residual, relu, outputs, out, scratch),
            Kernel::Winograd(c) => c.run(x, hw, residual, relu, outputs, out, scratch),
        }
    }
}

/// A graph's trailing 2-D convolutions (1×1 or 3×3 at stride 1, 3×3 at stride 2, zero padding
/// `k / 2`, constant weights and bias, f32, batch 1), each with the residual add and ReLU that
/// follow it, taken out of the plan to run in `dv_kernels::conv2d`: tract packs a lazy im2col
/// matrix for each 3×3 one, and the reference encoder's eight 32 → 32 residual-block
/// convolutions were 45 of its 68 ms at 640×480 (2.7–4× onnxruntime). The plan's outputs
/// become the data those layers start from (for the reference encoder: its two inputs, the
/// whole encoder is peeled).
#[derive(Debug, Clone)]
pub(crate) struct PeeledConvs {
    /// In an order where every step's data comes before it.
    pub(crate) steps: Vec<ConvStep>,
    /// Each graph output's value, in the graph's output order.
    pub(crate) outputs: Vec<Value>,
    /// The plan's outputs' shapes `[C, h, w]`.
    pub(crate) plan_dims: Vec<[usize; 3]>,
}

impl PeeledConvs {
    /// Replaces `model`'s outputs by the data of the trailing layers described above, walking
    /// back from each output; `None` (model unchanged) when no output ends in one.
    fn peel(model: &mut TypedModel) -> Option<PeeledConvs> {
        let mut walk = ConvWalk::default();
        let outputs: Vec<Value> = model
            .outputs
            .clone()
            .into_iter()
            .map(|o| walk.value(model, o))
            .collect();
        if walk.steps.is_empty() {
            return None;
        }
        let plan_dims = walk.plan.iter().map(|&o| chw(model, o)).collect::<Option<Vec<_>>>()?;
        model.outputs = walk.plan;
        Some(PeeledConvs {
            steps: walk.steps,
            outputs,
            plan_dims,
        })
    }
}

/// [`PeeledConvs::peel`]'s state: the values found so far.
#[derive(Default)]
struct ConvWalk {
    seen: HashMap<OutletId, Value>,
    plan: Vec<OutletId>,
    steps: Vec<ConvStep>,
}

impl ConvWalk {
    /// `outlet`'s value: a step when it ends in a layer `dv_kernels::conv2d` runs (its data
    /// walked first), else a plan output.
    fn value(&mut self, model: &TypedModel, outlet: OutletId) -> Value {
        // One value for an outlet and its no-op casts (NNEF graphs have them): computed once.
        let outlet = before_casts(model, outlet);
        if let Some(&v) = self.seen.get(&outlet) {
            return v;
        }
        let v = match self.step(model, outlet) {
            Some(step) => {
                self.steps.push(step);
                Value::Step(self.steps.len() - 1)
            }
            None => {
                self.plan.push(outlet);
                Value::Plan(self.plan.len() - 1)
            }
        };
        self.seen.insert(outlet, v);
        v
    }

    /// The step `outlet` is — `[relu](conv(x) [+ r])` — with its data's values.
    fn step(&mut self, model: &TypedModel, outlet: OutletId) -> Option<ConvStep> {
        let (relu, sum) = match relu_of(model, outlet) {
            Some(x) => (true, x),
            None => (false, before_casts(model, outlet)),
        };
        let n = model.node(sum.node);
        let (conv, residual) = if binary(n, "Add") {
            let (a, b) = (n.inputs[0], n.inputs[1]);
            [(b, a), (a, b)].into_iter().find_map(|(c, r)| {
                let c = before_casts(model, c);
                let alone = model.outlet_successors(c).len() == 1;
                (alone && chw(model, r)? == chw(model, c)?).then_some((conv2d_layer(model, c)?, Some(r)))
            })?
        } else {
            (conv2d_layer(model, sum)?, None)
        };
        let (data, mut step) = conv;
        step.input = self.value(model, data);
        step.residual = residual.map(|r| self.value(model, r));
        step.relu = relu;
        Some(step)
    }
}

/// The convolution at `outlet` when `dv_kernels::conv2d` runs it (see [`PeeledConvs`]): its
/// data's outlet and the step, its data and residual yet to be set.
fn conv2d_layer(model: &TypedModel, outlet: OutletId) -> Option<(OutletId, ConvStep)> {
    let node = model.node(outlet.node);
    let forms = [(1, 1), (3, 1), (3, 2)];
    let Some((conv, k, stride)) = forms
        .into_iter()
        .find_map(|(k, s)| Some((plain_conv(node, 2, k, k / 2, s)?, k, s)))
    else {
        return einsum_1x1(model, outlet);
    };
    let (inputs, outputs) = (conv.pool_spec.input_channels, conv.pool_spec.output_channels);
    let [c, h, w] = chw(model, node.inputs[0])?;
    let out = chw(model, outlet)?;
    let (weights, bias) = (const_f32(model, node.inputs[1])?, const_f32(model, node.inputs[2])?);
    if c != inputs || out[0] != outputs || bias.len() != outputs {
        return None;
    }
    Some((
        node.inputs[0],
        ConvStep::new(&weights, bias, (inputs, k, stride), (h, w), out)?,
    ))
}

/// A 1×1 convolution as a decluttered NNEF graph writes it: `unmerge(W·merge(x) + b)`, the
/// merge and unmerge reshapes of the spatial axes (`[1, C, h, w]` ↔ `[1, C, h·w]`), `W`
/// `[1, O, C]` in an `amk,akn->amn` product (through no-op casts), `b` `[1, O, 1]`.
fn einsum_1x1(model: &TypedModel, outlet: OutletId) -> Option<(OutletId, ConvStep)> {
    use tract_nnef::tract_core::ops::{change_axes::AxisOp, einsum::EinSum};
    let spatial = |n: &TypedNode, merge: bool| match n.op_as::<AxisOp>() {
        Some(AxisOp::Reshape(2, from, to)) => (from.len(), to.len()) == if merge { (2, 1) } else { (1, 2) },
        _ => false,
    };
    let [o, h, w] = chw(model, outlet)?;
    let unmerge = model.node(outlet.node);
    if !spatial(unmerge, false) {
        return None;
    }
    let add = model.node(before_casts(model, unmerge.inputs[0]).node);
    if !binary(add, "Add") {
        return None;
    }
    let (product, bias) = [(0, 1), (1, 0)].into_iter().find_map(|(p, b)| {
        let n = model.node(before_casts(model, add.inputs[p]).node);
        let e = n.op_as::<EinSum>()?;
        let bias_shape = model.outlet_fact(add.inputs[b]).ok()?.shape.as_concrete()?.to_vec();
        let plain = channel_product(e) && bias_shape == [1, o, 1];
        plain.then_some((n, const_f32(model, add.inputs[b])?))
    })?;
    let merge = model.node(product.inputs[1].node);
    let weights = const_f32(model, product.inputs[0])?;
    let [c, hh, ww] = chw(model, *merge.inputs.first()?)?;
    if !spatial(merge, true) || (hh, ww) != (h, w) || weights.len() != o * c {
        return None;
    }
    Some((
        merge.inputs[0],
        ConvStep::new(&weights, bias, (c, 1, 1), (h, w), [o, h, w])?,
    ))
}

/// Whether `e` is the float product `amk,akn->amn` a decluttered 1×1 convolution becomes
/// (weights `[1, O, C]` times data `[1, C, n]`).
fn channel_product(e: &tract_nnef::tract_core::ops::einsum::EinSum) -> bool {
    e.q_params.is_none() && e.axes.to_string() == "amk,akn->amn"
}

/// `[C, h, w]` of an f32 `[1, C, h, w]` outlet.
fn chw(model: &TypedModel, outlet: OutletId) -> Option<[usize; 3]> {
    match f32_shape(model, outlet)?[..] {
        [1, c, h, w] => Some([c, h, w]),
        _ => None,
    }
}

/// Whether `node` is the element-wise binary op `name` (`Add`, `Mul`, `Max`) of two inputs.
fn binary(node: &TypedNode, name: &str) -> bool {
    use tract_nnef::tract_core::ops::binary::TypedBinOp;
    node.inputs.len() == 2 && node.op_as::<TypedBinOp>().is_some_and(|b| b.0.name() == name)
}

/// `outlet` past the no-op casts before it.
fn before_casts(model: &TypedModel, mut outlet: OutletId) -> OutletId {
    use tract_nnef::tract_core::ops::cast::Cast;
    loop {
        let n = model.node(outlet.node);
        match (n.op_as::<Cast>(), &n.inputs[..]) {
            (Some(c), [input]) if model.outlet_fact(*input).is_ok_and(|f| f.datum_type == c.to) => outlet = *input,
            _ => return outlet,
        }
    }
}

/// `x`'s argument when `x` is a ReLU (`max(x, 0)` with a constant zero), through no-op casts.
fn relu_of(model: &TypedModel, x: OutletId) -> Option<OutletId> {
    let n = model.node(before_casts(model, x).node);
    if !binary(n, "Max") {
        return None;
    }
    let zero = |o: OutletId| const_f32(model, o).is_some_and(|k| k.iter().all(|&v| v == 0.0));
    match (zero(n.inputs[0]), zero(n.inputs[1])) {
        (false, true) => Some(before_casts(model, n.inputs[0])),
        (true, false) => Some(before_casts(model, n.inputs[1])),
        _ => None,
    }
}

/// One axis op of a chain with its input and output shapes.
type AxisStep = (tract_nnef::tract_core::ops::change_axes::AxisOp, Vec<usize>, Vec<usize>);

/// The start of the chain of axis ops (and no-op casts) that ends at `outlet`, and the ops,
/// last first. `None` without any op or with a symbolic shape.
fn axis_chain(model: &TypedModel, outlet: OutletId) -> Option<(OutletId, Vec<AxisStep>)> {
    use tract_nnef::tract_core::ops::change_axes::AxisOp;
    let (mut at, mut ops) = (before_casts(model, outlet), vec![]);
    loop {
        let n = model.node(at.node);
        let (Some(op), [input]) = (n.op_as::<AxisOp>(), &n.inputs[..]) else {
            break;
        };
        ops.push((op.clone(), f32_shape(model, *input)?, f32_shape(model, at)?));
        at = before_casts(model, *input);
    }
    (!ops.is_empty()).then_some((at, ops))
}

/// The input index an axis-op chain (last op first) reads for output index `out`.
fn source_index(ops: &[AxisStep], out: &[usize]) -> Option<Vec<usize>> {
    use tract_nnef::tract_core::internal::DimLike as _;
    use tract_nnef::tract_core::ops::change_axes::AxisOp;
    let mut idx = out.to_vec();
    for (op, input, output) in ops {
        if idx.len() != output.len() || idx.iter().zip(output).any(|(&i, &n)| i >= n) {
            return None;
        }
        idx = match op {
            AxisOp::Add(ix) => {
                let mut i = idx.clone();
                (*ix < i.len()).then(|| i.remove(*ix))?;
                i
            }
            AxisOp::Rm(ix) => {
                let mut i = idx.clone();
                (*ix <= i.len()).then(|| i.insert(*ix, 0))?;
                i
            }
            AxisOp::Move(from, to) => {
                let mut axes: Vec<usize> = (0..input.len()).collect();
                (*from < axes.len() && *to < axes.len()).then_some(())?;
                let a = axes.remove(*from);
                axes.insert(*to, a);
                let mut i = vec![0; input.len()];
                for (k, &axis) in axes.iter().enumerate() {
                    i[axis] = idx[k];
                }
                i
            }
            AxisOp::Reshape(at, from, to) => {
                let from: Vec<usize> = from.iter().map(|d| d.to_usize().ok()).collect::<Option<_>>()?;
                let to: Vec<usize> = to.iter().map(|d| d.to_usize().ok()).collect::<Option<_>>()?;
                let part = idx.get(*at..*at + to.len())?;
                let linear = part.iter().zip(&to).fold(0, |acc, (&i, &d)| acc * d + i);
                let mut digits = vec![0; from.len()];
                let mut rest = linear;
                for (d, &n) in digits.iter_mut().zip(&from).rev() {
                    (*d, rest) = (rest % n.max(1), rest / n.max(1));
                }
                [&idx[..*at], &digits[..], &idx[*at + to.len()..]].concat()
            }
        };
        if idx.len() != input.len() || idx.iter().zip(input).any(|(&i, &n)| i >= n) {
            return None;
        }
    }
    Some(idx)
}

/// The concrete shape at `outlet` when it holds f32 values.
fn f32_shape(model: &TypedModel, outlet: OutletId) -> Option<Vec<usize>> {
    let fact = model.outlet_fact(outlet).ok()?;
    (fact.datum_type == f32::datum_type()).then(|| fact.shape.as_concrete().map(<[usize]>::to_vec))?
}

/// `outlet` and the outputs of the casts to its own type (no-ops NNEF graphs have) after it.
fn same_values(model: &TypedModel, outlet: OutletId) -> Vec<OutletId> {
    use tract_nnef::tract_core::ops::cast::Cast;
    let mut all = vec![outlet];
    let mut i = 0;
    while let Some(&o) = all.get(i) {
        let dt = model.outlet_fact(o).map(|f| f.datum_type).ok();
        for inlet in model.outlet_successors(o) {
            let n = model.node(inlet.node);
            if n.op_as::<Cast>().is_some_and(|c| Some(c.to) == dt) {
                all.push(OutletId::new(n.id, 0));
            }
        }
        i += 1;
    }
    all
}

/// The outputs of the products `V ⊙ W` of the volume and the filter (through no-op casts).
fn filtered(model: &TypedModel, volume: OutletId, filter: OutletId) -> Vec<OutletId> {
    let (vs, fs) = (same_values(model, volume), same_values(model, filter));
    let mut out = vec![];
    for &v in &vs {
        for inlet in model.outlet_successors(v) {
            let n = model.node(inlet.node);
            let pair = matches!(n.inputs[..], [a, b] if (a == v && fs.contains(&b)) || (b == v && fs.contains(&a)));
            if pair && binary(n, "Mul") {
                out.extend(same_values(model, OutletId::new(n.id, 0)));
            }
        }
    }
    out
}

/// `node`'s convolution when it is a plain float `dims`-D one `dv-core` can run: NCHW, a
/// `k×…×k` kernel (OIHW), `pad` zeros on every side, `stride` on every axis, dilation and
/// groups 1, and its data, weights and bias as its three inputs.
fn plain_conv(
    node: &TypedNode,
    dims: usize,
    k: usize,
    pad: usize,
    stride: usize,
) -> Option<&tract_nnef::tract_core::ops::cnn::Conv> {
    use tract_nnef::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec};
    use tract_nnef::tract_core::ops::nn::DataFormat;
    let conv = node.op_as::<Conv>()?;
    let spec = &conv.pool_spec;
    let all = |v: &Option<TVec<usize>>, n: usize| v.as_ref().map_or(n == 1, |v| v.iter().all(|&d| d == n));
    let padding = match &spec.padding {
        PaddingSpec::Valid => pad == 0,
        PaddingSpec::Explicit(a, b) => a.iter().chain(b.iter()).all(|&p| p == pad),
        _ => false,
    };
    let plain = spec.data_format == DataFormat::NCHW
        && spec.kernel_shape.len() == dims
        && spec.kernel_shape.iter().all(|&d| d == k)
        && padding
        && all(&spec.strides, stride)
        && all(&spec.dilations, 1)
        && conv.group == 1
        && conv.q_params.is_none()
        && conv.kernel_fmt == KernelFormat::OIHW
        && node.inputs.len() == 3;
    plain.then_some(conv)
}

/// The constant at `outlet` as f32 values: a constant, or (in an f16 plan) a constant behind
/// casts (f32 → f16 → f32), the casts applied to it in order so the values are rounded as
/// tract would round them.
fn const_f32(model: &TypedModel, mut outlet: OutletId) -> Option<Vec<f32>> {
    use tract_nnef::tract_core::ops::cast::Cast;
    let mut casts = vec![];
    let mut k = loop {
        if let Some(k) = model.outlet_fact(outlet).ok()?.konst.clone() {
            break k.into_tensor();
        }
        let n = model.node(outlet.node);
        casts.push(n.op_as::<Cast>()?.to);
        let [input] = n.inputs[..] else { return None };
        outlet = input;
    };
    for dt in casts.into_iter().rev() {
        k = k.cast_to_dt(dt).ok()?.into_owned();
    }
    let k = k.cast_to::<f32>().ok()?;
    Some(k.try_as_plain_ram().ok()?.as_slice::<f32>().ok()?.to_vec())
}

/// A planned graph: tract's plan and the layers taken out of it for `dv-core`.
pub(crate) struct Planned {
    /// The plan.
    pub(crate) plan: Plan,
    /// The trailing one-channel convolution, when peeled.
    pub(crate) head: Option<PeeledHead>,
    /// What feeds each plan input, in order (the graph's inputs, less those whose every use
    /// was peeled, then the peeled layers' outputs).
    pub(crate) feeds: Vec<Feed>,
    /// The top between the plan's output and the head, when peeled (then `head` is too).
    pub(crate) tail: Option<PeeledTail>,
    /// The trailing 2-D convolutions, when peeled (the whole reference encoder).
    pub(crate) convs: Option<PeeledConvs>,
}

/// Keeps tract off its Intel AMX int8 matrix kernel (`avx512amx_mmm_i32_16x16`) on CPUs that
/// have AMX: in tract-linalg 0.23.10 it faults now and then on a `tileloaddt1` of the packed
/// right-hand operand (`dv-tract`'s `tests/head.rs`, int8 plan next to an f32 one: SIGSEGV in
/// about 1 run in 40 on this project's Sapphire Rapids build machine, gdb backtrace in the
/// tract kernel). Without it tract uses its AVX-512 VNNI int8 kernels, exact integer sums as
/// well, so the same results. Set as a process-wide tract config value, below the
/// environment: `TRACT_CPU_ISA` set by the user wins. It takes effect only if no tract kernel
/// was chosen in this process before (tract probes the instruction set once). x86-64 only:
/// tract panics on a feature token of another architecture.
fn avoid_amx_int8() {
    #[cfg(target_arch = "x86_64")]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // Fails only when another config already set a different value: that one is kept.
            let _ = tract_nnef::tract_core::knobs::set_config_global("TRACT_CPU_ISA", "-amx-int8");
        });
    }
}

/// A parsed graph with its interface checked against `model.toml`.
pub(crate) struct Graph {
    pub(crate) file: String,
    source: Source,
}

/// How a graph's inputs scale with the padded size: `(channels, levels, divisor)` per input,
/// where the spatial axes are `rows / divisor` and `cols / divisor`; `levels == 0` for 4-D.
pub(crate) type InputShapes = [(usize, usize, usize)];

#[cfg(feature = "onnx")]
fn input_dims(shapes: &InputShapes, rows: TDim, cols: TDim, multiple: usize) -> Vec<Vec<TDim>> {
    shapes
        .iter()
        .map(|&(c, l, div)| {
            let k = (multiple / div) as i64;
            let mut d = vec![1.to_dim(), c.to_dim()];
            if l > 0 {
                d.push(l.to_dim());
            }
            d.push(rows.clone() * k);
            d.push(cols.clone() * k);
            d
        })
        .collect()
}

fn names<F, O>(model: &Graph_<F, O>, outlets: &[OutletId], labels: bool) -> Vec<String>
where
    F: Fact + Clone + 'static,
    O: fmt::Debug + fmt::Display + AsRef<dyn Op> + AsMut<dyn Op> + Clone + 'static,
{
    outlets
        .iter()
        .map(|o| {
            labels
                .then(|| model.outlet_label(*o).map(str::to_string))
                .flatten()
                .unwrap_or_else(|| model.node(o.node).name.clone())
        })
        .collect()
}

fn check_names(file: &str, what: &str, got: Vec<String>, want: &[String]) -> Result<()> {
    if got != want {
        return Err(Error::Interface {
            file: file.into(),
            message: format!("{what} are {got:?}, model.toml says {want:?}"),
        });
    }
    Ok(())
}

impl Graph {
    /// Parses `file` (the spec's file, or its int8 variant; for NNEF bundles, one file per
    /// size in `sizes`) and checks its input/output names.
    pub(crate) fn parse(bundle: &Bundle, spec: &GraphSpec, file: &str) -> Result<Graph> {
        avoid_amx_int8();
        let sizes = &bundle.manifest().sizes;
        let source = if file.ends_with(NNEF_EXT) {
            if sizes.is_empty() {
                return Err(Error::Manifest(format!(
                    "`{file}` is NNEF but model.toml lists no `sizes`"
                )));
            }
            let mut by_size = HashMap::new();
            for &[w, h] in sizes {
                let f = sized_file(file, w, h);
                let err = |e| graph_err(&f, e);
                let model = tract_nnef::nnef()
                    .model_for_read(&mut std::io::Cursor::new(bundle.file(&f)?))
                    .map_err(err)?;
                check_names(
                    &f,
                    "inputs",
                    names(&model, model.input_outlets().map_err(err)?, false),
                    &spec.inputs,
                )?;
                check_names(
                    &f,
                    "outputs",
                    names(&model, model.output_outlets().map_err(err)?, true),
                    &spec.outputs,
                )?;
                by_size.insert((w, h), model);
            }
            Source::Nnef(by_size)
        } else {
            Self::parse_onnx(file, bundle.file(file)?, spec)?
        };
        Ok(Graph {
            file: file.to_string(),
            source,
        })
    }

    #[cfg(feature = "onnx")]
    fn parse_onnx(file: &str, bytes: &[u8], spec: &GraphSpec) -> Result<Source> {
        use tract_onnx::prelude::Framework as _;
        let err = |e| graph_err(file, e);
        let model = tract_onnx::onnx()
            .with_ignore_output_shapes(true)
            .with_ignore_value_info(true)
            .model_for_read(&mut std::io::Cursor::new(bytes))
            .map_err(err)?;
        check_names(
            file,
            "inputs",
            names(&model, model.input_outlets().map_err(err)?, false),
            &spec.inputs,
        )?;
        check_names(
            file,
            "outputs",
            names(&model, model.output_outlets().map_err(err)?, true),
            &spec.outputs,
        )?;
        Ok(Source::Onnx(model))
    }

    #[cfg(not(feature = "onnx"))]
    fn parse_onnx(file: &str, _bytes: &[u8], _spec: &GraphSpec) -> Result<Source> {
        Err(Error::Interface {
            file: file.into(),
            message: "this build reads NNEF bundles only (convert with `dv model convert`)".into(),
        })
    }

    /// Plans the graph for a padded `rows × cols` frame; with `peel`, the layers
    /// [`PeeledHead::peel`], [`PeeledInput::peel`], [`PeeledTail::peel`] and
    /// [`PeeledConvs::peel`] recognise are returned for `dv-core` to run instead.
    pub(crate) fn plan(
        &self,
        shapes: &InputShapes,
        (rows, cols): (usize, usize),
        multiple: usize,
        precision: Precision,
        peel: bool,
    ) -> Result<Planned> {
        let err = |e| graph_err(&self.file, e);
        #[cfg(not(feature = "onnx"))]
        let _ = (shapes, multiple); // only ONNX graphs are typed per size here
        let typed = match &self.source {
            #[cfg(feature = "onnx")]
            Source::Onnx(_) => self.typed_onnx(shapes, (rows, cols), multiple)?,
            Source::Nnef(by_size) => match by_size.get(&(cols, rows)) {
                Some(m) => m.clone(),
                None => {
                    let mut have: Vec<String> = by_size.keys().map(|(w, h)| format!("{w}x{h}")).collect();
                    have.sort();
                    return Err(Error::Input(format!(
                        "this NNEF bundle has graphs for padded sizes {} only, not {cols}x{rows} \
                         (convert one with `dv model convert --size {cols}x{rows}`)",
                        have.join(", ")
                    )));
                }
            },
        };
        let mut typed = if precision == Precision::F16 {
            let filter = tract_nnef::tract_core::transform::NodeFilter {
                include: None,
                exclude: Some(vec!["/head".into()]),
            };
            tract_nnef::tract_core::transform::build_float_translator(f32::datum_type(), f16::datum_type(), filter)
                .transform_into(typed)
                .map_err(err)?
        } else {
            typed
        };
        let head = if peel { PeeledHead::peel(&mut typed) } else { None };
        if let Some(h) = &head {
            h.head()
                .map_err(|e| graph_err(&self.file, format!("its last convolution: {e}")))?;
        }
        let mut feeds = if peel {
            PeeledInput::peel(&mut typed).map_err(err)?
        } else {
            Feed::inputs(&typed)
        };
        let tail = if head.is_some() {
            PeeledTail::peel(&mut typed, &feeds)
        } else {
            None
        };
        let convs = if peel { PeeledConvs::peel(&mut typed) } else { None };
        drop_unused_inputs(&mut typed, &mut feeds).map_err(err)?;
        for feed in &feeds {
            if let Feed::Layer(p) = feed {
                p.check()
                    .map_err(|e| graph_err(&self.file, format!("a convolution of its volume: {e}")))?;
            }
        }
        let plan = typed.into_optimized().and_then(runnable).map_err(err)?;
        Ok(Planned {
            plan,
            head,
            feeds,
            tail,
            convs,
        })
    }

    /// The ONNX graph typed for a padded `rows × cols` frame.
    #[cfg(feature = "onnx")]
    fn typed_onnx(&self, shapes: &InputShapes, (rows, cols): (usize, usize), multiple: usize) -> Result<TypedModel> {
        use tract_onnx::prelude::InferenceModelExt as _;
        let err = |e| graph_err(&self.file, e);
        let Source::Onnx(m) = &self.source else {
            return Err(Error::Input(format!("`{}` is already NNEF", self.file)));
        };
        let mut m = m.clone();
        let dims = input_dims(shapes, (rows / multiple).to_dim(), (cols / multiple).to_dim(), multiple);
        for (i, d) in dims.into_iter().enumerate() {
            m.set_input_fact(i, f32::fact(d).into()).map_err(err)?;
        }
        m.into_typed().map_err(err)
    }

    /// The graph as NNEF (`.nnef.tgz`, deterministic bytes) for one padded `rows × cols` size.
    #[cfg(feature = "onnx")]
    pub(crate) fn to_nnef(&self, shapes: &InputShapes, size: (usize, usize), multiple: usize) -> Result<Vec<u8>> {
        let err = |e| graph_err(&self.file, e);
        let typed = self
            .typed_onnx(shapes, size, multiple)?
            .into_decluttered()
            .map_err(err)?;
        let gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        let gz = tract_nnef::nnef()
            .write_to_tar_with_config(&typed, gz, false, true)
            .map_err(err)?;
        gz.finish().map_err(|e| graph_err(&self.file, e))
    }
}

/// The plan of an optimised model in whichever of tract's two evaluation orders keeps fewer
/// tensor bytes alive at once. tract's default order minimises the number of live tensors, not
/// their bytes: on the reference aggregator at 640×480 it packs the 59 MB input of the 1×1
/// skip conv while the 63 MB padded copy for the strided conv is alive, and keeps the packed
/// copy until the graph's end; the plain topological order peaks 32 MB lower (`memprofile`).
fn runnable(model: TypedModel) -> TractResult<Plan> {
    use tract_nnef::tract_core::{plan::SimplePlan, runtime::RunOptions};
    let model = Arc::new(model);
    let tensors = SimplePlan::new_with_options(model.clone(), &RunOptions::default())?;
    let plain = RunOptions {
        skip_order_opt_ram: true,
        ..RunOptions::default()
    };
    let topological = SimplePlan::new_with_options(model, &plain)?;
    Ok(if live_bytes_peak(&topological) < live_bytes_peak(&tensors) {
        topological
    } else {
        tensors
    })
}

/// The most bytes of node outputs alive at once when `plan` runs, in the order it runs them:
/// an output lives from its node's step to its last consumer's (the graph's outputs to the
/// end). Packed matrix operands count their packed size. Views allocate nothing and keep their
/// input alive as long as themselves: a lazy im2col (its fact reports the im2col matrix's
/// size, which is never built) and a reshape (`IntoShape`) that is its input's last consumer
/// (it takes the input's buffer over; otherwise it copies). Outputs of unknown size count 0.
fn live_bytes_peak(plan: &Plan) -> usize {
    use tract_nnef::tract_core::internal::DimLike as _;
    use tract_nnef::tract_core::ops::{change_axes::IntoShape, matmul::pack::OptMatMulPack};
    let model = plan.model();
    let order = plan.order_without_consts();
    let mut last = vec![None; model.nodes().len()];
    for (i, &n) in order.iter().enumerate() {
        last[n] = Some(i);
        for input in &model.node(n).inputs {
            last[input.node] = last[input.node].max(Some(i));
        }
    }
    for o in model.output_outlets().into_iter().flatten() {
        last[o.node] = Some(order.len());
    }
    let mut view_of = vec![None; model.nodes().len()];
    for (i, &n) in order.iter().enumerate() {
        let node = model.node(n);
        if let [input] = node.inputs[..] {
            let reshape = node.op_is::<IntoShape>() && last[input.node] == Some(i);
            if reshape || node.op().name() == "LazyIm2col" {
                view_of[n] = Some(input.node);
            }
        }
    }
    // A view keeps its input alive: extend lifetimes, latest views first, so chains carry over.
    for &n in order.iter().rev() {
        if let Some(input) = view_of[n] {
            last[input] = last[input].max(last[n]);
        }
    }
    let bytes = |n: usize| -> usize {
        let node = model.node(n);
        if view_of[n].is_some() {
            return 0;
        }
        let packed = node.op_is::<OptMatMulPack>();
        node.outputs
            .iter()
            .filter_map(|o| {
                let f = &o.fact;
                let size = if packed {
                    f.mem_size()
                } else {
                    f.shape.volume() * f.datum_type.size_of()
                };
                size.to_usize().ok()
            })
            .sum()
    };
    let mut frees = vec![Vec::new(); order.len() + 1];
    for &n in order {
        if let Some(l) = last[n] {
            frees[l].push(n);
        }
    }
    let (mut alive, mut peak) = (0usize, 0usize);
    for (i, &n) in order.iter().enumerate() {
        alive += bytes(n);
        peak = peak.max(alive);
        alive -= frees[i].iter().map(|&m| bytes(m)).sum::<usize>();
    }
    peak
}

/// Runs a plan on `executor`'s threads (`None`: the calling thread only).
pub(crate) fn run(
    plan: &Plan,
    file: &str,
    executor: &Option<tract_linalg::multithread::Executor>,
    inputs: TVec<TValue>,
    trim_heap: bool,
) -> Result<TVec<TValue>> {
    if trim_heap {
        // The previous run's freed tensors lie in holes glibc keeps resident; the next run's
        // peak would stack on them (`Options::lean_heap`).
        crate::alloc::trim_heap();
    }
    let go = || plan.run(inputs).map_err(|e| graph_err(file, e));
    let out = match executor {
        Some(ex) => tract_linalg::multithread::multithread_tract_scope(ex.clone(), go),
        None => go(),
    };
    clear_upper_vector_state();
    out
}

/// tract's x86 kernels (AVX2 / AVX-512 assembly) return with the upper halves of the vector
/// registers dirty. Until a `vzeroupper`, every SSE instruction of the code that follows — our
/// volume construction, filter and regression, compiled for baseline x86-64 — carries a false
/// dependency on them: measured 24x slower volume construction after a graph run (380 ms →
/// 16 ms at 320x240, `dv bench`). Clearing the state after each graph run fixes that.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
fn clear_upper_vector_state() {
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX (checked above), and vzeroupper only zeroes bits 128 and up of
        // the vector registers, which hold no live value here: code built for the SSE baseline
        // never reads them.
        unsafe { core::arch::x86_64::_mm256_zeroupper() };
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn clear_upper_vector_state() {}

/// Copies a graph output into `out` as f32 (casting f16 outputs), checking its shape.
pub(crate) fn output_into(file: &str, v: &TValue, want: &[usize], out: &mut Vec<f32>) -> Result<()> {
    if v.shape() != want {
        return Err(Error::Interface {
            file: file.into(),
            message: format!("output shape {:?}, expected {want:?}", v.shape()),
        });
    }
    let t = v.cast_to::<f32>().map_err(|e| graph_err(file, e))?;
    let view = t.to_plain_array_view::<f32>().map_err(|e| graph_err(file, e))?;
    out.clear();
    out.extend(view.iter().copied());
    Ok(())
}

/// A graph output as an f32 slice, checking its type and shape.
pub(crate) fn output_f32<'v>(file: &str, v: &'v TValue, want: &[usize]) -> Result<&'v [f32]> {
    if v.shape() != want || v.datum_type() != f32::datum_type() {
        return Err(Error::Interface {
            file: file.into(),
            message: format!("output {:?} {:?}, expected f32 {want:?}", v.datum_type(), v.shape()),
        });
    }
    v.try_as_plain_ram()
        .and_then(|p| p.as_slice::<f32>())
        .map_err(|e| graph_err(file, e))
}

/// A tensor of `shape` from `data`, cast to the datum type the plan's input `i` expects (f32 or
/// f16): the stored f16 volume goes to an f16 plan without conversion.
pub(crate) fn input<T: Datum + Copy>(plan: &Plan, i: usize, shape: &[usize], data: &[T]) -> Result<Tensor> {
    let t = Tensor::from_shape(shape, data).map_err(|e| Error::Input(format!("tensor {shape:?}: {e}")))?;
    let dt = plan
        .model()
        .input_fact(i)
        .map(|f| f.datum_type)
        .unwrap_or(T::datum_type());
    if dt == T::datum_type() {
        return Ok(t);
    }
    t.cast_to_dt(dt)
        .map(|c| c.into_owned())
        .map_err(|e| Error::Input(format!("tensor {shape:?} to {dt:?}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::input_shapes;

    /// The shipped bundle in `models/<dir>`.
    fn shipped(dir: &str) -> Bundle {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../models")
            .join(dir);
        Bundle::load(path).expect("bundle")
    }

    /// The shipped aggregators planned at a padded 320×128 (a size the NNEF bundle holds).
    fn planned(dir: &str, peel: bool) -> Vec<Planned> {
        let bundle = shipped(dir);
        let m = bundle.manifest().clone();
        let [_, vol, filt] = input_shapes(m.channels);
        [
            (&m.graphs.base_aggregator, &[vol][..]),
            (&m.graphs.aggregator, &[vol, filt][..]),
        ]
        .into_iter()
        .map(|(spec, shapes)| {
            let g = Graph::parse(&bundle, spec, &spec.file).expect("graph");
            let p = g
                .plan(shapes, (128, 320), m.pad_multiple, Precision::F32, peel)
                .expect("plan");
            assert_eq!(p.plan.model().inputs.len(), p.feeds.len(), "{}", spec.file);
            p
        })
        .collect()
    }

    #[test]
    fn peeled_plans_take_no_volume_and_end_before_the_phase_convs_onnx_and_nnef() {
        for dir in ["bundle", "bundle-nnef"] {
            for (p, filtered) in planned(dir, true).into_iter().zip([false, true]) {
                // Only the strided convs' outputs feed the plan; the skip conv runs in the top.
                let [Feed::Layer(down), Feed::Layer(down2)] = &p.feeds[..] else {
                    panic!("{dir}: {} feeds", p.feeds.len())
                };
                // `down2` and `mid2` come from the first chain's output, which the plan
                // still reads (`up2`'s residual add), so it stays plan input 0.
                assert_eq!(
                    (down.source, down2.source, down2.layer, down2.filtered),
                    (None, Some(0), FirstLayer::Down, false),
                    "{dir}"
                );
                assert_eq!(down2.shape, [1, 32, 12, 8, 20], "{dir}");
                let relus: Vec<bool> = down2.then.iter().map(|s| s.relu).collect();
                assert_eq!(
                    (down2.relu, &relus[..], down2.then[0].bias.len()),
                    (true, &[true][..], 32)
                );
                assert_eq!(
                    (down.layer, down.filtered, down.bias.len()),
                    (FirstLayer::Down, filtered, 16)
                );
                assert_eq!(down.shape, [1, 16, 24, 16, 40], "{dir}");
                // The stride-1 conv behind it (its ReLU's only use) comes with it, ReLUs fused.
                let relus: Vec<bool> = down.then.iter().map(|s| s.relu).collect();
                assert_eq!((down.relu, &relus[..]), (true, &[true][..]), "{dir}");
                assert_eq!(down.then[0].bias.len(), 16, "{dir}");
                let tail = p.tail.as_ref().expect("top peeled");
                assert_eq!((tail.skip.layer, tail.skip.filtered), (FirstLayer::Pointwise, filtered));
                assert_eq!(tail.phases, [1, 64, 24, 16, 40], "{dir}");
                // `mid3` and `up1`'s phase conv come off too: the plan ends at their input
                // (`up2`'s `relu(add)`), in ONNX (an explicit pad) and NNEF (the conv's own).
                let pc = tail.phase_convs.as_ref().expect("phase convs peeled");
                assert_eq!(
                    (pc.input.as_slice(), pc.mid.bias.len(), pc.bias.len()),
                    (&[1, 16, 24, 16, 40][..], 16, 64)
                );
                assert_eq!(
                    p.plan.model().output_fact(0).unwrap().shape.as_concrete(),
                    Some(&pc.input[..])
                );
                assert!(p.head.is_some());
            }
            let kept = planned(dir, false);
            assert!(matches!(kept[0].feeds[..], [Feed::Input(0)]), "{dir}");
            assert!(matches!(kept[1].feeds[..], [Feed::Input(0), Feed::Input(1)]), "{dir}");
            assert!(kept.iter().all(|p| p.head.is_none() && p.tail.is_none()));
        }
    }

    #[test]
    fn encoders_are_peeled_whole_onnx_and_nnef() {
        for dir in ["bundle", "bundle-nnef"] {
            let bundle = shipped(dir);
            let m = bundle.manifest().clone();
            let [img, _, _] = input_shapes(m.channels);
            let spec = &m.graphs.encoder;
            let g = Graph::parse(&bundle, spec, &spec.file).expect("graph");
            let p = g
                .plan(&[img, img], (128, 320), m.pad_multiple, Precision::F32, true)
                .expect("plan");
            let convs = p.convs.expect("the encoder peeled");
            // Per image: the two stride-2 stem convs, two residual blocks (two 3×3 each) and
            // the two 1×1 heads.
            let forms: Vec<(usize, usize)> = convs.steps.iter().map(|s| (s.k, s.stride)).collect();
            let count = |f: (usize, usize)| forms.iter().filter(|&&g| g == f).count();
            assert_eq!(
                (count((3, 2)), count((3, 1)), count((1, 1))),
                (4, 8, 4),
                "{dir}: {forms:?}"
            );
            let residual_relus = convs.steps.iter().filter(|s| s.residual.is_some() && s.relu).count();
            assert_eq!(residual_relus, 4, "{dir}");
            // Nothing is left in the plan: its outputs are the two images.
            assert_eq!(convs.plan_dims, [[3, 128, 320]; 2], "{dir}");
            assert_eq!(p.plan.model().outputs, p.plan.model().inputs, "{dir}");
            assert!(convs.outputs.iter().all(|v| matches!(v, Value::Step(_))));
            let kept = g
                .plan(&[img, img], (128, 320), m.pad_multiple, Precision::F32, false)
                .expect("plan");
            assert!(kept.convs.is_none() && kept.plan.model().outputs.len() == 4);
        }
    }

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
        let tail = PeeledTail::peel(&mut m, &feeds).expect("interleave recognised");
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
            assert!(PeeledTail::peel(&mut m, &feeds).is_none(), "{moves:?}");
            assert_eq!(m.outputs, before);
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn graphs_keep_tract_off_amx_int8() {
        use tract_linalg::isa::{native, Isa};
        use tract_nnef::tract_core::knobs::set_config_global;
        planned("bundle", true);
        // The knob is installed on every x86-64 CPU, AMX or not: a config that asks for the
        // AMX kernel now conflicts with it, and the same value is accepted again.
        assert!(set_config_global("TRACT_CPU_ISA", "+amx-int8").is_err());
        assert!(set_config_global("TRACT_CPU_ISA", "-amx-int8").is_ok());
        assert!(!native().has(Isa::X86_64AmxInt8), "{:?}", native());
    }

    #[test]
    fn axis_chains_map_indices_like_the_tensors() {
        use tract_nnef::tract_core::ops::change_axes::AxisOp;
        // [2,3] → Move(0,1) → [3,2]: out[i][j] = in[j][i].
        let ops: Vec<AxisStep> = vec![(AxisOp::Move(0, 1), vec![2, 3], vec![3, 2])];
        assert_eq!(source_index(&ops, &[2, 1]), Some(vec![1, 2]));
        // [6] reshaped to [2,3] (last op first): out[1][2] = in[5].
        let ops: Vec<AxisStep> = vec![(
            AxisOp::Reshape(0, tvec![6.to_dim()], tvec![2.to_dim(), 3.to_dim()]),
            vec![6],
            vec![2, 3],
        )];
        assert_eq!(source_index(&ops, &[1, 2]), Some(vec![5]));
        assert_eq!(source_index(&ops, &[2, 0]), None, "out of range");
        let ops: Vec<AxisStep> = vec![
            (AxisOp::Add(1), vec![4], vec![4, 1]),
            (AxisOp::Rm(0), vec![1, 4], vec![4]),
        ];
        assert_eq!(source_index(&ops, &[3, 0]), Some(vec![0, 3]));
    }
}
