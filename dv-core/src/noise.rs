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
        let xorshifted = (((old >> 18) ^ old) >> 27) as u32;
        let rot = (old >> 59) as u32;
        xorshifted.rotate_right(rot)
    }

    /// Uniform in `[0, 1)` with 24 bits of resolution (every value exact in f32).
    #[inline]
    pub fn uniform(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 * (1.0 / 16_777_216.0)
    }

    /// A pair of independent standard normals (Box–Muller on two uniforms in `(0, 1]`, `[0, 1)`).
    #[inline]
    pub fn gaussian_pair(&mut self) -> (f32, f32) {
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln never sees 0
        let u2 = self.uniform();
        let r = libm::sqrtf(-2.0 * libm::logf(u1));
        let (s, c) = libm::sincosf(core::f32::consts::TAU * u2);
        (r * c, r * s)
    }
}

impl NoiseSource for Pcg32 {
    fn fill_gaussian(&mut self, out: &mut [f32]) -> Result<(), Error> {
        let mut pairs = out.chunks_exact_mut(2);
        for p in &mut pairs {
            let (a, b) = self.gaussian_pair();
            p[0] = a;
            p[1] = b;
        }
        if let [last] = pairs.into_remainder() {
            *last = self.gaussian_pair().0;
        }
        Ok(())
    }

    fn fill_uniform(&mut self, out: &mut [f32]) -> Result<(), Error> {
        for o in out {
            *o = self.uniform();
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
