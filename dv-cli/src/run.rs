//! What every running command shares: the model options, the method (base or a sampler
//! configuration) and one frame.

use crate::embedded;
use crate::io::Rgb;
use anyhow::{bail, Context, Result};
use dv_tract::bundle::{ablated_name, steps_name};
use dv_tract::dv_core::config::{Config, Preset};
use dv_tract::pipeline::{MAX_SIDE, MIN_SIDE};
use dv_tract::warm::Start;
use dv_tract::{Bundle, Image, Limit, MemoryPolicy, Options, Output, Pipeline, Precision, WarmStart};
use std::path::PathBuf;
use std::time::Duration;

/// Model and sampler options.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelArgs {
    /// Model bundle: a folder, a .tar/.tgz archive, or an NNEF bundle [default: built in]
    #[arg(long, value_name = "PATH")]
    pub model: Option<PathBuf>,
    /// Sampler preset: acvnet-sceneflow, pcwnet-kitti12, igev-kitti15, paper, no-iteration, or
    /// `base` (the base network alone) [default: the model's]
    #[arg(long)]
    pub preset: Option<String>,
    /// DDIM steps (the paper's step ablation on the acvnet-sceneflow schedule), 1 to 32
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=32))]
    pub steps: Option<u32>,
    /// Turn volume renewal off (ablation)
    #[arg(long)]
    pub no_renewal: bool,
    /// Turn dense integration off: the last step alone (ablation)
    #[arg(long)]
    pub no_integration: bool,
    /// Anytime inference: run DDIM steps only while the next fits in this many milliseconds
    /// since the frame started (planning excluded); the base pass always runs, and a step cut
    /// short stands alone (DESIGN.md §1.7)
    #[arg(long, value_name = "MS", value_parser = parse_deadline)]
    pub deadline_ms: Option<f64>,
    /// Run at most K DDIM steps (0: the base pass alone): the deadline by count, deterministic
    #[arg(long, value_name = "K", conflicts_with = "deadline_ms")]
    pub max_steps: Option<usize>,
    /// Noise seed: the same seed and inputs give bit-identical outputs
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Graph precision: f32, f16 (native on ARM FP16 cores only) or int8
    #[arg(long, default_value = "f32", value_parser = parse_precision)]
    pub precision: Precision,
    /// Threads for the graph runs
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=256))]
    pub threads: u16,
    /// Refuse frames that need more working memory than this (MB)
    #[arg(long, default_value_t = 1024, value_name = "MB")]
    pub memory_limit: usize,
    /// Keep up to this many MB of freed large buffers for the next pass's identical tensors:
    /// faster, but resident (dv-cli/README.md, "Allocator"; 1024 makes a 640x480 frame ~20 %
    /// faster for ~190 MB more RSS); 0 = off; `auto`: as many as keep each frame's estimated
    /// peak under 150 MB (none at 640x480 or with int8 graphs, ~70 MB at 320x240)
    #[arg(long, default_value = "auto", value_name = "MB|auto", value_parser = parse_retain,
          help_heading = "Expert options (memory and graph layout; the defaults just work)", hide_short_help = true)]
    pub retain: Retain,
    /// Run every aggregator layer in tract: otherwise their convolutions of the volume (1x1x1
    /// and stride-2 3x3x3) and their top (upsampling interleave, skip, head) run in dv-core
    /// (faster, less memory; for comparisons)
    #[arg(
        long,
        help_heading = "Expert options (memory and graph layout; the defaults just work)",
        hide_short_help = true
    )]
    pub layers_in_graph: bool,
    /// Leave the C allocator's policy alone (glibc keeps freed memory resident): peak RSS ~36 MB
    /// higher at 640x480, frames as fast
    #[arg(
        long,
        help_heading = "Expert options (memory and graph layout; the defaults just work)",
        hide_short_help = true
    )]
    pub keep_heap: bool,
    /// Back large tensors with 4 kB pages only: by default fresh blocks of 2 MB and more ask
    /// the kernel for transparent huge pages (Linux THP in `madvise` or `always` mode), which
    /// saves most of a frame's page faults (dv-cli/README.md, "Allocator"; off anyway with
    /// --keep-heap and in the static x86_64 build)
    #[arg(
        long,
        help_heading = "Expert options (memory and graph layout; the defaults just work)",
        hide_short_help = true
    )]
    pub small_pages: bool,
    /// Fail unless the model covers disparities up to this many pixels
    #[arg(long, value_name = "PX")]
    pub max_disp: Option<f32>,
}

