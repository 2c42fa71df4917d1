//! One frame: pad → normalise → encoder → f16 cost volume → base pass → DiffuVolume sampler
//! (its filtered passes run the aggregator graph) → crop. Tract plans are built once per
//! padded input size and cached.

use crate::bundle::{Bundle, LEVELS};
use crate::error::{Error, Result};
use crate::graph::{
    self, Feed, FirstLayer, Graph, PeeledConvs, PeeledInput, PeeledPhases, Plan, Planned, Precision, Value,
};
use dv_core::config::Config;
use dv_core::volume::{build_channels, Features, VolumeData, VolumeView};
use dv_core::{Aggregator, Grid, NoiseSource, Pcg32, Pixels, Sampler, TimeBias, Workspace};
use half::f16;
use std::collections::HashMap;
use std::time::{Duration, Instant};
use tract_linalg::multithread::Executor;
use tract_nnef::prelude::{tvec, TValue, TVec, Tensor};

/// A rectified RGB image, 8 bits per channel, interleaved, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Image<'a> {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width·height·3` bytes.
    pub rgb: &'a [u8],
}

impl<'a> Image<'a> {
    /// An image of `width × height` RGB8 pixels (checked when a frame runs).
    pub fn new(width: usize, height: usize, rgb: &'a [u8]) -> Self {
        Image { width, height, rgb }
    }
}

/// Runtime options.
#[derive(Debug, Clone)]
pub struct Options {
    /// Refuse frames whose estimated working memory exceeds this many MB.
    pub memory_limit_mb: usize,
    /// Keep every step's disparity in the output.
    pub keep_steps: bool,
    /// Graph precision.
    pub precision: Precision,
    /// Threads for tract's matrix products (1: the calling thread only).
    pub threads: usize,
    /// Leave every layer of the aggregator graphs in tract: a trailing one-channel 3×3×3
    /// convolution is otherwise run by `dv_kernels::cost_head`, a 1×1×1 convolution of the volume by
    /// `dv_kernels::pointwise` and a stride-2 3×3×3 one (with the stride-1 ones behind it) by
    /// `dv_kernels::conv3d` (same result within f32 rounding; for comparisons).
    pub layers_in_graph: bool,
    /// Keep peak RSS near the live heap: [`Pipeline::new`] has the C heap map blocks of 2 MB
    /// and more straight from the OS ([`crate::alloc::map_large_blocks`], process-wide) and
    /// each graph run starts by handing free heap pages back ([`crate::alloc::trim_heap`]).
    /// glibc otherwise keeps earlier runs' freed tensors resident and the next run's peak
    /// stacks on them (640×480, 1 thread: 127 instead of 163 MB, frames within a few %). No
    /// effect where the C library has neither call (musl: the static builds).
    pub lean_heap: bool,
}

/// The C heap's mmap threshold under [`Options::lean_heap`]: fixed, so glibc stops raising
/// it (and its trim threshold with it) after large frees, and low, so tract's per-run tensors
/// of a few MB (at 640×480 its 8.4 MB `Pad` outputs) are mapped and unmapped whole instead
/// of fragmenting the heap (640×480, peak RSS on one / two threads: 32 MB gave 147–167 /
/// 161–166 MB, 4 MB 122 / 123 MB, frames alike). 2 MB rather than 4 so that the encoder's
/// 2–4 MB tensors are mapped on their own and get huge pages (`alloc::HUGE_BLOCK`): the
/// encoder 33 against 42 ms on one thread, peak RSS 6 MB lower (dv-cli/README.md,
/// "Allocator").
const LEAN_HEAP_MMAP_BYTES: usize = 2 << 20;

// Blocks marked for huge pages must be mapped on their own (`alloc::HUGE_BLOCK`).
const _: () = assert!(LEAN_HEAP_MMAP_BYTES <= crate::alloc::HUGE_BLOCK);

/// Most threads accepted by [`Options::threads`].
pub const MAX_THREADS: usize = 256;

impl Default for Options {
    fn default() -> Self {
        Options {
            memory_limit_mb: 1024,
            keep_steps: false,
            precision: Precision::F32,
            threads: 1,
            layers_in_graph: false,
            lean_heap: true,
        }
    }
}

/// How far a frame's DDIM schedule may run (anytime inference, DESIGN §1.7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Limit {
    /// Every step of the configuration.
    #[default]
    Full,
    /// At most this many steps (0: the base pass alone): a deadline's deterministic twin.
    Steps(usize),
    /// As many steps as fit in this time since the frame started (planning excluded); the
    /// base pass always runs, and a frame is late by at most one step's time.
    Deadline(Duration),
}

/// [`Limit::Deadline`] as a sampler budget: another step while the time so far plus the
/// longest pass-to-pass interval of the frame fits.
struct DeadlineBudget {
    limit: Duration,
    /// The frame's start, planning excluded (the deadline's zero).
    start: Instant,
    /// The sampler's start, then the last question.
    last: Instant,
    longest: Duration,
}

impl dv_core::Budget for DeadlineBudget {
    fn another(&mut self, _done: usize) -> bool {
        let now = Instant::now();
        self.longest = self.longest.max(now - self.last);
        self.last = now;
        now - self.start + self.longest <= self.limit
    }
}

/// Wall time of each stage of the last frame.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    /// Planning (only on the first frame of a size).
    pub plan: Duration,
    /// Padding and normalisation.
    pub prepare: Duration,
    /// Encoder graph.
    pub encoder: Duration,
    /// The encoder's layers run in `dv_kernels::conv2d` (part of `encoder`; all of them for the
    /// reference encoder).
    pub encoder_convs: Duration,
    /// Cost-volume construction (dv-core).
    pub volume: Duration,
    /// Base aggregator graph.
    pub base: Duration,
    /// Each filtered aggregator graph run.
    pub passes: Vec<Duration>,
    /// All fused regressions of the frame (dv-core, on `threads` threads).
    pub regress: Duration,
    /// All aggregator heads run in `dv_kernels::cost_head`, with the peeled tops around them
    /// (`dv_kernels::AggregatorTop`: the interleave, skip and ReLUs, and the phase convolutions
    /// made level by level inside it); part of `base` and `passes`.
    pub head: Duration,
    /// All aggregator skip convolutions run in `dv_kernels::pointwise` (part of `base` and
    /// `passes`).
    pub pointwise: Duration,
    /// All aggregator first strided convolutions, and the stride-1 ones peeled with them, run
    /// in `dv_kernels::conv3d` (part of `base` and `passes`).
    pub down: Duration,
    /// All aggregator 3×3×3 convolutions before the peeled phase convolutions, run in
    /// `dv_kernels::Winograd3d` (part of `base` and `passes`; not in `head`). The phase
    /// convolutions themselves (`dv_kernels::PhaseConv`) run level by level inside the top, so
    /// their time is in `head`.
    pub phases: Duration,
    /// The whole sampler (graph runs included).
    pub sampler: Duration,
    /// The whole frame.
    pub total: Duration,
}

impl Timings {
    /// Time outside graph runs (the filter, regression, DDIM, renewal, conversions).
    pub fn outside_graphs(&self) -> Duration {
        let graphs = self.encoder + self.base + self.passes.iter().sum::<Duration>();
        self.total.saturating_sub(graphs + self.plan)
    }

    /// The sampler's time outside its graph runs (filter, regression, DDIM, renewal, noise).
    pub fn sampler_outside(&self) -> Duration {
        let graphs = self.base + self.passes.iter().sum::<Duration>();
        self.sampler.saturating_sub(graphs)
    }
}

