//! `dv infer` and `dv demo`.

use crate::colormap;
use crate::embedded;
use crate::io::{self, Map, Outputs, Rgb};
use crate::metric::{self, Calib, CalibArgs};
use crate::report;
use crate::run::{self, ModelArgs};
use anyhow::{bail, Context, Result};
use dv_tract::dv_core::metrics::evaluate;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The file type of a sequence's disparity, uncertainty and depth files.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ext {
    /// Float PFM (disparity and uncertainty in pixels, depth in metres).
    Pfm,
    /// 16-bit PNG (disparity x 256 as KITTI, depth in millimetres).
    Png,
}

impl Ext {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Ext::Pfm => "pfm",
            Ext::Png => "png",
        }
    }
}

/// Colour-map options.
#[derive(clap::Args, Debug, Clone)]
pub struct ColorArgs {
    /// Fixed colour range `MIN:MAX` in pixels [default: 0 to the largest disparity]
    #[arg(long, value_name = "MIN:MAX", value_parser = parse_range)]
    pub color_range: Option<(f32, f32)>,
    /// Leave the legend strip (colour bar with ticks at quarters of the range) off
    #[arg(long)]
    pub no_legend: bool,
}

fn parse_range(s: &str) -> Result<(f32, f32), String> {
    let (a, b) = s.split_once(':').ok_or("expected MIN:MAX, e.g. 0:192")?;
    let p = |v: &str| v.trim().parse::<f32>().map_err(|_| format!("`{v}` is not a number"));
    let (lo, hi) = (p(a)?, p(b)?);
    if !(lo.is_finite() && hi.is_finite() && hi > lo) {
        return Err("need finite MIN < MAX".into());
    }
    Ok((lo, hi))
}

impl ColorArgs {
    /// PNG bytes of the colour picture of `m` and the range used.
    fn png(&self, m: &Map) -> Result<(Vec<u8>, (f32, f32))> {
        let range = self.color_range.unwrap_or_else(|| colormap::auto_range(&m.data));
        let legend = !self.no_legend;
        let rgb = colormap::render(&m.data, m.width, m.height, range, legend);
        let rows = m.height + if legend { colormap::LEGEND_ROWS } else { 0 };
        Ok((io::rgb_png_bytes(m.width, rows, rgb)?, range))
    }
}

/// `dv infer`.
#[derive(clap::Args, Debug)]
#[command(after_help = "Examples:
  dv infer left.png right.png -o disp.pfm
  dv infer left.png right.png -o disp.png --color disp_color.png --color-range 0:192
  dv infer l.jpg r.jpg -o d.pfm --preset base --threads 2
  dv infer l.png r.png -o d.pfm --uncertainty u.pfm --model my-bundle.tgz --seed 7
  dv infer l.png r.png -o d.pfm --calib rig.json --depth depth.png --points cloud.ply
  dv infer l.png r.png -o d.pfm --calib stereo.yml --baseline-scale 0.001 --depth z.pfm
  dv infer cam/left/ cam/right/ -o out/ --color out_color/ --deadline-ms 400 --json
  dv infer 'rec/left_*.png' 'rec/right_*.png' -o out/ --ext png --calib rig.json --depth depth/

Sequence mode (folders or quoted patterns): one model load, the next pair decoded while the
current one runs, a frame that fails is reported and skipped (exit status 3).

The output format follows the extension: .pfm (float, little-endian) or .png (KITTI 16-bit,
value = disparity x 256, 0 = unknown). Inputs: PNG, JPEG, PPM or PGM (grayscale is replicated).")]
pub struct InferArgs {
    /// Left image of a rectified pair; or a folder, or a quoted glob pattern, of left images
    pub left: PathBuf,
    /// Right image; or a folder, or a quoted glob pattern (paired with LEFT by sorted name)
    pub right: PathBuf,
    /// Disparity output (.pfm or .png); a folder in sequence mode, as are --color,
    /// --uncertainty, --depth and --points (each file named after its left image)
    #[arg(short, long, value_name = "FILE|DIR")]
    pub output: PathBuf,
    /// Also write a colour picture of the disparity (PNG)
    #[arg(long, value_name = "FILE.png")]
    pub color: Option<PathBuf>,
    /// Also write the per-pixel uncertainty in pixels (.pfm or .png)
    #[arg(long, value_name = "FILE")]
    pub uncertainty: Option<PathBuf>,
    /// Also write every DDIM step into DIR (created if missing): step_K_disparity.pfm,
    /// step_K_uncertainty.pfm and steps.json (t, the filter's mean entropy, and the filter at
    /// the --probe pixel)
    #[arg(long, value_name = "DIR")]
    pub save_steps: Option<PathBuf>,
    /// The pixel whose filter steps.json records (default: the image centre)
    #[arg(long, value_name = "X,Y", value_parser = parse_point, requires = "save_steps")]
    pub probe: Option<(usize, usize)>,
    /// Sequence mode: the file type of the disparity, uncertainty and depth files (pfm: float;
    /// png: 16-bit, disparity x 256 or depth in mm)
    #[arg(long, value_enum, default_value = "pfm")]
    pub ext: Ext,
    /// Print a JSON summary on stdout (per-frame latency, DDIM steps run, failures)
    #[arg(long)]
    pub json: bool,
    /// Sequence mode: start each frame from the previous one's answer instead of the base
    /// pass, unless the view cut to another scene or that answer was unsure (DESIGN.md §1.8)
    #[arg(long)]
    pub warm_start: bool,
    #[command(flatten)]
    pub colors: ColorArgs,
    #[command(flatten)]
    pub metric: CalibArgs,
    #[command(flatten)]
    pub model: ModelArgs,
}

