//! The register-tile engine every convolution here runs on: a tile of output channels ×
//! columns accumulates every input channel and tap with fused multiply-adds in one order, so
//! the AVX-512, AVX2, NEON and portable copies give the same bits. [`crate::conv2d`]'s 2-D
//! convolutions, [`crate::conv3d`]'s 3-D ones (as 2-D ones of `3·C` pseudo-channels) and
//! [`crate::winograd`]'s products (as 1×1 ones) feed it rows through [`Rows`]; which copy
//! runs is [`dv_core::simd::level`]'s choice, the workspace's one dispatch.

#[cfg(target_arch = "x86_64")]
use dv_core::simd::{level, Level};

/// Output channels per block of packed weights (the widest register tile's height).
pub(crate) const BLOCK: usize = 8;
/// Columns of the widest register tile: rows are padded to a multiple of it.
const MAX_COLS: usize = 32;

/// A scratch row's length: `w` columns rounded up to a whole last tile, plus `extra` (the
/// `k − 1` border columns at stride 1; the odd half's leading zero at stride 2).
pub(crate) fn padded(w: usize, extra: usize) -> usize {
    w.div_ceil(MAX_COLS) * MAX_COLS + extra
}

/// The rows on the widest tile the CPU's registers hold: 8 channels × 32 columns (16 of 32
/// AVX-512 registers), 4 × 16 with AVX2 (8 of 16) and NEON (16 of 32), 4 × 16 portable
/// code elsewhere (armv7, x86 without `std`: scalar, slow). Every
/// copy sums in the same order with fused multiply-adds, so all give the same bits. On x86
/// and AArch64 the tiles are written with intrinsics: LLVM vectorised the portable tile
/// across output channels with gathers on x86 (23× slower) and not at all on AArch64.
pub(crate) fn rows_any(job: impl Rows) {
    #[cfg(target_arch = "x86_64")]
    match level() {
        Level::Avx512 => {
            // SAFETY: the CPU has AVX-512F and FMA, the features `rows_avx512` enables.
            #[allow(unsafe_code)]
            unsafe {
                x86::rows_avx512(job)
            };
            return;
        }
        Level::Avx2 => {
            // SAFETY: the CPU has AVX2 and FMA, the features `rows_avx2` enables.
            #[allow(unsafe_code)]
            unsafe {
                x86::rows_avx2(job)
            };
            return;
        }
        Level::Baseline => {}
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: NEON is part of every AArch64 target.
        #[allow(unsafe_code)]
        unsafe {
            arm::rows_neon(job)
        };
    }
    #[cfg(not(target_arch = "aarch64"))]
    job.rows::<4, 16>(portable)
}

