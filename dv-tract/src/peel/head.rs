//! The aggregators' last layer, a one-output-channel 3×3×3 convolution, taken off the end of
//! a plan to run in `dv_kernels::cost_head`.

use super::*;
use crate::bands::in_bands;
use crate::error::Result;
use crate::run;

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
}

impl Peel for PeeledHead {
    type Given<'a> = ();

    /// Makes the input of `model`'s only output a trailing convolution `dv_kernels::cost_head` computes
    /// (f32, one output channel, 3×3×3, stride and dilation 1, padding 1, one group, constant
    /// weights and bias, batch 1; possibly followed by a cast) the model's output instead, and
    /// returns that convolution's weights. Any other graph is left as it is (`None`).
    fn peel(model: &mut TypedModel, (): ()) -> Option<PeeledHead> {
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

impl PeeledHead {
    /// The cost levels (`cost`: `[L][h][w]`, `dims`) from the graph's output `x`, the head's
    /// input features, in bands of levels, one per thread (bit-identical to one band).
    pub(crate) fn run(
        &self,
        file: &str,
        x: &TValue,
        dims: (usize, usize, usize),
        cost: &mut [f32],
        threads: usize,
    ) -> Result<()> {
        let head = self.head()?;
        let (levels, rows, cols) = dims;
        let x = run::output_f32(file, x, &[1, head.channels(), levels, rows, cols])?;
        in_bands(threads, cost, rows * cols, 0, |planes, c, _| {
            head.run(x, dims, planes, c)
        })?;
        Ok(())
    }
}
