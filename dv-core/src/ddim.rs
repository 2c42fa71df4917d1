//! The DDIM update in x-space (paper §3.3; DESIGN §1.4).
//!
//! `ε = (sqrt(1/ᾱ_t)·E − x̂0) / sqrt(1/ᾱ_t − 1)` with `E` the filter `W` (released code) or the
//! state `x` (paper), then `x_next = sqrt(ᾱ_next)·x̂0 + c·ε + σ·z`.

use crate::error::{check_len, Error};
use crate::schedule::Update;

/// The two f64-derived factors of `ε = a·E − b·x̂0` at `ᾱ_t`, rounded to f32 once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpsCoef {
    /// `a = sqrt(1/ᾱ_t) / sqrt(1/ᾱ_t − 1)`.
    pub a: f32,
    /// `b = 1 / sqrt(1/ᾱ_t − 1)`.
    pub b: f32,
}

impl EpsCoef {
    /// The factors at `ᾱ_t` (computed in f64).
    pub fn new(alpha_bar: f64) -> Self {
        let inv = 1.0 / alpha_bar;
        let den = libm::sqrt(inv - 1.0);
        EpsCoef {
            a: (libm::sqrt(inv) / den) as f32,
            b: (1.0 / den) as f32,
        }
    }

    /// `ε` of one element.
    #[inline]
    pub fn eps(&self, e: f32, x0: f32) -> f32 {
        self.a * e - self.b * x0
    }
}

/// Writes `ε` for every element from the estimate source `e` and `x̂0`.
pub fn eps(coef: EpsCoef, e: &[f32], x0: &[f32], out: &mut [f32]) -> Result<(), Error> {
    check_len("x0", x0.len(), e.len())?;
    check_len("eps", out.len(), e.len())?;
    for ((o, &ev), &xv) in out.iter_mut().zip(e).zip(x0) {
        *o = coef.eps(ev, xv);
    }
    Ok(())
}

/// f32 coefficients of one update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepCoef {
    /// `sqrt(ᾱ_next)`.
    pub sqrt_ab_next: f32,
    /// `c`.
    pub c: f32,
    /// `σ`.
    pub sigma: f32,
}

impl From<Update> for StepCoef {
    fn from(u: Update) -> Self {
        StepCoef {
            sqrt_ab_next: u.sqrt_ab_next as f32,
            c: u.c as f32,
            sigma: u.sigma as f32,
        }
    }
}

impl StepCoef {
    /// `x_next` of one element.
    #[inline]
    pub fn next(&self, x0: f32, eps: f32, z: f32) -> f32 {
        self.sqrt_ab_next * x0 + self.c * eps + self.sigma * z
    }
}

/// `x ← sqrt(ᾱ_next)·x̂0 + c·ε + σ·z`, element-wise.
pub fn update(coef: StepCoef, x0: &[f32], eps: &[f32], z: &[f32], x: &mut [f32]) -> Result<(), Error> {
    check_len("x0", x0.len(), x.len())?;
    check_len("eps", eps.len(), x.len())?;
    check_len("noise", z.len(), x.len())?;
    for (((o, &a), &e), &n) in x.iter_mut().zip(x0).zip(eps).zip(z) {
        *o = coef.next(a, e, n);
    }
    Ok(())
}
