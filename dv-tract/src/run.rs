//! Running a plan: its inputs in, its outputs out, and the heap and vector state around a run.

use crate::error::{graph_err, Error, Result};
use std::sync::Arc;
use tract_nnef::prelude::*;

/// A runnable plan.
pub(crate) type Plan = Arc<TypedRunnableModel>;

/// Runs a plan on `executor`'s threads (`None`: the calling thread only).
pub(crate) fn run(
    plan: &Plan,
    file: &str,
    executor: &Option<tract_linalg::multithread::Executor>,
    inputs: TVec<TValue>,
    trim_heap: bool,
) -> Result<TVec<TValue>> {
    if trim_heap {
        // The previous run's freed tensors lie in holes glibc keeps resident; the next run's
        // peak would stack on them (`MemoryPolicy::lean_heap`).
        crate::alloc::trim_heap();
    }
    let go = || plan.run(inputs).map_err(|e| graph_err(file, e));
    let out = match executor {
        Some(ex) => tract_linalg::multithread::multithread_tract_scope(ex.clone(), go),
        None => go(),
    };
    clear_upper_vector_state();
    out
}

/// tract's x86 kernels (AVX2 / AVX-512 assembly) return with the upper halves of the vector
/// registers dirty. Until a `vzeroupper`, every SSE instruction of the code that follows — our
/// volume construction, filter and regression, compiled for baseline x86-64 — carries a false
/// dependency on them: measured 24x slower volume construction after a graph run (380 ms →
/// 16 ms at 320x240, `dv bench`). Clearing the state after each graph run fixes that.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
fn clear_upper_vector_state() {
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX (checked above), and vzeroupper only zeroes bits 128 and up of
        // the vector registers, which hold no live value here: code built for the SSE baseline
        // never reads them.
        unsafe { core::arch::x86_64::_mm256_zeroupper() };
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn clear_upper_vector_state() {}

/// Copies a graph output into `out` as f32 (casting f16 outputs), checking its shape.
pub(crate) fn output_into(file: &str, v: &TValue, want: &[usize], out: &mut Vec<f32>) -> Result<()> {
    if v.shape() != want {
        return Err(Error::Interface {
            file: file.into(),
            message: format!("output shape {:?}, expected {want:?}", v.shape()),
        });
    }
    let t = v.cast_to::<f32>().map_err(|e| graph_err(file, e))?;
    let view = t.to_plain_array_view::<f32>().map_err(|e| graph_err(file, e))?;
    out.clear();
    out.extend(view.iter().copied());
    Ok(())
}

/// A graph output as an f32 slice, checking its type and shape.
pub(crate) fn output_f32<'v>(file: &str, v: &'v TValue, want: &[usize]) -> Result<&'v [f32]> {
    if v.shape() != want || v.datum_type() != f32::datum_type() {
        return Err(Error::Interface {
            file: file.into(),
            message: format!("output {:?} {:?}, expected f32 {want:?}", v.datum_type(), v.shape()),
        });
    }
    v.try_as_plain_ram()
        .and_then(|p| p.as_slice::<f32>())
        .map_err(|e| graph_err(file, e))
}

/// A tensor of `shape` from `data`, cast to the datum type the plan's input `i` expects (f32 or
/// f16): the stored f16 volume goes to an f16 plan without conversion.
pub(crate) fn input<T: Datum + Copy>(plan: &Plan, i: usize, shape: &[usize], data: &[T]) -> Result<Tensor> {
    let t = Tensor::from_shape(shape, data).map_err(|e| Error::Input(format!("tensor {shape:?}: {e}")))?;
    let dt = plan
        .model()
        .input_fact(i)
        .map(|f| f.datum_type)
        .unwrap_or(T::datum_type());
    if dt == T::datum_type() {
        return Ok(t);
    }
    t.cast_to_dt(dt)
        .map(|c| c.into_owned())
        .map_err(|e| Error::Input(format!("tensor {shape:?} to {dt:?}: {e}")))
}
