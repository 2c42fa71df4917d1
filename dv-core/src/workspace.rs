//! Every per-frame buffer, carved out of one caller-provided f32 slab: the frame path
//! allocates nothing, and a bare-metal user can hand in a `static` array.

use crate::config::Config;
use crate::error::{check_len, Error};
use crate::grid::Grid;
use crate::renewal::Value;

/// The sampler's buffers for one image size (and `L` levels).
pub struct Workspace<'a, const L: usize> {
    pub(crate) grid: Grid,
    pub(crate) state: &'a mut [f32],
    pub(crate) filter: &'a mut [f32],
    pub(crate) cost: &'a mut [f32],
    pub(crate) noise: &'a mut [f32],
    pub(crate) chain: &'a mut [f32],
    pub(crate) reduced: &'a mut [f32],
    pub(crate) reduced_base: &'a mut [f32],
    pub(crate) reliable: &'a mut [f32],
    pub(crate) base: &'a mut [f32],
    /// Whether the last run regressed the base at every pixel (else at the cell centres, or
    /// not at all).
    pub(crate) base_full: bool,
    pub(crate) step_disparity: &'a mut [f32],
    pub(crate) uncertainty: &'a mut [f32],
    pub(crate) output: &'a mut [f32],
}

/// Element counts of the slab's parts, in carving order.
fn parts<const L: usize>(grid: Grid, config: &Config) -> [usize; 12] {
    let volume = L * grid.cells();
    let chain = match config.renewal.map(|r| r.value) {
        Some(Value::QSampleChain) => volume,
        _ => 0,
    };
    let (c, p) = (grid.cells(), grid.pixels());
    [volume, volume, volume, volume, chain, c, c, c, p, p, p, p]
}

impl<'a, const L: usize> Workspace<'a, L> {
    /// f32 elements of the slab needed for `grid` and `config`.
    pub fn len(grid: Grid, config: &Config) -> usize {
        parts::<L>(grid, config).iter().sum()
    }

    /// Bytes of the slab needed for `grid` and `config`.
    pub fn bytes(grid: Grid, config: &Config) -> usize {
        Self::len(grid, config) * core::mem::size_of::<f32>()
    }

    /// Carves the buffers out of `slab`, which must have exactly [`Workspace::len`] elements.
    pub fn new(grid: Grid, config: &Config, slab: &'a mut [f32]) -> Result<Self, Error> {
        check_len("workspace", slab.len(), Self::len(grid, config))?;
        let [n0, n1, n2, n3, n4, n5, n6, n7, n8, n9, n10, _] = parts::<L>(grid, config);
        let (state, rest) = slab.split_at_mut(n0);
        let (filter, rest) = rest.split_at_mut(n1);
        let (cost, rest) = rest.split_at_mut(n2);
        let (noise, rest) = rest.split_at_mut(n3);
        let (chain, rest) = rest.split_at_mut(n4);
        let (reduced, rest) = rest.split_at_mut(n5);
        let (reduced_base, rest) = rest.split_at_mut(n6);
        let (reliable, rest) = rest.split_at_mut(n7);
        let (base, rest) = rest.split_at_mut(n8);
        let (step_disparity, rest) = rest.split_at_mut(n9);
        let (uncertainty, output) = rest.split_at_mut(n10);
        Ok(Workspace {
            grid,
            state,
            filter,
            cost,
            noise,
            chain,
            reduced,
            reduced_base,
            reliable,
            base,
            base_full: false,
            step_disparity,
            uncertainty,
            output,
        })
    }

    /// The grid this workspace was sized for.
    pub fn grid(&self) -> Grid {
        self.grid
    }

    /// The integrated disparity of the last run (full resolution, pixels).
    pub fn disparity(&self) -> &[f32] {
        self.output
    }

    /// The last step's uncertainty (mean absolute deviation, pixels).
    pub fn uncertainty(&self) -> &[f32] {
        self.uncertainty
    }

    /// The base network's full-resolution disparity of the last run, when it was computed:
    /// [`Sampler::run`](crate::Sampler::run) regresses the base at every pixel only when
    /// integration weighs it (the start and renewal read the cell centres alone), and
    /// [`Sampler::run_observed`](crate::Sampler::run_observed) whenever the configuration
    /// uses the base. `None` otherwise.
    pub fn base_disparity(&self) -> Option<&[f32]> {
        self.base_full.then_some(&*self.base)
    }

    /// The reliability mask of the last run (`h·w`, 1.0 = reliable).
    pub fn reliable(&self) -> &[f32] {
        self.reliable
    }
}
