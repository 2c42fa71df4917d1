//! Heap and time profile of one bundle graph run, node by node: which op holds the peak, what
//! is alive then, and which ops take the time. A counting allocator tracks live heap bytes; each node's own high-water mark
//! (its scratch buffers included) is recorded while tract evaluates it.
//!
//! `cargo run --profile ci -p dv-tract --example memprofile -- models/bundle/aggregator.onnx 640 480 [TOP] [ORDER]`
//!
//! `ORDER`: `tensors` (tract's default, fewest live tensors) or `topological` (tract's plain
//! order); `dv-tract` plans in whichever of the two its byte estimate finds lower.
//!
//! The graph's inputs are bound to the bundle's shapes for a `WIDTH × HEIGHT` frame (padded to
//! 16: the encoder's `left`/`right` [1,3,H,W], `volume` [1,16,48,H/4,W/4], `filter`
//! [1,1,48,H/4,W/4]); values are zeros (memory does not depend on them).

// A global allocator is the one place this needs `unsafe`: it only counts and forwards.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use tract_onnx::prelude::*;

struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts bytes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let now = LIVE.fetch_add(l.size(), Relaxed) + l.size();
        PEAK.fetch_max(now, Relaxed);
        // SAFETY: same layout contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size(), Relaxed);
        // SAFETY: `p` came from `alloc` with this layout.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn mb(b: usize) -> f64 {
    b as f64 / (1 << 20) as f64
}

fn main() -> TractResult<()> {
    let args: Vec<String> = std::env::args().collect();
    let file = args
        .get(1)
        .map(String::as_str)
        .unwrap_or("models/bundle/aggregator.onnx");
    let w: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(640);
    let h: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(480);
    let top: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(12);
    let topological = match args.get(5).map(String::as_str) {
        None | Some("tensors") => false,
        Some("topological") => true,
        Some(o) => {
            return Err(TractError::msg(format!(
                "ORDER is `tensors` or `topological`, not `{o}`"
            )))
        }
    };
    let (ch, levels) = (16, 48);
    // As the pipeline loads them: the int8 graphs' `value_info` has a symbolic batch axis
    // that contradicts batch 1.
    let mut m = tract_onnx::onnx().with_ignore_value_info(true).model_for_path(file)?;
    let mut feeds = tvec![];
    for i in 0..m.input_outlets()?.len() {
        let name = m.node(m.input_outlets()?[i].node).name.clone();
        let (rows, cols) = (h.div_ceil(16) * 4, w.div_ceil(16) * 4);
        let shape: TVec<usize> = match name.as_str() {
            "left" | "right" => tvec![1, 3, rows * 4, cols * 4],
            "filter" => tvec![1, 1, levels, rows, cols],
            _ => tvec![1, ch, levels, rows, cols],
        };
        m.set_input_fact(i, f32::fact(&shape).into())?;
        feeds.push(Tensor::zero::<f32>(&shape)?.into_tvalue());
    }
    let options = tract_onnx::tract_core::runtime::RunOptions {
        skip_order_opt_ram: topological,
        ..Default::default()
    };
    let plan = m.into_optimized()?.into_runnable_with_options(&options)?;
    let base = LIVE.load(Relaxed);
    println!(
        "{file} at {w}x{h}, {} order: plan + constants {:.1} MiB",
        if topological { "topological" } else { "tensors" },
        mb(base)
    );
    let mut state = plan.spawn()?;
    // One warm-up run, so the timed run below pays no first-touch page faults.
    state.run(feeds.clone())?;
    let mut rows: Vec<(usize, usize, f64, String, String)> = vec![];
    state.run_plan_with_eval(feeds, |ctx, st, node, inputs| {
        PEAK.store(LIVE.load(Relaxed), Relaxed);
        let t0 = std::time::Instant::now();
        let out = tract_onnx::tract_core::plan::eval(ctx, st, node, inputs);
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        // The op's own description (for a matrix product: the kernel tract picked).
        let info = node.op.info().unwrap_or_default().join("; ");
        rows.push((
            PEAK.load(Relaxed),
            LIVE.load(Relaxed),
            ms,
            node.name.clone(),
            format!(
                "{}{}",
                node.op.name(),
                if info.is_empty() {
                    String::new()
                } else {
                    format!(": {info}")
                }
            ),
        ));
        out
    })?;
    let peak = rows.iter().map(|r| r.0).max().unwrap_or(0);
    let total: f64 = rows.iter().map(|r| r.2).sum();
    println!(
        "peak during the run: {:.1} MiB live heap; {total:.1} ms node by node",
        mb(peak)
    );
    // Time by layer: the first component of the node names (`/up1/conv/Conv.pad` → `up1`).
    let mut layers: Vec<(String, f64)> = vec![];
    for r in &rows {
        let layer = r.3.trim_start_matches('/').split('/').next().unwrap_or("").to_string();
        match layers.iter_mut().find(|l| l.0 == layer) {
            Some(l) => l.1 += r.2,
            None => layers.push((layer, r.2)),
        }
    }
    println!("{:>9}  layer, in run order", "ms");
    for (layer, ms) in &layers {
        println!("{ms:>9.1}  {layer}");
    }
    // Time by op kind (where an int8 or f16 plan spends its time, whatever the layer).
    let mut ops: Vec<(String, f64, usize)> = vec![];
    for r in &rows {
        match ops.iter_mut().find(|o| o.0 == r.4) {
            Some(o) => (o.1, o.2) = (o.1 + r.2, o.2 + 1),
            None => ops.push((r.4.clone(), r.2, 1)),
        }
    }
    ops.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("{:>9} {:>5}  op, by time", "ms", "nodes");
    for (op, ms, n) in &ops {
        println!("{ms:>9.1} {n:>5}  {op}");
    }
    for by_time in [false, true] {
        let what = if by_time { "time" } else { "peak" };
        println!("{:>9} {:>9} {:>9}  node (op), by {what}", "peak MiB", "after MiB", "ms");
        if by_time {
            rows.sort_by(|a, b| b.2.total_cmp(&a.2));
        } else {
            rows.sort_by_key(|r| std::cmp::Reverse(r.0));
        }
        for (p, after, ms, name, op) in rows.iter().take(top) {
            println!("{:>9.1} {:>9.1} {ms:>9.2}  {name} ({op})", mb(*p), mb(*after));
        }
    }
    Ok(())
}
