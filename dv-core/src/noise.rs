//! Seeded noise: a PCG32 generator (O'Neill's PCG-XSH-RR 64/32), Box–Muller Gaussians, and a
//! replay source for recorded draws (DESIGN §1.4: parity fixtures store every draw in order).

use crate::error::Error;

/// Where the sampler's randomness comes from. Draws are requested in a fixed order, one full
/// `[L][h][w]` tensor at a time, so a recorded sequence can be replayed exactly.
pub trait NoiseSource {
    /// Fills `out` with standard normal samples.
    fn fill_gaussian(&mut self, out: &mut [f32]) -> Result<(), Error>;
    /// Fills `out` with uniform samples in `[0, 1)`.
    fn fill_uniform(&mut self, out: &mut [f32]) -> Result<(), Error>;
}

/// PCG-XSH-RR with 64-bit state and 32-bit output; the stream is fixed (the reference
/// increment), so a seed alone determines every draw on every target.
#[derive(Debug, Clone)]
pub struct Pcg32 {
    state: u64,
}

const MULTIPLIER: u64 = 6364136223846793005;
const INCREMENT: u64 = 1442695040888963407;
/// Streams interleaved by [`Pcg32::fill_u32`].
const LANES: usize = 4;

/// PCG's output permutation (XSH-RR) of a state.
#[inline(always)]
fn output(state: u64) -> u32 {
    let xorshifted = (((state >> 18) ^ state) >> 27) as u32;
    let rot = (state >> 59) as u32;
    xorshifted.rotate_right(rot)
}

/// The top 24 bits as a uniform in `[0, 1)`.
#[inline(always)]
fn unit(bits: u32) -> f32 {
    (bits >> 8) as f32 * (1.0 / 16_777_216.0)
}

impl Pcg32 {
    /// A generator seeded as the PCG reference does: advance, add the seed, advance.
    pub fn new(seed: u64) -> Self {
        let mut g = Pcg32 { state: 0 };
        g.next_u32();
        g.state = g.state.wrapping_add(seed);
        g.next_u32();
        g
    }

    /// The next 32 random bits.
    #[inline]
    pub fn next_u32(&mut self) -> u32 {
        let old = self.state;
        self.state = old.wrapping_mul(MULTIPLIER).wrapping_add(INCREMENT);
        output(old)
    }

    /// Uniform in `[0, 1)` with 24 bits of resolution (every value exact in f32).
    #[inline]
    pub fn uniform(&mut self) -> f32 {
        unit(self.next_u32())
    }

    /// The next `out.len()` outputs, exactly as `next_u32` in a loop would give them, made
    /// four at a time: four states `LANES` steps apart, each advanced by the jumped LCG
    /// `s ← A·s + C` (`A = M⁴`, `C = (1 + M + M² + M³)·I`), so four independent multiply
    /// chains run side by side instead of one serial chain.
    pub fn fill_u32(&mut self, out: &mut [u32]) {
        const A: u64 = MULTIPLIER
            .wrapping_mul(MULTIPLIER)
            .wrapping_mul(MULTIPLIER)
            .wrapping_mul(MULTIPLIER);
        const C: u64 = INCREMENT.wrapping_mul(
            1u64.wrapping_add(MULTIPLIER)
                .wrapping_add(MULTIPLIER.wrapping_mul(MULTIPLIER))
                .wrapping_add(MULTIPLIER.wrapping_mul(MULTIPLIER).wrapping_mul(MULTIPLIER)),
        );
        let mut lanes = [0u64; LANES];
        let mut st = self.state;
        for l in &mut lanes {
            *l = st;
            st = st.wrapping_mul(MULTIPLIER).wrapping_add(INCREMENT);
        }
        let mut groups = out.chunks_exact_mut(LANES);
        for g in &mut groups {
            for (o, l) in g.iter_mut().zip(&mut lanes) {
                *o = output(*l);
                *l = l.wrapping_mul(A).wrapping_add(C);
            }
        }
        self.state = lanes[0]; // the state of the next output
        for o in groups.into_remainder() {
            *o = self.next_u32();
        }
    }