fn parse_point(s: &str) -> std::result::Result<(usize, usize), String> {
    let (x, y) = s.split_once(',').ok_or("expected X,Y (pixels)")?;
    let num = |v: &str| {
        v.trim()
            .parse::<usize>()
            .map_err(|_| format!("`{v}` is not a pixel coordinate"))
    };
    Ok((num(x)?, num(y)?))
}

/// The files of `--save-steps`: their paths, and the bytes of each once the frame has run.
struct StepFiles {
    dir: PathBuf,
    steps: usize,
    /// The probe pixel, inside the image.
    probe: (usize, usize),
}

impl StepFiles {
    fn disparity(&self, k: usize) -> PathBuf {
        self.dir.join(format!("step_{k}_disparity.pfm"))
    }

    fn uncertainty(&self, k: usize) -> PathBuf {
        self.dir.join(format!("step_{k}_uncertainty.pfm"))
    }

    fn json(&self) -> PathBuf {
        self.dir.join("steps.json")
    }

    fn paths(&self) -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = (0..self.steps)
            .flat_map(|k| [self.disparity(k), self.uncertainty(k)])
            .collect();
        v.push(self.json());
        v
    }

    /// Stages every step's files; takes the steps (they are not needed afterwards).
    fn stage(&self, out: &mut Outputs, o: &mut dv_tract::Output) -> Result<()> {
        let (x, y) = self.probe;
        let mut records = Vec::new();
        for (k, st) in std::mem::take(&mut o.steps).into_iter().enumerate() {
            // The probe's 1/4-resolution cell (the filter lives on the padded grid).
            let cell = (y / 4).min(st.grid.0 - 1) * st.grid.1 + (x / 4).min(st.grid.1 - 1);
            let cells = st.grid.0 * st.grid.1;
            let column: Vec<f32> = st.filter[cell..].iter().step_by(cells).copied().collect();
            records.push(serde_json::json!({
                "index": k,
                "t": st.t,
                "t_next": st.t_next,
                "mean_entropy": st.entropy,
                "probe_entropy": dv_tract::dv_core::filter::entropy(&st.filter, column.len(), cell)?,
                "probe_filter": column,
                "probe_disparity": st.disparity[y * o.width + x],
                "probe_uncertainty": st.uncertainty[y * o.width + x],
            }));
            let (d, u) = (st.disparity, st.uncertainty);
            out.stage(&self.disparity(k), &io::pfm_bytes(&Map::new(o.width, o.height, d)))?;
            out.stage(&self.uncertainty(k), &io::pfm_bytes(&Map::new(o.width, o.height, u)))?;
        }
        let doc = serde_json::json!({
            "width": o.width,
            "height": o.height,
            "probe": [x, y],
            "entropy_unit": "nats",
            "steps": records,
        });
        out.stage(&self.json(), serde_json::to_string_pretty(&doc)?.as_bytes())
    }
}

fn check_png(path: &Path) -> Result<()> {
    if !path.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
        bail!("{}: the colour picture is a PNG (use a .png name)", path.display());
    }
    Ok(())
}

/// Where one pair's outputs go.
pub struct Targets {
    /// The disparity (.pfm or .png).
    pub disparity: PathBuf,
    /// The colour picture (.png).
    pub color: Option<PathBuf>,
    /// The uncertainty (.pfm or .png).
    pub uncertainty: Option<PathBuf>,
    /// Metric depth (.pfm metres or .png millimetres).
    pub depth: Option<PathBuf>,
    /// The point cloud (.ply).
    pub points: Option<PathBuf>,
}

