//! Run-time choice of the instruction set for the hot loops.

/// Defines `fn $name($arg: $ty)`, which calls the `#[inline(always)]` kernel `$kernel` on
/// `$arg` compiled for AVX-512F or AVX2 when the CPU has them (x86-64 with `std`, which
/// run-time detection needs), and for the baseline the crate is built for otherwise. No FMA
/// is enabled and the kernels do not reassociate, so every copy gives the same bits; the
/// wider instruction sets only widen the vectors.
macro_rules! simd_dispatch {
    ($(#[$m:meta])* fn $name:ident $(<const $g:ident: usize>)? ($arg:ident: $ty:ty) => $kernel:ident) => {
        $(#[$m])*
        fn $name $(<const $g: usize>)? ($arg: $ty) {
            #[cfg(all(feature = "std", target_arch = "x86_64"))]
            {
                #[target_feature(enable = "avx512f,avx2")]
                fn avx512 $(<const $g: usize>)? ($arg: $ty) {
                    $kernel $(::<$g>)? ($arg)
                }
                #[target_feature(enable = "avx2")]
                fn avx2 $(<const $g: usize>)? ($arg: $ty) {
                    $kernel $(::<$g>)? ($arg)
                }
                if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX-512F and AVX2, the features `avx512` enables.
                    #[allow(unsafe_code)]
                    unsafe {
                        avx512 $(::<$g>)? ($arg)
                    };
                    return;
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU has AVX2, the only feature `avx2` enables.
                    #[allow(unsafe_code)]
                    unsafe {
                        avx2 $(::<$g>)? ($arg)
                    };
                    return;
                }
            }
            $kernel $(::<$g>)? ($arg)
        }
    };
}

pub(crate) use simd_dispatch;
