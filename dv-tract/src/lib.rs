//! # dv-tract
//!
//! Runs DiffuVolume model bundles (DESIGN §4) through tract and drives the [`dv_core`]
//! sampler: bundle loading and validation ([`Bundle`]), and a frame [`Pipeline`] that pads,
//! normalises, encodes, builds the f16 cost volume, runs the base and filtered aggregator
//! graphs and crops the result.
//!
//! ```no_run
//! use dv_tract::{Bundle, Image, Options, Pipeline};
//! let bundle = Bundle::load("models/bundle")?;
//! let config = bundle.default_config();
//! let mut pipeline = Pipeline::new(bundle, Options::default())?;
//! let (w, h) = (320, 128);
//! let (left, right) = (vec![0u8; w * h * 3], vec![0u8; w * h * 3]);
//! let out = pipeline.run(&Image::new(w, h, &left), &Image::new(w, h, &right), &config, 0)?;
//! assert_eq!(out.disparity.len(), w * h);
//! # Ok::<(), dv_tract::Error>(())
//! ```

pub mod alloc;
mod bands;
pub mod bundle;
#[cfg(feature = "onnx")]
pub mod convert;
pub mod error;
mod graph;
mod peel;
pub mod pipeline;
pub mod precision;
mod run;
pub mod warm;

pub use bundle::{Bundle, Manifest, LEVELS};
#[cfg(feature = "onnx")]
pub use convert::to_nnef;
pub use dv_core;
pub use error::{Error, Result};
pub use pipeline::{Image, Limit, MemoryPolicy, Options, Output, Pipeline, Retain, Step, Timings};
pub use precision::Precision;
pub use warm::WarmStart;
