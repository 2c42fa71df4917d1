//! One frame: pad → normalise → encoder → f16 cost volume → base pass → DiffuVolume sampler
//! (its filtered passes run the aggregator graph) → crop. Tract plans are built once per
//! padded input size and cached.

use crate::bundle::{Bundle, GraphSpec, LEVELS};
use crate::error::{graph_err, Error, Result};
use dv_core::config::Config;
use dv_core::volume::{build, Features, VolumeData, VolumeView};
use dv_core::{Aggregator, Grid, NoiseSource, Pcg32, Sampler, TimeBias, Workspace};
use half::f16;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tract_onnx::prelude::*;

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
}

impl Default for Options {
    fn default() -> Self {
        Options {
            memory_limit_mb: 1024,
            keep_steps: false,
        }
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
    /// Cost-volume construction (dv-core).
    pub volume: Duration,
    /// Base aggregator graph.
    pub base: Duration,
    /// Each filtered aggregator graph run.
    pub passes: Vec<Duration>,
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
    /// The base network's disparity.
    pub base: Vec<f32>,
    /// Each step's disparity, when [`Options::keep_steps`] is set.
    pub steps: Vec<Vec<f32>>,
    /// Stage timings.
    pub timings: Timings,
}

type Plan = Arc<TypedRunnableModel>;

struct Plans {
    encoder: Plan,
    base: Plan,
    aggregator: Plan,
}

/// A loaded bundle ready to run frames.
pub struct Pipeline {
    bundle: Bundle,
    options: Options,
    encoder: InferenceModel,
    base: InferenceModel,
    aggregator: InferenceModel,
    plans: HashMap<(usize, usize), Plans>,
}

fn parse(bundle: &Bundle, spec: &GraphSpec) -> Result<InferenceModel> {
    let bytes = bundle.file(&spec.file)?;
    let model = tract_onnx::onnx()
        .with_ignore_output_shapes(true)
        .model_for_read(&mut std::io::Cursor::new(bytes))
        .map_err(|e| graph_err(&spec.file, e))?;
    let inputs: Vec<String> = model
        .input_outlets()
        .map_err(|e| graph_err(&spec.file, e))?
        .iter()
        .map(|o| model.node(o.node).name.clone())
        .collect();
    if inputs != spec.inputs {
        return Err(Error::Interface {
            file: spec.file.clone(),
            message: format!("inputs are {inputs:?}, model.toml says {:?}", spec.inputs),
        });
    }
    let outputs: Vec<String> = model
        .output_outlets()
        .map_err(|e| graph_err(&spec.file, e))?
        .iter()
        .map(|o| {
            model
                .outlet_label(*o)
                .map(str::to_string)
                .unwrap_or_else(|| model.node(o.node).name.clone())
        })
        .collect();
    if outputs != spec.outputs {
        return Err(Error::Interface {
            file: spec.file.clone(),
            message: format!("outputs are {outputs:?}, model.toml says {:?}", spec.outputs),
        });
    }
    Ok(model)
}

fn plan(model: &InferenceModel, file: &str, shapes: &[&[usize]]) -> Result<Plan> {
    let mut m = model.clone();
    for (i, s) in shapes.iter().enumerate() {
        m.set_input_fact(i, f32::fact(*s).into())
            .map_err(|e| graph_err(file, e))?;
    }
    m.into_optimized()
        .and_then(|m| m.into_runnable())
        .map_err(|e| graph_err(file, e))
}

fn tensor(shape: &[usize], data: Vec<f32>) -> Result<Tensor> {
    tract_ndarray::ArrayD::from_shape_vec(shape, data)
        .map(Tensor::from)
        .map_err(|e| Error::Input(format!("tensor shape {shape:?}: {e}")))
}

fn to_vec(file: &str, v: &TValue, want: &[usize]) -> Result<Vec<f32>> {
    if v.shape() != want {
        return Err(Error::Interface {
            file: file.into(),
            message: format!("output shape {:?}, expected {want:?}", v.shape()),
        });
    }
    let view = v.to_plain_array_view::<f32>().map_err(|e| graph_err(file, e))?;
    Ok(view.iter().copied().collect())
}

/// The bundle's graphs as a `dv-core` aggregator for one size.
struct Graphs<'p> {
    plans: &'p Plans,
    base_file: &'p str,
    agg_file: &'p str,
    shape: [usize; 5],
    base_time: Duration,
    passes: Vec<Duration>,
}

