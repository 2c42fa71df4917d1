//! Per-stage timings and peak memory of the pipeline at one size, on a synthetic textured
//! pair (the right view is the left shifted by 20 px).
//!
//! `cargo run --release -p dv-tract --example frame -- [BUNDLE] [WIDTH] [HEIGHT] [FRAMES]`

use dv_tract::{Bundle, Image, Options, Pipeline};
use std::time::Duration;

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let bundle = args.get(1).map(String::as_str).unwrap_or("models/bundle");
    let w: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(640);
    let h: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(480);
    let frames: usize = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(3);
    let b = Bundle::load(bundle)?;
    let config = b.default_config();
    let mut p = Pipeline::new(b, Options::default())?;
    let mut rng = dv_tract::dv_core::Pcg32::new(1);
    let tex: Vec<u8> = (0..(w + 20) * h * 3).map(|_| (rng.next_u32() >> 24) as u8).collect();
    let crop = |off: usize| -> Vec<u8> {
        (0..h)
            .flat_map(|y| tex[(y * (w + 20) + off) * 3..][..w * 3].to_vec())
            .collect()
    };
    let (l, r) = (crop(20), crop(0));
    let (li, ri) = (Image::new(w, h, &l), Image::new(w, h, &r));
    println!(
        "{w}x{h}, preset {}, {frames} frames after a warm-up frame",
        p.bundle().default_name()
    );
    let first = p.run(&li, &ri, &config, 0)?;
    println!(
        "warm-up frame: plan {:.0} ms, total {:.0} ms",
        ms(first.timings.plan),
        ms(first.timings.total)
    );
    let mut runs = Vec::new();
    for i in 0..frames {
        runs.push(p.run(&li, &ri, &config, i as u64)?.timings);
    }
    runs.sort_by_key(|t| t.total);
    let t = &runs[runs.len() / 2];
    let passes: Duration = t.passes.iter().sum();
    println!("median frame {:.0} ms: prepare {:.1}, encoder {:.0}, volume {:.0}, base pass {:.0}, {} DV passes {:.0} ({:.0} each), outside graphs {:.0} ms ({:.1} %)",
        ms(t.total), ms(t.prepare), ms(t.encoder), ms(t.volume), ms(t.base), t.passes.len(), ms(passes),
        ms(passes) / t.passes.len().max(1) as f64, ms(t.outside_graphs()), 100.0 * t.outside_graphs().as_secs_f64() / t.total.as_secs_f64());
    if let Some(mb) = peak_rss_mb() {
        println!("peak RSS {mb:.0} MB");
    }
    Ok(())
}
