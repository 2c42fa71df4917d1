//! # dv-tract
//!
//! The runtime that loads a DiffuVolume model bundle (DESIGN §4) and runs it through tract,
//! driving the [`dv_core`] sampler. **Not implemented yet** (issue 4): this crate currently
//! only re-exports `dv-core` so the workspace layout is in place.

pub use dv_core;