impl Graphs<'_> {
    fn volume(&self, v: &VolumeView<'_>) -> Result<Tensor> {
        let data = match v.data() {
            VolumeData::F16(d) => {
                let mut out = vec![0.0f32; d.len()];
                half::slice::HalfFloatSliceExt::convert_to_f32_slice(d, &mut out);
                out
            }
            VolumeData::F32(d) => d.to_vec(),
        };
        tensor(&self.shape, data)
    }

    fn cost(&self, file: &str, out: TVec<TValue>, cost: &mut [f32]) -> Result<()> {
        let want = [1, 1, LEVELS, self.shape[3], self.shape[4]];
        let v = to_vec(file, &out[0], &want)?;
        cost.copy_from_slice(&v);
        Ok(())
    }
}

impl Aggregator for Graphs<'_> {
    type Error = Error;

    fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<()> {
        let t0 = Instant::now();
        let vol = self.volume(v)?;
        let out = self
            .plans
            .base
            .run(tvec![vol.into()])
            .map_err(|e| graph_err(self.base_file, e))?;
        self.cost(self.base_file, out, cost)?;
        self.base_time = t0.elapsed();
        Ok(())
    }

    fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<()> {
        let t0 = Instant::now();
        let vol = self.volume(v)?;
        let filt = tensor(&[1, 1, LEVELS, self.shape[3], self.shape[4]], w.to_vec())?;
        let out = self
            .plans
            .aggregator
            .run(tvec![vol.into(), filt.into()])
            .map_err(|e| graph_err(self.agg_file, e))?;
        self.cost(self.agg_file, out, cost)?;
        self.passes.push(t0.elapsed());
        Ok(())
    }
}

/// Padded size of one side.
fn padded(side: usize, multiple: usize) -> usize {
    side.div_ceil(multiple) * multiple
}

/// Largest accepted input side.
pub const MAX_SIDE: usize = 8192;

impl Pipeline {
    /// Parses the bundle's graphs and checks their interfaces.
    pub fn new(bundle: Bundle, options: Options) -> Result<Pipeline> {
        let g = bundle.manifest().graphs.clone();
        let encoder = parse(&bundle, &g.encoder)?;
        let base = parse(&bundle, &g.base_aggregator)?;
        let aggregator = parse(&bundle, &g.aggregator)?;
        Ok(Pipeline {
            bundle,
            options,
            encoder,
            base,
            aggregator,
            plans: HashMap::new(),
        })
    }

    /// The bundle.
    pub fn bundle(&self) -> &Bundle {
        &self.bundle
    }

    /// Estimated working memory (bytes) of a frame of padded size `width × height`.
    pub fn memory_estimate(&self, width: usize, height: usize) -> usize {
        let m = self.bundle.manifest();
        let cells = (width / 4) * (height / 4);
        let vol = m.channels * LEVELS * cells;
        // f16 volume + the f32 graph input + graph activations (~ the volume again) + workspace.
        vol * 2 + vol * 4 * 2 + 8 * LEVELS * cells * 4 + 16 * width * height * 4
    }

