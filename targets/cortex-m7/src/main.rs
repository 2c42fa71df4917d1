//! The DiffuVolume sampler with no OS and no allocator: static tables, buffers on the stack,
//! a toy aggregator whose cost peaks at a known slanted plane, every preset, the EPE over
//! semihosting, and the exit status says whether the sampler converged (EPE < 0.5 px).
//!
//! Build: `cargo build --release` here. Run (QEMU's MPS2-AN500 machine is a Cortex-M7):
//! `cargo run --release` (see .cargo/config.toml for the qemu-system-arm command).

#![no_std]
#![no_main]

use core::convert::Infallible;
use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hprintln};
use dv_core::metrics::evaluate;
use dv_core::{Aggregator, Grid, Pcg32, Preset, Sampler, TimeBias, VolumeData, VolumeView, Workspace, T};

const L: usize = 48;
/// 16×32 pixels: a 4×8 cost grid.
const H: usize = 16;
const W: usize = 32;
const CELLS: usize = (H / 4) * (W / 4);
/// Upper bound of `Workspace::<L>::len` for this grid over the presets (checked at run time).
const SLAB: usize = 24 * 1024;

/// The learned `b(t)` table is all zeros for the toy (a bundle would provide it).
static BIAS: [[f32; L]; T] = [[0.0; L]; T];

fn target(cell: usize) -> f32 {
    4.0 + 0.3 * (cell / (W / 4)) as f32 + 0.2 * (cell % (W / 4)) as f32
}

/// Cost `−2(l − target)²`, plus half the filter in the filtered passes.
struct Plane;

impl Aggregator for Plane {
    type Error = Infallible;
    fn base(&mut self, v: &VolumeView<'_>, cost: &mut [f32]) -> Result<(), Infallible> {
        for (i, c) in cost.iter_mut().enumerate() {
            let d = (i / v.cells()) as f32 - target(i % v.cells());
            *c = -2.0 * d * d;
        }
        Ok(())
    }
    fn filtered(&mut self, v: &VolumeView<'_>, w: &[f32], cost: &mut [f32]) -> Result<(), Infallible> {
        self.base(v, cost)?;
        for (c, w) in cost.iter_mut().zip(w) {
            *c += 0.5 * w;
        }
        Ok(())
    }
}

fn run() -> Result<bool, dv_core::Error> {
    let grid = Grid::from_image(H, W)?;
    let src = |o: usize, n: usize| ((o as f32 + 0.5) / 4.0 - 0.5).clamp(0.0, (n - 1) as f32);
    let mut gt = [0.0f32; H * W];
    for (p, g) in gt.iter_mut().enumerate() {
        let (y, x) = (p / W, p % W);
        *g = 4.0 * (4.0 + 0.3 * src(y, H / 4) + 0.2 * src(x, W / 4)) + 1.5;
    }
    let data = [0.0f32; L * CELLS];
    let volume = VolumeView::new(VolumeData::F32(&data), 1, L, grid.h(), grid.w())?;
    let mut ok = true;
    for preset in Preset::ALL {
        let config = preset.config();
        let need = Workspace::<L>::len(grid, &config);
        if need > SLAB {
            hprintln!("{}: workspace needs {} floats, {} available", preset.name(), need, SLAB);
            return Ok(false);
        }
        let mut slab = [0.0f32; SLAB];
        let mut ws = Workspace::<L>::new(grid, &config, &mut slab[..need])?;
        let sampler = Sampler::<L>::new(config, TimeBias::new(&BIAS)?)?;
        if sampler.run(&volume, &mut Plane, &mut Pcg32::new(42), &mut ws).is_err() {
            hprintln!("{}: sampler failed", preset.name());
            return Ok(false);
        }
        let m = evaluate(ws.disparity(), &gt, (4 * L) as f32)?;
        // Micro-pixels as an integer: hprintln's float formatting would pull in a lot of code.
        hprintln!("{:<18} EPE {} um-px", preset.name(), (m.epe * 1e6) as u64);
        ok &= preset == Preset::NoIteration || m.epe < 0.5;
    }
    Ok(ok)
}

#[entry]
fn main() -> ! {
    hprintln!(
        "dv-core on a Cortex-M7: sampler on a {}x{} toy plane, every preset",
        W,
        H
    );
    let ok = matches!(run(), Ok(true));
    hprintln!("{}", if ok { "ok" } else { "FAILED" });
    debug::exit(if ok { debug::EXIT_SUCCESS } else { debug::EXIT_FAILURE });
    loop {}
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    debug::exit(debug::EXIT_FAILURE);
    loop {}
}
