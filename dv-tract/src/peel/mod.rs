//! Layer patterns taken out of tract's plans at planning time to run in `dv-kernels`
//! (DESIGN.md §2): one file per pattern, each with the match that finds it and rewires the
//! graph, and the code that runs it.

mod encoder;
mod head;
mod input;
mod top;

pub(crate) use encoder::*;
pub(crate) use head::*;
pub(crate) use input::*;
pub(crate) use top::*;

use std::collections::HashMap;
use tract_nnef::prelude::*;

/// A layer pattern that planning takes out of a tract graph for `dv-kernels` to run; the
/// type holds what running it needs (the weights, packed, and the shapes).
pub(crate) trait Peel: Sized {
    /// What finding it needs besides the graph: what an earlier peel found, or `()`.
    type Given<'a>;
    /// Finds the pattern in `model` and rewires the graph around it (the plan then ends, or
    /// starts, where the pattern did); `None`, the graph unchanged, where it is not there.
    fn peel(model: &mut TypedModel, given: Self::Given<'_>) -> Option<Self>;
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

#[cfg(test)]
mod tests {
    use super::*;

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