/// The result of one frame, cropped to the input size.
#[derive(Debug, Clone)]
pub struct Output {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Disparity (pixels), row-major.
    pub disparity: Vec<f32>,
    /// The last step's uncertainty (pixels).
    pub uncertainty: Vec<f32>,
    /// The base network's disparity, when the frame computed it at every pixel: always for
    /// [`Pipeline::run_base`] and with [`Options::keep_steps`], else only for a configuration
    /// that integrates it (others read it at the cell centres alone, a quarter of the work).
    pub base: Option<Vec<f32>>,
    /// Every DDIM step's record, when [`Options::keep_steps`] is set.
    pub steps: Vec<Step>,
    /// DDIM steps run: the configuration's, or fewer when a [`Limit`] cut the frame short
    /// (0 for [`Pipeline::run_base`]).
    pub steps_done: usize,
    /// Stage timings.
    pub timings: Timings,
}

struct Plans {
    encoder: Planned,
    base: Planned,
    aggregator: Planned,
}

/// A loaded bundle ready to run frames.
///
/// Between frames it keeps, besides the plans of each size it has run, the last frame's f16
/// volume and sampler workspace for reuse (~55 MB at 640×480); drop the pipeline to free them.
pub struct Pipeline {
    bundle: Bundle,
    options: Options,
    encoder: Graph,
    base: Graph,
    aggregator: Graph,
    executor: Option<Executor>,
    plans: HashMap<(usize, usize), Plans>,
    /// The last frame's volume and sampler storage, reused by the next frame: fresh
    /// allocations this large come from the OS each time, and first touching their pages
    /// cost ~15 ms a frame at 640×480 (page faults and kernel zeroing).
    frame_buffers: FrameBuffers,
}

/// Storage a frame needs whole, kept between frames (see `Pipeline::frame_buffers`).
#[derive(Default)]
struct FrameBuffers {
    volume: Vec<f16>,
    slab: Vec<f32>,
}

/// `buf` with exactly `len` elements: its own contents when the length already matches
/// (`zeroed`: then overwritten with zeros), else zeros.
fn reuse<T: Copy + Default>(mut buf: Vec<T>, len: usize, zeroed: bool) -> Vec<T> {
    if buf.len() == len {
        if zeroed {
            buf.fill(T::default());
        }
        return buf;
    }
    buf.clear();
    buf.resize(len, T::default());
    buf
}

