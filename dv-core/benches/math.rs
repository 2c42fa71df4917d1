//! criterion benchmarks of the sampler's per-frame math at 640×480 (grid 120×160, L = 48):
//! the volume, the fused regression, the filter, two-hot, a DDIM step and the noise.
//! `cargo bench -p dv-core --features std --bench math`; ns/pixel = reported time / 307 200
//! (for `regress_centres`, which regresses a quarter of the pixels: / 76 800). The network's
//! layers have their own: `cargo bench -p dv-kernels --features std --bench kernels`.
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{criterion_group, criterion_main, Criterion};
use dv_core::ddim::{EpsCoef, StepCoef};
use dv_core::volume::{build, Features, Recipe};
use dv_core::{filter, regress, twohot, Map, NoiseSource, Pixels, Schedule};
use frame::{Frame, L};
use half::f16;
use std::hint::black_box;

mod frame;

fn math(c: &mut Criterion) {
    let mut f = Frame::new();
    let (grid, mut g) = (f.grid, f.group(c));
    let (cells, pixels) = (grid.cells(), grid.pixels());
    let mut rand = |n: usize| f.rand(n);

    let recipe = Recipe {
        groups: 8,
        gwc_features: 32,
        cat_features: 4,
    };
    let (gl, gr, cl, cr) = (rand(32 * cells), rand(32 * cells), rand(4 * cells), rand(4 * cells));
    let feats = Features {
        gwc_left: &gl,
        gwc_right: &gr,
        cat_left: &cl,
        cat_right: &cr,
        h: grid.h(),
        w: grid.w(),
    };
    let mut vol = vec![f16::ZERO; recipe.channels() * L * cells];
    g.bench_function("volume_gwc8_cat4_f16", |b| {
        b.iter(|| build(&recipe, &feats, L, black_box(&mut vol)).unwrap())
    });

    let cost: Vec<f32> = rand(L * cells).iter().map(|v| 4.0 * v).collect();
    let (mut d, mut u) = (vec![0.0; pixels], vec![0.0; pixels]);
    g.bench_function("regress", |b| {
        b.iter(|| regress::regress::<L>(black_box(&cost), grid, &mut d, &mut u).unwrap())
    });
    // A step that is not the last (and the base): the cell centres only, the quarter of the
    // pixels the ×4 reduction reads, without uncertainty. The default's frame does one full
    // `regress` and three of these.
    let centres = Pixels::Centres.len(grid);
    g.bench_function("regress_centres", |b| {
        b.iter(|| {
            let rows = 0..Pixels::Centres.rows(grid);
            regress::regress_rows::<L>(black_box(&cost), grid, Pixels::Centres, rows, &mut d[..centres], None).unwrap()
        })
    });
    // The same cost with a level in seven 300 logits down in a third of the cells, as trained
    // costs have some: terms that far below the rest underflow f32 (slow on x86), not f64.
    let far: Vec<f32> = (0..L * cells)
        .map(|i| {
            if (i / cells) % 7 == 3 && i % 3 == 0 {
                -300.0
            } else {
                cost[i]
            }
        })
        .collect();
    g.bench_function("regress_far_levels", |b| {
        b.iter(|| regress::regress::<L>(black_box(&far), grid, &mut d, &mut u).unwrap())
    });
    // Disparity alone (the base pass needs no uncertainty).
    g.bench_function("regress_disparity_only", |b| {
        b.iter(|| {
            regress::regress_rows::<L>(black_box(&cost), grid, Pixels::All, 0..grid.height(), &mut d, None).unwrap()
        })
    });

    let x = rand(L * cells);
    let bias = [0.1f32; L];
    let mut w = vec![0.0; L * cells];
    g.bench_function("filter", |b| {
        b.iter(|| filter::compute::<L>(black_box(&x), &bias, &mut w).unwrap())
    });

    let disp: Vec<f32> = (0..pixels).map(|i| (i % 190) as f32).collect();
    let mut reduced = vec![0.0; cells];
    let mut th = vec![0.0; L * cells];
    g.bench_function("twohot", |b| {
        b.iter(|| {
            twohot::reduce(
                Map::all("d", black_box(&disp), grid).unwrap(),
                grid,
                4 * L,
                &mut reduced,
            )
            .unwrap();
            twohot::encode(&reduced, L, true, &mut th).unwrap();
        })
    });

    let step = Schedule::cosine().ddim(5, 1.0).unwrap()[1];
    let coef: StepCoef = step.update.unwrap().into();
    let eps = EpsCoef::new(step.alpha_bar);
    let z = rand(L * cells);
    let mut state = x.clone();
    g.bench_function("ddim_step", |b| {
        b.iter(|| {
            for (((s, &e), &a), &n) in state.iter_mut().zip(&w).zip(&th).zip(&z) {
                *s = coef.next(a, eps.eps(e, a), n);
            }
            black_box(&state);
        })
    });
    // One `[L][h][w]` draw: a frame of the default preset takes five.
    let mut gauss = vec![0.0f32; L * cells];
    g.bench_function("noise_gaussian", |b| {
        b.iter(|| f.rng.fill_gaussian(black_box(&mut gauss)).unwrap())
    });
    g.finish();
}

criterion_group!(benches, math);
criterion_main!(benches);
