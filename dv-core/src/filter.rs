//! The diffusion filter (paper Eq. 7, in the released code's clamped form; DESIGN §1.3).
//!
//! `W = (clamp(x_t + b(t), −1, 1) + 1)/2` with a per-bin bias `b(t) ∈ R^L` from the time MLP,
//! broadcast over the `h×w` cells; `W` broadcasts over the `C` channels of `V`.

use crate::error::{check_len, Error};
use crate::volume::VolumeView;

/// `b(t)` for every `t` in `0..T`: the table a bundle ships (`time_bias.bin`), validated finite.
#[derive(Debug, Clone, Copy)]
pub struct TimeBias<'a, const L: usize> {
    rows: &'a [[f32; L]],
}

impl<'a, const L: usize> TimeBias<'a, L> {
    /// Wraps `T` rows of `L` biases; every value must be finite.
    pub fn new(rows: &'a [[f32; L]]) -> Result<Self, Error> {
        check_len("time_bias", rows.len(), crate::schedule::T)?;
        if rows.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite("time bias table"));
        }
        Ok(TimeBias { rows })
    }

    /// Wraps a flat row-major `[T][L]` table.
    pub fn from_flat(flat: &'a [f32]) -> Result<Self, Error> {
        let (rows, rest) = flat.as_chunks::<L>();
        if !rest.is_empty() {
            return Err(Error::BufferSize {
                buffer: "time_bias",
                expected: crate::schedule::T * L,
                actual: flat.len(),
            });
        }
        Self::new(rows)
    }

    /// `b(t)`; `t` must be below `T` (the sampler only asks for valid steps).
    pub fn at(&self, t: usize) -> &'a [f32; L] {
        &self.rows[t]
    }
}

/// The filter value of one state element.
#[inline]
pub fn value(x: f32, bias: f32) -> f32 {
    ((x + bias).clamp(-1.0, 1.0) + 1.0) * 0.5
}

/// `W` from a state `x` `[L][cells]` and the step's bias row.
pub fn compute<const L: usize>(x: &[f32], bias: &[f32; L], out: &mut [f32]) -> Result<(), Error> {
    check_len("filter", out.len(), x.len())?;
    if !x.len().is_multiple_of(L) {
        return Err(Error::Dimensions("state length is not a multiple of L"));
    }
    let cells = x.len() / L;
    for (l, &b) in bias.iter().enumerate() {
        let range = l * cells..(l + 1) * cells;
        for (o, &xv) in out[range.clone()].iter_mut().zip(&x[range]) {
            *o = value(xv, b);
        }
    }
    Ok(())
}

/// `V ⊙ W` into an f32 buffer `[C][L][h][w]`, for aggregators whose graph takes the filtered
/// volume (reads an f16 or f32 volume, computes in f32).
pub fn apply(volume: &VolumeView<'_>, filter: &[f32], out: &mut [f32]) -> Result<(), Error> {
    let per_channel = volume.levels() * volume.cells();
    check_len("filter", filter.len(), per_channel)?;
    check_len("filtered volume", out.len(), volume.len())?;
    for (c, chunk) in out.chunks_exact_mut(per_channel).enumerate() {
        volume.read_channel(c, chunk)?;
        for (o, &wv) in chunk.iter_mut().zip(filter) {
            *o *= wv;
        }
    }
    Ok(())
}