    /// Skips `delta` outputs: the state `delta` calls of [`Pcg32::next_u32`] would leave, in
    /// O(log `delta`) steps. The LCG `s ← M·s + I` applied `n` times is `s ← Mⁿ·s + Iₙ`, and the
    /// pair `(Mⁿ, Iₙ)` composes, so it is built by squaring as a power is (Brown, "Random
    /// number generation with arbitrary strides", 1994). Lets a fill be split into bands that
    /// run at once, each from its own first draw.
    pub fn advance(&mut self, delta: u64) {
        let (mut mult, mut plus) = (1u64, 0u64); // the identity step
        let (mut step_mult, mut step_plus) = (MULTIPLIER, INCREMENT); // 2ᵏ steps
        let mut d = delta;
        while d > 0 {
            if d & 1 == 1 {
                mult = mult.wrapping_mul(step_mult);
                plus = plus.wrapping_mul(step_mult).wrapping_add(step_plus);
            }
            step_plus = step_mult.wrapping_add(1).wrapping_mul(step_plus);
            step_mult = step_mult.wrapping_mul(step_mult);
            d >>= 1;
        }
        self.state = mult.wrapping_mul(self.state).wrapping_add(plus);
    }

    /// Draws (32-bit outputs) a [`NoiseSource::fill_gaussian`] of `n` values takes: one per
    /// value, rounded up to whole pairs. Values `2p` and `2p + 1` come from draws `2p` and
    /// `2p + 1`, so a fill split at even offsets gives the same values.
    pub const fn gaussian_draws(n: usize) -> u64 {
        (n.div_ceil(2) * 2) as u64
    }

    /// A pair of independent standard normals (Box–Muller on two uniforms in `(0, 1]`, `[0, 1)`):
    /// `(r·cos 2πu₂, r·sin 2πu₂)`, `r = sqrt(−2 ln u₁)`.
    #[inline]
    pub fn gaussian_pair(&mut self) -> (f32, f32) {
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln never sees 0
        let u2 = self.uniform();
        box_muller(u1, u2)
    }
}

/// Box–Muller with branch-free f32 kernels, so a slice of pairs vectorises ([`NoiseSource`]
/// fills draw the uniforms first, then transform them in one loop): `ln` by exponent split
/// and an odd `atanh` series, `sin`/`cos` of whole turns by exact quadrant reduction (`4u₂`
/// is exact, so is its distance to the nearest integer) and Taylor polynomials on
/// `[−π/4, π/4]`, `√` by Newton steps. Within 5e-7 of the f64 transform of the same uniforms (tests/noise.rs).
#[inline(always)]
fn box_muller(u1: f32, u2: f32) -> (f32, f32) {
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³: adding it rounds to an integer (low bits)
                                     // ln u₁ = e·ln 2 + ln m with m ∈ [√½, √2): u₁ ≥ 2⁻²⁴ is normal.
    let bits = u1.to_bits();
    let big = ((bits & 0x007f_ffff) > 0x0035_04f3) as u32; // mantissa above √2: halve m
    let m = f32::from_bits((bits & 0x007f_ffff) | ((127 - big) << 23));
    let e = ((bits >> 23) + big) as f32 - 127.0;
    let f = m - 1.0;
    let t = f / (2.0 + f); // ln m = 2·atanh(t), |t| ≤ 0.1716
    let t2 = t * t;
    let ln_m = 2.0 * t * (1.0 + t2 * (1.0 / 3.0 + t2 * (0.2 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0)))));
    let ln_u = e * 0.693_145_75 + (ln_m + e * 1.428_606_8e-6); // two-part ln 2
    let r = sqrt_nonnegative((-2.0 * ln_u).max(0.0));
    // 2π·u₂ = (q + x)·π/2 with q = round(4u₂), x ∈ [−½, ½].
    let v = 4.0 * u2;
    let rounded = v + ROUND;
    let q = rounded.to_bits() & 3; // quadrant mod 4
    let x = (v - (rounded - ROUND)) * core::f32::consts::FRAC_PI_2;
    let x2 = x * x;
    let sin = x * (1.0 - x2 * (1.0 / 6.0 - x2 * (1.0 / 120.0 - x2 * (1.0 / 5040.0 - x2 * (1.0 / 362_880.0)))));
    let cos = 1.0 - x2 * (0.5 - x2 * (1.0 / 24.0 - x2 * (1.0 / 720.0 - x2 * (1.0 / 40_320.0))));
    // Rotate by q quarter turns: odd q swaps, q ∈ {2, 3} negates sin, q ∈ {1, 2} negates cos.
    let (s, c) = if q & 1 == 1 { (cos, sin) } else { (sin, cos) };
    let s = f32::from_bits(s.to_bits() ^ ((q & 2) << 30));
    let c = f32::from_bits(c.to_bits() ^ (((q + 1) & 2) << 30));
    (r * c, r * s)
}