/// How many freed large buffers the allocator keeps for reuse (`--retain`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Retain {
    /// Per frame, as many bytes as keep the frame's estimated peak under [`AUTO_PEAK_MB`]
    /// ([`Pipeline::retain_budget`]).
    Auto,
    /// A fixed budget in MB (0: off).
    Mb(usize),
}

/// The peak RSS `--retain auto` keeps a frame under (MB): the pipeline's goal at 640×480.
pub const AUTO_PEAK_MB: usize = 150;

impl std::fmt::Display for Retain {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Retain::Auto => f.write_str("auto"),
            Retain::Mb(mb) => write!(f, "{mb}"),
        }
    }
}

/// Parses `auto` or a whole number of MB.
pub fn parse_retain(s: &str) -> Result<Retain, String> {
    if s.eq_ignore_ascii_case("auto") {
        return Ok(Retain::Auto);
    }
    s.parse()
        .map(Retain::Mb)
        .map_err(|_| format!("`{s}` is neither `auto` nor a whole number of MB"))
}

/// Parses a positive, finite number of milliseconds.
fn parse_deadline(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(ms) if ms.is_finite() && ms > 0.0 && ms < 1e9 => Ok(ms),
        _ => Err(format!("`{s}` is not a positive number of milliseconds")),
    }
}

/// Parses `f32`, `f16` or `int8`.
pub fn parse_precision(s: &str) -> Result<Precision, String> {
    s.parse().map_err(|e: dv_tract::Error| e.to_string())
}

/// Parses a frame size `WIDTHxHEIGHT`, each side within the runtime's limits (16 to 8192).
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or("expected WIDTHxHEIGHT, e.g. 640x480")?;
    let p = |v: &str| v.parse::<usize>().map_err(|_| format!("`{v}` is not a size"));
    let (w, h) = (p(w)?, p(h)?);
    let sides = MIN_SIDE..=MAX_SIDE;
    if !sides.contains(&w) || !sides.contains(&h) {
        return Err(format!("each side must be {MIN_SIDE} to {MAX_SIDE} pixels"));
    }
    Ok((w, h))
}

/// What produces a disparity.
#[derive(Debug, Clone)]
pub enum Method {
    /// The base network alone.
    Base,
    /// The DiffuVolume sampler with this configuration, named for reports.
    Sampler(String, Config),
}

impl Method {
    /// Its name in reports.
    pub fn name(&self) -> &str {
        match self {
            Method::Base => "base",
            Method::Sampler(n, _) => n,
        }
    }

    /// How many DDIM steps (aggregator passes after the base) it runs.
    pub fn steps(&self) -> usize {
        match self {
            Method::Base => 0,
            Method::Sampler(_, c) => c.steps,
        }
    }

    /// A preset name (or `base`).
    pub fn preset(name: &str) -> Result<Method> {
        if name == "base" {
            return Ok(Method::Base);
        }
        let p: Preset = name.parse().map_err(|_| {
            let all: Vec<&str> = Preset::ALL.iter().map(|p| p.name()).collect();
            anyhow::anyhow!("unknown preset `{name}` (base, {})", all.join(", "))
        })?;
        Ok(Method::Sampler(p.name().into(), p.config()))
    }
}

impl ModelArgs {
    /// Loads the bundle (the built-in one by default) and checks `--max-disp`.
    pub fn bundle(&self) -> Result<Bundle> {
        let b = match &self.model {
            Some(p) => Bundle::load(p).with_context(|| format!("model {}", p.display()))?,
            None => embedded::bundle().context("built-in model")?,
        };
        if let Some(d) = self.max_disp {
            let m = b.manifest().maxdisp as f32;
            if !(d.is_finite() && d > 0.0) {
                bail!("--max-disp must be a positive number of pixels");
            }
            if d > m {
                bail!("--max-disp {d}: the model covers disparities up to {m} px only");
            }
        }
        Ok(b)
    }

