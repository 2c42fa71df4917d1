//! The bundle's aggregator graphs as a `dv-core` [`Aggregator`]: the plan inputs, the peeled
//! layers around each graph run, and the regression in bands of rows.

use super::Plans;
use crate::bands::*;
use crate::bundle::LEVELS;
use crate::error::{Error, Result};
use crate::graph::Planned;
use crate::peel::{Feed, FirstLayer, PeeledInput};
use crate::run::{self as graph, Plan};
use dv_core::volume::{VolumeData, VolumeView};
use dv_core::{Aggregator, Grid, Pixels};
use std::time::{Duration, Instant};
use tract_linalg::multithread::Executor;
use tract_nnef::prelude::{TValue, TVec, Tensor};

/// The bundle's graphs as a `dv-core` aggregator for one size.
pub(super) struct Graphs<'p> {
    pub(super) plans: &'p Plans,
    pub(super) base_file: &'p str,
    pub(super) agg_file: &'p str,
    pub(super) executor: &'p Option<Executor>,
    pub(super) threads: usize,
    pub(super) lean_heap: bool,
    pub(super) shape: [usize; 5],
    pub(super) base_time: Duration,
    pub(super) passes: Vec<Duration>,
    pub(super) regress_time: Duration,
    pub(super) head_time: Duration,
    /// Time in the peeled 3×3×3 convolutions before the phase convolutions.
    pub(super) phases_time: Duration,
    pub(super) pointwise_time: Duration,
    pub(super) down_time: Duration,
}

impl Graphs<'_> {
    /// The plan's inputs: the volume, the filter and the outputs of the layers `dv-core`
    /// computes for it, in the order of `feeds`.
    fn inputs(&mut self, plan: &Plan, feeds: &[Feed], v: &VolumeView<'_>, w: Option<&[f32]>) -> Result<TVec<TValue>> {
        let [_, _, levels, rows, cols] = self.shape;
        let mut values: TVec<TValue> = TVec::new();
        for (i, feed) in feeds.iter().enumerate() {
            let value = match (feed, w) {
                (Feed::Input(0), _) => match v.data() {
                    VolumeData::F16(d) => graph::input(plan, i, &self.shape, d)?,
                    VolumeData::F32(d) => graph::input(plan, i, &self.shape, d)?,
                },
                (Feed::Input(1), Some(w)) => graph::input(plan, i, &[1, 1, levels, rows, cols], w)?,
                (Feed::Input(n), _) => return Err(Error::Input(format!("aggregator graph input {n} unknown"))),
                (Feed::Layer(p), _) => match p.source {
                    None => self.layer(p, v, w)?,
                    // Another peeled layer's output, computed before it (a lower index).
                    Some(j) => {
                        let bad = |e: String| Error::Input(format!("peeled layer {i}'s input {j}: {e}"));
                        let t = values.get(j).ok_or_else(|| bad("not computed yet".into()))?;
                        let [_, c, l, h, w] = t.shape()[..] else {
                            return Err(bad("not 5-D".into()));
                        };
                        let view = t.try_as_plain_ram().map_err(|e| bad(e.to_string()))?;
                        let data = view.as_slice::<f32>().map_err(|e| bad(e.to_string()))?;
                        let x = VolumeView::new(VolumeData::F32(data), c, l, h, w)?;
                        self.layer(p, &x, None)?
                    }
                },
            };
            values.push(value.into());
        }
        Ok(values)
    }

    /// A peeled layer's output ([`PeeledInput::run`]), its time counted.
    fn layer(&mut self, p: &PeeledInput, v: &VolumeView<'_>, w: Option<&[f32]>) -> Result<Tensor> {
        let t0 = Instant::now();
        let t = p.run(v, w, self.threads)?;
        *match p.layer {
            FirstLayer::Pointwise => &mut self.pointwise_time,
            FirstLayer::Down => &mut self.down_time,
        } += t0.elapsed();
        Ok(t)
    }

    /// The cost from a graph's output: the output itself, or the features its peeled head
    /// turns into the cost ([`PeeledHead::run`](crate::peel::PeeledHead::run)), or the phases its peeled top does
    /// ([`PeeledTop::run`](crate::peel::PeeledTop::run)).
    fn cost(
        &mut self,
        file: &str,
        planned: &Planned,
        out: TVec<TValue>,
        vw: (&VolumeView<'_>, Option<&[f32]>),
        cost: &mut [f32],
    ) -> Result<()> {
        let [.., rows, cols] = self.shape;
        let Some(head) = &planned.head else {
            let mut v = Vec::with_capacity(cost.len());
            graph::output_into(file, &out[0], &[1, 1, LEVELS, rows, cols], &mut v)?;
            cost.copy_from_slice(&v);
            return Ok(());
        };
        let t0 = Instant::now();
        let dims = (LEVELS, rows, cols);
        let phases_time = match &planned.top {
            None => {
                head.run(file, &out[0], dims, cost, self.threads)?;
                Duration::ZERO
            }
            Some(top) => top.run(head.head()?, file, out, vw, dims, cost, self.threads)?,
        };
        self.phases_time += phases_time;
        self.head_time += t0.elapsed() - phases_time;
        Ok(())
    }
}

