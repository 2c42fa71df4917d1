//! The Winograd kernels against the definition, the direct convolutions and themselves (bands,
//! instruction sets).

use super::*;
use crate::testutil::lcg;

/// The definition in f64 (PyTorch's cross-correlation, zero padding 1).
fn naive(x: &[f32], wts: &[f32], bias: &[f32], (c, h, w): (usize, usize, usize)) -> Vec<f64> {
    let o = bias.len();
    let mut out = vec![0.0f64; o * h * w];
    for oc in 0..o {
        for y in 0..h {
            for xx in 0..w {
                let mut sum = f64::from(bias[oc]);
                for ci in 0..c {
                    for i in 0..3 {
                        for j in 0..3 {
                            let (yy, xs) = ((y + i) as isize - 1, (xx + j) as isize - 1);
                            if yy < 0 || xs < 0 || yy >= h as isize || xs >= w as isize {
                                continue;
                            }
                            let v = x[(ci * h + yy as usize) * w + xs as usize];
                            sum += f64::from(wts[((oc * c + ci) * 3 + i) * 3 + j]) * f64::from(v);
                        }
                    }
                }
                out[(oc * h + y) * w + xx] = sum;
            }
        }
    }
    out
}

fn setup(c: usize, o: usize, seed: u32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let wts = lcg(seed, o * c * 9);
    let bias = lcg(seed + 1, o);
    let mut packed = vec![0.0; Winograd::packed_len(c, o)];
    Winograd::pack(&wts, c, o, &mut packed).unwrap();
    (wts, bias, packed)
}

#[test]
fn matches_the_definition_on_odd_sizes() {
    // Sizes off the 4×4 blocks and the 32-block chunks, one and many channels.
    for (c, o, h, w) in [
        (3, 5, 7, 37),
        (32, 32, 9, 160),
        (2, 9, 1, 1),
        (5, 3, 6, 131),
        (1, 1, 4, 4),
        (2, 3, 33, 6),
        (3, 2, 70, 1),
    ] {
        let (wts, bias, packed) = setup(c, o, 3);
        let conv = Winograd::new(&packed, &bias, c).unwrap();
        let x = lcg(7, c * h * w);
        let res = lcg(8, o * h * w);
        let want = naive(&x, &wts, &bias, (c, h, w));
        let mut scratch = vec![0.0; conv.scratch_len()];
        for (residual, relu) in [(None, false), (Some(&res[..]), true)] {
            let mut out = vec![f32::NAN; o * h * w];
            conv.run(&x, (h, w), residual, relu, 0..o, &mut out, &mut scratch)
                .unwrap();
            for (i, (&got, &n)) in out.iter().zip(&want).enumerate() {
                let mut n = n + residual.map_or(0.0, |r| f64::from(r[i]));
                if relu {
                    n = n.max(0.0);
                }
                // Inputs and weights in [-0.5, 0.5): the transforms' rounding grows with
                // the number of terms, ~1e-6 a channel here.
                let tol = 2e-6 * (c * 9) as f64;
                assert!(
                    (f64::from(got) - n).abs() <= tol,
                    "c{c} o{o} {h}×{w} at {i}: {got} vs {n}"
                );
            }
        }
    }
}

#[test]
fn agrees_with_the_direct_convolution() {
    let (c, o, h, w) = (32, 32, 12, 40);
    let (wts, bias, packed) = setup(c, o, 11);
    let conv = Winograd::new(&packed, &bias, c).unwrap();
    let mut direct_packed = vec![0.0; Conv2d::packed_len(c, o, 3)];
    Conv2d::pack(&wts, c, o, 3, &mut direct_packed).unwrap();
    let direct = Conv2d::new(&direct_packed, &bias, c, 3).unwrap();
    let x: Vec<f32> = lcg(12, c * h * w).iter().map(|v| 4.0 * v).collect();
    let (mut a, mut b) = (vec![0.0; o * h * w], vec![0.0; o * h * w]);
    let mut scratch = vec![0.0; conv.scratch_len()];
    conv.run(&x, (h, w), None, false, 0..o, &mut a, &mut scratch).unwrap();
    let mut scratch = vec![0.0; direct.scratch_len(w)];
    direct.run(&x, (h, w), None, false, 0..o, &mut b, &mut scratch).unwrap();
    let worst = a.iter().zip(&b).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    let range = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    println!("winograd vs direct: {worst:e} of {range}");
    assert!(worst <= 1e-5 * range, "{worst} of {range}");
}

