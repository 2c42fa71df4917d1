//! The one run-time choice of instruction set for every hot loop of the workspace: dv-core's
//! own (regression, volume, noise, through the `simd_dispatch!` macro) and
//! `dv-kernels`' register tiles (which match on [`level`]).
//!
//! Every copy of a kernel sums in one order, so each level gives the same bits: the wider
//! instruction sets only widen the vectors (DESIGN.md §7, determinism).

/// The widest instruction set the hot loops may use on this CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// x86-64 with AVX-512F, AVX2 and FMA.
    Avx512,
    /// x86-64 with AVX2 and FMA.
    Avx2,
    /// What the crate was compiled for: SSE2 on x86-64, NEON on AArch64, scalar elsewhere
    /// (and on x86-64 without `std`, which run-time detection needs).
    Baseline,
}

/// The level this CPU supports (`std` on x86-64 asks the CPU; the answer is cached by `std`).
#[inline]
pub fn level() -> Level {
    #[cfg(all(any(test, feature = "std"), target_arch = "x86_64"))]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return if std::is_x86_feature_detected!("avx512f") {
                Level::Avx512
            } else {
                Level::Avx2
            };
        }
    }
    Level::Baseline
}

/// Defines `fn $name($arg: $ty)`, which calls the `#[inline(always)]` kernel `$kernel` on
/// `$arg` compiled for the [`level`] the CPU has: AVX-512F or AVX2 on x86-64, the crate's
/// baseline otherwise. No FMA is enabled and the kernels do not reassociate, so every copy
/// gives the same bits.
#[doc(hidden)]
#[macro_export]
macro_rules! simd_dispatch {
    ($(#[$m:meta])* fn $name:ident $(<const $g:ident: usize>)? ($arg:ident: $ty:ty) => $kernel:ident) => {
        $(#[$m])*
        fn $name $(<const $g: usize>)? ($arg: $ty) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2")]
                fn avx512 $(<const $g: usize>)? ($arg: $ty) {
                    $kernel $(::<$g>)? ($arg)
                }
                #[target_feature(enable = "avx2")]
                fn avx2 $(<const $g: usize>)? ($arg: $ty) {
                    $kernel $(::<$g>)? ($arg)
                }
                match $crate::simd::level() {
                    $crate::simd::Level::Avx512 => {
                        // SAFETY: the CPU has AVX-512F and AVX2, the features `avx512` enables.
                        #[allow(unsafe_code)]
                        unsafe {
                            avx512 $(::<$g>)? ($arg)
                        };
                        return;
                    }
                    $crate::simd::Level::Avx2 => {
                        // SAFETY: the CPU has AVX2, the only feature `avx2` enables.
                        #[allow(unsafe_code)]
                        unsafe {
                            avx2 $(::<$g>)? ($arg)
                        };
                        return;
                    }
                    $crate::simd::Level::Baseline => {}
                }
            }
            $kernel $(::<$g>)? ($arg)
        }
    };
}
