//! The encoder's 2-D convolutions (residual blocks, 1×1 heads), taken out of its plan to run in
//! `dv_kernels::conv2d` and `dv_kernels::winograd`.

use super::*;
use crate::bands::*;
use crate::error::{Error, Result};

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

impl Peel for PeeledConvs {
    type Given<'a> = ();

    /// Replaces `model`'s outputs by the data of the trailing layers described above, walking
    /// back from each output; `None` (model unchanged) when no output ends in one.
    fn peel(model: &mut TypedModel, (): ()) -> Option<PeeledConvs> {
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

/// Runs the peeled encoder convolutions on the plan's outputs; returns every step's output,
/// those no later step or graph output reads freed as soon as their last reader is done
/// (`None`). Steps that share no output (the left and the right image's) run on threads of
/// their own when there are several threads; each step runs in bands of output channels
/// over its group's threads. Either way the same bits. A step that reads another step's
/// output before it exists (not the case for a peeled graph) is an error.
pub(crate) fn run_convs(convs: &PeeledConvs, plan_out: &[&[f32]], threads: usize) -> Result<Vec<Option<Vec<f32>>>> {
    let steps = &convs.steps;
    // Independent groups: union of every step with the steps it reads.
    let mut group: Vec<usize> = (0..steps.len()).collect();
    fn root(group: &mut [usize], mut i: usize) -> usize {
        while group[i] != i {
            group[i] = group[group[i]];
            i = group[i];
        }
        i
    }
    for (i, s) in steps.iter().enumerate() {
        for v in std::iter::once(s.input).chain(s.residual) {
            match v {
                Value::Step(j) if j < steps.len() => {
                    let (a, b) = (root(&mut group, i), root(&mut group, j));
                    group[a.max(b)] = a.min(b);
                }
                _ => {}
            }
        }
    }
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut roots: Vec<usize> = Vec::new();
    for i in 0..steps.len() {
        let r = root(&mut group, i);
        match roots.iter().position(|&x| x == r) {
            Some(g) => groups[g].push(i),
            None => {
                roots.push(r);
                groups.push(vec![i]);
            }
        }
    }
    if threads < 2 || groups.len() < 2 {
        let all: Vec<usize> = (0..steps.len()).collect();
        return run_steps(convs, plan_out, &all, threads, Vec::new());
    }
    // Groups dealt to the threads in turn; the rest of the threads split each step.
    let lanes = threads.min(groups.len());
    let mut dealt: Vec<Vec<usize>> = vec![Vec::new(); lanes];
    for (g, members) in groups.into_iter().enumerate() {
        dealt[g % lanes].extend(members);
    }
    let per = threads / lanes;
    let results: Vec<Result<Vec<Option<Vec<f32>>>>> = std::thread::scope(|scope| {
        let jobs: Vec<_> = (dealt.iter_mut())
            .map(|which| {
                which.sort_unstable();
                let which = &*which;
                // Each group's buffers come from this thread: a band thread's own glibc arena
                // would keep them resident after the frame (peak RSS 150 instead of 144 MB).
                let pool = buffer_sizes(convs, which).into_iter().map(Vec::with_capacity).collect();
                scope.spawn(move || run_steps(convs, plan_out, which, per, pool))
            })
            .collect();
        jobs.into_iter()
            .map(|j| j.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    let mut values: Vec<Option<Vec<f32>>> = vec![None; steps.len()];
    for part in results {
        for (v, got) in values.iter_mut().zip(part?) {
            if got.is_some() {
                *v = got;
            }
        }
    }
    Ok(values)
}

/// Each step of `which`'s last reader among `which` (`usize::MAX`: none), and whether a graph
/// output is its value.
fn lifetimes(convs: &PeeledConvs, which: &[usize]) -> (Vec<usize>, Vec<bool>) {
    let steps = &convs.steps;
    let mut last = vec![usize::MAX; steps.len()];
    for &i in which {
        let s = &steps[i];
        for v in std::iter::once(s.input).chain(s.residual) {
            if let Value::Step(j) = v {
                if let Some(l) = last.get_mut(j) {
                    *l = i;
                }
            }
        }
    }
    let kept = (0..steps.len())
        .map(|j| convs.outputs.contains(&Value::Step(j)))
        .collect();
    (last, kept)
}

/// The smallest of `spare` that holds `need` f32s, taken out.
fn best_fit<T>(spare: &mut Vec<T>, need: usize, cap: impl Fn(&T) -> usize) -> Option<T> {
    let at = (0..spare.len())
        .filter(|&k| cap(&spare[k]) >= need)
        .min_by_key(|&k| cap(&spare[k]))?;
    Some(spare.swap_remove(at))
}

/// The output buffers [`run_steps`] allocates for `which` when it starts with none: the same
/// walk, on sizes.
fn buffer_sizes(convs: &PeeledConvs, which: &[usize]) -> Vec<usize> {
    let (last, kept) = lifetimes(convs, which);
    let (mut spare, mut live, mut fresh) = (Vec::new(), vec![None; convs.steps.len()], Vec::new());
    for (n, &i) in which.iter().enumerate() {
        let need = convs.steps[i].dims.iter().product::<usize>();
        live[i] = Some(best_fit(&mut spare, need, |&c| c).unwrap_or_else(|| {
            fresh.push(need);
            need
        }));
        for &j in &which[..n] {
            if last[j] == i && !kept[j] {
                spare.extend(live[j].take());
            }
        }
    }
    fresh
}

/// [`run_convs`] for the steps `which` (in order), each in bands of output channels (one per
/// thread), output buffers taken from `spare` first; the returned outputs are indexed by
/// step, `None` outside `which` and where freed.
fn run_steps(
    convs: &PeeledConvs,
    plan_out: &[&[f32]],
    which: &[usize],
    threads: usize,
    mut spare: Vec<Vec<f32>>,
) -> Result<Vec<Option<Vec<f32>>>> {
    let steps = &convs.steps;
    let (last, kept) = lifetimes(convs, which);
    let mut values: Vec<Option<Vec<f32>>> = vec![None; steps.len()];
    for (n, &i) in which.iter().enumerate() {
        let s = &steps[i];
        let conv = s.kernel()?;
        let [o, ho, wo] = s.dims;
        let (h, w) = s.input_hw;
        let get = |v: Value| match v {
            Value::Plan(j) => plan_out.get(j).copied(),
            Value::Step(j) => values.get(j).and_then(|v| v.as_deref()),
        };
        let missing = || Error::Input(format!("peeled convolution {i} reads a value not computed yet"));
        let x = get(s.input).ok_or_else(missing)?;
        let residual = match s.residual {
            Some(r) => Some(get(r).ok_or_else(missing)?),
            None => None,
        };
        // A freed output's buffer when one is large enough: fresh pages cost a fault each.
        // Its old values need no zeroing: `Conv2d::run` writes every output.
        let mut y = best_fit(&mut spare, o * ho * wo, Vec::capacity).unwrap_or_default();
        y.truncate(o * ho * wo);
        y.resize(o * ho * wo, 0.0);
        in_bands(threads, &mut y, ho * wo, conv.scratch_len(w), |range, band, scratch| {
            conv.run(x, (h, w), residual, s.relu, range, band, scratch)
        })?;
        values[i] = Some(y);
        for &j in &which[..n] {
            if last[j] == i && !kept[j] {
                spare.extend(values[j].take());
            }
        }
    }
    Ok(values)
}
