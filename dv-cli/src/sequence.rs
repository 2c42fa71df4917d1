//! `dv infer` over a sequence of pairs: two folders or two quoted glob patterns, paired by
//! sorted file name. One model load and one plan per size; the next pair is decoded on a
//! second thread while the current one runs; a pair that fails is reported and skipped.

use crate::infer::{self, InferArgs, Targets};
use crate::io::{Outputs, Rgb};
use crate::metric::Calib;
use crate::progress::Progress;
use crate::report::{latency, planning, summary, Record};
use crate::run::{self, Method};
use anyhow::{bail, Context, Result};
use dv_tract::Pipeline;
use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

/// Image types a folder's listing keeps.
const IMAGE_TYPES: [&str; 6] = ["png", "jpg", "jpeg", "ppm", "pgm", "pnm"];

/// Whether `p` names a sequence: a folder, or a pattern with `*`, `?` or `[` that is not
/// itself a file.
pub fn is_sequence(p: &Path) -> bool {
    p.is_dir() || (!p.is_file() && p.to_str().is_some_and(|s| s.contains(['*', '?', '['])))
}

/// The images a folder or a pattern names, sorted by path.
fn list(p: &Path) -> Result<Vec<PathBuf>> {
    let is_image = |f: &Path| {
        f.is_file()
            && f.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| IMAGE_TYPES.iter().any(|t| t.eq_ignore_ascii_case(e)))
    };
    let mut v: Vec<PathBuf> = if p.is_dir() {
        let entries = std::fs::read_dir(p).with_context(|| format!("cannot list {}", p.display()))?;
        entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|f| is_image(f))
            .collect()
    } else {
        let pattern = p.to_str().context("a pattern must be UTF-8")?;
        let found = glob::glob(pattern).map_err(|e| anyhow::anyhow!("{pattern}: bad pattern: {}", e.msg))?;
        found.filter_map(|f| f.ok()).filter(|f| f.is_file()).collect()
    };
    if v.is_empty() {
        bail!("{}: no images ({})", p.display(), IMAGE_TYPES.join(", "));
    }
    v.sort();
    Ok(v)
}

/// One pair of a sequence, named after its left image.
pub struct Pair {
    /// The left image's file stem (the outputs' name).
    pub name: String,
    /// The left image.
    pub left: PathBuf,
    /// The right image.
    pub right: PathBuf,
}

/// The pairs of two folders or patterns: the `i`-th left image with the `i`-th right one.
/// Each is named after its left image's stem, or, when stems repeat (`'seq/*/left.png'`), after
/// its path below the images' common folder (`seq/s01/left.png` → `s01_left`).
pub fn pairs(left: &Path, right: &Path) -> Result<Vec<Pair>> {
    if !(is_sequence(left) && is_sequence(right)) {
        bail!("LEFT and RIGHT must both be images, or both folders or patterns");
    }
    let (l, r) = (list(left)?, list(right)?);
    if l.len() != r.len() {
        bail!(
            "{} has {} images but {} has {}: pairs are matched by sorted name",
            left.display(),
            l.len(),
            right.display(),
            r.len()
        );
    }
    let stem = |p: &Path| -> Result<String> {
        Ok(p.file_stem()
            .and_then(|s| s.to_str())
            .with_context(|| format!("{}: not a UTF-8 name", p.display()))?
            .to_string())
    };
    let mut names = l.iter().map(|p| stem(p)).collect::<Result<Vec<_>>>()?;
    if names.iter().collect::<HashSet<_>>().len() < names.len() {
        let root = l
            .iter()
            .skip(1)
            .fold(l[0].parent().unwrap_or(Path::new("")).to_path_buf(), |acc, p| {
                acc.ancestors()
                    .find(|a| p.starts_with(a))
                    .unwrap_or(Path::new(""))
                    .to_path_buf()
            });
        names = l
            .iter()
            .map(|p| {
                let rel = p.strip_prefix(&root).unwrap_or(p).with_extension("");
                let parts: Vec<_> = rel.iter().map(|c| c.to_string_lossy()).collect();
                parts.join("_")
            })
            .collect();
    }
    let mut seen = HashSet::new();
    for n in &names {
        if !seen.insert(n) {
            bail!("two left images are named `{n}`: their outputs would collide");
        }
    }
    Ok(names
        .into_iter()
        .zip(l.into_iter().zip(r))
        .map(|(name, (left, right))| Pair { name, left, right })
        .collect())
}

