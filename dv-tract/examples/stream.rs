//! The library loop of a robot: frames from a camera-like source, a deadline per frame, video
//! warm start, and disparity, uncertainty and timing back — with the memory it takes, frame
//! after frame (resident set, live heap, allocations per frame).
//!
//! `cargo run --profile ci -p dv-tract --example stream -- [BUNDLE] [WIDTH] [HEIGHT] [FRAMES] [DEADLINE_MS]`
//!
//! The source renders a textured background (disparity 10 px) panning to the left and a
//! nearer square (30 px) crossing it, and cuts to a new scene every 100 frames.

// A global allocator is the one place this needs `unsafe`: it only counts and forwards.
#![allow(unsafe_code)]

use dv_tract::warm::Start;
use dv_tract::{Bundle, Image, Limit, Options, Pipeline, WarmStart};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::time::Duration;

struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
static BYTES: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        LIVE.fetch_add(l.size(), Relaxed);
        ALLOCS.fetch_add(1, Relaxed);
        BYTES.fetch_add(l.size(), Relaxed);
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

/// Resident set size now (MB), from /proc/self/statm.
fn rss_mb() -> f64 {
    let pages: f64 = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse().ok())
        .unwrap_or(f64::NAN);
    pages * 4096.0 / (1 << 20) as f64
}

/// A camera-like source: a rectified pair per call.
struct Camera {
    w: usize,
    h: usize,
    frame: usize,
    texture: Vec<u8>,
}

impl Camera {
    const BACK: usize = 10;
    const NEAR: usize = 30;

    fn new(w: usize, h: usize) -> Camera {
        let mut c = Camera {
            w,
            h,
            frame: 0,
            texture: Vec::new(),
        };
        c.cut();
        c
    }

    /// A new scene: a fresh texture, wide enough to pan over.
    fn cut(&mut self) {
        let mut rng = dv_tract::dv_core::Pcg32::new(self.frame as u64 + 1);
        let tw = 2 * self.w + 200;
        // Blocky noise: texture at a few scales, as a real scene has.
        let coarse: Vec<u8> = (0..(tw / 4 + 1) * (self.h / 4 + 1))
            .map(|_| (rng.next_u32() >> 24) as u8)
            .collect();
        self.texture = (0..tw * self.h)
            .map(|i| {
                let (x, y) = (i % tw, i / tw);
                let fine = (rng.next_u32() >> 26) as u8;
                coarse[(y / 4) * (tw / 4 + 1) + x / 4] / 2 + fine * 2
            })
            .collect();
    }

    fn next(&mut self) -> (Vec<u8>, Vec<u8>) {
        if self.frame > 0 && self.frame.is_multiple_of(100) {
            self.cut();
        }
        let (w, h, tw) = (self.w, self.h, 2 * self.w + 200);
        let pan = (self.frame % 100) * 2;
        let (sx, sy, side) = ((self.frame * 5) % w, h / 3, h / 3);
        let mut views = [vec![0u8; w * h * 3], vec![0u8; w * h * 3]];
        for (v, view) in views.iter_mut().enumerate() {
            for y in 0..h {
                for x in 0..w {
                    let near = x >= sx && x < sx + side && y >= sy && y < sy + side;
                    // The right view sees the scene point `d` pixels to the left's right.
                    let d = if near { Self::NEAR } else { Self::BACK } * v;
                    let t = self.texture[y * tw + (pan + x + d + if near { 77 } else { 0 }) % tw];
                    view[(y * w + x) * 3..][..3].fill(t);
                }
            }
        }
        self.frame += 1;
        let [l, r] = views;
        (l, r)
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let bundle = args.get(1).map(String::as_str).unwrap_or("models/bundle");
    let w: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(320);
    let h: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(240);
    let frames: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(300);
    let deadline: Option<f64> = args.get(5).map(|s| s.parse()).transpose()?;
    let b = Bundle::load(bundle)?;
    let config = b.default_config();
    let mut p = Pipeline::new(b, Options::default())?;
    let limit = deadline.map_or(Limit::Full, |d| Limit::Deadline(Duration::from_secs_f64(d / 1e3)));
    let mut camera = Camera::new(w, h);
    let mut warm = WarmStart::new();
    let (mut rss, mut live) = (Vec::new(), Vec::new());
    println!("frame  start      ms  steps  median-d   u<4px   RSS-MB  live-MB  allocs  alloc-MB");
    for k in 0..frames {
        let (l, r) = camera.next();
        let (li, ri) = (Image::new(w, h, &l), Image::new(w, h, &r));
        let (a0, b0) = (ALLOCS.load(Relaxed), BYTES.load(Relaxed));
        let (start, prior) = warm.decide(&li);
        let o = match prior {
            Some(prior) => p.run_warm(&li, &ri, &config, 0, limit, prior)?,
            None => p.run_limited(&li, &ri, &config, 0, limit)?,
        };
        warm.record(&li, &o);
        let (allocs, bytes) = (ALLOCS.load(Relaxed) - a0, BYTES.load(Relaxed) - b0);
        rss.push(rss_mb());
        live.push(LIVE.load(Relaxed) as f64 / (1 << 20) as f64);
        if k < 3 || k.is_multiple_of(50) || k + 1 == frames {
            let mut d = o.disparity.clone();
            d.sort_by(f32::total_cmp);
            let sure = o.uncertainty.iter().filter(|u| **u < 4.0).count() as f64 / o.uncertainty.len() as f64;
            let start = match start {
                Start::Warm => "warm",
                Start::Cold => "cold",
                Start::SceneCut => "cut",
                Start::Unsure => "unsure",
            };
            println!(
                "{k:>5}  {start:<6} {:>7.1} {:>6} {:>9.2} {:>6.1}% {:>8.1} {:>8.1} {:>7} {:>9.1}",
                ms(o.timings.total - o.timings.plan),
                o.steps_done,
                d[d.len() / 2],
                100.0 * sure,
                rss[k],
                live[k],
                allocs,
                bytes as f64 / (1 << 20) as f64
            );
        }
    }
    // Flat memory: the spread after the first frames (the first plans and fills the pools).
    let after = |v: &[f64]| {
        let t = &v[v.len().min(10)..];
        let (lo, hi) = t.iter().fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(*x), b.max(*x)));
        (lo, hi)
    };
    let ((rl, rh), (ll, lh)) = (after(&rss), after(&live));
    println!(
        "after frame 10: RSS {rl:.1}-{rh:.1} MB, live heap {ll:.1}-{lh:.1} MB over {} frames",
        frames.saturating_sub(10)
    );
    Ok(())
}