/// The bundle's graphs as a `dv-core` aggregator for one size.
struct Graphs<'p> {
    plans: &'p Plans,
    base_file: &'p str,
    agg_file: &'p str,
    executor: &'p Option<Executor>,
    threads: usize,
    lean_heap: bool,
    shape: [usize; 5],
    base_time: Duration,
    passes: Vec<Duration>,
    regress_time: Duration,
    head_time: Duration,
    /// Time in the peeled 3×3×3 convolutions before the phase convolutions.
    phases_time: Duration,
    pointwise_time: Duration,
    down_time: Duration,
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

    /// A peeled layer's output (through the stride-1 convolutions peeled with it), one band
    /// per thread: of output channels for a pointwise layer, of output levels for the 3-D
    /// convolutions (bit-identical to one band either way).
    fn layer(&mut self, p: &PeeledInput, v: &VolumeView<'_>, w: Option<&[f32]>) -> Result<Tensor> {
        let t0 = Instant::now();
        let filter = if p.filtered { w } else { None };
        let mut shape = p.shape.clone();
        if let Some(s) = shape.get_mut(1).filter(|_| !p.then.is_empty()) {
            *s = p.bias.len();
        }
        let mut t = match p.layer {
            FirstLayer::Pointwise => {
                let k = p.pointwise()?;
                let scratch = dv_kernels::Pointwise::scratch_len(v);
                self.bands(&shape, scratch, |ch, out, sc| k.run(v, filter, ch, out, sc))?
            }
            FirstLayer::Down => {
                let k = p.down()?;
                let all = 0..k.outputs();
                self.level_bands(&shape, k.scratch_len(v), |levels, out, sc| {
                    k.run_levels(v, filter, p.relu, (all.clone(), levels), out, sc)
                })?
            }
        };
        for stage in &p.then {
            let k = stage.conv()?;
            let [_, c, l, h, w] = shape[..] else {
                return Err(dv_core::Error::Dimensions("a peeled 3-D layer's output is 5-D").into());
            };
            let bad = |e| Error::Input(format!("a peeled layer's output: {e}"));
            shape[1] = stage.bias.len();
            let next = {
                let view = t.try_as_plain_ram().map_err(bad)?;
                let x = VolumeView::new(VolumeData::F32(view.as_slice::<f32>().map_err(bad)?), c, l, h, w)?;
                let all = 0..k.outputs();
                self.level_bands(&shape, k.scratch_len(&x), |levels, out, sc| {
                    k.run_levels(&x, None, stage.relu, (all.clone(), levels), out, sc)
                })?
            };
            t = next;
        }
        *match p.layer {
            FirstLayer::Pointwise => &mut self.pointwise_time,
            FirstLayer::Down => &mut self.down_time,
        } += t0.elapsed();
        Ok(t)
    }

    /// A tensor of `shape` (`[1, O, …]`) computed by `f` in bands of its `O` channels, `f`
    /// given `scratch` f32s.
    fn bands<F>(&self, shape: &[usize], scratch: usize, f: F) -> Result<Tensor>
    where
        F: Fn(std::ops::Range<usize>, &mut [f32], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
    {
        tensor_of(shape, |out| {
            let per_output = out.len() / shape.get(1).copied().unwrap_or(1).max(1);
            Ok(in_bands(self.threads, out, per_output, scratch, f)?)
        })
    }

    /// A peeled 3-D convolution's output of `shape` (`[1, O, L', h', w']`) computed by `f` in
    /// bands of its output levels, one per thread, `f` given `scratch` f32s: a band reads only
    /// the input levels under it, where bands of output channels would each widen and filter
    /// the whole input volume. Bit-identical to one band (`dv_kernels::Conv3d::run_levels`).
    fn level_bands<F>(&self, shape: &[usize], scratch: usize, f: F) -> Result<Tensor>
    where
        F: Fn(std::ops::Range<usize>, &mut [f32], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
    {
        tensor_of(shape, |out| self.level_bands_into(shape, scratch, out, f))
    }

    /// [`Graphs::level_bands`] into `out` (`shape`'s length; every value is written).
    fn level_bands_into<F>(&self, shape: &[usize], scratch: usize, out: &mut [f32], f: F) -> Result<()>
    where
        F: Fn(std::ops::Range<usize>, &mut [f32], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
    {
        let &[_, o, lo, ho, wo] = shape else {
            return Err(dv_core::Error::Dimensions("a peeled 3-D layer's output is 5-D").into());
        };
        let plane = ho * wo;
        let bands = self.threads.clamp(1, lo.max(1));
        if bands == 1 {
            return Ok(f(0..lo, out, &mut vec![0.0; scratch])?);
        }
        let per = lo.div_ceil(bands);
        let ranges: Vec<_> = (0..lo).step_by(per).map(|l| l..(l + per).min(lo)).collect();
        let parts = std::thread::scope(|s| {
            let f = &f;
            let jobs: Vec<_> = ranges
                .iter()
                .map(|r| {
                    let r = r.clone();
                    s.spawn(move || {
                        let mut part = vec![0.0f32; o * r.len() * plane];
                        f(r, &mut part, &mut vec![0.0; scratch]).map(|()| part)
                    })
                })
                .collect();
            join_bands(jobs)
        })?;
        // Each band holds `[O][its levels][h'][w']`: lay its channels back in place.
        for (r, part) in ranges.iter().zip(&parts) {
            let n = r.len() * plane;
            for (oc, src) in part.chunks_exact(n).enumerate() {
                out[(oc * lo + r.start) * plane..][..n].copy_from_slice(src);
            }
        }
        Ok(())
    }

    /// The input of the phase convolution: the plan's output `x` through the peeled 3×3×3
    /// convolution and ReLU, in bands of output channels (one per thread). The phases
    /// themselves are made level by level as the top reads them ([`Graphs::cost`]). Returns
    /// the output and its `(channels, levels, rows, cols)`.
    fn mid(file: &str, p: &PeeledPhases, x: TValue, threads: usize) -> Result<(Vec<f32>, [usize; 4])> {
        let &[_, c, l, h, w] = &p.input[..] else {
            return Err(dv_core::Error::Dimensions("a peeled 3-D layer's input is 5-D").into());
        };
        let mid = p.mid.conv()?;
        let mut y = vec![0.0f32; mid.outputs() * l * h * w];
        // In bands of output channels, written in place: bands of levels need buffers of their
        // own; a channel band re-reads the whole f32 input (and, in `Winograd3d`, transforms
        // it again).
        let x = graph::output_f32(file, &x, &p.input)?;
        let x = VolumeView::new(VolumeData::F32(x), c, l, h, w)?;
        let per_output = y.len() / mid.outputs().max(1);
        in_bands(threads, &mut y, per_output, mid.scratch_len(&x), |ch, out, sc| {
            mid.run_levels(&x, None, true, (ch, 0..l), out, sc)
        })?;
        Ok((y, [mid.outputs(), l, h, w]))
    }

    /// The cost from a graph's output: the output itself, or the features its peeled head
    /// turns into the cost, or the phases its peeled top (interleave, skip, head) does — in
    /// bands of levels, one per thread (bit-identical to one band).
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
        let mut phases_time = Duration::ZERO;
        let head = head.head()?;
        let plane = rows * cols;
        let dims = (LEVELS, rows, cols);
        let r = match &planned.tail {
            None => {
                let x = graph::output_f32(file, &out[0], &[1, head.channels(), LEVELS, rows, cols])?;
                in_bands(self.threads, cost, plane, 0, |planes, c, _| {
                    head.run(x, dims, planes, c)
                })
            }
            Some(tail) => {
                let top = dv_kernels::AggregatorTop::new(tail.skip.pointwise()?, head)?;
                let (v, w) = vw;
                let filter = if tail.skip.filtered { w } else { None };
                match &tail.phase_convs {
                    None => {
                        let phases = graph::output_f32(file, &out[0], &tail.phases)?;
                        let scratch = dv_kernels::AggregatorTop::scratch_len(v, top.channels());
                        in_bands(self.threads, cost, plane, scratch, |planes, c, s| {
                            top.run(phases, v, filter, planes, c, s)
                        })
                    }
                    Some(p) => {
                        let t1 = Instant::now();
                        let x = out
                            .into_iter()
                            .next()
                            .ok_or_else(|| Error::Input(format!("{file}: no output")))?;
                        let (y, [yc, l, h, w]) = Self::mid(file, p, x, self.threads)?;
                        phases_time = t1.elapsed();
                        self.phases_time += phases_time;
                        // The phases are made one level at a time inside each band of cost
                        // levels (a band also makes the one level its neighbour shares), so
                        // no pass holds the whole `[8·C, L/2, h/2, w/2]` buffer (29.5 MB at
                        // 640×480, 88 MB at 1280×720).
                        let k = p.phase_conv()?;
                        let y = VolumeView::new(VolumeData::F32(&y), yc, l, h, w)?;
                        let top_len = dv_kernels::AggregatorTop::streamed_scratch_len(v, top.channels());
                        let scratch = top_len + k.scratch_len(&y);
                        in_bands(self.threads, cost, plane, scratch, |planes, c, s| {
                            let (s, conv) = s.split_at_mut(top_len);
                            let level =
                                |j: usize, dst: &mut [f32]| k.run_levels(&y, (0..k.outputs(), j..j + 1), dst, conv);
                            top.run_streamed(level, v, filter, planes, c, s)
                        })
                    }
                }
            }
        };
        self.head_time += t0.elapsed() - phases_time;
        Ok(r?)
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

/// `f(units, band, scratch)` over `out` split into bands of whole units (`unit` values each:
/// output channels, cost levels or volume channels), one band per thread (`threads`), each with its own
/// `scratch` f32s. The scratch is allocated here, in the calling thread: band threads that
/// allocate get allocator arenas of their own, whose freed memory stays resident.
fn in_bands<T: Send, F>(
    threads: usize,
    out: &mut [T],
    unit: usize,
    scratch: usize,
    f: F,
) -> std::result::Result<(), dv_core::Error>
where
    F: Fn(std::ops::Range<usize>, &mut [T], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
{
    in_weighted_bands(threads, out, unit, scratch, |_| 1, f)
}

/// [`in_bands`] with bands of about equal total `work(unit index)` instead of equal unit
/// counts (a volume's correlation channels cost several times its concatenation ones).
fn in_weighted_bands<T: Send, F>(
    threads: usize,
    out: &mut [T],
    unit: usize,
    scratch: usize,
    work: impl Fn(usize) -> usize,
    f: F,
) -> std::result::Result<(), dv_core::Error>
where
    F: Fn(std::ops::Range<usize>, &mut [T], &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
{
    let units = out.len().checked_div(unit).unwrap_or(0);
    let bands = threads.clamp(1, units.max(1));
    if bands == 1 || units * unit != out.len() {
        // One band (or a length that is not whole units, which `f` reports).
        return f(0..units, out, &mut vec![0.0f32; scratch]);
    }
    let ranges = balanced_ranges(units, bands, work);
    let mut scratch_all = vec![0.0f32; scratch.max(1) * ranges.len()];
    std::thread::scope(|s| {
        let f = &f;
        let mut rest = out;
        let mut jobs = Vec::with_capacity(ranges.len());
        for (range, sc) in ranges.into_iter().zip(scratch_all.chunks_mut(scratch.max(1))) {
            let (band, tail) = std::mem::take(&mut rest).split_at_mut(range.len() * unit);
            rest = tail;
            jobs.push(s.spawn(move || f(range, band, &mut sc[..scratch])));
        }
        join_bands(jobs).map(drop)
    })
}

/// `0..units` cut into at most `bands` non-empty contiguous ranges of about equal total
/// `work`: a unit joins the current range while its midpoint in the running total is at or
/// below the range's share, so equal work gives ranges of `units / bands` give or take one.
fn balanced_ranges(units: usize, bands: usize, work: impl Fn(usize) -> usize) -> Vec<std::ops::Range<usize>> {
    let total: usize = (0..units).map(&work).sum();
    let mut ranges = Vec::with_capacity(bands);
    let (mut start, mut done) = (0, 0);
    for u in 0..units {
        let w = work(u);
        let share = total * (ranges.len() + 1);
        // `done + w/2 > total·(k+1)/bands`, in integers.
        if u > start && ranges.len() + 1 < bands && (2 * done + w) * bands > 2 * share {
            ranges.push(start..u);
            start = u;
        }
        done += w;
    }
    ranges.push(start..units);
    ranges
}

/// Runs the peeled encoder convolutions on the plan's outputs; returns every step's output,
/// those no later step or graph output reads freed as soon as their last reader is done
/// (`None`). Steps that share no output (the left and the right image's) run on threads of
/// their own when there are several threads; each step runs in bands of output channels
/// over its group's threads. Either way the same bits. A step that reads another step's
/// output before it exists (not the case for a peeled graph) is an error.
fn run_convs(convs: &PeeledConvs, plan_out: &[&[f32]], threads: usize) -> Result<Vec<Option<Vec<f32>>>> {
    let steps = &convs.steps;
    // Independent groups: union of every step with the steps it reads.
    let mut group: Vec<usize> = (0..steps.len()).collect();
    fn root(group: &mut [usize], mut i: usize) -> usize {
        while group[i] != i {
            group[i] = group[group[i]];
            i = group[i];
        }
        i
    }
    for (i, s) in steps.iter().enumerate() {
        for v in std::iter::once(s.input).chain(s.residual) {
            match v {
                Value::Step(j) if j < steps.len() => {
                    let (a, b) = (root(&mut group, i), root(&mut group, j));
                    group[a.max(b)] = a.min(b);
                }
                _ => {}
            }
        }
    }
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut roots: Vec<usize> = Vec::new();
    for i in 0..steps.len() {
        let r = root(&mut group, i);
        match roots.iter().position(|&x| x == r) {
            Some(g) => groups[g].push(i),
            None => {
                roots.push(r);
                groups.push(vec![i]);
            }
        }
    }
    if threads < 2 || groups.len() < 2 {
        let all: Vec<usize> = (0..steps.len()).collect();
        return run_steps(convs, plan_out, &all, threads, Vec::new());
    }
    // Groups dealt to the threads in turn; the rest of the threads split each step.
    let lanes = threads.min(groups.len());
    let mut dealt: Vec<Vec<usize>> = vec![Vec::new(); lanes];
    for (g, members) in groups.into_iter().enumerate() {
        dealt[g % lanes].extend(members);
    }
    let per = threads / lanes;
    let results: Vec<Result<Vec<Option<Vec<f32>>>>> = std::thread::scope(|scope| {
        let jobs: Vec<_> = (dealt.iter_mut())
            .map(|which| {
                which.sort_unstable();
                let which = &*which;
                // Each group's buffers come from this thread: a band thread's own glibc arena
                // would keep them resident after the frame (peak RSS 150 instead of 144 MB).
                let pool = buffer_sizes(convs, which).into_iter().map(Vec::with_capacity).collect();
                scope.spawn(move || run_steps(convs, plan_out, which, per, pool))
            })
            .collect();
        jobs.into_iter()
            .map(|j| j.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
            .collect()
    });
    let mut values: Vec<Option<Vec<f32>>> = vec![None; steps.len()];
    for part in results {
        for (v, got) in values.iter_mut().zip(part?) {
            if got.is_some() {
                *v = got;
            }
        }
    }
    Ok(values)
}

/// Each step of `which`'s last reader among `which` (`usize::MAX`: none), and whether a graph
/// output is its value.
fn lifetimes(convs: &PeeledConvs, which: &[usize]) -> (Vec<usize>, Vec<bool>) {
    let steps = &convs.steps;
    let mut last = vec![usize::MAX; steps.len()];
    for &i in which {
        let s = &steps[i];
        for v in std::iter::once(s.input).chain(s.residual) {
            if let Value::Step(j) = v {
                if let Some(l) = last.get_mut(j) {
                    *l = i;
                }
            }
        }
    }
    let kept = (0..steps.len())
        .map(|j| convs.outputs.contains(&Value::Step(j)))
        .collect();
    (last, kept)
}

/// The smallest of `spare` that holds `need` f32s, taken out.
fn best_fit<T>(spare: &mut Vec<T>, need: usize, cap: impl Fn(&T) -> usize) -> Option<T> {
    let at = (0..spare.len())
        .filter(|&k| cap(&spare[k]) >= need)
        .min_by_key(|&k| cap(&spare[k]))?;
    Some(spare.swap_remove(at))
}

/// The output buffers [`run_steps`] allocates for `which` when it starts with none: the same
/// walk, on sizes.
fn buffer_sizes(convs: &PeeledConvs, which: &[usize]) -> Vec<usize> {
    let (last, kept) = lifetimes(convs, which);
    let (mut spare, mut live, mut fresh) = (Vec::new(), vec![None; convs.steps.len()], Vec::new());
    for (n, &i) in which.iter().enumerate() {
        let need = convs.steps[i].dims.iter().product::<usize>();
        live[i] = Some(best_fit(&mut spare, need, |&c| c).unwrap_or_else(|| {
            fresh.push(need);
            need
        }));
        for &j in &which[..n] {
            if last[j] == i && !kept[j] {
                spare.extend(live[j].take());
            }
        }
    }
    fresh
}

/// [`run_convs`] for the steps `which` (in order), each in bands of output channels (one per
/// thread), output buffers taken from `spare` first; the returned outputs are indexed by
/// step, `None` outside `which` and where freed.
fn run_steps(
    convs: &PeeledConvs,
    plan_out: &[&[f32]],
    which: &[usize],
    threads: usize,
    mut spare: Vec<Vec<f32>>,
) -> Result<Vec<Option<Vec<f32>>>> {
    let steps = &convs.steps;
    let (last, kept) = lifetimes(convs, which);
    let mut values: Vec<Option<Vec<f32>>> = vec![None; steps.len()];
    for (n, &i) in which.iter().enumerate() {
        let s = &steps[i];
        let conv = s.kernel()?;
        let [o, ho, wo] = s.dims;
        let (h, w) = s.input_hw;
        let get = |v: Value| match v {
            Value::Plan(j) => plan_out.get(j).copied(),
            Value::Step(j) => values.get(j).and_then(|v| v.as_deref()),
        };
        let missing = || Error::Input(format!("peeled convolution {i} reads a value not computed yet"));
        let x = get(s.input).ok_or_else(missing)?;
        let residual = match s.residual {
            Some(r) => Some(get(r).ok_or_else(missing)?),
            None => None,
        };
        // A freed output's buffer when one is large enough: fresh pages cost a fault each.
        // Its old values need no zeroing: `Conv2d::run` writes every output.
        let mut y = best_fit(&mut spare, o * ho * wo, Vec::capacity).unwrap_or_default();
        y.truncate(o * ho * wo);
        y.resize(o * ho * wo, 0.0);
        in_bands(threads, &mut y, ho * wo, conv.scratch_len(w), |range, band, scratch| {
            conv.run(x, (h, w), residual, s.relu, range, band, scratch)
        })?;
        values[i] = Some(y);
        for &j in &which[..n] {
            if last[j] == i && !kept[j] {
                spare.extend(values[j].take());
            }
        }
    }
    Ok(values)
}

/// A peeled layer's output: an f32 tensor of `shape` filled by `fill`.
fn tensor_of(shape: &[usize], fill: impl FnOnce(&mut [f32]) -> Result<()>) -> Result<Tensor> {
    let bad = |e| Error::Input(format!("a peeled layer's output: {e}"));
    let mut t = Tensor::zero::<f32>(shape).map_err(bad)?;
    {
        let mut view = t.try_as_plain_ram_mut().map_err(bad)?;
        fill(view.as_slice_mut::<f32>().map_err(bad)?)?;
    }
    Ok(t)
}

/// The seeded noise of [`Pipeline::run`]: a [`Pcg32`] whose large fills run in one band per
/// thread, each band's generator advanced to its own first draw ([`Pcg32::advance`]). The
/// values are those of one fill, bit for bit, whatever the thread count; a frame's five
/// full-volume draws (~2.4 ms each at 640×480) are otherwise serial work outside the graphs.
struct BandedNoise {
    rng: Pcg32,
    threads: usize,
}

/// Values below which a fill stays on the calling thread (a thread costs ~tens of µs).
const NOISE_BAND_MIN: usize = 1 << 16;

impl BandedNoise {
    /// `fill(generator, band)` over `out` in bands starting at multiples of `align` values,
    /// band `i`'s generator advanced by its offset (one draw per value before it); then the
    /// generator moves past the `draws` the whole fill took.
    fn banded(
        &mut self,
        out: &mut [f32],
        align: usize,
        draws: u64,
        fill: impl Fn(&mut Pcg32, &mut [f32]) -> std::result::Result<(), dv_core::Error> + Sync,
    ) -> std::result::Result<(), dv_core::Error> {
        let bands = self.threads.clamp(1, out.len().div_ceil(NOISE_BAND_MIN).max(1));
        if bands == 1 {
            return fill(&mut self.rng, out);
        }
        let per = out.len().div_ceil(bands).next_multiple_of(align);
        let rng = &self.rng;
        let fill = &fill;
        std::thread::scope(|s| {
            let jobs: Vec<_> = out
                .chunks_mut(per)
                .enumerate()
                .map(|(i, band)| {
                    let mut g = rng.clone();
                    g.advance((i * per) as u64);
                    s.spawn(move || fill(&mut g, band))
                })
                .collect();
            join_bands(jobs).map(drop)
        })?;
        self.rng.advance(draws);
        Ok(())
    }
}

impl NoiseSource for BandedNoise {
    fn fill_gaussian(&mut self, out: &mut [f32]) -> std::result::Result<(), dv_core::Error> {
        // Values 2p and 2p + 1 come from draws 2p and 2p + 1: bands start at even offsets.
        let draws = Pcg32::gaussian_draws(out.len());
        self.banded(out, 2, draws, |g, band| g.fill_gaussian(band))
    }

    fn fill_uniform(&mut self, out: &mut [f32]) -> std::result::Result<(), dv_core::Error> {
        let draws = out.len() as u64;
        self.banded(out, 1, draws, |g, band| g.fill_uniform(band))
    }
}

/// Waits for every band of a `dv-core` kernel split across threads and returns their results
/// in order; the first error wins. A panic in a band is a bug in dv-core: it is passed on
/// rather than hidden.
fn join_bands<T>(
    jobs: Vec<std::thread::ScopedJoinHandle<'_, std::result::Result<T, dv_core::Error>>>,
) -> std::result::Result<Vec<T>, dv_core::Error> {
    jobs.into_iter()
        .map(|j| j.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
        .collect()
}

/// The graphs' input shapes for `channels`: the images `[1,3,H,W]`, the volume
/// `[1,C,L,H/4,W/4]` and the filter `[1,1,L,H/4,W/4]` as `(channels, levels, divisor)`.
pub(crate) fn input_shapes(channels: usize) -> [(usize, usize, usize); 3] {
    [(3, 0, 1), (channels, LEVELS, 4), (1, LEVELS, 4)]
}

/// Padded size of one side.
pub(crate) fn padded(side: usize, multiple: usize) -> usize {
    side.div_ceil(multiple).saturating_mul(multiple)
}

/// What a process running a [`Pipeline`] holds besides its frame's working memory
/// ([`Pipeline::memory_estimate`]): program, bundle, plans, C heap (32 MB; the `dv` binary
/// with the reference bundle peaks at 39 MB on a 160×128 frame, whose estimate is 13 MB).
pub const RESIDENT_BASE: usize = 32 << 20;

/// Largest accepted input side.
pub const MAX_SIDE: usize = 8192;

/// Smallest accepted input side.
pub const MIN_SIDE: usize = 16;

impl Pipeline {
    /// Parses the bundle's graphs and checks their interfaces.
    /// With [`Precision::Int8`] the bundle's `*.int8.*` graph variants are used where it has
    /// them, the f32 graphs elsewhere; a bundle with none is an error.
    pub fn new(bundle: Bundle, options: Options) -> Result<Pipeline> {
        if options.threads == 0 || options.threads > MAX_THREADS {
            return Err(Error::Input(format!(
                "threads = {}: use 1 to {MAX_THREADS}",
                options.threads
            )));
        }
        if options.lean_heap {
            crate::alloc::map_large_blocks(LEAN_HEAP_MMAP_BYTES);
        }
        let g = bundle.manifest().graphs.clone();
        if options.precision == Precision::Int8 && bundle.int8_graphs().is_empty() {
            return Err(Error::Input(
                "int8: the bundle has no int8 graphs (`*.int8.onnx`; models/quantize.py writes them)".into(),
            ));
        }
        let file = |f: &str| bundle.graph_file(f, options.precision);
        let encoder = Graph::parse(&bundle, &g.encoder, &file(&g.encoder.file))?;
        let base = Graph::parse(&bundle, &g.base_aggregator, &file(&g.base_aggregator.file))?;
        let aggregator = Graph::parse(&bundle, &g.aggregator, &file(&g.aggregator.file))?;
        let executor = (options.threads > 1).then(|| Executor::multithread(options.threads));
        Ok(Pipeline {
            bundle,
            options,
            encoder,
            base,
            aggregator,
            executor,
            plans: HashMap::new(),
            frame_buffers: FrameBuffers::default(),
        })
    }

    /// The options it runs with.
    pub fn options(&self) -> &Options {
        &self.options
    }

    /// The bundle.
    pub fn bundle(&self) -> &Bundle {
        &self.bundle
    }

    /// Estimated working memory (bytes) of a frame of padded size `width × height`.
    /// Saturates at `usize::MAX` (sizes past what a 32-bit target can address).
    pub fn memory_estimate(&self, width: usize, height: usize) -> usize {
        let m = self.bundle.manifest();
        let (w, h) = (width as u128, height as u128);
        let cells = (w / 4).saturating_mul(h / 4);
        // Per cell: the f16 volume, the f32 graph input, graph activations (~ the volume
        // again), the cost-sized buffers; per pixel, the workspace (16 f32).
        let per_cell = (m.channels * LEVELS * (2 + 4 * 2) + 8 * LEVELS * 4) as u128;
        let bytes = cells
            .saturating_mul(per_cell)
            .saturating_add(w.saturating_mul(h).saturating_mul(16 * 4));
        usize::try_from(bytes).unwrap_or(usize::MAX)
    }

    /// The padded size a `width × height` pair runs at (each side up to the bundle's
    /// `pad_multiple`).
    pub fn padded_size(&self, width: usize, height: usize) -> (usize, usize) {
        let m = self.bundle.manifest().pad_multiple;
        (padded(width, m), padded(height, m))
    }

    /// Bytes of freed large buffers a [`crate::alloc::RetainLarge`] may keep between the
    /// graph runs of `width × height` frames (unpadded) so that the process's peak stays
    /// under `peak` bytes: `peak` less the frame's [`Pipeline::memory_estimate`] and
    /// [`RESIDENT_BASE`], 0 when those leave no room. Retained blocks are resident, so the peak
    /// is at most the lean one plus the budget, and the estimate is above the lean peak's
    /// frame-sized part (at 640×480 the estimate is 197 MB and the whole process peaks at
    /// ~108 MB, at 320×240 49 MB and ~57 MB): a small frame gets its tensors reused without
    /// page faults (~17 % faster at 320×240), a 640×480 one (no room under 150 MB) runs lean.
    /// Always 0 with [`Precision::Int8`]: the estimate is for float graphs, and tract runs the
    /// int8 graphs' quantize-dequantize pairs in float with several times their memory
    /// (a 320×240 frame peaks at ~83 MB lean).
    pub fn retain_budget(&self, width: usize, height: usize, peak: usize) -> usize {
        if self.options.precision == Precision::Int8 {
            return 0;
        }
        let (pw, ph) = self.padded_size(width, height);
        peak.saturating_sub(self.memory_estimate(pw, ph).saturating_add(RESIDENT_BASE))
    }

    fn check_inputs(&self, left: &Image<'_>, right: &Image<'_>) -> Result<(usize, usize)> {
        if left.width != right.width || left.height != right.height {
            return Err(Error::Input(format!(
                "left is {}x{}, right is {}x{}: a rectified pair has one size",
                left.width, left.height, right.width, right.height
            )));
        }
        let (w, h) = (left.width, left.height);
        if w < MIN_SIDE || h < MIN_SIDE || w > MAX_SIDE || h > MAX_SIDE {
            return Err(Error::Input(format!(
                "{w}x{h} is outside {MIN_SIDE}..={MAX_SIDE} pixels per side"
            )));
        }
        for (name, im) in [("left", left), ("right", right)] {
            if im.rgb.len() != w * h * 3 {
                return Err(Error::Input(format!(
                    "{name} has {} bytes, {} expected for {w}x{h} RGB",
                    im.rgb.len(),
                    w * h * 3
                )));
            }
        }
        let (pw, ph) = self.padded_size(w, h);
        let need = self.memory_estimate(pw, ph);
        if need > self.options.memory_limit_mb << 20 {
            return Err(Error::MemoryLimit {
                width: pw,
                height: ph,
                needed_mb: need >> 20,
                limit_mb: self.options.memory_limit_mb,
            });
        }
        Ok((pw, ph))
    }

    /// Pads (edge replication, bottom and right) and normalises to planar `[3][ph][pw]`.
    fn prepare(&self, im: &Image<'_>, pw: usize, ph: usize) -> Vec<f32> {
        let n = &self.bundle.manifest().normalisation;
        // `(v/255 − mean)/std` for each of the 256 byte values, looked up: the same bits as
        // computing it per pixel, without two divisions per value.
        let lut: [[f32; 256]; 3] =
            std::array::from_fn(|c| std::array::from_fn(|v| (v as f32 / 255.0 - n.mean[c]) / n.std[c]));
        let mut out = vec![0.0f32; 3 * pw * ph];
        let width = im.width;
        for y in 0..ph {
            // Padding repeats the last row and column.
            let src = &im.rgb[y.min(im.height - 1) * width * 3..][..width * 3];
            for (c, lut) in lut.iter().enumerate() {
                let dst = &mut out[(c * ph + y) * pw..][..pw];
                for (d, p) in dst.iter_mut().zip(src.chunks_exact(3)) {
                    *d = lut[p[c] as usize];
                }
                let edge = dst[width - 1];
                dst[width..].fill(edge);
            }
        }
        out
    }

    fn ensure_plans(&mut self, pw: usize, ph: usize) -> Result<Duration> {
        if self.plans.contains_key(&(pw, ph)) {
            return Ok(Duration::ZERO);
        }
        let t0 = Instant::now();
        let m = self.bundle.manifest();
        let (multiple, p) = (m.pad_multiple, self.options.precision);
        let enc = if p == Precision::F16 { Precision::F32 } else { p };
        let [img, vol, filt] = input_shapes(m.channels);
        let size = (ph, pw);
        let peel = !self.options.layers_in_graph;
        let plans = Plans {
            encoder: self.encoder.plan(&[img, img], size, multiple, enc, peel)?,
            base: self.base.plan(&[vol], size, multiple, p, peel)?,
            aggregator: self.aggregator.plan(&[vol, filt], size, multiple, p, peel)?,
        };
        self.plans.insert((pw, ph), plans);
        Ok(t0.elapsed())
    }

    /// Runs the encoder on normalised padded planes; returns the four feature maps.
    pub fn encode(&mut self, left: &[f32], right: &[f32], pw: usize, ph: usize) -> Result<[Vec<f32>; 4]> {
        Ok(self.encode_timed(left, right, pw, ph)?.0)
    }

    /// [`Pipeline::encode`], and the time its peeled convolutions took.
    fn encode_timed(&mut self, left: &[f32], right: &[f32], pw: usize, ph: usize) -> Result<([Vec<f32>; 4], Duration)> {
        self.ensure_plans(pw, ph)?;
        let planned = &self.plans[&(pw, ph)].encoder;
        let file = &self.encoder.file;
        let shape = [1, 3, ph, pw];
        if left.len() != 3 * pw * ph || right.len() != 3 * pw * ph {
            return Err(Error::Input(format!("encoder inputs must be 3x{ph}x{pw} planes")));
        }
        // A plan that only hands its inputs on (every layer peeled, as for the reference
        // encoder) is not run: its outputs are the inputs, by position.
        let model = planned.plan.model();
        let through: Option<Vec<usize>> = (planned.convs.as_ref()).and_then(|_| {
            model
                .outputs
                .iter()
                .map(|o| model.inputs.iter().position(|i| i == o))
                .collect()
        });
        let out = if through.is_some() {
            if self.options.lean_heap {
                // What `graph::run` does first: the last frame's freed heap back to the OS.
                crate::alloc::trim_heap();
            }
            tvec![]
        } else {
            let inputs = tvec![
                graph::input(&planned.plan, 0, &shape, left)?.into(),
                graph::input(&planned.plan, 1, &shape, right)?.into()
            ];
            graph::run(&planned.plan, file, &self.executor, inputs, self.options.lean_heap)?
        };
        let v = &self.bundle.manifest().volume;
        let (h, w) = (ph / 4, pw / 4);
        let want = |i: usize| [1, if i < 2 { v.gwc_features } else { v.cat_features }, h, w];
        let mut maps: [Vec<f32>; 4] = Default::default();
        let Some(convs) = &planned.convs else {
            for (i, map) in maps.iter_mut().enumerate() {
                graph::output_into(file, &out[i], &want(i), map)?;
            }
            return Ok((maps, Duration::ZERO));
        };
        let t0 = Instant::now();
        let plan_out = match &through {
            Some(images) => (images.iter().zip(&convs.plan_dims))
                .map(|(&j, dims)| match [left, right].get(j) {
                    Some(x) if x.len() == dims.iter().product::<usize>() => Ok(*x),
                    _ => Err(Error::Input(format!("encoder input {j} is not {dims:?}"))),
                })
                .collect::<Result<Vec<_>>>()?,
            None => (convs.plan_dims.iter().enumerate())
                .map(|(i, &[c, h, w])| graph::output_f32(file, &out[i], &[1, c, h, w]))
                .collect::<Result<Vec<_>>>()?,
        };
        let mut steps = run_convs(convs, &plan_out, self.options.threads)?;
        if self.options.lean_heap {
            // The steps' freed buffers lie in heap holes glibc keeps resident, under the
            // volume and the sampler's peak (`Options::lean_heap`).
            crate::alloc::trim_heap();
        }
        for (i, map) in maps.iter_mut().enumerate() {
            let (data, dims) = match convs.outputs[i] {
                Value::Plan(j) => (plan_out[j].to_vec(), convs.plan_dims[j]),
                Value::Step(j) if convs.outputs[i + 1..].contains(&Value::Step(j)) => {
                    (steps[j].clone().unwrap_or_default(), convs.steps[j].dims)
                }
                Value::Step(j) => (steps[j].take().unwrap_or_default(), convs.steps[j].dims),
            };
            if [1, dims[0], dims[1], dims[2]] != want(i) || data.len() != dims.iter().product::<usize>() {
                return Err(Error::Interface {
                    file: file.into(),
                    message: format!("output {i} is {dims:?}, expected {:?}", want(i)),
                });
            }
            *map = data;
        }
        Ok((maps, t0.elapsed()))
    }

    /// Runs one aggregator graph on an f32 volume `[C][L][h][w]` of padded size `pw × ph`:
    /// the base graph when `filter` is `None`, else the DiffuVolume graph. Returns the cost.
    pub fn aggregate(&mut self, volume: &[f32], filter: Option<&[f32]>, pw: usize, ph: usize) -> Result<Vec<f32>> {
        self.ensure_plans(pw, ph)?;
        let grid = Grid::from_image(ph, pw)?;
        let c = self.bundle.manifest().channels;
        let view = VolumeView::new(VolumeData::F32(volume), c, LEVELS, grid.h(), grid.w())?;
        let mut graphs = self.graphs(pw, ph, c, grid);
        let mut cost = vec![0.0f32; LEVELS * grid.cells()];
        match filter {
            None => graphs.base(&view, &mut cost)?,
            Some(w) => {
                if w.len() != cost.len() {
                    return Err(Error::Input(format!(
                        "filter has {} values, {} expected",
                        w.len(),
                        cost.len()
                    )));
                }
                graphs.filtered(&view, w, &mut cost)?
            }
        }
        Ok(cost)
    }

    fn graphs(&self, pw: usize, ph: usize, channels: usize, grid: Grid) -> Graphs<'_> {
        Graphs {
            plans: &self.plans[&(pw, ph)],
            base_file: &self.base.file,
            agg_file: &self.aggregator.file,
            executor: &self.executor,
            threads: self.options.threads,
            lean_heap: self.options.lean_heap,
            shape: [1, channels, LEVELS, grid.h(), grid.w()],
            base_time: Duration::ZERO,
            passes: Vec::new(),
            regress_time: Duration::ZERO,
            head_time: Duration::ZERO,
            phases_time: Duration::ZERO,
            pointwise_time: Duration::ZERO,
            down_time: Duration::ZERO,
        }
    }

    /// The seeded PCG32 noise, banded over the pipeline's threads.
    fn noise(&self, seed: u64) -> BandedNoise {
        BandedNoise {
            rng: Pcg32::new(seed),
            threads: self.options.threads,
        }
    }

    /// One frame with the seeded PCG32 noise.
    pub fn run(&mut self, left: &Image<'_>, right: &Image<'_>, config: &Config, seed: u64) -> Result<Output> {
        self.run_limited(left, right, config, seed, Limit::Full)
    }

    /// [`Pipeline::run`] with the schedule cut short by `limit` ([`Output::steps_done`] says
    /// how far it ran).
    pub fn run_limited(
        &mut self,
        left: &Image<'_>,
        right: &Image<'_>,
        config: &Config,
        seed: u64,
        limit: Limit,
    ) -> Result<Output> {
        let mut noise = self.noise(seed);
        self.run_with_noise_limited(left, right, config, &mut noise, limit)
    }

    /// Checks the pair, plans, pads, normalises, encodes and builds the f16 volume.
    fn front(&mut self, left: &Image<'_>, right: &Image<'_>, timings: &mut Timings) -> Result<Front> {
        let (pw, ph) = self.check_inputs(left, right)?;
        timings.plan = self.ensure_plans(pw, ph)?;
        let t0 = Instant::now();
        let (l, r) = (self.prepare(left, pw, ph), self.prepare(right, pw, ph));
        timings.prepare = t0.elapsed();
        let t0 = Instant::now();
        let ([gl, gr, cl, cr], convs) = self.encode_timed(&l, &r, pw, ph)?;
        timings.encoder = t0.elapsed();
        timings.encoder_convs = convs;
        drop((l, r));

        let t0 = Instant::now();
        let grid = Grid::from_image(ph, pw)?;
        let recipe = self.bundle.recipe();
        let feats = Features {
            gwc_left: &gl,
            gwc_right: &gr,
            cat_left: &cl,
            cat_right: &cr,
            h: grid.h(),
            w: grid.w(),
        };
        // The build writes every element, so last frame's values need no clearing.
        let len = recipe.channels() * LEVELS * grid.cells();
        let mut volume = reuse(std::mem::take(&mut self.frame_buffers.volume), len, false);
        // One band of whole channels per thread, balanced by their work (the same values as
        // one band).
        in_weighted_bands(
            self.options.threads,
            &mut volume,
            LEVELS * grid.cells(),
            0,
            |c| recipe.channel_work(c),
            |channels, part, _| build_channels(&recipe, &feats, LEVELS, channels, part),
        )?;
        timings.volume = t0.elapsed();
        Ok(Front {
            pw,
            ph,
            grid,
            channels: recipe.channels(),
            volume,
            crop: (left.width, left.height),
        })
    }

    /// The base network alone: encoder, one base pass and the regression (no diffusion).
    pub fn run_base(&mut self, left: &Image<'_>, right: &Image<'_>) -> Result<Output> {
        let t_start = Instant::now();
        let mut timings = Timings::default();
        let f = self.front(left, right, &mut timings)?;
        let view = f.view()?;
        let t0 = Instant::now();
        let mut graphs = self.graphs(f.pw, f.ph, f.channels, f.grid);
        let mut cost = vec![0.0f32; LEVELS * f.grid.cells()];
        graphs.base(&view, &mut cost)?;
        timings.base = graphs.base_time;
        let (mut d, mut u) = (vec![0.0f32; f.pw * f.ph], vec![0.0f32; f.pw * f.ph]);
        graphs.regress::<LEVELS>(&cost, f.grid, Pixels::All, &mut d, Some(&mut u))?;
        timings.regress = graphs.regress_time;
        timings.head = graphs.head_time;
        timings.pointwise = graphs.pointwise_time;
        timings.down = graphs.down_time;
        timings.phases = graphs.phases_time;
        timings.sampler = t0.elapsed();
        let (disparity, uncertainty) = (f.crop(&d), f.crop(&u));
        let (width, height) = f.crop;
        self.frame_buffers.volume = f.volume;
        Ok(Output {
            width,
            height,
            base: Some(disparity.clone()),
            disparity,
            uncertainty,
            steps: Vec::new(),
            steps_done: 0,
            timings: Timings {
                total: t_start.elapsed(),
                ..timings
            },
        })
    }

    /// One frame with any noise source (e.g. recorded draws).
    pub fn run_with_noise<N: NoiseSource>(
        &mut self,
        left: &Image<'_>,
        right: &Image<'_>,
        config: &Config,
        noise: &mut N,
    ) -> Result<Output> {
        self.run_with_noise_limited(left, right, config, noise, Limit::Full)
    }

    /// [`Pipeline::run_with_noise`] under a [`Limit`].
    pub fn run_with_noise_limited<N: NoiseSource>(
        &mut self,
        left: &Image<'_>,
        right: &Image<'_>,
        config: &Config,
        noise: &mut N,
        limit: Limit,
    ) -> Result<Output> {
        self.sample(left, right, config, noise, limit, None)
    }

    /// A warm start (DESIGN §1.8): [`Pipeline::run_limited`] with `prior`, a disparity of the
    /// input's size (e.g. the previous video frame's [`Output::disparity`]), standing for the
    /// base pass (see [`dv_core::Sampler::run_warm`]; [`crate::WarmStart`] decides when).
    pub fn run_warm(
        &mut self,
        left: &Image<'_>,
        right: &Image<'_>,
        config: &Config,
        seed: u64,
        limit: Limit,
        prior: &[f32],
    ) -> Result<Output> {
        if prior.len() != left.width * left.height {
            return Err(Error::Input(format!(
                "the warm-start disparity has {} values, {} expected for {}x{}",
                prior.len(),
                left.width * left.height,
                left.width,
                left.height
            )));
        }
        let mut noise = self.noise(seed);
        self.sample(left, right, config, &mut noise, limit, Some(prior))
    }

    /// One sampled frame: under `limit`, from `prior` (input size) when given.
    fn sample<N: NoiseSource>(
        &mut self,
        left: &Image<'_>,
        right: &Image<'_>,
        config: &Config,
        noise: &mut N,
        limit: Limit,
        prior: Option<&[f32]>,
    ) -> Result<Output> {
        let t_start = Instant::now();
        config.validate()?; // before any graph work
        let mut timings = Timings::default();
        let f = self.front(left, right, &mut timings)?;
        let view = f.view()?;

        let t0 = Instant::now();
        let sampler = Sampler::<LEVELS>::new(config.clone(), TimeBias::new(self.bundle.time_bias())?)?;
        let slab_len = Workspace::<LEVELS>::len(f.grid, config);
        let mut slab = reuse(std::mem::take(&mut self.frame_buffers.slab), slab_len, true);
        let mut graphs = self.graphs(f.pw, f.ph, f.channels, f.grid);
        let mut ws = Workspace::<LEVELS>::new(f.grid, config, &mut slab)?;
        let keep = self.options.keep_steps;
        let mut steps = Vec::new();
        let mut observed = Ok(());
        let mut full = dv_core::Unlimited;
        let mut steps_at_most = dv_core::MaxSteps(0);
        let mut deadline = DeadlineBudget {
            limit: Duration::ZERO,
            start: t_start + timings.plan,
            last: t0,
            longest: Duration::ZERO,
        };
        let budget: &mut dyn dv_core::Budget = match limit {
            Limit::Full => &mut full,
            Limit::Steps(k) => {
                steps_at_most.0 = k;
                &mut steps_at_most
            }
            Limit::Deadline(d) => {
                deadline.limit = d;
                &mut deadline
            }
        };
        // The prior padded as the images are (last column and row repeated).
        let padded = prior.map(|p| pad(p, f.crop, (f.pw, f.ph)));
        let ran = if let Some(p) = &padded {
            sampler.run_warm(&view, &mut graphs, noise, &mut ws, p, budget)
        } else if keep {
            sampler.run_observed_anytime(&view, &mut graphs, noise, &mut ws, budget, |r| {
                if observed.is_ok() {
                    match dv_core::filter::mean_entropy(r.filter, LEVELS) {
                        Ok(entropy) => steps.push(Step {
                            t: r.t,
                            t_next: r.t_next,
                            disparity: f.crop(r.disparity),
                            uncertainty: f.crop(r.uncertainty),
                            filter: r.filter.to_vec(),
                            grid: (f.grid.h(), f.grid.w()),
                            entropy,
                        }),
                        Err(e) => observed = Err(e),
                    }
                }
            })
        } else {
            // Steps nobody keeps are regressed at the cell centres only (bit-identical output).
            sampler.run_anytime(&view, &mut graphs, noise, &mut ws, budget)
        };
        let steps_done = ran.map_err(|e| match e {
            dv_core::SampleError::Core(c) => Error::Core(c),
            dv_core::SampleError::Aggregator(a) => a,
        })?;
        observed?;
        timings.sampler = t0.elapsed();
        timings.base = graphs.base_time;
        timings.passes = graphs.passes;
        timings.regress = graphs.regress_time;
        timings.head = graphs.head_time;
        timings.pointwise = graphs.pointwise_time;
        timings.down = graphs.down_time;
        timings.phases = graphs.phases_time;
        let out = Output {
            width: f.crop.0,
            height: f.crop.1,
            disparity: f.crop(ws.disparity()),
            uncertainty: f.crop(ws.uncertainty()),
            base: ws.base_disparity().map(|b| f.crop(b)),
            steps,
            steps_done,
            timings: Timings {
                total: t_start.elapsed(),
                ..timings
            },
        };
        self.frame_buffers = FrameBuffers { volume: f.volume, slab };
        Ok(out)
    }
}

/// One DDIM step of a frame (kept with [`Options::keep_steps`]).
#[derive(Debug, Clone)]
pub struct Step {
    /// The step's time `t`.
    pub t: usize,
    /// The next time (`-1` on the last step).
    pub t_next: i32,
    /// The step's disparity (input size).
    pub disparity: Vec<f32>,
    /// The step's uncertainty (input size).
    pub uncertainty: Vec<f32>,
    /// The step's filter `W`, `[L][h][w]` on the padded 1/4-resolution grid.
    pub filter: Vec<f32>,
    /// The grid of `filter`: `(h, w)` cells (the padded input over 4).
    pub grid: (usize, usize),
    /// Mean over cells of the filter's entropy in nats ([`dv_core::filter::mean_entropy`]).
    pub entropy: f32,
}

/// `map` (`w0 × h0`) padded to `pw × ph` by repeating its last column and row.
fn pad(map: &[f32], (w0, h0): (usize, usize), (pw, ph): (usize, usize)) -> Vec<f32> {
    let mut out = Vec::with_capacity(pw * ph);
    for y in 0..ph {
        let row = &map[y.min(h0 - 1) * w0..][..w0];
        out.extend_from_slice(row);
        out.extend(std::iter::repeat_n(row[w0 - 1], pw - w0));
    }
    out
}

/// A frame up to its cost volume.
struct Front {
    pw: usize,
    ph: usize,
    grid: Grid,
    channels: usize,
    volume: Vec<f16>,
    crop: (usize, usize),
}

impl Front {
    fn view(&self) -> Result<VolumeView<'_>> {
        Ok(VolumeView::new(
            VolumeData::F16(&self.volume),
            self.channels,
            LEVELS,
            self.grid.h(),
            self.grid.w(),
        )?)
    }

    /// The top-left `width × height` of a padded map.
    fn crop(&self, full: &[f32]) -> Vec<f32> {
        let (w0, h0) = self.crop;
        let mut out = Vec::with_capacity(w0 * h0);
        for y in 0..h0 {
            out.extend_from_slice(&full[y * self.pw..y * self.pw + w0]);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn balanced_ranges_cover_every_unit_once_and_share_the_work() {
        // The reference volume: 8 correlation channels of work 5, 8 concatenation ones of 1.
        let recipe = dv_core::volume::Recipe {
            groups: 8,
            gwc_features: 32,
            cat_features: 4,
        };
        let work = |c| recipe.channel_work(c);
        let one = balanced_ranges(16, 1, work);
        assert_eq!((one.len(), one.first().cloned()), (1, Some(0..16)));
        // Work 25 / 23 on two bands, 10 / 15 / 10 / 13 on four.
        assert_eq!(balanced_ranges(16, 2, work), [0..5, 5..16]);
        assert_eq!(balanced_ranges(16, 4, work), [0..2, 2..5, 5..7, 7..16]);
        // Equal work: equal counts, give or take one.
        assert_eq!(balanced_ranges(16, 2, |_| 1), [0..8, 8..16]);
        assert_eq!(balanced_ranges(7, 3, |_| 1), [0..2, 2..5, 5..7]);
        for (units, bands) in [(1, 4), (3, 8), (48, 3), (16, 16), (5, 2)] {
            let r = balanced_ranges(units, bands, |u| 1 + u % 3);
            assert!(
                r.len() <= bands && r.iter().all(|r| !r.is_empty()),
                "{units} {bands}: {r:?}"
            );
            assert_eq!(r.first().map(|r| r.start), Some(0));
            assert_eq!(r.last().map(|r| r.end), Some(units));
            assert!(r.windows(2).all(|p| p[0].end == p[1].start), "{r:?}");
        }
    }

    #[test]
    fn weighted_bands_build_the_same_volume_as_one_band() {
        let recipe = dv_core::volume::Recipe {
            groups: 2,
            gwc_features: 8,
            cat_features: 1,
        };
        let (h, w, levels) = (3, 7, 4);
        let plane = h * w;
        let ramp = |n: usize, k: f32| (0..n).map(|i| (i as f32 * k).sin() * 3.0).collect::<Vec<_>>();
        let (gl, gr) = (ramp(8 * plane, 0.37), ramp(8 * plane, 0.91));
        let (cl, cr) = (ramp(plane, 1.3), ramp(plane, 0.55));
        let feats = Features {
            gwc_left: &gl,
            gwc_right: &gr,
            cat_left: &cl,
            cat_right: &cr,
            h,
            w,
        };
        let len = recipe.channels() * levels * plane;
        let mut want = vec![f16::ZERO; len];
        build_channels(&recipe, &feats, levels, 0..recipe.channels(), &mut want).unwrap();
        for threads in 1..=5 {
            let mut got = vec![f16::from_f32(9.0); len];
            in_weighted_bands(
                threads,
                &mut got,
                levels * plane,
                0,
                |c| recipe.channel_work(c),
                |ch, part, _| build_channels(&recipe, &feats, levels, ch, part),
            )
            .unwrap();
            assert!(
                got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{threads} threads"
            );
        }
    }

    #[test]
    fn banded_noise_gives_one_fills_values_on_any_thread_count() {
        // Large and odd lengths, both kinds interleaved: the same values and the same state
        // after as the plain generator's.
        let lens = [300_001, 5, 2 * NOISE_BAND_MIN + 2, 70_000];
        let mut want = Vec::new();
        let mut plain = Pcg32::new(3);
        for (i, &n) in lens.iter().enumerate() {
            let mut v = vec![0.0f32; n];
            if i % 2 == 0 {
                plain.fill_gaussian(&mut v).unwrap();
            } else {
                plain.fill_uniform(&mut v).unwrap();
            }
            want.push(v);
        }
        let next = plain.next_u32();
        for threads in 1..=4 {
            let mut noise = BandedNoise {
                rng: Pcg32::new(3),
                threads,
            };
            for (i, (&n, w)) in lens.iter().zip(&want).enumerate() {
                let mut v = vec![0.0f32; n];
                if i % 2 == 0 {
                    noise.fill_gaussian(&mut v).unwrap();
                } else {
                    noise.fill_uniform(&mut v).unwrap();
                }
                assert!(v == *w, "{threads} threads, fill {i}");
            }
            assert_eq!(noise.rng.next_u32(), next, "{threads} threads: the state after");
        }
    }
}
