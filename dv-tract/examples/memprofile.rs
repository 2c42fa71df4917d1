//! Heap profile of one aggregator graph run, node by node: which op holds the peak, and what
//! is alive then. A counting allocator tracks live heap bytes; each node's own high-water mark
//! (its scratch buffers included) is recorded while tract evaluates it.
//!
//! `cargo run --profile ci -p dv-tract --example memprofile -- models/bundle/aggregator.onnx 640 480 [TOP]`
//!
//! The graph's inputs are bound to the bundle's volume shapes for a `WIDTH × HEIGHT` frame
//! (`volume` [1,16,48,H/4,W/4], `filter` [1,1,48,H/4,W/4]); values are zeros (memory does not
//! depend on them).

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
    let (ch, levels) = (16, 48);
    let mut m = tract_onnx::onnx().model_for_path(file)?;
    let mut feeds = tvec![];
    for i in 0..m.input_outlets()?.len() {
        let c = if m.node(m.input_outlets()?[i].node).name == "filter" {
            1
        } else {
            ch
        };
        let shape = [1, c, levels, h.div_ceil(16) * 4, w.div_ceil(16) * 4];
        m.set_input_fact(i, f32::fact(shape).into())?;
        feeds.push(Tensor::zero::<f32>(&shape)?.into_tvalue());
    }
    let plan = m.into_optimized()?.into_runnable()?;
    let base = LIVE.load(Relaxed);
    println!("{file} at {w}x{h}: plan + constants {:.1} MB", mb(base));
    let mut rows: Vec<(usize, usize, String)> = vec![];
    let mut state = plan.spawn()?;
    state.run_plan_with_eval(feeds, |ctx, st, node, inputs| {
        PEAK.store(LIVE.load(Relaxed), Relaxed);
        let out = tract_onnx::tract_core::plan::eval(ctx, st, node, inputs);
        rows.push((
            PEAK.load(Relaxed),
            LIVE.load(Relaxed),
            format!("{} ({})", node.name, node.op.name()),
        ));
        out
    })?;
    let peak = rows.iter().map(|r| r.0).max().unwrap_or(0);
    println!("peak during the run: {:.1} MB live heap", mb(peak));
    println!("{:>9} {:>9}  node (op), by peak", "peak MB", "after MB");
    rows.sort_by_key(|r| std::cmp::Reverse(r.0));
    for (p, after, name) in rows.iter().take(top) {
        println!("{:>9.1} {:>9.1}  {name}", mb(*p), mb(*after));
    }
    Ok(())
}
