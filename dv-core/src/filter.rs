//! The diffusion filter (paper Eq. 9, in the released code's clamped form; DESIGN §1.3).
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

/// Information entropy (nats) of the filter at one cell, read as a distribution over the
/// levels: `H = −Σ p_l ln p_l` with `p_l = W_l / Σ W` (the paper's §4.3.1 measure of how much
/// of the cost volume the filter lets through; it falls as the steps sharpen the filter).
/// `filter` is `[levels][cells]`. A cell whose filter is all zero has entropy 0.
pub fn entropy(filter: &[f32], levels: usize, cell: usize) -> Result<f32, Error> {
    if levels == 0 || !filter.len().is_multiple_of(levels) {
        return Err(Error::Dimensions("filter length is not a multiple of the levels"));
    }
    let cells = filter.len() / levels;
    if cell >= cells {
        return Err(Error::Dimensions("cell outside the filter grid"));
    }
    let column = || filter[cell..].iter().step_by(cells);
    let sum: f32 = column().sum();
    if !sum.is_finite() {
        return Err(Error::NonFinite("filter"));
    }
    if sum <= 0.0 {
        return Ok(0.0);
    }
    Ok(column()
        .filter(|&&w| w > 0.0)
        .map(|&w| {
            let p = w / sum;
            -p * libm::logf(p)
        })
        .sum())
}

/// The mean of [`entropy`] over every cell of a `[levels][cells]` filter.
pub fn mean_entropy(filter: &[f32], levels: usize) -> Result<f32, Error> {
    if levels == 0 || filter.is_empty() || !filter.len().is_multiple_of(levels) {
        return Err(Error::Dimensions("filter length is not a multiple of the levels"));
    }
    let cells = filter.len() / levels;
    let mut total = 0.0f64;
    for c in 0..cells {
        total += f64::from(entropy(filter, levels, c)?);
    }
    Ok((total / cells as f64) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entropy_of_uniform_one_hot_and_two_hot() {
        // Two cells, four levels: cell 0 uniform, cell 1 one-hot.
        let f = [0.5, 1.0, 0.5, 0.0, 0.5, 0.0, 0.5, 0.0];
        assert!((entropy(&f, 4, 0).unwrap() - libm::logf(4.0)).abs() < 1e-6);
        assert!(entropy(&f, 4, 1).unwrap().abs() < 1e-7);
        let mean = mean_entropy(&f, 4).unwrap();
        assert!((mean - libm::logf(4.0) / 2.0).abs() < 1e-6);
        // An even two-hot has ln 2.
        let g = [0.3, 0.3, 0.0, 0.0];
        assert!((entropy(&g, 4, 0).unwrap() - core::f32::consts::LN_2).abs() < 1e-6);
        assert_eq!(entropy(&[0.0; 4], 4, 0).unwrap(), 0.0);
    }

    #[test]
    fn entropy_rejects_bad_shapes_and_nan() {
        assert!(entropy(&[0.1; 5], 4, 0).is_err());
        assert!(entropy(&[0.1; 8], 4, 2).is_err());
        assert!(entropy(&[f32::NAN, 0.1, 0.1, 0.1], 4, 0).is_err());
        assert!(mean_entropy(&[], 4).is_err());
    }
}