/// `√x` for `0 ≤ x < 2¹²⁶` as `x·x^(−½)`, the reciprocal root from the exponent-halving bit
/// estimate and three Newton steps (relative error ~1e-7): `libm::sqrtf` is a scalar
/// instruction call that keeps the Box–Muller loop from vectorising.
#[inline(always)]
fn sqrt_nonnegative(x: f32) -> f32 {
    let mut y = f32::from_bits(0x5f37_5a86 - (x.to_bits() >> 1));
    for _ in 0..3 {
        y *= 1.5 - 0.5 * x * y * y;
    }
    x * y
}

/// Uniform pairs and the normals they become (`out.len()` is `2·u1.len()`, or one less: the
/// last pair then keeps its first value).
struct Pairs<'a> {
    u1: &'a [f32],
    u2: &'a [f32],
    out: &'a mut [f32],
}

crate::simd_dispatch!(
    /// [`transform`] for the best instruction set the CPU has (bit-identical either way).
    fn transform_any(pairs: Pairs<'_>) => transform
);

/// Box–Muller over a batch of pairs (inlined into its caller, so vectorised for its target).
#[inline(always)]
fn transform(pairs: Pairs<'_>) {
    let Pairs { u1, u2, out } = pairs;
    let mut z = out.chunks_exact_mut(2);
    for ((p, &a), &b) in (&mut z).zip(u1).zip(u2) {
        let (g0, g1) = box_muller(a, b);
        p[0] = g0;
        p[1] = g1;
    }
    if let ([last], (Some(&a), Some(&b))) = (z.into_remainder(), (u1.last(), u2.last())) {
        *last = box_muller(a, b).0;
    }
}

/// Pairs transformed per batch in [`Pcg32::fill_gaussian`] (two stack arrays of uniforms).
const BATCH: usize = 128;

impl NoiseSource for Pcg32 {
    fn fill_gaussian(&mut self, out: &mut [f32]) -> Result<(), Error> {
        // Same draws in the same order as one `gaussian_pair` per pair (the last pair of an
        // odd length keeps its first value), uniforms first so the transform vectorises.
        let (mut u1, mut u2) = ([0.0f32; BATCH], [0.0f32; BATCH]);
        let mut bits = [0u32; 2 * BATCH];
        for chunk in out.chunks_mut(2 * BATCH) {
            let pairs = chunk.len().div_ceil(2);
            self.fill_u32(&mut bits[..2 * pairs]);
            for ((a, b), ab) in u1[..pairs].iter_mut().zip(&mut u2[..pairs]).zip(bits.chunks_exact(2)) {
                *a = 1.0 - unit(ab[0]);
                *b = unit(ab[1]);
            }
            transform_any(Pairs {
                u1: &u1[..pairs],
                u2: &u2[..pairs],
                out: chunk,
            });
        }
        Ok(())
    }

    fn fill_uniform(&mut self, out: &mut [f32]) -> Result<(), Error> {
        let mut bits = [0u32; 2 * BATCH];
        for chunk in out.chunks_mut(2 * BATCH) {
            self.fill_u32(&mut bits[..chunk.len()]);
            for (o, &b) in chunk.iter_mut().zip(&bits) {
                *o = unit(b);
            }
        }
        Ok(())
    }
}

/// Replays recorded draws in order (both kinds come from the same stream, as recorded).
#[derive(Debug, Clone)]
pub struct Replay<'a> {
    data: &'a [f32],
    pos: usize,
}

impl<'a> Replay<'a> {
    /// Replays `data` from its start.
    pub fn new(data: &'a [f32]) -> Self {
        Replay { data, pos: 0 }
    }

    /// Values not yet replayed.
    pub fn remaining(&self) -> usize {
        self.data.len() - self.pos
    }

    fn take(&mut self, out: &mut [f32]) -> Result<(), Error> {
        let src = self
            .data
            .get(self.pos..self.pos + out.len())
            .ok_or(Error::NoiseExhausted)?;
        out.copy_from_slice(src);
        self.pos += out.len();
        Ok(())
    }
}

impl NoiseSource for Replay<'_> {
    fn fill_gaussian(&mut self, out: &mut [f32]) -> Result<(), Error> {
        self.take(out)
    }
    fn fill_uniform(&mut self, out: &mut [f32]) -> Result<(), Error> {
        self.take(out)
    }
}
