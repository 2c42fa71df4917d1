//! Runs the full DiffuVolume sampler (every preset) on a toy aggregator whose cost peaks at a
//! known slanted-plane disparity field, and prints how close each preset gets.
//!
//! `cargo run --release -p dv-core --example toy`

use dv_core::metrics::evaluate;
use dv_core::{Aggregator, Grid, Pcg32, Preset, Sampler, TimeBias, VolumeData, VolumeView, Workspace, T};

const L: usize = 48;

/// Cost `−κ(l − target)²` (+ `W` in the filtered pass); the base pass is biased by +1 bin
/// on the right half, so renewal and integration have something to do.
struct Plane {
    target: Vec<f32>,
}

impl Plane {
    fn cost(&self, v: &VolumeView<'_>, cost: &mut [f32], base: bool) {
        for (i, c) in cost.iter_mut().enumerate() {
            let (l, cell) = ((i / v.cells()) as f32, i % v.cells());
            let shift = if base && cell % v.w() >= v.w() / 2 { 1.0 } else { 0.0 };
            let d = l - self.target[cell] - shift;
            *c = -2.0 * d * d;
        }
    }
}

impl Aggregator for Plane {
    type Error = core::convert::Infallible;
    fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<(), Self::Error> {
        self.cost(v, cost, true);
        Ok(())
    }
    fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<(), Self::Error> {
        self.cost(v, cost, false);
        for (c, w) in cost.iter_mut().zip(w) {
            *c += 0.5 * w;
        }
        Ok(())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let grid = Grid::from_image(120, 160)?;
    let target: Vec<f32> = (0..grid.cells())
        .map(|i| 4.0 + 0.3 * (i / grid.w()) as f32 + 0.2 * (i % grid.w()) as f32)
        .collect();
    // Ground truth at full resolution: the plane at each pixel's source coordinate.
    let src = |o: usize, n: usize| ((o as f32 + 0.5) / 4.0 - 0.5).clamp(0.0, (n - 1) as f32);
    let gt: Vec<f32> = (0..grid.pixels())
        .map(|p| {
            let (y, x) = (p / grid.width(), p % grid.width());
            4.0 * (4.0 + 0.3 * src(y, grid.h()) + 0.2 * src(x, grid.w())) + 1.5
        })
        .collect();
    let data = vec![0.0f32; L * grid.cells()];
    let volume = VolumeView::new(VolumeData::F32(&data), 1, L, grid.h(), grid.w())?;
    let bias = vec![[0.0f32; L]; T];
    println!(
        "toy plane, {}x{} pixels, disparity {:.1}..{:.1} px",
        grid.width(),
        grid.height(),
        gt[0],
        gt[gt.len() - 1]
    );
    println!("{:<18} {:>8} {:>8} {:>10}", "preset", "EPE", "bad-1", "reliable");
    for preset in Preset::ALL {
        let config = preset.config();
        let sampler = Sampler::<L>::new(config.clone(), TimeBias::new(&bias)?)?;
        let mut slab = vec![0.0f32; Workspace::<L>::len(grid, &config)];
        let mut ws = Workspace::<L>::new(grid, &config, &mut slab)?;
        sampler.run(
            &volume,
            &mut Plane { target: target.clone() },
            &mut Pcg32::new(42),
            &mut ws,
        )?;
        let m = evaluate(ws.disparity(), &gt, (4 * L) as f32)?;
        let reliable = ws.reliable().iter().sum::<f32>() / grid.cells() as f32;
        println!(
            "{:<18} {:>8.3} {:>7.1}% {:>9.1}%",
            preset.name(),
            m.epe,
            100.0 * m.bad1,
            100.0 * reliable
        );
    }
    Ok(())
}
