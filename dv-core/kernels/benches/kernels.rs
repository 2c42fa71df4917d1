//! criterion benchmarks of the reference network's layers at 640×480 (grid 120×160, L = 48),
//! on the volume's f16 storage: `cargo bench -p dv-kernels --features std --bench kernels
//! [-- NAME]`; ns/pixel = reported time / 307 200.
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{criterion_group, criterion_main, Criterion};
use dv_core::{VolumeData, VolumeView};
use dv_kernels::{AggregatorTop, Conv2d, Conv3d, CostHead, PhaseConv, Pointwise, Winograd, Winograd3d};
use frame::{Frame, L};
use half::f16;
use std::hint::black_box;

#[path = "../../benches/frame/mod.rs"]
mod frame;

fn kernels(c: &mut Criterion) {
    let mut f = Frame::new();
    let (grid, mut g) = (f.grid, f.group(c));
    let (cells, pixels) = (grid.cells(), grid.pixels());
    let mut rand = |n: usize| f.rand(n);
    // A volume of C = 16 channels (its values do not change the kernels' speed).
    let vol: Vec<f16> = rand(16 * L * cells).into_iter().map(f16::from_f32).collect();
    // The reference aggregator's head: 8 channels, 3×3×3, one output channel.
    let (features, weights) = (rand(8 * L * cells), rand(8 * 27));
    let head = CostHead::new(&weights, 0.1).unwrap();
    let mut head_out = vec![0.0; L * cells];
    g.bench_function("cost_head_c8", |b| {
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
    let top = AggregatorTop::new(mix, head).unwrap();
    let mut top_scratch = vec![0.0; AggregatorTop::scratch_len(&view, 8)];
    g.bench_function("top_c8", |b| {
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

    g.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
