//! Cosine noise schedule and DDIM step coefficients (paper §3.1; DESIGN §1.1).
//!
//! Everything is computed in f64 in the released code's order of operations: at `t = 999`
//! the radicand of `c` is ~2e-8, which f32 cannot represent next to 1.

use crate::error::Error;
use heapless::Vec;

/// Diffusion steps `T`.
pub const T: usize = 1000;
/// Cosine schedule offset `s`.
pub const S_OFFSET: f64 = 0.008;
/// The most DDIM steps a sampler accepts.
pub const MAX_STEPS: usize = 32;

/// `ᾱ'(i)` of the cosine schedule, not yet normalised by `ᾱ'(0)`.
fn cosine_raw(i: usize) -> f64 {
    let x = ((i as f64 / T as f64) + S_OFFSET) / (1.0 + S_OFFSET) * core::f64::consts::FRAC_PI_2;
    let c = libm::cos(x);
    c * c
}

/// The cosine schedule's f64 tables: clipped `β_t` and `ᾱ_t = ∏_{i≤t}(1 − β_i)`.
#[derive(Clone)]
pub struct Schedule {
    alphas_cumprod: [f64; T],
    betas: [f64; T],
}

impl Schedule {
    /// Builds the tables (DESIGN §1.1): `β_t = clip(1 − ᾱ'(t+1)/ᾱ'(t), 0, 0.999)`, `ᾱ` from the clipped betas.
    pub fn cosine() -> Self {
        let mut alphas_cumprod = [0.0; T];
        let mut betas = [0.0; T];
        let a0 = cosine_raw(0);
        let mut prev = 1.0; // ᾱ'(0)/ᾱ'(0)
        let mut prod = 1.0;
        for t in 0..T {
            let next = cosine_raw(t + 1) / a0;
            let beta = (1.0 - next / prev).clamp(0.0, 0.999);
            prod *= 1.0 - beta;
            betas[t] = beta;
            alphas_cumprod[t] = prod;
            prev = next;
        }
        Schedule { alphas_cumprod, betas }
    }

    /// `ᾱ_t` for `t` in `0..T`.
    pub fn alpha_bar(&self, t: usize) -> f64 {
        self.alphas_cumprod[t]
    }

    /// `β_t` for `t` in `0..T`.
    pub fn beta(&self, t: usize) -> f64 {
        self.betas[t]
    }

    /// The whole `ᾱ` table.
    pub fn alphas_cumprod(&self) -> &[f64; T] {
        &self.alphas_cumprod
    }

    /// The whole `β` table.
    pub fn betas(&self) -> &[f64; T] {
        &self.betas
    }

    /// The DDIM steps for `steps` sampling steps and stochasticity `eta`.
    pub fn ddim(&self, steps: usize, eta: f64) -> Result<Vec<DdimStep, MAX_STEPS>, Error> {
        if !eta.is_finite() || eta < 0.0 {
            return Err(Error::InvalidConfig("eta must be finite and >= 0"));
        }
        let mut out = Vec::new();
        for (t, t_next) in pairs(steps)? {
            let ab_t = self.alpha_bar(t as usize);
            let coef = if t_next < 0 {
                None
            } else {
                let ab_next = self.alpha_bar(t_next as usize);
                let sigma = eta * libm::sqrt((1.0 - ab_t / ab_next) * (1.0 - ab_next) / (1.0 - ab_t));
                let rad = 1.0 - ab_next - sigma * sigma;
                if rad.is_nan() || rad < 0.0 {
                    return Err(Error::InvalidConfig("eta too large: 1 - ab_next - sigma^2 < 0"));
                }
                Some(Update {
                    sqrt_ab_next: libm::sqrt(ab_next),
                    sigma,
                    c: libm::sqrt(rad),
                })
            };
            // Capacity equals MAX_STEPS and `pairs` yields at most that many.
            let _ = out.push(DdimStep {
                t: t as usize,
                t_next,
                alpha_bar: ab_t,
                update: coef,
            });
        }
        Ok(out)
    }
}

/// One DDIM step `(t, t_next)` with its coefficients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimStep {
    /// The step's own time.
    pub t: usize,
    /// The next time; `-1` on the last step, where the state becomes `x̂0`.
    pub t_next: i32,
    /// `ᾱ_t`.
    pub alpha_bar: f64,
    /// The update's coefficients; `None` on the last step.
    pub update: Option<Update>,
}

/// Coefficients of `x_next = sqrt(ᾱ_next)·x̂0 + c·ε + σ·z`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Update {
    /// `sqrt(ᾱ_next)`.
    pub sqrt_ab_next: f64,
    /// `σ = η·sqrt((1 − ᾱ_t/ᾱ_next)(1 − ᾱ_next)/(1 − ᾱ_t))`.
    pub sigma: f64,
    /// `c = sqrt(1 − ᾱ_next − σ²)`.
    pub c: f64,
}

/// The `(t, t_next)` pairs of an `steps`-step DDIM schedule: `linspace(−1, T−1, S+1)`
/// truncated toward zero and reversed (the released code's order).
pub fn pairs(steps: usize) -> Result<Vec<(i32, i32), MAX_STEPS>, Error> {
    if steps == 0 || steps > MAX_STEPS {
        return Err(Error::InvalidConfig("steps must be in 1..=32"));
    }
    let mut times: Vec<i32, { MAX_STEPS + 1 }> = Vec::new();
    let (start, stop) = (-1.0f64, (T - 1) as f64);
    let step = (stop - start) / steps as f64;
    for i in 0..=steps {
        // numpy's linspace: start + i·step, with the end point exactly `stop`.
        let v = if i == steps { stop } else { start + i as f64 * step };
        let _ = times.push(v as i32); // `as` truncates toward zero, like int()
    }
    let mut out = Vec::new();
    for i in (1..=steps).rev() {
        let _ = out.push((times[i], times[i - 1]));
    }
    Ok(out)
}
