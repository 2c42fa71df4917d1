//! `dv bench`: per-stage timings (median of N frames) and peak memory. Each precision/thread
//! setting runs in a fresh child process, so its peak RSS is its own.

use crate::io::Rgb;
use crate::run::{self, ModelArgs};
use anyhow::{anyhow, bail, Context, Result};
use dv_tract::dv_core::NoiseSource;
use dv_tract::dv_core::Pcg32;
use dv_tract::{Precision, Timings};
use serde_json::json;
use std::process::ExitCode;
use std::time::Duration;

/// `dv bench`.
#[derive(clap::Args, Debug)]
#[command(after_help = "Examples:
  dv bench --size 640x480                       one thread (f32; on aarch64 also f16, int8)
  dv bench --size 640x480 --threads 2           two threads
  dv bench --size 320x240 --runs 5 --precisions f32,int8 --thread-counts 1,2 --json

`--precision P` and `--threads N` bench that one setting; the plural options take lists.

The pair is synthetic (seeded noise texture, 24 px shift), so timings do not depend on files.
f16 and int8 are left out by default on x86: tract has no f16 kernels there and emulates them
very slowly, and runs the int8 graphs' quantisers in float, ~70x slower than f32 (a 640x480
int8 frame takes over a minute).
Peak RSS is the child process's VmHWM (Linux).")]
pub struct BenchArgs {
    /// Frame size WIDTHxHEIGHT
    #[arg(long, default_value = "640x480", value_parser = run::parse_size)]
    pub size: (usize, usize),
    /// Timed frames per setting (after one untimed frame that plans)
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..=1000))]
    pub runs: u32,
    /// Precisions, comma-separated [default: `--precision` when given, else f32 (f32,f16,int8
    /// on aarch64)]
    #[arg(long = "precisions", value_delimiter = ',', value_parser = run::parse_precision)]
    pub precisions: Vec<Precision>,
    /// Thread counts, comma-separated [default: `--threads`]
    #[arg(long = "thread-counts", value_delimiter = ',', value_parser = clap::value_parser!(u16).range(1..=256))]
    pub thread_counts: Vec<u16>,
    /// Print JSON instead of the table
    #[arg(long)]
    pub json: bool,
    /// Run one setting in this process (used by the parent run)
    #[arg(long, hide = true)]
    pub child: bool,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Whether `--precision` was on the command line (set by `main` from clap's matches).
    #[arg(skip)]
    pub precision_given: bool,
    /// Whether `--threads` was on the command line (set by `main`).
    #[arg(skip)]
    pub threads_given: bool,
}

impl BenchArgs {
    /// The settings to run: each list option, else its one-setting form when given, else
    /// the default. A list and its one-setting form together are refused (which one was
    /// meant?).
    fn settings(&self) -> Result<(Vec<Precision>, Vec<u16>)> {
        if self.precision_given && !self.precisions.is_empty() {
            bail!("give --precision P (one) or --precisions P,Q (a list), not both");
        }
        if self.threads_given && !self.thread_counts.is_empty() {
            bail!("give --threads N (one) or --thread-counts N,M (a list), not both");
        }
        let precisions = if !self.precisions.is_empty() {
            self.precisions.clone()
        } else if self.precision_given {
            vec![self.model.precision]
        } else if cfg!(target_arch = "aarch64") {
            // Where f16 and int8 have native kernels (FP16 and dot-product cores).
            vec![Precision::F32, Precision::F16, Precision::Int8]
        } else {
            vec![Precision::F32]
        };
        let threads = if self.thread_counts.is_empty() {
            vec![self.model.threads]
        } else {
            self.thread_counts.clone()
        };
        Ok((precisions, threads))
    }
}

