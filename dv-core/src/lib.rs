//! # dv-core
//!
//! The DiffuVolume reverse process (Zheng et al., IJCV) as exact, `no_std`, allocation-free
//! Rust: noise schedule, two-hot discretisation, the volume filter, DDIM update, volume
//! renewal, dense integration, the fused upsample + softmax + soft-argmin regression, cost
//! volume construction, seeded noise and stereo metrics. The backbone plugs in through the
//! [`Aggregator`] trait; every buffer comes from the caller through a [`Workspace`].
//!
//! ```
//! use dv_core::{Aggregator, Grid, Pcg32, Preset, Sampler, TimeBias, VolumeData, VolumeView, Workspace, T};
//!
//! const L: usize = 48;
//! /// A toy backbone whose cost peaks at bin 10 everywhere, a little sharper where W agrees.
//! struct Toy;
//! impl Aggregator for Toy {
//!     type Error = core::convert::Infallible;
//!     fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<(), Self::Error> {
//!         for (i, c) in cost.iter_mut().enumerate() {
//!             let l = (i / v.cells()) as f32;
//!             *c = -4.0 * (l - 10.0).powi(2);
//!         }
//!         Ok(())
//!     }
//!     fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<(), Self::Error> {
//!         self.base(v, cost)?;
//!         for (c, w) in cost.iter_mut().zip(w) { *c += w; }
//!         Ok(())
//!     }
//! }
//!
//! let grid = Grid::new(4, 6)?;                          // a 16×24 image
//! let volume_data = vec![0.0f32; 1 * L * grid.cells()]; // C = 1 (the toy ignores it)
//! let volume = VolumeView::new(VolumeData::F32(&volume_data), 1, L, grid.h(), grid.w())?;
//! let bias = vec![[0.0f32; L]; T];                      // b(t) = 0
//! let config = Preset::AcvnetSceneflow.config();
//! let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&bias)?)?;
//! let mut slab = vec![0.0f32; Workspace::<L>::len(grid, &config)];
//! let mut ws = Workspace::<L>::new(grid, &config, &mut slab)?;
//! sampler.run(&volume, &mut Toy, &mut Pcg32::new(7), &mut ws)?;
//! // Bin 10 sits at 4·10 + 1.5 px after the align_corners=False upsampling (DESIGN §1.2);
//! // the filter term nudges the filtered passes by under half a pixel.
//! let d = ws.disparity()[0];
//! assert!((d - 41.5).abs() < 0.5, "{d}");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Modules follow the paper's concepts: [`schedule`], [`twohot`], [`filter`], [`ddim`],
//! [`renewal`], [`integrate`], [`regress`], [`volume`], [`noise`], [`metrics`], and the loop
//! in [`sampler`], configured by [`config`]; [`simd`] is the one run-time choice of
//! instruction set. The network's layers (convolutions and the fused aggregator top) are
//! not here: they are the `dv-kernels` crate's.
#![cfg_attr(not(any(test, feature = "std")), no_std)]

pub mod config;
pub mod ddim;
pub mod error;
pub mod filter;
pub mod grid;
pub mod integrate;
pub mod metrics;
pub mod noise;
pub mod regress;
pub mod renewal;
pub mod sampler;
pub mod schedule;
pub mod simd;
pub mod twohot;
pub mod volume;
pub mod workspace;

pub use config::{Config, EpsFrom, Preset, Start};
pub use error::{Error, SampleError};
pub use filter::TimeBias;
pub use grid::{Grid, Map, Pixels, DOWNSAMPLE};
pub use metrics::Metrics;
pub use noise::{NoiseSource, Pcg32, Replay};
pub use renewal::Renewal;
pub use sampler::{Aggregator, Budget, MaxSteps, Sampler, StepReport, Unlimited};
pub use schedule::{Schedule, MAX_STEPS, T};
pub use volume::{Features, Recipe, VolumeData, VolumeView};
pub use workspace::Workspace;