#[test]
fn channel_bands_and_instruction_sets_give_the_same_bits() {
    let (c, o, h, w) = (6, 19, 10, 70);
    let (_, bias, packed) = setup(c, o, 5);
    let conv = Winograd::new(&packed, &bias, c).unwrap();
    let (x, res) = (lcg(6, c * h * w), lcg(9, o * h * w));
    let mut scratch = vec![0.0; conv.scratch_len()];
    let mut whole = vec![0.0; o * h * w];
    conv.run(&x, (h, w), Some(&res), true, 0..o, &mut whole, &mut scratch)
        .unwrap();
    let mut reference = vec![0.0; o * h * w];
    run_portable(&conv, &x, (h, w), Some(&res), true, 0..o, &mut reference, &mut scratch);
    assert!(whole.iter().zip(&reference).all(|(a, b)| a.to_bits() == b.to_bits()));
    for band in [0..3, 3..11, 11..16, 16..19] {
        let mut part = vec![0.0; band.len() * h * w];
        conv.run(&x, (h, w), Some(&res), true, band.clone(), &mut part, &mut scratch)
            .unwrap();
        assert_eq!(part, whole[band.start * h * w..band.end * h * w], "{band:?}");
    }
}

/// A stride-1 3-D case against the direct [`crate::Conv3d`]: `(C, O, L, h, w)`, f16 or
/// f32 data, with or without a filter.
fn conv3d_case((c, o, l, h, w): (usize, usize, usize, usize, usize), half: bool, filtered: bool) {
    use crate::Conv3d;
    let wts = lcg(21, o * c * 27);
    let bias = lcg(22, o);
    let x32 = lcg(23, c * l * h * w);
    let x16: Vec<half::f16> = x32.iter().map(|&v| half::f16::from_f32(v)).collect();
    let filt: Vec<f32> = lcg(24, l * h * w).iter().map(|v| v + 0.5).collect();
    let data = if half {
        VolumeData::F16(&x16)
    } else {
        VolumeData::F32(&x32)
    };
    let vol = VolumeView::new(data, c, l, h, w).unwrap();
    let filter = filtered.then_some(&filt[..]);
    let mut packed = vec![0.0; Winograd3d::packed_len(c, o)];
    Winograd3d::pack(&wts, c, o, &mut packed).unwrap();
    let fast = Winograd3d::new(&packed, &bias, c).unwrap();
    let mut direct_packed = vec![0.0; Conv3d::packed_len(c, o)];
    Conv3d::pack(&wts, c, o, &mut direct_packed).unwrap();
    let direct = Conv3d::new(&direct_packed, &bias, c).unwrap();
    let n = o * l * h * w;
    let (mut got, mut want) = (vec![f32::NAN; n], vec![0.0; n]);
    let mut scratch = vec![0.0; fast.scratch_len(&vol)];
    fast.run_levels(&vol, filter, true, (0..o, 0..l), &mut got, &mut scratch)
        .unwrap();
    let mut scratch = vec![0.0; direct.scratch_len(&vol)];
    direct.run(&vol, filter, true, 0..o, &mut want, &mut scratch).unwrap();
    let worst = got.iter().zip(&want).map(|(p, q)| (p - q).abs()).fold(0.0f32, f32::max);
    // Inputs and weights in [-0.5, 0.5): as the 2-D case, ~1e-6 per pseudo-channel.
    let tol = 2e-6 * (3 * c * 9) as f32;
    assert!(
        worst <= tol,
        "{c} {o} {l}×{h}×{w} f16 {half} filter {filtered}: {worst}"
    );

    // Bands of levels and of channels, and the portable tiles: the same bits.
    let mut scratch = vec![0.0; fast.scratch_len(&vol)];
    let plane = h * w;
    for levels in [0..1, 1..l.min(3), l.min(3)..l] {
        let mut part = vec![0.0; o * levels.len() * plane];
        fast.run_levels(&vol, filter, true, (0..o, levels.clone()), &mut part, &mut scratch)
            .unwrap();
        for oc in 0..o {
            let whole = &got[(oc * l + levels.start) * plane..(oc * l + levels.end) * plane];
            let band = &part[oc * levels.len() * plane..][..levels.len() * plane];
            assert!(
                whole.iter().zip(band).all(|(a, b)| a.to_bits() == b.to_bits()),
                "{levels:?}"
            );
        }
    }
    let mut part = vec![0.0; (o - 1) * l * plane];
    fast.run_levels(&vol, filter, true, (1..o, 0..l), &mut part, &mut scratch)
        .unwrap();
    assert!(part
        .iter()
        .zip(&got[l * plane..])
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    let mut reference = vec![0.0; n];
    Job3d {
        conv: &fast,
        v: &vol,
        filter,
        relu: true,
        outputs: 0..o,
        levels: 0..l,
        out: &mut reference,
        scratch: &mut scratch,
    }
    .rows::<4, 16>(portable);
    assert!(reference.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()));
}