impl Aggregator for Graphs<'_> {
    type Error = Error;

    fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<()> {
        let t0 = Instant::now();
        let plans = self.plans;
        let planned = &plans.base;
        let inputs = self.inputs(&planned.plan, &planned.feeds, v, None)?;
        let out = graph::run(&planned.plan, self.base_file, self.executor, inputs, self.lean_heap)?;
        self.cost(self.base_file, planned, out, (v, None), cost)?;
        self.base_time = t0.elapsed();
        Ok(())
    }

    fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<()> {
        let t0 = Instant::now();
        let plans = self.plans;
        let planned = &plans.aggregator;
        let inputs = self.inputs(&planned.plan, &planned.feeds, v, Some(w))?;
        let out = graph::run(&planned.plan, self.agg_file, self.executor, inputs, self.lean_heap)?;
        self.cost(self.agg_file, planned, out, (v, Some(w)), cost)?;
        self.passes.push(t0.elapsed());
        Ok(())
    }

    /// The fused regression split into one band of rows per thread (`Options::threads`; the
    /// graph runs use the same count). Pixels are independent, so the result is bit-identical
    /// to one band.
    fn regress<const L: usize>(
        &mut self,
        cost: &[f32],
        grid: Grid,
        pixels: Pixels,
        disparity: &mut [f32],
        uncertainty: Option<&mut [f32]>,
    ) -> std::result::Result<(), dv_core::Error> {
        let t0 = Instant::now();
        let (height, width) = (pixels.rows(grid), pixels.cols(grid));
        let bands = self.threads.clamp(1, height);
        let whole = |len: usize| len == height * width;
        let r = if bands == 1 || !whole(disparity.len()) || !uncertainty.as_ref().is_none_or(|u| whole(u.len())) {
            // One band (or wrong lengths, which this call reports).
            dv_core::regress::regress_rows::<L>(cost, grid, pixels, 0..height, disparity, uncertainty)
        } else {
            let band = height.div_ceil(bands) * width;
            let mut u_bands = uncertainty.map(|u| u.chunks_mut(band));
            std::thread::scope(|s| {
                let jobs: Vec<_> = disparity
                    .chunks_mut(band)
                    .enumerate()
                    .map(|(i, d)| {
                        let u = u_bands.as_mut().and_then(Iterator::next);
                        let first = i * band / width;
                        let rows = first..first + d.len() / width;
                        s.spawn(move || dv_core::regress::regress_rows::<L>(cost, grid, pixels, rows, d, u))
                    })
                    .collect();
                join_bands(jobs).map(drop)
            })
        };
        self.regress_time += t0.elapsed();
        r
    }
}