    fn check_inputs(&self, left: &Image<'_>, right: &Image<'_>) -> Result<(usize, usize)> {
        if left.width != right.width || left.height != right.height {
            return Err(Error::Input(format!(
                "left is {}x{}, right is {}x{}: a rectified pair has one size",
                left.width, left.height, right.width, right.height
            )));
        }
        let (w, h) = (left.width, left.height);
        if w < 16 || h < 16 || w > MAX_SIDE || h > MAX_SIDE {
            return Err(Error::Input(format!(
                "{w}x{h} is outside 16..={MAX_SIDE} pixels per side"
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
        let m = self.bundle.manifest().pad_multiple;
        let (pw, ph) = (padded(w, m), padded(h, m));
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
        let mut out = vec![0.0f32; 3 * pw * ph];
        for y in 0..ph {
            let sy = y.min(im.height - 1);
            for x in 0..pw {
                let sx = x.min(im.width - 1);
                let p = &im.rgb[(sy * im.width + sx) * 3..][..3];
                for c in 0..3 {
                    out[(c * ph + y) * pw + x] = (p[c] as f32 / 255.0 - n.mean[c]) / n.std[c];
                }
            }
        }
        out
    }

    fn ensure_plans(&mut self, pw: usize, ph: usize) -> Result<Duration> {
        if self.plans.contains_key(&(pw, ph)) {
            return Ok(Duration::ZERO);
        }
        let t0 = Instant::now();
        let g = &self.bundle.manifest().graphs;
        let c = self.bundle.manifest().channels;
        let img = [1, 3, ph, pw];
        let vol = [1, c, LEVELS, ph / 4, pw / 4];
        let filt = [1, 1, LEVELS, ph / 4, pw / 4];
        let plans = Plans {
            encoder: plan(&self.encoder, &g.encoder.file, &[&img, &img])?,
            base: plan(&self.base, &g.base_aggregator.file, &[&vol])?,
            aggregator: plan(&self.aggregator, &g.aggregator.file, &[&vol, &filt])?,
        };
        self.plans.insert((pw, ph), plans);
        Ok(t0.elapsed())
    }

    /// Runs the encoder on normalised padded planes; returns the four feature maps.
    pub fn encode(&mut self, left: &[f32], right: &[f32], pw: usize, ph: usize) -> Result<[Vec<f32>; 4]> {
        self.ensure_plans(pw, ph)?;
        let plans = &self.plans[&(pw, ph)];
        let file = &self.bundle.manifest().graphs.encoder.file;
        let shape = [1, 3, ph, pw];
        let out = plans
            .encoder
            .run(tvec![
                tensor(&shape, left.to_vec())?.into(),
                tensor(&shape, right.to_vec())?.into()
            ])
            .map_err(|e| graph_err(file, e))?;
        let v = &self.bundle.manifest().volume;
        let (h, w) = (ph / 4, pw / 4);
        Ok([
            to_vec(file, &out[0], &[1, v.gwc_features, h, w])?,
            to_vec(file, &out[1], &[1, v.gwc_features, h, w])?,
            to_vec(file, &out[2], &[1, v.cat_features, h, w])?,
            to_vec(file, &out[3], &[1, v.cat_features, h, w])?,
        ])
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
        let g = &self.bundle.manifest().graphs;
        Graphs {
            plans: &self.plans[&(pw, ph)],
            base_file: &g.base_aggregator.file,
            agg_file: &g.aggregator.file,
            shape: [1, channels, LEVELS, grid.h(), grid.w()],
            base_time: Duration::ZERO,
            passes: Vec::new(),
        }
    }

    /// One frame with the seeded PCG32 noise.
    pub fn run(&mut self, left: &Image<'_>, right: &Image<'_>, config: &Config, seed: u64) -> Result<Output> {
        self.run_with_noise(left, right, config, &mut Pcg32::new(seed))
    }

    /// One frame with any noise source (e.g. recorded draws).
    pub fn run_with_noise<N: NoiseSource>(
        &mut self,
        left: &Image<'_>,
        right: &Image<'_>,
        config: &Config,
        noise: &mut N,
    ) -> Result<Output> {
        let t_start = Instant::now();
        let (pw, ph) = self.check_inputs(left, right)?;
        config.validate()?; // before any graph work
        let mut timings = Timings {
            plan: self.ensure_plans(pw, ph)?,
            ..Timings::default()
        };
        let t0 = Instant::now();
        let (l, r) = (self.prepare(left, pw, ph), self.prepare(right, pw, ph));
        timings.prepare = t0.elapsed();
        let t0 = Instant::now();
        let [gl, gr, cl, cr] = self.encode(&l, &r, pw, ph)?;
        timings.encoder = t0.elapsed();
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
        let mut vol = vec![f16::ZERO; recipe.channels() * LEVELS * grid.cells()];
        build(&recipe, &feats, LEVELS, &mut vol)?;
        drop((gl, gr, cl, cr));
        timings.volume = t0.elapsed();
        let view = VolumeView::new(VolumeData::F16(&vol), recipe.channels(), LEVELS, grid.h(), grid.w())?;

        let t0 = Instant::now();
        let sampler = Sampler::<LEVELS>::new(config.clone(), TimeBias::new(self.bundle.time_bias())?)?;
        let mut graphs = self.graphs(pw, ph, recipe.channels(), grid);
        let mut slab = vec![0.0f32; Workspace::<LEVELS>::len(grid, config)];
        let mut ws = Workspace::<LEVELS>::new(grid, config, &mut slab)?;
        let (w0, h0) = (left.width, left.height);
        let crop = |full: &[f32]| -> Vec<f32> {
            let mut out = Vec::with_capacity(w0 * h0);
            for y in 0..h0 {
                out.extend_from_slice(&full[y * pw..y * pw + w0]);
            }
            out
        };
        let keep = self.options.keep_steps;
        let mut steps = Vec::new();
        sampler
            .run_observed(&view, &mut graphs, noise, &mut ws, |r| {
                if keep {
                    steps.push(crop(r.disparity));
                }
            })
            .map_err(|e| match e {
                dv_core::SampleError::Core(c) => Error::Core(c),
                dv_core::SampleError::Aggregator(a) => a,
            })?;
        timings.sampler = t0.elapsed();
        timings.base = graphs.base_time;
        timings.passes = graphs.passes;
        let out = Output {
            width: w0,
            height: h0,
            disparity: crop(ws.disparity()),
            uncertainty: crop(ws.uncertainty()),
            base: crop(ws.base_disparity()),
            steps,
            timings: Timings {
                total: t_start.elapsed(),
                ..timings
            },
        };
        Ok(out)
    }
}
