//! One frame: pad → normalise → encoder → f16 cost volume → base pass → DiffuVolume sampler
//! (its filtered passes run the aggregator graph) → crop. Tract plans are built once per
//! padded input size and cached.

mod aggregator;
mod options;

pub use options::*;

use crate::bands::*;
use crate::bundle::{Bundle, LEVELS};
use crate::error::{Error, Result};
use crate::graph::{Graph, Planned};
use crate::peel::run_convs;
use crate::peel::Value;
use crate::precision::Precision;
use crate::run::{self as graph};
use aggregator::Graphs;
use dv_core::config::Config;
use dv_core::volume::{build_channels, Features, VolumeData, VolumeView};
use dv_core::{Aggregator, Grid, NoiseSource, Pixels, Sampler, TimeBias, Workspace};
use half::f16;
use std::collections::HashMap;
use std::time::{Duration, Instant};
use tract_linalg::multithread::Executor;
use tract_nnef::prelude::tvec;

pub(super) struct Plans {
    pub(super) encoder: Planned,
    pub(super) base: Planned,
    pub(super) aggregator: Planned,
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
        if options.memory.lean_heap {
            crate::alloc::map_large_blocks(LEAN_HEAP_MMAP_BYTES);
        }
        if let Some(a) = options.memory.allocator {
            a.huge_pages(options.memory.huge_pages);
            // `Auto` sets its budget per frame, once the frame's size is known.
            a.retain(match options.memory.retain {
                Retain::Bytes(b) => b,
                Retain::Auto { .. } => 0,
            });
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
        if need > self.options.memory.limit_mb << 20 {
            return Err(Error::MemoryLimit {
                width: pw,
                height: ph,
                needed_mb: need >> 20,
                limit_mb: self.options.memory.limit_mb,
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
            if self.options.memory.lean_heap {
                // What `graph::run` does first: the last frame's freed heap back to the OS.
                crate::alloc::trim_heap();
            }
            tvec![]
        } else {
            let inputs = tvec![
                graph::input(&planned.plan, 0, &shape, left)?.into(),
                graph::input(&planned.plan, 1, &shape, right)?.into()
            ];
            graph::run(
                &planned.plan,
                file,
                &self.executor,
                inputs,
                self.options.memory.lean_heap,
            )?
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
        if self.options.memory.lean_heap {
            // The steps' freed buffers lie in heap holes glibc keeps resident, under the
            // volume and the sampler's peak (`MemoryPolicy::lean_heap`).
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
            lean_heap: self.options.memory.lean_heap,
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
        BandedNoise::new(seed, self.options.threads)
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
        if let (Some(a), Retain::Auto { peak }) = (self.options.memory.allocator, self.options.memory.retain) {
            a.retain(self.retain_budget(left.width, left.height, peak));
        }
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