impl Targets {
    /// One pair's outputs as `dv infer`'s options name them.
    fn of(a: &InferArgs) -> Targets {
        Targets {
            disparity: a.output.clone(),
            color: a.color.clone(),
            uncertainty: a.uncertainty.clone(),
            depth: a.metric.depth.clone(),
            points: a.metric.points.clone(),
        }
    }

    /// Every path, the disparity first.
    pub fn paths(&self) -> Vec<&Path> {
        let mut all: Vec<&Path> = vec![&self.disparity];
        all.extend(self.color.as_deref());
        all.extend(self.uncertainty.as_deref());
        all.extend(self.depth.as_deref());
        all.extend(self.points.as_deref());
        all
    }

    /// Checks every path (and `extra`, e.g. `--save-steps` files) before any work.
    pub fn check(&self, out: &Outputs, extra: &[&Path]) -> Result<()> {
        let mut all = self.paths();
        all.extend_from_slice(extra);
        for p in &all {
            out.check(p, &all)?;
        }
        io::check_disparity_path(&self.disparity)?;
        if let Some(u) = &self.uncertainty {
            io::check_disparity_path(u)?;
        }
        if let Some(c) = &self.color {
            check_png(c)?;
        }
        Ok(())
    }
}

/// Stages every output of frame `o` into `out`; returns the lines worth printing (colour
/// range, depth coverage).
pub fn stage_outputs(
    a: &InferArgs,
    t: &Targets,
    out: &mut Outputs,
    left: &Rgb,
    o: &dv_tract::Output,
    calib: Option<&Calib>,
) -> Result<Vec<String>> {
    let mut said = Vec::new();
    let disp = Map::new(o.width, o.height, o.disparity.clone());
    out.stage(&t.disparity, &io::disparity_bytes(&t.disparity, &disp)?)?;
    if let Some(u) = &t.uncertainty {
        let m = Map::new(o.width, o.height, o.uncertainty.clone());
        out.stage(u, &io::disparity_bytes(u, &m)?)?;
    }
    if let Some(c) = &t.color {
        let (png, (lo, hi)) = a.colors.png(&disp)?;
        out.stage(c, &png)?;
        said.push(format!("colour range {lo:.1} to {hi:.1} px"));
    }
    if let Some(c) = calib {
        let z = metric::depth(c, &disp.data, &o.uncertainty, a.metric.max_uncertainty);
        if let Some(p) = &t.depth {
            let bytes = if p.extension().is_some_and(|e| e.eq_ignore_ascii_case("pfm")) {
                io::pfm_bytes(&Map::new(o.width, o.height, z.clone()))
            } else {
                io::gray16_png_bytes(o.width, o.height, metric::millimetres(&z))?
            };
            out.stage(p, &bytes)?;
        }
        if let Some(p) = &t.points {
            out.stage(p, &metric::ply(c, &z, &left.data, o.width))?;
        }
        let known = z.iter().filter(|&&v| v > 0.0).count();
        said.push(format!(
            "depth known at {:.1} % of the pixels (fx {:.1} px, baseline {:.4} m)",
            100.0 * known as f64 / z.len().max(1) as f64,
            c.fx,
            c.baseline
        ));
    }
    Ok(said)
}

/// Reads a rectified pair, which must have one size.
pub fn read_pair(left: &Path, right: &Path) -> Result<(Rgb, Rgb)> {
    let (l, r) = (io::read_rgb(left)?, io::read_rgb(right)?);
    if (l.width, l.height) != (r.width, r.height) {
        bail!(
            "{} is {}x{} but {} is {}x{}: a rectified pair has one size",
            left.display(),
            l.width,
            l.height,
            right.display(),
            r.width,
            r.height
        );
    }
    Ok((l, r))
}

