//! Volume renewal (paper §3.3; DESIGN §1.4–1.5): states at unreliable cells are reset.
//!
//! A full-resolution pixel is kept when `|d − d_base| < τ_base` and `u < τ_unc`. A cell of the
//! 1/4 grid becomes reliable when the ×4 reduction of `keep` (the mean over its 2×2 centre
//! block, as bilinear `align_corners=False` reduces) is positive; reliability is cumulative.

use crate::error::{check_len, Error};
use crate::grid::{Grid, Map};

/// What an unreliable cell's state is reset to (all in x-space).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Value {
    /// `U[0, 1)` on every bin (ACVNet's released code).
    Uniform,
    /// `N(0, I)` (the paper's text).
    Gaussian,
    /// `q_sample(two-hot(d_base), t)` (IGEV's released code).
    QSampleBase,
    /// A chain kept in x-space (PCWNet's released code): `r₀ = 2·two-hot(d_base) − 1`, and at
    /// each renewal `r ← sqrt(ᾱ_t)·r + sqrt(1 − ᾱ_t)·ε` ([`renoise`], no second `2r − 1`
    /// mapping); the new `r` is the value (DESIGN §1.5).
    QSampleChain,
}

/// Thresholds and reset value of renewal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Renewal {
    /// `τ_base` (pixels): largest tolerated distance to the base prediction.
    pub tau_base: f32,
    /// `τ_unc` (pixels): largest tolerated uncertainty; may be infinite.
    pub tau_unc: f32,
    /// The reset value.
    pub value: Value,
}

/// `reliable |= any(keep)` over each cell's 2×2 centre block. `reliable` holds 0.0 / 1.0.
/// The maps may hold every pixel or the centres only ([`Pixels`](crate::grid::Pixels)).
pub fn update_reliable(
    disparity: Map<'_>,
    base: Map<'_>,
    uncertainty: Map<'_>,
    grid: Grid,
    renewal: &Renewal,
    reliable: &mut [f32],
) -> Result<(), Error> {
    check_len("reliable", reliable.len(), grid.cells())?;
    for i in 0..grid.h() {
        for j in 0..grid.w() {
            let r = &mut reliable[i * grid.w() + j];
            if *r != 0.0 {
                continue;
            }
            let keep = |a, b| {
                (disparity.centre(i, j, a, b) - base.centre(i, j, a, b)).abs() < renewal.tau_base
                    && uncertainty.centre(i, j, a, b) < renewal.tau_unc
            };
            if keep(0, 0) || keep(0, 1) || keep(1, 0) || keep(1, 1) {
                *r = 1.0;
            }
        }
    }
    Ok(())
}

/// `q_sample(p, t) = sqrt(ᾱ_t)·(2p − 1) + sqrt(1 − ᾱ_t)·ε` of one element of a clean
/// (unsigned) two-hot `p`.
#[inline]
pub fn q_sample(p: f32, eps: f32, sqrt_ab: f32, sqrt_one_minus_ab: f32) -> f32 {
    renoise(2.0 * p - 1.0, eps, sqrt_ab, sqrt_one_minus_ab)
}

/// `sqrt(ᾱ_t)·x + sqrt(1 − ᾱ_t)·ε` of one element already in x-space: the chained renewal's
/// step ([`Value::QSampleChain`]).
#[inline]
pub fn renoise(x: f32, eps: f32, sqrt_ab: f32, sqrt_one_minus_ab: f32) -> f32 {
    sqrt_ab * x + sqrt_one_minus_ab * eps
}

/// `x ← where(reliable, x, value)`, `x` and `value` `[L][cells]`, `reliable` `[cells]`.
pub fn apply(x: &mut [f32], value: &[f32], reliable: &[f32]) -> Result<(), Error> {
    check_len("renewal value", value.len(), x.len())?;
    let cells = reliable.len();
    if cells == 0 || !x.len().is_multiple_of(cells) {
        return Err(Error::Dimensions("state is not a whole number of levels"));
    }
    for (xs, vs) in x.chunks_exact_mut(cells).zip(value.chunks_exact(cells)) {
        for ((xv, &v), &r) in xs.iter_mut().zip(vs).zip(reliable) {
            if r == 0.0 {
                *xv = v;
            }
        }
    }
    Ok(())
}