/// A textured pair: right = left shifted 24 px (edge-extended), so the matching is real work.
fn pair(w: usize, h: usize) -> (Rgb, Rgb) {
    let mut rng = Pcg32::new(1);
    let mut tex = vec![0.0f32; (w + 24) * h];
    // Pcg32 cannot fail (only a replayed source runs out).
    let _ = rng.fill_uniform(&mut tex);
    let px = |x: usize, y: usize| {
        let v = (tex[y * (w + 24) + x] * 255.0) as u8;
        [v, v / 2 + 64, 255 - v]
    };
    let mut l = Vec::with_capacity(w * h * 3);
    let mut r = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            l.extend_from_slice(&px(x + 24, y));
            r.extend_from_slice(&px(x, y));
        }
    }
    let img = |data| Rgb {
        width: w,
        height: h,
        data,
    };
    (img(l), img(r))
}

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// One setting in this process; prints one JSON object.
fn child(a: &BenchArgs) -> Result<ExitCode> {
    let (w, h) = a.size;
    let (left, right) = pair(w, h);
    let (mut p, method) = a.model.prepare(false)?;
    let first = run::frame(&mut p, &left, &right, &method, a.model.seed, a.model.limit())?;
    let mut runs: Vec<Timings> = Vec::new();
    for _ in 0..a.runs {
        runs.push(run::frame(&mut p, &left, &right, &method, a.model.seed, a.model.limit())?.timings);
    }
    let stage = |f: &dyn Fn(&Timings) -> f64| median(runs.iter().map(f).collect());
    let passes = runs.first().map_or(0, |t| t.passes.len());
    let v = json!({
        "size": format!("{w}x{h}"),
        "method": method.name(),
        "precision": a.model.precision.name(),
        "threads": a.model.threads,
        "runs": a.runs,
        "plan_ms": ms(first.timings.plan),
        "prepare_ms": stage(&|t| ms(t.prepare)),
        "encoder_ms": stage(&|t| ms(t.encoder)),
        "encoder_convs_ms": stage(&|t| ms(t.encoder_convs)),
        "volume_ms": stage(&|t| ms(t.volume)),
        "base_ms": stage(&|t| ms(t.base)),
        "passes": passes,
        "pass_ms": stage(&|t| t.passes.iter().map(|d| ms(*d)).sum::<f64>() / t.passes.len().max(1) as f64),
        "outside_graphs_ms": stage(&|t| ms(t.outside_graphs())),
        "sampler_outside_ms": stage(&|t| ms(t.sampler_outside())),
        "regress_ms": stage(&|t| ms(t.regress)),
        "head_ms": stage(&|t| ms(t.head)),
        "pointwise_ms": stage(&|t| ms(t.pointwise)),
        "down_ms": stage(&|t| ms(t.down)),
        "phases_ms": stage(&|t| ms(t.phases)),
        "frame_ms": stage(&|t| ms(t.total)),
        "peak_rss_mb": peak_rss_mb(),
        "retain": a.model.retain.to_string(),
        "retain_budget_mb": crate::GLOBAL.budget() >> 20,
    });
    println!("{v}");
    Ok(ExitCode::SUCCESS)
}

pub fn bench(a: BenchArgs) -> Result<ExitCode> {
    if a.child {
        return child(&a);
    }
    let (precisions, thread_counts) = a.settings()?;
    let exe = std::env::current_exe().context("cannot find the dv executable")?;
    let mut rows = Vec::new();
    let mut failed = 0;
    if !a.json {
        println!(
            "dv bench {}x{}, median of {} frames, {} (cores available: {}), --retain {}",
            a.size.0,
            a.size.1,
            a.runs,
            std::env::consts::ARCH,
            std::thread::available_parallelism().map_or(0, |n| n.get()),
            a.model.retain
        );
        println!(
            "{:<6} {:>3} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>9} {:>8}",
            "prec", "thr", "encoder", "volume", "base", "pass", "regress", "outside", "frame", "plan", "RSS/MB"
        );
    }
    for &prec in &precisions {
        for &t in &thread_counts {
            let mut cmd = std::process::Command::new(&exe);
            cmd.args(["bench", "--child", "--size", &format!("{}x{}", a.size.0, a.size.1)]);
            cmd.args([
                "--runs",
                &a.runs.to_string(),
                "--precision",
                prec.name(),
                "--threads",
                &t.to_string(),
            ]);
            cmd.args(a.model.child_args());
            let out = cmd.output().context("cannot run the benchmark child")?;
            let text = String::from_utf8_lossy(&out.stdout);
            let parsed = out
                .status
                .success()
                .then(|| serde_json::from_str::<serde_json::Value>(text.trim()).ok())
                .flatten();
            let Some(v) = parsed else {
                failed += 1;
                let err = String::from_utf8_lossy(&out.stderr).trim().to_string();
                eprintln!(
                    "dv: bench {prec} x{t}: {}",
                    if err.is_empty() { "failed" } else { &err }
                );
                continue;
            };
            if !a.json {
                let f = |k: &str| v[k].as_f64().map_or("-".to_string(), |x| format!("{x:.1}"));
                println!(
                    "{:<6} {:>3} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10} {:>9} {:>8}",
                    prec.name(),
                    t,
                    f("encoder_ms"),
                    f("volume_ms"),
                    f("base_ms"),
                    f("pass_ms"),
                    f("regress_ms"),
                    f("outside_graphs_ms"),
                    f("frame_ms"),
                    f("plan_ms"),
                    f("peak_rss_mb")
                );
            }
            rows.push(v);
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json!({ "results": rows }))?);
    } else {
        println!(
            "times in ms; pass = one DiffuVolume aggregator run; regress = all of the frame's \
             regressions; outside = everything but graph runs"
        );
    }
    if rows.is_empty() {
        bail!("every benchmark setting failed");
    }
    if failed > 0 {
        return Err(anyhow!("{failed} benchmark setting(s) failed"));
    }
    Ok(ExitCode::SUCCESS)
}