/// A checked call whose output rows run on a register tile ([`Tile`]): a convolution here,
/// and [`crate::conv3d`]'s 3-D ones. `rows` must be `#[inline(always)]`, so that it is compiled with the
/// dispatched copy's instruction set.
pub(crate) trait Rows {
    /// Every output row, each of its tiles computed by `tile`.
    fn rows<const CO: usize, const XT: usize>(self, tile: impl Fn(Tile<'_>, &mut [[f32; XT]; CO]));
}

/// `line` split into its odd columns behind a leading zero (`odd[x] = line[2x − 1]`, `odd[0]`
/// the left padding) and its even ones (`even[x] = line[2x]`), zeros past it.
#[inline(always)]
pub(crate) fn split_columns(line: &[f32], odd: &mut [f32], even: &mut [f32]) {
    let pairs = line.len() / 2;
    odd[0] = 0.0;
    for ((e, o), p) in even.iter_mut().zip(&mut odd[1..]).zip(line.chunks_exact(2)) {
        *e = p[0];
        *o = p[1];
    }
    even[pairs..].fill(0.0);
    odd[pairs + 1..].fill(0.0);
    if line.len() % 2 == 1 {
        even[pairs] = line[line.len() - 1];
    }
}

/// One register tile's inputs: the scratch rows (`wp` apart: `k` per channel at stride 1,
/// `2k` at stride 2, row tap `i` in the channel's `slots[i]`), the first column, and the
/// packed weights from the tile's first lane (a block's `[C][k][k][8]`).
#[derive(Clone, Copy)]
pub(crate) struct Tile<'r> {
    pub(crate) rows: &'r [f32],
    pub(crate) wp: usize,
    pub(crate) slots: [usize; 3],
    pub(crate) x0: usize,
    pub(crate) weights: &'r [f32],
    pub(crate) inputs: usize,
    pub(crate) k: usize,
    pub(crate) stride: usize,
}

/// The scratch row and column offset tap `(i, j)` of channel `c` reads from, its row in
/// physical slot `i`: at stride 1 row `c·K + i` from column `x + j`; at stride 2, where input column `2x + j − K/2` is wanted,
/// the odd half (`O[x] = in[2x − 1]`) or the even half (`E[x] = in[2x]`) of that row.
#[inline(always)]
fn tap<const K: usize, const S: usize>(c: usize, i: usize, j: usize) -> (usize, usize) {
    if S == 1 {
        (c * K + i, j)
    } else {
        let q = j + 1 - K / 2; // input column 2x + q − 1
        ((c * K + i) * 2 + (q & 1), q / 2)
    }
}

/// `CO` output channels × `XT` columns: every channel's scratch rows, every tap, one fused
/// multiply-add each (portable; the intrinsic copies below do the same in registers).
#[cfg_attr(target_arch = "aarch64", allow(dead_code))] // the tests' reference there
#[inline(always)]
fn tile<const CO: usize, const XT: usize, const K: usize, const S: usize>(t: Tile<'_>, acc: &mut [[f32; XT]; CO]) {
    *acc = [[0.0f32; XT]; CO];
    for c in 0..t.inputs {
        for i in 0..K {
            for j in 0..K {
                let (r, off) = tap::<K, S>(c, t.slots[i], j);
                let Ok(xs) = <&[f32; XT]>::try_from(&t.rows[r * t.wp + t.x0 + off..][..XT]) else {
                    continue;
                };
                let wt = &t.weights[((c * K + i) * K + j) * BLOCK..][..CO];
                for (a, &wv) in acc.iter_mut().zip(wt) {
                    axpy(a, wv, xs);
                }
            }
        }
    }
}

/// The portable tile (4 × 16) for `t`'s kernel side and stride.
#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
#[inline(always)]
pub(crate) fn portable(t: Tile<'_>, acc: &mut [[f32; 16]; 4]) {
    match (t.k, t.stride) {
        (1, 1) => tile::<4, 16, 1, 1>(t, acc),
        (1, _) => tile::<4, 16, 1, 2>(t, acc),
        (2, _) => tile::<4, 16, 2, 1>(t, acc),
        (_, 1) => tile::<4, 16, 3, 1>(t, acc),
        _ => tile::<4, 16, 3, 2>(t, acc),
    }
}

/// Defines `$tile::<K>`, the portable [`tile`]'s loop and order in intrinsics (each
/// accumulator row `$vecs` registers of `$lanes` f32s, `$co` rows), and `$rows`, the rows on
/// it, both compiled with `$feat`. `$fma(w, x, acc)` is `w·x + acc` rounded once.
#[cfg(any(target_arch = "aarch64", target_arch = "x86_64"))]
macro_rules! simd_tile {
    ($tile:ident, $rows:ident, $feat:literal, $v:ty, $lanes:literal, $co:literal, $vecs:literal,
     $zero:expr, $load:ident, $set1:ident, $fma:ident, $store:ident) => {
        #[target_feature(enable = $feat)]
        fn $tile<const K: usize, const S: usize>(t: Tile<'_>, out: &mut [[f32; $lanes * $vecs]; $co]) {
            // Every tap reads `rows[r·wp + x0 + off..][..$lanes·$vecs]` with `r < C·K·S` (its
            // slot `< K`) and `off ≤ (K − 1) / S` (the last row may end short of `wp`: the
            // Winograd products' rows interleave): one check here instead of two per tap (their
            // compares and branches left the FMA pipes short of issue slots on Zen 3).
            let span = $lanes * $vecs;
            assert!(
                t.slots[..K].iter().all(|&s| s < K)
                    && t.x0 + (K - 1) / S + span <= t.wp
                    && (t.inputs * K * S - 1) * t.wp + t.x0 + (K - 1) / S + span <= t.rows.len(),
                "conv2d tile outside its scratch rows"
            );
            let mut acc: [[$v; $vecs]; $co] = [[$zero; $vecs]; $co];
            for c in 0..t.inputs {
                let wc = &t.weights[c * K * K * BLOCK..][..(K * K - 1) * BLOCK + $co];
                for i in 0..K {
                    for j in 0..K {
                        let (r, off) = tap::<K, S>(c, t.slots[i], j);
                        // SAFETY: in bounds by the check above.
                        let xs = unsafe { t.rows.as_ptr().add(r * t.wp + t.x0 + off) };
                        let mut x: [$v; $vecs] = [$zero; $vecs];
                        for (v, xv) in x.iter_mut().enumerate() {
                            // SAFETY: `xs` starts `span` readable f32s (the check above).
                            *xv = unsafe { $load(xs.add(v * $lanes)) };
                        }
                        let wt = &wc[(i * K + j) * BLOCK..][..$co];
                        for (a, &w) in acc.iter_mut().zip(wt) {
                            let w = $set1(w);
                            for (s, &xv) in a.iter_mut().zip(&x) {
                                *s = $fma(w, xv, *s);
                            }
                        }
                    }
                }
            }
            for (o, a) in out.iter_mut().zip(&acc) {
                for (v, &s) in a.iter().enumerate() {
                    // SAFETY: `o` holds `$vecs` vectors of `$lanes` f32s.
                    unsafe { $store(o.as_mut_ptr().add(v * $lanes), s) };
                }
            }
        }

        #[target_feature(enable = $feat)]
        pub(super) fn $rows(job: impl Rows) {
            job.rows::<$co, { $lanes * $vecs }>(|t, out| match (t.k, t.stride) {
                (1, 1) => $tile::<1, 1>(t, out),
                (1, _) => $tile::<1, 2>(t, out),
                (2, _) => $tile::<2, 1>(t, out),
                (_, 1) => $tile::<3, 1>(t, out),
                _ => $tile::<3, 2>(t, out),
            })
        }
    };
}

/// The register tiles in AVX-512 and AVX2 intrinsics.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod x86 {
    use super::{tap, Rows, Tile, BLOCK};
    use core::arch::x86_64::*;

