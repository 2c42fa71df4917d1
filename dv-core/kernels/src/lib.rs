//! # dv-kernels
//!
//! The fast, `no_std`, allocation-free kernels of the reference network's layers, beside
//! `dv-core`'s math (as tract-linalg sits beside tract-core): `dv-tract` peels these layers
//! off tract's plans at load time (DESIGN.md §3) and runs them here, on buffers it owns.
//!
//! ```
//! use dv_kernels::Conv2d;
//! // One channel in and out, a 1×1 convolution doubling its input, then ReLU.
//! let mut packed = vec![0.0f32; Conv2d::packed_len(1, 1, 1)];
//! Conv2d::pack(&[2.0], 1, 1, 1, &mut packed)?;
//! let conv = Conv2d::new(&packed, &[0.0], 1, 1)?;
//! let x = [1.0f32, -2.0, 3.0, 4.0]; // 2×2
//! let mut out = [0.0f32; 4];
//! let mut scratch = vec![0.0f32; conv.scratch_len(2)];
//! conv.run(&x, (2, 2), None, true, 0..1, &mut out, &mut scratch)?;
//! assert_eq!(out, [2.0, 0.0, 6.0, 8.0]);
//! # Ok::<(), dv_core::Error>(())
//! ```
//!
//! | module | what it runs |
//! |---|---|
//! | [`tile`] | the register-tile engine all convolutions share (AVX-512 / AVX2 / NEON / portable, one summation order, the same bits) |
//! | [`conv2d`] | the encoder's 2-D convolutions (1×1, 3×3 at stride 1 or 2), residual add and ReLU fused |
//! | [`winograd`] | `F(4×4, 3×3)` for stride-1 3×3 convolutions: 2-D (`Winograd`) and the aggregators' 3×3×3 (`Winograd3d`) |
//! | [`conv3d`] | the aggregators' 3×3×3 convolutions of the volume or `V ⊙ W` (Eq. 9), and `PhaseConv`, a ×2 transposed convolution's eight phases |
//! | [`pointwise`] | an aggregator's 1×1×1 convolution of the volume or `V ⊙ W`: its skip connection's first layer |
//! | [`cost_head`] | an aggregator's last layer: a 3×3×3 convolution to the one-channel cost |
//! | [`top`] | an aggregator's top fused: the last upsampling's phases interleaved, the skip, ReLU and the cost head |
//!
//! Which instruction set runs is `dv_core::simd::level`'s choice (with the `std` feature on
//! x86-64; the baseline otherwise), the one dispatch of the workspace.
#![cfg_attr(not(any(test, feature = "std")), no_std)]

pub mod conv2d;
pub mod conv3d;
pub mod cost_head;
pub mod pointwise;
pub mod tile;
pub mod top;
pub mod winograd;

pub use conv2d::Conv2d;
pub use conv3d::{Conv3d, PhaseConv};
pub use cost_head::CostHead;
pub use pointwise::Pointwise;
pub use top::AggregatorTop;
pub use winograd::{Winograd, Winograd3d};

/// Helpers of the unit tests.
#[cfg(test)]
pub(crate) mod testutil {
    /// `n` pseudo-random values in `[-0.5, 0.5)` from `seed` (a 32-bit LCG).
    pub(crate) fn lcg(seed: u32, n: usize) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }
}
