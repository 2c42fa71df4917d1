//! The aggregators' last convolution runs in `dv_kernels::cost_head` when a plan ends in one (the
//! shipped bundle's f32, f16 and int8 plans: the int8 graphs keep their one-channel head in
//! float, `models/quantize.py`), and their convolutions of the volume (1×1×1 and stride-2
//! 3×3×3) in `dv_kernels::pointwise` and `dv_kernels::conv3d` when they are f32 ones (f32 plans); in
//! tract otherwise (the int8 graphs' other layers are quantised) or when asked to
//! (`Options::layers_in_graph`). Both ways give the same disparity within rounding.

use dv_tract::dv_core::Preset;
use dv_tract::{Bundle, Image, Options, Output, Pipeline, Precision};
use std::path::PathBuf;
use std::time::Duration;

fn frame(precision: Precision, layers_in_graph: bool) -> Output {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models/bundle");
    let options = Options {
        precision,
        layers_in_graph,
        ..Options::default()
    };
    let mut pipe = Pipeline::new(Bundle::load(dir).expect("bundle"), options).expect("pipeline");
    // A textured pair (small: f16 arithmetic is emulated on x86), the right view shifted 6 px.
    let (w, h) = (64, 48);
    let texture = |x: usize, y: usize, c: usize| ((x * 37 + y * 91 + c * 53) ^ (x * y)) as u8;
    let view = |shift: usize| -> Vec<u8> {
        (0..w * h * 3)
            .map(|i| texture((i / 3 % w) + shift, i / 3 / w, i % 3))
            .collect()
    };
    let (l, r) = (view(6), view(0));
    let config = Preset::PcwnetKitti12.config();
    pipe.run(&Image::new(w, h, &l), &Image::new(w, h, &r), &config, 7)
        .expect("frame")
}

fn mean_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| f64::from((x - y).abs())).sum::<f64>() / a.len() as f64
}

#[test]
fn f32_and_f16_plans_run_the_head_in_dv_core_f32_ones_the_volume_convs_too() {
    // f32: the same sums in another order; f16: tract also rounds its head's output to f16.
    for (precision, tolerance) in [(Precision::F32, 1e-3), (Precision::F16, 0.05)] {
        let peeled = frame(precision, false);
        let kept = frame(precision, true);
        assert!(peeled.timings.head > Duration::ZERO, "{precision}: head not peeled");
        assert_eq!(kept.timings.head, Duration::ZERO, "{precision}: head peeled when kept");
        // The f16 plan's strided conv of the volume is an f16 one: tract keeps it. (The skip
        // conv runs inside the head's fused top in f32 plans: `head` time.)
        assert_eq!(
            peeled.timings.down > Duration::ZERO,
            precision == Precision::F32,
            "{precision}: strided conv"
        );
        assert_eq!(
            (kept.timings.down, kept.timings.pointwise),
            (Duration::ZERO, Duration::ZERO),
            "{precision}: peeled when kept"
        );
        let d = mean_abs_diff(&peeled.disparity, &kept.disparity);
        assert!(d < tolerance, "{precision}: mean |Δ| {d} px");
        assert!(peeled.disparity.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn int8_plans_run_their_float_head_in_dv_core_and_keep_their_quantised_layers() {
    let (peeled, kept) = (frame(Precision::Int8, false), frame(Precision::Int8, true));
    let t = &peeled.timings;
    assert!(t.head > Duration::ZERO, "int8: float head not peeled");
    assert_eq!(
        (t.pointwise, t.down),
        (Duration::ZERO, Duration::ZERO),
        "int8: quantised convs peeled"
    );
    assert_eq!(kept.timings.head, Duration::ZERO, "int8: head peeled when kept");
    // The same f32 head in tract or in dv-core: the same sums in another order.
    let d = mean_abs_diff(&peeled.disparity, &kept.disparity);
    assert!(d < 1e-3, "int8: mean |Δ| {d} px");
}