#[test]
fn the_3d_form_agrees_with_the_direct_convolution() {
    conv3d_case((16, 16, 5, 9, 40), false, false);
    conv3d_case((3, 5, 4, 6, 37), true, true);
    conv3d_case((2, 9, 1, 1, 1), false, true);
    conv3d_case((4, 3, 6, 13, 131), true, false);
    // Narrow and tall: many block rows in each chunk.
    conv3d_case((3, 5, 3, 41, 5), true, true);
    conv3d_case((2, 4, 2, 30, 9), false, false);
}

#[test]
fn refuses_bad_shapes_and_values() {
    let mut packed = vec![0.0; Winograd::packed_len(2, 3)];
    assert!(Winograd::pack(&[0.0; 53], 2, 3, &mut packed).is_err());
    assert!(Winograd::pack(&[0.0; 0], 0, 3, &mut []).is_err());
    Winograd::pack(&[0.0; 54], 2, 3, &mut packed).unwrap();
    assert!(Winograd::new(&packed, &[0.0; 9], 2).is_err()); // two blocks
    assert!(Winograd::new(&packed, &[0.0, f32::NAN, 0.0], 2).is_err());
    let conv = Winograd::new(&packed, &[0.0; 3], 2).unwrap();
    let mut scratch = vec![0.0; conv.scratch_len()];
    let (x, mut out) = (vec![0.0; 2 * 8], vec![0.0; 3 * 8]);
    assert!(conv.run(&x, (2, 4), None, false, 0..4, &mut out, &mut scratch).is_err());
    assert!(conv.run(&x, (2, 4), None, false, 1..1, &mut out, &mut scratch).is_err());
    assert!(conv.run(&x, (0, 4), None, false, 0..3, &mut out, &mut scratch).is_err());
    assert!(conv
        .run(&x, (2, 4), Some(&[0.0; 3]), false, 0..3, &mut out, &mut scratch)
        .is_err());
    assert!(conv
        .run(&x[..15], (2, 4), None, false, 0..3, &mut out, &mut scratch)
        .is_err());
    assert!(conv
        .run(&x, (2, 4), None, false, 0..3, &mut out, &mut scratch[1..])
        .is_err());
    assert!(conv.run(&x, (2, 4), None, false, 0..3, &mut out, &mut scratch).is_ok());
}