/// A folder output: created if missing, refused if it is a file.
fn folder(p: &Path, what: &str) -> Result<PathBuf> {
    if p.exists() && !p.is_dir() {
        bail!(
            "{}: {what} is a file, but a sequence writes a folder of files",
            p.display()
        );
    }
    std::fs::create_dir_all(p).with_context(|| format!("cannot create {}", p.display()))?;
    Ok(p.to_path_buf())
}

/// The folders of every output of a sequence.
struct Folders {
    disparity: PathBuf,
    color: Option<PathBuf>,
    uncertainty: Option<PathBuf>,
    depth: Option<PathBuf>,
    points: Option<PathBuf>,
    ext: &'static str,
}

impl Folders {
    fn new(a: &InferArgs) -> Result<Folders> {
        let opt = |p: &Option<PathBuf>, what| p.as_deref().map(|p| folder(p, what)).transpose();
        Ok(Folders {
            disparity: folder(&a.output, "-o")?,
            color: opt(&a.color, "--color")?,
            uncertainty: opt(&a.uncertainty, "--uncertainty")?,
            depth: opt(&a.metric.depth, "--depth")?,
            points: opt(&a.metric.points, "--points")?,
            ext: a.ext.name(),
        })
    }

    /// Where pair `name`'s files go.
    fn targets(&self, name: &str) -> Targets {
        let file = |d: &Option<PathBuf>, ext: &str| d.as_ref().map(|d| d.join(format!("{name}.{ext}")));
        Targets {
            disparity: self.disparity.join(format!("{name}.{}", self.ext)),
            color: file(&self.color, "png"),
            uncertainty: file(&self.uncertainty, self.ext),
            depth: file(&self.depth, self.ext),
            points: file(&self.points, "ply"),
        }
    }
}

/// Everything a frame needs besides its pair.
struct Job<'a> {
    a: &'a InferArgs,
    method: &'a Method,
    folders: &'a Folders,
    /// Calibrations resolved per frame size.
    calibs: HashMap<(usize, usize), Option<Calib>>,
    /// The warm-start rule, under `--warm-start`.
    warm: Option<run::Warm>,
}

impl Job<'_> {
    /// The calibration for a frame size: an error here is the whole sequence's (it would
    /// fail every frame).
    fn calib(&mut self, w: usize, h: usize) -> Result<Option<Calib>> {
        if let Some(c) = self.calibs.get(&(w, h)) {
            return Ok(*c);
        }
        let c = self.a.metric.resolve(w, h)?;
        self.calibs.insert((w, h), c);
        Ok(c)
    }

    /// Runs one decoded pair and writes its files (all or none).
    fn frame(
        &mut self,
        p: &mut Pipeline,
        pair: &Pair,
        left: &Rgb,
        right: &Rgb,
        calib: Option<Calib>,
    ) -> Result<Record> {
        let targets = self.folders.targets(&pair.name);
        let mut out = Outputs::new(&[&pair.left, &pair.right]);
        targets.check(&out, &[])?;
        let (seed, limit) = (self.a.model.seed, self.a.model.limit());
        let (o, start) = match &mut self.warm {
            Some(w) => {
                let (o, start) = w.frame(p, left, right, self.method, seed, limit)?;
                (o, Some(run::start_name(start)))
            }
            None => (run::frame(p, left, right, self.method, seed, limit)?, None),
        };
        infer::stage_outputs(self.a, &targets, &mut out, left, &o, calib.as_ref())?;
        out.commit()?;
        Ok(Record {
            start,
            ..Record::of(&pair.name, &o)
        })
    }
}