    simd_tile!(
        tile_avx512,
        rows_avx512,
        "avx512f,fma",
        __m512,
        16,
        8,
        2,
        _mm512_setzero_ps(),
        _mm512_loadu_ps,
        _mm512_set1_ps,
        _mm512_fmadd_ps,
        _mm512_storeu_ps
    );
    simd_tile!(
        tile_avx2,
        rows_avx2,
        "avx2,fma",
        __m256,
        8,
        4,
        2,
        _mm256_setzero_ps(),
        _mm256_loadu_ps,
        _mm256_set1_ps,
        _mm256_fmadd_ps,
        _mm256_storeu_ps
    );
}

/// The register tile in NEON intrinsics (every AArch64 core has NEON and its FMA): the
/// portable tile compiled to scalar `fmadd`s with the accumulators on the stack.
#[cfg(target_arch = "aarch64")]
#[allow(unsafe_code)]
mod arm {
    use super::{tap, Rows, Tile, BLOCK};
    use core::arch::aarch64::*;

    /// `w·x + acc`, one rounding.
    #[inline]
    #[target_feature(enable = "neon")]
    fn fma(w: float32x4_t, x: float32x4_t, acc: float32x4_t) -> float32x4_t {
        vfmaq_f32(acc, w, x)
    }

    simd_tile!(
        tile_neon,
        rows_neon,
        "neon",
        float32x4_t,
        4,
        4,
        4,
        vdupq_n_f32(0.0),
        vld1q_f32,
        vdupq_n_f32,
        fma,
        vst1q_f32
    );
}

/// `acc += w · x`, one fused multiply-add per lane.
#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
#[inline(always)]
fn axpy<const N: usize>(acc: &mut [f32; N], w: f32, x: &[f32; N]) {
    for i in 0..N {
        acc[i] = fma(w, x[i], acc[i]);
    }
}

/// `a·b + c` rounded once: the hardware instruction where the target or the dispatched copy
/// has one, so every copy gives the same bits.
#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
#[inline(always)]
fn fma(a: f32, b: f32, c: f32) -> f32 {
    #[cfg(any(test, feature = "std"))]
    {
        a.mul_add(b, c)
    }
    #[cfg(not(any(test, feature = "std")))]
    {
        libm::fmaf(a, b, c)
    }
}
