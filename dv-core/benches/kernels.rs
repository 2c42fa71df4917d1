//! criterion benchmarks of the per-frame kernels at 640×480 (grid 120×160, L = 48).
//! `cargo bench -p dv-core --bench kernels`; ns/pixel = reported time / 307 200 (for
//! `regress_centres`, which regresses a quarter of the pixels: / 76 800).
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use dv_core::ddim::{EpsCoef, StepCoef};
use dv_core::volume::{build, Features, Recipe};
use dv_core::{
    filter, regress, twohot, Conv2d, Conv3d, Grid, Head, Map, NoiseSource, Pcg32, PhaseConv, Pixels, Pointwise,
    Schedule, UpsampleHead, VolumeData, VolumeView, Winograd, Winograd3d,
};
use half::f16;
use std::hint::black_box;

const L: usize = 48;

fn kernels(c: &mut Criterion) {
    let grid = Grid::from_image(480, 640).unwrap();
    let (cells, pixels) = (grid.cells(), grid.pixels());
    let mut rng = Pcg32::new(1);
    let mut rand = |n: usize| {
        let mut v = vec![0.0f32; n];
        rng.fill_gaussian(&mut v).unwrap();
        v
    };
    let mut g = c.benchmark_group("640x480");
    g.throughput(Throughput::Elements(pixels as u64));
    g.sample_size(10);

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

    // The reference aggregator's head: 8 channels, 3×3×3, one output channel.
    let (features, weights) = (rand(8 * L * cells), rand(8 * 27));
    let head = Head::new(&weights, 0.1).unwrap();
    let mut head_out = vec![0.0; L * cells];
    g.bench_function("head_c8", |b| {
        b.iter(|| {
            head.run(black_box(&features), (L, grid.h(), grid.w()), 0..L, &mut head_out)
                .unwrap()
        })
    });

    // The reference aggregators' skip conv: the f16 volume (C = 16) times W, 16 → 8 channels.
    let (mix_w, mix_b, w_filter) = (rand(8 * 16), rand(8), rand(L * cells));
    let mix = Pointwise::new(&mix_w, &mix_b).unwrap();
    let view = VolumeView::new(VolumeData::F16(&vol), 16, L, grid.h(), grid.w()).unwrap();
    let (mut mixed, mut scratch) = (vec![0.0; 8 * L * cells], vec![0.0; Pointwise::scratch_len(&view)]);
    g.bench_function("pointwise_c16_o8_filtered", |b| {
        b.iter(|| {
            mix.run(black_box(&view), Some(&w_filter), 0..8, &mut mixed, &mut scratch)
                .unwrap()
        })
    });

    // The reference aggregators' fused top: the 64 phases (8 channels × 8 parities) at half
    // resolution interleaved, plus the skip above, ReLUs and the head, every level.
    let phases = rand(8 * L * cells);
    let top = UpsampleHead::new(mix, head).unwrap();
    let mut top_scratch = vec![0.0; UpsampleHead::scratch_len(&view, 8)];
    g.bench_function("upsample_head_c8", |b| {
        b.iter(|| {
            top.run(
                black_box(&phases),
                &view,
                Some(&w_filter),
                0..L,
                &mut head_out,
                &mut top_scratch,
            )
            .unwrap()
        })
    });

    // The reference aggregators' first strided conv: the f16 volume times W, 16 → 16 channels.
    let (down_w, down_b) = (rand(16 * 16 * 27), rand(16));
    let mut down_packed = vec![0.0; Conv3d::packed_len(16, 16)];
    Conv3d::pack(&down_w, 16, 16, &mut down_packed).unwrap();
    let down = Conv3d::new(&down_packed, &down_b, 16).unwrap().with_stride(2).unwrap();
    let (lo, ho, wo) = down.output_dims(&view);
    let mut strided = vec![0.0; 16 * lo * ho * wo];
    let mut down_scratch = vec![0.0; down.scratch_len(&view)];
    g.bench_function("down_c16_o16_filtered", |b| {
        b.iter(|| {
            down.run(
                black_box(&view),
                Some(&w_filter),
                true,
                0..16,
                &mut strided,
                &mut down_scratch,
            )
            .unwrap()
        })
    });

    // The same on two threads, split as dv-tract could: two bands of output channels (each
    // widens and filters the whole volume) or two bands of output levels (each reads the
    // input levels under it).
    let plane = ho * wo;
    let mut two_scratch = [down_scratch.clone(), down_scratch.clone()];
    g.bench_function("down_c16_o16_filtered_2threads_channel_bands", |b| {
        b.iter(|| {
            let (a, c) = strided.split_at_mut(8 * lo * plane);
            let [s0, s1] = &mut two_scratch;
            std::thread::scope(|s| {
                let v = black_box(&view);
                let f = Some(w_filter.as_slice());
                s.spawn(move || down.run(v, f, true, 0..8, a, s0).unwrap());
                down.run(v, f, true, 8..16, c, s1).unwrap();
            })
        })
    });
    let half = lo / 2;
    let mut parts = [vec![0.0; 16 * half * plane], vec![0.0; 16 * (lo - half) * plane]];
    g.bench_function("down_c16_o16_filtered_2threads_level_bands", |b| {
        b.iter(|| {
            let [p0, p1] = &mut parts;
            let [s0, s1] = &mut two_scratch;
            std::thread::scope(|s| {
                let v = black_box(&view);
                let f = Some(w_filter.as_slice());
                s.spawn(move || down.run_levels(v, f, true, (0..16, 0..half), p0, s0).unwrap());
                down.run_levels(v, f, true, (0..16, half..lo), p1, s1).unwrap();
            })
        })
    });

    // The stride-1 conv behind it at 1/8 resolution (its f32 output in, 16 → 16, ReLU).
    let eighth = rand(16 * lo * ho * wo);
    let eighth_view = VolumeView::new(VolumeData::F32(&eighth), 16, lo, ho, wo).unwrap();
    let mid = Conv3d::new(&down_packed, &down_b, 16).unwrap();
    let mut mid_scratch = vec![0.0; mid.scratch_len(&eighth_view)];
    g.bench_function("conv3d_c16_o16_eighth", |b| {
        b.iter(|| {
            mid.run(
                black_box(&eighth_view),
                None,
                true,
                0..16,
                &mut strided,
                &mut mid_scratch,
            )
            .unwrap()
        })
    });

    // The same by Winograd's F(4×4, 3×3) over rows and columns.
    let mut wino_packed = vec![0.0; Winograd3d::packed_len(16, 16)];
    Winograd3d::pack(&down_w, 16, 16, &mut wino_packed).unwrap();
    let wino = Winograd3d::new(&wino_packed, &down_b, 16).unwrap();
    let mut wino_scratch = vec![0.0; wino.scratch_len(&eighth_view)];
    g.bench_function("winograd3d_c16_o16_eighth", |b| {
        b.iter(|| {
            wino.run_levels(
                black_box(&eighth_view),
                None,
                true,
                (0..16, 0..lo),
                &mut strided,
                &mut wino_scratch,
            )
            .unwrap()
        })
    });

    // `up1`'s phase conv at 1/8 resolution (its f32 input, 16 → 64 = 8 phases × 8 channels).
    let (phase_w, phase_b) = (rand(64 * 16 * 8), rand(64));
    let mut phase_packed = vec![0.0; PhaseConv::packed_len(16, 64)];
    PhaseConv::pack(&phase_w, 16, 64, &mut phase_packed).unwrap();
    let phase = PhaseConv::new(&phase_packed, &phase_b, 16).unwrap();
    let mut phase_scratch = vec![0.0; phase.scratch_len(&eighth_view)];
    let mut phases = vec![0.0; 64 * lo * ho * wo];
    g.bench_function("phase_conv_c16_o64_eighth", |b| {
        b.iter(|| {
            phase
                .run_levels(black_box(&eighth_view), (0..64, 0..lo), &mut phases, &mut phase_scratch)
                .unwrap()
        })
    });

    // The reference encoder's convs: (name, C, O, k, stride, input side in 1/4-res cells,
    // residual, ReLU).
    let (feat, res) = (rand(32 * cells), rand(32 * cells));
    let image = rand(3 * pixels);
    let half = rand(16 * 4 * cells);
    let encoder = [
        // a residual block's second conv, at 1/4 resolution
        ("conv2d_c32_o32_k3_residual", 32, 32, 3, 1, 1, true, true),
        // the second stem conv, 1/2 → 1/4 resolution
        ("conv2d_c16_o32_k3_stride2", 16, 32, 3, 2, 2, false, true),
        // the first stem conv, full → 1/2 resolution
        ("conv2d_c3_o16_k3_stride2", 3, 16, 3, 2, 4, false, true),
        // the group-correlation head, at 1/4 resolution
        ("conv2d_c32_o32_k1", 32, 32, 1, 1, 1, false, false),
    ];
    for (name, c, o, k, stride, side, residual, relu) in encoder {
        let (wts, bias) = (rand(o * c * k * k), rand(o));
        let mut packed = vec![0.0; Conv2d::packed_len(c, o, k)];
        Conv2d::pack(&wts, c, o, k, &mut packed).unwrap();
        let conv = Conv2d::new(&packed, &bias, c, k).unwrap().with_stride(stride).unwrap();
        let (h, w) = (side * grid.h(), side * grid.w());
        let x = match c {
            3 => &image,
            16 => &half,
            _ => &feat,
        };
        let (ho, wo) = conv.output_dims(h, w);
        let (mut out, mut scratch) = (vec![0.0; o * ho * wo], vec![0.0; conv.scratch_len(w)]);
        let residual = residual.then_some(&res[..]);
        g.bench_function(name, |b| {
            b.iter(|| {
                conv.run(black_box(x), (h, w), residual, relu, 0..o, &mut out, &mut scratch)
                    .unwrap()
            })
        });
    }

    // The residual block's conv again, by Winograd's F(4×4, 3×3).
    let (wts, bias) = (rand(32 * 32 * 9), rand(32));
    let mut packed = vec![0.0; Winograd::packed_len(32, 32)];
    Winograd::pack(&wts, 32, 32, &mut packed).unwrap();
    let conv = Winograd::new(&packed, &bias, 32).unwrap();
    let (h, w) = (grid.h(), grid.w());
    let (mut out, mut scratch) = (vec![0.0; 32 * h * w], vec![0.0; conv.scratch_len()]);
    g.bench_function("winograd_c32_o32_k3_residual", |b| {
        b.iter(|| {
            conv.run(
                black_box(&feat),
                (h, w),
                Some(&res),
                true,
                0..32,
                &mut out,
                &mut scratch,
            )
            .unwrap()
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
        b.iter(|| rng.fill_gaussian(black_box(&mut gauss)).unwrap())
    });
    g.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
