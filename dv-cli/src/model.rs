//! `dv model info|check|convert`.

use crate::embedded;
use crate::io::{Outputs, Rgb};
use crate::run::{self, Method};
use anyhow::{bail, Context, Result};
use dv_tract::{Bundle, Options, Pipeline, Precision};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// `dv model`.
#[derive(clap::Subcommand, Debug)]
pub enum ModelCommand {
    /// Show a bundle: sizes, recipe, graphs, checksums, presets
    #[command(after_help = "Examples:\n  dv model info\n  dv model info models/bundle")]
    Info {
        /// Bundle folder or archive [default: built in]
        model: Option<PathBuf>,
    },
    /// Validate a bundle and run every graph once on a small frame, in each precision it has
    #[command(after_help = "Examples:\n  dv model check my-bundle.tgz\n  dv model check --f16")]
    Check {
        /// Bundle folder or archive [default: built in]
        model: Option<PathBuf>,
        /// Also check the f16 graphs (slow on x86, where f16 is emulated)
        #[arg(long)]
        f16: bool,
    },
    /// Convert a bundle's ONNX graphs to NNEF (`.nnef.tgz`) for the drone build
    #[command(after_help = "Examples:
  dv model convert models/bundle bundle-nnef
  dv model convert models/bundle drone.tgz --size 640x480

NNEF graphs are fixed to frame sizes (padded to the model's multiple, 16): give every camera
size the drone will see. The int8 variants are left out (tract 0.23 cannot write them as NNEF).")]
    Convert {
        /// Input bundle folder or archive (ONNX)
        input: PathBuf,
        /// Output: a folder (created; must not exist) or a .tgz / .tar.gz archive
        output: PathBuf,
        /// Frame sizes WIDTHxHEIGHT, comma-separated
        #[arg(long = "size", value_delimiter = ',', default_value = "320x128,640x480,1280x720", value_parser = run::parse_size)]
        sizes: Vec<(usize, usize)>,
    },
}

fn load(model: &Option<PathBuf>) -> Result<Bundle> {
    match model {
        Some(p) => Bundle::load(p).with_context(|| format!("model {}", p.display())),
        None => embedded::bundle().context("built-in model"),
    }
}

fn info(b: &Bundle) {
    let m = b.manifest();
    println!("name             {}", m.name);
    println!("format           {}", m.format);
    println!("trained          {} iterations", m.trained_iterations);
    println!(
        "disparity        0..{} px ({} levels at 1/{})",
        m.maxdisp, m.levels, m.downsample
    );
    println!(
        "volume           {} ({} channels: {} groups of {} + 2x{} concat)",
        m.volume.form,
        m.channels,
        m.volume.groups,
        m.volume.gwc_features / m.volume.groups.max(1),
        m.volume.cat_features
    );
    println!("pad multiple     {}", m.pad_multiple);
    println!("default          {} (preset {})", b.default_name(), b.default_preset());
    let presets: Vec<&str> = dv_tract::dv_core::Preset::ALL.iter().map(|p| p.name()).collect();
    println!("presets          base, {}", presets.join(", "));
    // Name the graphs int8 leaves in f32, if any.
    let int8 = b.int8_graphs();
    let f32_only: Vec<&str> = m
        .graphs
        .all()
        .into_iter()
        .map(|g| g.file.as_str())
        .filter(|f| !int8.contains(f))
        .collect();
    let int8 = match (int8.is_empty(), f32_only.is_empty()) {
        (true, _) => String::new(),
        (false, true) => ", int8".to_string(),
        (false, false) => format!(", int8 ({}; {} runs f32)", int8.join(", "), f32_only.join(", ")),
    };
    println!("precisions       f32, f16{int8}");
    println!("files");
    for (name, data) in b.files() {
        let sum = m.sha256.get(name).map_or("", String::as_str);
        println!("  {name:<28} {:>9} bytes  {sum}", data.len());
    }
}

fn check(b: Bundle, f16: bool) -> Result<()> {
    let m = b.manifest();
    let has_int8 = !b.int8_graphs().is_empty();
    let mut precisions = vec![Precision::F32];
    if f16 {
        precisions.push(Precision::F16);
    }
    if has_int8 {
        precisions.push(Precision::Int8);
    }
    // A small textured frame, one pad multiple larger than the minimum, not square.
    let (w, h) = (2 * m.pad_multiple + 8, m.pad_multiple + 4);
    let data: Vec<u8> = (0..w * h * 3).map(|i| ((i * 2654435761usize) >> 13) as u8).collect();
    let img = Rgb {
        width: w,
        height: h,
        data,
    };
    let method = Method::Sampler(b.default_name(), b.default_config());
    for p in precisions {
        let options = Options {
            precision: p,
            ..Options::default()
        };
        let mut pipe = Pipeline::new(b.clone(), options).with_context(|| format!("{p} graphs"))?;
        let o = run::frame(&mut pipe, &img, &img, &method, 0, dv_tract::Limit::Full)
            .with_context(|| format!("{p} graphs"))?;
        if !o.disparity.iter().all(|d| d.is_finite()) {
            bail!("{p} graphs give a non-finite disparity");
        }
        println!(
            "ok  {p:<5} graphs plan and run ({w}x{h}, {} passes)",
            o.timings.passes.len()
        );
    }
    Ok(())
}

#[cfg(feature = "onnx")]
fn nnef_of(b: &Bundle, sizes: &[(usize, usize)]) -> Result<Bundle> {
    let (nnef, notes) = dv_tract::to_nnef(b, sizes).context("conversion to NNEF")?;
    for n in notes {
        eprintln!("dv: note: {n}");
    }
    Ok(nnef)
}

#[cfg(not(feature = "onnx"))]
fn nnef_of(_: &Bundle, _: &[(usize, usize)]) -> Result<Bundle> {
    bail!("this build reads NNEF bundles only; convert with the full (ONNX) build of dv")
}

fn convert(input: &Path, output: &Path, sizes: &[(usize, usize)]) -> Result<()> {
    let b = Bundle::load(input).with_context(|| format!("model {}", input.display()))?;
    let name = output.to_string_lossy().to_ascii_lowercase();
    let archive = name.ends_with(".tgz") || name.ends_with(".tar.gz");
    if output.exists() && !archive {
        bail!(
            "{}: already exists (the output folder is created by convert)",
            output.display()
        );
    }
    let nnef = nnef_of(&b, sizes)?;
    if archive {
        let mut out = Outputs::new(&[input]);
        out.check(output, &[output])?;
        out.stage(output, &nnef.to_archive()?)?;
        out.commit()?;
    } else {
        // Build the folder under a temporary name, then rename it into place.
        let parent = output
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let mut builder = tempfile::Builder::new();
        builder.prefix(".dv-convert");
        // A folder like `mkdir` makes: 0777 less the umask, not a private temp's 0700.
        #[cfg(unix)]
        builder.permissions(std::os::unix::fs::PermissionsExt::from_mode(0o777));
        let tmp = builder
            .tempdir_in(parent)
            .with_context(|| format!("cannot write in {}", parent.display()))?;
        for (n, data) in nnef.files() {
            std::fs::write(tmp.path().join(n), data).with_context(|| format!("cannot write {n}"))?;
        }
        std::fs::rename(tmp.path(), output).with_context(|| format!("cannot create {}", output.display()))?;
        let _ = tmp.keep();
    }
    let total: usize = nnef.files().values().map(Vec::len).sum();
    println!(
        "wrote {} ({} files, {} bytes; graphs {})",
        output.display(),
        nnef.files().len(),
        total,
        nnef.files()
            .keys()
            .filter(|k| k.ends_with(".nnef.tgz"))
            .cloned()
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

pub fn model(c: ModelCommand) -> Result<ExitCode> {
    match c {
        ModelCommand::Info { model } => info(&load(&model)?),
        ModelCommand::Check { model, f16 } => check(load(&model)?, f16)?,
        ModelCommand::Convert { input, output, sizes } => convert(&input, &output, &sizes)?,
    }
    Ok(ExitCode::SUCCESS)
}