/// `dv infer LEFT RIGHT -o OUT` where LEFT and RIGHT are folders or patterns.
pub fn infer(a: &InferArgs) -> Result<ExitCode> {
    if a.save_steps.is_some() {
        bail!("--save-steps takes one pair, not a sequence");
    }
    let pairs = pairs(&a.left, &a.right)?;
    let bundle = a.model.bundle()?;
    let method = a.model.method(&bundle)?;
    let warm = a.warm_start.then(|| run::Warm::new(&method)).transpose()?;
    // Folders only once the command is known good; the first pair's outputs are checked
    // before the graphs are planned, so a bad folder fails fast.
    let folders = Folders::new(a)?;
    folders
        .targets(&pairs[0].name)
        .check(&Outputs::new(&[&pairs[0].left, &pairs[0].right]), &[])?;
    let mut p = a.model.pipeline(bundle, false)?;
    let mut job = Job {
        a,
        method: &method,
        folders: &folders,
        calibs: HashMap::new(),
        warm,
    };
    let bar = Progress::new(pairs.len() as u64);
    let (mut ok, mut failed) = (Vec::new(), Vec::new());
    let t0 = Instant::now();
    std::thread::scope(|scope| -> Result<()> {
        // One pair decoded ahead: decoding overlaps the current frame on a second core.
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let ahead = &pairs;
        scope.spawn(move || {
            for pair in ahead {
                if tx.send(infer::read_pair(&pair.left, &pair.right)).is_err() {
                    break;
                }
            }
        });
        for (pair, decoded) in pairs.iter().zip(rx) {
            bar.set_message(pair.name.clone());
            let result = match decoded {
                Ok((l, r)) => {
                    let calib = job.calib(l.width, l.height)?;
                    job.frame(&mut p, pair, &l, &r, calib)
                }
                Err(e) => Err(e),
            };
            match result {
                Ok(rec) => {
                    if !a.json {
                        let (w, h) = rec.size;
                        let mut steps = format!("{}/{} steps", rec.steps, method.steps());
                        if let Some(s) = rec.start {
                            steps += &format!(", {s}");
                        }
                        bar.println(&format!("{:<28} {w}x{h} {:>8.0} ms  {steps}", rec.name, rec.ms));
                    }
                    ok.push(rec);
                }
                Err(e) => {
                    if let Some(w) = &mut job.warm {
                        w.reset();
                    }
                    let msg = format!("{e:#}");
                    bar.suspend(|| eprintln!("dv: {}: skipped: {msg}", pair.name));
                    failed.push((pair.name.clone(), msg));
                }
            }
            bar.inc(1);
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    let wall = t0.elapsed().as_secs_f64();
    let mut doc = summary(&method, &ok, &failed, wall);
    if let Some(w) = &job.warm {
        doc["starts"] = w.json();
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    }
    let [median, p95, max] = latency(&ok);
    eprintln!(
        "{} of {} pairs with {} in {wall:.1} s ({:.2} frames/s); latency median {median:.0} ms, p95 {p95:.0} ms, max {max:.0} ms (planning {:.0} ms, not counted) -> {}",
        ok.len(),
        pairs.len(),
        method.name(),
        ok.len() as f64 / wall.max(1e-9),
        planning(&ok),
        folders.disparity.display()
    );
    if ok.is_empty() {
        bail!("no pair could be processed ({} failed)", failed.len());
    }
    Ok(if failed.is_empty() {
        ExitCode::SUCCESS
    } else {
        eprintln!("dv: {} of {} pairs failed", failed.len(), pairs.len());
        ExitCode::from(3)
    })
}
