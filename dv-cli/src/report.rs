//! The summary of a run over frames — latency median / p95 / max, planning, throughput, the
//! frames that failed — as `--json` prints it, for one pair and for a sequence.

use crate::run::Method;
use anyhow::Result;
use dv_tract::Output;
use serde_json::json;

/// A finished frame.
pub(crate) struct Record {
    pub(crate) name: String,
    /// Frame time, planning excluded (ms).
    pub(crate) ms: f64,
    /// Planning of a new size (ms; 0 for a size seen before).
    pub(crate) plan_ms: f64,
    pub(crate) steps: usize,
    pub(crate) size: (usize, usize),
    /// How it started, under `--warm-start`.
    pub(crate) start: Option<&'static str>,
}

impl Record {
    pub(crate) fn of(name: &str, o: &Output) -> Record {
        Record {
            name: name.to_string(),
            ms: o.timings.total.saturating_sub(o.timings.plan).as_secs_f64() * 1e3,
            plan_ms: o.timings.plan.as_secs_f64() * 1e3,
            steps: o.steps_done,
            size: (o.width, o.height),
            start: None,
        }
    }
}

/// Nearest-rank percentile `q` of sorted values.
pub(crate) fn percentile(sorted: &[f64], q: f64) -> f64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len().max(1));
    sorted.get(rank - 1).copied().unwrap_or(f64::NAN)
}

/// The run's JSON summary.
/// Per-frame latency of the finished frames (ms): median, p95, max.
pub(crate) fn latency(ok: &[Record]) -> [f64; 3] {
    let mut ms: Vec<f64> = ok.iter().map(|r| r.ms).collect();
    ms.sort_by(f64::total_cmp);
    [
        percentile(&ms, 0.5),
        percentile(&ms, 0.95),
        ms.last().copied().unwrap_or(f64::NAN),
    ]
}

/// Planning time of the run (ms; a frame of a new size plans).
pub(crate) fn planning(ok: &[Record]) -> f64 {
    ok.iter().map(|r| r.plan_ms).sum()
}

pub(crate) fn summary(method: &Method, ok: &[Record], failed: &[(String, String)], wall_s: f64) -> serde_json::Value {
    let [median, p95, max] = latency(ok);
    json!({
        "method": method.name(),
        "steps": method.steps(),
        "frames": ok.len() + failed.len(),
        "failed": failed.iter().map(|(n, e)| json!({"name": n, "error": e})).collect::<Vec<_>>(),
        "wall_s": wall_s,
        "frames_per_s": ok.len() as f64 / wall_s.max(1e-9),
        "latency_ms": {"median": median, "p95": p95, "max": max},
        "planning_ms": planning(ok),
        "per_frame": ok.iter().map(|r| json!({
            "name": r.name, "ms": r.ms, "plan_ms": r.plan_ms, "steps_done": r.steps,
            "width": r.size.0, "height": r.size.1, "start": r.start,
        })).collect::<Vec<_>>(),
    })
}

/// Prints the one-frame `--json` summary of single-pair `dv infer`.
pub fn print_single(method: &Method, name: &str, o: &Output) -> Result<()> {
    let doc = summary(method, &[Record::of(name, o)], &[], o.timings.total.as_secs_f64());
    println!("{}", serde_json::to_string_pretty(&doc)?);
    Ok(())
}
