//! `dv eval`: per-image and mean EPE / bad-1 / bad-2 / bad-3 / D1 over a dataset folder.

use crate::colormap;
use crate::datasets::{self, Format, Frame};
use crate::io::{self, Map, Outputs};
use crate::progress::Progress;
use crate::run::{self, Method, ModelArgs};
use anyhow::{bail, Context, Result};
use dv_tract::dv_core::metrics::{evaluate, Mean, Metrics};
use dv_tract::Pipeline;
use serde_json::json;
use std::path::PathBuf;
use std::process::ExitCode;

/// `dv eval`.
#[derive(clap::Args, Debug)]
#[command(after_help = "Examples:
  dv eval --format synthetic data/synthetic/test
  dv eval --format kitti2015 ~/kitti2015/training --compare --json > kitti.json
  dv eval --format middlebury ~/MiddEval3/trainingQ --error-maps errors/ --memory-limit 4096

Metrics (DESIGN §6) on pixels with 0 < gt < maxdisp: EPE = mean |d - gt|, bad-x = share with
error > x px, D1 = share with error > 3 px and > 5 % of gt; per image, then averaged over
images. A frame that fails to load is reported and skipped; the exit status is then 3.")]
pub struct EvalArgs {
    /// Dataset folder
    pub dir: PathBuf,
    /// Dataset layout
    #[arg(long, value_enum)]
    pub format: Format,
    /// Print JSON on stdout instead of the table
    #[arg(long)]
    pub json: bool,
    /// Write an error map PNG per frame and method into this folder (|d - gt| over 0..5 px)
    #[arg(long, value_name = "DIR")]
    pub error_maps: Option<PathBuf>,
    /// Compare base, no-iteration and the preset (default: the model's) in one run
    #[arg(long)]
    pub compare: bool,
    /// Evaluate at most this many frames (the first ones by name)
    #[arg(long, value_name = "N")]
    pub limit: Option<usize>,
    /// Frames in name order are a video: start each from the previous one's answer where the
    /// warm-start rule allows (DESIGN.md §1.8; sampler methods only)
    #[arg(long)]
    pub warm_start: bool,
    #[command(flatten)]
    pub model: ModelArgs,
}

struct Scored {
    name: String,
    metrics: Metrics,
    ms: f64,
    /// DDIM steps run (fewer than the method's under `--deadline-ms` / `--max-steps`).
    steps: usize,
    /// How it started, under `--warm-start`.
    start: Option<&'static str>,
}

/// One frame's result: its scores, time, steps run, disparity and ground truth.
struct Shot {
    metrics: Metrics,
    ms: f64,
    steps: usize,
    start: Option<&'static str>,
    disparity: Map,
    gt: Map,
}

struct MethodResult {
    method: String,
    /// The method's DDIM steps (a limit may run fewer).
    steps: usize,
    frames: Vec<Scored>,
    failed: Vec<(String, String)>,
    /// Frames per start under `--warm-start`.
    starts: Option<serde_json::Value>,
}

fn one(
    p: &mut Pipeline,
    f: &Frame,
    method: &Method,
    model: &ModelArgs,
    warm: Option<&mut run::Warm>,
    maxdisp: f32,
) -> Result<Shot> {
    let left = io::read_rgb(&f.left)?;
    let right = io::read_rgb(&f.right)?;
    let gt = io::read_disparity(&f.gt)?;
    if (gt.width, gt.height) != (left.width, left.height) {
        bail!(
            "ground truth is {}x{}, the images {}x{}",
            gt.width,
            gt.height,
            left.width,
            left.height
        );
    }
    let (o, start) = match warm {
        Some(w) => {
            let (o, s) = w.frame(p, &left, &right, method, model.seed, model.limit())?;
            (o, Some(run::start_name(s)))
        }
        None => (run::frame(p, &left, &right, method, model.seed, model.limit())?, None),
    };
    Ok(Shot {
        start,
        metrics: evaluate(&o.disparity, &gt.data, maxdisp)?,
        ms: o.timings.total.as_secs_f64() * 1e3,
        steps: o.steps_done,
        disparity: Map::new(o.width, o.height, o.disparity),
        gt,
    })
}

/// Mean DDIM steps run over scored frames.
fn mean_steps(frames: &[Scored]) -> f64 {
    frames.iter().map(|s| s.steps as f64).sum::<f64>() / frames.len().max(1) as f64
}

fn error_map(d: &Map, gt: &Map) -> Vec<u8> {
    let err: Vec<f32> = d
        .data
        .iter()
        .zip(&gt.data)
        .map(|(a, g)| {
            if g.is_finite() && *g > 0.0 {
                (a - g).abs()
            } else {
                f32::NAN
            }
        })
        .collect();
    colormap::render(&err, d.width, d.height, (0.0, 5.0), true)
}

fn line(name: &str, m: &Metrics, ms: f64) -> String {
    format!(
        "{name:<28} {:>8.3} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>9.0}",
        m.epe,
        m.bad1 * 100.0,
        m.bad2 * 100.0,
        m.bad3 * 100.0,
        m.d1 * 100.0,
        ms
    )
}

fn header() -> String {
    let h = ["EPE/px", "bad-1%", "bad-2%", "bad-3%", "D1%", "time/ms"];
    format!(
        "{:<28} {:>8} {:>7} {:>7} {:>7} {:>7} {:>9}",
        "frame", h[0], h[1], h[2], h[3], h[4], h[5]
    )
}

