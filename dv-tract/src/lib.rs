//! # dv-tract
//!
//! The runtime that loads a DiffuVolume model bundle (DESIGN §4) and runs it through tract,
//! driving the [`dv_core`] sampler. Work in progress (issue 4).

pub use dv_core;
#[cfg(feature = "onnx")]
pub use tract_onnx;