    /// These options as command-line arguments, for a child process that must run the same
    /// model and method (`dv bench` runs each setting in its own; precision and threads are
    /// the caller's).
    pub fn child_args(&self) -> Vec<std::ffi::OsString> {
        let mut v: Vec<std::ffi::OsString> = Vec::new();
        let mut pair = |k: &str, val: String| v.extend([k.into(), val.into()]);
        pair("--seed", self.seed.to_string());
        pair("--memory-limit", self.memory_limit.to_string());
        pair("--retain", self.retain.to_string());
        if let Some(p) = &self.preset {
            pair("--preset", p.clone());
        }
        if let Some(s) = self.steps {
            pair("--steps", s.to_string());
        }
        if let Some(d) = self.max_disp {
            pair("--max-disp", d.to_string());
        }
        if let Some(ms) = self.deadline_ms {
            pair("--deadline-ms", ms.to_string());
        }
        if let Some(k) = self.max_steps {
            pair("--max-steps", k.to_string());
        }
        let flags = [
            (self.no_renewal, "--no-renewal"),
            (self.no_integration, "--no-integration"),
            (self.layers_in_graph, "--layers-in-graph"),
            (self.keep_heap, "--keep-heap"),
            (self.small_pages, "--small-pages"),
        ];
        v.extend(flags.iter().filter(|f| f.0).map(|f| f.1.into()));
        if let Some(m) = &self.model {
            v.extend(["--model".into(), m.clone().into_os_string()]);
        }
        v
    }

    /// The method these options name, with the bundle's default ([`Bundle::default_config`]) as fallback.
    pub fn method(&self, bundle: &Bundle) -> Result<Method> {
        // `--steps N` alone is the paper's step ablation of the acvnet-sceneflow schedule,
        // whatever the bundle's default preset is.
        let mut m = match (&self.preset, self.steps) {
            (Some(p), _) => Method::preset(p)?,
            (None, Some(_)) => Method::preset(Preset::AcvnetSceneflow.name())?,
            // The bundle's default, which may have the preset's renewal off.
            (None, None) => Method::Sampler(bundle.default_name(), bundle.default_config()),
        };
        if let Some(s) = self.steps {
            if !matches!(&m, Method::Sampler(n, _) if n == Preset::AcvnetSceneflow.name()) {
                bail!(
                    "--steps applies to the acvnet-sceneflow schedule only (not `{}`)",
                    m.name()
                );
            }
            m = Method::Sampler(steps_name(s as usize), Config::ablation_steps(s as usize)?);
        }
        self.ablate(m)
    }

    /// `m` with `--no-renewal` / `--no-integration` applied.
    fn ablate(&self, mut m: Method) -> Result<Method> {
        if self.no_renewal || self.no_integration {
            let Method::Sampler(n, mut c) = m else {
                bail!("--no-renewal / --no-integration need a sampler preset, not `base`");
            };
            // A flag names only what it turns off (the bundle's default may have it off already).
            let renewal_off = self.no_renewal && c.renewal.is_some();
            let integration_off = self.no_integration && c.integrates();
            if renewal_off {
                c = c.without_renewal();
            }
            if integration_off {
                c = c.without_integration();
            }
            m = Method::Sampler(ablated_name(&n, renewal_off, integration_off), c);
        }
        Ok(m)
    }

    /// A pipeline for the bundle with these options.
    pub fn pipeline(&self, bundle: Bundle, keep_steps: bool) -> Result<Pipeline> {
        let memory = MemoryPolicy {
            limit_mb: self.memory_limit,
            lean_heap: !self.keep_heap,
            retain: match self.retain {
                Retain::Auto => dv_tract::Retain::Auto {
                    peak: AUTO_PEAK_MB << 20,
                },
                Retain::Mb(mb) => dv_tract::Retain::Bytes(mb.saturating_mul(1 << 20)),
            },
            // Not with the kept heap: glibc then serves large blocks from a heap it reuses.
            huge_pages: !self.small_pages && !self.keep_heap && !crate::ALLOCATOR_REUSES_RANGES,
            allocator: Some(&crate::GLOBAL),
        };
        let options = Options {
            memory,
            keep_steps,
            precision: self.precision,
            threads: self.threads as usize,
            layers_in_graph: self.layers_in_graph,
        };
        Pipeline::new(bundle, options).context("cannot prepare the model")
    }
}