/// `dv infer` on one pair (a sequence is `sequence::infer`'s).
pub fn infer(a: InferArgs) -> Result<ExitCode> {
    if a.warm_start {
        bail!("--warm-start takes a sequence (folders or patterns), not one pair");
    }
    // Inputs and every output are checked before any graph work: a bad path fails in
    // milliseconds, and nothing is written unless the whole frame succeeds.
    let (left, right) = read_pair(&a.left, &a.right)?;
    let calib = a.metric.resolve(left.width, left.height)?;
    let mut out = Outputs::new(&[&a.left, &a.right]);
    let bundle = a.model.bundle()?;
    let method = a.model.method(&bundle)?;
    let step_files = match &a.save_steps {
        Some(dir) => {
            if method.steps() == 0 {
                bail!("--save-steps: {} has no DDIM steps to save", method.name());
            }
            let (x, y) = a.probe.unwrap_or((left.width / 2, left.height / 2));
            if x >= left.width || y >= left.height {
                bail!("--probe {x},{y} is outside the {}x{} image", left.width, left.height);
            }
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
            Some(StepFiles {
                dir: dir.clone(),
                steps: method.steps(),
                probe: (x, y),
            })
        }
        None => None,
    };
    let step_paths = step_files.as_ref().map(StepFiles::paths).unwrap_or_default();
    let targets = Targets::of(&a);
    let extra: Vec<&Path> = step_paths.iter().map(PathBuf::as_path).collect();
    targets.check(&out, &extra)?;
    let mut p = a.model.pipeline(bundle, step_files.is_some())?;
    let mut o = run::frame(&mut p, &left, &right, &method, a.model.seed, a.model.limit())?;
    if let Some(sf) = &step_files {
        sf.stage(&mut out, &mut o)?;
    }
    let said = stage_outputs(&a, &targets, &mut out, &left, &o, calib.as_ref())?;
    out.commit()?;
    said.iter().for_each(|l| eprintln!("{l}"));
    eprintln!(
        "{}x{} with {} in {:.0} ms -> {}",
        o.width,
        o.height,
        method.name(),
        o.timings.total.as_secs_f64() * 1e3,
        a.output.display()
    );
    if let Some(line) = limit_report(&a.model, &method, &o) {
        eprintln!("{line}");
    }
    if a.json {
        let name = a.left.file_stem().map(|s| s.to_string_lossy()).unwrap_or_default();
        report::print_single(&method, &name, &o)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// What a `--deadline-ms` / `--max-steps` run did, for stderr (`None` without a limit).
pub fn limit_report(model: &ModelArgs, method: &run::Method, o: &dv_tract::Output) -> Option<String> {
    let total = method.steps();
    let ran = match o.steps_done {
        0 if total > 0 => "the base pass alone".to_string(),
        k => format!("{k} of {total} DDIM steps"),
    };
    let ms = o.timings.total.saturating_sub(o.timings.plan).as_secs_f64() * 1e3;
    match model.limit() {
        dv_tract::Limit::Full => None,
        dv_tract::Limit::Steps(_) => Some(format!("ran {ran}")),
        dv_tract::Limit::Deadline(d) => {
            let late = ms > d.as_secs_f64() * 1e3 && o.steps_done == 0;
            Some(format!(
                "deadline {:.0} ms: ran {ran} in {ms:.0} ms{}",
                d.as_secs_f64() * 1e3,
                if late {
                    " (missed: the base pass alone takes longer)"
                } else {
                    ""
                }
            ))
        }
    }
}

/// `dv demo`.
#[derive(clap::Args, Debug)]
#[command(after_help = "Examples:
  dv demo                      writes dv-demo/{left,right,disparity_color,ground_truth_color}.png
                               and, for a real OAK-D pair, dv-demo/real_{left,right,disparity_color}.png
  dv demo --out /tmp/d --preset base")]
pub struct DemoArgs {
    /// Folder for the sample's inputs and the colour disparity (created if missing)
    #[arg(long, default_value = "dv-demo", value_name = "DIR")]
    pub out: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
}

/// The demo's files `names` in `dir`, checked before any work.
fn demo_outputs(dir: &Path, names: &[&str]) -> Result<(Outputs, Vec<PathBuf>)> {
    let paths: Vec<PathBuf> = names.iter().map(|n| dir.join(n)).collect();
    let refs: Vec<&Path> = paths.iter().map(PathBuf::as_path).collect();
    let out = Outputs::new(&[]);
    for p in &refs {
        out.check(p, &refs)?;
    }
    Ok((out, paths))
}

/// The `wrote …` line of the demo's files.
fn print_wrote(paths: &[PathBuf]) {
    let names: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
    println!("wrote {}", names.join(", "));
}

/// An image compiled into the binary, as RGB.
fn decode(bytes: &[u8]) -> Result<Rgb> {
    let img = image::load_from_memory(bytes).context("built-in image")?.to_rgb8();
    Ok(Rgb {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.into_raw(),
    })
}

pub fn demo(a: DemoArgs) -> Result<ExitCode> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let names = [
        "left.png",
        "right.png",
        "disparity.pfm",
        "disparity_color.png",
        "ground_truth_color.png",
    ];
    let (mut out, paths) = demo_outputs(&a.out, &names)?;
    let (left, right) = (decode(embedded::SAMPLE_LEFT)?, decode(embedded::SAMPLE_RIGHT)?);
    let gt = io::parse_pfm(embedded::SAMPLE_DISPARITY).context("built-in sample")?;
    let (mut p, method) = a.model.prepare(false)?;
    let maxdisp = p.bundle().manifest().maxdisp as f32;
    let o = run::frame(&mut p, &left, &right, &method, a.model.seed, a.model.limit())?;
    let disp = Map::new(o.width, o.height, o.disparity);
    let m = evaluate(&disp.data, &gt.data, maxdisp)?;
    // One range for both pictures, so they compare by eye.
    let colors = ColorArgs {
        color_range: Some(colormap::auto_range(&gt.data)),
        no_legend: false,
    };
    out.stage(&paths[0], embedded::SAMPLE_LEFT)?;
    out.stage(&paths[1], embedded::SAMPLE_RIGHT)?;
    out.stage(&paths[2], &io::pfm_bytes(&disp))?;
    out.stage(&paths[3], &colors.png(&disp)?.0)?;
    out.stage(&paths[4], &colors.png(&gt)?.0)?;
    out.commit()?;
    println!(
        "sample: synthetic test scene, {}x{}; model {} ({}, {} iterations); method {}",
        o.width,
        o.height,
        p.bundle().manifest().name,
        a.model.precision,
        p.bundle().manifest().trained_iterations,
        method.name()
    );
    println!(
        "EPE {:.2} px  bad-1 {:.1} %  bad-2 {:.1} %  bad-3 {:.1} %  D1 {:.1} %  ({} px scored)",
        m.epe,
        m.bad1 * 100.0,
        m.bad2 * 100.0,
        m.bad3 * 100.0,
        m.d1 * 100.0,
        m.count
    );
    println!(
        "time {:.0} ms (first frame, planning included: {:.0} ms)",
        o.timings.total.as_secs_f64() * 1e3,
        o.timings.plan.as_secs_f64() * 1e3
    );
    print_wrote(&paths);
    #[cfg(feature = "onnx")]
    real_pair(&a, &mut p, &method)?;
    Ok(ExitCode::SUCCESS)
}

/// The demo's second part: depth on a real camera pair (no ground truth), with its licence.
#[cfg(feature = "onnx")]
fn real_pair(a: &DemoArgs, p: &mut dv_tract::Pipeline, method: &run::Method) -> Result<()> {
    use embedded::real;
    let names = [
        "real_left.png",
        "real_right.png",
        "real_disparity.pfm",
        "real_disparity_color.png",
        "real_LICENSE.txt",
    ];
    let (mut out, paths) = demo_outputs(&a.out, &names)?;
    let (left, right) = (decode(real::LEFT)?, decode(real::RIGHT)?);
    let o = run::frame(p, &left, &right, method, a.model.seed, a.model.limit())?;
    let disp = Map::new(o.width, o.height, o.disparity);
    let colors = ColorArgs {
        color_range: Some(colormap::robust_range(&disp.data)),
        no_legend: false,
    };
    out.stage(&paths[0], real::LEFT)?;
    out.stage(&paths[1], real::RIGHT)?;
    out.stage(&paths[2], &io::pfm_bytes(&disp))?;
    out.stage(&paths[3], &colors.png(&disp)?.0)?;
    out.stage(&paths[4], real::LICENSE.as_bytes())?;
    out.commit()?;
    // Depth from the pair's calibration, over pixels with a usable disparity (≥ 1 px).
    let mut depth: Vec<f32> = disp
        .data
        .iter()
        .filter(|d| **d >= 1.0)
        .map(|d| real::FX_BASELINE_M / d)
        .collect();
    depth.sort_by(f32::total_cmp);
    let at = |q: f64| {
        depth
            .get(((depth.len().max(1) - 1) as f64 * q) as usize)
            .copied()
            .unwrap_or(f32::NAN)
    };
    println!(
        "real pair: OAK-D `{}` (stereodemo, MIT), {}x{}: median depth {:.2} m (5-95 %: {:.2}-{:.2} m); time {:.0} ms",
        real::NAME,
        o.width,
        o.height,
        at(0.5),
        at(0.05),
        at(0.95),
        o.timings.total.as_secs_f64() * 1e3
    );
    print_wrote(&paths);
    Ok(())
}