fn metrics_json(m: &Metrics) -> serde_json::Value {
    json!({"epe": m.epe, "bad1": m.bad1, "bad2": m.bad2, "bad3": m.bad3, "d1": m.d1, "pixels": m.count})
}

pub fn eval(a: EvalArgs) -> Result<ExitCode> {
    let mut frames = datasets::frames(a.format, &a.dir)?;
    if let Some(n) = a.limit {
        frames.truncate(n);
    }
    if let Some(d) = &a.error_maps {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let bundle = a.model.bundle()?;
    let maxdisp = bundle.manifest().maxdisp as f32;
    let main = a.model.method(&bundle)?;
    let methods = if a.compare {
        let mut m = vec![Method::Base, Method::preset("no-iteration")?];
        if !matches!(main.name(), "base" | "no-iteration") {
            m.push(main);
        }
        m
    } else {
        vec![main]
    };
    let model_name = bundle.manifest().name.clone();
    let mut p = a.model.pipeline(bundle, false)?;
    let bar = Progress::new((frames.len() * methods.len()) as u64);
    let say = |s: String| bar.println(&s);
    let mut results = Vec::new();
    for method in &methods {
        if !a.json {
            say(format!(
                "== {} on {} ({:?}, {} frames)",
                method.name(),
                a.dir.display(),
                a.format,
                frames.len()
            ));
            say(header());
        }
        let mut r = MethodResult {
            method: method.name().to_string(),
            steps: method.steps(),
            frames: Vec::new(),
            failed: Vec::new(),
            starts: None,
        };
        let mut warm = match method {
            Method::Sampler(..) if a.warm_start => Some(run::Warm::new(method)?),
            _ => None,
        };
        for f in &frames {
            bar.set_message(format!("{} {}", method.name(), f.name));
            match one(&mut p, f, method, &a.model, warm.as_mut(), maxdisp) {
                Ok(Shot {
                    metrics: m,
                    ms,
                    steps,
                    start,
                    disparity: d,
                    gt,
                }) => {
                    if let Some(dir) = &a.error_maps {
                        let path = dir.join(format!("{}_{}.png", f.name.replace(['/', '\\'], "_"), method.name()));
                        let mut out = Outputs::new(&[&f.left, &f.right, &f.gt]);
                        out.check(&path, &[&path])?;
                        let rows = d.height + colormap::LEGEND_ROWS;
                        out.stage(&path, &io::rgb_png_bytes(d.width, rows, error_map(&d, &gt))?)?;
                        out.commit()?;
                    }
                    if !a.json {
                        say(line(&f.name, &m, ms));
                    }
                    r.frames.push(Scored {
                        name: f.name.clone(),
                        metrics: m,
                        ms,
                        steps,
                        start,
                    });
                }
                Err(e) => {
                    if let Some(w) = &mut warm {
                        w.reset();
                    }
                    let msg = format!("{e:#}");
                    eprintln!("dv: {}: skipped: {msg}", f.name);
                    r.failed.push((f.name.clone(), msg));
                }
            }
            bar.inc(1);
        }
        if !a.json {
            let mut mean = Mean::default();
            r.frames.iter().for_each(|s| mean.add(&s.metrics));
            let ms = r.frames.iter().map(|s| s.ms).sum::<f64>() / r.frames.len().max(1) as f64;
            say(line(&format!("mean of {}", mean.images()), &mean.mean(), ms));
            if a.model.limit() != dv_tract::Limit::Full && !r.frames.is_empty() {
                say(format!(
                    "DDIM steps run: mean {:.2} of {}",
                    mean_steps(&r.frames),
                    method.steps()
                ));
            }
        }
        r.starts = warm.as_ref().map(run::Warm::json);
        if let (Some(w), false) = (&warm, a.json) {
            let [warm, cold, cut, unsure] = w.counts;
            say(format!(
                "starts: {warm} warm, {cold} cold, {cut} at a scene cut, {unsure} after an unsure answer"
            ));
        }
        results.push(r);
    }
    bar.finish_and_clear();
    if a.json {
        let methods: Vec<_> = results
            .iter()
            .map(|r| {
                let mut mean = Mean::default();
                r.frames.iter().for_each(|s| mean.add(&s.metrics));
                json!({
                    "method": r.method,
                    "mean": metrics_json(&mean.mean()),
                    "steps": r.steps,
                    "starts": r.starts,
                    "mean_steps_done": mean_steps(&r.frames),
                    "frames": r.frames.iter().map(|s| {
                        let mut v = metrics_json(&s.metrics);
                        v["name"] = json!(s.name);
                        v["time_ms"] = json!(s.ms);
                        v["steps_done"] = json!(s.steps);
                        v["start"] = json!(s.start);
                        v
                    }).collect::<Vec<_>>(),
                    "failed": r.failed.iter().map(|(n, e)| json!({"name": n, "error": e})).collect::<Vec<_>>(),
                })
            })
            .collect();
        let doc = json!({
            "dir": a.dir.display().to_string(),
            "format": format!("{:?}", a.format).to_lowercase(),
            "model": model_name,
            "precision": a.model.precision.name(),
            "seed": a.model.seed,
            "methods": methods,
        });
        println!("{}", serde_json::to_string_pretty(&doc)?);
    }
    let failed: usize = results.iter().map(|r| r.failed.len()).sum();
    if results.iter().all(|r| r.frames.is_empty()) {
        bail!("no frame could be evaluated ({failed} failed)");
    }
    Ok(if failed > 0 {
        eprintln!("dv: {failed} frame run(s) failed");
        ExitCode::from(3)
    } else {
        ExitCode::SUCCESS
    })
}