impl ModelArgs {
    /// How far each frame's schedule may run (`--deadline-ms`, `--max-steps`).
    pub fn limit(&self) -> Limit {
        match (self.deadline_ms, self.max_steps) {
            (Some(ms), _) => Limit::Deadline(Duration::from_secs_f64(ms / 1e3)),
            (None, Some(k)) => Limit::Steps(k),
            (None, None) => Limit::Full,
        }
    }

    /// The bundle, the method and a pipeline, in one step.
    pub fn prepare(&self, keep_steps: bool) -> Result<(Pipeline, Method)> {
        let bundle = self.bundle()?;
        let method = self.method(&bundle)?;
        Ok((self.pipeline(bundle, keep_steps)?, method))
    }
}

/// One frame with `method`, its schedule cut short by `limit`.
pub fn frame(p: &mut Pipeline, left: &Rgb, right: &Rgb, method: &Method, seed: u64, limit: Limit) -> Result<Output> {
    frame_from(p, left, right, method, seed, limit, None)
}

/// [`frame`], warm-started from `prior` (a disparity of the input's size) when given.
pub fn frame_from(
    p: &mut Pipeline,
    left: &Rgb,
    right: &Rgb,
    method: &Method,
    seed: u64,
    limit: Limit,
    prior: Option<&[f32]>,
) -> Result<Output> {
    let l = Image::new(left.width, left.height, &left.data);
    let r = Image::new(right.width, right.height, &right.data);
    Ok(match method {
        Method::Base => p.run_base(&l, &r)?,
        Method::Sampler(_, c) => match prior {
            Some(d) => p.run_warm(&l, &r, c, seed, limit, d)?,
            None => p.run_limited(&l, &r, c, seed, limit)?,
        },
    })
}

/// `--warm-start` over a stream of frames (DESIGN.md §1.8): decides each frame's start and
/// remembers the last good answer.
pub struct Warm {
    rule: WarmStart,
    /// Frames started warm, cold, at a scene cut, after an unsure answer.
    pub counts: [usize; 4],
}

impl Warm {
    /// The default rule, or an error for a method without a base pass to save.
    pub fn new(method: &Method) -> Result<Warm> {
        if matches!(method, Method::Base) {
            bail!("--warm-start needs a sampler method: the base pass is all of `base`");
        }
        Ok(Warm {
            rule: WarmStart::new(),
            counts: [0; 4],
        })
    }

    /// One frame, started as the rule says; returns the output and how it started.
    pub fn frame(
        &mut self,
        p: &mut Pipeline,
        left: &Rgb,
        right: &Rgb,
        method: &Method,
        seed: u64,
        limit: Limit,
    ) -> Result<(Output, Start)> {
        let image = Image::new(left.width, left.height, &left.data);
        let (start, prior) = self.rule.decide(&image);
        let o = frame_from(p, left, right, method, seed, limit, prior);
        self.counts[start as usize] += 1;
        match &o {
            Ok(o) => {
                self.rule.record(&image, o);
            }
            Err(_) => self.rule.reset(),
        }
        Ok((o?, start))
    }

    /// Forgets the previous frame: the next starts cold (after a frame that failed early).
    pub fn reset(&mut self) {
        self.rule.reset();
    }

    /// The counts as JSON.
    pub fn json(&self) -> serde_json::Value {
        let [warm, cold, cut, unsure] = self.counts;
        serde_json::json!({"warm": warm, "cold": cold, "scene_cut": cut, "unsure": unsure})
    }
}

/// A start's name in reports.
pub fn start_name(s: Start) -> &'static str {
    match s {
        Start::Warm => "warm",
        Start::Cold => "cold",
        Start::SceneCut => "scene-cut",
        Start::Unsure => "unsure",
    }
}
